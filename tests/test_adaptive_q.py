"""Adaptive process noise (TrackerSettings.adaptive_q): the CV acceleration PSD of each track, matched or whitened."""

import numpy as np
import pytest

from benchmarks.tracking_harness import cv_white_acceleration_trajectory
from estimation.interfaces import EstimatorInput
from estimation.kalman import (
    KalmanTrackFilter,
    TrackerSettings,
    _cv_paths,
    matched_accel_psd,
    predict_filter_paths,
    predict_filters,
    update_filters,
)
from estimation.r_estimators import make_r_estimator
from estimation.tracker import EkfTracker, filter_trajectory
from estimation.trajectory_filter import filter_trajectories

Q0 = 0.5  # nominal acceleration PSD of the filters [m^2/s^3]
SIGMA_M = 0.1  # measurement noise [m]


METHODS = ("matching", "whiteness")


def adapted_q(q_true, dt_s, seed, method="matching", true_sigma_m=SIGMA_M, duration_s=60.0, **settings):
    """The q (T,) and squared position errors (T,) of an adaptive CV filter (R = SIGMA_M^2 I) after each update.

    The truth is the CV model with PSD ``q_true``, measured with noise of ``true_sigma_m``.
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt_s))
    truth = cv_white_acceleration_trajectory(n, dt_s, q_true, 0.6, rng)
    z = truth + true_sigma_m * rng.standard_normal(truth.shape)
    s = TrackerSettings(accel_psd_m2ps3=Q0, adaptive_q=method, **settings)
    flt = KalmanTrackFilter(z[0], 0.0, SIGMA_M**2, s)
    q, err2 = [], []
    for k in range(1, n):
        predict_filters([flt], k * dt_s)
        update_filters([flt], [z[k]], [SIGMA_M**2 * np.eye(2)])
        q.append(flt.q_psd)
        err2.append(np.sum((flt.x[:2] - truth[k]) ** 2))
    return np.array(q), np.array(err2)


def settled(q_true, dt_s, method="matching", seeds=range(3), **kw) -> tuple[float, float]:
    """Geometric mean of the adapted q and the RMSE over the last two thirds of runs on several seeds."""
    runs = [adapted_q(q_true, dt_s, s, method, **kw) for s in seeds]
    logs = np.concatenate([np.log(q[len(q) // 3 :]) for q, _ in runs])
    err2 = np.concatenate([e[len(e) // 3 :] for _, e in runs])
    return float(np.exp(np.mean(logs))), float(np.sqrt(np.mean(err2)))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("q_true", [0.5, 4.0])
def test_adapted_q_settles_near_the_true_psd(q_true, method):
    assert 0.6 * q_true < settled(q_true, 0.1, method)[0] < 1.4 * q_true  # measured 0.79-1.05 x


@pytest.mark.parametrize("method", METHODS)
def test_adapted_q_falls_on_a_straighter_target_and_stays_inside_its_bounds(method):
    q = np.concatenate([adapted_q(0.02, 0.1, s, method)[0] for s in range(2)])
    bounds = TrackerSettings()
    assert q.min() >= bounds.adaptive_q_min_factor * Q0 - 1e-12 and q.max() <= bounds.adaptive_q_max_factor * Q0 + 1e-12
    assert np.median(q[len(q) // 2 :]) < 0.5 * Q0


@pytest.mark.parametrize("method", METHODS)
def test_adaptation_does_not_depend_on_the_sample_period(method):
    fast, slow = settled(4.0, 0.1, method)[0], settled(4.0, 0.4, method)[0]
    assert 0.7 < slow / fast < 1.4  # measured 0.88-0.97


def test_whiteness_finds_the_gain_when_r_is_wrong_where_matching_blames_the_motion():
    # true sigma 3x the R the filter is given: matching raises q (it reads the excess as motion) and loses to the
    # fixed filter; whiteness lowers q (the gain of the least error depends on q / R) and beats it
    q_off, rmse_off = settled(Q0, 0.1, "whiteness", true_sigma_m=0.3, adaptive_q_min_factor=1.0,
                              adaptive_q_max_factor=1.0)  # fmt: skip
    q_match, rmse_match = settled(Q0, 0.1, "matching", true_sigma_m=0.3)
    q_white, rmse_white = settled(Q0, 0.1, "whiteness", true_sigma_m=0.3)
    assert q_off == pytest.approx(Q0)
    assert q_match > 4.0 * Q0 and rmse_match > rmse_off
    assert q_white < 0.6 * Q0 and rmse_white < 0.97 * rmse_off  # measured 0.32 q0, 0.91 x


def test_matching_is_unbiased_when_the_corrections_are_as_expected():
    # one update whose velocity correction has exactly its expected size leaves q unchanged
    s = TrackerSettings(adaptive_q="matching")
    K = np.zeros((1, 4, 2))  # noqa: N806
    K[0, 2:] = np.diag([0.3, 0.3])
    S = np.eye(2)[None] * 0.02  # noqa: N806
    y = np.array([[[np.sqrt(0.02)], [np.sqrt(0.02)]]])  # |K_v y|^2 = 0.09 * 0.04 = tr(K_v S K_v^T)
    assert matched_accel_psd(np.array([0.7]), Q0, K, S, y, np.array([0.1]), s) == pytest.approx([0.7])
    big = matched_accel_psd(np.array([0.7]), Q0, K, S, 3.0 * y, np.array([0.1]), s)
    assert big[0] > 0.7


def test_unit_bounds_give_the_fixed_filter():
    # min = max = 1: the adaptive path (per-filter Q = q Q(dt, 1)) gives the fixed filter's numbers
    rng = np.random.default_rng(3)
    t = 0.1 * np.arange(80)
    z = np.outer(t, [0.8, -0.3]) + SIGMA_M * rng.standard_normal((80, 2))
    fixed = filter_trajectory(t, z, "cv", settings=TrackerSettings())
    pinned = TrackerSettings(adaptive_q="matching", adaptive_q_min_factor=1.0, adaptive_q_max_factor=1.0)
    same = filter_trajectory(t, z, "cv", settings=pinned)
    np.testing.assert_allclose(same.x, fixed.x, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(same.P, fixed.P, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("model", ["cv", "unicycle"])
@pytest.mark.parametrize("name", ["fixed", "sage-husa", "vb"])
def test_batched_filtering_equals_the_per_track_filter(name, model, method):
    rng = np.random.default_rng(5)
    series = []
    for length, period_s in [(90, 0.1), (50, 0.4), (70, 0.1)]:
        t = period_s * np.arange(length)
        truth = np.column_stack([2.0 * np.sin(0.4 * t), np.cos(0.3 * t) + 0.5 * t])
        z = truth + SIGMA_M * rng.standard_normal(truth.shape)
        z[[7, 8, 30]] = np.nan
        series.append((t, z))
    s = TrackerSettings(motion_model=model, adaptive_q=method, robust_update="huber")
    batched = filter_trajectories(series, make_r_estimator(name), s, nominal_sigma_m=SIGMA_M)
    for n, (t, z) in enumerate(series):
        single = filter_trajectory(t, z, None, make_r_estimator(name), s, nominal_sigma_m=SIGMA_M)
        for field in ("x", "P", "S"):
            a, b = getattr(batched.track(n), field), getattr(single, field)
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-15, err_msg=field)


def tracker_run(settings: TrackerSettings, n_ticks: int = 60):
    """A tracker and an offline filter fed the same single target's detections every 0.1 s."""
    rng = np.random.default_rng(11)
    tracker = EkfTracker(settings)
    flt = None
    for k in range(n_ticks):
        t = 0.1 * k
        z = np.array([np.sin(0.5 * t) * 3.0, 0.9 * t]) + SIGMA_M * rng.standard_normal(2)
        tracks = tracker.step(EstimatorInput(t, z[None], np.zeros(2), SIGMA_M))
        if flt is None:
            flt = KalmanTrackFilter(z, t, SIGMA_M**2, settings)
        else:
            predict_filters([flt], t)
            update_filters([flt], [z], [SIGMA_M**2 * np.eye(2)])
    return tracker, tracks, flt, t


