"""Sweeps: spec expansion and unit ids, faults as rows, resume after Ctrl-C and SIGKILL, the same results on any
worker count or order, report and compare (the Ray backend is checked against the local one in a CI step)."""

import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import REPO

from benchmarks import tracking_harness as bt
from sim import sweep, sweep_stats, sweep_units
from sim.cli import main

TRACKING_SPEC = """
[sweep]
name = "track"
kind = "tracking"

[fixed]
experiment = "matched"
motion = "linear"
duration_s = 5.0
sigma_m = 0.1

[grid]
noise = ["white", "pink"]
estimator = ["fixed", "sdae", "pf"]
seed = {start = 0, count = 3}

[compare]
tolerance = { rmse = 0.001 }
"""

EPISODE_SPEC = """
[sweep]
name = "ep"
kind = "episode"
time_budget_s = 60.0

[fixed]
duration_s = 1.0
estimator = "ground-truth"
planner = "go-to-goal"

[grid]
scenario = ["paper_scenario1", "random_crossing"]
seed = [0, 1]
"""


def _spec(tmp_path, text, name="spec.toml"):
    path = tmp_path / name
    path.write_text(text)
    return sweep.load_spec(path)


def _values(rows):
    """The rows without wall-clock columns, by unit id."""
    return {r["unit_id"]: {k: v for k, v in r.items() if not sweep_units.is_timing_column(k)} for r in rows}


# --------------------------------------------------------------------------------------------------------------
# Spec, units, ids
# --------------------------------------------------------------------------------------------------------------


def test_grid_expands_in_order_with_stable_content_ids(tmp_path):
    spec = _spec(tmp_path, TRACKING_SPEC)
    assert len(spec.units) == 2 * 3 * 3
    assert spec.setting_keys == ("experiment", "motion", "duration_s", "sigma_m", "noise", "estimator", "seed")
    assert [u.settings["seed"] for u in spec.units[:4]] == [0, 1, 2, 0]
    again = _spec(tmp_path, TRACKING_SPEC, "copy.toml")  # same content, another file: the same ids
    assert [u.unit_id for u in again.units] == [u.unit_id for u in spec.units]
    assert len({u.unit_id for u in spec.units}) == 18
    assert len({u.cell_id for u in spec.units}) == 6  # the seed is not part of the cell
    changed = _spec(tmp_path, TRACKING_SPEC.replace("sigma_m = 0.1", "sigma_m = 0.2"), "other.toml")
    assert not {u.unit_id for u in changed.units} & {u.unit_id for u in spec.units}
    assert spec.compare.tolerance == {"rmse": 0.001}


def test_unit_id_follows_the_scenario_file_content_and_the_version(tmp_path, monkeypatch):
    scenario = tmp_path / "mine.toml"
    scenario.write_text((REPO / "scenarios" / "paper_scenario3.toml").read_text())
    text = '[fixed]\nscenario = "mine.toml"\nduration_s = 1.0\n[grid]\nseed = [0]\n'
    first = _spec(tmp_path, text).units[0]
    scenario.write_text(scenario.read_text().replace("duration_s = ", "duration_s = 1", 1))
    edited = _spec(tmp_path, text).units[0]
    assert edited.unit_id != first.unit_id and edited.cell_id == first.cell_id
    monkeypatch.setattr(sweep, "project_version", lambda: "9.9.9")
    assert _spec(tmp_path, text).units[0].unit_id != edited.unit_id


@pytest.mark.parametrize(
    ("line", "words"),
    [
        ('planner = "warp-drive"', ["planner", "warp-drive"]),
        ("noise.sigmaa_m = 0.1", ["sigmaa_m"]),
        ("duration_s = -1.0", ["duration_s"]),
        ('scenario = "no_such_scenario"', ["no_such_scenario"]),
    ],
)
def test_a_bad_setting_is_one_error_naming_it_before_anything_runs(tmp_path, line, words):
    scenario = "" if line.startswith("scenario") else 'scenario = "paper_scenario1"\n'
    text = f"[fixed]\n{scenario}{line}\n[grid]\nseed = [0, 1]\n"
    with pytest.raises(sweep.SweepError) as err:
        _spec(tmp_path, text)
    assert all(w in str(err.value) for w in words) and "spec.toml" in str(err.value)


