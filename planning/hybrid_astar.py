"""Space-time hybrid A* for a differential drive: the paper's Table 4 baseline (Sedighi et al. 2019).

The paper compares its planner with hybrid A* "where the obstacle motion is assumed to follow a constant
velocity". This module is that baseline, built the way the method is usually built (Dolgov et al. 2010):

- **States** are continuous poses (x, y, theta); the **closed set** is a lattice of cells (x, y, theta and,
  while obstacles are predicted, time up to their horizon), so a cell is expanded once, from the cheapest pose
  that reached it.
- **Motion primitives** are constant (v, omega) arcs over ``primitive_duration_s``: full and half speed at
  several turn rates, turning on the spot, waiting, and (optionally) reversing. Their shapes are computed once
  in the robot frame with :func:`planning.unicycle.rollout` and only rotated and shifted at each expansion.
- **Cost** = arc length (reverse weighted) + a turn penalty + a time penalty (so waiting is not free).
- **Heuristic** = the 2-D shortest distance to the goal around the static obstacles (:func:`goal_distance_field`,
  an 8-connected grid Dijkstra computed once at reset), which is what lets A* go around blocks without flooding.
- **Static collision**: the signed distance to the static map stays >= robot radius + margin at every sample of
  a primitive (a lookup table of :meth:`StaticMap.signed_distance`, conservative by half a cell diagonal).
- **Moving obstacles**: each prediction's current position and mean velocity are extrapolated at constant
  velocity; a sample of a primitive at time t keeps the inflated clearance from every obstacle's position at t,
  widened by ``prediction_growth_mps`` per second ahead (the predicted velocity is uncertain).
  The extrapolation stops at ``obstacle_horizon_s``: after it each obstacle stays where it got to (a blocker
  that would vanish beyond the horizon invites plans that wait for it to vanish, for ever).
- **Analytic expansion**: from nodes near the goal, the single circular arc that ends on the goal is tried, the
  differential-drive counterpart of the Reeds-Shepp shot of car-like hybrid A*.

The planner re-plans at every tick with a bounded number of expansions and executes the first primitive of the
plan for one control period. When the budget runs out, it follows the partial plan to the node closest to the
goal, unless the rest of the previous plan is still clear and the new one does not end ``switch_margin_m``
closer (switching between partial plans at every tick makes the robot dither). When nothing makes progress, it
falls back (status "fallback") to the rest of the previous plan if that is still clear, else it brakes.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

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
from planning.unicycle import exact_step, rollout

HALF_DIAGONAL = math.sqrt(2.0) / 2.0  # half a cell's diagonal, in cells: how far a point is from its cell's centre
SOURCE_EPS_M = 1e-9  # a zero-weight edge would vanish from a sparse graph [m]
CLEARANCE_EPS_M = 1e-3  # how much closer than now the robot may get to something it already violates [m]
GRID_NEIGHBOURS = ((1, 0), (0, 1), (1, 1), (1, -1))  # the 8-neighbourhood, each edge once (undirected)


# ---------------------------------------------------------------------------------------------------------------
# Grids of the static map: distance to the goal (the heuristic) and clearance (the collision check)
# ---------------------------------------------------------------------------------------------------------------
def _grid_centres(arena_m: tuple[float, float, float, float], cell_m: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Origin (centre of cell (0, 0)) [m] and the shape (nx, ny) of a grid covering the arena (at least 2 x 2)."""
    x_lo, x_hi, y_lo, y_hi = arena_m
    nx = max(int(math.ceil((x_hi - x_lo) / cell_m)), 2)
    ny = max(int(math.ceil((y_hi - y_lo) / cell_m)), 2)
    return np.array([x_lo + 0.5 * cell_m, y_lo + 0.5 * cell_m]), (nx, ny)


def bilinear(grid: np.ndarray, origin_m: np.ndarray, cell_m: float, points_m: np.ndarray) -> np.ndarray:
    """Bilinear interpolation at points (K, 2) of a finite ``grid`` (nx, ny[, C]) given at ``origin + cell (i, j)``.

    Points outside the grid take the value at its edge.
    """
    p = np.asarray(points_m, dtype=float).reshape(-1, 2)
    shape = np.array(grid.shape[:2])
    u = np.minimum(np.maximum((p - origin_m) / cell_m, 0.0), shape - 1)  # np.clip is slower on small arrays
    i = np.minimum(u.astype(int), shape - 2)  # floor, as u >= 0
    fx, fy = u[:, 0] - i[:, 0], u[:, 1] - i[:, 1]
    if grid.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    i0, j0 = i[:, 0], i[:, 1]
    lower = (1.0 - fy) * grid[i0, j0] + fy * grid[i0, j0 + 1]
    upper = (1.0 - fy) * grid[i0 + 1, j0] + fy * grid[i0 + 1, j0 + 1]
    return (1.0 - fx) * lower + fx * upper


def nearest_cell(shape: tuple[int, ...], origin_m: np.ndarray, cell_m: float, points_m: np.ndarray) -> np.ndarray:
    """(K, 2) index of the grid cell (or node) nearest to each point (K, 2), clipped to the grid."""
    ij = np.rint((np.asarray(points_m, dtype=float).reshape(-1, 2) - origin_m) / cell_m).astype(int)
    return np.minimum(np.maximum(ij, 0), np.array(shape[:2]) - 1)


