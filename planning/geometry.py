"""The static map and its geometry, shared by the simulator (clearance, detection) and every planner.

A :class:`StaticMap` is the arena's walls (the inner faces of the border, optional) plus static circles and
boxes. Everything geometric goes through one signed-distance function, :meth:`StaticMap.shape_distances`: for
every query point and every shape, the signed distance to its surface (negative inside the shape, or beyond a
wall) and the outward unit normal (the gradient of that distance). The rest is derived from it:
:meth:`~StaticMap.signed_distance` (the nearest surface, the simulator's clearance), collision checks of
points and straight segments (the global planners); the potential field sums the per-shape gradients.

Pure numpy; shapes are frozen dataclasses so problems built from them are hashable and picklable.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: a point closer than this to a circle's centre or a box's surface gets an arbitrary (but unit) normal [m]
DEGENERATE_M = 1e-12


@dataclass(frozen=True)
class StaticCircle:
    """A static circular obstacle (cylinder): centre (x, y) [m] and radius [m]."""

    center_m: tuple[float, float]
    radius_m: float


@dataclass(frozen=True)
class StaticBox:
    """A static box obstacle: centre (x, y) [m], half extents (hx, hy) [m], yaw [rad]."""

    center_m: tuple[float, float]
    half_extents_m: tuple[float, float]
    yaw_rad: float = 0.0


def circle_distances(points: np.ndarray, circle: StaticCircle) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance d = |p - c| - r of points (K, 2) to a circle and its gradient (K, 2), the radial unit."""
    diff = points - np.asarray(circle.center_m, dtype=float)
    norm = np.hypot(diff[:, 0], diff[:, 1])
    safe = np.maximum(norm, DEGENERATE_M)
    normal = np.where((norm > DEGENERATE_M)[:, None], diff / safe[:, None], np.array([1.0, 0.0]))
    return norm - circle.radius_m, normal


