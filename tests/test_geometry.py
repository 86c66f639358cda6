"""Static-map geometry and the robot's unicycle model, against independent computations."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from planning.geometry import StaticBox, StaticCircle, StaticMap, polyline_length, resample_polyline
from planning.unicycle import exact_step, rk4_step, rollout, unicycle_f, unicycle_jacobians

SMAP = StaticMap((0.0, 10.0, 0.0, 8.0), [StaticCircle((3.0, 3.0), 0.5)], [StaticBox((7.0, 5.0), (1.0, 0.5), 0.4)])


def _box_distance_by_sampling(point: np.ndarray, box: StaticBox, n: int = 4001) -> float:
    """Distance to a box's outline from dense samples of its four edges (independent of the closed form)."""
    hx, hy = box.half_extents_m
    u = np.linspace(-1.0, 1.0, n)
    local = np.concatenate([np.column_stack([u * hx, np.full(n, s * hy)]) for s in (-1, 1)]
                           + [np.column_stack([np.full(n, s * hx), u * hy]) for s in (-1, 1)])  # fmt: skip
    c, s = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
    world = local @ np.array([[c, s], [-s, c]]) + np.asarray(box.center_m)
    return float(np.min(np.hypot(*(world - point).T)))


def test_signed_distance_matches_sampled_outlines_and_is_negative_inside():
    box = SMAP.boxes[0]
    pts = np.random.default_rng(0).uniform([4.0, 2.5], [10.0, 7.5], (60, 2))
    d, _ = SMAP.shape_distances(pts)
    box_d = d[:, 5]  # 4 walls, 1 circle, then the box
    for p, got in zip(pts, box_d, strict=True):
        assert abs(abs(got) - _box_distance_by_sampling(p, box)) < 2e-3
    assert SMAP.signed_distance(np.array([[3.0, 3.2]]))[0] == pytest.approx(-0.3)
    assert SMAP.signed_distance(np.array([[7.0, 5.0]]))[0] < 0
    assert SMAP.signed_distance(np.array([[-0.5, 4.0]]))[0] == pytest.approx(-0.5)  # beyond the wall
    assert SMAP.signed_distance(np.array([[1.0, 6.0]]))[0] == pytest.approx(1.0)  # nearest: the x_min wall
    assert np.all(np.isinf(StaticMap().signed_distance(pts)))


def test_gradients_match_finite_differences():
    pts = np.random.default_rng(1).uniform([0.5, 0.5], [9.5, 7.5], (200, 2))
    d, g = SMAP.shape_distances(pts)
    h = 1e-6
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = h
        fd = (SMAP.shape_distances(pts + step)[0] - SMAP.shape_distances(pts - step)[0]) / (2 * h)
        # the SDF is not differentiable on a box's medial axis; away from it the gradient is exact
        smooth = np.abs(fd - g[..., axis]) < 1e-4
        assert smooth.mean() > 0.98
    np.testing.assert_allclose(np.linalg.norm(g, axis=2), 1.0)


def test_segments_and_points_free():
    starts = np.array([[1.0, 1.0], [1.0, 3.0], [1.0, 7.0]])
    ends = np.array([[9.0, 1.0], [5.0, 3.0], [9.0, 7.0]])
    np.testing.assert_array_equal(SMAP.segments_free(starts, ends, 0.3), [True, False, True])
    assert not SMAP.segments_free(starts[2:], ends[2:], 1.5)[0]  # 1 m from the top wall
    np.testing.assert_array_equal(SMAP.points_free(np.array([[3.0, 3.6], [3.0, 4.0]]), 0.3), [False, True])


def test_polylines():
    line = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    assert polyline_length(line) == pytest.approx(7.0)
    pts = resample_polyline(line, 0.5)
    assert polyline_length(pts) == pytest.approx(7.0)
    assert np.allclose(pts[0], line[0]) and np.allclose(pts[-1], line[-1])
    assert np.max(np.hypot(*np.diff(pts, axis=0).T)) <= 0.5 + 1e-9


def test_unicycle_jacobians_match_finite_differences():
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(20):
        x = rng.uniform([-5, -5, -np.pi], [5, 5, np.pi])
        u = rng.uniform([-1, -2], [1, 2])
        a, b = unicycle_jacobians(x, u)
        fd_a = np.column_stack([(unicycle_f(x + h * e, u) - unicycle_f(x - h * e, u)) / (2 * h) for e in np.eye(3)])
        fd_b = np.column_stack([(unicycle_f(x, u + h * e) - unicycle_f(x, u - h * e)) / (2 * h) for e in np.eye(2)])
        np.testing.assert_allclose(a, fd_a, atol=1e-8)
        np.testing.assert_allclose(b, fd_b, atol=1e-8)


def test_rk4_matches_the_exact_arc_in_numpy_and_casadi():
    x = np.array([1.0, -2.0, 0.3])
    for u in (np.array([0.8, 0.0]), np.array([0.8, 1.5]), np.array([-0.5, -2.0])):
        exact = exact_step(x, u, 0.1)
        np.testing.assert_allclose(rk4_step(x, u, 0.1), exact, atol=1e-7)
        sym = np.array(rk4_step(ca.DM(x), ca.DM(u), 0.1)).ravel()
        np.testing.assert_allclose(sym, exact, atol=1e-7)
    # a full circle at v = 1, omega = 1 comes back to the start
    end = rollout(x, np.array([1.0, 1.0]), 2 * np.pi / 100, 100)[-1]
    np.testing.assert_allclose(end[:2], x[:2], atol=1e-9)


@pytest.mark.parametrize(
    "static_map",
    [
        StaticMap((-2.0, 14.0, -2.0, 12.0)),
        StaticMap((0.0, 10.0, 0.0, 8.0), circles=(StaticCircle((3.0, 4.0), 0.5), StaticCircle((7.0, 1.0), 1.2))),
        StaticMap(None, boxes=(StaticBox((5.0, 5.0), (1.0, 0.4), 0.3),), circles=(StaticCircle((2.0, 2.0), 0.3),)),
        StaticMap(None),
    ],
    ids=["walls", "walls+circles", "box+circle", "empty"],
)
def test_signed_distance_equals_the_minimum_over_the_shape_distances(static_map):
    """The map's distance (no gradients) is the minimum of :meth:`StaticMap.shape_distances` to the bit."""
    points = np.random.default_rng(3).uniform(-4.0, 16.0, size=(500, 2))
    points[:4] = [[-2.0, 0.0], [5.0, 5.0], [3.0, 4.5], [14.0, 12.0]]  # on a wall, inside a box, on a circle, a corner
    d, _ = static_map.shape_distances(points)
    expected = d.min(axis=1) if d.shape[1] else np.full(len(points), np.inf)
    np.testing.assert_array_equal(static_map.signed_distance(points), expected)
