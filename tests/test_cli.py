"""Every CLI command runs headless on a small case."""

import json
import warnings

import pytest
from conftest import SCENARIO_DIR

from sim.cli import main
from sim.recording import recording_summary


def test_run_writes_outputs_and_a_recording_with_one_row_per_tick(tmp_path, capsys):
    out = tmp_path / "ep"
    code = main(["run", "paper_scenario1", "--seed", "3", "--duration", "2", "--noise", "pink:0.03", "--out",
                 str(out), "--estimator", "ground-truth"])  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    assert "paper_scenario1 seed 3" in text and "recording.rrd" in text
    assert (out / "episode.png").stat().st_size > 10_000
    summary = json.loads((out / "episode.json").read_text())
    assert summary["scenario"]["noise"]["kind"] == "pink"
    assert summary["scenario"]["duration_s"] == 2.0
    ticks = summary["metrics"]["ticks"]
    rec = recording_summary(out / "recording.rrd")
    ents = rec["entities"]
    for path in ("world/arena", "world/goal", "world/robot", "world/rays/hits", "world/rays/misses",
                 "world/obstacles/obstacle1/truth", "world/detections", "world/tracks/0/estimate",
                 "world/tracks/0/covariance", "world/tracks/0/prediction", "world/plan",
                 "metrics/clearance_m", "timing/estimator_ms"):  # fmt: skip
        assert path in ents, path
    for path in ("world/robot", "world/rays/hits", "world/detections", "metrics/clearance_m"):
        assert ents[path]["rows"] == ticks, path
    assert rec["blueprint_views"]