def test_episode_settings_resolve_into_one_scenario_with_the_generator_expanded(tmp_path):
    spec = _spec(tmp_path, '[fixed]\nscenario = "random_crossing"\nnoise = "pink:0.05"\n'
                 '"generator.num_obstacles" = 5\nplanner = "prm"\n[grid]\nseed = [3]\n')  # fmt: skip
    scenario = sweep_units.episode_scenario(spec.units[0].run_settings)
    assert len(scenario.moving_obstacles) == 5  # the generator ran (from Python as from the CLI)
    assert (scenario.noise.kind, scenario.noise.sigma_m) == ("pink", 0.05)
    assert scenario.planner.name == "prm" and scenario.planner.settings == {}


def test_cells_carry_their_own_grid_axes(tmp_path):
    spec = _spec(
        tmp_path,
        """
[sweep]
kind = "tracking"
[fixed]
motion = "linear"
noise = "white"
sigma_m = 0.1
[grid]
seed = [0, 1]
estimator = ["fixed"]
[[cells]]
experiment = "matched"
grid = { estimator = ["fixed", "pf"] }
[[cells]]
experiment = "wrong-nominal"
grid = { nominal_factor = [3.0, 0.5] }
""",
    )
    points = [(u.settings["experiment"], u.settings["estimator"], u.settings.get("nominal_factor"), u.settings["seed"])
              for u in spec.units]  # fmt: skip
    assert points == [  # a cell's axis replaces the global one in place: seed outermost, then estimator
        ("matched", "fixed", None, 0), ("matched", "pf", None, 0), ("matched", "fixed", None, 1),
        ("matched", "pf", None, 1), ("wrong-nominal", "fixed", 3.0, 0), ("wrong-nominal", "fixed", 0.5, 0),
        ("wrong-nominal", "fixed", 3.0, 1), ("wrong-nominal", "fixed", 0.5, 1),
    ]  # fmt: skip
    cell = sweep_units._tracking_setup(spec.units[-1].run_settings)[1]
    assert cell.nominal_m == pytest.approx(0.05)


def test_an_episode_unit_records_per_tick_planner_times_and_paths_when_asked():
    settings = {"scenario": str(REPO / "scenarios" / "paper_scenario1.toml"), "seed": 0, "duration_s": 1.0,
                "planner": "go-to-goal", "estimator": "ground-truth", "record": ["planner_ms", "paths"]}  # fmt: skip
    row = sweep_units.run_episode_unit(settings)
    ticks = row["ticks"]
    assert len(row["tick_planner_ms"]) == ticks and sweep_units.is_timing_column("tick_planner_ms")
    assert len(row["path_robot_xy_m"]) == ticks and row["path_robot_xy_m"][0] == [0.0, 0.0]
    assert len(row["path_obstacles_xy_m"][0]) == len(row["obstacle_radii_m"]) == 3
    assert row["first_contact_xy_m"] is None and row["scenario_duration_s"] == 1.0
    with pytest.raises(sweep_units.UnitError, match="record"):
        sweep_units.check_episode_settings({**settings, "record": ["video"]})


def test_a_tracking_unit_is_the_benchmarks_run_of_that_row_and_seed():
    settings = bt.BenchmarkSettings(duration_s=5.0, workers=1)
    cell = bt.Cell("matched", "unicycle", "pink", 0.2, 0.2, (0, 1))
    rows = bt.rows_for("matched", bt.ROWS)
    reference = bt.run_cell(cell, settings, rows)  # every row: the particle filter's stream depends on its index
    for key in ("sdae", "pf", "fixed"):
        unit = {"experiment": "matched", "motion": "unicycle", "noise": "pink", "sigma_m": 0.2, "estimator": key,
                "seed": 1, "duration_s": 5.0}  # fmt: skip
        expected = {m: v for k, s, m, v in reference.records if k == key and s == 1}
        assert sweep_units.run_tracking_unit(unit) == expected
    traced = sweep_units.run_tracking_unit({**unit, "record": ["trace"]})
    assert {k: traced[k] for k in expected} == expected and len(traced["trace_x"]) == settings.n_steps == 50
    assert len(traced["trace_P"][0]) == 4 and len(traced["trace_R"][0]) == 2


def test_eth_ucy_units_need_their_data_and_say_where(tmp_path):
    text = ('[sweep]\nkind = "tracking"\n[fixed]\nexperiment = "eth-ucy"\nmotion = "pedestrian"\nnoise = "white"\n'
            'sigma_m = 0.1\nestimator = "fixed"\neth_dir = "no/such/folder"\n[grid]\nseed = [0]\n')  # fmt: skip
    with pytest.raises(sweep.SweepError, match="eth_dir: no ETH/UCY files"):
        _spec(tmp_path, text)