def cap_unreachable(distance_m: np.ndarray, cell_m: float) -> np.ndarray:
    """A finite copy of a distance grid: unreachable (infinite) cells capped ten cells above the largest value."""
    finite = np.isfinite(distance_m)
    ceiling = (distance_m[finite].max() if finite.any() else 0.0) + 10.0 * cell_m
    return np.where(finite, distance_m, ceiling)


@dataclass(frozen=True)
class GoalDistanceField:
    """Shortest distance to the goal around the static obstacles, on a grid (a navigation function).

    Attributes:
        origin_m: centre of cell (0, 0) [m].
        cell_m: cell size [m].
        distance_m: (nx, ny) distance from each cell centre to the goal [m]; ``inf`` where the goal cannot be
            reached. Cells too close to an obstacle hold the value of the nearest free cell plus the way to it.
        descent: (nx, ny, 2) unit direction of steepest descent of the distance (zero where it is flat).
        free: (nx, ny) cells whose centre has the clearance the field was built for (relaxed by half a diagonal).
    """

    origin_m: np.ndarray
    cell_m: float
    distance_m: np.ndarray
    descent: np.ndarray
    free: np.ndarray
    _capped_m: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        """Keep a finite copy for interpolation."""
        object.__setattr__(self, "_capped_m", cap_unreachable(self.distance_m, self.cell_m))

    def distance_at(self, points_m: np.ndarray) -> np.ndarray:
        """(K,) distance to the goal at points (K, 2), interpolated bilinearly [m]; ``inf`` in unreachable cells."""
        ij = nearest_cell(self.distance_m.shape, self.origin_m, self.cell_m, points_m)
        value = bilinear(self._capped_m, self.origin_m, self.cell_m, points_m)
        return np.where(np.isfinite(self.distance_m[ij[:, 0], ij[:, 1]]), value, np.inf)

    def cell_distance_at(self, points_m: np.ndarray) -> np.ndarray:
        """(K,) distance to the goal of the cell nearest to each point (K, 2) [m]; coarse, but fast.

        It differs from :meth:`distance_at` by at most half a cell diagonal (the field is 1-Lipschitz).
        """
        ij = nearest_cell(self.distance_m.shape, self.origin_m, self.cell_m, points_m)
        return self.distance_m[ij[:, 0], ij[:, 1]]

    def descent_at(self, points_m: np.ndarray) -> np.ndarray:
        """(K, 2) direction towards the goal along the shortest path at points (K, 2) (not always unit length)."""
        return bilinear(self.descent, self.origin_m, self.cell_m, points_m)


