"""The mixed scenario generator and the planning benchmark (quick mode, a failing episode, the CLI)."""

import csv
import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import SCENARIO_DIR

from benchmarks import planning_harness as bp
from estimation import DEFAULT_ESTIMATOR
from planning.registry import PLANNER_CLASSES
from sim.cli import main
from sim.generate import expand_generator, obstacle_path, start_goal_connected
from sim.scenario import ScenarioError, StaticObstacleSpec, load_scenario, scenario_from_dict
from sim.world import static_map

MIXED = SCENARIO_DIR / "random_mixed.toml"
SEEDS = range(40)


@pytest.fixture(scope="module")
def mixed():
    return load_scenario(MIXED)


@pytest.fixture(scope="module")
def expanded(mixed):
    return {seed: expand_generator(mixed, seed) for seed in SEEDS}


# --------------------------------------------------------------------------------------------------------------
# Generator
# --------------------------------------------------------------------------------------------------------------


def test_same_seed_same_scenario_and_new_seeds_differ(mixed, expanded):
    assert expand_generator(mixed, 7) == expanded[7]
    assert expanded[7].robot != expanded[8].robot
    assert expanded[7].moving_obstacles != expanded[8].moving_obstacles


def _speed(motion) -> float:
    if motion.model == "unicycle":
        return motion.speed_mps
    if motion.model == "circular":
        return abs(motion.angular_speed_radps) * motion.circle_radius_m
    return math.hypot(*motion.velocity)


def test_counts_radii_speeds_and_models(mixed, expanded):
    g = mixed.generator
    counts = [len(s.moving_obstacles) for s in expanded.values()]
    assert min(counts) >= g.num_obstacles_min and max(counts) <= g.num_obstacles
    assert len(set(counts)) >= 6  # spread over the range
    models = {o.motion.model for s in expanded.values() for o in s.moving_obstacles}
    assert models == {"constant_velocity", "unicycle", "circular", "stop_and_go", "random_acceleration"}
    for s in expanded.values():
        for o in s.moving_obstacles:
            assert g.radius_min_m <= o.radius_m <= g.radius_max_m
            assert g.speed_min_mps - 1e-9 <= _speed(o.motion) <= g.speed_max_mps + 1e-9, o


def test_start_goal_apart_and_facing_the_goal(mixed, expanded):
    a = mixed.arena
    for s in expanded.values():
        r = s.robot
        assert math.dist(r.start, r.goal) >= mixed.generator.start_goal_min_dist_m
        for x, y in (r.start, r.goal):
            assert a.x_min + 1.0 <= x <= a.x_max - 1.0 and a.y_min + 1.0 <= y <= a.y_max - 1.0
        assert r.start_heading_rad == pytest.approx(math.atan2(r.goal[1] - r.start[1], r.goal[0] - r.start[0]))


def test_blocks_are_off_the_route_and_leave_it_connected(mixed, expanded):
    g = mixed.generator
    with_blocks = [s for s in expanded.values() if s.static_obstacles]
    assert 0.15 * len(SEEDS) <= len(with_blocks) <= 0.65 * len(SEEDS)  # static_prob 0.4
    assert {len(s.static_obstacles) for s in with_blocks} <= set(range(g.num_static_min, g.num_static_max + 1))
    for s in with_blocks:
        blocks = static_map(replace(s, arena=replace(s.arena, walls=False)))
        assert blocks.signed_distance(np.array([s.robot.start, s.robot.goal])).min() >= g.keep_out_m
        assert start_goal_connected(s)


def test_obstacles_start_off_start_goal_and_blocks_and_their_paths_miss_the_blocks(mixed, expanded):
    keep = mixed.generator.keep_out_m
    for s in expanded.values():
        blocks = static_map(replace(s, arena=replace(s.arena, walls=False)))
        for o in s.moving_obstacles:
            path = obstacle_path(o, s)
            assert min(math.dist(path[0], s.robot.start), math.dist(path[0], s.robot.goal)) >= keep, o.name
            if s.static_obstacles:  # planned paths are drawn to miss them; random walks bounce off them
                assert blocks.signed_distance(path).min() >= o.radius_m - 1e-6, (o.name, o.motion.model)


