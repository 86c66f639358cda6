"""The MPC planner: reaching, clearance, static obstacles, chance margins, fallbacks and bounded problem size."""

from __future__ import annotations

import signal

import numpy as np
import pytest

from estimation.interfaces import PredictedPath, TrackEstimate, constant_velocity_prediction
from planning.geometry import StaticBox, StaticCircle
from planning.interfaces import PlanningProblem, RobotState
from planning.interrupts import deferred_interrupts
from planning.kinematic import constant_velocity_disc, run_kinematic
from planning.mpc import MpcPlanner, MpcSettings, chance_margin_m
from planning.registry import make_planner

ARENA = (-2.0, 10.0, -4.0, 4.0)
EMPTY = PlanningProblem(start_m=(0.0, 0.0), goal_m=(8.0, 0.0), goal_tolerance_m=0.3, arena_m=ARENA)


@pytest.fixture(scope="module")
def mpc() -> MpcPlanner:
    return MpcPlanner()  # built once, reused across problems like across episodes


def test_reaches_the_goal_in_an_empty_arena_at_speed(mpc):
    result = run_kinematic(mpc, EMPTY, duration_s=20.0)
    assert result.status == "reached"
    assert result.path_length_m < 8.0 * 1.05
    assert len(result.commands) * EMPTY.control_period_s < 8.0 / EMPTY.max_speed_mps + 3.0  # no dawdling
    stats = mpc.statistics()
    assert stats["solver_failures"] == 0 and stats["fallbacks"] == 0 and stats["solves"] == len(result.commands)
    assert all(c.planned_path_m.shape == (mpc.horizon_steps + 1, 2) for c in result.commands)
    v = np.array([c.v_mps for c in result.commands])
    dv = np.diff(np.concatenate([[0.0], v]))
    assert np.all(np.abs(dv) <= mpc.settings.max_accel_mps2 * EMPTY.control_period_s + 1e-6)  # acceleration limit


def test_never_enters_static_obstacles(mpc):
    pb = PlanningProblem(
        start_m=(0.0, 0.0), goal_m=(8.0, 0.0), goal_tolerance_m=0.3, arena_m=ARENA,
        static_boxes=(StaticBox((3.0, 0.0), (0.5, 1.5), 0.3),), static_circles=(StaticCircle((6.0, -0.3), 0.6),),
    )  # fmt: skip
    result = run_kinematic(mpc, pb, duration_s=30.0)
    assert result.status == "reached"
    smap = pb.static_map()
    assert np.min(smap.signed_distance(result.poses[:, :2])) > pb.robot_radius_m  # never touched, walls included


@pytest.mark.parametrize(
    ("start", "velocity"),
    [((4.0, -3.5), (0.0, 0.7)), ((8.5, 0.05), (-0.6, 0.0)), ((0.5, 3.0), (0.5, -0.5))],
    ids=["crossing", "head-on", "diagonal"],
)
def test_keeps_its_clearance_from_a_moving_obstacle(mpc, start, velocity):
    disc = constant_velocity_disc(start, velocity, 0.35)
    result = run_kinematic(mpc, EMPTY, [disc], duration_s=30.0, stop_on_collision=False)
    assert result.status == "reached"
    assert result.min_clearance_m > 0.5 * mpc.settings.safety_margin_m  # the margin, less the discretisation


class _FailingSolver:
    """Wraps a CasADi solver; the calls listed in ``fail_calls`` return NaN and report a failure."""

    def __init__(self, solver, fail_calls: set[int]) -> None:
        self.solver, self.fail_calls, self.calls, self._failed = solver, fail_calls, 0, False

    def __call__(self, **kwargs):
        self.calls += 1
        sol = self.solver(**kwargs)
        self._failed = self.calls in self.fail_calls
        if self._failed:
            sol = dict(sol)
            sol["x"] = sol["x"] * np.nan
        return sol

    def stats(self):
        return {"return_status": "Infeasible_Problem_Detected"} if self._failed else self.solver.stats()


