"""Batched offline filtering: many series in lockstep give the per-series filter's numbers, for every estimator."""

import numpy as np
import pytest

import estimation.sdae_r  # noqa: F401 - registers the network R estimators
from estimation.r_base import BatchRContext, PerTrackBatch, RContext
from estimation.r_estimators import make_r_estimator
from estimation.tracker import TrackerSettings, filter_trajectory
from estimation.trajectory_filter import filter_trajectories, safe_r_batch

#: every R estimator that is cheap offline (pf keeps its per-track path)
ESTIMATORS = ["fixed", "oracle", "sage-husa", "innovation", "vb", "sdae", "sdae-paper", "dae", "dae-paper", "sdae-sgd"]
FIELDS = ("x", "P", "R", "innovation", "S")


def make_series(seed=0):
    """Seven series of different lengths, periods and gaps (leading NaNs, holes, a repeated time stamp)."""
    rng = np.random.default_rng(seed)
    out = []
    for n, (length, period_s) in enumerate([(60, 0.1), (45, 0.1), (80, 0.4), (1, 0.1), (30, 0.05), (70, 0.1),
                                            (52, 0.2)]):  # fmt: skip
        t = 3.0 + period_s * np.arange(length)
        truth = rng.uniform(-3, 3, 2) + np.outer(t - 3.0, rng.uniform(-1, 1, 2))
        sigma = 0.02 + 0.1 * rng.random()
        z = truth + sigma * rng.standard_normal(truth.shape)
        if n == 1:
            z[:4] = np.nan  # starts late
            z[20:25] = np.nan  # a gap the filter predicts across
        if n == 5:
            t[40:] += 1.0  # a time jump
            t[10] = t[9]  # a repeated stamp: no prediction between them
            z[[3, 33, 34]] = np.nan
        out.append((t, z))
    return out


def assert_same(batched, single, rtol=1e-9):
    """Every per-step array of two FilterResults equal within ``rtol`` (NaN where the other is NaN)."""
    np.testing.assert_array_equal(batched.updated, single.updated)
    for name in FIELDS:
        a, b = getattr(batched, name), getattr(single, name)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=name)
        np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-15, err_msg=name)


@pytest.mark.parametrize("model", ["cv", "unicycle"])
@pytest.mark.parametrize("name", ESTIMATORS)
def test_batched_equals_per_track(name, model):
    series = make_series()
    s = TrackerSettings(accel_psd_m2ps3=0.3, motion_model=model)
    batched = filter_trajectories(series, make_r_estimator(name), s, nominal_sigma_m=0.08, true_sigma_m=0.05)
    assert len(batched) == len(series) and batched.model == model
    for n, (t, z) in enumerate(series):
        single = filter_trajectory(t, z, None, make_r_estimator(name), s, nominal_sigma_m=0.08, true_sigma_m=0.05)
        assert_same(batched.track(n), single)
    assert batched.updated.sum() > 300


def test_per_track_fallback_equals_the_batched_twin():
    """An estimator without a batched twin runs one instance per series, with the same numbers."""
    series = make_series(1)
    twin = filter_trajectories(series, make_r_estimator("vb"), nominal_sigma_m=0.1)
    loop = filter_trajectories(series, PerTrackBatch(lambda: make_r_estimator("vb")), nominal_sigma_m=0.1)
    for n in range(len(series)):
        assert_same(twin.track(n), loop.track(n))


def test_safe_r_batch_matches_the_tracker():
    from estimation.tracker import _safe_r

    rng = np.random.default_rng(3)
    rs = rng.normal(0.0, 0.01, (200, 2, 2))
    rs[:50] = rs[:50] @ rs[:50].swapaxes(-1, -2) + 1e-4 * np.eye(2)  # clearly PD
    rs[60] = np.nan
    rs[61, 0, 1] = np.inf
    rs[62] = 1e-12 * np.eye(2)  # below the floor
    fallback = np.broadcast_to(0.01 * np.eye(2), rs.shape)
    got = safe_r_batch(rs, fallback)
    for r, g, f in zip(rs, got, fallback, strict=True):
        np.testing.assert_allclose(g, _safe_r(r, f), rtol=1e-12, atol=1e-20)
    assert np.all(np.linalg.eigvalsh(got) > 0)
    # diagonal R (what every estimator returns), from below the floor to 10 m^2: the fast path agrees too
    diag = np.zeros((300, 2, 2))
    diag[:, 0, 0], diag[:, 1, 1] = 10.0 ** rng.uniform(-9.0, 1.0, (2, 300))
    for batch in (diag, diag[diag[:, 0, 0] > 1e-7]):  # with and without entries near the floor
        got = safe_r_batch(batch, batch)
        for r, g in zip(batch, got, strict=True):
            np.testing.assert_allclose(g, _safe_r(r, r), rtol=1e-12, atol=1e-20)


def test_batch_context_row_is_the_single_track_context():
    ctx = BatchRContext(np.array([1.0, 2.0]), np.ones((2, 2)), np.zeros((2, 2)), np.stack([np.eye(2)] * 2),
                        np.array([0.1, 0.2]), None, np.array([3.0, 4.0]))  # fmt: skip
    row = ctx.row(1)
    assert isinstance(row, RContext)
    assert row.t_s == 2.0 and row.nominal_sigma_m == 0.2 and row.true_sigma_m is None and row.range_m == 4.0


def test_unsorted_times_mismatched_lengths_and_no_series():
    t = np.array([0.0, 0.2, 0.1])
    with pytest.raises(ValueError, match="non-decreasing"):
        filter_trajectories([(t, np.zeros((3, 2)))])
    with pytest.raises(ValueError, match="differ in length"):
        filter_trajectories([(np.arange(3.0), np.zeros((4, 2)))])
    with pytest.raises(ValueError, match="motion model"):
        filter_trajectories([(np.arange(3.0), np.zeros((3, 2)))], model="bicycle")
    empty = filter_trajectories([])
    assert len(empty) == 0 and empty.x.shape == (0, 4)
