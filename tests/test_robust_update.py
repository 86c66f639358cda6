"""Robust measurement update (TrackerSettings.robust_update): Huber / Student-t R inflation, Joseph form kept."""

import numpy as np
import pytest

from benchmarks import tracking_harness as bt
from estimation.interfaces import EstimatorInput
from estimation.kalman import (
    _H_I,
    KalmanTrackFilter,
    TrackerSettings,
    _joseph_update,
    kalman_update,
    predict_filters,
    robust_r_factor,
    update_filters,
)
from estimation.noise import CLUTTER_PROBABILITY, heavy_tailed_noise
from estimation.tracker import EkfTracker, filter_trajectory

SIGMA_M = 0.1  # bulk measurement noise [m]


def one_prior(rng):
    """A random CV prior x (1, 4, 1), P (1, 4, 4) SPD."""
    a = rng.standard_normal((4, 4))
    return rng.standard_normal((1, 4, 1)), (a @ a.T / 4 + 0.05 * np.eye(4))[None]


def test_factor_is_one_in_the_bulk_and_grows_beyond():
    s_h, s_t = TrackerSettings(robust_update="huber"), TrackerSettings(robust_update="student-t")
    S = np.eye(2)[None].repeat(3, axis=0)  # noqa: N806
    assert s_h.robust_huber_threshold == 3.0  # about the 2-D innovation's 99 % point, sqrt(chi2_2(0.99)) = 3.03
    y = np.array([1.0, 3.0, 6.0])[:, None, None] * np.array([[1.0], [0.0]])  # d = 1, c, 2 c
    np.testing.assert_allclose(robust_r_factor(y, S, s_h), [1.0, 1.0, 2.0])
    np.testing.assert_allclose(robust_r_factor(y, S, s_t), (4.0 + np.array([1.0, 9.0, 36.0])) / 6.0)
    assert robust_r_factor(y, S, TrackerSettings()) is None


def test_off_is_the_gaussian_update_and_on_is_it_with_inflated_r():
    rng = np.random.default_rng(0)
    x, P = one_prior(rng)  # noqa: N806
    z, R = np.array([[[4.0], [-3.0]]]), 0.01 * np.eye(2)[None]  # noqa: N806 - an outlier
    H, I = _H_I["cv"]  # noqa: N806, E741
    gauss = _joseph_update(x, P, z, R, H, I)
    off = kalman_update(x, P, z, R, H, I, TrackerSettings())
    for a, b in zip(off[:6], gauss, strict=True):
        np.testing.assert_array_equal(a, b)
    s = TrackerSettings(robust_update="huber")
    *_, x_post, p_post, r_eff = kalman_update(x, P, z, R, H, I, s)
    # independent computation: the textbook (non-Joseph) update with R scaled by lambda = d / c
    y = z[0] - x[0, :2]
    d = float(np.sqrt((y.T @ np.linalg.solve(P[0, :2, :2] + R[0], y)).item()))
    r_scaled = d / s.robust_huber_threshold * R[0]
    k = P[0][:, :2] @ np.linalg.inv(P[0, :2, :2] + r_scaled)
    np.testing.assert_allclose(r_eff[0], r_scaled, rtol=1e-12)
    np.testing.assert_allclose(x_post[0], x[0] + k @ y, rtol=1e-10)
    np.testing.assert_allclose(p_post[0], (np.eye(4) - k @ H) @ P[0], rtol=1e-8, atol=1e-12)
    assert np.linalg.norm(x_post[0, :2] - x[0, :2]) < np.linalg.norm(gauss[4][0, :2] - x[0, :2])


def clutter_series(seed: int, kind: str = "clutter", n: int = 300):
    """Times, truth and measurements of a CV target under heavy-tailed noise of ``SIGMA_M``."""
    rng = np.random.default_rng(seed)
    t = 0.1 * np.arange(n)
    truth = rng.uniform(-3, 3, 2) + np.outer(t, rng.uniform(-1, 1, 2))
    noise = heavy_tailed_noise(kind, n, rng) if kind != "white" else rng.standard_normal((n, 2))
    return t, truth, truth + SIGMA_M * noise