def test_run_without_recording_and_with_a_generated_scenario(tmp_path):
    out = tmp_path / "rnd"
    assert main(["run", str(SCENARIO_DIR / "random_crossing.toml"), "--seed", "5", "--duration", "1", "--out",
                 str(out), "--no-record"]) == 0  # fmt: skip
    summary = json.loads((out / "episode.json").read_text())
    assert len(summary["scenario"]["moving_obstacles"]) == 8
    assert not (out / "recording.rrd").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["run", "no_such_scenario"], "no such scenario"),
        (["run", "paper_scenario1", "--noise", "purple:0.1"], "--noise"),
        (["run", "paper_scenario1", "--noise", "white"], "KIND:SIGMA"),
        (["run", "paper_scenario1", "--estimator", "crystal-ball"], "--estimator"),
        (["run", "paper_scenario1", "--duration", "-3"], "--duration"),
        (["view", "nothing_here.rrd"], "no such recording"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_scenarios_lists_every_file(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for f in SCENARIO_DIR.glob("*.toml"):
        assert f.stem in out
    assert "INVALID" not in out


def test_view_summarises_and_explains_when_headless(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "ep"
    main(["run", "paper_scenario3", "--duration", "1", "--out", str(out)])
    capsys.readouterr()
    assert main(["view", str(out)]) == 0
    text = capsys.readouterr().out
    assert "entities" in text and "rerun" in text


def test_train_at_another_period_writes_a_network_of_that_period(tmp_path, capsys):
    from estimation.sdae_checkpoint import read_inference_checkpoint, read_payload

    ckpt = tmp_path / "slow.safetensors"
    assert main(["train", "--period", "1.2", "--epochs", "2", "--samples", "300", "--seed", "1", "--out",
                 str(ckpt)]) == 0  # fmt: skip
    assert read_inference_checkpoint(ckpt, "sdae").sample_period_s == 1.2
    config = read_payload(ckpt)["config"]
    assert config["epochs"] == 2 and config["n_samples"] == 300  # the options win over the period's budget
    assert read_inference_checkpoint(ckpt, "sdae").normalisation.center == "quadratic"  # the default centring
    traj = tmp_path / "traj.csv"  # a walker sampled every 1.2 s: the network is used without a warning
    traj.write_text("t,id,x,y\n" + "\n".join(f"{1.2 * k:.1f},0,{1.2 * k:.3f},0" for k in range(40)) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["track", "--trajectory", str(traj), "--estimator", "sdae", "--checkpoint", str(ckpt), "--out",
                     str(tmp_path / "t")]) == 0  # fmt: skip


def test_train_takes_the_windows_centring(tmp_path, capsys):
    from estimation.sdae_checkpoint import read_inference_checkpoint
    from estimation.training_data import CENTERS

    ckpt = tmp_path / "mean.safetensors"
    assert main(["train", "--center", "mean", "--epochs", "2", "--samples", "300", "--out", str(ckpt)]) == 0
    assert read_inference_checkpoint(ckpt, "sdae").normalisation.center == "mean"
    capsys.readouterr()
    assert main(["train", "--help"]) == 0
    listed = capsys.readouterr().out.split("--center {", 1)[1].split("}", 1)[0]
    assert set(listed.split(",")) == set(CENTERS)  # the CLI lists its choices without importing the training code


def test_train_writes_a_checkpoint_that_run_and_track_accept(tmp_path, capsys):
    ckpt = tmp_path / "mine.pt"
    assert main(["train", "--epochs", "2", "--samples", "300", "--seed", "1", "--out", str(ckpt)]) == 0
    assert "checkpoint:" in capsys.readouterr().out
    traj = tmp_path / "traj.csv"
    traj.write_text("t,id,x,y\n" + "\n".join(f"{0.1 * k:.1f},0,{0.05 * k:.3f},0" for k in range(60)) + "\n")
    assert main(["track", "--trajectory", str(traj), "--estimator", "sdae", "--checkpoint", str(ckpt), "--out",
                 str(tmp_path / "t")]) == 0  # fmt: skip
    assert main(["run", "paper_scenario3", "--duration", "0.5", "--estimator", "sdae-paper", "--checkpoint",
                 str(ckpt), "--no-record", "--out", str(tmp_path / "r")]) == 0  # fmt: skip
    for variant in ("sdae-aq", "sdae-imm"):  # the variants run the sdae network, so they take its checkpoint
        assert main(["run", "paper_scenario3", "--duration", "0.5", "--estimator", variant, "--checkpoint",
                     str(ckpt), "--no-record", "--out", str(tmp_path / variant)]) == 0  # fmt: skip
    capsys.readouterr()
    # a checkpoint of another kind (this stacked one as the one-layer DAE) is refused, not run under the wrong name
    assert main(["run", "paper_scenario3", "--duration", "0.5", "--estimator", "dae", "--checkpoint", str(ckpt),
                 "--no-record", "--out", str(tmp_path / "r")]) == 2  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mine.pt" in err[0] and "kind dae" in err[0]


@pytest.mark.parametrize("command", ["track", "run"])
def test_a_bad_checkpoint_is_one_line_and_exit_2(tmp_path, capsys, command):
    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    traj = tmp_path / "traj.csv"
    traj.write_text("t,id,x,y\n0,0,0,0\n0.1,0,0.1,0\n")
    argv = {"track": ["track", "--trajectory", str(traj)], "run": ["run", "paper_scenario3", "--duration", "0.5"]}
    assert main([*argv[command], "--estimator", "sdae", "--checkpoint", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.pt" in err[0]
    assert main([*argv[command], "--estimator", "fixed", "--checkpoint", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "only the network estimators" in capsys.readouterr().err


def test_bench_tracking_runs_a_small_case(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "tracking", "--quick", "--seeds", "2", "--workers", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.count("PASS") + text.count("FAIL") == 3  # one verdict per bar
    for name in ("tables.md", "results.csv", "fig9c_sdae_vs_dae.png", "fig10_adam_vs_sgd.png", "fig12_uncertainty.png",
                 "drift.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    assert "Table 2" in (out / "tables.md").read_text()


def test_bench_tracking_data_dir_is_checked_and_names_where_the_tracks_come_from(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SDAENAV_DATA", raising=False)  # the command sets it again from --data-dir
    assert main(["bench", "tracking", "--data-dir", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "--data-dir" in capsys.readouterr().err
    (tmp_path / "eth_ucy").mkdir()  # a folder, but no track files in it: one line saying where to get them
    assert main(["bench", "tracking", "--quick", "--data-dir", str(tmp_path), "--out", str(tmp_path / "o")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no ETH/UCY track files" in err[0] and str(tmp_path / "eth_ucy") in err[0]
    assert main(["bench", "planning", "--data-dir", str(tmp_path), "--out", str(tmp_path / "p")]) == 2
    assert "only for bench tracking" in capsys.readouterr().err


@pytest.mark.parametrize(("old", "harness"), [("estimation.bench_tracking", "tracking_harness"),
                                             ("sim.bench_planning", "planning_harness")])  # fmt: skip
def test_the_benchmark_harness_is_not_in_the_installed_packages(old, harness):
    from importlib.util import find_spec

    from sim.checkout import CHECKOUT, benchmark_module

    assert find_spec(old) is None
    assert benchmark_module(harness).__file__ == str(CHECKOUT / "benchmarks" / f"{harness}.py")
    with pytest.raises(RuntimeError, match="run from a checkout"):
        benchmark_module("no_such_harness")


@pytest.mark.parametrize("what", ["tracking", "planning"])
def test_bench_without_a_checkout_is_one_line(what, tmp_path, capsys, monkeypatch):
    import sys

    import sim.checkout

    monkeypatch.setattr(sim.checkout, "CHECKOUT", tmp_path)  # no benchmarks/ folder there: as if installed
    monkeypatch.delitem(sys.modules, f"benchmarks.{what}_harness", raising=False)
    assert main(["bench", what, "--quick", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run from a checkout" in err[0], err


def test_run_with_two_estimators_writes_one_episode_each_for_side_by_side_viewing(tmp_path, capsys):
    out = tmp_path / "pair"
    code = main(["run", "paper_scenario3", "--seed", "1", "--duration", "1", "--out", str(out),
                 "--estimator", "sdae,fixed", "--no-plot"])  # fmt: skip
    assert code == 0
    assert f"compare: sdaenav view {out / 'sdae'} {out / 'fixed'}" in capsys.readouterr().out
    ids = set()
    for name in ("sdae", "fixed"):
        summary = json.loads((out / name / "episode.json").read_text())
        assert summary["estimator"] == f"ekf-{name}" and summary["seed"] == 1
        ids.add(recording_summary(out / name / "recording.rrd")["recording_id"])
    assert len(ids) == 2  # two recordings, not one merged one
    assert main(["run", "paper_scenario3", "--estimator", "sdae,sdae", "--out", str(tmp_path / "x")]) == 2


def test_python_dash_m_takes_the_same_error_path(tmp_path):
    """``python -m sim.cli`` loads this module twice (as __main__ and as sim.cli): errors raised by commands that
    import sim.cli (the sweep) must still end in one line and exit 2, not a traceback."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "disable"}
    done = subprocess.run([sys.executable, "-m", "sim.cli", "sweep", str(tmp_path / "nope.toml")],
                          capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [f"sdaenav: error: {tmp_path / 'nope.toml'}: no such sweep spec"]


def test_an_unknown_key_in_a_planner_sub_table_is_named(tmp_path, capsys):
    text = (SCENARIO_DIR / "paper_scenario3.toml").read_text() + "\n[planner.shield]\nlook_ahead_s = 1.0\n"
    path = tmp_path / "s.toml"
    path.write_text(text)
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--no-record"]) == 2
    assert "shield.look_ahead_s is unknown" in capsys.readouterr().err


def test_bench_help_names_the_planning_harness_default_predictors(capsys, monkeypatch):
    """The --predictors help lists the predictors the planning benchmark runs when the flag is not given."""
    from sim.checkout import benchmark_module

    harness = benchmark_module("planning_harness")
    monkeypatch.setenv("COLUMNS", "400")  # argparse wraps at hyphens otherwise
    assert main(["bench", "--help"]) == 0
    text = capsys.readouterr().out
    listed = text.split("planning: predictors of the mpc sweep (default: ")[1].split(")")[0]
    assert [name.strip() for name in listed.split(",")] == list(harness.PREDICTORS)
