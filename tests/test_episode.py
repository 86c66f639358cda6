"""The episode loop: outputs, determinism, statuses on divergence and Ctrl-C."""

import csv
import json

import numpy as np
import pytest
from conftest import SCENARIO_DIR

from planning.go_to_goal import GoToGoalPlanner
from planning.interfaces import PlannerCommand
from planning.registry import register_planner
from sim.episode import EpisodeSettings, run_episode
from sim.outputs import OBSTACLE_COLUMNS, ROBOT_COLUMNS
from sim.scenario import load_scenario


def short(name, duration=3.0, **noise):
    s = load_scenario(SCENARIO_DIR / f"{name}.toml")
    changes = {"duration_s": duration}
    if noise:
        from dataclasses import replace

        changes["noise"] = replace(s.noise, **noise)
    return s.with_overrides(**changes)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_outputs_have_documented_columns_and_one_row_per_tick(tmp_path):
    s = short("paper_scenario1", duration=12.0)
    res = run_episode(s, EpisodeSettings(seed=1, out_dir=tmp_path, end_on_collision=False, estimator="ground-truth"))
    robot = read_csv(tmp_path / "robot.csv")
    obstacles = read_csv(tmp_path / "obstacles.csv")
    assert tuple(robot[0]) == ROBOT_COLUMNS
    assert tuple(obstacles[0]) == OBSTACLE_COLUMNS
    assert len(robot) == len(res.ticks)
    assert len(obstacles) == len(res.ticks) * len(s.moving_obstacles)
    times = [float(r["t"]) for r in robot]
    assert np.allclose(np.diff(times), s.control_period_s)
    # the ground-truth estimator's estimates equal the truth; detections appear once obstacles are in range
    for row in obstacles:
        assert float(row["est_x"]) == pytest.approx(float(row["true_x"]), abs=1e-5)
    detected = [r for r in obstacles if r["det_x"] != ""]
    assert detected, "no obstacle was ever detected"
    for r in detected:
        err = np.hypot(float(r["det_x"]) - float(r["true_x"]), float(r["det_y"]) - float(r["true_y"]))
        assert err < 0.5
    summary = json.loads((tmp_path / "episode.json").read_text())
    assert summary["status"] in ("reached", "collision", "timeout")
    assert summary["seed"] == 1
    assert summary["scenario"]["name"] == "paper_scenario1"
    assert summary["versions"]["mujoco"].startswith("4.")
    for key in ("path_length_m", "min_clearance_m", "real_time_factor", "tracking_rmse_m"):
        assert key in summary["metrics"]


@pytest.mark.parametrize("noise", [{"kind": "white", "sigma_m": 0.05}, {"kind": "pink", "sigma_m": 0.05}])
def test_same_seed_same_csvs(tmp_path, noise):
    s = short("paper_scenario2", duration=4.0, **noise)
    for run in ("a", "b"):
        run_episode(s, EpisodeSettings(seed=7, out_dir=tmp_path / run))
    for name in ("robot.csv", "obstacles.csv"):
        a = (tmp_path / "a" / name).read_text()
        b = (tmp_path / "b" / name).read_text()
        # compute-time columns differ from run to run; everything else must be identical
        if name == "robot.csv":
            a, b = ([line.rsplit(",", 2)[0] for line in text.splitlines()] for text in (a, b))
        assert a == b
    run_episode(s, EpisodeSettings(seed=8, out_dir=tmp_path / "c"))
    assert (tmp_path / "c" / "obstacles.csv").read_text() != (tmp_path / "a" / "obstacles.csv").read_text()


class _NanPlanner(GoToGoalPlanner):
    def step(self, t_s, robot, predictions):
        if t_s > 0.45:
            return PlannerCommand(float("nan"), 0.0)
        return super().step(t_s, robot, predictions)


class _InterruptingPlanner(GoToGoalPlanner):
    def step(self, t_s, robot, predictions):
        if t_s > 0.95:
            raise KeyboardInterrupt
        return super().step(t_s, robot, predictions)


