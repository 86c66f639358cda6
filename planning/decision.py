"""The decision algorithm of Xidias (2021), as Hassan & Saleem (2022, Sec. 4.3.1) use it as a baseline.

E. K. Xidias, "A decision algorithm for motion planning of car-like robots in dynamic environments",
Cybernetics and Systems (2021). Two stages: a path on the static map only, computed once; then, while the robot
follows it, a decision rule that changes the robot's *speed* when a moving obstacle comes near. Xidias judges
the risk by the time to collision (TTC); Hassan & Saleem describe the rule as: when an obstacle enters the
threshold region the robot slows down, it waits until the obstacle leaves, and it speeds up again once the
obstacle is beyond the threshold. This module implements that rule and never leaves the static path:

- Static route (once, at reset): Dijkstra (``scipy.sparse.csgraph``) on an 8-connected grid of cells that keep
  ``robot_radius + route_margin_m`` from every static surface, then a greedy line-of-sight shortcut
  (:func:`static_route`; Xidias uses a Bump-Surface and a genetic algorithm instead, the role is the same).
- Path following: pure pursuit with a lookahead point ``lookahead_m`` further along the route; the robot turns
  on the spot when that point is more than ``turn_in_place_rad`` off its heading.
- Threshold region, per predicted obstacle (the prediction's first mean, velocity from its first two means,
  radius grown by ``sigma_inflation`` standard deviations): the obstacle is *inside* when the gap between it
  and the robot is below ``threshold_radius_m`` or the TTC, for the robot driving on at cruise speed, is below
  ``ttc_threshold_s``. It is *in the way* when any of its predicted centres over the horizon comes within its
  radius + the robot's + ``way_margin_m`` of the route ahead (the robot's position and the next
  cruise speed x horizon metres of route).
- Decision: an obstacle inside and in the way -> stop and wait (status "waiting"); inside but not in the way ->
  slow to ``slow_fraction`` of cruise speed; none inside -> cruise. The obstacle waited for keeps the robot
  waiting until its predicted path no longer crosses the route ahead (so noisy TTCs do not end a wait early);
  then the robot goes on slowly while the obstacle is still inside, at cruise speed once it has left.
  Speed-ups are limited to ``accel_mps2``; slowing down is immediate.

What it does not do, on purpose: it never swerves around a moving obstacle and it does not back away from one
that comes at the waiting robot; the sources at hand (Xidias' abstract and summaries of the paper: TTC-based risk,
"modify the robot's path or velocity"; Hassan & Saleem: slow down and wait) describe no retreat, and Hassan &
Saleem's version changes only the speed. An obstacle that drives into the waiting robot therefore hits it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from estimation.field_types import check_field_types
from estimation.interfaces import PredictedPath
from estimation.models import wrap_angle
from planning.apf import obstacle_states
from planning.geometry import StaticMap, arc_lengths, point_at_arc_length
from planning.interfaces import (
    Planner,
    PlannerCommand,
    PlanningProblem,
    RobotState,
    _ProblemHolder,
    invalid_state_fallback,
    stop_command,
)

SNAP_RADIUS_M = 1.0  # a start or goal inside the clearance band is moved to the nearest free cell this close [m]
CORRIDOR_STEP_M = 0.1  # spacing of the route points ahead that the in-the-way test checks [m]
PROJECTION_BACK_M = 0.5  # the robot's progress along the route is searched this far back ... [m]
PROJECTION_AHEAD_M = 2.0  # ... and this far ahead of the previous progress (no jumps across loops) [m]
SHORTCUT_STEP_M = 0.05  # collision-check spacing along shortcut segments [m]


# --------------------------------------------------------------------------------------------------------------
# Static route: grid Dijkstra, then shortcut
# --------------------------------------------------------------------------------------------------------------
def free_cells(
    static_map: StaticMap, arena_m: tuple[float, float, float, float], cell_m: float, clearance_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell centres along x (nx,) and y (ny,) of a grid over the arena, and (ny, nx) True where a cell is free."""
    x_lo, x_hi, y_lo, y_hi = arena_m
    xs = x_lo + cell_m * (0.5 + np.arange(int(np.floor((x_hi - x_lo) / cell_m))))
    ys = y_lo + cell_m * (0.5 + np.arange(int(np.floor((y_hi - y_lo) / cell_m))))
    gx, gy = np.meshgrid(xs, ys)
    free = static_map.points_free(np.column_stack([gx.ravel(), gy.ravel()]), clearance_m)
    return xs, ys, free.reshape(len(ys), len(xs))