# --------------------------------------------------------------------------------------------------------------
# Running: same results on any worker count and order; faults; resume
# --------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def episode_runs(tmp_path_factory):
    """The episode spec run in this process, and on two worker processes in reverse order, one of which is killed
    (SIGKILL) as soon as it has finished a unit."""
    root = tmp_path_factory.mktemp("episodes")
    spec = _spec(root, EPISODE_SPEC)
    inline = sweep.run_sweep(spec, root / "inline", workers=1, progress=False)
    rows, killed = [], []

    def kill_first_worker(row):
        rows.append(row)
        if not killed:
            killed.append(row["worker"])
            os.kill(row["worker"], signal.SIGKILL)

    tasks = [u.task(None) for u in spec.units[::-1]]
    sweep.run_local(tasks, kill_first_worker, workers=2, retries=1, chunk=2)  # two units per round trip
    return spec, inline, rows, killed


def test_same_results_whatever_the_worker_count_order_and_a_killed_worker(episode_runs):
    spec, inline, pool_rows, killed = episode_runs
    assert inline.ran == len(spec.units) == 4 and inline.failed == 0
    assert all(r["status"] == "ok" for r in pool_rows)
    assert sorted(r["unit_id"] for r in pool_rows) == sorted(u.unit_id for u in spec.units)  # each unit once
    assert killed and killed[0] != os.getpid() and killed[0] != pool_rows[-1]["worker"]  # a fresh pool finished
    inline_rows = _values(inline.rows)
    for uid, row in _values(pool_rows).items():
        assert len(row) > 20 and row == {k: inline_rows[uid][k] for k in row}
    random_rows = [r for r in inline.rows if r["scenario"] == "random_crossing"]
    assert {r["num_obstacles"] for r in random_rows} == {8}


def test_tables_hold_one_row_per_unit_with_settings_status_and_metrics(episode_runs):
    spec, inline, _, _ = episode_runs
    table = pq.read_table(inline.out_dir / "results.parquet")
    assert table.num_rows == 4
    for column in ("unit_id", "cell_id", "version", "scenario", "seed", "status", "error", "success",
                   "path_length_m", "unit_wall_s"):  # fmt: skip
        assert column in table.column_names, column
    assert table.column("seed").to_pylist() == [u.settings["seed"] for u in spec.units]
    header = (inline.out_dir / "results.csv").read_text().splitlines()[0].split(",")
    assert header == table.column_names
    meta = json.loads((inline.out_dir / "sweep.json").read_text())
    assert meta["units"] == 4 and meta["kind"] == "episode"


def test_faults_are_failed_rows_and_the_sweep_goes_on(tmp_path, monkeypatch):
    spec = _spec(tmp_path, TRACKING_SPEC)
    tasks = [u.task(None) for u in spec.units[:3]]
    tasks[1]["settings"] = {**tasks[1]["settings"], "experiment": "eth-ucy", "motion": "pedestrian",
                            "eth_dir": str(tmp_path / "none")}  # fmt: skip
    rows = []
    sweep.run_inline(tasks, rows.append)
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert "ETH/UCY track" in rows[1]["error"] and "(at " in rows[1]["error"]

    slow = {"unit_id": "slow", "kind": "episode", "time_budget_s": 0.3,
            "settings": {"scenario": str(REPO / "scenarios" / "paper_scenario1.toml"), "seed": 0, "duration_s": 900.0,
                         "robot.max_speed_mps": 0.01,  # the goal is 1,560 s away: the budget ends it
                         "stop_on_collision": False, "planner": "go-to-goal", "estimator": "ground-truth"}}  # fmt: skip
    row = sweep_units.run_unit(slow)
    assert row["status"] == "failed" and row["error"].startswith("TimeBudgetExceeded: time budget of 0.3 s")
    assert row["unit_wall_s"] < 5.0

    from sim import episode

    def diverged(scenario, settings):
        return episode.EpisodeResult("physics_diverged", {}, [])

    monkeypatch.setattr(episode, "run_episode", diverged)
    row = sweep_units.run_unit({**slow, "time_budget_s": None})
    assert row["status"] == "failed" and "physics_diverged" in row["error"]