def test_an_injected_failed_solve_takes_the_fallback_and_the_episode_goes_on():
    # without the shield there is no second start from a sampled command: every injected failure is a fallback
    mpc = MpcPlanner(MpcSettings(max_plan_reuse=2, shield=False))
    mpc.reset(EMPTY)
    mpc._ocp.solver = _FailingSolver(mpc._ocp.solver, fail_calls={10, 30, 31, 32, 33})
    result = run_kinematic(mpc, EMPTY, duration_s=25.0)
    assert result.status == "reached"
    statuses = [c.status for c in result.commands]
    assert statuses[9] == "fallback" and statuses[29:33] == ["fallback"] * 4
    assert "replaying the previous plan" in result.commands[9].events[0]
    assert "braking" in result.commands[31].events[0]  # two replays allowed, then brake
    assert "Infeasible_Problem_Detected" in result.commands[9].events[0]
    stats = mpc.statistics()
    assert stats["solver_failures"] == 5 and stats["fallbacks"] == 5 and stats["brakes"] == 2


class _InterruptedSolver:
    """Wraps a CasADi solver the way IPOPT meets a Ctrl-C: the KeyboardInterrupt is caught inside, a failure returned.

    The Ctrl-C arrives during the call (``signal.raise_signal``); Python runs its handler at the next bytecode,
    still inside the call, where the default handler's KeyboardInterrupt is swallowed as CasADi's IPOPT interface
    swallows it (status ``NonIpopt_Exception_Thrown``). A handler that only counts lets the solve finish.
    """

    def __init__(self, solver) -> None:
        self.solver, self.finished, self._swallowed = solver, 0, False

    def __call__(self, **kwargs):
        try:
            signal.raise_signal(signal.SIGINT)
            sum(range(1000))  # bytecodes for the handler to run in
        except KeyboardInterrupt:
            self._swallowed = True
            return {k: v * np.nan if k == "x" else v for k, v in self.solver(**kwargs).items()}
        sol = self.solver(**kwargs)
        self.finished += 1
        return sol

    def stats(self):
        return {"return_status": "NonIpopt_Exception_Thrown"} if self._swallowed else self.solver.stats()


@pytest.mark.usefixtures("ctrl_c_handled")
def test_a_ctrl_c_inside_a_solve_is_raised_once_the_solver_returns():
    mpc = MpcPlanner()
    mpc.reset(EMPTY)
    mpc._ocp.solver = _InterruptedSolver(mpc._ocp.solver)
    with pytest.raises(KeyboardInterrupt):
        mpc.step(0.0, RobotState(0.0, 0.0, 0.0, 0.0, 0.0), [])
    assert mpc._ocp.solver.finished == 1  # the solve ran to its end, then the Ctrl-C was raised
    assert mpc.statistics()["solver_failures"] == 0


@pytest.mark.usefixtures("ctrl_c_handled")
def test_inside_a_block_that_defers_interrupts_the_solve_counts_the_ctrl_c_and_goes_on():
    """The episode loop defers Ctrl-C to the end of its tick: a solve inside it neither raises nor fails."""
    mpc = MpcPlanner()
    mpc.reset(EMPTY)
    mpc._ocp.solver = _InterruptedSolver(mpc._ocp.solver)
    with deferred_interrupts() as interrupted:
        cmd = mpc.step(0.0, RobotState(0.0, 0.0, 0.0, 0.0, 0.0), [])
    assert interrupted.count == 1 and cmd.status == "ok" and mpc.statistics()["solver_failures"] == 0


def test_a_late_solve_is_a_fallback():
    mpc = MpcPlanner(MpcSettings(max_solve_ms=1e-3))
    mpc.reset(EMPTY)
    cmd = mpc.step(0.0, RobotState(0.0, 0.0, 0.0, 0.0, 0.0), [])
    assert cmd.status == "fallback" and "late solve" in cmd.events[0] and cmd.v_mps == 0.0
    assert mpc.statistics()["late_solves"] == 1