def test_connectivity_check_sees_a_wall_across_the_arena(mixed):
    s = replace(mixed, robot=replace(mixed.robot, start=(2.0, 7.0), goal=(14.0, 7.0)))
    assert start_goal_connected(s)
    wall = StaticObstacleSpec("wall", "box", (8.0, 7.0), size=(0.3, 7.5))
    assert not start_goal_connected(replace(s, static_obstacles=(wall,)))
    gap = StaticObstacleSpec("wall", "box", (8.0, 8.2), size=(0.3, 6.0))  # leaves y < 2.2 free
    assert start_goal_connected(replace(s, static_obstacles=(gap,)))


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"kind": "swirl"}, "generator.kind"),
        ({"num_obstacles": 4, "num_obstacles_min": 6}, "generator.num_obstacles_min"),
        ({"static_prob": 1.5}, "generator.static_prob"),
        ({"num_static_min": 3, "num_static_max": 2}, "generator.num_static_max"),
        ({"start_goal_min_dist_m": 40.0}, "generator.start_goal_min_dist_m"),
    ],
)
def test_bad_generator_fields_name_the_field(changes, field):
    data = {"name": "g", "arena": {"x_min": 0.0, "x_max": 16.0, "y_min": 0.0, "y_max": 14.0},
            "robot": {"start": [1.0, 1.0], "goal": [15.0, 13.0]},
            "generator": {"kind": "mixed", "num_obstacles": 5} | changes}  # fmt: skip
    with pytest.raises(ScenarioError, match=field.replace(".", r"\.")):
        scenario_from_dict(data, "g.toml")


# --------------------------------------------------------------------------------------------------------------
# Statistics and bars
# --------------------------------------------------------------------------------------------------------------


def test_wilson_interval_and_mcnemar_match_hand_values():
    lo, hi = bp.wilson_interval(5, 10)
    z = 1.959964
    half = z / (1 + z**2 / 10) * math.sqrt(0.25 / 10 + z**2 / 400)
    assert (lo, hi) == pytest.approx((0.5 - half, 0.5 + half), abs=1e-6)
    assert bp.wilson_interval(0, 10)[0] == 0.0
    assert bp.mcnemar_exact(0, 6) == pytest.approx(2 * 0.5**6)
    assert bp.mcnemar_exact(3, 3) == pytest.approx(1.0)


def _fake(planner: str, predictor: str, successes: list[bool], planner_s: float = 1.0) -> list[bp.TrialResult]:
    out = []
    for seed, ok in enumerate(successes):
        trial = bp.Trial("random", str(MIXED), seed, planner, predictor)
        row = {"status": "reached" if ok else "timeout", "success": ok, "collided": False, "timed_out": not ok,
               "path_length_m": 10.0, "time_to_goal_s": 12.0, "planner_total_s": planner_s,
               "num_obstacles": 5}  # fmt: skip
        out.append(bp.TrialResult(trial, row, np.full(10, 1e3 * planner_s / 10)))
    return out


def test_bars_measure_the_random_cells():
    sdae = _fake("mpc", DEFAULT_ESTIMATOR, [True] * 19 + [False])
    limit = _fake("mpc", "ground-truth-future", [True] * 20)
    apf = _fake("apf", DEFAULT_ESTIMATOR, [True] * 10 + [False] * 10, planner_s=0.5)
    verdicts = {v.name: v for v in bp.evaluate_bars(bp.DEFAULT_BARS, bp.ResultIndex(sdae + limit + apf))}
    by_check = {bar.check: verdicts[bar.name] for bar in bp.DEFAULT_BARS}
    assert by_check["success_at_least"].passed is False and "19/20" in by_check["success_at_least"].detail
    assert by_check["collision_free_at_least"].passed is True
    assert by_check["within_points"].passed is False  # 95 % vs 100 %: 5 points
    assert by_check["ahead_of_baselines"].passed is True
    assert by_check["time_at_most"].passed is None  # hybrid-astar did not run
    assert by_check["time_at_most"].line().startswith("N/A")


# --------------------------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------------------------

NON_TIMING = [c for c in bp.CSV_COLUMNS if c not in bp.TIMING_COLUMNS]


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench_planning")
    settings = bp.PlanningBenchSettings.quick(
        planners=("go-to-goal",),
        sweep_planner="go-to-goal",
        predictors=("ground-truth", DEFAULT_ESTIMATOR),
        workers=2,
    )
    failing = bp.Trial("random", str(MIXED), 0, "no-such-planner", DEFAULT_ESTIMATOR, 3.0)
    return bp.run_planning_benchmark(out, settings, progress=False, extra_trials=[failing])


