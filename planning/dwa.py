"""Dynamic window approach (Fox, Burgard & Thrun 1997) steered by a navigation function (Brock & Khatib 1999).

At every tick:

1. **Dynamic window**: the (v, omega) reachable within one control period under the acceleration limits,
   intersected with the speed and turn-rate limits (and, where the problem gives the wheels, with what they
   can follow: :class:`planning.hybrid_astar.VelocityLimits`), sampled on a regular grid. Fox et al. centre the window
   on the measured velocity; here it is centred on the previous command, kept within one tick's acceleration
   of the measurement (a noisy or lagging measurement would otherwise make the commands jump).
2. **Roll-out**: every sample is held constant over ``prediction_time_s`` (:func:`planning.unicycle.rollout`,
   batched over the samples). A trajectory that passes through the goal ends there.
3. **Admissibility**: a trajectory is rejected if, within the prediction time, it comes closer than robot radius
   + margin to static geometry (:meth:`StaticMap.signed_distance`) or to a moving obstacle's predicted mean at
   the matching time; the berth kept from a moving obstacle widens with the time ahead
   (``prediction_growth_mps``), because the predicted velocity is uncertain. If every sample is rejected, the
   robot takes the one that collides latest (status "fallback"; braking, whenever braking is what helps).
4. **Objective** (a sum of small named critics, each scaled to [0, 1] by a physical constant, with a weight):
   progress along the static shortest path to the goal (the drop of the grid Dijkstra distance of
   :func:`planning.hybrid_astar.goal_distance_field`, which steers the window around blocks instead of into the
   local minimum in front of them), heading along that path at the trajectory's end, clearance (capped), speed.

The classic DWA scores the heading to the goal itself; with a block between the robot and the goal that heading
points into the block, which is the local minimum the global dynamic window (the navigation function) removes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimation.field_types import check_field_types
from estimation.interfaces import PredictedPath
from planning.hybrid_astar import VelocityLimits, goal_distance_field
from planning.interfaces import (
    Planner,
    PlannerCommand,
    PlanningProblem,
    RobotState,
    _ProblemHolder,
    invalid_state_fallback,
    stop_command,
)
from planning.unicycle import rollout

CLEARANCE_EPS_M = 1e-3  # how much closer than now the robot may get to something it already violates [m]
NOMINAL_CONTROL_PERIOD_S = 0.1  # control period assumed for ``horizon_steps`` before ``reset`` [s]


# ---------------------------------------------------------------------------------------------------------------
# The dynamic window
# ---------------------------------------------------------------------------------------------------------------
def dynamic_window(
    v_mps: float,
    omega_radps: float,
    speed_range_mps: tuple[float, float],
    max_turn_rate_radps: float,
    max_accel_mps2: float,
    max_turn_accel_radps2: float,
    dt_s: float,
) -> tuple[float, float, float, float]:
    """(v_lo, v_hi, omega_lo, omega_hi): velocities reachable within ``dt_s`` under the acceleration limits.

    V_d = [v - a dt, v + a dt] x [omega - alpha dt, omega + alpha dt], intersected with the admissible speeds and
    turn rates. The current velocity is first clipped to the limits (a measurement may overshoot them).
    """
    v_min, v_max = speed_range_mps
    v = min(max(v_mps, v_min), v_max)
    w = min(max(omega_radps, -max_turn_rate_radps), max_turn_rate_radps)
    dv, dw = max_accel_mps2 * dt_s, max_turn_accel_radps2 * dt_s
    return (
        max(v - dv, v_min),
        min(v + dv, v_max),
        max(w - dw, -max_turn_rate_radps),
        min(w + dw, max_turn_rate_radps),
    )


def window_samples(window: tuple[float, float, float, float], v_res_mps: float, w_res_radps: float) -> np.ndarray:
    """(N, 2) (v, omega) on a grid over the window, its edges included, spaced at most the resolutions."""
    v_lo, v_hi, w_lo, w_hi = window
    nv = max(int(math.ceil((v_hi - v_lo) / v_res_mps - 1e-9)), 0) + 1
    nw = max(int(math.ceil((w_hi - w_lo) / w_res_radps - 1e-9)), 0) + 1
    v, w = np.meshgrid(np.linspace(v_lo, v_hi, nv), np.linspace(w_lo, w_hi, nw), indexing="ij")
    return np.column_stack([v.ravel(), w.ravel()])


# ---------------------------------------------------------------------------------------------------------------
# Obstacles along the roll-outs
# ---------------------------------------------------------------------------------------------------------------
def centres_at(path: PredictedPath, times_s: np.ndarray) -> np.ndarray:
    """(K, 2) predicted centre of an obstacle at ``times_s``, interpolated linearly between predicted points.

    Beyond the predicted span the centre moves on with the velocity of the nearest segment; a prediction of a
    single point stands still.
    """
    t = np.asarray(path.times_s, dtype=float)
    m = np.asarray(path.means_m, dtype=float).reshape(-1, 2)
    q = np.asarray(times_s, dtype=float)
    if len(t) < 2:
        return np.tile(m[0], (len(q), 1))
    out = np.column_stack([np.interp(q, t, m[:, 0]), np.interp(q, t, m[:, 1])])
    v_first = (m[1] - m[0]) / max(t[1] - t[0], 1e-9)
    v_last = (m[-1] - m[-2]) / max(t[-1] - t[-2], 1e-9)
    out += np.minimum(q - t[0], 0.0)[:, None] * v_first + np.maximum(q - t[-1], 0.0)[:, None] * v_last
    return out


def obstacle_gaps(positions_m: np.ndarray, times_s: np.ndarray, predictions: list[PredictedPath]) -> np.ndarray:
    """(N, K, M) distance from the robot centre at positions (N, K, 2) and times (K,) to each obstacle's disc."""
    if not predictions:
        return np.full(positions_m.shape[:2] + (0,), np.inf)
    centres = np.stack([centres_at(p, times_s) for p in predictions], axis=1)  # (K, M, 2)
    radii = np.array([p.radius_m for p in predictions])
    return np.linalg.norm(positions_m[:, :, None, :] - centres[None], axis=-1) - radii


