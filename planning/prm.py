"""Probabilistic roadmap (PRM) global path and the paper's re-planning planner ``prm`` (Sec. 3.2).

The paper plans in two phases. First, an initial path on the static map (Sec. 3.2.1, after Chen et al. 2019):
sample free configurations, connect each to its k nearest neighbours by collision-free straight edges and take
the shortest path through that graph. Second, re-planning (Sec. 3.2.2): predict every obstacle over the horizon,
walk the robot along its path at its cruise speed, and when the two meet, plan the path again from where the
robot is, around the obstacle's predicted positions.

This module holds both parts:

- :class:`Roadmap`, built once per episode: uniform samples, plus a Gaussian sampler's share near obstacles and
  a bridge-test share in narrow gaps (a free midpoint between two blocked points); edges whose clearance is
  proven at every point (:func:`segments_keep_clearance`); :meth:`Roadmap.shortest_path` connects start and goal,
  drops the edges that cross the query's blocked discs, runs Dijkstra and shortcuts the result by line of sight.
- :func:`path_conflict`: the paper's "the planned path meets the predicted obstacle path" test, in time.
- :class:`PrmPlanner`: follows the path with pure pursuit and re-plans on a conflict (the paper's method).

Everything a planner sees is "clearance" = distance from the robot's centre to static geometry, so a path that
keeps ``robot_radius + margin`` keeps the robot's footprint ``margin`` away from every surface. Pure numpy and
scipy; no MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from estimation.field_types import check_field_types
from estimation.interfaces import PredictedPath
from estimation.models import wrap_angle
from planning.geometry import StaticMap, arc_lengths, point_at_arc_length, polyline_length, resample_polyline
from planning.interfaces import (
    Planner,
    PlannerCommand,
    PlanningProblem,
    RobotState,
    _ProblemHolder,
    invalid_state_fallback,
    stop_command,
)

UNIFORM_ROUNDS = 20  # at most this many batches of uniform samples, so a nearly full map cannot hang the build [-]
GAUSSIAN_DRAWS_PER_NODE = 10  # candidate pairs drawn per wanted Gaussian-sampler node [-]
BRIDGE_DRAWS_PER_NODE = 100  # candidate pairs drawn per wanted bridge-test node (the test rarely succeeds) [-]
EDGE_CANDIDATES = 2  # each node looks at this many times k nearest nodes for the k it can see [-]
CONNECT_CANDIDATES = 4  # start and goal look at this many times k nearest nodes for ones they can see [-]
DISC_EXIT_M = 1e-3  # a blocked disc containing the start (or goal) is shrunk to leave it this far outside [m]
DENSE_SPACING_M = 0.05  # spacing of the planned path handed to the recording [m]
SHORTCUT_BATCH = 16  # vertices tried at once by the shortcutting, farthest first [-]
COARSE_STEP_M = 0.4  # first spacing of the clearance certificate along segments (then edge_step_m where needed) [m]


# --------------------------------------------------------------------------------------------------------------
# Settings and errors
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoadmapSettings:
    """Settings of the probabilistic roadmap.

    Attributes:
        num_samples: free configurations sampled (start and goal come on top) [-].
        k_neighbors: each node is connected to its k nearest neighbours it can see [-].
        margin_m: clearance kept from static geometry beyond the robot radius [m]; the planners pass
            ``robot_radius + margin_m`` as the roadmap's clearance, and a start or goal that is inside the margin
            (but not closer than the robot radius) is still connected with the relaxed clearance.
        edge_step_m: finest spacing of the clearance checks along an edge [m]; the clearance is proven for
            every point of an edge (see :func:`segments_keep_clearance`), and nodes keep ``edge_step_m / 2``
            more so that edges between them can be proven.
        shortcut: greedy line-of-sight shortcutting of the graph path (skip every node it can see past).
        gaussian_fraction: share of the samples from the Gaussian sampler, which keeps the free one of two
            nearby points when exactly one is free: nodes along obstacle boundaries [-].
        bridge_fraction: share of the samples from the bridge test, which keeps the free midpoint of two nearby
            blocked points: nodes in narrow gaps [-]. Shares the near-obstacle samplers cannot fill are uniform.
        near_obstacle_sigma_m: standard deviation of the offset between the two points of the Gaussian and
            bridge samplers [m] (about the width of the gaps they should find, inflated by the clearance).
    """

    num_samples: int = 500
    k_neighbors: int = 12
    margin_m: float = 0.1
    edge_step_m: float = 0.05
    shortcut: bool = True
    gaussian_fraction: float = 0.2
    bridge_fraction: float = 0.15
    near_obstacle_sigma_m: float = 0.5

    def __post_init__(self) -> None:
        """Check the types and the ranges; an error names the field."""
        check_field_types(self, "roadmap settings")
        checks = {
            "num_samples": self.num_samples >= 0,
            "k_neighbors": self.k_neighbors >= 1,
            "margin_m": self.margin_m >= 0.0,
            "edge_step_m": self.edge_step_m > 0.0,
            "gaussian_fraction": 0.0 <= self.gaussian_fraction <= 1.0,
            "bridge_fraction": 0.0 <= self.bridge_fraction <= 1.0 - self.gaussian_fraction,
            "near_obstacle_sigma_m": self.near_obstacle_sigma_m > 0.0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"RoadmapSettings.{name} is out of range: {getattr(self, name)!r}")


class NoPathError(ValueError):
    """No collision-free path: the start or goal is blocked or cannot be connected, or the graph has no path."""


@dataclass(frozen=True, eq=False)
class Conflict:
    """The first predicted meeting of the robot (walking its path) and an obstacle.

    Attributes:
        track_id: the obstacle's track id.
        time_s: absolute time of the meeting [s].
        robot_xy_m: (2,) where the robot would be then [m].
        obstacle_xy_m: (2,) the obstacle's predicted centre then [m].
        distance_m: centre-to-centre distance then [m].
        blocked_discs_m: (M, 3) the obstacle's predicted centres over the horizon (and ``extend_s`` beyond) as
            (x, y, radius) with the radius r_obs + clearance (+ uncertainty), to pass to
            :meth:`Roadmap.shortest_path`.
    """

    track_id: int
    time_s: float
    robot_xy_m: np.ndarray
    obstacle_xy_m: np.ndarray
    distance_m: float
    blocked_discs_m: np.ndarray


# --------------------------------------------------------------------------------------------------------------
# Pure geometry helpers
# --------------------------------------------------------------------------------------------------------------


def _local_distance(static_map: StaticMap, points_m: np.ndarray, needed_m: float) -> np.ndarray:
    """(K,) lower bound of the signed distance of points (K, 2), exact wherever it is below ``needed_m``.

    Only the shapes that can come within ``needed_m`` of the points' bounding box are evaluated (a shape's
    distance from the box is at least the distance of its centre minus its circumradius); the others are
    represented by that bound, which is above ``needed_m``. With many shapes and local queries (a start's edges,
    the fine pass near a corner) this skips most of the work.
    """
    lo, hi = points_m.min(axis=0), points_m.max(axis=0)
    centres = np.array([c.center_m for c in static_map.circles] + [b.center_m for b in static_map.boxes], float)
    if len(centres) == 0:
        return static_map.signed_distance(points_m)
    reach = np.array([c.radius_m for c in static_map.circles] + [np.hypot(*b.half_extents_m) for b in static_map.boxes])
    bound = np.hypot(*np.maximum(np.maximum(lo - centres, centres - hi), 0.0).T) - reach
    near = bound <= needed_m
    n_circles = len(static_map.circles)
    local = StaticMap(
        static_map.bounds_m,
        [c for c, keep in zip(static_map.circles, near[:n_circles], strict=True) if keep],
        [b for b, keep in zip(static_map.boxes, near[n_circles:], strict=True) if keep],
    )
    floor = float(bound[~near].min()) if not near.all() else np.inf
    return np.minimum(local.signed_distance(points_m), floor)


def _certified(static_map: StaticMap, a: np.ndarray, b: np.ndarray, required: np.ndarray, steps_m: list[float]):
    """(E,) True where segments a-b (E, 2) provably keep ``required`` (E,); ``steps_m`` coarse to fine.

    Every segment is split into intervals of at most ``steps_m[0]``. The signed distance d is 1-Lipschitz, so no
    point of an interval of length h between points with distances d_0 and d_1 is nearer than (d_0 + d_1 - h) / 2;
    where that bound falls short the interval is checked again at the next, finer step.
    """
    if len(a) == 0:
        return np.zeros(0, dtype=bool)
    length = np.hypot(*(b - a).T)
    counts = np.maximum(np.ceil(length / steps_m[0]).astype(int), 1) + 1
    seg = np.repeat(np.arange(len(a)), counts)  # a ragged batch: each segment gets the points its length needs
    first = np.cumsum(counts) - counts
    u = (np.arange(len(seg)) - first[seg]) / (counts[seg] - 1)
    points = a[seg] + u[:, None] * (b - a)[seg]
    d = _local_distance(static_map, points, float(required.max()) + steps_m[0])
    bad = np.bincount(seg[d < required[seg]], minlength=len(a)) > 0
    lower = 0.5 * (d[:-1] + d[1:] - (length / (counts - 1))[seg[:-1]])
    open_ = np.flatnonzero((seg[:-1] == seg[1:]) & (lower < required[seg[:-1]]))  # intervals not certified
    open_ = open_[~bad[seg[open_]]]
    if len(steps_m) == 1:
        return ~(bad | (np.bincount(seg[open_], minlength=len(a)) > 0))
    sub_ok = _certified(static_map, points[open_], points[open_ + 1], required[seg[open_]], steps_m[1:])
    return ~(bad | (np.bincount(seg[open_][~sub_ok], minlength=len(a)) > 0))


def segments_keep_clearance(
    static_map: StaticMap, starts_m: np.ndarray, ends_m: np.ndarray, clearance_m, step_m: float
) -> np.ndarray:
    """(E,) True where every point of a segment provably keeps ``clearance_m`` (scalar or (E,)) [m].

    Unlike :meth:`StaticMap.segments_free` (every ``step_m``, with the clearance holding at the checked points
    only) this certifies the whole segment by the 1-Lipschitz bound of the signed distance, first at
    ``COARSE_STEP_M`` and only where needed at ``step_m``: open space costs a few points per metre. A stretch
    closer than ``clearance_m + step_m / 2`` to a surface along its length may be rejected although free.
    """
    a = np.asarray(starts_m, dtype=float).reshape(-1, 2)
    b = np.asarray(ends_m, dtype=float).reshape(-1, 2)
    required = np.broadcast_to(np.asarray(clearance_m, dtype=float), (len(a),))
    steps = [COARSE_STEP_M, step_m] if COARSE_STEP_M > step_m else [step_m]
    return _certified(static_map, a, b, required, steps)


def segments_clear_of_discs(starts_m: np.ndarray, ends_m: np.ndarray, discs_m: np.ndarray | None) -> np.ndarray:
    """(E,) True where a segment stays strictly outside every disc (M, 3) = (x, y, radius).

    Exact: the distance from each disc centre c to the segment a-b is |c - (a + t (b - a))| with
    t = clip((c - a).(b - a) / |b - a|^2, 0, 1).
    """
    a = np.asarray(starts_m, dtype=float).reshape(-1, 2)
    b = np.asarray(ends_m, dtype=float).reshape(-1, 2)
    if discs_m is None or len(discs_m) == 0 or len(a) == 0:
        return np.ones(len(a), dtype=bool)
    ab = b - a
    length2 = np.maximum(np.sum(ab * ab, axis=1), 1e-18)
    ac = discs_m[None, :, :2] - a[:, None, :]  # (E, M, 2)
    t = np.clip(np.einsum("emk,ek->em", ac, ab) / length2[:, None], 0.0, 1.0)
    gap = ac - t[:, :, None] * ab[:, None, :]
    return np.all(np.hypot(gap[..., 0], gap[..., 1]) > discs_m[None, :, 2], axis=1)


def exit_discs(discs_m: np.ndarray | None, points_m: np.ndarray) -> np.ndarray:
    """Blocked discs (M, 3) with every disc that contains one of ``points_m`` (P, 2) shrunk to just exclude it.

    A path cannot start inside a disc and stay outside it; shrunk, the disc still forbids going nearer its centre,
    so the path leaves the obstacle's way instead of ignoring it.
    """
    if discs_m is None or len(discs_m) == 0:
        return np.zeros((0, 3))
    discs = np.array(discs_m, dtype=float).reshape(-1, 3)
    discs = discs[np.all(np.isfinite(discs), axis=1)]
    for p in np.asarray(points_m, dtype=float).reshape(-1, 2):
        dist = np.hypot(*(discs[:, :2] - p).T)
        discs[:, 2] = np.minimum(discs[:, 2], np.maximum(dist - DISC_EXIT_M, 0.0))
    return discs


def project_onto_polyline(path_m: np.ndarray, point_m: np.ndarray, s_window_m: tuple[float, float] | None = None):
    """Arc length [m] of the point of ``path_m`` (K, 2) nearest to ``point_m``, optionally only within a window.

    ``s_window_m`` = (s_min, s_max) restricts the search to the segments that overlap that stretch of arc length
    (so a path passing near itself does not make the robot jump ahead or back).
    """
    s_cum = arc_lengths(path_m)
    if len(path_m) < 2:
        return 0.0
    a, b = path_m[:-1], path_m[1:]
    ab = b - a
    seg_len = np.hypot(*ab.T)
    t = np.clip(np.sum((point_m - a) * ab, axis=1) / np.maximum(seg_len**2, 1e-18), 0.0, 1.0)
    dist = np.hypot(*(a + t[:, None] * ab - point_m).T)
    if s_window_m is not None:
        outside = (s_cum[1:] < s_window_m[0]) | (s_cum[:-1] > s_window_m[1])
        if not np.all(outside):
            dist = np.where(outside, np.inf, dist)
    k = int(np.argmin(dist))
    return float(s_cum[k] + t[k] * seg_len[k])


def path_from(path_m: np.ndarray, s_cum: np.ndarray, s_m: float, length_m: float = np.inf) -> np.ndarray:
    """The stretch of the polyline from arc length ``s_m`` on, at most ``length_m`` long, vertices kept."""
    s_end = min(s_cum[-1], s_m + length_m)
    inner = path_m[(s_cum > s_m) & (s_cum < s_end)]
    ends = point_at_arc_length(path_m, s_cum, np.array([s_m, s_end]))
    return np.vstack([ends[:1], inner, ends[1:]])


# --------------------------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------------------------


def _uniform(rng: np.random.Generator, bounds_m: tuple[float, float, float, float], n: int) -> np.ndarray:
    """(n, 2) points uniform in the bounds (x_min, x_max, y_min, y_max)."""
    lo = np.array([bounds_m[0], bounds_m[2]])
    hi = np.array([bounds_m[1], bounds_m[3]])
    return lo + rng.random((n, 2)) * (hi - lo)


def _gaussian_samples(free, rng, bounds_m, n: int, sigma_m: float) -> np.ndarray:
    """Up to n free points near obstacle boundaries: of two points sigma apart, the free one if only one is."""
    if n <= 0:
        return np.zeros((0, 2))
    q1 = _uniform(rng, bounds_m, n * GAUSSIAN_DRAWS_PER_NODE)
    q2 = q1 + rng.normal(0.0, sigma_m, q1.shape)
    f1, f2 = free(q1), free(q2)
    keep = np.where(f1[:, None], q1, q2)[f1 != f2]
    return keep[:n]


def _bridge_samples(free, rng, bounds_m, n: int, sigma_m: float) -> np.ndarray:
    """Up to n free points in narrow gaps: the midpoint of two blocked points when the midpoint is free."""
    if n <= 0:
        return np.zeros((0, 2))
    q1 = _uniform(rng, bounds_m, n * BRIDGE_DRAWS_PER_NODE)
    q2 = q1 + rng.normal(0.0, sigma_m, q1.shape)
    # test lazily: the second point only where the first is blocked, the midpoint only where both are
    both = np.flatnonzero(~free(q1))
    both = both[~free(q2[both])]
    mid = 0.5 * (q1[both] + q2[both])
    return mid[free(mid)][:n]


def sample_free(free, rng: np.random.Generator, bounds_m, settings: RoadmapSettings) -> np.ndarray:
    """(<= num_samples, 2) free configurations: bridge-test and Gaussian shares, the rest uniform.

    ``free(points (K, 2)) -> (K,) bool`` says which points are allowed. Uniform sampling stops after
    ``UNIFORM_ROUNDS`` batches, so a map with almost no free space gives fewer nodes instead of hanging.
    """
    n = settings.num_samples
    sigma = settings.near_obstacle_sigma_m
    parts = [
        _bridge_samples(free, rng, bounds_m, int(round(settings.bridge_fraction * n)), sigma),
        _gaussian_samples(free, rng, bounds_m, int(round(settings.gaussian_fraction * n)), sigma),
    ]
    missing = n - sum(len(p) for p in parts)
    for _ in range(UNIFORM_ROUNDS):
        if missing <= 0:
            break
        q = _uniform(rng, bounds_m, 2 * missing + 16)
        q = q[free(q)][:missing]
        parts.append(q)
        missing -= len(q)
    return np.vstack(parts)


# --------------------------------------------------------------------------------------------------------------
# The roadmap
# --------------------------------------------------------------------------------------------------------------


class Roadmap:
    """A probabilistic roadmap on the static map, built once per episode and queried with temporary discs.

    Attributes:
        static_map: the static geometry.
        clearance_m: distance kept from static geometry by the robot's centre (robot radius + margin) [m].
        settings: the roadmap's settings.
        bounds_m: (x_min, x_max, y_min, y_max) where nodes are sampled [m].
        nodes_m: (N, 2) the roadmap's nodes [m].
        edges: (E, 2) node indices of the collision-free edges (i < j).
        edge_lengths_m: (E,) their lengths [m].
    """

    def __init__(
        self,
        static_map: StaticMap,
        clearance_m: float,
        settings: RoadmapSettings,
        rng: np.random.Generator,
        bounds_m: tuple[float, float, float, float],
    ) -> None:
        """Sample the nodes and connect each to its k nearest neighbours by edges that keep the clearance."""
        self.static_map = static_map
        self.clearance_m = float(clearance_m)
        self.settings = settings
        self.bounds_m = tuple(float(b) for b in bounds_m)
        self._node_m = self.clearance_m + 0.5 * settings.edge_step_m  # see RoadmapSettings.edge_step_m
        self._radius_m = max(self.clearance_m - settings.margin_m, 0.0)  # the relaxed clearance: robot radius
        self.nodes_m = sample_free(self._free, rng, self.bounds_m, settings)
        self._tree = cKDTree(self.nodes_m) if len(self.nodes_m) else None
        self.edges, self.edge_lengths_m = self._connect_nodes()
        # edge midpoints in a k-d tree: a query's discs are tested only against the edges that can reach them
        self._edge_a, self._edge_b = self.nodes_m[self.edges[:, 0]], self.nodes_m[self.edges[:, 1]]
        self._mid_tree = cKDTree(0.5 * (self._edge_a + self._edge_b)) if len(self.edges) else None
        self._max_half_m = 0.5 * float(self.edge_lengths_m.max()) if len(self.edges) else 0.0

    @property
    def num_nodes(self) -> int:
        """Number of roadmap nodes (start and goal not counted)."""
        return len(self.nodes_m)

    def _free(self, points_m: np.ndarray) -> np.ndarray:
        """(K,) True where a point may be a node: inside the bounds, ``edge_step_m / 2`` beyond the clearance."""
        x0, x1, y0, y1 = self.bounds_m
        p = np.asarray(points_m, dtype=float).reshape(-1, 2)
        inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
        return inside & (self.static_map.signed_distance(p) >= self._node_m)

    def _connect_nodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Edges (E, 2) from every node to the k nearest nodes it can see, with their lengths.

        Each node looks at its ``EDGE_CANDIDATES`` times k nearest and keeps the first k in sight: a node in a
        narrow gap, whose nearest neighbours crowd one side, still reaches the other side.
        """
        n = self.num_nodes
        k = self.settings.k_neighbors
        m = min(EDGE_CANDIDATES * k + 1, n)
        if m < 2:
            return np.zeros((0, 2), dtype=int), np.zeros(0)
        _, nearest = self._tree.query(self.nodes_m, k=list(range(1, m + 1)))
        rows = np.repeat(np.arange(n), m - 1)
        pairs, inverse = np.unique(
            np.sort(np.stack([rows, nearest[:, 1:].ravel()], axis=1), axis=1), axis=0, return_inverse=True
        )
        a, b = self.nodes_m[pairs[:, 0]], self.nodes_m[pairs[:, 1]]
        free = (pairs[:, 0] != pairs[:, 1]) & segments_keep_clearance(
            self.static_map, a, b, self.clearance_m, self.settings.edge_step_m
        )
        visible = free[inverse.reshape(n, m - 1)]  # (N, m - 1) in order of distance
        chosen = visible & (np.cumsum(visible, axis=1) <= k)
        keep = np.zeros(len(pairs), dtype=bool)
        keep[inverse.reshape(n, m - 1)[chosen]] = True
        return pairs[keep], np.hypot(*(b - a)[keep].T)

    # ----- queries -----------------------------------------------------------------------------------------
    def _point_levels(self, label: str, point: np.ndarray) -> tuple[float, ...]:
        """Clearances to connect a start or goal with, strictest first; raise if the point itself is blocked.

        A point inside the margin but not closer than the robot radius (a re-plan from 2 cm inside the margin)
        is connected with the robot radius alone; a free point tries the full clearance first.
        """
        d = float(self.static_map.signed_distance(point[None, :])[0])
        x0, x1, y0, y1 = self.bounds_m
        inside = x0 <= point[0] <= x1 and y0 <= point[1] <= y1
        if not np.isfinite(point).all() or d < self._radius_m or not inside:
            raise NoPathError(
                f"{label} ({point[0]:.2f}, {point[1]:.2f}) is inside a static obstacle or closer than "
                f"{self._radius_m:.2f} m to it (or outside the arena)"
            )
        return (self.clearance_m, self._radius_m) if d >= self.clearance_m else (self._radius_m,)

    def _connect_point(self, label: str, point: np.ndarray, levels: tuple[float, ...], discs: np.ndarray):
        """Indices, lengths and clearance of the visible ones of the k nearest nodes of a start or goal.

        When none of the k nearest is in sight, the next k are tried (up to ``CONNECT_CANDIDATES`` times k), then
        the relaxed clearance; raise :class:`NoPathError` when nothing connects.
        """
        k = self.settings.k_neighbors
        m = min(self.num_nodes, CONNECT_CANDIDATES * k)
        dist, idx = (np.zeros(0), np.zeros(0, dtype=int))
        if m > 0:
            dist, idx = self._tree.query(point, k=list(range(1, m + 1)))
        for level in levels:
            for lo in range(0, m, k):
                ends = self.nodes_m[idx[lo : lo + k]]
                starts = np.broadcast_to(point, ends.shape)
                ok = segments_clear_of_discs(starts, ends, discs)
                ok[ok] = segments_keep_clearance(
                    self.static_map, starts[ok], ends[ok], level, self.settings.edge_step_m
                )
                if ok.any():
                    return idx[lo : lo + k][ok], dist[lo : lo + k][ok], level
        raise NoPathError(
            f"{label} ({point[0]:.2f}, {point[1]:.2f}) cannot be connected to the roadmap: none of its {m} nearest "
            f"nodes is in sight {levels[-1]:.2f} m clear of static obstacles"
            + (" and outside the blocked discs" if len(discs) else "")
        )

    def shortest_path(self, start_m, goal_m, blocked_discs_m: np.ndarray | None = None) -> np.ndarray:
        """(K, 2) collision-free path start -> goal (shortcut-smoothed) that keeps the clearance and avoids discs.

        ``blocked_discs_m`` (M, 3) = (x, y, radius) are temporary obstacles for this query only (predicted
        obstacle positions): edges that enter them are excluded. A disc that contains the start or the goal is
        shrunk to just exclude it (the path may leave it, not go nearer its centre). Raises :class:`NoPathError`
        naming what failed when the start or goal is blocked or cannot be connected, or no path exists.
        """
        start = np.asarray(start_m, dtype=float).reshape(2)
        goal = np.asarray(goal_m, dtype=float).reshape(2)
        discs = exit_discs(blocked_discs_m, np.stack([start, goal]))
        start_levels = self._point_levels("start", start)
        goal_levels = self._point_levels("goal", goal)
        direct = min(start_levels[0], goal_levels[0])
        if self.settings.shortcut and self._segment_ok(start, goal, direct, discs):
            return np.stack([start, goal])  # the straight line is every path's shortcut
        s_idx, s_len, s_level = self._connect_point("start", start, start_levels, discs)
        g_idx, g_len, g_level = self._connect_point("goal", goal, goal_levels, discs)
        n = self.num_nodes
        open_edges = self._open_edges(discs)
        rows = np.concatenate([self.edges[open_edges, 0], np.full(len(s_idx), n), g_idx])
        cols = np.concatenate([self.edges[open_edges, 1], s_idx, np.full(len(g_idx), n + 1)])
        weights = np.concatenate([self.edge_lengths_m[open_edges], s_len, g_len])
        graph = coo_matrix((np.maximum(weights, 1e-9), (rows, cols)), shape=(n + 2, n + 2)).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=n, return_predecessors=True)
        if not np.isfinite(dist[n + 1]):
            around = f" around {len(discs)} blocked discs" if len(discs) else ""
            raise NoPathError(
                f"no path from start ({start[0]:.2f}, {start[1]:.2f}) to goal ({goal[0]:.2f}, {goal[1]:.2f})"
                f"{around} on the roadmap ({n} nodes, {int(open_edges.sum())} open edges)"
            )
        order = [n + 1]
        while order[-1] != n:
            order.append(int(pred[order[-1]]))
        path = np.vstack([self.nodes_m, start, goal])[order[::-1]]
        if not self.settings.shortcut:
            return path
        levels = np.full(len(path), self.clearance_m)
        levels[0], levels[-1] = s_level, g_level
        return self._shortcut(path, levels, discs)

    def _open_edges(self, discs: np.ndarray) -> np.ndarray:
        """(E,) True for the roadmap edges that stay outside every disc (M, 3)."""
        open_edges = np.ones(len(self.edges), dtype=bool)
        if len(discs) == 0 or self._mid_tree is None:
            return open_edges
        # an edge that meets a disc has its midpoint within radius + half its length of the disc's centre
        near = self._mid_tree.query_ball_point(discs[:, :2], discs[:, 2] + self._max_half_m)
        candidates = np.unique(np.concatenate([np.asarray(c, dtype=int) for c in near]))
        if len(candidates):
            open_edges[candidates] = segments_clear_of_discs(self._edge_a[candidates], self._edge_b[candidates], discs)
        return open_edges

    def _segment_ok(self, a: np.ndarray, b: np.ndarray, clearance_m: float, discs: np.ndarray) -> bool:
        """One segment keeps ``clearance_m`` from static geometry and stays outside the discs."""
        return bool(
            segments_clear_of_discs(a, b, discs)[0]
            and segments_keep_clearance(self.static_map, a, b, clearance_m, self.settings.edge_step_m)[0]
        )

    def _shortcut(self, path: np.ndarray, levels: np.ndarray, discs: np.ndarray) -> np.ndarray:
        """Greedy line-of-sight shortcutting: from each kept vertex jump to the farthest vertex in sight.

        Candidates are tried farthest first, a few per batch, so an open map costs a handful of checks. A
        segment is checked with the smaller clearance of its two ends (the start and goal may be relaxed).
        """
        last = len(path) - 1
        kept = [0]
        while kept[-1] < last:
            i = kept[-1]
            nxt = i + 1  # the graph's own edge is always free
            candidates = np.arange(last, i + 1, -1)
            for chunk in np.array_split(candidates, int(np.ceil(len(candidates) / SHORTCUT_BATCH)) or 1):
                ok = segments_clear_of_discs(np.broadcast_to(path[i], (len(chunk), 2)), path[chunk], discs)
                ok[ok] = segments_keep_clearance(
                    self.static_map,
                    np.broadcast_to(path[i], (int(ok.sum()), 2)),
                    path[chunk[ok]],
                    np.minimum(levels[i], levels[chunk[ok]]),
                    self.settings.edge_step_m,
                )
                if ok.any():
                    nxt = int(chunk[np.argmax(ok)])
                    break
            kept.append(nxt)
        return path[kept]