def _shifted(n: int, d: int) -> tuple[slice, slice]:
    """Index ranges of a cell and of its neighbour ``d`` cells on, along an axis of length ``n``."""
    return (slice(0, n - d), slice(d, n)) if d >= 0 else (slice(-d, n), slice(0, n + d))


def grid_graph(free: np.ndarray, cell_m: float):
    """Sparse 8-connected graph of the free cells (node = iy * nx + ix), edge weights the step lengths [m].

    A diagonal step needs both cells beside it free, so the path never cuts an obstacle's corner.
    """
    ny, nx = free.shape
    idx = np.arange(ny * nx).reshape(ny, nx)
    rows, cols, weights = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        (sr, dr), (sc, dc) = _shifted(ny, dy), _shifted(nx, dx)
        ok = free[sr, sc] & free[dr, dc]
        if dx and dy:  # diagonal: the two orthogonal neighbours must be free too
            ok &= free[dr, sc] & free[sr, dc]
        rows.append(idx[sr, sc][ok])
        cols.append(idx[dr, dc][ok])
        weights.append(np.full(int(ok.sum()), cell_m * np.hypot(dx, dy)))
    n = ny * nx
    return coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()


def nearest_free_node(xs: np.ndarray, ys: np.ndarray, free: np.ndarray, point_m: np.ndarray, what: str) -> int:
    """Node of the free cell nearest to ``point_m`` within ``SNAP_RADIUS_M``; else ``ValueError`` naming ``what``."""
    gx, gy = np.meshgrid(xs, ys)
    dist = np.hypot(gx - point_m[0], gy - point_m[1])
    dist[~free] = np.inf
    k = int(np.argmin(dist))
    if not np.isfinite(dist.ravel()[k]) or dist.ravel()[k] > SNAP_RADIUS_M:
        raise ValueError(f"the {what} {tuple(point_m)} is not within {SNAP_RADIUS_M} m of free space")
    return k


def shortcut(static_map: StaticMap, path_m: np.ndarray, clearance_m: float) -> np.ndarray:
    """Greedy line-of-sight shortcut: from each kept point jump to the farthest later point in free sight."""
    out = [path_m[0]]
    i = 0
    while i < len(path_m) - 1:
        later = path_m[i + 1 :]
        visible = static_map.segments_free(np.repeat(path_m[i][None, :], len(later), axis=0), later, clearance_m,
                                           SHORTCUT_STEP_M)  # fmt: skip
        i = i + 1 + (int(np.flatnonzero(visible)[-1]) if np.any(visible) else 0)
        out.append(path_m[i])
    return np.array(out)