@pytest.mark.parametrize("method", METHODS)
def test_tracker_adapts_each_track_as_the_offline_filter(method):
    s = TrackerSettings(adaptive_q=method)
    tracker, tracks, flt, t = tracker_run(s)
    slot = tracker._order[0]
    assert len(tracks) == 1
    assert tracker._q_psd[slot] == pytest.approx(flt.q_psd, rel=1e-9)
    assert tracker._q_psd[slot] != pytest.approx(Q0)
    np.testing.assert_allclose(tracker.x[slot, :4, 0], flt.x, rtol=1e-9, atol=1e-12)


def test_predicted_paths_use_the_tracks_own_q():
    s = TrackerSettings(adaptive_q="matching")
    tracker, tracks, flt, t = tracker_run(s)
    path = tracker.predict_paths(tracks, 10, 0.1, t)[0]
    slot = tracker._order[0]
    x, p = tracker.x[slot, :4, 0][None], tracker.P[slot, :4, :4][None]
    means, covs = _cv_paths(x, p, np.array([0.1]), 10, 0.1, s, tracker._q_psd[[slot]])
    np.testing.assert_allclose(path.covariances, covs[0], rtol=1e-12)
    _, _, offline = predict_filter_paths([flt], 10, 0.1, t)
    np.testing.assert_allclose(path.covariances, offline[0], rtol=1e-9)
    fixed_q = _cv_paths(x, p, np.array([0.1]), 10, 0.1, TrackerSettings())[1][0]
    assert not np.allclose(path.covariances[-1], fixed_q[-1], rtol=1e-3)


