"""Obstacle centres from one rangefinder scan: drop static hits, cluster consecutive rays, fit circles.

Steps of :func:`detect_obstacles`:

1. end points of the rays that hit, p_i = origin + range_i (cos a_i, sin a_i);
2. drop end points within ``static_tolerance_m`` of known static geometry (walls, static cylinders and boxes),
   or inside it (beyond a wall or within a static obstacle: noise pushed a hit on that surface through it);
3. cluster the remaining points in ray order (the ring wraps around from the last ray to the first): a point
   joins the previous one's cluster when they are at most ``cluster_gap_m`` apart (rays without a kept hit in
   between are skipped, so a dropout does not split an obstacle) and no ray between them returned from more
   than ``see_through_m`` beyond both (such a ray passed between two objects: a ray between two hits on one
   convex obstacle hits that obstacle too, no farther than the two hits plus its diameter's curvature); a
   cluster wider than ``cluster_gap_m`` end to end (more than one obstacle's diameter) is split at its widest
   gap between consecutive points, again until every part fits;
4. one centre per cluster: with a known radius r, least squares of |p_i - c| = r (Gauss-Newton)
   from the mean point pushed away from the sensor by r; a single hit gives c = p + r u (u the ray direction);
   without a known radius and with >= 3 points an algebraic circle fit (Kasa), falling back to the mean point
   pushed away by half the cluster's chord when the fit is implausible.

Each cluster is taken to be one obstacle: two obstacles that together look no wider than ``cluster_gap_m``, with
no ray seen passing between them (one partly hidden behind the other), merge into one detection between them.
Points on one cylinder are never more than its diameter apart, so ``cluster_gap_m`` at about the largest obstacle
diameter never splits an obstacle.
With few rays the error of a single-hit detection is set by where the ray meets the cylinder: up to ~r for a
ray grazing the edge (e.g. 36 rays, r = 0.3 m, beyond ~2.5 m); this geometric noise grows with distance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planning.geometry import StaticMap

GN_MAX_ITERS = 20  # Gauss-Newton iterations of the known-radius fit
GN_STEP_TOL_M2 = 1e-16  # stop when a step moves the centre less than 1e-8 m (squared) [m^2]


@dataclass(frozen=True)
class DetectionSettings:
    """Settings of :func:`detect_obstacles`.

    Attributes:
        cluster_gap_m: largest distance between consecutive hit points of one cluster [m].
        static_tolerance_m: hit points closer than this to known static geometry are discarded [m].
        assumed_radius_m: known obstacle radius [m] (0.3 m, the scene default), or ``None`` to fit it from the points.
        min_hits: clusters with fewer hit points are discarded.
        max_radius_m: a fitted radius above this is implausible and triggers the fallback [m].
        see_through_m: two hits are on different objects when a ray between them returned from this much
            farther than both [m] (it went between them; e.g. a wall hit behind a gap). ``inf``: never split so.
    """

    cluster_gap_m: float = 0.6
    static_tolerance_m: float = 0.1
    assumed_radius_m: float | None = 0.3
    min_hits: int = 1
    max_radius_m: float = 2.0
    see_through_m: float = 0.3

    def __post_init__(self) -> None:
        """Reject settings that cannot work."""
        if (self.cluster_gap_m <= 0 or self.static_tolerance_m < 0 or self.min_hits < 1 or self.max_radius_m <= 0
                or not self.see_through_m > 0):  # fmt: skip
            raise ValueError(f"invalid detection settings: {self}")
        if self.assumed_radius_m is not None and not 0 < self.assumed_radius_m <= self.max_radius_m:
            raise ValueError(f"assumed_radius_m must lie in (0, max_radius_m], got {self.assumed_radius_m}")


@dataclass(frozen=True)
class Detections:
    """Obstacle detections of one scan, world frame.

    Attributes:
        centers_m: (M, 2) estimated obstacle centres [m].
        radii_m: (M,) assumed or fitted radii [m].
        num_hits: (M,) number of hit points in each cluster.
        ray_indices: M integer arrays, the rays of each cluster in ring order.
    """

    centers_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    radii_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    num_hits: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    ray_indices: list[np.ndarray] = field(default_factory=list)

    def __len__(self) -> int:
        """Number of detections M."""
        return len(self.centers_m)


def _clusters(points: np.ndarray, gap_m: float, apart: np.ndarray | None = None) -> list[np.ndarray]:
    """Split points (K, 2), in ring order, into runs of consecutive points at most ``gap_m`` apart (with wrap).

    ``apart`` (K,) marks point k and the next (point 0 after the last) as on different objects whatever their
    distance.
    """
    if len(points) == 0:
        return []
    apart = np.zeros(len(points), dtype=bool) if apart is None else apart
    d = points[1:] - points[:-1]
    steps = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])  # np.linalg.norm(np.diff(points), axis=1), written out
    breaks = np.flatnonzero((steps > gap_m) | apart[:-1]) + 1
    groups = np.split(np.arange(len(points)), breaks)
    if len(groups) > 1 and np.linalg.norm(points[0] - points[-1]) <= gap_m and not apart[-1]:
        groups[0] = np.concatenate([groups.pop(), groups[0]])
    return groups


def _split_wide(points: np.ndarray, group: np.ndarray, width_m: float) -> list[np.ndarray]:
    """``group`` (indices into ``points``, in ring order) cut at its widest gaps until no part spans > ``width_m``."""
    pts = points[group]
    diff = pts[:, None, :] - pts[None, :, :]
    if len(group) < 2 or np.max(np.hypot(diff[..., 0], diff[..., 1])) <= width_m:
        return [group]
    cut = int(np.argmax(np.hypot(*np.diff(pts, axis=0).T))) + 1
    return _split_wide(points, group[:cut], width_m) + _split_wide(points, group[cut:], width_m)


def _seen_between(rays: np.ndarray, ranges: np.ndarray, returned: np.ndarray, margin_m: float) -> np.ndarray:
    """(K,) per kept ray: did a ray between it and the next kept one (ring order) return from beyond both?

    ``rays`` are the kept rays' indices (ascending), ``ranges`` and ``returned`` cover every ray of the scan.
    """
    if len(rays) == 0:
        return np.zeros(0, dtype=bool)
    far = np.where(returned, ranges, -np.inf)
    far[rays] = -np.inf  # the kept rays themselves are not between
    # rotated so that the first kept ray is ray 0: segment i runs from kept ray i up to the next (the last wraps);
    # the rotations are written as two slices (np.roll's result, at a third of its cost)
    first = int(rays[0])
    farthest = np.maximum.reduceat(np.concatenate([far[first:], far[:first]]), rays - first)
    following = np.concatenate([rays[1:], rays[:1]])
    return farthest > np.maximum(ranges[rays], ranges[following]) + margin_m


def _pushed_mean(points: np.ndarray, origin: np.ndarray, radius_m: float) -> np.ndarray:
    """Mean of the points moved ``radius_m`` further from the sensor."""
    mean = points.mean(axis=0)
    away = mean - origin
    norm = np.linalg.norm(away)
    return mean if norm == 0.0 else mean + radius_m * away / norm


def _plausible(center: np.ndarray, radius_m: float, points: np.ndarray, origin: np.ndarray, max_r: float) -> bool:
    """A centre beyond the points as seen from the sensor, with the sensor outside the circle."""
    if not (np.all(np.isfinite(center)) and np.isfinite(radius_m) and 0.0 < radius_m <= max_r):
        return False
    to_center = np.linalg.norm(center - origin)
    return bool(to_center > np.linalg.norm(points.mean(axis=0) - origin) and to_center > radius_m)


def _fit_known_radius(clusters: list[np.ndarray], origin: np.ndarray, radius_m: float, max_r: float) -> np.ndarray:
    """Centres (C, 2): least squares of |p_i - c| = r per cluster, from its pushed mean (kept if implausible).

    The starts and the plausibility test run on every cluster of the scan at once (padded to the largest); the
    Gauss-Newton iterations are written out per cluster in floats (:func:`_gauss_newton`): scipy's least_squares
    solves the same problem but costs ~0.3 ms per call in set-up, and a 2-unknown problem converges in a few
    steps. A single hit gives c = p + r u (u the ray direction: away from the sensor).
    """
    k_max = max(len(p) for p in clusters)
    pts = np.zeros((len(clusters), k_max, 2))
    mask = np.zeros((len(clusters), k_max), dtype=bool)
    for i, p in enumerate(clusters):
        pts[i, : len(p)], mask[i, : len(p)] = p, True
    counts = mask.sum(axis=1)
    mean = pts.sum(axis=1) / counts[:, None]
    away = mean - origin
    norm = np.hypot(away[:, 0], away[:, 1])
    start = np.where(norm[:, None] > 0.0, mean + radius_m * away / np.where(norm > 0.0, norm, 1.0)[:, None], mean)
    c = start.copy()
    for i in np.flatnonzero(counts > 1).tolist():  # a single hit's centre is its start; the others iterate
        c[i] = _gauss_newton(clusters[i].tolist(), *start[i].tolist(), radius_m)
    to_center = np.hypot(*(c - origin).T)
    plausible = np.all(np.isfinite(c), axis=1) & (to_center > norm) & (to_center > radius_m) & (radius_m <= max_r)
    return np.where(plausible[:, None] | (counts[:, None] == 1), c, start)


def _gauss_newton(points: list[list[float]], cx: float, cy: float, radius_m: float) -> tuple[float, float]:
    """Centre (cx, cy) by Gauss-Newton on |p_i - c| = r for one cluster's points [[x, y], ...], from (cx, cy).

    Stops after a step under 1e-8 m or at a singular J^T J. Written in Python floats: a cluster holds a handful of
    points, where each numpy call of a stacked iteration cost more than the arithmetic (this was half the
    detection's time). The operations are numpy's, term for term: r_i = max(hypot(p_i - c), 1e-12) - r with
    abs(complex(dx, dy)), which is C's hypot as np.hypot is (math.hypot rounds differently), J^T J and J^T r summed
    in point order from 0.0 as np.einsum sums them, and the 2x2 solve by Cramer's rule.
    """
    for _ in range(GN_MAX_ITERS):
        a00 = a01 = a11 = b0 = b1 = 0.0  # J^T J and J^T res
        for px, py in points:
            dx, dy = px - cx, py - cy
            dist = max(abs(complex(dx, dy)), 1e-12)
            jx, jy = -dx / dist, -dy / dist
            res = dist - radius_m
            a00 += jx * jx
            a01 += jx * jy
            a11 += jy * jy
            b0 += jx * res
            b1 += jy * res
        det = a00 * a11 - a01 * a01
        if not abs(det) >= 1e-12:  # singular (or NaN): keep the centre reached
            break
        step_x = (a11 * -b0 - a01 * -b1) / det
        step_y = (a00 * -b1 - a01 * -b0) / det
        cx, cy = cx + step_x, cy + step_y
        if step_x * step_x + step_y * step_y < GN_STEP_TOL_M2:
            break
    return cx, cy


def _fit_free_radius(points: np.ndarray, origin: np.ndarray, max_r: float) -> tuple[np.ndarray, float]:
    """Kasa circle fit for >= 3 points, else (or if implausible) the mean pushed away by half the chord."""
    chord_half = 0.5 * float(np.linalg.norm(points[-1] - points[0]))
    fallback = (_pushed_mean(points, origin, chord_half), chord_half)
    if len(points) < 3:
        return fallback
    mean = points.mean(axis=0)
    q = points - mean  # centred for conditioning: q.q + D qx + E qy + F = 0
    a = np.column_stack([q, np.ones(len(q))])
    (d, e, f), *_ = np.linalg.lstsq(a, -(q * q).sum(axis=1), rcond=None)
    center_q = np.array([-d / 2, -e / 2])
    r2 = center_q @ center_q - f
    if r2 <= 0:
        return fallback
    center, radius = mean + center_q, float(np.sqrt(r2))
    return (center, radius) if _plausible(center, radius, points, origin, max_r) else fallback


def detect_obstacles(
    origin_m: np.ndarray,
    angles_rad: np.ndarray,
    ranges_m: np.ndarray,
    hit: np.ndarray,
    static_map: StaticMap,
    settings: DetectionSettings,
) -> Detections:
    """Obstacle centres (world frame) from one scan: rays (R,) in ring order from ``origin_m`` (2,)."""
    origin = np.asarray(origin_m, dtype=float).reshape(2)
    angles = np.asarray(angles_rad, dtype=float)
    ranges = np.asarray(ranges_m, dtype=float)
    hits = np.asarray(hit, dtype=bool) & np.isfinite(ranges) & (ranges > 0)
    rays = np.flatnonzero(hits)
    ends = origin[None, :] + ranges[rays, None] * np.stack([np.cos(angles[rays]), np.sin(angles[rays])], axis=1)
    keep = static_map.signed_distance(ends) >= settings.static_tolerance_m
    rays, ends = rays[keep], ends[keep]
    apart = _seen_between(rays, ranges, hits, settings.see_through_m) if np.isfinite(settings.see_through_m) else None

    groups = [
        part
        for g in _clusters(ends, settings.cluster_gap_m, apart)
        for part in _split_wide(ends, g, settings.cluster_gap_m)
        if len(part) >= settings.min_hits
    ]
    if not groups:
        return Detections()
    if settings.assumed_radius_m is not None:
        radius = float(settings.assumed_radius_m)
        centers = _fit_known_radius([ends[g] for g in groups], origin, radius, settings.max_radius_m)
        radii = np.full(len(groups), radius)
    else:
        fits = [_fit_free_radius(ends[g], origin, settings.max_radius_m) for g in groups]
        centers, radii = np.array([f[0] for f in fits]), np.array([f[1] for f in fits])
    counts = np.array([len(g) for g in groups], dtype=int)
    return Detections(np.asarray(centers), radii, counts, [rays[g] for g in groups])