# --------------------------------------------------------------------------------------------------------------
# The paper's conflict test (Sec. 3.2.2)
# --------------------------------------------------------------------------------------------------------------


def _prediction_arrays(pred: PredictedPath, uncertainty_sigmas: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (K,), means (K, 2) and extra radii (K,) = sigmas * sqrt(largest covariance eigenvalue), finite only."""
    times = np.asarray(pred.times_s, dtype=float).reshape(-1)
    means = np.asarray(pred.means_m, dtype=float).reshape(-1, 2)
    extra = np.zeros(len(times))
    if uncertainty_sigmas > 0.0:
        cov = np.asarray(pred.covariances, dtype=float).reshape(-1, 2, 2)
        # largest eigenvalue of a symmetric 2x2: (a + c) / 2 + sqrt(((a - c) / 2)^2 + b^2)
        a, b, c = cov[:, 0, 0], 0.5 * (cov[:, 0, 1] + cov[:, 1, 0]), cov[:, 1, 1]
        lam = 0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b**2)
        extra = uncertainty_sigmas * np.sqrt(np.maximum(lam, 0.0))
    ok = np.isfinite(times) & np.all(np.isfinite(means), axis=1) & np.isfinite(extra)
    return times[ok], means[ok], extra[ok]


def path_conflict(
    path_m: np.ndarray,
    robot_xy_m,
    speed_mps: float,
    predictions: list[PredictedPath],
    clearance_m: float,
    t_s: float | None = None,
    uncertainty_sigmas: float = 0.0,
    extend_s: float = 0.0,
) -> Conflict | None:
    """The first predicted meeting of the robot walking ``path_m`` and an obstacle, or ``None``.

    The robot starts at the point of the path nearest to ``robot_xy_m`` at time ``t_s`` and walks on at
    ``speed_mps`` (stopping at the path's end). At every prediction time it is compared with every predicted
    obstacle mean; the earliest time the centres are closer than r_obs + ``clearance_m`` (+ ``uncertainty_sigmas``
    standard deviations of the prediction, along its widest axis) is the conflict. ``t_s`` = ``None`` takes the
    estimator's convention: the first prediction lies one step after now. The conflict's blocked discs are the
    obstacle's predicted centres, continued for ``extend_s`` beyond the horizon at the last predicted velocity
    (so that a path around them does not cut in front of an obstacle that is still moving there).
    """
    path = np.asarray(path_m, dtype=float).reshape(-1, 2)
    robot = np.asarray(robot_xy_m, dtype=float).reshape(2)
    if len(path) == 0 or not np.all(np.isfinite(robot)):
        return None
    s_cum = arc_lengths(path)
    s0 = project_onto_polyline(path, robot)
    best: Conflict | None = None
    for pred in predictions:
        times, means, extra = _prediction_arrays(pred, uncertainty_sigmas)
        if len(times) == 0 or not np.isfinite(pred.radius_m):
            continue
        now = t_s if t_s is not None else times[0] - (times[1] - times[0] if len(times) > 1 else 0.0)
        robot_at = point_at_arc_length(path, s_cum, s0 + speed_mps * np.maximum(times - now, 0.0))
        gap = np.hypot(*(robot_at - means).T)
        limit = pred.radius_m + clearance_m + extra
        hit = np.flatnonzero(gap < limit)
        if len(hit) == 0 or (best is not None and times[hit[0]] >= best.time_s):
            continue
        k = int(hit[0])
        discs = np.column_stack([means, limit])
        if extend_s > 0.0 and len(times) > 1:
            dt = max(times[-1] - times[-2], 1e-3)
            tau = dt * np.arange(1, int(np.ceil(extend_s / dt)) + 1)
            ahead = means[-1] + tau[:, None] * (means[-1] - means[-2]) / dt
            discs = np.vstack([discs, np.column_stack([ahead, np.full(len(tau), limit[-1])])])
        best = Conflict(int(pred.track_id), float(times[k]), robot_at[k], means[k].copy(), float(gap[k]), discs)
    return best


# --------------------------------------------------------------------------------------------------------------
# Path following
# --------------------------------------------------------------------------------------------------------------


def pure_pursuit(
    pose: np.ndarray, target_m: np.ndarray, speed_mps: float, max_turn_rate_radps: float, heading_gain: float,
    turn_in_place_rad: float,
) -> tuple[float, float]:  # fmt: skip
    """(v, omega) that drive the unicycle on the circular arc through the target point (pure pursuit).

    With alpha the bearing of the target relative to the heading and d its distance, the arc's curvature is
    kappa = 2 sin(alpha) / d and omega = v kappa. The speed is scaled by cos(alpha) and lowered until
    |omega| <= the turn-rate limit; beyond ``turn_in_place_rad`` the robot turns on the spot.
    """
    delta = np.asarray(target_m, dtype=float) - pose[:2]
    dist = float(np.hypot(*delta))
    alpha = float(wrap_angle(np.arctan2(delta[1], delta[0]) - pose[2]))
    if dist < 1e-9:
        return 0.0, 0.0
    if abs(alpha) > turn_in_place_rad:
        return 0.0, float(np.clip(heading_gain * alpha, -max_turn_rate_radps, max_turn_rate_radps))
    curvature = 2.0 * np.sin(alpha) / dist
    v = speed_mps * np.cos(alpha)
    if abs(curvature) * v > max_turn_rate_radps:
        v = max_turn_rate_radps / abs(curvature)
    return float(v), float(np.clip(v * curvature, -max_turn_rate_radps, max_turn_rate_radps))


# --------------------------------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------------------------------


@dataclass
class PrmPlanner(_ProblemHolder, Planner):
    """The paper's planner: a PRM path on the static map, re-planned around predicted obstacles (Sec. 3.2).

    Each tick: follow the path by pure pursuit; walk the robot along the path ahead at its cruise speed and
    compare with the obstacle predictions (:func:`path_conflict`); on a conflict plan again from the robot's
    position around the obstacle's predicted positions (inflated by ``replan_margin_m``, so the new path is
    not in conflict the next tick for the same obstacle); when no path exists, keep the path and wait.

    Attributes:
        roadmap: settings of the PRM (a dict from a scenario file is accepted).
        horizon_steps: obstacle predictions wanted, in control periods [-].
        lookahead_m: pure-pursuit look-ahead distance along the path [m].
        cruise_fraction: cruise speed as a fraction of the speed limit [-]; the conflict test walks at it.
        heading_gain: turn rate per heading error when turning on the spot [1/s].
        turn_in_place_rad: beyond this bearing of the look-ahead point the robot turns on the spot [rad].
        slow_radius_m: within this path length of the goal the speed ramps down linearly [m].
        replan_margin_m: extra radius of the blocked discs over the conflict distance (hysteresis) [m].
        uncertainty_sigmas: standard deviations of the prediction added to the conflict distance [-]; 0 is the
            paper's rule (means only). With the EKF tracker's 2 s predictions, 0.5 and 1 made the paper's
            scenarios slower and less often successful (detours and waits for phantom conflicts).
        block_extension_s: the blocked discs continue the obstacle's predicted path this long beyond the horizon
            (at its last predicted velocity), so new paths pass behind a moving obstacle rather than in front [s].
        max_replan_rounds: re-plans within one tick when the new path meets another predicted obstacle [-].
        progress_window_m: the robot's progress along the path is searched this far ahead (and 1/4 behind) [m].
        preview_m: length of the ``planned_path_m`` reported for the recording [m].
    """

    roadmap: RoadmapSettings = field(default_factory=RoadmapSettings)
    horizon_steps: int = 20
    lookahead_m: float = 0.4
    cruise_fraction: float = 1.0
    heading_gain: float = 2.0
    turn_in_place_rad: float = 0.6
    slow_radius_m: float = 1.0
    replan_margin_m: float = 0.2
    uncertainty_sigmas: float = 0.0
    block_extension_s: float = 2.0
    max_replan_rounds: int = 3
    progress_window_m: float = 2.0
    preview_m: float = 3.0
    name: str = field(default="prm", init=False)

    def __post_init__(self) -> None:
        """Check the settings' types; accept the roadmap settings as a dict (a ``[planner.roadmap]`` table)."""
        check_field_types(self, f"{self.name} settings")
        if isinstance(self.roadmap, dict):
            self.roadmap = RoadmapSettings(**self.roadmap)
        self._graph: Roadmap | None = None
        self._stats: dict[str, Any] = {}

    def reset(self, problem: PlanningProblem) -> None:
        """Build the roadmap and the initial path; raises :class:`NoPathError` (a ``ValueError``) if there is none."""
        self._problem = problem
        self._clearance_m = problem.robot_radius_m + self.roadmap.margin_m
        rng = np.random.default_rng(problem.seed)
        self._graph = Roadmap(problem.static_map(), self._clearance_m, self.roadmap, rng, problem.arena_m)
        self._set_path(self._graph.shortest_path(problem.start_m, problem.goal_m), None)
        self._waiting = False
        self._stats = {
            "replans": 0,
            "replan_failures": 0,
            "waits": 0,
            "roadmap_nodes": self._graph.num_nodes,
            "roadmap_edges": len(self._graph.edges),
            "initial_path_m": polyline_length(self._path),
        }

    def statistics(self) -> dict[str, Any]:
        """Re-plans, failed re-plans (ticks), waits begun, roadmap size and the initial path's length [m]."""
        return dict(self._stats)

    def _set_path(self, path: np.ndarray, discs: np.ndarray | None) -> None:
        """Follow ``path`` from its start; remember the discs it was planned around."""
        self._path = np.asarray(path, dtype=float)
        self._s_cum = arc_lengths(self._path)
        self._progress_m = 0.0
        self._discs = discs

    def _advance(self, xy: np.ndarray) -> None:
        """Move the progress along the path to the robot's projection (never backwards)."""
        window = (self._progress_m - 0.25 * self.progress_window_m, self._progress_m + self.progress_window_m)
        self._progress_m = max(self._progress_m, project_onto_polyline(self._path, xy, window))

    def _conflict(self, path: np.ndarray, xy: np.ndarray, t_s: float, predictions) -> Conflict | None:
        """The paper's test on ``path`` from the robot's position at the cruise speed."""
        speed = self.cruise_fraction * self.problem.max_speed_mps
        return path_conflict(
            path, xy, speed, predictions, self._clearance_m, t_s, self.uncertainty_sigmas, self.block_extension_s
        )

    def _replan(self, xy: np.ndarray, t_s: float, conflict: Conflict, predictions) -> tuple[np.ndarray, np.ndarray]:
        """A path from ``xy`` around the conflict's discs, and around any other obstacle the new path meets.

        Raises :class:`NoPathError` when there is no path, or when after ``max_replan_rounds`` the path still
        meets an obstacle (e.g. one predicted on the goal): re-planning every tick would not help, waiting may.
        """
        discs = np.zeros((0, 3))
        for _ in range(max(self.max_replan_rounds, 1)):
            extra = conflict.blocked_discs_m + np.array([0.0, 0.0, self.replan_margin_m])
            discs = np.vstack([discs, extra])
            path = self._graph.shortest_path(xy, self.problem.goal_m, discs)
            conflict = self._conflict(path, xy, t_s, predictions)
            if conflict is None:
                return path, discs
        raise NoPathError(f"every path around it still meets track {conflict.track_id} at t={conflict.time_s:.1f} s")

    def _handle_conflict(self, xy, t_s, conflict: Conflict, predictions, events: list[str]) -> bool:
        """Re-plan around ``conflict``; True if a new path was found, else start (or keep) waiting."""
        try:
            path, discs = self._replan(xy, t_s, conflict, predictions)
        except NoPathError as err:
            self._stats["replan_failures"] += 1
            if not self._waiting:
                self._stats["waits"] += 1
                events.append(f"wait: track {conflict.track_id} blocks the path at t={conflict.time_s:.1f} s ({err})")
            self._waiting = True
            return False
        self._set_path(path, discs)
        self._stats["replans"] += 1
        events.append(
            f"replan: track {conflict.track_id} predicted within {conflict.distance_m:.2f} m at "
            f"t={conflict.time_s:.1f} s (new path {polyline_length(path):.1f} m)"
        )
        if self._waiting:
            events.append("resume: found a path around the obstacle")
        self._waiting = False
        return True

    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Follow the path; re-plan when it meets a predicted obstacle; wait when no path goes around it."""
        pb = self.problem
        if (fallback := invalid_state_fallback(robot)) is not None:
            return fallback
        xy = np.array([robot.x_m, robot.y_m])
        if np.hypot(*(xy - np.asarray(pb.goal_m))) <= pb.goal_tolerance_m:
            return stop_command("reached", global_path_m=self._path.copy())
        self._advance(xy)
        events: list[str] = []
        replanned = False
        conflict = self._conflict(path_from(self._path, self._s_cum, self._progress_m), xy, t_s, predictions)
        if conflict is not None:
            replanned = self._handle_conflict(xy, t_s, conflict, predictions, events)
            if not replanned:
                return stop_command("waiting", tuple(events), **self._outputs())
        elif self._waiting:
            self._waiting = False
            events.append("resume: the path ahead is clear")
        v, w = self._follow(robot)
        return PlannerCommand(v, w, status="ok", events=tuple(events), replanned=replanned, **self._outputs())

    def _follow(self, robot: RobotState) -> tuple[float, float]:
        """Pure pursuit of the point ``lookahead_m`` ahead on the path, slowing down near the goal."""
        pb = self.problem
        target = point_at_arc_length(self._path, self._s_cum, self._progress_m + self.lookahead_m)
        pose = np.array([robot.x_m, robot.y_m, robot.theta_rad])
        # the rest of the path, or the straight distance when the robot ended up beside the path's end
        remaining_m = max(self._s_cum[-1] - self._progress_m, float(np.hypot(*(pose[:2] - np.asarray(pb.goal_m)))))
        speed = self.cruise_fraction * pb.max_speed_mps * min(1.0, remaining_m / self.slow_radius_m)
        return pure_pursuit(pose, target, speed, pb.max_turn_rate_radps, self.heading_gain, self.turn_in_place_rad)

    def _outputs(self) -> dict[str, Any]:
        """The command's path fields: the next metres of the path, the whole path, the discs it avoids."""
        ahead = path_from(self._path, self._s_cum, self._progress_m, self.preview_m)
        return {
            "planned_path_m": resample_polyline(ahead, DENSE_SPACING_M),
            "global_path_m": self._path.copy(),
            "obstacle_discs_m": None if self._discs is None else self._discs.copy(),
        }
