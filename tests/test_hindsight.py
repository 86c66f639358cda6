"""The hindsight-tuned Kalman filter (estimation.hindsight): the limit row of the tracking benchmark.

Margins measured on the data below (seed 3, 20 s at 0.1 s): on a straight line with white noise sigma 0.2 m the
tuned filter's RMSE is about 40 % below the fixed-R KF's (q goes to its lower bound); on the CV filter's own model
with the nominal sigma 3x too high it is at least as good as the filter with the true q and R, and its q / R
(what one run's RMSE pins down) is within a factor 2 of the true one.
"""

import math

import numpy as np
import pytest
from scipy import optimize

from benchmarks.tracking_harness import cv_white_acceleration_trajectory
from estimation import models
from estimation.hindsight import (
    HindsightSettings,
    cv_filter_rmse,
    hindsight_filter,
    hindsight_filters,
    nelder_mead_points,
    tuned_settings,
)
from estimation.metrics import tracking_metrics
from estimation.r_estimators import FixedR
from estimation.tracker import TrackerSettings, filter_trajectory
from estimation.trajectory_filter import filter_candidate_positions, filter_trajectories

DT_S = 0.1
N_STEPS = 200


def _straight_line(sigma_m: float, seed: int = 3):
    rng = np.random.default_rng(seed)
    times = DT_S * np.arange(N_STEPS)
    truth = np.array([1.0, -2.0]) + times[:, None] * np.array([0.8, 0.5])
    return times, truth, truth + sigma_m * rng.standard_normal(truth.shape)


def _rmse(times, truth, result) -> float:
    return tracking_metrics(times, truth, result.x[:, :2])["rmse"]


def test_tuned_filter_beats_the_fixed_filter_on_a_straight_line():
    times, truth, z = _straight_line(0.2)
    tuned = hindsight_filter(times, z, truth, "cv", 0.2)
    fixed = filter_trajectory(times, z, "cv", FixedR(), TrackerSettings(), nominal_sigma_m=0.2)
    assert tuned.rmse_m == pytest.approx(_rmse(times, truth, tuned.result), rel=1e-12)
    assert tuned.rmse_m < 0.8 * _rmse(times, truth, fixed), "hindsight not 20 % below fixed (measured ~40 %)"
    assert tuned.accel_psd_m2ps3 < 0.05  # a straight line needs (almost) no process noise
    assert tuned.evaluations <= 1 + 4 * 3 + HindsightSettings().refine_evaluations + 3


def test_never_worse_than_its_base_point_and_deterministic():
    times, truth, z = _straight_line(0.05, seed=5)
    base = TrackerSettings(accel_psd_m2ps3=0.5)
    grid_only = HindsightSettings(log10_q_grid=(2.0,), log10_scale_grid=(1.0,), refine_evaluations=0)
    tuned = hindsight_filter(times, z, truth, "cv", 0.05, base, grid_only)
    fixed = filter_trajectory(times, z, "cv", FixedR(), base, nominal_sigma_m=0.05)
    assert tuned.rmse_m <= _rmse(times, truth, fixed) + 1e-15  # the base point (q_base, s = 1) is always evaluated
    again = hindsight_filter(times, z, truth, "cv", 0.05, base)
    once_more = hindsight_filter(times, z, truth, "cv", 0.05, base)
    assert np.array_equal(again.result.x, once_more.result.x, equal_nan=True)
    assert (again.accel_psd_m2ps3, again.r_scale) == (once_more.accel_psd_m2ps3, once_more.r_scale)


def test_at_least_as_good_as_the_true_noise_on_the_filters_own_model():
    rng = np.random.default_rng(11)
    q_true, sigma = 0.02, 0.1
    truth = cv_white_acceleration_trajectory(300, DT_S, q_true, 0.6, rng)
    times = DT_S * np.arange(300)
    z = truth + sigma * rng.standard_normal(truth.shape)
    base = TrackerSettings(init_speed_sigma_mps=0.6)
    tuned = hindsight_filter(times, z, truth, "cv", 3.0 * sigma, base)
    true_noise = filter_trajectory(times, z, "cv", FixedR(sigma_m=sigma), tuned_settings(base, q_true),
                                   nominal_sigma_m=3.0 * sigma)  # fmt: skip
    assert tuned.rmse_m <= _rmse(times, truth, true_noise)
    # one run's RMSE pins q / R (the Kalman gain), not q and R apart: measured 1.1 against the true 2
    ratio = tuned.accel_psd_m2ps3 / (tuned.r_scale * 3.0 * sigma) ** 2
    assert q_true / sigma**2 / 4 < ratio < 4 * q_true / sigma**2, f"q / R = {ratio:.2f}, true {q_true / sigma**2}"