def test_problem_size_is_bounded_however_many_obstacles(mpc):
    rng = np.random.default_rng(3)
    mpc.reset(EMPTY)
    k = mpc.horizon_steps
    times = 0.1 * np.arange(1, k + 1)
    preds = [
        PredictedPath(i, times, np.tile(rng.uniform([1.0, -3.0], [7.0, 3.0]), (k, 1)), np.zeros((k, 2, 2)), 0.3)
        for i in range(32)
    ]
    cmd = mpc.step(0.0, RobotState(0.0, 0.0, 0.0, 0.0, 0.0), preds)
    assert np.isfinite(cmd.v_mps)
    assert len(cmd.obstacle_discs_m) == mpc.settings.max_obstacles * k
    assert mpc.statistics()["max_obstacles_in_problem"] == mpc.settings.max_obstacles


def test_far_obstacles_stay_out_of_the_problem(mpc):
    mpc.reset(EMPTY)
    k = mpc.horizon_steps
    far = PredictedPath(0, 0.1 * np.arange(1, k + 1), np.tile([9.5, 3.5], (k, 1)), np.zeros((k, 2, 2)), 0.3)
    cmd = mpc.step(0.0, RobotState(0.0, 0.0, 0.0, 0.0, 0.0), [far])
    assert cmd.obstacle_discs_m is None


def test_chance_margin_matches_monte_carlo():
    """P(the obstacle centre lies more than the margin beyond its mean along any direction) <= risk."""
    rng = np.random.default_rng(0)
    cov = np.array([[0.04, 0.015], [0.015, 0.01]])
    margin = float(chance_margin_m(cov, risk=0.05, cap_m=10.0))
    lam, vec = np.linalg.eigh(cov)
    samples = rng.multivariate_normal(np.zeros(2), cov, 200_000)
    worst = samples @ vec[:, 1]  # the direction of the largest spread
    assert np.mean(worst > margin) == pytest.approx(0.05, abs=0.003)
    other = samples @ np.array([1.0, 0.0])
    assert np.mean(other > margin) < 0.05
    assert chance_margin_m(cov * 100, 0.05, 0.4) == pytest.approx(0.4)  # capped
    assert chance_margin_m(np.zeros((2, 2)), 0.05, 0.4) == 0.0


def test_settings_are_validated():
    with pytest.raises(ValueError, match=r"risk=0\.7 \(must be in \(0, 0\.5\)\)"):
        MpcSettings(risk=0.7)
    with pytest.raises(ValueError, match=r"horizon_steps=1 \(must be >= 2\)"):
        MpcSettings(horizon_steps=1)
    with pytest.raises(ValueError, match=r"solver='snopt' \(must be one of ipopt, fatrop\)"):
        MpcSettings(solver="snopt")  # unknown: the error lists what is offered
    with pytest.raises(ValueError, match=r"nlp_scaling='equilibration' \(must be one of gradient-based, none\)"):
        MpcSettings(nlp_scaling="equilibration")  # an IPOPT value this planner does not offer
    assert MpcPlanner(settings={"horizon_steps": 15}).horizon_steps == 15
    assert make_planner("mpc", horizon_steps=12, risk=0.1).settings.risk == 0.1  # a scenario's [planner] table
    with pytest.raises(ValueError, match="risky"):
        make_planner("mpc", risky=0.1)
    with pytest.raises(ValueError, match="planner 'prm'.*lookahead"):  # any planner: an unknown key names itself
        make_planner("prm", lookahead=0.5)


@pytest.mark.parametrize("ahead_m", [0.8, 1.0])
def test_a_cold_start_into_a_standing_obstacle_takes_a_sampled_way_round(ahead_m):
    problem = PlanningProblem(start_m=(0.0, 0.0), goal_m=(6.0, 0.0), goal_tolerance_m=0.3, arena_m=(-2, 8, -3, 3))
    times = 0.1 * np.arange(1, 21)
    pred = PredictedPath(0, times, np.tile([ahead_m, 0.0], (20, 1)), np.zeros((20, 2, 2)), 0.3)
    core_m = 0.3 + problem.robot_radius_m
    mpc = MpcPlanner()
    mpc.reset(problem)
    cmd = mpc.step(0.0, RobotState(0.0, 0.0, 0.0, 0.0, 0.0), [pred])
    assert cmd.status == "ok" and any("sampled way round" in e for e in cmd.events)
    assert np.hypot(*(cmd.planned_path_m - [ahead_m, 0.0]).T).min() >= core_m
    assert mpc.statistics()["escapes"] == 1