def test_ctrl_c_keeps_every_finished_row_and_resume_runs_only_the_rest(tmp_path, monkeypatch):
    spec = _spec(tmp_path, TRACKING_SPEC)
    full = sweep.run_sweep(spec, tmp_path / "full", workers=1, progress=False)
    real = sweep_units.run_unit
    calls = []

    def interrupted_after_five(task):
        if len(calls) == 5:
            raise KeyboardInterrupt
        calls.append(task["unit_id"])
        return real(task)

    monkeypatch.setattr(sweep, "run_unit", interrupted_after_five)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(spec, tmp_path / "cut", workers=1, progress=False)
    assert len(pq.read_table(tmp_path / "cut" / "results.parquet")) == 5  # written on the way out
    with pytest.raises(sweep.SweepError, match="--resume"):
        sweep.run_sweep(spec, tmp_path / "cut", workers=1, progress=False)
    monkeypatch.setattr(sweep, "run_unit", real)
    resumed = sweep.run_sweep(spec, tmp_path / "cut", workers=1, progress=False, resume=True)
    assert (resumed.ran, resumed.skipped) == (len(spec.units) - 5, 5)
    assert _values(resumed.rows) == _values(full.rows)
    again = sweep.run_sweep(spec, tmp_path / "cut", workers=1, progress=False, resume=True)
    assert again.ran == 0


def test_resume_reruns_failed_units_and_skips_a_torn_journal_line(tmp_path):
    spec = _spec(tmp_path, TRACKING_SPEC)
    store = sweep.ResultStore(tmp_path / "s")
    first, second = spec.units[:2]
    store.append(sweep.failed_row(first.task(None), "RuntimeError: flaky"))
    store.append(sweep_units.run_unit(second.task(None)))
    os.close(store._fd)  # a killed writer: no compaction, and a torn last line
    journal = next((tmp_path / "s" / "journal").glob("*.jsonl"))
    journal.write_text(journal.read_text() + '{"unit_id": "half')
    result = sweep.run_sweep(spec, tmp_path / "s", workers=1, progress=False, resume=True)
    assert result.ran == len(spec.units) - 1 and result.skipped == 1
    assert all(r["status"] == "ok" for r in result.rows) and len(result.rows) == len(spec.units)


def test_sigkill_half_way_then_resume_recomputes_nothing_finished(tmp_path):
    text = EPISODE_SPEC.replace("seed = [0, 1]", "seed = {start = 0, count = 4}")
    (tmp_path / "spec.toml").write_text(text)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "sim.cli", "sweep", str(tmp_path / "spec.toml"), "--workers", "1", "--out",
           str(out), "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    store = sweep.ResultStore(out)
    deadline = time.monotonic() + 60.0
    while len(store.load()) < 3 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = store.load()
    spec = sweep.load_spec(tmp_path / "spec.toml")
    assert 3 <= len(before) < len(spec.units)
    resumed = sweep.run_sweep(spec, out, workers=1, progress=False, resume=True)
    assert resumed.ran == len(spec.units) - len(before)
    rows = {r["unit_id"]: r for r in resumed.rows}
    assert len(rows) == len(spec.units) == len(resumed.rows)  # every unit once
    for uid, row in before.items():
        assert rows[uid]["finished_at"] == row["finished_at"]  # not recomputed
    fresh = sweep.run_sweep(spec, tmp_path / "fresh", workers=1, progress=False)
    assert _values(resumed.rows) == _values(fresh.rows)


# --------------------------------------------------------------------------------------------------------------
# Report and compare
# --------------------------------------------------------------------------------------------------------------


def _results(rows, tolerance=None):
    meta = {"name": "t", "kind": "tracking", "setting_keys": ["estimator", "seed"],
            "compare": {"alpha": 0.05, "rel_tolerance": 0.05, "tolerance": tolerance or {}}}  # fmt: skip
    return sweep_stats.SweepResults(None, rows, meta)


def _rows(rmse, status=None, estimator="sdae"):
    return [{"unit_id": f"{estimator}{i}", "cell_id": estimator, "estimator": estimator, "seed": i,
             "status": (status or {}).get(i, "ok"), "error": "", "rmse": v, "success": v < 0.2,
             "unit_wall_s": random.random()} for i, v in enumerate(rmse)]  # fmt: skip


