"""Regression: on the paper's scenarios and the narrow passage, the MPC with the default predictor (SDAE R,
adaptive Q) reaches the goal without a collision (full episodes: MuJoCo physics, rangefinders, detection,
tracking, planning)."""

from __future__ import annotations

import pytest
from conftest import SCENARIO_DIR

from estimation import DEFAULT_ESTIMATOR
from sim.episode import EpisodeSettings, run_episode
from sim.scenario import load_scenario

SHIPPED = ("paper_scenario1", "paper_scenario2", "paper_scenario3", "narrow_passage")


@pytest.mark.parametrize("name", SHIPPED)
def test_mpc_with_the_default_tracker_reaches_the_goal_without_collision(name):
    scenario = load_scenario(SCENARIO_DIR / f"{name}.toml")
    assert scenario.planner.name == "mpc" and scenario.estimator.name == DEFAULT_ESTIMATOR  # the shipped defaults
    result = run_episode(scenario, EpisodeSettings(seed=scenario.seed, end_on_collision=False))
    m = result.metrics
    assert result.status == "reached", (result.status, m["final_goal_dist_m"])
    assert m["collisions"] == 0 and m["min_clearance_m"] > 0.0
    assert m["planner_statistics"]["solver_failures"] <= 0.05 * m["ticks"]  # a rare failure is a fallback, not a crash
