"""Planning in the episode: planner metrics and counts, contact counting, robot.csv columns, recording and plot."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
from conftest import SCENARIO_DIR

from planning.go_to_goal import GoToGoalPlanner
from planning.interfaces import stop_command
from planning.registry import register_planner
from sim.episode import EpisodeSettings, contact_metrics, run_episode
from sim.outputs import ROBOT_COLUMNS
from sim.recording import circle_strip, format_recording_summary, recording_summary
from sim.records import contact_onsets
from sim.scenario import load_scenario

FALLBACK_TICKS = (4, 9)
WAITING_TICKS = (12, 13, 14)
REPLAN_TICKS = (0, 6, 15)
NUM_TICKS = 26  # 2.5 s at 0.1 s
STATISTICS = {"solver_failures": 2, "late_solves": 1}
DISC_MARGIN_M = 0.5


class ScriptedPlanner(GoToGoalPlanner):
    """Go-to-goal with fallbacks, waits and re-plans at known ticks, a global path and the avoided discs."""

    def reset(self, problem):
        super().reset(problem)
        self.version = 0

    def step(self, t_s, robot, predictions):
        k = int(round(t_s / self.problem.control_period_s))
        if k in FALLBACK_TICKS:
            return stop_command("fallback", (f"fallback: scripted solver failure at tick {k}",))
        if k in WAITING_TICKS:
            return stop_command("waiting", (f"waiting at tick {k}",) if k == WAITING_TICKS[0] else ())
        cmd = super().step(t_s, robot, predictions)
        events = ()
        if k in REPLAN_TICKS:
            self.version += 1
            events = (f"re-planned at tick {k}: path {self.version}",)
        goal = np.array(self.problem.goal_m)
        start = np.array(self.problem.start_m)
        middle = 0.5 * (start + goal) + [0.0, 0.5 * self.version]
        discs = np.array([[*p.means_m[0], p.radius_m + DISC_MARGIN_M] for p in predictions]).reshape(-1, 3)
        return dataclasses.replace(
            cmd, events=events, replanned=k in REPLAN_TICKS, global_path_m=np.array([start, middle, goal]),
            obstacle_discs_m=discs,
        )  # fmt: skip

    def statistics(self):
        return dict(STATISTICS)


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def scripted(tmp_path_factory):
    register_planner("test-scripted", ScriptedPlanner)
    out = tmp_path_factory.mktemp("scripted")
    s = load_scenario(SCENARIO_DIR / "paper_scenario1.toml").with_overrides(duration_s=2.5)
    settings = EpisodeSettings(seed=1, planner="test-scripted", estimator="ground-truth", out_dir=out, record=True,
                               plot=True, end_on_collision=False)  # fmt: skip
    return run_episode(s, settings), out


def test_contact_counting_on_a_synthetic_sequence():
    clearance = np.array([np.inf, 0.5, -0.1, -0.2, 0.3, np.nan, -0.05, 0.1, -0.01, -0.02])
    times = 0.1 * np.arange(len(clearance))
    np.testing.assert_array_equal(np.flatnonzero(contact_onsets(clearance)), [2, 6, 8])
    m = contact_metrics(times, clearance, 0.1)
    assert m["collisions"] == 3
    assert m["first_collision_s"] == pytest.approx(0.2)
    assert m["time_in_contact_s"] == pytest.approx(0.5)
    assert contact_metrics(times, np.abs(clearance), 0.1) == {
        "collisions": 0, "first_collision_s": None, "time_in_contact_s": 0.0
    }  # fmt: skip
    assert contact_onsets(np.array([-1.0]))[0]  # a contact from the first tick counts


def test_scripted_planner_counts_in_the_metrics(scripted):
    res, out = scripted
    assert res.status == "timeout" and len(res.ticks) == NUM_TICKS
    m = res.metrics
    assert m["fallbacks"] == len(FALLBACK_TICKS)
    assert m["waiting_ticks"] == len(WAITING_TICKS)
    assert m["replans"] == len(REPLAN_TICKS)
    assert m["planner_statistics"] == STATISTICS
    planner_ms = [r.planner_ms for r in res.ticks]
    assert m["planner_ms_max"] == pytest.approx(max(planner_ms))
    assert m["planner_ms_median"] <= m["planner_ms_p95"] <= m["planner_ms_max"]
    assert m["planner_total_s"] == pytest.approx(1e-3 * sum(planner_ms))
    assert m["compute_total_s"] > m["planner_total_s"] > 0.0
    assert m["collisions"] == 0 and m["first_collision_s"] is None and m["time_in_contact_s"] == 0.0
    assert m["reached_goal"] is False and m["time_to_goal_s"] is None
    summary = json.loads((out / "episode.json").read_text())["metrics"]
    for key in ("reached_goal", "collisions", "first_collision_s", "time_in_contact_s", "min_clearance_m",
                "path_length_m", "time_to_goal_s", "planner_ms_median", "planner_ms_p95", "planner_ms_max",
                "planner_total_s", "compute_total_s", "fallbacks", "waiting_ticks", "replans"):  # fmt: skip
        assert key in summary, key
    assert summary["planner_statistics"] == STATISTICS


def test_robot_csv_has_the_command_status_and_replan_columns(scripted):
    res, out = scripted
    rows = _read_csv(out / "robot.csv")
    assert tuple(rows[0]) == ROBOT_COLUMNS
    assert {"cmd_v", "cmd_omega", "planner_status", "replanned"} <= set(ROBOT_COLUMNS)
    for k, (row, rec) in enumerate(zip(rows, res.ticks, strict=True)):
        expected = "fallback" if k in FALLBACK_TICKS else "waiting" if k in WAITING_TICKS else "ok"
        assert row["planner_status"] == expected
        assert row["replanned"] == ("1" if k in REPLAN_TICKS else "0")
        assert float(row["cmd_v"]) == pytest.approx(rec.command[0], abs=1e-5)
        assert float(row["cmd_omega"]) == pytest.approx(rec.command[1], abs=1e-5)
        if expected != "ok":
            assert float(row["cmd_v"]) == 0.0
    assert max(float(r["cmd_v"]) for r in rows) > 0.5


def test_recording_has_plans_discs_and_events(scripted):
    res, out = scripted
    summary = recording_summary(out / "recording.rrd")
    ents = summary["entities"]
    assert ents["world/plan"]["rows"] == NUM_TICKS
    assert ents["world/plan/obstacle_discs"]["rows"] == NUM_TICKS
    # a command without a global path (fallback, waiting) leaves the last one; a row only when it changes
    assert ents["world/plan/global"]["rows"] == len(REPLAN_TICKS)
    assert "TextLog" in summary["blueprint_views"]
    planner = [e for e in summary["events"] if e["entity"] == "events/planner"]
    assert [(e["tick"], e["level"]) for e in planner] == sorted(
        [(k, "WARN") for k in FALLBACK_TICKS] + [(k, "INFO") for k in REPLAN_TICKS] + [(WAITING_TICKS[0], "INFO")]
    )
    assert all(e["t_s"] == pytest.approx(0.1 * e["tick"]) for e in planner)
    assert planner[0]["text"] == "re-planned at tick 0: path 1"
    episode = [e for e in summary["events"] if e["entity"] == "events/episode"]
    assert len(episode) == 1 and episode[0]["tick"] == NUM_TICKS - 1 and "timeout" in episode[0]["text"]
    assert "fallback: scripted solver failure at tick 4" in format_recording_summary(summary)


def test_recorded_discs_are_the_planner_discs(scripted):
    from sim.recording import entity_rows

    res, out = scripted
    rows = entity_rows(out / "recording.rrd", "world/plan/obstacle_discs", "LineStrips3D:strips")
    k = 2
    discs = res.ticks[k].obstacle_discs_m
    assert len(discs) == 3 and len(rows[k]) == 3
    for (x, y, r), strip in zip(discs, rows[k], strict=True):
        np.testing.assert_allclose(np.array(strip)[:, :2], circle_strip(np.array([x, y]), r), atol=1e-4)
    assert rows[FALLBACK_TICKS[0]] == []  # the fallback avoided nothing


def test_plot_draws_the_plans(scripted):
    from sim.plots import distinct_global_paths

    res, out = scripted
    assert (out / "episode.png").stat().st_size > 10_000
    paths = distinct_global_paths(res.ticks)
    assert len(paths) == len(REPLAN_TICKS)
    assert [p[1, 1] for p in paths] == pytest.approx([5.0 + 0.5 * v for v in (1, 2, 3)])


def test_repeated_contacts_are_counted_and_logged(tmp_path):
    """Go-to-goal drives into the crossing obstacle of scenario 3; without stopping, every contact counts."""
    s = load_scenario(SCENARIO_DIR / "paper_scenario3.toml").with_overrides(duration_s=9.0)
    settings = EpisodeSettings(seed=0, planner="go-to-goal", out_dir=tmp_path, record=True, end_on_collision=False)
    res = run_episode(s, settings)
    m = res.metrics
    clearance = np.array([float(r["min_clearance"]) for r in _read_csv(tmp_path / "robot.csv")])
    onsets = np.flatnonzero(contact_onsets(clearance))
    assert m["collisions"] == len(onsets) >= 1
    assert m["first_collision_s"] == pytest.approx(res.ticks[onsets[0]].t_s)
    assert m["time_in_contact_s"] == pytest.approx(0.1 * np.count_nonzero(clearance < 0))
    assert m["min_clearance_m"] < 0 and m["collided"] is True
    events = recording_summary(tmp_path / "recording.rrd")["events"]
    collisions = [e for e in events if e["text"].startswith("collision at")]
    assert len(collisions) == m["collisions"] and collisions[0]["level"] == "ERROR"
    assert collisions[0]["tick"] == onsets[0]
    assert f"t = {m['first_collision_s']:.2f} s" in collisions[0]["text"]
    assert "timeout" in events[-1]["text"]


def test_stopping_at_a_collision_and_ctrl_c_are_logged(tmp_path):
    class Interrupting(GoToGoalPlanner):
        def step(self, t_s, robot, predictions):
            if t_s > 0.45:
                raise KeyboardInterrupt
            return super().step(t_s, robot, predictions)

    s = load_scenario(SCENARIO_DIR / "paper_scenario3.toml").with_overrides(duration_s=9.0)
    res = run_episode(s, EpisodeSettings(seed=0, planner="go-to-goal", out_dir=tmp_path / "c", record=True))
    assert res.status == "collision" and res.metrics["collisions"] == 1
    events = recording_summary(tmp_path / "c" / "recording.rrd")["events"]
    texts = [e["text"] for e in events if e["entity"] == "events/episode"]
    assert texts[0].startswith("collision at") and texts[-1].startswith("episode ends: collision")
    register_planner("test-interrupt-rec", Interrupting)
    res = run_episode(s, EpisodeSettings(seed=0, planner="test-interrupt-rec", out_dir=tmp_path / "i", record=True))
    assert res.status == "interrupted"
    (event,) = [
        e for e in recording_summary(tmp_path / "i" / "recording.rrd")["events"] if e["entity"] == "events/episode"
    ]
    assert event["level"] == "WARN" and "interrupted" in event["text"] and event["tick"] == len(res.ticks) - 1
