"""Artificial potential field for moving obstacles, after Ge & Cui (2002).

S. S. Ge and Y. J. Cui, "Dynamic motion planning for mobile robots using potential field method", Autonomous
Robots 13 (2002) 207-222; the goal factor against GNRON ("goal non-reachable with obstacles nearby") is from
S. S. Ge and Y. J. Cui, "New potential functions for mobile robot path planning", IEEE T-RA 16 (2000).

The robot is a point mass driven by the virtual force F = -grad_p U - grad_v U of a potential on position p and
velocity v (the speed last commanded, along the current heading); each tick the commanded planar velocity is
u = v + F dt (at most the speed limit), and a heading controller turns u into (v, omega) for the unicycle. The
pieces:

- Attraction (relative position and velocity to the goal; the goal is fixed, so its velocity is zero)::

      U_att = a_p * (rho_g^2 / (2 r_q)          if rho_g <= r_q        (quadratic near the goal)
                     rho_g - r_q / 2)            otherwise             (conic far away)
            + a_v / 2 * |v_goal - v|^2
      F_att = a_p (p_g - p) / max(rho_g, r_q) + a_v (v_goal - v)

- Moving obstacles (Ge & Cui 2002, eq. 14-17): with n the unit vector from the robot to the obstacle, the
  approach speed v_RO = (v - v_obs) . n, the gap rho_s between the surfaces and the braking distance
  rho_m = v_RO^2 / (2 a_max)::

      U_mov = eta_m (1 / (rho_s - rho_m) - 1 / rho_0m)   if v_RO > 0 and rho_s - rho_m < rho_0m, else 0
      F_mov = -eta_m / (rho_s - rho_m)^2 (1 + v_RO / a_max) n
              + eta_m v_RO v_perp / (|p_obs - p| a_max (rho_s - rho_m)^2) n_perp

  (n_perp, v_perp: direction and size of the relative velocity across n; the second term steers the robot
  further the way it is already passing.) Obstacle position: the prediction's first mean; velocity: the
  difference of its first two means; radius inflated by ``sigma_inflation`` standard deviations.
- Static obstacles and walls (Khatib's FIRAS form, one term per shape of ``StaticMap.shape_distances``, whose
  gradient is the outward normal n_s)::

      U_stat = eta_s / 2 (1 / rho - 1 / rho_0s)^2   if rho < rho_0s, else 0
      F_stat = eta_s (1 / rho - 1 / rho_0s) / rho^2 n_s

- GNRON (Ge & Cui 2000): every repulsion is multiplied by f(rho_g) = (rho_g / r_g)^k (1 beyond r_g), so the
  total potential vanishes at the goal and the goal is its global minimum even with an obstacle next to it::

      F_rep = f (F_mov + F_stat) + f'(rho_g) (U_mov + U_stat) (p_g - p) / rho_g

  Ge & Cui use rho_g^k unscaled; dividing by r_g keeps the classical field beyond r_g, so the gains mean the
  same everywhere.
- Local minima (documented addition, on by default): when the goal distance has not dropped by
  ``stuck_progress_m`` over ``stuck_window_s``, a random walk in the style of Barraquand & Latombe's RPP adds a
  constant force in a random free direction (drawn from ``np.random.default_rng(problem.seed)``) for
  ``escape_duration_s``. It frees the robot from shallow traps (a box across the way); it cannot make a gap
  narrower than the repulsion's reach passable, which is the method's known weakness among closely spaced
  obstacles.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimation.field_types import check_field_types
from estimation.interfaces import PredictedPath
from estimation.models import wrap_angle
from planning.geometry import StaticMap
from planning.interfaces import (
    Planner,
    PlannerCommand,
    PlanningProblem,
    RobotState,
    _ProblemHolder,
    invalid_state_fallback,
    stop_command,
)

MIN_GAP_M = 0.02  # gaps (and gaps less braking distance) are floored here: the field stays finite on contact [m]
ESCAPE_DIRECTIONS = 16  # candidate directions of a random-walk escape
ESCAPE_PROBE_M = 0.6  # a candidate direction must be free this far ahead [m]
PLAN_PREVIEW_S = 1.0  # the recorded planned path holds the commanded velocity this long [s]
REVERSAL_RAD = 2.8  # beyond this heading error the turn keeps its previous direction [rad]


# --------------------------------------------------------------------------------------------------------------
# Potential terms (pure functions)
# --------------------------------------------------------------------------------------------------------------
def attractive_force(
    p_m: np.ndarray, v_mps: np.ndarray, goal_m: np.ndarray, gain_mps2: float, quad_radius_m: float, damping_ps: float
) -> np.ndarray:
    """F_att = a_p (p_g - p) / max(rho_g, r_q) + a_v (0 - v): pull to the goal, damp the velocity relative to it."""
    d = goal_m - p_m
    return gain_mps2 * d / max(float(np.hypot(*d)), quad_radius_m) - damping_ps * v_mps


def goal_factor(dist_goal_m: float, radius_m: float, exponent: float) -> tuple[float, float]:
    """GNRON factor f = (rho_g / r_g)^k inside r_g (1 beyond) and its derivative df / d rho_g [1/m]."""
    if dist_goal_m >= radius_m:
        return 1.0, 0.0
    if dist_goal_m <= 0.0:
        return 0.0, 0.0
    ratio = dist_goal_m / radius_m
    return ratio**exponent, exponent * ratio ** (exponent - 1.0) / radius_m


def static_repulsion(
    static_map: StaticMap, p_m: np.ndarray, robot_radius_m: float, gain: float, influence_m: float
) -> tuple[np.ndarray, float]:
    """Sum over static shapes of F_stat = eta_s (1/rho - 1/rho_0) / rho^2 n_s, and of U_stat; rho = gap to the robot.

    Every shape within reach contributes its own term (in a gap both sides push and balance), rather than only
    the nearest surface, which would flip from side to side.
    """
    d, normal = static_map.shape_distances(p_m[None, :])
    rho = np.maximum(d[0] - robot_radius_m, MIN_GAP_M)
    near = rho < influence_m
    if not np.any(near):
        return np.zeros(2), 0.0
    inv = 1.0 / rho[near] - 1.0 / influence_m
    force = np.sum((gain * inv / rho[near] ** 2)[:, None] * normal[0, near], axis=0)
    return force, float(np.sum(0.5 * gain * inv**2))


def moving_repulsion(
    p_m: np.ndarray,
    v_mps: np.ndarray,
    obstacles: np.ndarray,
    robot_radius_m: float,
    gain: float,
    influence_m: float,
    max_decel_mps2: float,
) -> tuple[np.ndarray, float]:
    """Ge & Cui's repulsion from moving discs (N, 5) = (x, y, vx, vy, radius): total F_mov (2,) and U_mov.

    Only obstacles the robot approaches (v_RO > 0) with rho_s - rho_m < rho_0 repel; see the module docstring.
    """
    if len(obstacles) == 0:
        return np.zeros(2), 0.0
    diff = obstacles[:, :2] - p_m[None, :]
    dist = np.maximum(np.hypot(diff[:, 0], diff[:, 1]), 1e-9)
    n = diff / dist[:, None]
    v_rel = v_mps[None, :] - obstacles[:, 2:4]
    v_ro = np.sum(v_rel * n, axis=1)
    across = v_rel - v_ro[:, None] * n
    v_perp = np.hypot(across[:, 0], across[:, 1])
    n_perp = np.where((v_perp > 1e-9)[:, None], across / np.maximum(v_perp, 1e-9)[:, None], 0.0)
    rho_s = np.maximum(dist - obstacles[:, 4] - robot_radius_m, MIN_GAP_M)
    rho_m = np.maximum(v_ro, 0.0) ** 2 / (2.0 * max_decel_mps2)
    margin = np.maximum(rho_s - rho_m, MIN_GAP_M)
    active = (v_ro > 0.0) & (margin < influence_m)
    if not np.any(active):
        return np.zeros(2), 0.0
    k = gain / margin[active] ** 2
    push = -(k * (1.0 + v_ro[active] / max_decel_mps2))[:, None] * n[active]
    steer = (k * v_ro[active] * v_perp[active] / (dist[active] * max_decel_mps2))[:, None] * n_perp[active]
    potential = gain * (1.0 / margin[active] - 1.0 / influence_m)
    return np.sum(push + steer, axis=0), float(np.sum(potential))


def obstacle_states(predictions: list[PredictedPath], sigma_inflation: float) -> np.ndarray:
    """(N, 5) discs (x, y, vx, vy, radius) from predictions: first mean, velocity of the first two, inflated radius."""
    rows = []
    for pred in predictions:
        means = np.asarray(pred.means_m, dtype=float)
        times = np.asarray(pred.times_s, dtype=float)
        if len(means) == 0 or not np.all(np.isfinite(means[:2])):
            continue
        vel = np.zeros(2)
        if len(means) > 1 and times[1] > times[0]:
            vel = (means[1] - means[0]) / (times[1] - times[0])
        cov = np.asarray(pred.covariances[0], dtype=float)
        sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov)[-1], 0.0))) if np.all(np.isfinite(cov)) else 0.0
        rows.append([means[0, 0], means[0, 1], vel[0], vel[1], pred.radius_m + sigma_inflation * sigma])
    return np.array(rows, dtype=float).reshape(-1, 5)


def unicycle_command(
    u_mps: np.ndarray,
    theta_rad: float,
    heading_gain_ps: float,
    max_speed_mps: float,
    max_turn_radps: float,
    prev_omega_radps: float = 0.0,
) -> tuple[float, float]:
    """(v, omega) that track the planar velocity u: omega = k * heading error, v = |u| cos(error), never reversing.

    With the error above 90 degrees the robot turns on the spot; in between it slows with cos(error). Near a
    full reversal (error beyond ``REVERSAL_RAD``) it keeps turning the way it already turns, so a desired
    direction that wobbles about straight behind does not flip the turn every tick.
    """
    speed = float(np.hypot(*u_mps))
    if speed < 1e-6:
        return 0.0, 0.0
    err = float(wrap_angle(np.arctan2(u_mps[1], u_mps[0]) - theta_rad))
    if abs(err) > REVERSAL_RAD and prev_omega_radps * err < 0.0:
        err = err - np.sign(err) * 2.0 * np.pi  # the same direction, reached the other way round
    omega = float(np.clip(heading_gain_ps * err, -max_turn_radps, max_turn_radps))
    return float(min(speed, max_speed_mps) * max(np.cos(err), 0.0)), omega


# --------------------------------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------------------------------
@dataclass
class PotentialFieldPlanner(_ProblemHolder, Planner):
    """Ge & Cui's dynamic potential field with the GNRON goal factor and an optional random-walk escape.

    Attributes:
        attractive_gain_mps2: a_p, the pull towards the goal beyond ``quadratic_radius_m`` [m/s^2].
        quadratic_radius_m: r_q, inside it the attraction falls linearly to zero at the goal [m].
        damping_ps: a_v, gain on the velocity relative to the (fixed) goal [1/s]; a_p / a_v is the cruise speed.
        static_gain: eta_s, strength of the static repulsion [m^4/s^2].
        static_influence_m: rho_0s, static shapes farther than this gap do not repel [m].
        moving_gain: eta_m, strength of the moving-obstacle repulsion [m^3/s^2].
        moving_influence_m: rho_0m, reach of the moving repulsion beyond the braking distance [m].
        max_decel_mps2: a_max, the robot's braking deceleration in rho_m = v_RO^2 / (2 a_max) [m/s^2].
        goal_factor_radius_m: r_g, inside it the repulsion is scaled by (rho_g / r_g)^k (GNRON) [m].
        goal_factor_exponent: k of the GNRON factor [-].
        sigma_inflation: obstacle radii grow by this many standard deviations of the prediction [-].
        heading_gain_ps: omega = heading_gain_ps * heading error [1/s].
        escape: enable the random-walk escape from local minima.
        stuck_window_s: progress is judged over this window [s].
        stuck_progress_m: less progress towards the goal than this over the window means stuck [m].
        escape_duration_s: length of one random walk [s].
        escape_gain_mps2: size of the random-walk force [m/s^2].
        horizon_steps: prediction steps wanted (the field uses the first two).
    """

    attractive_gain_mps2: float = 1.0
    quadratic_radius_m: float = 1.5
    damping_ps: float = 1.0
    static_gain: float = 0.1
    static_influence_m: float = 0.8
    moving_gain: float = 0.3
    moving_influence_m: float = 1.5
    max_decel_mps2: float = 1.0
    goal_factor_radius_m: float = 2.0
    goal_factor_exponent: float = 1.0
    sigma_inflation: float = 2.0
    heading_gain_ps: float = 6.0
    escape: bool = True
    stuck_window_s: float = 3.0
    stuck_progress_m: float = 0.15
    escape_duration_s: float = 2.0
    escape_gain_mps2: float = 1.5
    horizon_steps: int = 2
    name: str = field(default="apf", init=False)

    def __post_init__(self) -> None:
        """Refuse a setting of the wrong type, naming it."""
        check_field_types(self, f"{self.name} settings")

    def reset(self, problem: PlanningProblem) -> None:
        """Keep the problem, build the static map, seed the escape's random generator."""
        self._problem = problem
        self._map = problem.static_map()
        self._goal = np.asarray(problem.goal_m, dtype=float)
        self._rng = np.random.default_rng(problem.seed)
        self._progress: list[tuple[float, float]] = []  # (t, goal distance) over the stuck window
        self._escape_until_s = -np.inf
        self._escape_force = np.zeros(2)
        self._stats = {"escapes": 0}
        self._v_cmd_mps = self._omega_cmd_radps = 0.0

    def statistics(self) -> dict[str, Any]:
        """Number of random-walk escapes started in this episode."""
        return dict(self._stats)

    def field_force(self, p_m: np.ndarray, v_mps: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """Total virtual force F = F_att + F_rep (GNRON-scaled) at position p with velocity v [m/s^2]."""
        pb = self.problem
        to_goal = self._goal - p_m
        rho_g = float(np.hypot(*to_goal))
        f_att = attractive_force(p_m, v_mps, self._goal, self.attractive_gain_mps2, self.quadratic_radius_m,
                                 self.damping_ps)  # fmt: skip
        f_stat, u_stat = static_repulsion(self._map, p_m, pb.robot_radius_m, self.static_gain, self.static_influence_m)
        f_mov, u_mov = moving_repulsion(p_m, v_mps, obstacles, pb.robot_radius_m, self.moving_gain,
                                        self.moving_influence_m, self.max_decel_mps2)  # fmt: skip
        f, df = goal_factor(rho_g, self.goal_factor_radius_m, self.goal_factor_exponent)
        toward_goal = to_goal / rho_g if rho_g > 1e-9 else np.zeros(2)
        return f_att + f * (f_stat + f_mov) + df * (u_stat + u_mov) * toward_goal

    def _update_escape(self, t_s: float, p_m: np.ndarray, dist_goal_m: float) -> tuple[str, ...]:
        """Detect a local minimum (no progress over the window) and start a random walk; return its event."""
        if not self.escape or t_s < self._escape_until_s:
            return ()
        self._progress.append((t_s, dist_goal_m))
        self._progress = [(t, d) for t, d in self._progress if t >= t_s - self.stuck_window_s - 1e-9]
        t_first, d_first = self._progress[0]
        if t_s - t_first < self.stuck_window_s - 1e-9 or d_first - dist_goal_m >= self.stuck_progress_m:
            return ()
        angles = 2.0 * np.pi * np.arange(ESCAPE_DIRECTIONS) / ESCAPE_DIRECTIONS
        dirs = np.column_stack([np.cos(angles), np.sin(angles)])
        free = self._map.points_free(p_m[None, :] + ESCAPE_PROBE_M * dirs, self.problem.robot_radius_m)
        choices = np.flatnonzero(free) if np.any(free) else np.arange(ESCAPE_DIRECTIONS)
        pick = int(self._rng.choice(choices))
        self._escape_force = self.escape_gain_mps2 * dirs[pick]
        self._escape_until_s = t_s + self.escape_duration_s
        self._progress = []
        self._stats["escapes"] += 1
        heading_deg = np.degrees(angles[pick])
        return (f"escape: no progress for {self.stuck_window_s:g} s; random walk towards {heading_deg:.0f} deg",)

    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Integrate the virtual force for one period and steer the unicycle along the resulting velocity."""
        pb = self.problem
        if (fallback := invalid_state_fallback(robot)) is not None:
            self._v_cmd_mps = self._omega_cmd_radps = 0.0
            return fallback
        p = np.array([robot.x_m, robot.y_m])
        dist_goal = float(np.hypot(*(self._goal - p)))
        if dist_goal <= pb.goal_tolerance_m:
            self._v_cmd_mps = self._omega_cmd_radps = 0.0
            return stop_command("reached")
        # the point mass moves with the speed last commanded, along the heading the robot has now; the measured
        # speed would do in theory, but a drive's small steady lag then compounds tick after tick
        v = self._v_cmd_mps * np.array([np.cos(robot.theta_rad), np.sin(robot.theta_rad)])
        obstacles = obstacle_states(predictions, self.sigma_inflation)
        force = self.field_force(p, v, obstacles)
        events = self._update_escape(t_s, p, dist_goal)
        if t_s < self._escape_until_s:
            force = force + self._escape_force
        u = v + force * pb.control_period_s
        speed = float(np.hypot(*u))
        if speed > pb.max_speed_mps:
            u *= pb.max_speed_mps / speed
        v_cmd, omega = unicycle_command(u, robot.theta_rad, self.heading_gain_ps, pb.max_speed_mps,
                                        pb.max_turn_rate_radps, self._omega_cmd_radps)  # fmt: skip
        self._v_cmd_mps, self._omega_cmd_radps = v_cmd, omega
        preview = p[None, :] + u[None, :] * np.linspace(0.0, PLAN_PREVIEW_S, 11)[:, None]
        discs = None
        if len(obstacles):
            discs = np.column_stack([obstacles[:, :2], obstacles[:, 4] + pb.robot_radius_m])
        return PlannerCommand(v_cmd, omega, preview, "ok", events, obstacle_discs_m=discs)