@dataclass(frozen=True)
class Rollouts:
    """The window's samples rolled out, with what the critics need.

    Attributes:
        inputs: (N, 2) (v, omega) of every sample.
        poses: (N, K, 3) poses at the prediction steps.
        valid: (N, K) steps that count (up to and including the one that reaches the goal).
        end: (N,) index of the last step that counts.
        at_goal: (N,) the trajectory reaches the goal.
        static_gap_m: (N, K) clearance of the robot disc from static geometry [m].
        obstacle_gap_m: (N, K, M) clearance of the robot disc from each moving obstacle [m].
    """

    inputs: np.ndarray
    poses: np.ndarray
    valid: np.ndarray
    end: np.ndarray
    at_goal: np.ndarray
    static_gap_m: np.ndarray
    obstacle_gap_m: np.ndarray


# ---------------------------------------------------------------------------------------------------------------
# The planner
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class DwaPlanner(_ProblemHolder, Planner):
    """Dynamic window approach with a static navigation function (see the module docstring).

    Attributes:
        max_accel_mps2: forward acceleration limit that bounds the window [m/s^2].
        max_turn_accel_radps2: turn acceleration limit that bounds the window [rad/s^2].
        velocity_resolution_mps: largest spacing of the sampled speeds [m/s].
        turn_resolution_radps: largest spacing of the sampled turn rates [rad/s].
        prediction_time_s: how long each sample is held and checked [s].
        min_speed_mps: slowest (most negative) forward speed allowed [m/s]; 0 = never reverse, as Fox et al.
            (with constant-velocity arcs, a robot allowed to reverse may back all the way to a goal behind it
            rather than turn round, which no arc of the window shows paying off).
        safety_margin_m: clearance kept beyond touching, from static and moving obstacles [m].
        progress_weight: weight of the progress critic (drop of the distance to the goal, per metre the robot
            could drive at full speed over the prediction time) [-].
        heading_weight: weight of the heading critic ((1 + cos of the angle to the shortest path's direction) / 2
            at the trajectory's end) [-].
        clearance_weight: weight of the clearance critic (smallest clearance over the trajectory, capped) [-].
        speed_weight: weight of the speed critic (v / max speed) [-].
        clearance_cap_m: clearance beyond which an obstacle does not matter to the clearance critic [m].
        field_cell_m: cell size of the grid Dijkstra distance-to-goal field [m].
        goal_reach_fraction: a trajectory reaches the goal within this fraction of the goal tolerance [-].
        prediction_growth_mps: the berth kept from a moving obstacle widens by this much per second ahead [m/s].
        window_from_command: centre the window on the previous command (within one tick's acceleration of the
            measured velocity); ``False``: on the measured velocity, as Fox et al.
    """

    max_accel_mps2: float = 1.0
    max_turn_accel_radps2: float = 3.0
    velocity_resolution_mps: float = 0.025
    turn_resolution_radps: float = 0.05
    prediction_time_s: float = 3.0
    min_speed_mps: float = 0.0
    safety_margin_m: float = 0.05
    progress_weight: float = 1.0
    heading_weight: float = 0.2
    clearance_weight: float = 0.2
    speed_weight: float = 0.1
    clearance_cap_m: float = 1.0
    field_cell_m: float = 0.1
    goal_reach_fraction: float = 0.5
    prediction_growth_mps: float = 0.15
    window_from_command: bool = True
    name: str = field(default="dwa", init=False)

    def __post_init__(self) -> None:
        """Refuse a setting of the wrong type, naming it."""
        check_field_types(self, f"{self.name} settings")

    @property
    def horizon_steps(self) -> int:
        """Steps of obstacle prediction wanted: the prediction time in control periods."""
        dt = self._problem.control_period_s if self._problem is not None else NOMINAL_CONTROL_PERIOD_S
        return max(int(math.ceil(self.prediction_time_s / dt - 1e-9)), 1)

    def reset(self, problem: PlanningProblem) -> None:
        """Build the distance-to-goal field of the static map."""
        self._problem = problem
        self._map = problem.static_map()
        self._goal = np.asarray(problem.goal_m, dtype=float)
        self._limits = VelocityLimits.of(problem)
        clearance = problem.robot_radius_m + self.safety_margin_m
        self._field = goal_distance_field(self._map, problem.arena_m, problem.goal_m, problem.goal_tolerance_m,
                                          clearance, self.field_cell_m)  # fmt: skip
        self._stats = {"ticks": 0, "fallbacks": 0, "samples": 0}
        self._last_command: tuple[float, float] | None = None

    def statistics(self) -> dict[str, Any]:
        """Ticks, fallbacks (no sample admissible, no way to the goal, a state not finite), samples scored."""
        return dict(self._stats) if self._problem is not None else {}

    def _rollouts(self, pose: np.ndarray, inputs: np.ndarray, t_s: float, predictions: list[PredictedPath]):
        """Roll every sample out over the prediction time and measure its clearances."""
        pb = self.problem
        dt, steps = pb.control_period_s, self.horizon_steps
        poses = rollout(np.broadcast_to(pose, (len(inputs), 3)), inputs, dt, steps)  # (N, K, 3)
        near_goal = np.hypot(*(poses[..., :2] - self._goal).transpose(2, 0, 1)) <= (
            self.goal_reach_fraction * pb.goal_tolerance_m
        )
        at_goal = near_goal.any(axis=1)
        end = np.where(at_goal, near_goal.argmax(axis=1), steps - 1)
        valid = np.arange(steps)[None, :] <= end[:, None]
        static = self._map.signed_distance(poses[..., :2].reshape(-1, 2)).reshape(len(inputs), steps)
        times = t_s + dt * np.arange(1, steps + 1)
        # the predicted velocity is uncertain: the farther ahead, the wider the berth
        spread = (pb.robot_radius_m + self.prediction_growth_mps * (times - t_s))[None, :, None]
        moving = obstacle_gaps(poses[..., :2], times, predictions) - spread
        return Rollouts(inputs, poses, valid, end, at_goal, static - pb.robot_radius_m, moving)

    def _first_violation(self, ro: Rollouts, static_now_m: float, obstacle_now_m: np.ndarray) -> np.ndarray:
        """(N,) index of the first step that comes closer than the margin to anything (K: none, admissible).

        Something already closer than the margin (an obstacle that came too close) only may not get closer.
        """
        static_need = min(self.safety_margin_m, static_now_m - CLEARANCE_EPS_M)
        obstacle_need = np.minimum(self.safety_margin_m, obstacle_now_m - CLEARANCE_EPS_M)
        ok = (ro.static_gap_m >= static_need) & np.all(ro.obstacle_gap_m >= obstacle_need, axis=-1)
        bad = ~ok & ro.valid
        return np.where(bad.any(axis=1), bad.argmax(axis=1), bad.shape[1])

    def _scores(self, ro: Rollouts, distance_now_m: float) -> np.ndarray:
        """(N,) weighted sum of the progress, heading, clearance and speed critics."""
        pb = self.problem
        rows = np.arange(len(ro.inputs))
        end_pose = ro.poses[rows, ro.end]
        left = np.where(ro.at_goal, 0.0, self._field.distance_at(end_pose[:, :2]))
        progress = (distance_now_m - left) / (pb.max_speed_mps * self.prediction_time_s)
        direction = self._field.descent_at(end_pose[:, :2])
        heading = np.cos(end_pose[:, 2]) * direction[:, 0] + np.sin(end_pose[:, 2]) * direction[:, 1]
        heading = np.where(ro.at_goal, 1.0, 0.5 * (1.0 + heading))
        gaps = np.minimum(ro.static_gap_m, ro.obstacle_gap_m.min(axis=-1, initial=np.inf))
        clearance = np.minimum(np.where(ro.valid, gaps, np.inf).min(axis=1), self.clearance_cap_m)
        speed = ro.inputs[:, 0] / pb.max_speed_mps
        return (
            self.progress_weight * progress
            + self.heading_weight * heading
            + self.clearance_weight * clearance / self.clearance_cap_m
            + self.speed_weight * speed
        )

    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Score the dynamic window's samples and send the best admissible (v, omega)."""
        cmd = self._command(t_s, robot, predictions)
        self._last_command = (cmd.v_mps, cmd.omega_radps) if cmd.status in ("ok", "fallback") else None
        return cmd

    def _window_centre(self, robot: RobotState) -> tuple[float, float]:
        """The velocity the window is built around: the previous command, kept within one tick's acceleration.

        Fox et al. build the window around the measured velocity; a measurement that is noisy or lags the command
        then makes the commands jump. Around the previous command (clipped to within one tick's acceleration of
        the measurement, so that a robot that cannot follow pulls the window back), they stay smooth.
        """
        v, w = robot.v_mps, robot.omega_radps
        if self._last_command is None or not self.window_from_command:
            return v, w
        dv, dw = (
            self.max_accel_mps2 * self.problem.control_period_s,
            self.max_turn_accel_radps2 * self.problem.control_period_s,
        )
        return min(max(self._last_command[0], v - dv), v + dv), min(max(self._last_command[1], w - dw), w + dw)

    def _command(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """The command of one tick (see :meth:`step`)."""
        pb = self.problem
        if (fallback := invalid_state_fallback(robot)) is not None:
            self._stats["fallbacks"] += 1
            return fallback
        pose = np.array([robot.x_m, robot.y_m, robot.theta_rad])
        if math.hypot(*(pose[:2] - self._goal)) <= pb.goal_tolerance_m:
            return stop_command("reached")
        self._stats["ticks"] += 1
        v0, w0 = self._window_centre(robot)
        window = dynamic_window(v0, w0, (self.min_speed_mps, self._limits.top_speed_mps),
                                pb.max_turn_rate_radps, self.max_accel_mps2, self.max_turn_accel_radps2,
                                pb.control_period_s)  # fmt: skip
        inputs = self._samples(window)
        self._stats["samples"] += len(inputs)
        ro = self._rollouts(pose, inputs, t_s, predictions)
        now = obstacle_gaps(pose[None, None, :2], np.array([t_s]), predictions)[0, 0] - pb.robot_radius_m
        discs = self._discs(predictions, t_s)
        distance_now = float(self._field.distance_at(pose[None, :2])[0])
        if not math.isfinite(distance_now):
            return self._fallback(ro, "the goal cannot be reached on the static map from here", discs)
        static_now = float(self._map.signed_distance(pose[None, :2])[0]) - pb.robot_radius_m
        first = self._first_violation(ro, static_now, now)
        ok = first == self.horizon_steps
        if not ok.any():
            return self._fallback(ro, f"all {len(inputs)} samples of the dynamic window collide", discs, first)
        scores = np.where(ok, self._scores(ro, distance_now), -np.inf)
        best = int(np.argmax(scores))
        v, w = (float(x) for x in inputs[best])
        path = np.concatenate([pose[None, :2], ro.poses[best, : ro.end[best] + 1, :2]])
        return PlannerCommand(v, w, path, "ok", obstacle_discs_m=discs)

    def _samples(self, window: tuple[float, float, float, float]) -> np.ndarray:
        """(N, 2) the window's grid samples the wheels can follow (if none can, all of them, turning less)."""
        inputs = window_samples(window, self.velocity_resolution_mps, self.turn_resolution_radps)
        ok = self._limits.feasible(inputs)
        if ok.any():
            return inputs[ok]
        limit = self._limits.turn_rate_limit(inputs[:, 0])
        return np.unique(np.column_stack([inputs[:, 0], np.clip(inputs[:, 1], -limit, limit)]), axis=0)

    def _discs(self, predictions: list[PredictedPath], t_s: float) -> np.ndarray | None:
        """(M, 3) the obstacles now, as discs inflated by the robot radius and the margin."""
        if not predictions:
            return None
        centres = np.array([centres_at(p, np.array([t_s]))[0] for p in predictions])
        radii = np.array([p.radius_m for p in predictions]) + self.problem.robot_radius_m + self.safety_margin_m
        return np.column_stack([centres, radii])

    def _fallback(self, ro: Rollouts, why: str, discs, first: np.ndarray | None = None) -> PlannerCommand:
        """The least bad sample when none is admissible (status "fallback").

        With ``first`` (each sample's first step closer than the margin), the samples that collide latest;
        otherwise those closest to standing still. Among them, the one whose closest approach comes latest, then
        the one that stays farthest away. Fox et al. brake when no velocity is admissible; with an obstacle closing
        in, a robot that stands still is hit, and the sample that collides latest is the braking one whenever
        braking is what helps (measured: fewer collisions in the paper's scenarios than braking to rest).
        """
        self._stats["fallbacks"] += 1
        if first is None:
            off = np.abs(ro.inputs[:, 0])
            candidates = np.flatnonzero(np.isclose(off, off.min()))
            action = "braking"
        else:
            candidates = np.flatnonzero(first == first.max())
            action = (
                f"taking the sample that collides latest (in {(first.max() + 1) * self.problem.control_period_s:.1f} s)"
            )
        gaps = np.minimum(ro.static_gap_m, ro.obstacle_gap_m.min(axis=-1, initial=np.inf))[candidates]
        order = np.lexsort((-gaps.min(axis=1), -np.argmin(gaps, axis=1)))
        v, w = (float(x) for x in ro.inputs[candidates[order[0]]])
        return PlannerCommand(v, w, None, "fallback", (f"fallback: DWA {why}; {action}",), obstacle_discs_m=discs)