def rmse(settings: TrackerSettings, kind: str) -> float:
    """RMSE of the CV filter (fixed nominal R) over 4 seeds of ``kind`` noise."""
    errs = []
    for seed in range(4):
        t, truth, z = clutter_series(seed, kind)
        res = filter_trajectory(t, z, "cv", settings=settings, nominal_sigma_m=SIGMA_M)
        errs.append(np.sum((res.x[:, :2] - truth) ** 2, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(errs))))


@pytest.mark.parametrize("method", ["huber", "student-t"])
def test_robust_update_beats_the_gaussian_one_on_clutter_and_costs_little_on_white_noise(method):
    robust, gauss = TrackerSettings(robust_update=method), TrackerSettings()
    assert rmse(robust, "clutter") < 0.88 * rmse(gauss, "clutter")  # measured: huber 0.82, student-t 0.71
    assert rmse(robust, "white") < 1.03 * rmse(gauss, "white")  # measured: 0.996, 0.982


def test_covariance_stays_symmetric_positive_definite_under_outliers():
    t, _, z = clutter_series(1)
    z[::7] += 50.0  # wild outliers
    res = filter_trajectory(t, z, "cv", settings=TrackerSettings(robust_update="student-t"), nominal_sigma_m=SIGMA_M)
    np.testing.assert_allclose(res.P, res.P.swapaxes(1, 2), atol=1e-15)
    assert (np.linalg.eigvalsh(res.P) > 0).all()
    assert np.isfinite(res.x).all()


def test_tracker_update_equals_the_offline_filter():
    s = TrackerSettings(robust_update="huber")
    t, _, z = clutter_series(2, "white", n=80)  # white: no detection falls outside the gate
    tracker, flt = EkfTracker(s), None
    for k in range(len(t)):
        tracker.step(EstimatorInput(t[k], z[k][None], np.zeros(2), SIGMA_M))
        if flt is None:
            flt = KalmanTrackFilter(z[k], t[k], SIGMA_M**2, s)
        else:
            predict_filters([flt], t[k])
            update_filters([flt], [z[k]], [SIGMA_M**2 * np.eye(2)])
    slot = tracker._order[0]
    np.testing.assert_allclose(tracker.x[slot, :4, 0], flt.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tracker.P[slot, :4, :4], flt.P, rtol=1e-9, atol=1e-15)


def test_heavy_tailed_noise_has_unit_bulk_and_the_stated_outliers():
    rng = np.random.default_rng(4)
    t_noise = heavy_tailed_noise("student-t", 200_000, rng)
    assert 0.85 < t_noise.var(axis=0).mean() < 1.15
    assert np.mean(np.abs(t_noise) > 4.0) > 10 * np.mean(np.abs(rng.standard_normal(200_000)) > 4.0)
    clutter = heavy_tailed_noise("clutter", 100_000, rng)
    far = np.hypot(*clutter.T) > 5.0  # beyond 5 sigma: only outliers (their disc radius is 10)
    assert 0.5 * CLUTTER_PROBABILITY < far.mean() < CLUTTER_PROBABILITY
    with pytest.raises(ValueError):
        heavy_tailed_noise("pink", 10, rng)


def test_benchmark_has_heavy_tail_cells_with_seeded_noise():
    s = bt.BenchmarkSettings.quick(eth_tracks=0)
    cells = [c for c in bt.make_cells(s, 0) if c.experiment == "heavy-tails"]
    expected = {(m, k) for m in ("linear", "turns") for k in ("student-t", "clutter")}
    assert {(c.motion, c.noise) for c in cells} == expected
    a, b = (bt.unit_noise(s, cells[0], 0, 50) for _ in range(2))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("fields", [{"robust_update": "cauchy"}, {"robust_update": "huber", "motion_model": "imm"},
                                    {"robust_huber_threshold": 0.0}, {"robust_student_dof": -1.0}])  # fmt: skip
def test_bad_robust_settings_raise(fields):
    with pytest.raises(ValueError):
        TrackerSettings(**fields)