def test_a_failed_solve_rescued_by_the_second_start_is_no_fallback():
    mpc = MpcPlanner()
    mpc.reset(EMPTY)
    mpc._ocp.solver = _FailingSolver(mpc._ocp.solver, fail_calls={10})
    result = run_kinematic(mpc, EMPTY, duration_s=25.0)
    assert result.status == "reached"
    assert result.commands[9].status == "ok" and "the warm start's solve failed" in result.commands[9].events[0]
    stats = mpc.statistics()
    assert stats["solver_failures"] == 1 and stats["escapes"] == 1 and stats["fallbacks"] == 0


def test_statistics_before_the_first_reset_are_empty():
    assert MpcPlanner().statistics() == {}


def test_a_step_longer_than_the_control_period_sees_the_obstacle_where_it_will_be():
    # a 0.2 s step: 20 stages cover 4 s, so the planner asks for 40 predictions of 0.1 s and reads every second one
    mpc = MpcPlanner(MpcSettings(step_s=0.2))
    mpc.reset(EMPTY)
    assert mpc.horizon_steps == 40
    start, vel = np.array([3.0, 2.0]), np.array([0.0, -0.5])
    track = TrackEstimate(1, start, vel, np.zeros((4, 4)), np.zeros((2, 2)), 0.3)
    pred = constant_velocity_prediction(track, mpc.horizon_steps, EMPTY.control_period_s, 0.0)
    cmd = mpc.step(0.0, RobotState(0.0, 0.0, 0.0, 0.0, 0.0), [pred])
    discs = cmd.obstacle_discs_m.reshape(-1, 20, 3)[0]
    expected = start + vel * 0.2 * np.arange(1, 21)[:, None]
    np.testing.assert_allclose(discs[:, :2], expected, atol=1e-9)


def test_the_static_margin_is_separate_from_the_moving_obstacles_margin():
    """A wide margin for moving obstacles does not close a gap between blocks that the static margin leaves open.

    The only way to the goal is a 0.9 m gap: 0.185 m of room on each side of the robot. With a 0.6 m margin for
    moving obstacles and a 0.1 m static margin the robot drives through without softening a static constraint;
    with the 0.6 m margin for the blocks too, it stops in front of the gap (the static slack is too dear).
    """
    half_gap, hy = 0.45, 1.9  # boxes from y = +-0.45 m to the walls at +-4 m
    boxes = (StaticBox((4.0, half_gap + hy), (0.3, hy)), StaticBox((4.0, -half_gap - hy), (0.3, hy)))
    pb = PlanningProblem(start_m=(0.0, 0.0), goal_m=(8.0, 0.0), goal_tolerance_m=0.3, arena_m=ARENA,
                         static_boxes=boxes)  # fmt: skip
    narrow = MpcPlanner(MpcSettings(safety_margin_m=0.6, static_margin_m=0.1))
    result = run_kinematic(narrow, pb, duration_s=30.0)
    assert result.status == "reached"
    assert narrow.statistics()["max_static_slack_m"] < 0.01
    assert np.min(pb.static_map().signed_distance(result.poses[:, :2])) > pb.robot_radius_m + 0.05
    wide = MpcPlanner(MpcSettings(safety_margin_m=0.6, static_margin_m=0.6))
    blocked = run_kinematic(wide, pb, duration_s=20.0)  # 0.6 m asked, 0.185 m there
    assert blocked.status == "timeout" and blocked.poses[-1, 0] < 4.0 - 0.3


def test_without_nlp_scaling_it_still_reaches_and_keeps_clear():
    mpc = MpcPlanner(settings={"nlp_scaling": "none"})
    disc = constant_velocity_disc((8.5, 0.05), (-0.6, 0.0), 0.35)  # head-on
    result = run_kinematic(mpc, EMPTY, [disc], duration_s=30.0, stop_on_collision=False)
    assert result.status == "reached"
    assert result.min_clearance_m > 0.5 * mpc.settings.safety_margin_m
    assert mpc.statistics()["solver_failures"] == 0


