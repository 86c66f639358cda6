"""Model-predictive control around predicted obstacles: the project's planner (``mpc``).

Every control tick the MPC solves, over N steps of dt (default 20 x 0.1 s), for the unicycle inputs that follow
the global path while keeping clear of the static map and of every relevant predicted obstacle::

    min   sum_k  w_path |p_k - r_k|^2 + w_heading (1 - cos(theta_k - psi_k)) + w_v (v_k - v_ref)^2 + w_omega omega_k^2
               + w_dv (v_k - v_{k-1})^2 + w_domega (omega_k - omega_{k-1})^2
               + w_margin_slack (m_k + m_k^2) + w_slack (s_k + s_k^2) + w_static_slack (c_k + c_k^2)
          + w_goal |p_N - r_N|^2
    s.t.  x_{k+1} = RK4(x_k, u_k, dt)                  multiple shooting, x_0 = measured pose
          -v_rev <= v_k <= v_max, |omega_k| <= omega_max, |u_k - u_{k-1}| <= a dt   (u_{-1}: last command)
          |v_k +- omega_k b / 2| <= v_wheel            wheel speeds, when the problem gives them
          lo <= p_k <= hi                               arena walls, as bounds on the positions
          n_ik . p_k + c_k >= b_ik                      static shapes (linearised at the previous plan)
          |p_k - o_jk| + m_k + s_k >= r_jk             predicted obstacle j at stage k
          0 <= m_k <= safety margin, s_k, c_k >= 0     one slack of each kind per stage

Two tiers protect a moving obstacle: giving up its safety margin (slack m_k) is cheap next to giving up its
uncertainty inflation or entering its core radius r_core = r_obstacle + r_robot (slack s_k), so when a crowd makes
the inflated discs infeasible, the plan squeezes through the safety margins first. The inflation is priced as the
core on purpose: with the inflation in the cheap tier, selection seeds 1000-1319 (``sdae``) had 17 collisions in
320 episodes against 4-8; the covariance is what buys the robot room against an obstacle that turns. One slack of
each kind per stage serves every obstacle (a slack per obstacle and stage, which stops one obstacle's squeeze from
giving up the others' margins too, measured the same within the noise, 314 reached and 5 collisions against 311
and 8 on those seeds, at a 45 % higher p99 solve time with 8 obstacles). Walls are bounds on the positions
(cheaper for the solver than constraint rows), the arena inset by the robot radius and the static margin, widened
to the robot's own position when it is already closer to a wall (the problem stays feasible). The static margin
(walls, blocks) is a setting of its own: a margin that suits moving obstacles can close a gap between blocks.

r_k are points on the global path ahead of the robot, spaced by v_ref dt, and psi_k the path's direction there
(without it, a robot facing away from a freshly re-planned path backs along it instead of turning round). r_jk is
the chance-constrained radius r_obstacle + r_robot + margin + z_(1-delta) sqrt(lambda_max(Sigma_jk)): the
obstacle's predicted position covariance Sigma_jk, projected on the worst direction, with risk delta per
constraint (default 5 %: z = 1.645), capped at ``max_inflation_m`` (a CV prediction's covariance grows as T^3 and
would otherwise wall the robot in). The cap, 1 m, was chosen on selection seeds 1000-1079 of ``random_mixed`` with
the ``sdae`` predictor: success 81 % at 0.4 m, 89 % at 1 m (1.5 m on 1000-1319: 307 of 320 reached against 311,
with 8 timeouts).
Static shapes are convex, so the tangent half-plane at the previous plan's point is a conservative, linear stand-in
for the non-convex "outside the box" constraint.

Built once (CasADi ``nlpsol`` with IPOPT, ``expand``; or with ``solver = "fatrop"`` the same NLP declared stage by
stage for FATROP, :class:`_StagewiseOcp`), updated only through parameters, warm-started from the shifted previous
solution (primal and dual; FATROP takes the primal only). Only the ``max_obstacles`` obstacles nearest to the
previous plan enter the problem, so its size is bounded however many obstacles the scene has; the planner keeps
one problem per slot count 1, 2, 4, ... ``max_obstacles`` and solves, each tick, the smallest that holds the
relevant obstacles (unused slots are parked far away; the multipliers carry over between sizes). The problems are
built once per process.
The slacks of that warm start are set to what makes it satisfy this tick's constraints (a feasible start). When
the solve fails or its plan enters an obstacle's core (a local minimum on the wrong side of an obstacle), a second
solve starts from the best command of the shield's sampled grid and the cheaper usable plan wins.
A failed, infeasible or late solve is a value, not an exception: the planner sends the previous plan's next input
(for at most ``max_plan_reuse`` ticks) or brakes, counts it and says why in the command's events. Every command,
solved or not, passes the collision shield (:mod:`planning.shield`) on its way out.

The global path comes from the PRM (:mod:`planning.prm`, the paper's initial path) and is re-planned by the
paper's rule: when the path ahead meets a predicted obstacle within the horizon (:func:`planning.prm.path_conflict`),
or when the robot has strayed from it.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from scipy.special import ndtri  # the normal quantile without importing scipy.stats (~0.5 s)

from estimation.interfaces import PredictedPath
from estimation.models import wrap_angle
from planning.geometry import StaticMap, arc_lengths, polyline_length, resample_polyline
from planning.interfaces import (
    Planner,
    PlannerCommand,
    PlanningProblem,
    RobotState,
    _ProblemHolder,
    invalid_state_fallback,
    stop_command,
)
from planning.interrupts import deferred_interrupts
from planning.prm import NoPathError, Roadmap, RoadmapSettings, path_conflict
from planning.shield import CommandShield, ShieldSettings, stage_index
from planning.unicycle import rk4_step

FAR_AWAY_M = 1.0e3  # where unused obstacle slots are parked [m]
WALL_SLACK_M = 0.01  # a robot already closer to a wall than the inset may stay this much nearer still [m]
PATH_SPACING_M = 0.05  # resolution of the global path the reference is read from [m]
SOFTENED_M = 0.01  # a slack above this is reported as a softened constraint [m]
# what each slack row softens, for the event log: the safety margins; the inflation or the core radius; static
SLACK_KINDS = ("obstacle safety margins", "obstacle inflated discs", "static")
FEASIBLE_TOL = 1e-4  # an early-stopped iterate within this of every bound and constraint is used [m, rad, m/s]
SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")  # IPOPT return statuses taken as solved
# "fatrop" solves the same NLP declared stage by stage (_StagewiseOcp), which its Riccati recursion needs; in its
# generic mode FATROP failed every solve of the stacked problem. SQP (sqpmethod + qrqp) failed ~7 % of the solves
# with a p99 of 76 ms (measured here) and is not offered.
SOLVERS = ("ipopt", "fatrop")
NLP_SCALINGS = ("gradient-based", "none")  # IPOPT's nlp_scaling_method values offered by MpcSettings.nlp_scaling


@dataclass(frozen=True)
class MpcSettings:
    """Settings of :class:`MpcPlanner` (weights are relative; units of each term in brackets).

    Attributes:
        horizon_steps: N, number of steps of the horizon.
        step_s: dt, duration of one step [s]; ``None``: the control period. Another step makes the planner ask
            for predictions covering N dt and resample them at its stages.
        max_accel_mps2: limit on the change of v per second [m/s^2].
        max_turn_accel_radps2: limit on the change of omega per second [rad/s^2].
        reverse_speed_mps: the robot may back up at up to this speed [m/s] (0: forward only).
        ref_speed_fraction: v_ref, the speed the reference moves along the path, as a fraction of max speed.
        w_path: weight of the distance to the path reference [1/m^2].
        w_goal: weight of the terminal distance to the reference [1/m^2].
        w_heading: weight of the misalignment 1 - cos(theta - psi) with the path direction [-].
        w_v: weight of the deviation from v_ref [s^2/m^2].
        w_omega: weight of the turn rate [s^2/rad^2].
        w_dv: weight of the change of v between steps [s^2/m^2].
        w_domega: weight of the change of omega between steps [s^2/rad^2].
        w_margin_slack: weight of giving up a moving obstacle's safety margin (linear and quadratic) [1/m, 1/m^2].
        w_slack: weight of giving up a moving obstacle's uncertainty inflation or entering its core radius
            (linear and quadratic) [1/m, 1/m^2].
        w_static_slack: weight of the static constraint slack [1/m, 1/m^2]: higher, so that a robot squeezed by
            a moving obstacle does not give way into a wall or a block (a static obstacle never moves away).
        safety_margin_m: clearance kept beyond the robot's and a moving obstacle's radii [m] (the cheap slack tier).
        static_margin_m: clearance kept beyond the robot's radius from walls and static shapes [m] (separate from
            ``safety_margin_m``: a margin that suits moving obstacles can close a gap between blocks).
        risk: delta, the allowed probability of violating one obstacle constraint (chance constraint).
        max_inflation_m: cap on the uncertainty inflation of an obstacle radius [m].
        max_obstacles: moving obstacles in the problem (the nearest to the previous plan).
        max_static: static shapes per stage in the problem (the nearest to the previous plan's point).
        relevance_m: obstacles farther than this from every point the robot could reach are left out [m].
        solver: the NLP solver: "ipopt" (default; interior point, MUMPS) or "fatrop" (interior point with a
            Riccati recursion over the stages, on the stage-wise form of the same NLP; several times faster per
            iteration, no dual warm start, and no wall-time limit of its own: ``max_solve_ms`` is then checked
            after the solve).
        max_iter: solver iteration limit per tick.
        nlp_scaling: IPOPT's ``nlp_scaling_method`` (FATROP ignores it): "gradient-based" (IPOPT's default, kept) or
            "none". Measured (``benchmarks/bench_mpc.py`` case, 8 obstacles): "none" halves the median solve time
            (2.0-2.3 against 4.0-4.3 ms in the same hour), but it stops at less converged plans: on the fresh
            ``random_mixed`` seeds 8000-8299 it had 20 collisions in 300 episodes against the default's 9.
        max_solve_ms: a real-time deadline: a solve that takes longer is late and its result is discarded
            (fallback) [ms]. ``None`` (default): no deadline, only ``max_iter``, so that an episode does not depend
            on how busy the machine is (same seed, same numbers); set it for deployment-like runs.
        max_plan_reuse: ticks in a row the previous plan may be replayed before braking.
        replan_deviation_m: re-plan the global path when the robot is this far from it [m].
        replan_clearance_m: a predicted obstacle this close to the path ahead (beyond the radii) re-plans it [m].
        replan_hold_s: after a re-plan for a track, that track triggers no other for this long [s].
        replan_min_lead_s: a conflict predicted sooner than this is left to the MPC (no global re-plan) [s].
        roadmap: settings of the PRM the global path comes from.
        shield: the collision shield every command passes (:mod:`planning.shield`): ``True`` (default settings),
            a table of :class:`ShieldSettings` fields, or ``False`` (commands go out unchecked).
    """

    horizon_steps: int = 20
    step_s: float | None = None
    max_accel_mps2: float = 1.5
    max_turn_accel_radps2: float = 6.0
    reverse_speed_mps: float = 0.2
    ref_speed_fraction: float = 0.9
    w_path: float = 1.0
    w_goal: float = 5.0
    w_heading: float = 0.5
    w_v: float = 0.2
    w_omega: float = 0.05
    w_dv: float = 0.5
    w_domega: float = 0.1
    w_margin_slack: float = 1.0e3
    w_slack: float = 1.0e5
    w_static_slack: float = 1.0e5
    safety_margin_m: float = 0.15
    static_margin_m: float = 0.15
    risk: float = 0.05
    max_inflation_m: float = 1.0
    max_obstacles: int = 8
    max_static: int = 4
    relevance_m: float = 1.0
    solver: str = "ipopt"
    max_iter: int = 100
    nlp_scaling: str = "gradient-based"
    max_solve_ms: float | None = None
    max_plan_reuse: int = 5
    replan_deviation_m: float = 1.0
    replan_clearance_m: float = 0.3
    replan_hold_s: float = 1.0
    replan_min_lead_s: float = 0.5
    roadmap: RoadmapSettings = field(default_factory=RoadmapSettings)
    shield: ShieldSettings | bool = True

    def __post_init__(self) -> None:
        """Reject settings of the wrong type or that cannot work, naming the field."""
        from estimation.field_types import check_field_types

        check_field_types(self, "MPC settings")  # [planner.roadmap] / [planner.shield] tables too
        checks = {  # field: (valid, what it must be)
            "horizon_steps": (self.horizon_steps >= 2, ">= 2"),
            "step_s": (self.step_s is None or self.step_s > 0, "> 0 or unset"),
            "max_accel_mps2": (self.max_accel_mps2 > 0, "> 0"),
            "max_turn_accel_radps2": (self.max_turn_accel_radps2 > 0, "> 0"),
            "reverse_speed_mps": (self.reverse_speed_mps >= 0, ">= 0"),
            "ref_speed_fraction": (0 < self.ref_speed_fraction <= 1, "in (0, 1]"),
            "risk": (0 < self.risk < 0.5, "in (0, 0.5)"),
            "max_inflation_m": (self.max_inflation_m >= 0, ">= 0"),
            "safety_margin_m": (self.safety_margin_m >= 0, ">= 0"),
            "static_margin_m": (self.static_margin_m >= 0, ">= 0"),
            "max_obstacles": (self.max_obstacles >= 1, ">= 1"),
            "max_static": (self.max_static >= 0, ">= 0"),
            "solver": (self.solver in SOLVERS, f"one of {', '.join(SOLVERS)}"),
            "max_iter": (self.max_iter >= 1, ">= 1"),
            "nlp_scaling": (self.nlp_scaling in NLP_SCALINGS, f"one of {', '.join(NLP_SCALINGS)}"),
            "max_solve_ms": (self.max_solve_ms is None or self.max_solve_ms > 0, "> 0 or unset"),
        }
        weights = ("w_path", "w_goal", "w_heading", "w_v", "w_omega", "w_dv", "w_domega", "w_margin_slack", "w_slack",
                   "w_static_slack")  # fmt: skip
        checks.update({w: (getattr(self, w) >= 0, ">= 0") for w in weights})
        bad = [f"{name}={getattr(self, name)!r} (must be {need})" for name, (ok, need) in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid MPC settings: {', '.join(bad)}")
        if isinstance(self.roadmap, dict):  # from a scenario file's [planner.roadmap] table
            object.__setattr__(self, "roadmap", _sub_settings(RoadmapSettings, self.roadmap, "roadmap"))
        if isinstance(self.shield, dict):  # from a [planner.shield] table
            object.__setattr__(self, "shield", _sub_settings(ShieldSettings, self.shield, "shield"))
        elif self.shield is True:
            object.__setattr__(self, "shield", ShieldSettings())
        elif self.shield is not False and not isinstance(self.shield, ShieldSettings):
            raise ValueError(f"invalid MPC settings: shield={self.shield!r} (true, false or a table)")


def _sub_settings(cls: type, table: dict[str, Any], name: str) -> Any:
    """A settings dataclass from a sub-table of the MPC's settings; an unknown key is named with the known ones."""
    known = {f.name for f in dataclasses.fields(cls)}
    if unknown := sorted(set(table) - known):
        raise ValueError(f"invalid MPC settings: {name}.{unknown[0]} is unknown; expected some of {sorted(known)}")
    return cls(**table)


