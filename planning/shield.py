"""A collision shield for a planner's command: check its next second against the predictions, else pick the safest.

An optimiser with softened constraints can return a plan that enters an obstacle (the slack was cheaper than
the detour, or the solve stopped early), and a fallback that replays an old plan knows nothing of the obstacle
that has moved since. The shield checks the intended motion over a short look-ahead against the predicted
obstacle cores (obstacle radius + robot radius + a small clearance; no uncertainty inflation: that is the
planner's business) and against the static map. When the intended motion stays clear it passes unchanged;
when it does not, the shield rolls out a fixed grid of constant-target commands (every speed from reverse to
full, every turn rate, each reached within the acceleration limits) and returns the one whose first predicted
contact comes latest, with the largest gap as the tie-break and the closeness to the intended command last.
This is a sampling-based safety filter in the spirit of the dynamic window approach (Fox et al. 1997),
evaluated with the same vectorised unicycle rollout as the planners; it is written here because no library
filters a unicycle command against predicted discs.

Predictions are read stage by stage: point k of a path is where the obstacle is ``k + 1`` control periods after
now (the planners' alignment), the last point held beyond the path's end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.field_types import check_field_types
from estimation.interfaces import PredictedPath
from planning.geometry import StaticMap

NO_CONTACT = np.inf  # time of first contact of a rollout that never touches anything [s]


@dataclass(frozen=True)
class ShieldSettings:
    """Settings of :class:`CommandShield`.

    Attributes:
        horizon_s: look-ahead of the check [s].
        clearance_m: gap kept beyond the obstacle's and the robot's radii [m].
        speeds: number of target speeds in the candidate grid (reverse limit to full speed).
        turn_rates: number of target turn rates in the candidate grid (full left to full right; odd keeps 0).
        override_lead_s: the shield replaces an intended command only if the best candidate's first contact is at
            least this much later (or never) [s]: a candidate that merely postpones the same contact is no better.
    """

    horizon_s: float = 1.5
    clearance_m: float = 0.05
    speeds: int = 7
    turn_rates: int = 9
    override_lead_s: float = 0.3

    def __post_init__(self) -> None:
        """Reject settings of the wrong type or that cannot work, naming the field."""
        check_field_types(self, "shield settings")
        checks = {
            "horizon_s": self.horizon_s > 0,
            "clearance_m": self.clearance_m >= 0,
            "speeds": self.speeds >= 2,
            "turn_rates": self.turn_rates >= 3,
            "override_lead_s": self.override_lead_s >= 0,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"invalid shield settings: {', '.join(f'{b}={getattr(self, b)!r}' for b in bad)}")


@dataclass(frozen=True)
class ShieldVerdict:
    """What the shield decided for one tick.

    Attributes:
        command: (2,) the command to send, v [m/s] and omega [rad/s].
        overridden: the intended command was replaced.
        first_contact_s: when the intended motion would first touch a core or a static shape [s] (inf: never).
        chosen_contact_s: the same for the command sent [s].
        min_gap_m: smallest predicted gap of the command sent over the look-ahead [m].
    """

    command: np.ndarray
    overridden: bool
    first_contact_s: float
    chosen_contact_s: float
    min_gap_m: float


def ramp_inputs(u_now: np.ndarray, targets: np.ndarray, steps: int, dv_max: float, dw_max: float) -> np.ndarray:
    """Inputs (C, steps, 2) that move from ``u_now`` to each of the (C, 2) targets by at most (dv, dw) a step."""
    k = np.arange(1, steps + 1)[None, :]
    dv = np.clip(targets[:, :1] - u_now[0], -dv_max * k, dv_max * k)
    dw = np.clip(targets[:, 1:] - u_now[1], -dw_max * k, dw_max * k)
    return np.stack([u_now[0] + dv, u_now[1] + dw], axis=-1)


def unicycle_rollouts(pose: np.ndarray, inputs: np.ndarray, dt_s: float, headings: bool = False) -> np.ndarray:
    """Positions (C, K, 2) after each of K steps of (C, K, 2) inputs from one pose, exact arcs per step.

    With ``headings``, states (C, K, 3): x [m], y [m], theta [rad].
    """
    c, steps, _ = inputs.shape
    xy = np.empty((c, steps, 3))
    x = np.full(c, pose[0], dtype=float)
    y = np.full(c, pose[1], dtype=float)
    th = np.full(c, pose[2], dtype=float)
    for k in range(steps):
        v, w = inputs[:, k, 0], inputs[:, k, 1]
        dth = w * dt_s
        # sin(dth/2)/(dth/2) -> 1 for straight motion: the chord of the arc
        chord = v * dt_s * np.sinc(dth / (2.0 * np.pi))
        mid = th + 0.5 * dth
        x, y, th = x + chord * np.cos(mid), y + chord * np.sin(mid), th + dth
        xy[:, k, 0], xy[:, k, 1], xy[:, k, 2] = x, y, th
    return xy if headings else xy[..., :2]


def stage_index(pred: PredictedPath, steps: int) -> np.ndarray | None:
    """Indices of a prediction's points at ``steps`` stages (its last point held), or None if it is not finite.

    Only the means and the radius are checked; the planners' stage alignment (point k is k + 1 periods ahead).
    """
    mu = np.asarray(pred.means_m, dtype=float).reshape(-1, 2)
    if len(mu) == 0 or not (np.all(np.isfinite(mu)) and np.isfinite(pred.radius_m)):
        return None
    return np.minimum(np.arange(steps), len(mu) - 1)


def stage_discs(predictions: list[PredictedPath], steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle centres (M, steps, 2) at the look-ahead stages and their radii (M,), finite predictions only."""
    centres, radii = [], []
    for pred in predictions:
        if (idx := stage_index(pred, steps)) is None:
            continue
        centres.append(np.asarray(pred.means_m, dtype=float).reshape(-1, 2)[idx])
        radii.append(float(pred.radius_m))
    if not centres:
        return np.zeros((0, steps, 2)), np.zeros(0)
    return np.stack(centres), np.array(radii)