def test_divergence_ends_the_episode_with_a_status(tmp_path):
    register_planner("test-nan", _NanPlanner)
    res = run_episode(short("paper_scenario3"), EpisodeSettings(seed=0, planner="test-nan", out_dir=tmp_path))
    assert res.status == "physics_diverged"
    assert json.loads((tmp_path / "episode.json").read_text())["status"] == "physics_diverged"
    assert len(read_csv(tmp_path / "robot.csv")) == len(res.ticks) > 0


def test_ctrl_c_ends_the_episode_with_outputs_flushed(tmp_path):
    register_planner("test-interrupt", _InterruptingPlanner)
    res = run_episode(short("paper_scenario3"), EpisodeSettings(seed=0, planner="test-interrupt", out_dir=tmp_path))
    assert res.status == "interrupted"
    assert len(read_csv(tmp_path / "robot.csv")) == 10
    assert json.loads((tmp_path / "episode.json").read_text())["status"] == "interrupted"


def test_go_to_goal_reaches_an_empty_goal():
    s = short("paper_scenario3", duration=20.0)
    s = s.with_overrides(moving_obstacles=())
    res = run_episode(s, EpisodeSettings(seed=0))
    assert res.status == "reached"
    assert res.metrics["path_length_m"] == pytest.approx(12.0, abs=0.5)
    assert res.metrics["time_to_goal_s"] < 16.0


def test_sdae_tracker_follows_the_obstacles_from_rangefinder_detections(tmp_path):
    s = short("paper_scenario1", duration=12.0)
    res = run_episode(s, EpisodeSettings(seed=1, estimator="sdae", out_dir=tmp_path, record=True,
                                         end_on_collision=False))  # fmt: skip
    assert res.metrics["tracking_rmse_m"] < 0.3
    rows = [r for r in read_csv(tmp_path / "obstacles.csv") if r["est_x"] != ""]
    assert len(rows) > 50
    for r in rows:
        assert float(r["R_xx"]) > 0 and float(r["P_xx"]) > 0
    from sim.recording import recording_summary

    ents = recording_summary(tmp_path / "recording.rrd")["entities"]
    tracks = {p.split("/")[2] for p in ents if p.startswith("world/tracks/")}
    assert tracks
    for tid in tracks:
        for leaf in ("estimate", "covariance", "prediction"):
            assert f"world/tracks/{tid}/{leaf}" in ents


def test_run_episode_expands_a_generator_like_the_cli():
    """``run_episode(load_scenario(...))`` of a generated scenario runs its generated obstacles (issue 8, part 8)."""
    from sim.generate import expand_generator

    s = load_scenario(SCENARIO_DIR / "random_crossing.toml").with_overrides(duration_s=0.3)
    expanded = expand_generator(s, 3)
    assert len(expanded.moving_obstacles) == s.generator.num_obstacles > 0
    assert expand_generator(expanded, 3) == expanded  # expanding twice changes nothing
    direct = run_episode(s, EpisodeSettings(seed=3, estimator="ground-truth", planner="go-to-goal"))
    via = run_episode(expanded, EpisodeSettings(seed=3, estimator="ground-truth", planner="go-to-goal"))
    assert len(direct.ticks[-1].obstacle_xy_m) == s.generator.num_obstacles
    np.testing.assert_array_equal(direct.ticks[-1].obstacle_xy_m, via.ticks[-1].obstacle_xy_m)


def test_an_episode_with_outputs_imports_neither_torch_filterpy_nor_pyplot(tmp_path):
    """Start-up is part of a run's time (issue 6): the sdae episode runs its network in numpy, the tracker's models
    need no filterpy (whose import pulls in scipy.stats) and the picture is drawn on a bare Agg figure."""
    import subprocess
    import sys

    code = (
        "import sys; from sim.episode import EpisodeSettings, run_episode; from sim.scenario import load_scenario;"
        f"s = load_scenario({str(SCENARIO_DIR / 'paper_scenario1.toml')!r}).with_overrides(duration_s=1.0);"
        f"run_episode(s, EpisodeSettings(seed=0, estimator='sdae', out_dir={str(tmp_path)!r}, plot=True));"
        "print(sorted(m for m in ('torch', 'filterpy', 'matplotlib.pyplot') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**__import__("os").environ, "MUJOCO_GL": "disable"})  # fmt: skip
    assert out.stdout.strip().splitlines()[-1] == "[]"
    assert (tmp_path / "episode.png").stat().st_size > 10_000