def test_unicycle_yaw_noise_scales_with_q():
    base = TrackerSettings(motion_model="unicycle", accel_psd_m2ps3=0.5, yaw_accel_psd_rad2ps3=0.2)
    tuned = tuned_settings(base, 0.05)
    assert tuned.accel_psd_m2ps3 == pytest.approx(0.05)
    assert tuned.yaw_accel_psd_rad2ps3 == pytest.approx(0.02)
    times = DT_S * np.arange(80)
    truth = np.stack([2.0 * np.cos(0.3 * times), 2.0 * np.sin(0.3 * times)], axis=1)
    z = truth + 0.05 * np.random.default_rng(2).standard_normal(truth.shape)
    out = hindsight_filter(times, z, truth, "unicycle", 0.05, base, HindsightSettings(refine_evaluations=4))
    assert out.result.model == "unicycle" and np.all(np.isfinite(out.result.x[1:]))
    assert models.STATE_DIM["unicycle"] == 5


# ----------------------------------------------------------------------------------------------------------------
# The fast search gives the plain search's answer (issue 8)
# ----------------------------------------------------------------------------------------------------------------

BOUNDS = ((-4.0, 2.0), (-1.0, 1.0))


def _scipy_points(fun, simplex, max_evaluations, xatol=0.03, fatol=1e-6):
    """The points scipy's Nelder-Mead evaluates, in order (the hindsight search's options)."""
    asked = []

    def recorded(p):
        asked.append(np.array(p))
        return fun(p)

    options = {"maxfev": max_evaluations, "xatol": xatol, "fatol": fatol, "initial_simplex": simplex}
    optimize.minimize(recorded, simplex[0], method="Nelder-Mead", bounds=BOUNDS, options=options)
    return asked


def _generator_points(fun, simplex, max_evaluations, lookahead, xatol=0.03, fatol=1e-6):
    """The points :func:`nelder_mead_points` asks for, in order, answering each with ``fun``."""
    search = nelder_mead_points(simplex, BOUNDS, max_evaluations, xatol, fatol, lookahead=lookahead)
    asked, item = [], next(search)
    while True:
        asked.append(item[0])
        try:
            item = search.send(fun(item[0]))
        except StopIteration:
            return asked


@pytest.mark.parametrize(
    "fun",
    [
        lambda p: (p[0] - 0.7) ** 2 + 3.0 * (p[1] + 0.2) ** 2 + 0.5 * p[0] * p[1],  # a tilted bowl inside the box
        lambda p: (p[0] - 3.0) ** 2 + (p[1] + 2.0) ** 2,  # minimum outside the box: the vertices are clipped
        lambda p: abs(p[0] + 1.0) + 0.1 * abs(p[1]) if p[0] < 1.0 else math.inf,  # kinks and infinite values
    ],
)
@pytest.mark.parametrize("lookahead", [False, True])
def test_nelder_mead_generator_asks_scipys_points(fun, lookahead):
    simplex = np.array([[-1.5, 0.0], [-0.75, 0.0], [-1.5, 0.25]])
    for budget, xatol in ((24, 0.03), (60, 1e-5), (2, 0.03)):
        expected = _scipy_points(fun, simplex, budget, xatol)
        got = _generator_points(fun, simplex, budget, lookahead, xatol)
        assert len(got) == len(expected) <= budget
        for a, b in zip(got, expected, strict=True):
            np.testing.assert_array_equal(a, b)  # the same points, bit for bit


def _plain_search(times, z, truth, model, nominal, tracker, settings):
    """The search as it was written first: one ``filter_trajectory`` per point, ``scipy.optimize.minimize``."""
    cache = {}

    def run(point):
        key = (round(float(point[0]), 12), round(float(point[1]), 12))
        if key not in cache:
            flt = filter_trajectory(times, z, model, FixedR(sigma_m=nominal * 10.0 ** key[1]),
                                    tuned_settings(tracker, 10.0 ** key[0]), nominal_sigma_m=nominal)  # fmt: skip
            rmse = tracking_metrics(times, truth, flt.x[:, :2])["rmse"]
            cache[key] = (rmse if math.isfinite(rmse) else math.inf, flt)
        return cache[key][0]

    base = (math.log10(tracker.accel_psd_m2ps3), 0.0)
    starts = [base] + [(lq, ls) for lq in settings.log10_q_grid for ls in settings.log10_scale_grid]
    best = np.array(min(starts, key=run))
    bounds = (settings.log10_q_bounds, settings.log10_scale_bounds)
    simplex = np.clip([best, best + [0.75, 0.0], best + [0.0, 0.25]], *np.transpose(bounds))
    optimize.minimize(run, best, method="Nelder-Mead", bounds=bounds,
                      options={"maxfev": settings.refine_evaluations, "xatol": settings.refine_xatol, "fatol": 1e-6,
                               "initial_simplex": simplex})  # fmt: skip
    (lq, ls), (_, flt) = min(cache.items(), key=lambda item: item[1][0])
    return 10.0**lq, 10.0**ls, len(cache), flt