@pytest.mark.parametrize(
    "fields",
    [{"adaptive_q": "nis"}, {"adaptive_q": "matching", "motion_model": "imm"}, {"adaptive_q_time_constant_s": 0.0},
     {"adaptive_q_min_factor": 2.0}, {"adaptive_q_max_factor": 0.5}],
)  # fmt: skip
def test_bad_adaptive_settings_raise(fields):
    with pytest.raises(ValueError):
        TrackerSettings(**fields)


def test_sdae_aq_is_the_sdae_tracker_with_whiteness_adaptation():
    import estimation.sdae_r  # noqa: F401 - registers the network R estimators
    from estimation.registry import estimator_names, make_estimator

    assert "sdae-aq" in estimator_names()
    tracker = make_estimator("sdae-aq")
    assert tracker.settings.adaptive_q == "whiteness" and tracker.name == "ekf-sdae-aq"
    assert make_estimator("sdae-aq", adaptive_q="off").settings.adaptive_q == "off"  # the caller's setting wins


def test_the_selection_script_names_its_grid_points_and_the_default_is_one_of_them(capsys):
    """benchmarks/select_adaptive_q.py: a grid point is the whiteness law at that gain and floor; the default
    sdae-aq is its k2-m0.05 point; report seeds and unknown groups are refused with one line and exit 2."""
    from dataclasses import replace

    from benchmarks import select_adaptive_q as sel
    from estimation.registry import VARIANT_SETTINGS

    (row,) = sel.grid_rows([2.0], [0.05])
    assert row.key == "k2-m0.05" and row.r_name == "sdae"
    grid_point = replace(TrackerSettings(), **dict(row.tracker_overrides))
    assert grid_point == replace(TrackerSettings(), **VARIANT_SETTINGS["sdae-aq"])
    for argv in (["--groups", "bogus"], ["--seeds", "0:3"], ["--gains", "x"]):
        assert sel.main(argv) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
