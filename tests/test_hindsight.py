"""The hindsight-tuned Kalman filter (estimation.hindsight): the limit row of the tracking benchmark.

Margins measured on the data below (seed 3, 20 s at 0.1 s): on a straight line with white noise sigma 0.2 m the
tuned filter's RMSE is about 40 % below the fixed-R KF's (q goes to its lower bound); on the CV filter's own model
with the nominal sigma 3x too high it is at least as good as the filter with the true q and R, and its q / R
(what one run's RMSE pins down) is within a factor 2 of the true one.
"""

import numpy as np
import pytest

from estimation import models
from estimation.bench_tracking import cv_white_acceleration_trajectory
from estimation.hindsight import HindsightSettings, hindsight_filter, tuned_settings
from estimation.metrics import tracking_metrics
from estimation.r_estimators import FixedR
from estimation.tracker import TrackerSettings, filter_trajectory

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