def _fatrop_and_ipopt_problems(n_obs: int = 2, n_static: int = 1):
    """The same MPC problem built for both solvers (wheel limits on, so every row kind is present)."""
    from planning.mpc import _Layout, _ocp_for

    limits = {"v_max": 1.0, "w_max": 2.0, "wheel_speed": 1.1, "wheel_separation": 0.4}
    layout = _Layout(MpcSettings().horizon_steps, n_obs, n_static)
    return tuple(_ocp_for(layout, 0.1, limits, MpcSettings(solver=name)) for name in ("ipopt", "fatrop"))


def test_the_stagewise_problem_for_fatrop_is_the_same_nlp():
    """Same cost and same obstacle and static rows at any point; the stage-wise dynamics hold on a roll-out."""
    from planning.unicycle import rk4_step

    ipopt, fatrop = _fatrop_and_ipopt_problems()
    n, rng = ipopt.layout.n, np.random.default_rng(3)
    u_prev = np.array([0.4, -0.3])
    us = np.column_stack([rng.uniform(-0.2, 1.0, n), rng.uniform(-2.0, 2.0, n)])
    xs = [np.array([0.2, -0.1, 0.3])]
    for u in us:
        xs.append(rk4_step(xs[-1], u, 0.1))
    xs, slack = np.array(xs), rng.uniform(0.0, 0.2, (n, 3))
    obstacles = np.column_stack([rng.uniform(-1, 3, (2 * n, 2)), rng.uniform(0.5, 1.0, 2 * n)])
    planes = np.column_stack([np.tile([0.6, 0.8], (n, 1)), rng.uniform(-2.0, 0.0, n)])
    p = np.concatenate([xs[0], u_prev, rng.uniform(0, 2, 2 * n), rng.uniform(-1, 1, n), obstacles.ravel(),
                        planes.ravel()])  # fmt: skip
    f_ip, g_ip = (np.asarray(v).ravel() for v in ipopt.nlp(ipopt.join(xs, us, slack), p))
    w_fa = fatrop.join(xs, us, slack, u_prev=u_prev)
    f_fa, g_fa = (np.asarray(v).ravel() for v in fatrop.nlp(w_fa, p))
    assert f_fa == pytest.approx(f_ip, rel=1e-12)
    np.testing.assert_allclose(g_fa[fatrop.obstacle_rows], g_ip[ipopt.obstacle_rows], atol=1e-12)
    static_rows = lambda ocp: np.setdiff1d(np.flatnonzero(np.isinf(ocp.ubg)), ocp.obstacle_rows.ravel())  # noqa: E731
    np.testing.assert_allclose(np.sort(g_fa[static_rows(fatrop)]), np.sort(g_ip[static_rows(ipopt)]), atol=1e-12)
    for ocp, g in ((ipopt, g_ip), (fatrop, g_fa)):  # dynamics and initial state hold; the input rows agree in range
        equal = ocp.lbg == ocp.ubg
        assert np.abs(g[equal]).max() < 1e-12
    bounded = lambda ocp, g: np.sort(g[np.isfinite(ocp.ubg) & (ocp.lbg != ocp.ubg)])  # noqa: E731
    np.testing.assert_allclose(bounded(fatrop, g_fa), bounded(ipopt, g_ip), atol=1e-12)
    for a, b in zip(fatrop.split(w_fa), (xs, us, slack), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("velocity", [(-0.6, 0.0), (0.0, 0.7)], ids=["head-on", "crossing"])
def test_with_fatrop_it_reaches_and_keeps_clear(velocity):
    mpc = MpcPlanner(settings={"solver": "fatrop"})
    start = (8.5, 0.05) if velocity[1] == 0 else (4.0, -3.5)
    result = run_kinematic(mpc, EMPTY, [constant_velocity_disc(start, velocity, 0.35)], duration_s=30.0,
                           stop_on_collision=False)  # fmt: skip
    assert result.status == "reached"
    assert result.min_clearance_m > 0.5 * mpc.settings.safety_margin_m
    assert mpc.statistics()["solver_failures"] == 0