def _series(model: str, seed: int):
    """A 12 s track (turning for the unicycle) with white noise and a gap of missing samples."""
    rng = np.random.default_rng(seed)
    times = DT_S * np.arange(120)
    if model == "cv":
        truth = np.array([0.5, 1.0]) + times[:, None] * np.array([0.6, -0.3]) + 0.02 * times[:, None] ** 2
    else:
        truth = np.stack([3.0 * np.cos(0.25 * times), 3.0 * np.sin(0.25 * times)], axis=1)
    z = truth + 0.08 * rng.standard_normal(truth.shape)
    z[30:34] = np.nan
    return times, z, truth


@pytest.mark.parametrize("model", ["cv", "unicycle"])
def test_fast_search_gives_the_plain_searchs_optimum(model):
    tracker = TrackerSettings(motion_model=model)
    settings = HindsightSettings(refine_evaluations=10)
    series = [_series(model, seed) for seed in (1, 2)]
    together = hindsight_filters(series, model, 0.08, tracker, settings)
    for (times, z, truth), batched in zip(series, together, strict=True):
        q, s, evaluations, flt = _plain_search(times, z, truth, model, 0.08, tracker, settings)
        alone = hindsight_filter(times, z, truth, model, 0.08, tracker, settings)
        for out in (alone, batched):
            assert (out.accel_psd_m2ps3, out.r_scale, out.evaluations) == (q, s, evaluations)
            for name in ("x", "P", "R", "innovation", "S", "updated"):
                np.testing.assert_array_equal(getattr(out.result, name), getattr(flt, name), err_msg=name)


@pytest.mark.parametrize("model", ["cv", "unicycle"])
def test_candidate_filters_are_the_single_filters(model):
    times, z, _ = _series(model, 3)
    z[:2] = np.nan  # the filters start at the first finite sample
    tracker = TrackerSettings(motion_model=model)
    sigma = np.array([0.01, 0.08, 0.5, 3.0])  # R variances on both sides of 1 m^2 (where R is projected)
    q = np.array([1e-4, 0.05, 2.0, 100.0])
    yaw = np.array([tuned_settings(tracker, q_c).yaw_accel_psd_rad2ps3 for q_c in q])
    positions, failed = filter_candidate_positions(times, z, sigma**2, q, yaw, tracker, model=model,
                                                   nominal_sigma_m=0.08)  # fmt: skip
    lockstep = filter_trajectories([(times, z)] * len(q), None, tracker, model=model, nominal_sigma_m=0.08,
                                   accel_psd_m2ps3=q, yaw_accel_psd_rad2ps3=yaw)  # fmt: skip
    assert not failed.any()
    for c in range(len(q)):
        single = filter_trajectory(times, z, model, FixedR(sigma_m=sigma[c]), tuned_settings(tracker, q[c]),
                                   nominal_sigma_m=0.08)  # fmt: skip
        np.testing.assert_array_equal(positions[c], single.x[:, :2])
        if c == 1:  # the lockstep with the fixed nominal R and its own q per series: the same filter as sigma 0.08
            np.testing.assert_array_equal(lockstep.track(c).x, single.x)
            np.testing.assert_array_equal(lockstep.track(c).P, single.P)


def test_scalar_cv_rmse_is_the_matrix_filters():
    times, z, truth = _series("cv", 4)
    times = times.copy()
    times[60:] += 0.35  # a longer gap and a repeated time stamp: dt = 0 is not predicted to
    times[80] = times[79]
    tracker = TrackerSettings(init_speed_sigma_mps=0.7)
    for sigma, q in ((0.02, 1e-3), (0.08, 0.5), (2.0, 50.0)):
        tuned = tuned_settings(tracker, q)
        single = filter_trajectory(times, z, "cv", FixedR(sigma_m=sigma), tuned, nominal_sigma_m=0.1)
        expected = tracking_metrics(times, truth, single.x[:, :2])["rmse"]
        assert cv_filter_rmse(times, z, truth, sigma**2, q, tracker, 0.1) == pytest.approx(expected, rel=1e-12)