def _grid_edges(free: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges (a, b, length [m]) of the 8-connected graph of free cells; diagonals may not cut a blocked corner."""
    nx, ny = free.shape
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols, lengths = [], [], []
    for di, dj in GRID_NEIGHBOURS:
        # cell (i, j) and its neighbour (i + di, j + dj), over every (i, j) where both lie in the grid
        a = (slice(0, nx - di), slice(max(-dj, 0), ny - max(dj, 0)))
        b = (slice(di, nx), slice(max(dj, 0), ny - max(-dj, 0)))
        ok = free[a] & free[b]
        if di and dj:  # a diagonal step needs both cells it passes between free
            ok &= free[(slice(di, nx), a[1])] & free[(a[0], b[1])]
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
        lengths.append(np.full(int(ok.sum()), cell_m * math.hypot(di, dj)))
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(lengths)


def goal_distance_field(
    static_map: StaticMap,
    arena_m: tuple[float, float, float, float],
    goal_m: tuple[float, float],
    goal_tolerance_m: float,
    clearance_m: float,
    cell_m: float,
) -> GoalDistanceField:
    """Grid Dijkstra of the distance to the goal for a disc robot that needs ``clearance_m`` from static geometry.

    A cell is free when its centre is at least ``clearance_m - cell_m / sqrt(2)`` from every surface: the signed
    distance is 1-Lipschitz, so every point with the full clearance lies in a free cell and the grid is a
    relaxation (it never blocks a way the robot can take). Free cells within the goal tolerance are the sources,
    at their straight distance to the goal. Raises ``ValueError`` when no free cell lies within the tolerance
    (the goal is buried in static geometry).
    """
    origin, (nx, ny) = _grid_centres(arena_m, cell_m)
    xs, ys = origin[0] + cell_m * np.arange(nx), origin[1] + cell_m * np.arange(ny)
    centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    free = (static_map.signed_distance(centres) >= clearance_m - HALF_DIAGONAL * cell_m).reshape(nx, ny)
    to_goal = np.hypot(*(centres - np.asarray(goal_m, dtype=float)).T)
    sources = np.flatnonzero(free.ravel() & (to_goal <= max(goal_tolerance_m, HALF_DIAGONAL * cell_m)))
    if len(sources) == 0:
        raise ValueError(f"goal {tuple(goal_m)} is inside static geometry (no free cell within its tolerance)")
    rows, cols, lengths = _grid_edges(free, cell_m)
    virtual = nx * ny  # one extra node joined to every source cell: a multi-source Dijkstra with offsets
    rows = np.concatenate([rows, np.full(len(sources), virtual)])
    cols = np.concatenate([cols, sources])
    lengths = np.concatenate([lengths, np.maximum(to_goal[sources], SOURCE_EPS_M)])
    graph = csr_matrix((lengths, (rows, cols)), shape=(virtual + 1, virtual + 1))
    dist = dijkstra(graph, directed=False, indices=virtual)[:virtual].reshape(nx, ny)
    dist = np.where(free, dist, np.inf)
    if not free.all():
        # cells next to obstacles: the nearest free cell's distance plus the straight way to it
        gap, (ii, jj) = distance_transform_edt(~free, sampling=cell_m, return_indices=True)
        dist = np.where(free, dist, dist[ii, jj] + gap)
    gx, gy = np.gradient(cap_unreachable(dist, cell_m), cell_m)
    norm = np.maximum(np.hypot(gx, gy), 1e-12)  # a flat spot has no direction (zero)
    return GoalDistanceField(origin, cell_m, dist, -np.stack([gx / norm, gy / norm], axis=-1), free)


@dataclass(frozen=True)
class ClearanceGrid:
    """:meth:`StaticMap.signed_distance` sampled on a grid: a fast lookup of a lower bound of the clearance.

    Attributes:
        origin_m: position of node (0, 0) [m].
        cell_m: node spacing [m].
        distance_m: (nx, ny) signed distance at the nodes [m]; the border nodes are ``-inf`` (off the map).
    """

    origin_m: np.ndarray
    cell_m: float
    distance_m: np.ndarray

    def lower_bound_at(self, points_m: np.ndarray) -> np.ndarray:
        """(K,) a lower bound of the signed distance at points (K, 2) [m]: the nearest node's minus half a diagonal.

        Sound because the signed distance is 1-Lipschitz and no point is farther than half a diagonal from its
        nearest node; points off the grid clip to its border and get ``-inf``.
        """
        ij = nearest_cell(self.distance_m.shape, self.origin_m, self.cell_m, points_m)
        return self.distance_m[ij[:, 0], ij[:, 1]] - HALF_DIAGONAL * self.cell_m


def clearance_grid(static_map: StaticMap, arena_m: tuple[float, float, float, float], cell_m: float) -> ClearanceGrid:
    """Sample the static map's signed distance on nodes every ``cell_m`` over the arena, with a ``-inf`` border."""
    x_lo, x_hi, y_lo, y_hi = arena_m
    nx = int(math.ceil((x_hi - x_lo) / cell_m)) + 1
    ny = int(math.ceil((y_hi - y_lo) / cell_m)) + 1
    xs, ys = x_lo + cell_m * np.arange(nx), y_lo + cell_m * np.arange(ny)
    nodes = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    dist = np.pad(static_map.signed_distance(nodes).reshape(nx, ny), 1, constant_values=-np.inf)
    return ClearanceGrid(np.array([x_lo - cell_m, y_lo - cell_m]), cell_m, dist)


# ---------------------------------------------------------------------------------------------------------------
# Moving obstacles under the constant-velocity assumption
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ConstantVelocityObstacles:
    """Moving obstacles as discs at constant velocity from now (t = 0 is the planning tick).

    Attributes:
        positions_m: (M, 2) centres now [m].
        velocities_mps: (M, 2) velocities [m/s].
        min_distance_m: (M,) centre distance the robot must keep from each now [m].
        horizon_s: the extrapolation stops here: after it, each obstacle stays where it got to [s].
        growth_mps: the distance to keep grows by this much per second ahead (up to the horizon), for the error
            of the predicted velocity [m/s].
    """

    positions_m: np.ndarray
    velocities_mps: np.ndarray
    min_distance_m: np.ndarray
    horizon_s: float
    growth_mps: float = 0.0

    @property
    def count(self) -> int:
        """Number of obstacles."""
        return len(self.positions_m)

    def clear(self, points_m: np.ndarray, times_s: np.ndarray) -> np.ndarray:
        """Which rows of points (P, S, 2) at times (S,) or (P, S) [s from now] keep every minimum distance (P,)."""
        if self.count == 0:
            return np.ones(points_m.shape[0], dtype=bool)
        t = np.minimum(np.broadcast_to(times_s, points_m.shape[:2]), self.horizon_s)  # frozen after the horizon
        centres = self.positions_m + t[..., None, None] * self.velocities_mps  # (P, S, M, 2)
        need = self.min_distance_m + self.growth_mps * t[..., None]
        return (np.linalg.norm(points_m[:, :, None, :] - centres, axis=-1) >= need).all(axis=(1, 2))


def constant_velocity_state(path: PredictedPath, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Position at ``t_s`` [m] and velocity [m/s] of a prediction, as a constant-velocity obstacle.

    The velocity is the least-squares slope of the predicted means over time (the mean velocity of the
    prediction; for a constant-velocity prediction, exactly its velocity); the position is the first mean moved
    back (or on) to ``t_s`` with it. A single-point prediction stands still.
    """
    times = np.asarray(path.times_s, dtype=float)
    means = np.asarray(path.means_m, dtype=float).reshape(-1, 2)
    if len(times) < 2 or np.ptp(times) <= 0.0:
        return means[0].copy(), np.zeros(2)
    tc = times - times.mean()
    velocity = (tc @ (means - means.mean(axis=0))) / (tc @ tc)
    return means[0] + (t_s - times[0]) * velocity, velocity


# ---------------------------------------------------------------------------------------------------------------
# Motion primitives
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VelocityLimits:
    """What (v, omega) the robot can be commanded: speed and turn-rate limits and, where known, its wheels'.

    With wheel separation L and rim speed limit W known, a command is feasible only if |v| + |omega| L / 2 <= W
    (beyond it a wheel saturates and the robot turns less than it was told).

    Attributes:
        max_speed_mps: forward speed limit [m/s].
        max_turn_rate_radps: turn-rate limit [rad/s].
        half_separation_m: half the distance between the drive wheels [m] (``None``: unknown).
        max_wheel_speed_mps: fastest rim speed of a wheel [m/s] (``None``: unknown).
    """

    max_speed_mps: float
    max_turn_rate_radps: float
    half_separation_m: float | None = None
    max_wheel_speed_mps: float | None = None

    @classmethod
    def of(cls, problem: PlanningProblem) -> VelocityLimits:
        """The limits of a planning problem."""
        known = problem.wheel_separation_m is not None and problem.max_wheel_speed_mps is not None
        half = 0.5 * problem.wheel_separation_m if known else None
        return cls(
            problem.max_speed_mps, problem.max_turn_rate_radps, half, problem.max_wheel_speed_mps if known else None
        )

    @property
    def top_speed_mps(self) -> float:
        """Fastest feasible straight-line speed [m/s]."""
        return min(self.max_speed_mps, self.max_wheel_speed_mps or math.inf)

    def turn_rate_limit(self, speed_mps: float | np.ndarray) -> np.ndarray:
        """Largest feasible |omega| at forward speed(s) ``speed_mps`` [rad/s] (0 where the speed itself is not)."""
        speed = np.abs(np.asarray(speed_mps, dtype=float))
        if self.half_separation_m is None:
            return np.full_like(speed, self.max_turn_rate_radps)
        return np.clip((self.max_wheel_speed_mps - speed) / self.half_separation_m, 0.0, self.max_turn_rate_radps)

    def feasible(self, inputs: np.ndarray) -> np.ndarray:
        """(N,) which (v, omega) rows (N, 2) are within every limit."""
        v, w = inputs[:, 0], inputs[:, 1]
        return (np.abs(v) <= self.top_speed_mps + 1e-9) & (np.abs(w) <= self.turn_rate_limit(v) + 1e-9)


def motion_primitives(limits: VelocityLimits, allow_reverse: bool) -> np.ndarray:
    """(P, 2) constant (v, omega) inputs of the motion primitives, all within ``limits``.

    Full speed at 5 turn rates, half speed at 3, turning on the spot both ways, waiting and, if allowed,
    reversing straight at half speed; each turn rate is a fraction of the largest feasible at its speed.
    """
    v = limits.top_speed_mps
    prims = [(v, k * limits.turn_rate_limit(v)) for k in (-1.0, -0.5, 0.0, 0.5, 1.0)]
    prims += [(0.5 * v, k * limits.turn_rate_limit(0.5 * v)) for k in (-1.0, 0.0, 1.0)]
    prims += [(0.0, -limits.turn_rate_limit(0.0)), (0.0, limits.turn_rate_limit(0.0)), (0.0, 0.0)]
    if allow_reverse:
        prims.append((-0.5 * v, 0.0))
    unique = dict.fromkeys((float(a), float(b) + 0.0) for a, b in prims)  # a wheel limit can merge turn rates
    return np.array(list(unique), dtype=float)


def primitive_shapes(primitives: np.ndarray, duration_s: float, samples: int) -> np.ndarray:
    """(P, S, 3) poses along every primitive from the origin facing +x, at S equal steps of the duration."""
    return rollout(np.zeros((len(primitives), 3)), primitives, duration_s / samples, samples)


def place_shapes(shapes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(P, S, 3) primitive poses moved from the origin to ``pose`` (x, y, theta): rotate, then shift."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out = np.empty_like(shapes)
    out[..., 0] = pose[0] + c * shapes[..., 0] - s * shapes[..., 1]
    out[..., 1] = pose[1] + s * shapes[..., 0] + c * shapes[..., 1]
    out[..., 2] = pose[2] + shapes[..., 2]
    return out


def arc_to_point(pose: np.ndarray, target_m: np.ndarray, limits: VelocityLimits):
    """The circular arc from ``pose`` tangent to its heading that ends on ``target_m``, or ``None`` if behind.

    In the robot frame the target lies at distance d and bearing a; the arc through it has curvature
    kappa = 2 sin(a) / d and length L = d a / sin(a). Speed is the largest within the limits: |kappa| v within
    the turn rate and, with wheels known, v (1 + |kappa| L / 2) within the wheel speed.
    Returns (v [m/s], omega [rad/s], duration [s], length [m]).
    """
    dx, dy = target_m[0] - pose[0], target_m[1] - pose[1]
    dist = math.hypot(dx, dy)
    bearing = float(wrap_angle(math.atan2(dy, dx) - pose[2]))
    if dist < 1e-9 or abs(bearing) >= 0.5 * math.pi:
        return None
    kappa = 2.0 * math.sin(bearing) / dist
    length = dist if abs(bearing) < 1e-9 else dist * bearing / math.sin(bearing)
    v = min(limits.max_speed_mps, limits.max_turn_rate_radps / max(abs(kappa), 1e-12))
    if limits.half_separation_m is not None:
        v = min(v, limits.max_wheel_speed_mps / (1.0 + abs(kappa) * limits.half_separation_m))
    return v, kappa * v, length / v, length


# ---------------------------------------------------------------------------------------------------------------
# The search
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class _Node:
    """A search node: the pose it ends at, its cost, and the primitive (or analytic arc) from its parent."""

    pose: np.ndarray
    g: float
    h: float
    time_s: float
    parent: int
    command: tuple[float, float]
    samples: np.ndarray  # (S, 3) poses along the primitive from the parent (the last one is ``pose``)
    sample_times_s: np.ndarray  # (S,) times of those poses [s from now]
    at_goal: bool = False


class _PlanRest(NamedTuple):
    """What is left of the previous plan.

    Attributes:
        command: the (v, omega) of its primitive now.
        path_m: (K, 2) its positions from now on [m].
        end_h: cost-to-go estimate at its last node [m].
        complete: it ends at the goal.
        cost_m: its cost from now to its end [m].
        drift_m: how far the robot is from where the plan expected it now [m].
    """

    command: tuple[float, float]
    path_m: np.ndarray
    end_h: float
    complete: bool
    cost_m: float
    drift_m: float


@dataclass
class SearchResult:
    """Outcome of one search.

    Attributes:
        nodes: the plan from the root (excluded) to its last node; empty when there is none.
        complete: the plan ends at the goal (otherwise it is the partial plan to the node closest to it).
        expansions: nodes expanded.
        reason: why there is no (complete) plan, for the events.
    """

    nodes: list[_Node]
    complete: bool
    expansions: int
    reason: str = ""


@dataclass
class _Search:
    """One hybrid A* search from the robot's pose: the settings of this tick and the open and closed sets."""

    planner: HybridAStarPlanner
    obstacles: ConstantVelocityObstacles
    static_min_m: float
    nodes: list[_Node] = field(default_factory=list)
    open_heap: list[tuple[float, int]] = field(default_factory=list)
    node_keys: list[tuple[int, int, int, int] | None] = field(default_factory=list)
    best_g: dict[tuple[int, int, int, int] | None, float] = field(default_factory=dict)
    closed: set[tuple[int, int, int, int] | None] = field(default_factory=set)

    def keys(self, poses: np.ndarray, time_s: float) -> list[tuple[int, int, int, int]]:
        """Closed-set cells of poses (P, 3): x, y, heading and, while obstacles are predicted, the time layer."""
        hp = self.planner
        ix = np.floor((poses[:, 0] - hp._arena_m[0]) / hp.xy_cell_m).astype(int).tolist()
        iy = np.floor((poses[:, 1] - hp._arena_m[2]) / hp.xy_cell_m).astype(int).tolist()
        ih = (np.rint(poses[:, 2] / hp.heading_cell_rad).astype(int) % hp._heading_cells).tolist()
        it = min(math.floor(time_s / hp.time_cell_s), hp._time_layers) if self.obstacles.count else 0
        return [(a, b, c, it) for a, b, c in zip(ix, iy, ih, strict=True)]

    def heuristic(self, points_m: np.ndarray) -> np.ndarray:
        """Cost-to-go estimate: the static shortest distance (of the nearest cell), plus its time at full speed."""
        return self.planner._heuristic_per_m * self.planner._field.cell_distance_at(points_m)

    def push(self, node: _Node, key: tuple[int, int, int, int] | None) -> None:
        """Add a node to the open set unless its cell is closed or holds a cheaper node (``key`` None: a goal)."""
        if key in self.closed or node.g >= self.best_g.get(key, math.inf):
            return
        if key is not None:
            self.best_g[key] = node.g
        self.nodes.append(node)
        self.node_keys.append(key)
        heapq.heappush(self.open_heap, (node.g + node.h, len(self.nodes) - 1))

    def samples_clear(self, poses: np.ndarray, times_s: np.ndarray) -> np.ndarray:
        """(P,) which of the pose rows (P, S, 3) at times (P, S) or (S,) keep clear of everything."""
        static_ok = self.planner._clearance.lower_bound_at(poses[..., :2].reshape(-1, 2)) >= self.static_min_m
        static_ok = static_ok.reshape(poses.shape[:2]).all(axis=1)
        return static_ok & self.obstacles.clear(poses[..., :2], times_s)

    def expand(self, index: int) -> None:
        """Push every collision-free primitive from node ``index``, ending those that pass the goal at the goal."""
        hp, parent = self.planner, self.nodes[index]
        poses = place_shapes(hp._shapes, parent.pose)
        times = parent.time_s + hp._sample_times_s
        h = self.heuristic(poses[:, -1, :2])
        ok = np.flatnonzero(self.samples_clear(poses, times) & np.isfinite(h))
        first_hit = [-1] * len(poses)
        if math.hypot(parent.pose[0] - hp._goal[0], parent.pose[1] - hp._goal[1]) <= hp._goal_check_m:
            near = np.hypot(poses[..., 0] - hp._goal[0], poses[..., 1] - hp._goal[1]) <= hp._goal_reach_m  # (P, S)
            first_hit = np.where(near.any(axis=1), near.argmax(axis=1), -1).tolist()
        keys, h = self.keys(poses[:, -1], float(times[-1])), h.tolist()
        for p in ok.tolist():
            cmd, j = hp._primitive_inputs[p], first_hit[p]
            if j >= 0:  # the primitive passes the goal: the plan ends at its first sample inside
                g = parent.g + (j + 1) / hp.primitive_samples * hp._primitive_costs[p]
                self.push(
                    _Node(poses[p, j], g, 0.0, times[j], index, cmd, poses[p, : j + 1], times[: j + 1], True), None
                )
            else:
                g = parent.g + hp._primitive_costs[p]
                self.push(_Node(poses[p, -1], g, h[p], times[-1], index, cmd, poses[p], times), keys[p])
        if parent.h <= hp._analytic_h_m:
            self.try_analytic(index)

    def try_analytic(self, index: int) -> None:
        """Push the single arc from node ``index`` to the goal if it is collision-free (the analytic expansion)."""
        hp, parent = self.planner, self.nodes[index]
        arc = arc_to_point(parent.pose, hp._goal, hp._limits)
        if arc is None:
            return
        v, w, duration, length = arc
        n = max(int(math.ceil(length / hp.analytic_step_m)), 1)
        dt = duration * np.arange(1, n + 1) / n
        # exact_step broadcasts over its time step too: every pose along the arc in one call
        poses = exact_step(np.broadcast_to(parent.pose, (n, 3)), np.array([v, w]), dt)
        times = parent.time_s + dt
        if not self.samples_clear(poses[None], times[None])[0]:
            return
        cost = parent.g + length + hp.turn_weight_m_per_rad * abs(w) * duration + hp.time_weight_m_per_s * duration
        self.push(_Node(poses[-1], cost, 0.0, times[-1], index, (v, w), poses, times, True), None)

    def path_to(self, index: int) -> list[_Node]:
        """The nodes from the root (excluded) to node ``index``."""
        out = []
        while index > 0:
            out.append(self.nodes[index])
            index = self.nodes[index].parent
        return out[::-1]

    def run(self, root_pose: np.ndarray) -> SearchResult:
        """A* from ``root_pose`` until the goal is popped, the open set empties or the budget runs out."""
        hp = self.planner
        h0 = float(self.heuristic(root_pose[None, :2])[0])
        if not math.isfinite(h0):
            return SearchResult([], False, 0, "the goal cannot be reached on the static map from here")
        root = _Node(root_pose, 0.0, h0, 0.0, -1, (0.0, 0.0), root_pose[None], np.zeros(1))
        self.push(root, self.keys(root_pose[None], 0.0)[0])
        expansions = 0
        while self.open_heap and expansions < hp.max_expansions:
            _, index = heapq.heappop(self.open_heap)
            node = self.nodes[index]
            if node.at_goal:
                return SearchResult(self.path_to(index), True, expansions)
            key = self.node_keys[index]
            if key in self.closed:
                continue
            self.closed.add(key)
            expansions += 1
            self.expand(index)
        why = "the expansion budget ran out" if self.open_heap else "every reachable cell was searched"
        return self.partial(h0, expansions, why)

    def partial(self, h0: float, expansions: int, why: str) -> SearchResult:
        """The plan to the generated node closest to the goal, if it is closer than the root by a margin.

        A node at the goal that was generated but not yet popped makes a complete (if not the cheapest) plan.
        """
        hp = self.planner
        if len(self.nodes) > 1:
            best = min(range(1, len(self.nodes)), key=lambda i: (self.nodes[i].h, self.nodes[i].g))
            if self.nodes[best].at_goal:
                return SearchResult(self.path_to(best), True, expansions, f"{why} before the cheapest plan")
            if self.nodes[best].h < h0 - hp.min_progress_m * hp._heuristic_per_m:
                return SearchResult(self.path_to(best), False, expansions, f"{why} before the goal")
        return SearchResult([], False, expansions, f"{why} and no plan gets closer to the goal")


# ---------------------------------------------------------------------------------------------------------------
# The planner
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class HybridAStarPlanner(_ProblemHolder, Planner):
    """Space-time hybrid A* with constant-velocity obstacles, re-planned every tick (see the module docstring).

    Attributes:
        primitive_duration_s: duration of one motion primitive [s].
        primitive_samples: poses checked along each primitive (also the spacing of the goal test) [-].
        xy_cell_m: closed-set cell size in x and y [m].
        heading_cell_rad: closed-set cell size in heading [rad].
        time_cell_s: closed-set cell size in time, while obstacles are predicted (up to their horizon) [s].
        obstacle_horizon_s: moving obstacles are extrapolated this far ahead and then stay put [s].
        max_expansions: node expansions per search (the budget that bounds a tick's work) [-].
        safety_margin_m: clearance kept beyond touching, from static and moving obstacles [m].
        prediction_growth_mps: the clearance from a moving obstacle grows by this much per second ahead, for the
            error of its predicted velocity [m/s].
        turn_weight_m_per_rad: cost of turning, as metres of path per radian turned [m/rad].
        time_weight_m_per_s: cost of time, as metres of path per second (makes waiting cost) [m/s].
        reverse_weight: multiplier of the length driven backwards [-].
        allow_reverse: include a straight reverse primitive.
        heuristic_cell_m: cell size of the grid Dijkstra heuristic [m].
        heuristic_weight: weighted A*: the heuristic is multiplied by this (1 = plain A*; more expands fewer
            nodes for plans at most this factor more costly than the best) [-].
        clearance_cell_m: node spacing of the static clearance lookup table [m].
        analytic_range_m: from nodes this close to the goal, try the direct arc to it [m].
        analytic_step_m: spacing of the poses checked along that arc [m].
        goal_reach_fraction: a primitive reaches the goal within this fraction of the goal tolerance [-].
        min_progress_m: a partial plan must end this much closer to the goal than the robot is [m].
        switch_margin_m: a new plan replaces the previous one (still clear) only if it costs this much less, or,
            when it is partial, ends this much closer to the goal [m].
        replan_drift_m: the previous plan is dropped when the robot is this far from where it expected it [m].
        horizon_steps: steps of obstacle prediction requested (their mean velocity is the CV velocity) [-].
    """

    primitive_duration_s: float = 0.5
    primitive_samples: int = 5
    xy_cell_m: float = 0.25
    heading_cell_rad: float = math.radians(15.0)
    time_cell_s: float = 1.0
    obstacle_horizon_s: float = 3.0
    max_expansions: int = 3000
    safety_margin_m: float = 0.1
    prediction_growth_mps: float = 0.1
    turn_weight_m_per_rad: float = 0.1
    time_weight_m_per_s: float = 0.3
    reverse_weight: float = 2.0
    allow_reverse: bool = True
    heuristic_cell_m: float = 0.2
    heuristic_weight: float = 1.3
    clearance_cell_m: float = 0.05
    analytic_range_m: float = 3.0
    analytic_step_m: float = 0.1
    goal_reach_fraction: float = 0.5
    min_progress_m: float = 0.05
    switch_margin_m: float = 0.3
    replan_drift_m: float = 0.2
    horizon_steps: int = 10
    name: str = field(default="hybrid-astar", init=False)

    def __post_init__(self) -> None:
        """Refuse a setting of the wrong type, naming it."""
        check_field_types(self, f"{self.name} settings")

    def reset(self, problem: PlanningProblem) -> None:
        """Build the primitives, the static clearance table and the distance-to-goal heuristic."""
        self._problem = problem
        smap = problem.static_map()
        self._arena_m = problem.arena_m
        self._goal = np.asarray(problem.goal_m, dtype=float)
        self._goal_reach_m = self.goal_reach_fraction * problem.goal_tolerance_m
        top_speed = VelocityLimits.of(problem).top_speed_mps
        self._heuristic_per_m = self.heuristic_weight * (1.0 + self.time_weight_m_per_s / top_speed)
        self._analytic_h_m = self.analytic_range_m * self._heuristic_per_m
        self._goal_check_m = top_speed * self.primitive_duration_s + self._goal_reach_m
        self._static_clearance_m = problem.robot_radius_m + self.safety_margin_m
        self._field = goal_distance_field(smap, problem.arena_m, problem.goal_m, problem.goal_tolerance_m,
                                          self._static_clearance_m, self.heuristic_cell_m)  # fmt: skip
        self._clearance = clearance_grid(smap, problem.arena_m, self.clearance_cell_m)
        self._limits = VelocityLimits.of(problem)
        self._primitives = motion_primitives(self._limits, self.allow_reverse)
        self._primitive_inputs = [(float(v), float(w)) for v, w in self._primitives]
        self._shapes = primitive_shapes(self._primitives, self.primitive_duration_s, self.primitive_samples)
        steps = np.arange(1, self.primitive_samples + 1)
        self._sample_times_s = self.primitive_duration_s * steps / self.primitive_samples
        self._time_layers = int(math.ceil(self.obstacle_horizon_s / self.time_cell_s))
        self._heading_cells = round(2.0 * math.pi / self.heading_cell_rad)
        v, w = self._primitives[:, 0], self._primitives[:, 1]
        length = np.abs(v) * self.primitive_duration_s * np.where(v < 0, self.reverse_weight, 1.0)
        turn = self.turn_weight_m_per_rad * np.abs(w) * self.primitive_duration_s
        self._primitive_costs = length + turn + self.time_weight_m_per_s * self.primitive_duration_s
        self._plan: list[_Node] = []
        self._plan_t0_s, self._plan_complete = 0.0, False
        self._plan_starts: list[tuple[float, float]] = []
        self._plan_track = (np.zeros(1), np.zeros((1, 2)))
        self._stats = {"ticks": 0, "plans": 0, "partial_plans": 0, "failures": 0, "expansions": 0,
                       "max_expansions_per_tick": 0, "last_expansions": 0, "kept_previous": 0}  # fmt: skip

    def statistics(self) -> dict[str, Any]:
        """Ticks, complete and partial plans, failures (no plan), node expansions (total, worst tick, last tick)."""
        return dict(self._stats) if self._problem is not None else {}

    def _obstacles(self, predictions: list[PredictedPath], t_s: float, robot_xy: np.ndarray):
        """Constant-velocity obstacles from the predictions; one already too close only may not get closer."""
        pb = self.problem
        if not predictions:
            return ConstantVelocityObstacles(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), self.obstacle_horizon_s)
        states = [constant_velocity_state(p, t_s) for p in predictions]
        pos = np.array([s[0] for s in states])
        vel = np.array([s[1] for s in states])
        need = np.array([p.radius_m for p in predictions]) + pb.robot_radius_m + self.safety_margin_m
        now = np.hypot(*(pos - robot_xy).T)
        need = np.minimum(need, now - CLEARANCE_EPS_M)
        return ConstantVelocityObstacles(pos, vel, need, self.obstacle_horizon_s, self.prediction_growth_mps)

    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Search a plan from the robot's pose and send its first primitive's (v, omega)."""
        pb = self.problem
        if (fallback := invalid_state_fallback(robot)) is not None:
            self._stats["failures"] += 1
            return fallback
        pose = np.array([robot.x_m, robot.y_m, robot.theta_rad])
        if math.hypot(*(pose[:2] - self._goal)) <= pb.goal_tolerance_m:
            return stop_command("reached")
        obstacles = self._obstacles(predictions, t_s, pose[:2])
        static_now = float(self._clearance.lower_bound_at(pose[None, :2])[0])
        search = _Search(self, obstacles, min(self._static_clearance_m, static_now - CLEARANCE_EPS_M))
        result = search.run(pose)
        self._count(result)
        discs = np.column_stack([obstacles.positions_m, obstacles.min_distance_m]) if obstacles.count else None
        previous = self._previous_rest(t_s, search, pose)
        if result.nodes and not self._keep_previous(previous, result):
            self._store_plan(result, t_s, pose)
            events = () if result.complete else (f"hybrid A*: {result.reason}; following the partial plan",)
            v, w = result.nodes[0].command
            return PlannerCommand(v, w, self._path_of(pose, result.nodes), "ok", events, obstacle_discs_m=discs)
        if previous is not None:
            self._stats["kept_previous"] += 1
            path = np.concatenate([pose[None, :2], previous.path_m])
            if result.complete:  # an equally good plan: keep to the one being driven
                return PlannerCommand(*previous.command, path, "ok", obstacle_discs_m=discs)
            status, why = ("ok", "a new partial plan") if result.nodes else ("fallback", "no plan")
            event = f"{'fallback: ' * (status == 'fallback')}hybrid A*: {result.reason}; {why}, keeping the previous"
            return PlannerCommand(*previous.command, path, status, (event,), obstacle_discs_m=discs)
        self._plan = []
        event = f"fallback: hybrid A* found no plan ({result.reason}); braking"
        return stop_command("fallback", (event,), obstacle_discs_m=discs)

    def _store_plan(self, result: SearchResult, t_s: float, pose: np.ndarray) -> None:
        """Remember a new plan, with each node's start time and cost, to follow or compare with later."""
        self._plan, self._plan_t0_s, self._plan_complete = result.nodes, t_s, result.complete
        self._plan_starts = [(0.0, 0.0)] + [(n.time_s, n.g) for n in result.nodes[:-1]]
        times = np.concatenate([[0.0]] + [n.sample_times_s for n in result.nodes])
        self._plan_track = (times, np.concatenate([pose[None, :2]] + [n.samples[:, :2] for n in result.nodes]))

    def _count(self, result: SearchResult) -> None:
        """Update the statistics with one search."""
        s = self._stats
        s["ticks"] += 1
        s["expansions"] += result.expansions
        s["last_expansions"] = result.expansions
        s["max_expansions_per_tick"] = max(s["max_expansions_per_tick"], result.expansions)
        if result.complete:
            s["plans"] += 1
        elif result.nodes:
            s["partial_plans"] += 1
        else:
            s["failures"] += 1

    @staticmethod
    def _path_of(pose: np.ndarray, nodes: list[_Node]) -> np.ndarray:
        """(K, 2) the planned positions: the robot, then every checked pose of the plan."""
        return np.concatenate([pose[None, :2]] + [n.samples[:, :2] for n in nodes])

    def _previous_rest(self, t_s: float, search: _Search, pose: np.ndarray) -> _PlanRest | None:
        """What is left of the previous plan at ``t_s``, if it is still clear of this tick's obstacles."""
        elapsed = t_s - self._plan_t0_s
        first = next((i for i, n in enumerate(self._plan) if n.time_s > elapsed + 1e-9), None)
        if first is None:
            return None
        rest = self._plan[first:]
        poses = np.concatenate([n.samples for n in rest])
        times = np.concatenate([n.sample_times_s for n in rest]) - elapsed
        keep = times > 0.0
        if not search.samples_clear(poses[keep][None], times[keep][None])[0]:
            return None
        (t0, g0), node = self._plan_starts[first], rest[0]
        cost_now = g0 + (elapsed - t0) / (node.time_s - t0) * (node.g - g0)
        track_t, track_xy = self._plan_track
        expected = np.array([np.interp(elapsed, track_t, track_xy[:, 0]), np.interp(elapsed, track_t, track_xy[:, 1])])
        drift = float(np.hypot(*(pose[:2] - expected)))
        return _PlanRest(
            node.command, poses[keep][:, :2], rest[-1].h, self._plan_complete, rest[-1].g - cost_now, drift
        )

    def _keep_previous(self, previous: _PlanRest | None, result: SearchResult) -> bool:
        """Keep following the previous plan unless the new one is better by a margin (or the robot left the old one).

        Re-planning at every tick finds plans that differ by little (or, when the budget runs out, partial plans
        that end wherever it ran out); switching between them makes the robot dither in place. A new complete
        plan must cost ``switch_margin_m`` less than the rest of the old one; a new partial plan must end that
        much closer to the goal.
        """
        if previous is None or previous.drift_m > self.replan_drift_m:
            return False
        if result.complete:
            return previous.complete and previous.cost_m <= result.nodes[-1].g + self.switch_margin_m
        return previous.complete or previous.end_h <= result.nodes[-1].h + self.switch_margin_m