@dataclass
class CommandShield:
    """Checks a planner's intended motion against predicted obstacle cores and picks the safest command if needed.

    Attributes:
        static_map: walls and static shapes (signed distance from their surfaces).
        robot_radius_m: radius of the robot footprint [m].
        v_range_mps: slowest (reverse, negative) and fastest forward speed [m/s].
        max_turn_rate_radps: turn-rate limit [rad/s].
        max_accel_mps2: limit on the change of v per second [m/s^2].
        max_turn_accel_radps2: limit on the change of omega per second [rad/s^2].
        dt_s: the control period, the step of the rollouts [s].
        max_wheel_speed_mps: fastest rim speed of a wheel [m/s] (``None``: unknown).
        wheel_separation_m: distance between the drive wheels [m] (``None``: unknown).
        settings: the shield's settings.
    """

    static_map: StaticMap
    robot_radius_m: float
    v_range_mps: tuple[float, float]
    max_turn_rate_radps: float
    max_accel_mps2: float
    max_turn_accel_radps2: float
    dt_s: float
    max_wheel_speed_mps: float | None = None
    wheel_separation_m: float | None = None
    settings: ShieldSettings = ShieldSettings()

    def __post_init__(self) -> None:
        """Build the candidate grid once (targets the wheels can reach)."""
        s = self.settings
        self.steps = max(1, int(round(s.horizon_s / self.dt_s)))
        v = np.linspace(self.v_range_mps[0], self.v_range_mps[1], s.speeds)
        w = np.linspace(-self.max_turn_rate_radps, self.max_turn_rate_radps, s.turn_rates)
        grid = np.array(np.meshgrid(v, w, indexing="ij")).reshape(2, -1).T
        if self.max_wheel_speed_mps is not None and self.wheel_separation_m:
            # scale a target the wheels cannot reach back along its own direction, keeping its curvature
            rim = np.abs(grid[:, 0]) + 0.5 * self.wheel_separation_m * np.abs(grid[:, 1])
            grid = grid * np.minimum(1.0, self.max_wheel_speed_mps / np.maximum(rim, 1e-9))[:, None]
        self.targets = np.unique(np.vstack([grid, [[0.0, 0.0]]]), axis=0)

    def gaps(self, xy: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Gaps (C, K) of rollout positions (C, K, 2) to the nearest obstacle core or static surface [m]."""
        c, k, _ = xy.shape
        static = self.static_map.signed_distance(xy.reshape(-1, 2)).reshape(c, k) - self.robot_radius_m
        if len(radii) == 0:
            return static
        d = np.linalg.norm(xy[:, None, :, :] - centres[None, :, :k, :], axis=-1)  # (C, M, K)
        moving = (d - radii[None, :, None] - self.robot_radius_m).min(axis=1)
        return np.minimum(static, moving) - self.settings.clearance_m

    def first_contact_s(self, gaps: np.ndarray) -> np.ndarray:
        """Time of the first stage with a negative gap, per row of (C, K) gaps (inf: none) [s]."""
        hit = gaps < 0.0
        first = np.argmax(hit, axis=1)
        return np.where(hit.any(axis=1), (first + 1) * self.dt_s, NO_CONTACT)

    def check(
        self,
        pose: np.ndarray,
        u_now: np.ndarray,
        intended: np.ndarray,
        predictions: list[PredictedPath],
        intended_path_m: np.ndarray | None = None,
    ) -> ShieldVerdict:
        """Pass ``intended`` if its motion stays clear over the look-ahead, else the safest grid command.

        Args:
            pose: (3,) robot x [m], y [m], theta [rad].
            u_now: (2,) the command the robot is executing (v [m/s], omega [rad/s]).
            intended: (2,) the planner's command.
            predictions: predicted obstacle paths, one point per control period from the next one.
            intended_path_m: (K, 2) the planner's own plan from the next stage (its positions are checked
                instead of holding ``intended``), or ``None``.
        """
        centres, radii = stage_discs(predictions, self.steps)
        if intended_path_m is not None and len(intended_path_m):
            idx = np.minimum(np.arange(self.steps), len(intended_path_m) - 1)
            own = np.asarray(intended_path_m, dtype=float)[idx][None]
        else:
            own = unicycle_rollouts(pose, self._ramps(u_now, intended[None]), self.dt_s)
        own_gaps = self.gaps(own, centres, radii)
        own_contact = float(self.first_contact_s(own_gaps)[0])
        if own_contact == NO_CONTACT:
            return ShieldVerdict(np.asarray(intended, float), False, own_contact, own_contact, float(own_gaps.min()))
        xy = unicycle_rollouts(pose, self._ramps(u_now, self.targets), self.dt_s)
        gaps = self.gaps(xy, centres, radii)
        contact = self.first_contact_s(gaps)
        # latest first contact, then the largest smallest gap, then the closest to what the planner wanted
        closeness = np.hypot(*(self.targets - intended).T)
        best = int(np.lexsort((closeness, -gaps.min(axis=1), -contact))[0])
        if contact[best] < own_contact + self.settings.override_lead_s:
            return ShieldVerdict(np.asarray(intended, float), False, own_contact, own_contact, float(own_gaps.min()))
        first = self._ramps(u_now, self.targets[best : best + 1])[0, 0]
        return ShieldVerdict(first, True, own_contact, float(contact[best]), float(gaps[best].min()))

    def escape_rollouts(
        self,
        pose: np.ndarray,
        u_now: np.ndarray,
        predictions: list[PredictedPath],
        steps: int,
        dt_s: float,
        toward_m: np.ndarray,
        count: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``count`` grid commands that stay clear longest over ``steps`` of ``dt_s``: states and inputs.

        Returns states (count, steps, 3) and inputs (count, steps, 2), best first: latest first contact, then the
        end nearest ``toward_m`` (x, y) [m]. Initial guesses for an optimiser whose plan enters an obstacle (a local
        minimum of the non-convex problem) that try the way round a sampled command finds.
        """
        centres, radii = stage_discs(predictions, steps)
        dv, dw = self.max_accel_mps2 * dt_s, self.max_turn_accel_radps2 * dt_s
        inputs = ramp_inputs(np.asarray(u_now, float), self.targets, steps, dv, dw)
        states = unicycle_rollouts(pose, inputs, dt_s, headings=True)
        gaps = self.gaps(states[..., :2], centres, radii)
        hit = gaps < 0.0
        contact = np.where(hit.any(axis=1), np.argmax(hit, axis=1), steps)
        progress = np.hypot(*(states[:, -1, :2] - np.asarray(toward_m, float)).T)
        order = np.lexsort((progress, -contact))[:count]
        return states[order], inputs[order]

    def _ramps(self, u_now: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Acceleration-limited inputs towards the (C, 2) targets over the look-ahead."""
        dv, dw = self.max_accel_mps2 * self.dt_s, self.max_turn_accel_radps2 * self.dt_s
        return ramp_inputs(np.asarray(u_now, float), targets, self.steps, dv, dw)
