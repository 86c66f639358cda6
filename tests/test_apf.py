"""The potential-field baseline (Ge & Cui 2002): the field's terms by hand, the closed loop, and its weakness."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.interfaces import PredictedPath
from planning.apf import (
    PotentialFieldPlanner,
    attractive_force,
    goal_factor,
    moving_repulsion,
    obstacle_states,
    static_repulsion,
)
from planning.geometry import StaticBox, StaticCircle, StaticMap
from planning.go_to_goal import GoToGoalPlanner
from planning.interfaces import PlanningProblem, RobotState
from planning.kinematic import constant_velocity_disc, run_kinematic

BASE = dict(start_m=(0.0, 0.0), goal_m=(8.0, 0.0), goal_tolerance_m=0.3, arena_m=(-2.0, 10.0, -4.0, 4.0))
GAP_BOXES = (  # the narrow_passage scenario's boxes: a 1.1 m gap between two walls of closely spaced boxes
    StaticBox((5.0, 1.25), (0.4, 0.7)),
    StaticBox((6.0, 1.45), (0.4, 0.9)),
    StaticBox((7.0, 1.25), (0.4, 0.7)),
    StaticBox((5.0, -1.25), (0.4, 0.7)),
    StaticBox((6.0, -1.45), (0.4, 0.9)),
    StaticBox((7.0, -1.25), (0.4, 0.7)),
)


def _gap_problem(start_y_m: float) -> PlanningProblem:
    return PlanningProblem(
        start_m=(0.0, start_y_m), goal_m=(12.0, 0.0), goal_tolerance_m=0.3, arena_m=(-1.0, 13.0, -4.0, 4.0),
        static_boxes=GAP_BOXES, robot_radius_m=0.23,  # the measurement below was made with a 0.46 m robot
    )  # fmt: skip


def _went_through_gap(poses: np.ndarray) -> bool:
    return bool(np.any((poses[:, 0] > 6.0) & (poses[:, 0] < 7.0) & (np.abs(poses[:, 1]) < 0.55)))


# ---------------------------------------------------------------------------------------------------------------
# the field's terms, checked against hand computations
# ---------------------------------------------------------------------------------------------------------------
def test_attraction_is_conic_far_and_linear_near_the_goal_with_velocity_damping():
    goal = np.array([10.0, 0.0])
    far = attractive_force(np.zeros(2), np.zeros(2), goal, 1.0, 2.0, 0.5)
    np.testing.assert_allclose(far, [1.0, 0.0])
    near = attractive_force(np.array([9.0, 0.0]), np.array([0.0, 0.4]), goal, 1.0, 2.0, 0.5)
    np.testing.assert_allclose(near, [0.5, -0.2])


def test_goal_factor_vanishes_at_the_goal_and_is_one_beyond_its_radius():
    assert goal_factor(0.0, 2.0, 1.0)[0] == 0.0
    assert goal_factor(3.0, 2.0, 1.0) == (1.0, 0.0)
    f, df = goal_factor(1.0, 2.0, 1.0)
    assert f == pytest.approx(0.5) and df == pytest.approx(0.5)


def test_static_repulsion_matches_khatib_for_one_circle():
    smap = StaticMap(None, (StaticCircle((1.0, 0.0), 0.3),))
    force, potential = static_repulsion(smap, np.zeros(2), 0.2, 0.1, 1.0)
    rho = 1.0 - 0.3 - 0.2
    np.testing.assert_allclose(force, [-0.1 * (1 / rho - 1.0) / rho**2, 0.0])
    assert potential == pytest.approx(0.05 * (1 / rho - 1.0) ** 2)
    assert static_repulsion(smap, np.array([-2.0, 0.0]), 0.2, 0.1, 1.0)[1] == 0.0  # beyond the influence


def test_moving_repulsion_only_when_approaching_and_steers_the_passing_side():
    robot_v = np.array([1.0, 0.0])
    ahead = np.array([[2.0, 0.0, 0.0, 0.0, 0.3]])  # still obstacle straight ahead
    force, _ = moving_repulsion(np.zeros(2), robot_v, ahead, 0.2, 0.3, 1.5, 1.0)
    rho_s, rho_m = 2.0 - 0.5, 0.5
    np.testing.assert_allclose(force, [-0.3 / (rho_s - rho_m) ** 2 * 2.0, 0.0])
    receding = np.array([[2.0, 0.0, 1.5, 0.0, 0.3]])
    assert np.all(moving_repulsion(np.zeros(2), robot_v, receding, 0.2, 0.3, 1.5, 1.0)[0] == 0.0)
    # robot passing an obstacle on its left (+y) side: the steering term pushes further to the right (-y)
    beside = np.array([[1.5, 0.4, 0.0, 0.0, 0.3]])
    assert moving_repulsion(np.zeros(2), robot_v, beside, 0.2, 0.3, 1.5, 1.0)[0][1] < 0.0


def test_obstacle_velocity_comes_from_the_first_two_means():
    times = np.array([0.1, 0.2, 0.3])
    means = np.array([[1.0, 2.0], [1.05, 2.0], [1.1, 2.0]])
    pred = PredictedPath(4, times, means, np.tile(0.04 * np.eye(2), (3, 1, 1)), 0.3)
    np.testing.assert_allclose(obstacle_states([pred], 2.0), [[1.0, 2.0, 0.5, 0.0, 0.3 + 2.0 * 0.2]])


# ---------------------------------------------------------------------------------------------------------------
# closed loop (planning.kinematic)
# ---------------------------------------------------------------------------------------------------------------
def test_reaches_the_goal_in_an_empty_arena_near_the_straight_line_time():
    result = run_kinematic(PotentialFieldPlanner(), PlanningProblem(**BASE), duration_s=30.0)
    assert result.status == "reached"
    assert len(result.commands) * 0.1 < 8.0 / 1.0 + 2.5  # straight line at full speed plus the ramps
    assert np.abs(result.poses[:, 1]).max() < 0.05


def test_reaches_the_goal_around_a_static_block_by_escaping_its_local_minimum():
    pb = PlanningProblem(**BASE, static_boxes=(StaticBox((4.0, 0.2), (0.6, 1.0)),))
    planner = PotentialFieldPlanner()
    result = run_kinematic(planner, pb, duration_s=40.0)
    assert result.status == "reached" and result.min_clearance_m > 0.1
    assert planner.statistics()["escapes"] >= 1
    # the same field without the escape stays in front of the block: the classical local minimum
    stuck = run_kinematic(PotentialFieldPlanner(escape=False), pb, duration_s=20.0)
    assert stuck.status == "timeout" and stuck.poses[-1, 0] < 3.4


@pytest.mark.parametrize("start_y_m, speed_mps", [(-1.35, 0.3), (-2.2, 0.5), (1.75, -0.4)])
def test_gets_past_a_slow_crossing_obstacle(start_y_m, speed_mps):
    """Crossings timed to hit the robot at x = 4 m if it drove straight on (the obstacle-blind go-to-goal does)."""
    pb = PlanningProblem(**BASE)
    disc = constant_velocity_disc((4.0, start_y_m), (0.0, speed_mps), 0.3)
    assert run_kinematic(GoToGoalPlanner(), pb, [disc], duration_s=30.0).status == "collision"
    result = run_kinematic(PotentialFieldPlanner(), pb, [disc], duration_s=30.0)
    assert result.status == "reached"
    assert result.min_clearance_m > 0.3


def test_gnron_goal_between_two_posts_is_reached_only_with_the_goal_factor():
    """Ge & Cui's fix: the goal sits in a 0.9 m doorway between two posts, inside their repulsion."""
    posts = (StaticCircle((8.0, 0.75), 0.3), StaticCircle((8.0, -0.75), 0.3))
    pb = PlanningProblem(**BASE, static_circles=posts)
    fixed = run_kinematic(PotentialFieldPlanner(), pb, duration_s=20.0)
    assert fixed.status == "reached" and fixed.min_clearance_m > 0.15
    plain = run_kinematic(PotentialFieldPlanner(goal_factor_radius_m=1e-9), pb, duration_s=20.0)
    assert plain.status == "timeout"
    assert np.hypot(*(plain.poses[-1, :2] - pb.goal_m)) > 0.5  # held off by the posts' repulsion