def test_compare_tells_noise_from_a_regression():
    rng = random.Random(0)
    base_values = [0.1 + 0.02 * rng.random() for _ in range(20)]
    base = _results(_rows(base_values))
    noise = _results(_rows([v + 0.002 * rng.uniform(-1, 1) for v in base_values]))
    same = sweep_stats.compare_results(base, noise)
    assert not same.regressed and {c.verdict for c in same.changes} == {"same"}
    worse = sweep_stats.compare_results(base, _results(_rows([v * 1.2 for v in base_values])))
    assert [(c.metric, c.verdict) for c in worse.regressions] == [("rmse", "worse")]
    change = worse.regressions[0]
    assert change.n == 20 and change.diff == pytest.approx(0.2 * change.base_mean) and change.p < 1e-6
    better = sweep_stats.compare_results(base, _results(_rows([v * 0.8 for v in base_values])))
    assert not better.regressed and better.changes[0].verdict == "better"
    tolerant = sweep_stats.compare_results(_results(base.rows, {"rmse": 0.05}),
                                           _results(_rows([v * 1.2 for v in base_values])))  # fmt: skip
    assert not tolerant.regressions  # a 0.02 m change within the stated 0.05 m
    failing = sweep_stats.compare_results(base, _results(_rows(base_values, status={3: "failed"})))
    assert failing.regressed and "seed 3: failed in NEW" in failing.problems[0]
    missing = sweep_stats.compare_results(base, _results(_rows(base_values[:10])))
    assert missing.regressed and len(missing.problems) == 10
    assert "**worse**" in sweep_stats.comparison_table(worse)


def test_yes_no_metrics_use_mcnemar_and_the_interval_is_students_t():
    mean, half, p = sweep_stats.paired_test([1.0] * 10, [0.0] * 10, yes_no=True)
    assert mean == -1.0 and p == pytest.approx(2 * 0.5**10)
    mean, half, n = sweep_stats.mean_interval([1.0, 2.0, 3.0])
    assert (mean, n) == (2.0, 3) and half == pytest.approx(4.302653 * 1.0 / math.sqrt(3), rel=1e-5)


def test_cli_runs_reports_and_compares_sweep_folders(tmp_path, capsys):
    (tmp_path / "spec.toml").write_text(TRACKING_SPEC)
    assert main(["sweep", str(tmp_path / "spec.toml"), "--workers", "1", "--out", str(tmp_path / "a"),
                 "--no-progress"]) == 0  # fmt: skip
    assert "18 of 18 units stored (18 ok, 0 failed)" in capsys.readouterr().out
    assert main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "a")]) == 2  # needs --resume
    assert "--resume" in capsys.readouterr().err
    assert main(["sweep", "report", str(tmp_path / "a")]) == 0
    text = capsys.readouterr().out
    assert "| white | sdae | 3 | 0 |" in text and "every unit with experiment = matched" in text
    assert (tmp_path / "a" / "report.png").stat().st_size > 5_000 and (tmp_path / "a" / "cells.csv").is_file()
    assert main(["sweep", "compare", str(tmp_path / "a"), str(tmp_path / "a")]) == 0
    assert main(["sweep", "compare", str(tmp_path / "a"), str(tmp_path / "a"), "--exact"]) == 0
    shutil.copytree(tmp_path / "a", tmp_path / "b")  # NEW: the sdae rows' RMSE 30 % worse
    table = pq.read_table(tmp_path / "b" / "results.parquet").to_pylist()
    for row in table:
        row["rmse"] *= 1.3 if row["estimator"] == "sdae" else 1.0
    pq.write_table(pa.Table.from_pylist(table), tmp_path / "b" / "results.parquet")
    capsys.readouterr()
    assert main(["sweep", "compare", str(tmp_path / "a"), str(tmp_path / "b")]) == 1
    text = capsys.readouterr().out
    assert text.count("**worse**") == 2 and "estimator=sdae" in text and "REGRESSION" in text
    assert main(["sweep", "compare", str(tmp_path / "a"), str(tmp_path / "b"), "--exact"]) == 1
    assert main(["sweep", "report", str(tmp_path / "nowhere")]) == 2


def test_network_warm_up_covers_every_tracker_that_runs_the_sdae():
    """The IMM and adaptive-Q trackers run the SDAE's R too: their units warm the network up like ``sdae``'s."""
    from sim.sweep_units import needs_network

    for name, expected in (("sdae", True), ("sdae-imm", True), ("sdae-aq", True), ("fixed", False), ("raw-cv", False)):
        assert needs_network({"kind": "tracking", "settings": {"estimator": name}}) is expected, name
