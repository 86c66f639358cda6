"""The collision shield: clear commands pass, commands into an obstacle are replaced by the safest grid command."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.interfaces import PredictedPath
from planning.geometry import StaticBox, StaticMap
from planning.interfaces import PlanningProblem
from planning.kinematic import MovingDisc, constant_velocity_disc, run_kinematic
from planning.mpc import MpcPlanner, MpcSettings
from planning.shield import CommandShield, ShieldSettings, ramp_inputs, unicycle_rollouts
from planning.unicycle import exact_step

ARENA = (-5.0, 5.0, -5.0, 5.0)
DT = 0.1


def make_shield(static_map: StaticMap | None = None, **settings) -> CommandShield:
    return CommandShield(
        static_map or StaticMap(ARENA), 0.265, (-0.2, 1.0), 2.0, 1.5, 6.0, DT, 1.17, 0.33, ShieldSettings(**settings)
    )


def still_obstacle(xy, radius=0.3, steps=20) -> PredictedPath:
    times = DT * np.arange(1, steps + 1)
    return PredictedPath(0, times, np.tile(xy, (steps, 1)), np.zeros((steps, 2, 2)), radius)


def moving_obstacle(start, velocity, radius=0.3, steps=20) -> PredictedPath:
    times = DT * np.arange(1, steps + 1)
    means = np.asarray(start) + times[:, None] * np.asarray(velocity)
    return PredictedPath(0, times, means, np.zeros((steps, 2, 2)), radius)


def test_rollouts_match_the_unicycle_model():
    inputs = ramp_inputs(np.array([0.2, 0.0]), np.array([[1.0, 1.5], [-0.2, -2.0]]), 15, 0.15, 0.6)
    assert np.all(np.abs(np.diff(inputs, axis=1)[..., 0]) <= 0.15 + 1e-12)
    xy = unicycle_rollouts(np.array([1.0, -1.0, 0.3]), inputs, DT)
    for c in range(2):
        x = np.array([1.0, -1.0, 0.3])
        for k in range(15):
            x = exact_step(x, inputs[c, k], DT)
            np.testing.assert_allclose(xy[c, k], x[:2], atol=1e-9)


def test_a_clear_command_passes_unchanged():
    verdict = make_shield().check(np.zeros(3), np.array([0.5, 0.0]), np.array([0.6, 0.1]), [still_obstacle([0.0, 3.0])])
    assert not verdict.overridden and np.isinf(verdict.first_contact_s)
    np.testing.assert_allclose(verdict.command, [0.6, 0.1])


def test_driving_into_a_standing_obstacle_is_replaced_by_a_command_that_keeps_clear():
    shield = make_shield()
    obstacle = still_obstacle([1.2, 0.0])
    verdict = shield.check(np.zeros(3), np.array([0.8, 0.0]), np.array([1.0, 0.0]), [obstacle])
    assert verdict.overridden and verdict.first_contact_s < 1.0
    assert verdict.chosen_contact_s > verdict.first_contact_s + shield.settings.override_lead_s
    assert verdict.command[0] < 0.8  # slows down (within the acceleration limit) instead of going on
    assert abs(verdict.command[0] - 0.8) <= 1.5 * DT + 1e-9


def test_an_obstacle_coming_at_a_standing_robot_makes_it_move_out_of_the_way():
    obstacle = moving_obstacle([0.0, 1.5], [0.0, -0.8])  # from the left, across the robot's heading
    verdict = make_shield().check(np.zeros(3), np.zeros(2), np.zeros(2), [obstacle])
    assert verdict.overridden and verdict.first_contact_s < 1.5
    assert np.isinf(verdict.chosen_contact_s) and verdict.min_gap_m >= 0.0
    assert verdict.command[0] > 0.0  # drives on, out of the obstacle's way (backing off is slower)


def test_walls_and_blocks_count_as_contact():
    block = StaticBox((1.0, 0.0), (0.2, 1.0), 0.0)
    shield = make_shield(StaticMap(ARENA, (), (block,)))
    verdict = shield.check(np.zeros(3), np.array([0.8, 0.0]), np.array([1.0, 0.0]), [])
    assert verdict.overridden and verdict.first_contact_s < 1.0


def test_the_intended_plan_is_checked_instead_of_its_first_input_when_given():
    shield = make_shield()
    obstacle = still_obstacle([1.2, 0.0])
    detour = np.column_stack([np.linspace(0.1, 2.0, 20), np.linspace(0.05, 1.0, 20) ** 0.5 * 1.2])
    verdict = shield.check(np.zeros(3), np.array([0.8, 0.0]), np.array([0.8, 0.0]), [obstacle], detour)
    assert not verdict.overridden  # the plan turns away in time, holding its first input would not


def test_grid_commands_respect_the_wheel_limit():
    shield = make_shield()
    rim = np.abs(shield.targets[:, 0]) + 0.165 * np.abs(shield.targets[:, 1])
    assert np.all(rim <= 1.17 + 1e-9)
    assert [0.0, 0.0] in shield.targets.tolist()


@pytest.mark.parametrize("field, value", [("horizon_s", 0.0), ("speeds", 1), ("turn_rates", 2), ("clearance_m", -1)])
def test_settings_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        ShieldSettings(**{field: value})
    with pytest.raises(ValueError, match="shield"):
        MpcSettings(shield="yes")


class _AlwaysFailing:
    """A solver whose every call fails: the MPC can only replay and brake, the shield has to keep it clear."""

    def __init__(self, solver) -> None:
        self.solver = solver

    def __call__(self, **kwargs):
        sol = dict(self.solver(**kwargs))
        sol["x"] = sol["x"] * np.nan
        return sol

    def stats(self):
        return {"return_status": "Infeasible_Problem_Detected"}


def _crossing_run(shield: bool):
    problem = PlanningProblem(start_m=(0.0, 0.0), goal_m=(4.0, 0.0), goal_tolerance_m=0.3, arena_m=ARENA)
    mpc = MpcPlanner(MpcSettings(shield=shield, max_plan_reuse=100))
    mpc.reset(problem)
    warm = run_kinematic(mpc, problem, duration_s=0.5)  # a good plan to replay, straight at the goal
    assert warm.status == "timeout"
    mpc._ocp.solver = _AlwaysFailing(mpc._ocp.solver)
    disc: MovingDisc = constant_velocity_disc((2.0, 0.0), (0.0, 0.0), 0.3)
    reset = mpc.reset
    mpc.reset = lambda _p: None  # keep the warm plan and the failing solver across run_kinematic's reset
    try:
        return run_kinematic(mpc, problem, (disc,), duration_s=6.0), mpc.statistics()
    finally:
        mpc.reset = reset


def test_the_shield_keeps_a_replaying_mpc_out_of_a_standing_obstacle():
    unshielded, _ = _crossing_run(shield=False)
    shielded, stats = _crossing_run(shield=True)
    assert unshielded.status == "collision"  # replaying the old plan drives straight into it
    assert shielded.status != "collision" and shielded.min_clearance_m > 0.0
    assert stats["shield_overrides"] > 0
    assert any("shield" in e for c in shielded.commands for e in c.events)