def static_route(problem: PlanningProblem, cell_m: float, margin_m: float) -> np.ndarray:
    """(L, 2) route from start to goal around the static geometry: grid Dijkstra, then a shortcut.

    Cells must keep ``robot_radius_m + margin_m`` from every static surface. Raises ``ValueError`` when the
    start or goal is not near free space or the goal cannot be reached.
    """
    static_map = problem.static_map()
    clearance = problem.robot_radius_m + margin_m
    xs, ys, free = free_cells(static_map, problem.arena_m, cell_m, clearance)
    start, goal = np.asarray(problem.start_m, dtype=float), np.asarray(problem.goal_m, dtype=float)
    s_node = nearest_free_node(xs, ys, free, start, "start")
    g_node = nearest_free_node(xs, ys, free, goal, "goal")
    dist, pred = dijkstra(grid_graph(free, cell_m), directed=False, indices=s_node, return_predecessors=True)
    if not np.isfinite(dist[g_node]):
        raise ValueError(f"no route from {problem.start_m} to {problem.goal_m} keeps {clearance:.2f} m clearance")
    nodes = [g_node]
    while nodes[-1] != s_node:
        nodes.append(int(pred[nodes[-1]]))
    nx = len(xs)
    cells = np.array([[xs[k % nx], ys[k // nx]] for k in reversed(nodes)])
    path = np.vstack([start, cells, goal])
    # cells on the edge of the free band sit at exactly ``clearance``: allow the checks' sampling slack below it
    return shortcut(static_map, path, clearance - SHORTCUT_STEP_M)


# --------------------------------------------------------------------------------------------------------------
# Path following (pure pursuit) and the decision's geometry
# --------------------------------------------------------------------------------------------------------------
def project_on_path(path_m: np.ndarray, s_cum: np.ndarray, p_m: np.ndarray, s_min: float, s_max: float) -> float:
    """Arc length of the point of the path nearest to ``p_m``, searched only within [s_min, s_max] [m]."""
    a, ab = path_m[:-1], np.diff(path_m, axis=0)
    seg = np.maximum(np.hypot(ab[:, 0], ab[:, 1]), 1e-12)
    t = np.sum((p_m[None, :] - a) * ab, axis=1) / seg**2
    t = np.clip(t, np.clip((s_min - s_cum[:-1]) / seg, 0.0, 1.0), np.clip((s_max - s_cum[:-1]) / seg, 0.0, 1.0))
    dist = np.hypot(*(a + t[:, None] * ab - p_m[None, :]).T)
    dist[(s_cum[1:] < s_min) | (s_cum[:-1] > s_max)] = np.inf
    k = int(np.argmin(dist))
    return float(s_cum[k] + t[k] * seg[k])


def pure_pursuit(
    pose: np.ndarray, target_m: np.ndarray, speed_mps: float, max_turn_radps: float, turn_in_place_rad: float
) -> tuple[float, float]:
    """(v, omega) to the lookahead point: curvature kappa = 2 sin(alpha) / L_d, omega = v kappa.

    alpha is the bearing of the target from the heading and L_d its distance. Beyond ``turn_in_place_rad`` the
    robot turns on the spot (a differential drive can); a curvature the turn-rate limit cannot follow at this
    speed lowers the speed instead.
    """
    d = target_m - pose[:2]
    alpha = float(wrap_angle(np.arctan2(d[1], d[0]) - pose[2]))
    if abs(alpha) > turn_in_place_rad:
        return 0.0, float(np.sign(alpha) * max_turn_radps)
    kappa = 2.0 * np.sin(alpha) / max(float(np.hypot(*d)), 1e-6)
    v = speed_mps if abs(kappa) * speed_mps <= max_turn_radps else max_turn_radps / abs(kappa)
    return float(v), float(np.clip(v * kappa, -max_turn_radps, max_turn_radps))


def time_to_collision(rel_p_m: np.ndarray, rel_v_mps: np.ndarray, reach_m: float) -> float:
    """First t >= 0 with |rel_p + rel_v t| <= reach (constant velocities) [s]: 0 when touching, inf when never.

    Solves |p + v t|^2 = r^2, i.e. (v.v) t^2 + 2 (p.v) t + (p.p - r^2) = 0, for its smaller root.
    """
    c = float(rel_p_m @ rel_p_m) - reach_m**2
    if c <= 0.0:
        return 0.0
    a, b = float(rel_v_mps @ rel_v_mps), 2.0 * float(rel_p_m @ rel_v_mps)
    disc = b * b - 4.0 * a * c
    if a < 1e-12 or b >= 0.0 or disc < 0.0:
        return float("inf")
    return (-b - np.sqrt(disc)) / (2.0 * a)


def crosses_route(means_m: np.ndarray, route_points_m: np.ndarray, reach_m: float) -> bool:
    """True when any predicted centre (K, 2) comes within ``reach_m`` of any route point (M, 2)."""
    if len(means_m) == 0 or len(route_points_m) == 0:
        return False
    diff = means_m[:, None, :] - route_points_m[None, :, :]
    return bool(np.min(np.hypot(diff[..., 0], diff[..., 1])) < reach_m)


# --------------------------------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------------------------------
@dataclass
class DecisionPlanner(_ProblemHolder, Planner):
    """Follow a static route; slow down for obstacles in the threshold region, stop and wait for those in the way.

    Attributes:
        cell_m: grid cell of the static route's Dijkstra search [m].
        route_margin_m: the route keeps this much beyond the robot's radius from static surfaces [m].
        lookahead_m: pure-pursuit lookahead along the route [m].
        turn_in_place_rad: bearing of the lookahead point beyond which the robot turns on the spot [rad].
        cruise_fraction: cruise speed as a fraction of the robot's speed limit [-].
        slow_fraction: speed while an obstacle is inside the threshold region, as a fraction of cruise [-].
        accel_mps2: largest speed-up per second (slowing down is immediate) [m/s^2].
        goal_slow_radius_m: within this distance of the goal the speed ramps down linearly [m].
        threshold_radius_m: an obstacle whose gap to the robot is below this is inside the threshold region [m].
        ttc_threshold_s: ... as is one that the robot, driving on at cruise speed, would touch sooner than this [s].
        way_margin_m: extra gap between an obstacle's predicted path and the route ahead for "in the way" [m].
        sigma_inflation: obstacle radii grow by this many standard deviations of the prediction [-].
        horizon_steps: prediction steps checked for "in the way" (of the problem's control period).
    """

    cell_m: float = 0.1
    route_margin_m: float = 0.2
    lookahead_m: float = 0.6
    turn_in_place_rad: float = 1.0
    cruise_fraction: float = 1.0
    slow_fraction: float = 0.4
    accel_mps2: float = 1.0
    goal_slow_radius_m: float = 1.0
    threshold_radius_m: float = 1.5
    ttc_threshold_s: float = 2.5
    way_margin_m: float = 0.1
    sigma_inflation: float = 2.0
    horizon_steps: int = 25
    name: str = field(default="decision", init=False)

    def __post_init__(self) -> None:
        """Refuse a setting of the wrong type, naming it."""
        check_field_types(self, f"{self.name} settings")

    def reset(self, problem: PlanningProblem) -> None:
        """Plan the static route once (``ValueError`` if there is none) and start at its beginning."""
        self._problem = problem
        self._route = static_route(problem, self.cell_m, self.route_margin_m)
        self._s_cum = arc_lengths(self._route)
        self._s_m = 0.0
        self._mode = "go"
        self._blocker: int | None = None
        self._stats = {"waits": 0, "wait_time_s": 0.0, "slow_time_s": 0.0}
        self._route_changed = True

    def statistics(self) -> dict[str, Any]:
        """Number of waits, time spent waiting and time spent slowed down [s]."""
        return {k: round(v, 6) for k, v in self._stats.items()}

    def _assess(
        self, robot_xy: np.ndarray, ahead_m: np.ndarray, heading_v: np.ndarray, predictions: list[PredictedPath]
    ) -> tuple[list[int], list[int], np.ndarray | None]:
        """Track ids inside the threshold region, the ones in the way, and the (M, 3) discs considered.

        A track is in the way when it is inside and its predicted path crosses the route ahead; the track the
        robot already waits for stays in the way until its path no longer crosses (inside or not), so a wait
        ends when that obstacle has gone by, not when the time-to-collision test happens to flicker.
        """
        pb = self.problem
        inside, in_way, discs = [], [], []
        for pred in predictions:
            state = obstacle_states([pred], self.sigma_inflation)
            if not len(state):
                continue
            x, y, vx, vy, radius = state[0]
            reach = radius + pb.robot_radius_m
            discs.append([x, y, reach])
            rel_p = np.array([x, y]) - robot_xy
            gap = float(np.hypot(*rel_p)) - reach
            ttc = time_to_collision(rel_p, np.array([vx, vy]) - heading_v, reach)
            is_inside = gap < self.threshold_radius_m or ttc < self.ttc_threshold_s
            if is_inside:
                inside.append(pred.track_id)
            if not (is_inside or pred.track_id == self._blocker):
                continue
            means = np.asarray(pred.means_m, dtype=float)
            if crosses_route(means[np.all(np.isfinite(means), axis=1)], ahead_m, reach + self.way_margin_m):
                in_way.append(pred.track_id)
        return inside, in_way, (np.array(discs) if discs else None)

    def _transition(self, mode: str, blocker: int | None) -> tuple[str, ...]:
        """Events for a change of mode ("go", "slow", "wait") or of the obstacle waited for."""
        events: tuple[str, ...] = ()
        if mode == "wait" and (self._mode != "wait" or blocker != self._blocker):
            events = (f"waiting: track {blocker} inside the threshold region",)
            self._stats["waits"] += 1
        elif mode != "wait" and self._mode == "wait":
            events = (f"resuming: track {self._blocker} no longer in the way",)
        elif mode == "slow" and self._mode == "go":
            events = ("slowing: an obstacle inside the threshold region",)
        self._mode, self._blocker = mode, blocker
        return events

    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Pure pursuit along the static route at the speed the decision rule allows."""
        pb = self.problem
        if (fallback := invalid_state_fallback(robot)) is not None:
            return fallback
        pose = np.array([robot.x_m, robot.y_m, robot.theta_rad])
        dist_goal = float(np.hypot(*(np.asarray(pb.goal_m) - pose[:2])))
        replanned, self._route_changed = self._route_changed, False
        if dist_goal <= pb.goal_tolerance_m:
            return stop_command("reached", replanned=replanned, global_path_m=self._route)
        self._s_m = project_on_path(self._route, self._s_cum, pose[:2], self._s_m - PROJECTION_BACK_M,
                                    self._s_m + PROJECTION_AHEAD_M)  # fmt: skip
        target = point_at_arc_length(self._route, self._s_cum, self._s_m + self.lookahead_m)
        cruise = self.cruise_fraction * pb.max_speed_mps
        along = target - pose[:2]
        heading_v = cruise * along / max(float(np.hypot(*along)), 1e-9)
        reach_s = cruise * self.horizon_steps * pb.control_period_s
        ahead_s = self._s_m + np.arange(0.0, reach_s, CORRIDOR_STEP_M)
        ahead = np.vstack([pose[:2], point_at_arc_length(self._route, self._s_cum, ahead_s)])
        inside, in_way, discs = self._assess(pose[:2], ahead, heading_v, predictions)
        mode = "wait" if in_way else ("slow" if inside else "go")
        blocker = self._blocker if self._blocker in in_way else (in_way[0] if in_way else None)
        events = self._transition(mode, blocker)
        common = dict(planned_path_m=ahead, replanned=replanned, global_path_m=self._route, obstacle_discs_m=discs)
        if mode == "wait":
            self._stats["wait_time_s"] += pb.control_period_s
            return stop_command("waiting", events, **common)
        if mode == "slow":
            self._stats["slow_time_s"] += pb.control_period_s
        speed = cruise * (self.slow_fraction if mode == "slow" else 1.0)
        speed *= min(1.0, dist_goal / self.goal_slow_radius_m)
        speed = min(speed, max(robot.v_mps, 0.0) + self.accel_mps2 * pb.control_period_s)
        v, omega = pure_pursuit(pose, target, speed, pb.max_turn_rate_radps, self.turn_in_place_rad)
        return PlannerCommand(v, omega, status="ok", events=events, **common)