# ==============================================================================================================
# The optimal control problem, built once
# ==============================================================================================================


@dataclass(frozen=True)
class _Layout:
    """Sizes of the problem and where each piece sits in the decision and parameter vectors."""

    n: int  # horizon steps
    n_obs: int  # obstacle slots
    n_static: int  # static half-plane slots per stage


def _disc_row(p, o, margin_slack, core_slack):
    """Moving-obstacle row, >= 0 outside the disc: |p - o_xy| (smoothed at 0) + slacks - o_r."""
    return ca.sqrt(ca.sumsqr(p - o[:2]) + 1e-6) + margin_slack + core_slack - o[2]


def _plane_row(p, h, static_slack):
    """Static half-plane row, >= 0 on the free side: h_n . p + slack - h_b."""
    return ca.dot(h[:2], p) + static_slack - h[2]


class _Ocp:
    """The NLP of the MPC as a CasADi ``nlpsol`` with fixed sizes; everything that changes is a parameter.

    Decision vector w = [X (3 x N+1), U (2 x N), S (3 x N: margin, core, static slacks)] (column-major);
    parameters p = [x0 (3), u_prev (2), ref (2 x N), psi (N),
    obstacles (3 x n_obs x N: x, y, r), static (3 x n_static x N: nx, ny, b)].
    """

    def __init__(self, layout: _Layout, dt_s: float, limits: dict[str, float], s: MpcSettings) -> None:
        """Write the NLP and build the solver."""
        n, no, ns = layout.n, layout.n_obs, layout.n_static
        self.layout = layout
        # ----- decision variables ------------------------------------------------------------------------
        x = ca.SX.sym("x", 3, n + 1)
        u = ca.SX.sym("u", 2, n)
        slack = ca.SX.sym("s", 3, n)  # rows: moving-obstacle safety margin, moving-obstacle inflation and core, static
        # ----- parameters --------------------------------------------------------------------------------
        x0 = ca.SX.sym("x0", 3)
        u_prev = ca.SX.sym("u_prev", 2)
        ref = ca.SX.sym("ref", 2, n)
        psi = ca.SX.sym("psi", n)
        obs = ca.SX.sym("obs", 3, no * n)  # column j * n + k: obstacle j at stage k + 1
        stat = ca.SX.sym("stat", 3, max(ns, 1) * n)  # column i * n + k: half-plane i at stage k + 1
        g, lbg, ubg = [], [], []
        obstacle_rows = np.zeros((no, n), dtype=int)  # row of g of obstacle slot j at stage k + 1

        def add(expr, lo, hi):
            g.append(expr)
            lbg.extend([lo] * expr.numel())
            ubg.extend([hi] * expr.numel())

        # ----- dynamics (multiple shooting) and initial state ----------------------------------------------
        add(x[:, 0] - x0, 0.0, 0.0)
        for k in range(n):
            add(x[:, k + 1] - rk4_step(x[:, k], u[:, k], dt_s), 0.0, 0.0)
        # ----- acceleration limits -----------------------------------------------------------------------
        dv_max, dw_max = s.max_accel_mps2 * dt_s, s.max_turn_accel_radps2 * dt_s
        du = ca.horzcat(u[:, 0] - u_prev, u[:, 1:] - u[:, :-1])
        add(du[0, :].T, -dv_max, dv_max)
        add(du[1, :].T, -dw_max, dw_max)
        # ----- wheel speeds: a saturated wheel turns the robot less than the command says ---------------------
        if limits.get("wheel_speed") is not None:
            half = 0.5 * limits["wheel_separation"]
            add((u[0, :] + half * u[1, :]).T, -limits["wheel_speed"], limits["wheel_speed"])
            add((u[0, :] - half * u[1, :]).T, -limits["wheel_speed"], limits["wheel_speed"])
        # ----- obstacles: moving (distance) and static (half-planes), softened by the stage slacks ----------
        for k in range(n):
            p = x[:2, k + 1]
            for j in range(no):
                o = obs[:, j * n + k]
                obstacle_rows[j, k] = len(lbg)
                add(_disc_row(p, o, slack[0, k], slack[1, k]), 0.0, ca.inf)
            for i in range(ns):
                h = stat[:, i * n + k]
                add(_plane_row(p, h, slack[2, k]), 0.0, ca.inf)
        # ----- objective ---------------------------------------------------------------------------------
        v_ref = s.ref_speed_fraction * limits["v_max"]
        pos_err = x[:2, 1:] - ref
        cost = s.w_path * ca.sumsqr(pos_err[:, :-1]) + s.w_goal * ca.sumsqr(pos_err[:, -1])
        cost += s.w_heading * ca.sum1(1.0 - ca.cos(x[2, 1:].T - psi))
        cost += s.w_v * ca.sumsqr(u[0, :] - v_ref) + s.w_omega * ca.sumsqr(u[1, :])
        cost += s.w_dv * ca.sumsqr(du[0, :]) + s.w_domega * ca.sumsqr(du[1, :])
        for row, weight in enumerate((s.w_margin_slack, s.w_slack, s.w_static_slack)):
            cost += weight * (ca.sum2(slack[row, :]) + ca.sumsqr(slack[row, :]))

        w = ca.vertcat(ca.vec(x), ca.vec(u), ca.vec(slack))
        params = ca.vertcat(x0, u_prev, ca.vec(ref), psi, ca.vec(obs), ca.vec(stat))
        nlp = {"x": w, "p": params, "f": cost, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("mpc", s.solver, nlp, _solver_options(s))
        self.nlp = ca.Function("nlp", [w, params], [cost, nlp["g"]])  # (w, p) -> (cost, g), for checks
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self.obstacle_rows = obstacle_rows
        self.other_rows = np.setdiff1d(np.arange(len(lbg)), obstacle_rows.ravel())
        self.n_w = w.numel()
        self.n_x = 3 * (n + 1)
        self.n_u = 2 * n
        # bounds on w: inputs and slacks; the margin slack gives up at most the safety margin
        self.lbw = np.full(self.n_w, -np.inf)
        self.ubw = np.full(self.n_w, np.inf)
        ui = slice(self.n_x, self.n_x + self.n_u)
        self.lbw[ui] = np.tile([-s.reverse_speed_mps, -limits["w_max"]], n)
        self.ubw[ui] = np.tile([limits["v_max"], limits["w_max"]], n)
        self.lbw[self.n_x + self.n_u :] = 0.0
        self.ubw[self.n_x + self.n_u :: 3] = s.safety_margin_m
        self.pos_x = np.arange(3, self.n_x, 3)  # w's entries of x and y of stages 1..N (the walls bound them)
        self.pos_y = self.pos_x + 1

    def start(self, guess: tuple[np.ndarray, np.ndarray, np.ndarray], p: np.ndarray) -> np.ndarray:
        """The decision vector a solve starts from: the guessed states, inputs and slacks."""
        return self.join(*guess)

    @staticmethod
    def outcome(stats: dict[str, Any]) -> tuple[bool, str]:
        """Whether IPOPT solved the problem (to its tolerance or its acceptable level), and its status."""
        status = stats.get("return_status", "unknown")
        return status in SUCCESS, status

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States (N+1, 3), inputs (N, 2), slacks (N, 3: margin, core, static) of a decision vector."""
        n = self.layout.n
        xs = w[: self.n_x].reshape(n + 1, 3)
        us = w[self.n_x : self.n_x + self.n_u].reshape(n, 2)
        return xs, us, w[self.n_x + self.n_u :].reshape(n, 3)

    def join(self, xs: np.ndarray, us: np.ndarray, slack: np.ndarray) -> np.ndarray:
        """The decision vector of states (N+1, 3), inputs (N, 2) and slacks (N, 3)."""
        return np.concatenate([xs.ravel(), us.ravel(), slack.ravel()])


class _StagewiseOcp:
    """The NLP of :class:`_Ocp` declared stage by stage, the form FATROP's Riccati recursion solves.

    The same variables, constraints and cost, regrouped so that every constraint touches one stage only: the
    stage state z_k = [x, y, theta, v_(k-1), omega_(k-1), m_(k-1), s_(k-1), c_(k-1)] carries the previous input
    (for the acceleration limits) and the slacks of its own obstacle rows (set by the previous stage's input),
    and the stage input is u_k = [v_k, omega_k, m_k, s_k, c_k]. Decision vector w = [z_0, u_0, z_1, u_1, ...,
    z_N]; the parameter vector is :class:`_Ocp`'s, and so are the rows of the obstacle constraints
    (``obstacle_rows``), the views (``split``, ``join``) and the bounds' meaning.
    """

    NZ, NU = 8, 5  # stage state and stage input sizes

    def __init__(self, layout: _Layout, dt_s: float, limits: dict[str, float], s: MpcSettings) -> None:
        """Write the NLP stage by stage and build the solver."""
        n, no, ns = layout.n, layout.n_obs, layout.n_static
        self.layout = layout
        z = [ca.SX.sym(f"z{k}", self.NZ) for k in range(n + 1)]
        u = [ca.SX.sym(f"u{k}", self.NU) for k in range(n)]
        x0, u_prev = ca.SX.sym("x0", 3), ca.SX.sym("u_prev", 2)
        ref, psi = ca.SX.sym("ref", 2, n), ca.SX.sym("psi", n)
        obs = ca.SX.sym("obs", 3, no * n)
        stat = ca.SX.sym("stat", 3, max(ns, 1) * n)
        g, lbg, ubg, equality = [], [], [], []
        obstacle_rows = np.zeros((no, n), dtype=int)

        def add(expr, lo, hi):
            g.append(expr)
            lbg.extend([lo] * expr.numel())
            ubg.extend([hi] * expr.numel())
            equality.extend([lo == hi] * expr.numel())

        def obstacle_rows_of(k: int) -> None:  # stage k >= 1: its position against the stage's discs and planes
            p, margin, core, static = z[k][:2], z[k][5], z[k][6], z[k][7]
            for j in range(no):
                o = obs[:, j * n + k - 1]
                obstacle_rows[j, k - 1] = len(lbg)
                add(_disc_row(p, o, margin, core), 0.0, ca.inf)
            for i in range(ns):
                h = stat[:, i * n + k - 1]
                add(_plane_row(p, h, static), 0.0, ca.inf)

        v_ref = s.ref_speed_fraction * limits["v_max"]
        dv_max, dw_max = s.max_accel_mps2 * dt_s, s.max_turn_accel_radps2 * dt_s
        slack_weights = (s.w_margin_slack, s.w_slack, s.w_static_slack)
        add(z[0] - ca.vertcat(x0, u_prev, 0.0, 0.0, 0.0), 0.0, 0.0)
        cost = 0.0
        for k in range(n):
            # the dynamics first, then the stage's own rows (the order FATROP's structure detection reads)
            add(z[k + 1] - ca.vertcat(rk4_step(z[k][:3], u[k][:2], dt_s), u[k]), 0.0, 0.0)
            du = u[k][:2] - z[k][3:5]
            add(du[0], -dv_max, dv_max)
            add(du[1], -dw_max, dw_max)
            if limits.get("wheel_speed") is not None:
                half = 0.5 * limits["wheel_separation"]
                add(u[k][0] + half * u[k][1], -limits["wheel_speed"], limits["wheel_speed"])
                add(u[k][0] - half * u[k][1], -limits["wheel_speed"], limits["wheel_speed"])
            if k >= 1:
                obstacle_rows_of(k)
                cost += s.w_path * ca.sumsqr(z[k][:2] - ref[:, k - 1])
                cost += s.w_heading * (1.0 - ca.cos(z[k][2] - psi[k - 1]))
            cost += s.w_v * (u[k][0] - v_ref) ** 2 + s.w_omega * u[k][1] ** 2
            cost += s.w_dv * du[0] ** 2 + s.w_domega * du[1] ** 2
            for row, weight in enumerate(slack_weights):
                cost += weight * (u[k][2 + row] + u[k][2 + row] ** 2)
        obstacle_rows_of(n)
        cost += s.w_goal * ca.sumsqr(z[n][:2] - ref[:, n - 1]) + s.w_heading * (1.0 - ca.cos(z[n][2] - psi[n - 1]))

        w = ca.vertcat(*[v for k in range(n) for v in (z[k], u[k])], z[n])
        params = ca.vertcat(x0, u_prev, ca.vec(ref), psi, ca.vec(obs), ca.vec(stat))
        nlp = {"x": w, "p": params, "f": cost, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("mpc", "fatrop", nlp, {**_solver_options(s), "equality": equality})
        self.nlp = ca.Function("nlp", [w, params], [cost, nlp["g"]])  # (w, p) -> (cost, g), for checks
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self.obstacle_rows = obstacle_rows
        self.other_rows = np.setdiff1d(np.arange(len(lbg)), obstacle_rows.ravel())
        self.n_w = w.numel()
        stride = self.NZ + self.NU
        self._z = np.arange(n + 1)[:, None] * stride + np.arange(self.NZ)  # (N+1, 8) indices of z_k in w
        self._u = np.arange(n)[:, None] * stride + self.NZ + np.arange(self.NU)  # (N, 5) indices of u_k
        self.lbw = np.full(self.n_w, -np.inf)
        self.ubw = np.full(self.n_w, np.inf)
        self.lbw[self._u] = [-s.reverse_speed_mps, -limits["w_max"], 0.0, 0.0, 0.0]
        self.ubw[self._u] = [limits["v_max"], limits["w_max"], s.safety_margin_m, np.inf, np.inf]
        self.pos_x, self.pos_y = self._z[1:, 0], self._z[1:, 1]

    def split(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States (N+1, 3), inputs (N, 2), slacks (N, 3: margin, core, static) of a decision vector."""
        us = w[self._u]
        return w[self._z[:, :3]], us[:, :2], us[:, 2:]

    def join(self, xs: np.ndarray, us: np.ndarray, slack: np.ndarray, u_prev: np.ndarray | None = None) -> np.ndarray:
        """The decision vector of states (N+1, 3), inputs (N, 2) and slacks (N, 3) (z_0's input: ``u_prev``)."""
        w = np.zeros(self.n_w)
        inputs = np.column_stack([us, slack])
        w[self._u] = inputs
        w[self._z[:, :3]] = xs
        w[self._z[1:, 3:]] = inputs
        if u_prev is not None:
            w[self._z[0, 3:5]] = u_prev
        return w

    def start(self, guess: tuple[np.ndarray, np.ndarray, np.ndarray], p: np.ndarray) -> np.ndarray:
        """The decision vector a solve starts from: the guess, with z_0's input the last command (p[3:5])."""
        return self.join(*guess, u_prev=p[3:5])

    @staticmethod
    def outcome(stats: dict[str, Any]) -> tuple[bool, str]:
        """Whether FATROP solved the problem, and its status."""
        return bool(stats.get("success", False)), str(stats.get("unified_return_status", "unknown"))


# built problems of this process, by layout, step, limits and settings
_OCP_CACHE: dict[tuple, _Ocp | _StagewiseOcp] = {}
_OCP_CACHE_SIZE = 32


def _ocp_for(layout: _Layout, dt_s: float, limits: dict[str, float], s: MpcSettings) -> _Ocp | _StagewiseOcp:
    """The problem of this layout, built once per process (an episode's planner gets its own shallow copy).

    Building one costs 50-100 ms (CasADi's expansion and IPOPT's set-up); a sweep worker runs hundreds of
    episodes with the same few layouts.
    """
    key = (layout, dt_s, tuple(limits.items()), repr(s))
    if key not in _OCP_CACHE:
        if len(_OCP_CACHE) >= _OCP_CACHE_SIZE:
            _OCP_CACHE.pop(next(iter(_OCP_CACHE)))
        _OCP_CACHE[key] = (_StagewiseOcp if s.solver == "fatrop" else _Ocp)(layout, dt_s, limits, s)
    return copy.copy(_OCP_CACHE[key])


def slot_sizes(max_obstacles: int) -> tuple[int, ...]:
    """Obstacle slot counts of the problems an MPC keeps: 1, 2, 4, ... up to ``max_obstacles``."""
    sizes = {max_obstacles}
    size = 1
    while size < max_obstacles:
        sizes.add(size)
        size *= 2
    return tuple(sorted(sizes))


def map_duals(lam_g: np.ndarray, src: _Ocp, dst: _Ocp) -> np.ndarray:
    """Constraint multipliers of a solve of ``src`` laid out for ``dst`` (obstacle slots beyond the smaller: 0)."""
    if src is dst or src.layout == dst.layout:
        return lam_g
    out = np.zeros(len(dst.lbg))
    out[dst.other_rows] = lam_g[src.other_rows]
    m = min(src.layout.n_obs, dst.layout.n_obs)
    out[dst.obstacle_rows[:m].ravel()] = lam_g[src.obstacle_rows[:m].ravel()]
    return out


def _solver_options(s: MpcSettings) -> dict[str, Any]:
    """Silent solver options with warm start; IPOPT's wall-time limit is the late-solve limit.

    FATROP (the stage-wise problem; its caller adds the rows' ``equality`` flags) takes no initial multipliers
    (measured: the same iterates with and without them), so only the primal warm start carries over; a small
    barrier parameter and tiny pushes off the bounds keep that start from being moved (on the 8-obstacle case of
    ``benchmarks/bench_mpc.py``: median 3 iterations against 5 with FATROP's default pushes of 1e-2). It has no
    wall-time limit, and no acceptable level: it converges to ``tol``.
    """
    common = {"expand": True, "print_time": False, "error_on_fail": False}
    if s.solver == "fatrop":
        fatrop = {"print_level": 0, "max_iter": s.max_iter, "tol": 1e-4, "mu_init": 1e-3, "bound_push": 1e-6,
                  "bound_frac": 1e-6}  # fmt: skip
        return {**common, "structure_detection": "auto", "fatrop": fatrop}
    ipopt = {
        "print_level": 0,
        "sb": "yes",
        "max_iter": s.max_iter,
        "tol": 1e-4,
        "acceptable_tol": 1e-2,
        "acceptable_iter": 3,
        "warm_start_init_point": "yes",
        "warm_start_bound_push": 1e-6,
        "warm_start_mult_bound_push": 1e-6,
        "mu_init": 1e-3,
        "nlp_scaling_method": s.nlp_scaling,
    }
    if s.max_solve_ms is not None:
        ipopt["max_wall_time"] = s.max_solve_ms / 1e3
    return {**common, "ipopt": ipopt}


# ==============================================================================================================
# The planner
# ==============================================================================================================


@dataclass(frozen=True)
class _Solution:
    """One solver call: decision vector, usable or not, a note (why not, or how degraded), cost, multipliers."""

    w: np.ndarray | None
    ok: bool
    why: str
    cost: float = np.inf
    lam_g: np.ndarray | None = None
    lam_x: np.ndarray | None = None
    late: bool = False  # past ``max_solve_ms``: no time is left for a second start


def chance_margin_m(covariances: np.ndarray, risk: float, cap_m: float) -> np.ndarray:
    """Radius inflation z_(1-risk) sqrt(lambda_max(Sigma)) of (..., 2, 2) position covariances, capped [m].

    For a Gaussian obstacle position, P(n . (o - mean) > z sqrt(n' Sigma n)) = risk for any unit direction n;
    the largest eigenvalue bounds n' Sigma n for every direction, so the inflated disc keeps the chance of the
    true centre crossing the robot's side of the constraint below ``risk`` (linearised, per constraint).
    """
    a, b, d = covariances[..., 0, 0], covariances[..., 0, 1], covariances[..., 1, 1]
    lam_max = 0.5 * (a + d) + np.sqrt(np.maximum(0.25 * (a - d) ** 2 + b**2, 0.0))
    return np.minimum(_z_score(risk) * np.sqrt(np.maximum(lam_max, 0.0)), cap_m)


@functools.cache
def _z_score(risk: float) -> float:
    """z_(1-risk) of the standard normal, once per risk level (scipy's ppf costs ~0.2 ms, per obstacle per tick)."""
    return float(ndtri(1.0 - risk))


@dataclass
class MpcPlanner(_ProblemHolder, Planner):
    """CasADi MPC following the PRM global path around the predicted obstacles (see the module docstring).

    Attributes:
        settings: the MPC's settings (a dict from a scenario file is accepted).
    """

    settings: MpcSettings = field(default_factory=MpcSettings)
    name: str = field(default="mpc", init=False)

    def __post_init__(self) -> None:
        """Validate the settings; the solver is built at the first ``reset``."""
        if isinstance(self.settings, dict):
            self.settings = MpcSettings(**self.settings)
        self.horizon_steps = self.settings.horizon_steps
        self._ocp: _Ocp | None = None
        self._ocp_key: tuple | None = None
        self._stats: dict[str, Any] = {}  # counters of the episode, set at reset
        self.solve_ms: list[float] = []

    # ----- episode set-up ----------------------------------------------------------------------------------
    def reset(self, problem: PlanningProblem) -> None:
        """Build (or reuse) the solver, the roadmap and the initial global path; clear the counters."""
        s = self.settings
        self._problem = problem
        self._dt = s.step_s or problem.control_period_s
        # predictions come every control period: enough of them to cover the horizon, resampled at the stages
        self._resample = abs(self._dt - problem.control_period_s) > 1e-9
        self.horizon_steps = math.ceil(s.horizon_steps * self._dt / problem.control_period_s - 1e-9)
        limits = {
            "v_max": problem.max_speed_mps,
            "w_max": problem.max_turn_rate_radps,
            "wheel_speed": problem.max_wheel_speed_mps if problem.wheel_separation_m else None,
            "wheel_separation": problem.wheel_separation_m,
        }
        n_static = min(s.max_static, len(problem.static_circles) + len(problem.static_boxes))
        key = (self._dt, n_static, *limits.values())
        if self._ocp is None or self._ocp_key != key:
            # one problem per slot count: a tick with few relevant obstacles solves a smaller problem
            self._ocps = {
                m: _ocp_for(_Layout(s.horizon_steps, m, n_static), self._dt, limits, s)
                for m in slot_sizes(s.max_obstacles)
            }  # fmt: skip
            self._ocp_key = key
        self._ocp = self._ocps[min(self._ocps)]
        self._static_map = problem.static_map()
        self._shield = None if s.shield is False else CommandShield(
            self._static_map, problem.robot_radius_m, (-s.reverse_speed_mps, problem.max_speed_mps),
            problem.max_turn_rate_radps, s.max_accel_mps2, s.max_turn_accel_radps2, self._dt,
            problem.max_wheel_speed_mps, problem.wheel_separation_m, s.shield,
        )  # fmt: skip
        self._shapes = StaticMap(None, problem.static_circles, problem.static_boxes)
        x_lo, x_hi, y_lo, y_hi = problem.arena_m
        inset = problem.robot_radius_m + s.static_margin_m
        self._arena = np.array([x_lo + inset, x_hi - inset, y_lo + inset, y_hi - inset])
        clearance = problem.robot_radius_m + s.roadmap.margin_m
        rng = np.random.default_rng(np.random.SeedSequence(problem.seed, spawn_key=(7,)))
        self._roadmap = Roadmap(self._static_map, clearance, s.roadmap, rng, problem.arena_m)
        self._set_global_path(self._roadmap.shortest_path(problem.start_m, problem.goal_m))
        self._w: np.ndarray | None = None
        self._duals: tuple[np.ndarray, np.ndarray] | None = None  # multipliers of the last solve (g, then x)
        self._u_last = np.zeros(2)
        self._reuse = 0
        self._hold_until: dict[int, float] = {}
        self._stats = {
            "solves": 0, "solver_failures": 0, "early_stops": 0, "late_solves": 0, "fallbacks": 0, "brakes": 0,
            "replans": 0, "replan_failures": 0, "softened_ticks": 0, "max_margin_slack_m": 0.0, "max_slack_m": 0.0,
            "max_static_slack_m": 0.0,
            "max_obstacles_in_problem": 0, "shield_overrides": 0, "escape_solves": 0, "escapes": 0,
        }  # fmt: skip
        self.solve_ms: list[float] = []  # wall time of every solver call this episode [ms]

    def _set_global_path(self, path: np.ndarray) -> None:
        self._path = resample_polyline(path, PATH_SPACING_M)
        self._path_s = arc_lengths(self._path)
        self._progress = 0  # index of the path point nearest to the robot

    def statistics(self) -> dict[str, Any]:
        """Solver and re-planning counters, and the solve time distribution [ms]."""
        out = dict(self._stats)
        if self.solve_ms:
            t = np.array(self.solve_ms)
            out |= {"solve_ms_median": float(np.median(t)), "solve_ms_p95": float(np.percentile(t, 95)),
                    "solve_ms_p99": float(np.percentile(t, 99)), "solve_ms_max": float(t.max())}  # fmt: skip
        return out

    # ----- one tick ----------------------------------------------------------------------------------------
    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Re-plan the global path if needed, solve the OCP, and return its first input (or a fallback).

        Every command the robot is sent (the solution's or a fallback's) passes the collision shield first.
        """
        pb = self.problem
        if (fallback := invalid_state_fallback(robot)) is not None:
            self._stats["fallbacks"] += 1
            self._stats["brakes"] += 1
            return fallback
        xy = np.array([robot.x_m, robot.y_m])
        if np.hypot(*(xy - pb.goal_m)) <= pb.goal_tolerance_m:
            self._u_last = np.zeros(2)
            return stop_command("reached", global_path_m=self._path)
        u_now = self._u_last.copy()
        if self._resample:
            predictions = [at_stages(p, t_s, self._dt, self.settings.horizon_steps) for p in predictions]
        return self._shielded(self._plan(t_s, robot, xy, predictions), robot, u_now, predictions)

    def _shielded(
        self, cmd: PlannerCommand, robot: RobotState, u_now: np.ndarray, predictions: list[PredictedPath]
    ) -> PlannerCommand:
        """``cmd`` if its next second stays clear of the predicted cores, else the shield's safest command."""
        if self._shield is None:
            return cmd
        pose = np.array([robot.x_m, robot.y_m, robot.theta_rad])
        intended = np.array([cmd.v_mps, cmd.omega_radps])
        plan = None if cmd.planned_path_m is None else cmd.planned_path_m[1:]
        verdict = self._shield.check(pose, u_now, intended, predictions, plan)
        if not verdict.overridden:
            return cmd
        self._stats["shield_overrides"] += 1
        if cmd.status != "fallback":
            self._stats["fallbacks"] += 1
        self._u_last = verdict.command.copy()
        chosen = "never" if np.isinf(verdict.chosen_contact_s) else f"at {verdict.chosen_contact_s:.1f} s"
        event = (
            f"fallback: shield: the plan touches an obstacle in {verdict.first_contact_s:.1f} s; sending "
            f"v = {verdict.command[0]:.2f} m/s, omega = {verdict.command[1]:.2f} rad/s (first contact {chosen})"
        )
        return dataclasses.replace(
            cmd, v_mps=float(verdict.command[0]), omega_radps=float(verdict.command[1]), planned_path_m=None,
            status="fallback", events=(*cmd.events, event),
        )  # fmt: skip

    def _plan(self, t_s: float, robot: RobotState, xy: np.ndarray, predictions: list[PredictedPath]):
        """The solution's first input, or a fallback, before the shield."""
        events: list[str] = []
        replanned = self._maybe_replan(t_s, xy, predictions, events)
        x0 = self._initial_state(robot)
        ref, psi = self._reference(xy, x0[2])
        guess = self._warm_start(x0, ref)
        obs_params, discs = self._obstacle_params(guess[0], predictions)
        duals = self._select_problem(len(obs_params) // (3 * self.settings.horizon_steps))
        stat_params = self._static_params(guess[0])
        guess = (guess[0], guess[1], self._feasible_slacks(guess[0], obs_params, stat_params))
        p = np.concatenate([x0, self._u_last, ref.ravel(), psi, obs_params, stat_params])
        sol = self._solve(guess, p, x0, duals)
        if (not sol.ok and not sol.late) or (sol.ok and self._enters_a_core(sol.w)):
            sol = self._try_escape(sol, x0, ref, p, (obs_params, stat_params), predictions, events)
        self._duals = (sol.lam_g, sol.lam_x) if sol.ok else None  # no dual warm start after a failed solve
        base = {"replanned": replanned, "global_path_m": self._path, "obstacle_discs_m": discs}
        if not sol.ok:
            return self._fallback(sol.why, events, base)
        self._w = sol.w
        if sol.why:
            events.append(sol.why)
        xs, us, slack = self._ocp.split(sol.w)
        self._reuse = 0
        self._u_last = us[0].copy()
        worst = slack.max(axis=0)
        for key, value in zip(("max_margin_slack_m", "max_slack_m", "max_static_slack_m"), worst, strict=True):
            self._stats[key] = max(self._stats[key], float(value))
        if worst.max() > SOFTENED_M:
            self._stats["softened_ticks"] += 1
            kinds = [f"{kind} by {w:.2f} m" for kind, w in zip(SLACK_KINDS, worst, strict=True) if w > SOFTENED_M]
            events.append(f"constraints softened: {', '.join(kinds)}")
        return PlannerCommand(float(us[0, 0]), float(us[0, 1]), xs[:, :2].copy(), "ok", tuple(events), **base)

    def _select_problem(self, n_slots: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Make the problem with ``n_slots`` obstacle slots the current one; the last multipliers, laid out for it."""
        ocp = self._ocps[n_slots]
        duals = self._duals
        if duals is not None and ocp is not self._ocp:
            duals = (map_duals(duals[0], self._ocp, ocp), duals[1])
        self._ocp = ocp
        return duals

    def _initial_state(self, robot: RobotState) -> np.ndarray:
        """Measured pose, with the heading unwrapped next to the previous plan's (the plan's heading is continuous)."""
        theta = robot.theta_rad
        if self._w is not None:
            prev = self._ocp.split(self._w)[0][1, 2]
            theta = prev + float(wrap_angle(theta - prev))
        return np.array([robot.x_m, robot.y_m, theta])

    def _reference(self, xy: np.ndarray, theta: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference points (N, 2) on the global path, v_ref dt apart, and the path direction at each (N,) [rad].

        The points start at the path point nearest the robot and stop at the path's end; the directions are
        unwrapped next to the robot's heading ``theta``.
        """
        path, s_path = self._path, self._path_s
        window = slice(self._progress, min(self._progress + int(3.0 / PATH_SPACING_M), len(path)))
        near = self._progress + int(np.argmin(np.hypot(*(path[window] - xy).T)))
        self._progress = near
        v_ref = self.settings.ref_speed_fraction * self.problem.max_speed_mps
        s = s_path[near] + v_ref * self._dt * np.arange(1, self.settings.horizon_steps + 1)
        ref = np.column_stack([np.interp(s, s_path, path[:, 0]), np.interp(s, s_path, path[:, 1])])
        seg = np.minimum(np.searchsorted(s_path, s, side="right") - 1, len(path) - 2)
        tangent = path[seg + 1] - path[seg]
        psi = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
        return ref, psi + 2.0 * np.pi * np.round((theta - psi[0]) / (2.0 * np.pi))

    def _warm_start(self, x0: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States, inputs and slacks to start from: the previous solution shifted by one step, or the reference."""
        n = self.settings.horizon_steps
        if self._w is not None:
            xs, us, slack = self._ocp.split(self._w)
            xs = np.vstack([xs[1:], rk4_step(xs[-1], us[-1], self._dt)])
            xs[0] = x0
            us = np.vstack([us[1:], us[-1:]])
            return xs, us, np.vstack([slack[1:], slack[-1:]])
        heading = np.arctan2(*(ref[0] - x0[:2])[::-1]) if np.hypot(*(ref[0] - x0[:2])) > 1e-6 else x0[2]
        xs = np.vstack([x0, np.column_stack([ref, np.full(n, x0[2] + wrap_angle(heading - x0[2]))])])
        return xs, np.zeros((n, 2)), np.zeros((n, 3))

    def _obstacle_params(self, xs_guess: np.ndarray, predictions: list[PredictedPath]):
        """Obstacle slots for the most relevant predictions and their discs.

        Returns the slots (3 x n_slots x N, column-major; n_slots is the smallest problem size that holds the
        chosen obstacles) and the chosen discs (M N, 3).
        """
        s, pb, n = self.settings, self.problem, self.settings.horizon_steps
        reach = pb.max_speed_mps * self._dt * np.arange(1, n + 1)
        scored = []
        for pred in predictions:
            means = _stage_values(pred, n)
            if means is None:
                continue
            mu, cov = means
            margin = s.safety_margin_m + chance_margin_m(cov, s.risk, s.max_inflation_m)
            radius = pred.radius_m + pb.robot_radius_m + margin
            gap_plan = float(np.min(np.hypot(*(mu - xs_guess[1:, :2]).T) - radius))
            gap_reach = float(np.min(np.hypot(*(mu - xs_guess[0, :2]).T) - radius - reach))
            if gap_reach < s.relevance_m:
                scored.append((gap_plan, mu, radius))
        scored.sort(key=lambda item: item[0])
        chosen = scored[: s.max_obstacles]
        slots = np.zeros((min(m for m in self._ocps if m >= len(chosen)), n, 3))
        slots[..., :2] = FAR_AWAY_M
        for j, (_, mu, radius) in enumerate(chosen):
            slots[j, :, :2], slots[j, :, 2] = mu, radius
        self._stats["max_obstacles_in_problem"] = max(self._stats["max_obstacles_in_problem"], len(chosen))
        discs = slots[: len(chosen)].reshape(-1, 3) if chosen else None
        # (slot, stage, [x, y, r]) is the column-major order of the 3 x (n_obs N) block
        return slots.ravel(), discs

    def _feasible_slacks(self, xs: np.ndarray, obs_params: np.ndarray, stat_params: np.ndarray) -> np.ndarray:
        """Slacks (N, 3) that make the guessed states satisfy every moving-obstacle and static constraint.

        The shifted plan of the last tick meets this tick's obstacles wherever they moved into it; starting the
        solver there with the slacks that close those gaps (the margin slack up to its bound, the core slack for
        the rest) gives it a feasible interior point instead of a violated one.
        """
        n, pts = self.settings.horizon_steps, xs[1:, :2]
        obs = obs_params.reshape(-1, n, 3)
        need = np.max(obs[..., 2] - np.hypot(*(pts[None] - obs[..., :2]).transpose(2, 0, 1)), axis=0)
        need = np.maximum(need, 0.0)
        margin = np.minimum(need, self.settings.safety_margin_m)
        stat = stat_params.reshape(-1, n, 3)
        planes = stat[..., 2] - np.einsum("ikj,kj->ik", stat[..., :2], pts)
        static = np.maximum(planes.max(axis=0), 0.0)
        return np.column_stack([margin, need - margin, static])

    def _static_params(self, xs_guess: np.ndarray) -> np.ndarray:
        """Half-planes n . p >= b (3 x n_static x N) tangent to the nearest static shapes at the guessed plan."""
        n, ns = self.settings.horizon_steps, self._ocp.layout.n_static
        slots = np.zeros((max(ns, 1), n, 3))
        slots[..., 2] = -FAR_AWAY_M  # 0 . p >= -1000: always true
        if ns == 0:
            return slots.ravel()
        pts = xs_guess[1:, :2]
        d, grad = self._shapes.shape_distances(pts)
        nearest = np.argsort(d, axis=1)[:, :ns]
        clearance = self.problem.robot_radius_m + self.settings.static_margin_m
        for k in range(n):
            for i, shape in enumerate(nearest[k]):
                normal = grad[k, shape]
                surface = pts[k] - d[k, shape] * normal  # nearest point of the shape's surface
                slots[i, k] = [normal[0], normal[1], normal @ surface + clearance]
        return slots.ravel()

    def _enters_a_core(self, w: np.ndarray) -> bool:
        """The plan gives up more than ``SOFTENED_M`` of a moving obstacle's core radius somewhere."""
        return bool(self._ocp.split(w)[2][:, 1].max() > SOFTENED_M)

    def _try_escape(self, sol: _Solution, x0, ref, p, params, predictions, events: list[str]) -> _Solution:
        """Solve again from the sampled command that stays clear longest; keep whichever usable plan costs less.

        The obstacle constraints are non-convex: a warm start on the wrong side of an obstacle converges to a plan
        through it (or fails to converge) while a way round exists. The shield's grid of constant-target commands
        finds such a way (or the longest clear one) in a fraction of a solve, and the solver refines it.
        """
        if self._shield is None:
            return sol
        n = self.settings.horizon_steps
        states, inputs = self._shield.escape_rollouts(x0, self._u_last, predictions, n, self._dt, ref[-1])
        xs = np.vstack([x0, states[0]])
        guess = (xs, inputs[0], self._feasible_slacks(xs, *params))
        self._stats["escape_solves"] += 1
        other = self._solve(guess, p, x0, None)
        if other.ok and other.cost < sol.cost:  # a failed solve costs inf
            self._stats["escapes"] += 1
            instead = f"instead of {sol.cost:.3g}" if sol.ok else f"the warm start's solve failed: {sol.why}"
            events.append(f"took a sampled way round (plan cost {other.cost:.3g}; {instead})")
            return other
        return sol

    def _solve(self, guess, p: np.ndarray, x0: np.ndarray, duals) -> _Solution:
        """Solve from ``guess`` (and the ``duals`` if given): the solution, whether usable, and why if not."""
        ocp = self._ocp
        lbw, ubw = ocp.lbw.copy(), ocp.ubw.copy()
        # walls: positions of stages 1..N inside the inset arena, or no closer to a wall than the robot is now
        x_lo, x_hi, y_lo, y_hi = self._arena
        lbw[ocp.pos_x], ubw[ocp.pos_x] = min(x_lo, x0[0] - WALL_SLACK_M), max(x_hi, x0[0] + WALL_SLACK_M)
        lbw[ocp.pos_y], ubw[ocp.pos_y] = min(y_lo, x0[1] - WALL_SLACK_M), max(y_hi, x0[1] + WALL_SLACK_M)
        args = {"x0": ocp.start(guess, p), "p": p, "lbx": lbw, "ubx": ubw, "lbg": ocp.lbg, "ubg": ocp.ubg}
        # the fixed initial state sits in x0 of the guess too; the previous multipliers warm-start the duals
        if duals is not None:
            args |= {"lam_g0": duals[0], "lam_x0": duals[1]}
        t0 = time.perf_counter()
        with deferred_interrupts() as interrupted:  # the solver would swallow a Ctrl-C: raise it once it returns
            sol = ocp.solver(**args)
        ms = 1e3 * (time.perf_counter() - t0)
        if interrupted:
            raise KeyboardInterrupt
        self._stats["solves"] += 1
        self.solve_ms.append(ms)
        solved, status = ocp.outcome(ocp.solver.stats())
        w = np.asarray(sol["x"]).ravel()
        deadline = self.settings.max_solve_ms
        if deadline is not None and (ms > deadline or status == "Maximum_WallTime_Exceeded"):
            self._stats["late_solves"] += 1
            return _Solution(None, False, f"late solve ({ms:.0f} ms > {deadline:.0f} ms)", late=True)
        note = ""
        if not solved and np.all(np.isfinite(w)) and self._violation(sol, w, args) < FEASIBLE_TOL:
            # stopped early (iteration limit, slow progress) at a point that satisfies the dynamics and the input
            # limits: a usable plan, better than replaying a stale one
            self._stats["early_stops"] += 1
            note = f"solver stopped early ({status}); using its last, feasible iterate"
        elif not solved or not np.all(np.isfinite(w)):
            self._stats["solver_failures"] += 1
            return _Solution(None, False, f"solver failed ({status})")
        lam_g, lam_x = np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel()
        return _Solution(w, True, note, float(sol["f"]), lam_g, lam_x)

    @staticmethod
    def _violation(sol: dict[str, Any], w: np.ndarray, args: dict[str, Any]) -> float:
        """Largest violation of a bound or constraint at the solver's returned point."""
        g = np.asarray(sol["g"]).ravel()
        return float(
            max(np.max(args["lbg"] - g, initial=0.0), np.max(g - args["ubg"], initial=0.0),
                np.max(args["lbx"] - w, initial=0.0), np.max(w - args["ubx"], initial=0.0))
        )  # fmt: skip

    def _fallback(self, why: str, events: list[str], base: dict[str, Any]) -> PlannerCommand:
        """The previous plan's next input (a few ticks at most), else braking within the acceleration limit."""
        self._stats["fallbacks"] += 1
        s = self.settings
        if self._w is not None and self._reuse < s.max_plan_reuse:
            self._reuse += 1
            xs, us, slack = self._ocp.split(self._w)
            self._w = self._ocp.join(np.vstack([xs[1:], xs[-1:]]), np.vstack([us[1:], us[-1:]]), slack)
            u = us[min(1, len(us) - 1)]
            events.append(f"fallback: {why}; replaying the previous plan ({self._reuse}/{s.max_plan_reuse})")
            plan = xs[1:, :2].copy()
        else:
            self._stats["brakes"] += 1
            v, w = self._u_last
            dv, dw = s.max_accel_mps2 * self._dt, s.max_turn_accel_radps2 * self._dt
            u = np.array([np.sign(v) * max(abs(v) - dv, 0.0), np.sign(w) * max(abs(w) - dw, 0.0)])
            events.append(f"fallback: {why}; braking")
            plan = None
        self._u_last = np.asarray(u, dtype=float).copy()
        return PlannerCommand(float(u[0]), float(u[1]), plan, "fallback", tuple(events), **base)

    # ----- the paper's re-planning rule --------------------------------------------------------------------
    def _maybe_replan(self, t_s: float, xy: np.ndarray, predictions: list[PredictedPath], events: list[str]) -> bool:
        """Re-plan the global path from ``xy`` when a predicted obstacle meets it or the robot strayed from it.

        The paper's rule, with hysteresis so that the reference does not flip from side to side: a detour is taken
        only if it is itself free of predicted conflicts; after a re-plan (or a failed one) for a track, that track
        triggers none for ``replan_hold_s``; a conflict sooner than ``replan_min_lead_s`` is left to the MPC.
        """
        s, pb = self.settings, self.problem
        deviation = float(np.min(np.hypot(*(self._path - xy).T)))
        speed = s.ref_speed_fraction * pb.max_speed_mps
        clearance = pb.robot_radius_m + s.replan_clearance_m
        conflict = None
        if len(self._path) - self._progress > 1 and predictions:
            conflict = path_conflict(self._path[self._progress :], xy, speed, predictions, clearance, t_s=t_s)
            if conflict is not None and (
                t_s < self._hold_until.get(conflict.track_id, -np.inf) or conflict.time_s - t_s < s.replan_min_lead_s
            ):
                conflict = None
        if conflict is None and deviation <= s.replan_deviation_m:
            return False
        if conflict is not None:
            self._hold_until[conflict.track_id] = t_s + s.replan_hold_s
        try:
            path = self._roadmap.shortest_path(xy, pb.goal_m, None if conflict is None else conflict.blocked_discs_m)
        except NoPathError as err:
            if conflict is None:
                self._stats["replan_failures"] += 1
                events.append(f"re-plan failed: {err}")
            return False  # no way around the obstacle on the roadmap: keep the path, the MPC avoids it locally
        if conflict is not None and path_conflict(path, xy, speed, predictions, clearance, t_s=t_s) is not None:
            return False  # the detour meets an obstacle too: not worth switching
        self._set_global_path(path)
        self._stats["replans"] += 1
        why = (
            f"track {conflict.track_id} predicted on the path at t={conflict.time_s:.1f} s"
            if conflict is not None
            else f"{deviation:.2f} m off the global path"
        )
        events.append(f"replan: {why} (new path {polyline_length(path):.1f} m)")
        return True


def make_mpc_planner(**settings: Any) -> MpcPlanner:
    """The MPC planner with :class:`MpcSettings` fields as keywords (a scenario's ``[planner]`` table)."""
    known = {f.name for f in dataclasses.fields(MpcSettings)}
    if unknown := sorted(set(settings) - known):
        raise ValueError(f"unknown MPC settings {unknown}; expected some of {sorted(known)}")
    return MpcPlanner(MpcSettings(**settings))


def at_stages(pred: PredictedPath, t_s: float, dt_s: float, n: int) -> PredictedPath:
    """The prediction at the MPC's stages t_s + k dt_s, k = 1..n (for a step other than the control period).

    Means and covariances are interpolated linearly in time between its points, its first and last held outside.
    """
    times = np.asarray(pred.times_s, dtype=float).ravel()
    mu = np.asarray(pred.means_m, dtype=float).reshape(-1, 2)
    cov = np.asarray(pred.covariances, dtype=float).reshape(-1, 2, 2)
    if len(times) == 0 or len(times) != len(mu) or len(cov) != len(mu):
        return pred  # nothing to interpolate: the planner's own checks reject it
    at = t_s + dt_s * np.arange(1, n + 1)
    means = np.column_stack([np.interp(at, times, mu[:, i]) for i in range(2)])
    covs = np.stack([np.interp(at, times, cov[:, i, j]) for i in range(2) for j in range(2)], axis=1)
    return dataclasses.replace(pred, times_s=at, means_m=means, covariances=covs.reshape(n, 2, 2))


def _stage_values(pred: PredictedPath, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Means (N, 2) and covariances (N, 2, 2) of a prediction at the N stages (its last point held), or None."""
    cov = np.asarray(pred.covariances, dtype=float).reshape(-1, 2, 2)
    if (idx := stage_index(pred, n)) is None or not np.all(np.isfinite(cov)):
        return None
    return np.asarray(pred.means_m, dtype=float).reshape(-1, 2)[idx], cov[idx]