def test_quick_benchmark_writes_tables_csv_and_figures(quick_report):
    out = quick_report.out_dir
    for name in ("fig11_scenario1_paths.png", "fig13_scenario2_paths.png", "fig14_scenario3_paths.png",
                 "narrow_passage_paths.png", "success_vs_obstacles.png"):  # fmt: skip
        assert (out / name).stat().st_size > 10_000, name
    text = (out / "tables.md").read_text()
    for needle in ("Table 4", "104.6", "247.9", "Robustness in narrow passages", "Wilson", "seeds 1000-1999",
                   "McNemar", "On the same 2 random scenarios"):  # fmt: skip
        assert needle in text, needle
    assert len(quick_report.bars) == len(bp.DEFAULT_BARS)
    with open(out / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(quick_report.results) == 4 + 2 * 2 + 1  # paper + random grid + the failing one
    assert {r["experiment"] for r in rows} == {"paper", "random"}
    assert len({r["trial_id"] for r in rows}) == len(rows)
    ran = [r for r in rows if r["status"] != "failed"]
    assert all(int(r["ticks"]) > 0 and float(r["path_length_m"]) > 0 for r in ran)


def test_a_failing_episode_is_a_failed_row_and_the_rest_runs(quick_report):
    failed = quick_report.failed
    assert len(failed) == 1
    row = failed[0].row
    assert row["status"] == "failed" and "no-such-planner" in row["error"]
    assert row["trial_id"] in quick_report.tables["failed"]
    assert all(r.ok for r in quick_report.results if r.trial.planner != "no-such-planner")


def test_rows_are_the_same_for_the_same_trial_in_any_process(quick_report):
    pooled = next(r for r in quick_report.results if r.trial.experiment == "random" and r.ok)
    again = bp.run_trial(pooled.trial)
    assert {c: again.row[c] for c in NON_TIMING} == {c: pooled.row[c] for c in NON_TIMING}


def test_paired_comparison_uses_the_same_seeds(quick_report):
    index = bp.ResultIndex(quick_report.results)
    pairs = index.paired(("go-to-goal", DEFAULT_ESTIMATOR), ("go-to-goal", "ground-truth"), "success")
    assert len(pairs) == 2
    assert all(a == b for a, b in pairs)  # go-to-goal ignores the predictions: identical outcomes


def test_every_shipped_planner_runs_a_short_benchmark_episode():
    # the shipped ones, not whatever other test files registered in this process (a scripted or raising planner)
    shipped = tuple(PLANNER_CLASSES)
    settings = bp.PlanningBenchSettings(planners=shipped, predictors=(DEFAULT_ESTIMATOR,))
    planners, _, missing = bp.available_components(settings)
    assert "go-to-goal" in planners
    assert set(planners) | {k.removeprefix("planner ") for k in missing} == set(shipped)
    for planner in planners:
        trial = bp.Trial("paper", str(SCENARIO_DIR / "paper_scenario3.toml"), 0, planner, DEFAULT_ESTIMATOR, 3.0)
        result = bp.run_trial(trial)
        assert result.ok, f"{planner}: {result.row['error']}"
        assert result.row["ticks"] >= 30, planner


def test_cli_bench_planning_quick(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["bench", "planning", "--quick", "--planners", "go-to-goal", "--predictors", DEFAULT_ESTIMATOR,
            "--episodes", "1", "--workers", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert sum(text.count(word) for word in ("PASS", "FAIL", "N/A")) == len(bp.DEFAULT_BARS)
    assert "5 episodes (0 failed)" in text
    for name in ("tables.md", "results.csv", "fig14_scenario3_paths.png"):
        assert (out / name).stat().st_size > 0, name


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--planners", "crystal-ball"], "--planners"),
        (["--predictors", "tea-leaves"], "--predictors"),
        (["--episodes", "0"], "--episodes"),
        (["--seeds", "3"], "--seeds"),
    ],
)
def test_cli_bench_planning_bad_input_is_one_line(argv, needle, capsys, tmp_path):
    assert main(["bench", "planning", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