def box_distances(points: np.ndarray, box: StaticBox) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of points (K, 2) to a rotated box and its gradient (K, 2).

    In the box frame, with l = R^T (p - c) and q = |l| - h (per axis): d = |max(q, 0)| + min(max(q_x, q_y), 0).
    Outside, the gradient points from the nearest surface point to p; inside, it is the outward normal of the
    nearest face.
    """
    cos, sin = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
    dx, dy = points[:, 0] - box.center_m[0], points[:, 1] - box.center_m[1]
    local = np.stack([cos * dx + sin * dy, -sin * dx + cos * dy], axis=1)
    sign = np.where(local >= 0.0, 1.0, -1.0)
    q = np.abs(local) - np.asarray(box.half_extents_m, dtype=float)
    out = np.maximum(q, 0.0)
    out_norm = np.hypot(out[:, 0], out[:, 1])
    inside = np.minimum(q.max(axis=1), 0.0)
    face = np.eye(2)[np.argmax(q, axis=1)]  # the nearest face's axis, for points inside
    grad_local = (
        np.where((out_norm > DEGENERATE_M)[:, None], out / np.maximum(out_norm, DEGENERATE_M)[:, None], face) * sign
    )
    grad = np.stack(
        [cos * grad_local[:, 0] - sin * grad_local[:, 1], sin * grad_local[:, 0] + cos * grad_local[:, 1]], axis=1
    )
    return out_norm + inside, grad


_WALL_NORMALS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])  # inward: x_lo, x_hi, y_lo, y_hi


class StaticMap:
    """Known static geometry: the arena walls (the border of the arena), static circles and boxes.

    Attributes:
        bounds_m: (x_min, x_max, y_min, y_max) of the walls' inner faces, or ``None`` without walls.
        circles: static circles.
        boxes: static boxes.
    """

    def __init__(
        self,
        bounds_m: tuple[float, float, float, float] | None = None,
        circles: Sequence[StaticCircle] = (),
        boxes: Sequence[StaticBox] = (),
    ) -> None:
        """``bounds_m`` = (x_min, x_max, y_min, y_max) of the walls' inner faces, or ``None`` without walls."""
        self.bounds_m = None if bounds_m is None else tuple(float(b) for b in bounds_m)
        self.circles = tuple(circles)
        self.boxes = tuple(boxes)

    @property
    def num_shapes(self) -> int:
        """Number of shapes :meth:`shape_distances` reports: 4 walls (when present), circles, then boxes."""
        return (4 if self.bounds_m is not None else 0) + len(self.circles) + len(self.boxes)

    def shape_distances(self, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (K, S) from points (K, 2) to every shape, and its gradient (K, S, 2).

        Shapes in order: the four walls x_min, x_max, y_min, y_max (each a half-plane, distance positive on the
        arena's side), then the circles, then the boxes. The gradient is the unit normal pointing away from the
        shape, so ``p + (margin - d) n`` is the nearest point at distance ``margin``.
        """
        p = np.asarray(points_m, dtype=float).reshape(-1, 2)
        dists, grads = [], []
        if self.bounds_m is not None:
            x_lo, x_hi, y_lo, y_hi = self.bounds_m
            dists += [p[:, 0] - x_lo, x_hi - p[:, 0], p[:, 1] - y_lo, y_hi - p[:, 1]]
            grads += [np.broadcast_to(n, p.shape) for n in _WALL_NORMALS]
        for c in self.circles:
            d, g = circle_distances(p, c)
            dists.append(d)
            grads.append(g)
        for b in self.boxes:
            d, g = box_distances(p, b)
            dists.append(d)
            grads.append(g)
        if not dists:
            return np.zeros((len(p), 0)), np.zeros((len(p), 0, 2))
        return np.stack(dists, axis=1), np.stack(grads, axis=1)

    def signed_distance(self, points_m: np.ndarray) -> np.ndarray:
        """(K,) signed distance from each point (K, 2) to the nearest static surface [m]; negative inside.

        Beyond a wall counts as inside it; with no geometry at all the distance is infinite. The minimum of
        :meth:`shape_distances` without building the gradients (the episode asks for this twice per control tick);
        a minimum is exact in any order, so the numbers are the same.
        """
        p = np.asarray(points_m, dtype=float).reshape(-1, 2)
        out = np.full(len(p), np.inf)
        if self.bounds_m is not None:
            x_lo, x_hi, y_lo, y_hi = self.bounds_m
            x, y = p[:, 0], p[:, 1]
            out = np.minimum(np.minimum(x - x_lo, x_hi - x), np.minimum(y - y_lo, y_hi - y))
        for c in self.circles:
            out = np.minimum(out, circle_distances(p, c)[0])
        for b in self.boxes:
            out = np.minimum(out, box_distances(p, b)[0])
        return out

    def points_free(self, points_m: np.ndarray, clearance_m: float) -> np.ndarray:
        """(K,) True where a point is at least ``clearance_m`` from every static surface (and inside the walls)."""
        return self.signed_distance(points_m) >= clearance_m

    def segments_free(
        self, starts_m: np.ndarray, ends_m: np.ndarray, clearance_m: float, step_m: float = 0.05
    ) -> np.ndarray:
        """(E,) True where the straight segment from ``starts_m[e]`` to ``ends_m[e]`` keeps ``clearance_m``.

        Points are checked every ``step_m`` along each segment (both ends included); between two checked points
        the clearance can dip by at most ``step_m / 2``, so pass a clearance with that much to spare.
        """
        a = np.asarray(starts_m, dtype=float).reshape(-1, 2)
        b = np.asarray(ends_m, dtype=float).reshape(-1, 2)
        if len(a) == 0:
            return np.zeros(0, dtype=bool)
        length = np.hypot(*(b - a).T)
        n = np.maximum(np.ceil(length / step_m).astype(int), 1) + 1
        n_max = int(n.max())
        u = np.linspace(0.0, 1.0, n_max)[None, :, None]
        pts = a[:, None, :] + u * (b - a)[:, None, :]  # (E, n_max, 2): dense enough for the longest segment
        ok = self.points_free(pts.reshape(-1, 2), clearance_m).reshape(len(a), n_max)
        return ok.all(axis=1)


def arc_lengths(path_m: np.ndarray) -> np.ndarray:
    """(K,) cumulative arc length of a polyline (K, 2) at each of its vertices, from the first [m]."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path_m, axis=0).T))])


def point_at_arc_length(path_m: np.ndarray, s_cum: np.ndarray, s_m) -> np.ndarray:
    """Points (..., 2) of a polyline at arc lengths ``s_m``, clamped to its ends (``s_cum``: its arc_lengths)."""
    s = np.clip(np.asarray(s_m, dtype=float), 0.0, s_cum[-1])
    return np.stack([np.interp(s, s_cum, path_m[:, 0]), np.interp(s, s_cum, path_m[:, 1])], axis=-1)


def polyline_length(points_m: np.ndarray) -> float:
    """Length of a polyline (K, 2) [m]."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 2)
    return float(np.sum(np.hypot(*np.diff(p, axis=0).T))) if len(p) > 1 else 0.0


def resample_polyline(points_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points every ``spacing_m`` along a polyline (K, 2), both ends kept; repeated points are dropped."""
    p = np.asarray(points_m, dtype=float).reshape(-1, 2)
    if len(p) < 2:
        return p.copy()
    seg = np.hypot(*np.diff(p, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    if len(p) < 2:
        return p.copy()
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    n = max(int(np.ceil(s[-1] / spacing_m)), 1) + 1
    q = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])])
