"""Obstacle detection from one scan, on scans computed analytically (ray-circle, ray-box, ray-wall)."""

from __future__ import annotations

import numpy as np
import pytest

from planning.geometry import StaticBox, StaticCircle, StaticMap
from sim.detection import Detections, DetectionSettings, detect_obstacles

MAX_RANGE_M = 5.0
BOUNDS = (-2.0, 14.0, -2.0, 12.0)


def ray_circle(origin: np.ndarray, dirs: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    """Distance along each unit ray to a circle (inf where it misses): smallest t >= 0 of |o + t d - c| = r."""
    oc = origin - center
    b = dirs @ oc
    disc = b**2 - (oc @ oc - radius**2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t >= 0), t, np.inf)


def ray_box(origin: np.ndarray, dirs: np.ndarray, box: StaticBox) -> np.ndarray:
    """Distance along each unit ray to a rotated box (slab method; inf where it misses)."""
    c, s = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
    rot = np.array([[c, s], [-s, c]])  # world -> box frame
    o = rot @ (origin - np.asarray(box.center_m))
    d = dirs @ rot.T
    half = np.asarray(box.half_extents_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((t_near <= t_far) & (t_near >= 0), t_near, np.inf)


def ray_walls(origin: np.ndarray, dirs: np.ndarray, bounds: tuple[float, float, float, float]) -> np.ndarray:
    """Distance along each unit ray from inside the arena to its border."""
    x_lo, x_hi, y_lo, y_hi = bounds
    with np.errstate(divide="ignore"):
        tx = np.where(dirs[:, 0] > 0, (x_hi - origin[0]) / dirs[:, 0], (x_lo - origin[0]) / dirs[:, 0])
        ty = np.where(dirs[:, 1] > 0, (y_hi - origin[1]) / dirs[:, 1], (y_lo - origin[1]) / dirs[:, 1])
    return np.minimum(np.abs(tx), np.abs(ty))


def scan(
    origin, num_rays, cylinders=(), boxes=(), walls=None, heading_rad=0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free ring scan: angles, ranges (max range at a miss), hit flags."""
    origin = np.asarray(origin, dtype=float)
    angles = heading_rad + 2 * np.pi * np.arange(num_rays) / num_rays
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    dist = np.full(num_rays, np.inf)
    for center, radius in cylinders:
        dist = np.minimum(dist, ray_circle(origin, dirs, np.asarray(center, dtype=float), radius))
    for box in boxes:
        dist = np.minimum(dist, ray_box(origin, dirs, box))
    if walls is not None:
        dist = np.minimum(dist, ray_walls(origin, dirs, walls))
    hit = dist <= MAX_RANGE_M
    return origin, angles, np.where(hit, dist, MAX_RANGE_M), hit


def detect(scan_result, static_map=None, **settings) -> Detections:
    origin, angles, ranges, hit = scan_result
    return detect_obstacles(origin, angles, ranges, hit, static_map or StaticMap(), DetectionSettings(**settings))


@pytest.mark.parametrize(
    ("num_rays", "radius_m", "assumed"),
    [(36, 0.5, True), (360, 0.3, True), (360, 0.3, False), (360, 0.5, False)],
)
def test_centres_within_5cm_out_to_3m(num_rays: int, radius_m: float, assumed: bool) -> None:
    origin = np.array([1.0, 2.0])
    heading = 0.3
    worst = 0.0
    for distance in (0.8, 1.5, 2.2, 3.0):
        for bearing in np.linspace(-np.pi, np.pi, 29, endpoint=False) + 0.013:
            center = origin + distance * np.array([np.cos(bearing), np.sin(bearing)])
            found = detect(
                scan(origin, num_rays, [(center, radius_m)], heading_rad=heading),
                assumed_radius_m=radius_m if assumed else None,
                cluster_gap_m=2 * radius_m,
            )
            assert len(found) == 1, (distance, bearing)
            worst = max(worst, float(np.linalg.norm(found.centers_m[0] - center)))
            if not assumed:
                assert abs(found.radii_m[0] - radius_m) < 0.05
    assert worst < 0.05


def test_single_hit_error_is_bounded_by_the_radius() -> None:
    """36 rays, r = 0.3 m at 3 m: usually one hit, so the centre is off by up to ~r (geometric sensor noise)."""
    origin = np.zeros(2)
    errors = []
    for bearing in np.linspace(0.0, np.deg2rad(10.0), 21):
        center = 3.0 * np.array([np.cos(bearing), np.sin(bearing)])
        found = detect(scan(origin, 36, [(center, 0.3)]), assumed_radius_m=0.3)
        assert len(found) == 1
        errors.append(np.linalg.norm(found.centers_m[0] - center))
    assert max(errors) < 0.3 and min(errors) < 1e-6


def test_walls_and_static_geometry_are_discarded() -> None:
    box = StaticBox((5.0, 3.0), (0.5, 0.8), yaw_rad=0.4)
    pillar = StaticCircle((1.0, 4.5), 0.5)
    static_map = StaticMap(BOUNDS, [pillar], [box])
    origin = np.array([2.5, 2.8])
    for num_rays in (36, 360):
        only_static = scan(origin, num_rays, [(pillar.center_m, pillar.radius_m)], [box], walls=BOUNDS)
        assert only_static[3].sum() > 0  # the scan does see the box and the pillar
        assert len(detect(only_static, static_map)) == 0
        mover = np.array([2.0, 0.6])
        with_mover = scan(origin, num_rays, [(pillar.center_m, 0.5), (mover, 0.3)], [box], walls=BOUNDS)
        found = detect(with_mover, static_map)
        assert len(found) == 1
        assert np.linalg.norm(found.centers_m[0] - mover) < 0.05


def test_two_separated_obstacles_and_wrap_around() -> None:
    origin = np.zeros(2)
    a, b = np.array([1.5, 0.02]), np.array([-1.0, 1.5])  # a straddles ray 0 (the wrap from the last ray)
    for num_rays in (36, 360):
        found = detect(scan(origin, num_rays, [(a, 0.3), (b, 0.3)]), assumed_radius_m=0.3)
        assert len(found) == 2
        order = np.argsort(found.centers_m[:, 0])[::-1]
        np.testing.assert_allclose(found.centers_m[order], [a, b], atol=0.05)
        first = found.ray_indices[int(order[0])]
        assert 0 in first and num_rays - 1 in first and found.num_hits[order[0]] == len(first)


def test_touching_obstacles_side_by_side_are_split_by_their_width() -> None:
    """Touching obstacles form one cluster of gaps, wider than one obstacle: it is cut between them."""
    a, b = (2.0, 0.3), (2.0, -0.3)
    found = detect(scan(np.zeros(2), 360, [(a, 0.3), (b, 0.3)]), assumed_radius_m=0.3)
    assert len(found) == 2
    order = np.argsort(found.centers_m[:, 1])[::-1]
    np.testing.assert_allclose(found.centers_m[order], [a, b], atol=0.05)


def test_two_obstacles_no_wider_than_one_merge() -> None:
    """Documented limitation: two obstacles that together look no wider than one are one detection between them."""
    found = detect(scan(np.zeros(2), 360, [((2.0, 0.12), 0.12), ((2.0, -0.12), 0.12)]), assumed_radius_m=0.3)
    assert len(found) == 1
    assert abs(found.centers_m[0, 1]) < 0.05


def test_empty_scan_and_min_hits() -> None:
    origin, angles, ranges, hit = scan(np.zeros(2), 36, [])
    assert not hit.any()
    found = detect((origin, angles, ranges, hit))
    assert len(found) == 0 and found.centers_m.shape == (0, 2) and found.ray_indices == []
    few = detect(scan(np.zeros(2), 36, [((3.0, 0.0), 0.3)]), min_hits=3)
    assert len(few) == 0


def test_free_radius_fallback_on_a_flat_cluster() -> None:
    """Collinear points (a flat surface) are no circle: the fallback is finite and beyond the points."""
    origin = np.zeros(2)
    angles = np.deg2rad(np.arange(-5.0, 6.0))
    ranges = 2.0 / np.cos(angles)  # the line x = 2
    found = detect_obstacles(origin, angles, ranges, np.ones_like(angles, dtype=bool), StaticMap(),
                             DetectionSettings(assumed_radius_m=None, max_radius_m=1.0))  # fmt: skip
    assert len(found) == 1 and np.all(np.isfinite(found.centers_m)) and found.centers_m[0, 0] > 2.0
    assert 0.0 < found.radii_m[0] <= 1.0


def test_a_ray_seen_passing_between_two_close_obstacles_splits_them() -> None:
    """As on seed 1069 of random_mixed: two obstacles 0.18 m apart about 1 m away; the ray between them hits a wall."""
    origin = np.array([11.0, 5.0])  # the wall x = 14 is 3.2 m behind the gap
    walls = StaticMap(BOUNDS)
    a = origin + 1.05 * np.array([1.0, 0.0])  # hit by the rays at -10, 0, 10 degrees
    b = origin + 1.20 * np.array([np.cos(np.deg2rad(40.0)), np.sin(np.deg2rad(40.0))])  # by those at 30, 40, 50
    settings = {"assumed_radius_m": 0.3, "cluster_gap_m": 2.0}  # wide enough for the pair: only the ray splits them

    split = detect(scan(origin, 36, [(a, 0.3), (b, 0.3)], walls=BOUNDS), walls, **settings)
    assert len(split) == 2
    assert min(np.linalg.norm(split.centers_m - a, axis=1)) < 0.05
    assert min(np.linalg.norm(split.centers_m - b, axis=1)) < 0.05
    # the ray between them returned nothing (no wall in range): no evidence of a gap, one merged detection
    assert len(detect(scan(origin, 36, [(a, 0.3), (b, 0.3)]), walls, **settings)) == 1
    assert len(detect(scan(origin, 36, [(a, 0.3), (b, 0.3)], walls=BOUNDS), walls, see_through_m=np.inf,
                      **settings)) == 1  # fmt: skip


def test_a_cluster_wider_than_one_obstacle_is_split_at_its_widest_gaps() -> None:
    """As on seed 1069 of random_mixed: three obstacles in a row, each gap under cluster_gap_m, no ray between."""
    origin = np.zeros(2)
    centres = [1.6 * np.array([np.cos(np.deg2rad(d)), np.sin(np.deg2rad(d))]) for d in (-32.0, 0.0, 32.0)]
    found = detect(scan(origin, 36, [(c, 0.3) for c in centres]), assumed_radius_m=0.3, cluster_gap_m=0.85)
    assert len(found) == 3
    for c in centres:
        assert min(np.linalg.norm(found.centers_m - c, axis=1)) < 0.1


def test_stacked_fit_gives_each_cluster_the_numbers_of_its_own_fit() -> None:
    """Fitting the clusters of a scan together (some done early, single hits not iterated) is fitting each alone."""
    from sim.detection import _fit_known_radius

    rng = np.random.default_rng(7)
    origin = np.array([0.5, -0.2])
    for _ in range(200):
        clusters = []
        for _ in range(int(rng.integers(1, 6))):
            k = int(rng.choice([1, 2, 3, 5, 8, 30]))
            centre = origin + rng.uniform(0.6, 5.0) * np.array([1.0, 0.0]) @ _rotation(rng.uniform(0, 2 * np.pi))
            bearing = np.arctan2(*(origin - centre)[::-1]) + rng.uniform(-1.0, 1.0, k)
            points = centre + 0.3 * np.stack([np.cos(bearing), np.sin(bearing)], axis=1)
            clusters.append(points + rng.normal(0.0, 0.01, points.shape))
        together = _fit_known_radius(clusters, origin, 0.3, 2.0)
        alone = np.array([_fit_known_radius([c], origin, 0.3, 2.0)[0] for c in clusters])
        np.testing.assert_array_equal(together, alone)


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, s], [-s, c]])


def test_seen_between_and_clusters_match_their_plain_definitions() -> None:
    """The ring rotations (slices) and the step lengths (written out) give np.roll's and np.linalg.norm's results."""
    from sim.detection import _clusters, _seen_between

    rng = np.random.default_rng(11)
    for _ in range(300):
        num_rays = int(rng.choice([8, 36, 360]))
        rays = np.sort(rng.choice(num_rays, int(rng.integers(1, num_rays + 1)), replace=False))
        ranges, returned = rng.uniform(0.1, 5.0, num_rays), rng.random(num_rays) < 0.8
        far = np.where(returned, ranges, -np.inf)
        far[rays] = -np.inf
        farthest = np.maximum.reduceat(np.roll(far, -rays[0]), rays - rays[0])
        expected = farthest > np.maximum(ranges[rays], ranges[np.roll(rays, -1)]) + 0.3
        np.testing.assert_array_equal(_seen_between(rays, ranges, returned, 0.3), expected)
        points = rng.normal(size=(len(rays), 2)) * 0.5
        apart = rng.random(len(rays)) < 0.1
        breaks = np.flatnonzero((np.linalg.norm(np.diff(points, axis=0), axis=1) > 0.6) | apart[:-1]) + 1
        expected = np.split(np.arange(len(points)), breaks)
        if len(expected) > 1 and np.linalg.norm(points[0] - points[-1]) <= 0.6 and not apart[-1]:
            expected[0] = np.concatenate([expected.pop(), expected[0]])
        got = _clusters(points, 0.6, apart)
        assert [g.tolist() for g in got] == [g.tolist() for g in expected]