def test_narrow_gap_what_happens():
    """The paper (Table 4) says APF fails among closely spaced obstacles. Measured here, 1.1 m gap, 0.46 m robot:

    - with the default repulsion (eta_s = 0.1, reach 0.8 m) the robot starting 0.3 m off the gap's centre line
      drives through the gap (minimum clearance about 0.19 m); from 1 m beside the centre line it is held in
      front of the boxes, and after two random-walk escapes goes around the outside of the box walls instead;
    - with a repulsion three times stronger (eta_s = 0.3: more clearance elsewhere) it never enters the gap and
      ends trapped against the boxes' outer faces; the random walks do not get it out within 40 s.
    So the weakness is real but a matter of tuning: the field cannot both keep a large clearance and pass a gap
    narrower than twice that clearance plus the robot.
    """
    default = run_kinematic(PotentialFieldPlanner(), _gap_problem(0.3), duration_s=40.0)
    assert default.status == "reached" and default.min_clearance_m > 0.1
    assert _went_through_gap(default.poses)
    beside = run_kinematic(PotentialFieldPlanner(), _gap_problem(-1.0), duration_s=40.0)
    assert beside.status == "reached" and not _went_through_gap(beside.poses)
    strong = run_kinematic(PotentialFieldPlanner(static_gain=0.3), _gap_problem(0.3), duration_s=40.0)
    assert strong.status == "timeout"
    assert not _went_through_gap(strong.poses)


def test_same_inputs_same_outputs():
    pb = PlanningProblem(**BASE, static_boxes=(StaticBox((4.0, 0.2), (0.6, 1.0)),), seed=7)
    a = run_kinematic(PotentialFieldPlanner(), pb, duration_s=20.0)
    b = run_kinematic(PotentialFieldPlanner(), pb, duration_s=20.0)
    np.testing.assert_array_equal(a.poses, b.poses)


def test_invalid_state_brakes_with_a_fallback_event():
    planner = PotentialFieldPlanner()
    planner.reset(PlanningProblem(**BASE))
    cmd = planner.step(0.0, RobotState(0.0, float("inf"), 0.0, 0.0, 0.0), [])
    assert cmd.status == "fallback" and cmd.v_mps == 0.0 and cmd.omega_radps == 0.0 and cmd.events
