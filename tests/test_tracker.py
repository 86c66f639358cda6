"""EKF tracker: agreement with an independent linear KF, PSD covariances, association, birth/death, prediction."""

import numpy as np
import pytest
from conftest import turning_target_track_counts
from hypothesis import given, settings
from hypothesis import strategies as st

from estimation.interfaces import EstimatorInput, ObstacleTruth
from estimation.models import cv_process_noise, cv_transition
from estimation.r_estimators import CLASSICAL_R_ESTIMATORS, make_r_estimator
from estimation.tracker import EkfTracker, TrackerSettings, filter_trajectory, make_tracker

DT_S = 0.1


def tick(t, detections, truth=None, nominal=0.05):
    return EstimatorInput(
        t_s=t,
        detections_m=np.asarray(detections, dtype=float).reshape(-1, 2),
        robot_xy_m=np.zeros(2),
        nominal_sigma_m=nominal,
        truth=truth,
        true_sigma_m=nominal,
    )


def truth_at(ids, positions, velocities):
    positions = np.asarray(positions, dtype=float)
    return ObstacleTruth(np.asarray(ids), positions, np.asarray(velocities, dtype=float), np.full(len(ids), 0.3))


def plain_numpy_kf(times, z, sigma, q, v0):
    """Textbook linear KF, written out independently of filterpy and of the tracker."""
    h = np.hstack([np.eye(2), np.zeros((2, 2))])
    r = sigma**2 * np.eye(2)
    first = int(np.flatnonzero(np.all(np.isfinite(z), axis=1))[0])
    x = np.array([z[first, 0], z[first, 1], 0.0, 0.0])
    p = np.diag([sigma**2, sigma**2, v0**2, v0**2])
    xs = np.full((len(times), 4), np.nan)
    ps = np.full((len(times), 4, 4), np.nan)
    xs[first], ps[first] = x, p
    for k in range(first + 1, len(times)):
        dt = times[k] - times[k - 1]
        f = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
        qk = q * np.array(
            [[dt**3 / 3, 0, dt**2 / 2, 0], [0, dt**3 / 3, 0, dt**2 / 2], [dt**2 / 2, 0, dt, 0], [0, dt**2 / 2, 0, dt]]
        )
        x = f @ x
        p = f @ p @ f.T + qk
        if np.all(np.isfinite(z[k])):
            s = h @ p @ h.T + r
            k_gain = p @ h.T @ np.linalg.inv(s)
            x = x + k_gain @ (z[k] - h @ x)
            p = (np.eye(4) - k_gain @ h) @ p
        xs[k], ps[k] = x, p
    return xs, ps


def test_cv_ekf_equals_an_independent_linear_kf():
    rng = np.random.default_rng(0)
    times = np.cumsum(rng.uniform(0.05, 0.2, size=120))
    truth = np.column_stack([0.8 * times, 2.0 - 0.4 * times])
    z = truth + 0.1 * rng.standard_normal(truth.shape)
    z[[0, 1, 30, 31, 32, 77]] = np.nan  # late start and gaps
    settings_ = TrackerSettings(accel_psd_m2ps3=0.3, init_speed_sigma_mps=1.2)
    res = filter_trajectory(times, z, "cv", make_r_estimator("fixed"), settings_, nominal_sigma_m=0.1)
    xs, ps = plain_numpy_kf(times, z, 0.1, 0.3, 1.2)
    np.testing.assert_allclose(res.x, xs, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(res.P, ps, rtol=1e-8, atol=1e-12)
    assert not res.updated[[0, 1, 2, 30, 31, 32, 77]].any() and res.updated[3:30].all()
    np.testing.assert_allclose(res.R[res.updated], np.broadcast_to(0.01 * np.eye(2), (res.updated.sum(), 2, 2)))


def assert_symmetric_psd(p):
    assert np.all(np.isfinite(p))
    np.testing.assert_allclose(p, p.T, atol=1e-12)
    assert np.linalg.eigvalsh(p).min() >= -1e-10 * max(1.0, np.abs(p).max())


measurement_rows = st.one_of(
    st.tuples(st.floats(-20, 20), st.floats(-20, 20)),
    st.sampled_from([(np.nan, 0.0), (np.inf, 1.0), (np.nan, np.nan), (-np.inf, np.nan)]),
)


@settings(max_examples=25, deadline=None, database=None)
@given(
    detections=st.lists(st.lists(measurement_rows, min_size=0, max_size=4), min_size=1, max_size=25),
    dts=st.lists(st.floats(0.0, 0.7), min_size=25, max_size=25),
    r_name=st.sampled_from(CLASSICAL_R_ESTIMATORS),
    model=st.sampled_from(["cv", "unicycle"]),
)
def test_covariances_stay_symmetric_psd_under_random_nan_and_missing_measurements(detections, dts, r_name, model):
    tracker = make_tracker(r_name, motion_model=model, confirm_hits=1, confirm_window=1, delete_after_s=2.0)
    t = 0.0
    for rows, dt in zip(detections, dts, strict=False):
        t += dt
        for est in tracker.step(tick(t, rows if rows else np.empty((0, 2)))):
            assert_symmetric_psd(est.covariance)
            assert_symmetric_psd(est.measurement_cov)
            assert np.all(np.isfinite(est.position_m)) and np.all(np.isfinite(est.velocity_mps))
        for tr in tracker.tracks:
            assert_symmetric_psd(tr.P)
    # the single-target filter over the first coordinate of each tick
    z = np.array([rows[0] if rows else (np.nan, np.nan) for rows in detections], dtype=float)
    times = np.cumsum(dts[: len(z)])
    res = filter_trajectory(times, z, model, make_r_estimator(r_name), nominal_sigma_m=0.2)
    for p in res.P[np.all(np.isfinite(res.x), axis=1)]:
        assert_symmetric_psd(p)


def test_nan_detections_never_start_or_corrupt_tracks():
    tracker = make_tracker("fixed", confirm_hits=1, confirm_window=1)
    assert tracker.step(tick(0.0, [[np.nan, 1.0], [np.inf, 0.0]])) == []
    (est,) = tracker.step(tick(0.1, [[1.0, 1.0], [np.nan, np.nan]]))
    (after,) = tracker.step(tick(0.2, [[np.nan, 1.0]]))
    assert np.all(np.isfinite(after.covariance)) and np.all(np.isfinite(after.position_m))
    assert after.covariance[0, 0] > est.covariance[0, 0]  # coasted, not updated


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_crossing_targets_keep_their_ids(seed):
    """Two obstacles on crossing (X) paths, 0.57 m apart at the closest approach (radius 0.3 m each)."""
    rng = np.random.default_rng(seed)
    v_a = np.array([1.0, 1.0]) / np.sqrt(2)
    v_b = np.array([1.0, -1.0]) / np.sqrt(2)
    start_a, start_b = np.array([-4.0, -4.0]), np.array([-4.0, 4.0]) - 0.8 * v_b  # B lags 0.8 m along its path
    tracker = make_tracker("fixed", accel_psd_m2ps3=0.1)
    seen: dict[int, set] = {}
    gaps = []
    for k in range(120):  # the paths cross at (0, 0) around t = 5.7-6.5 s
        t = k * DT_S
        pos = np.array([start_a + v_a * t, start_b + v_b * t])
        gaps.append(np.linalg.norm(pos[0] - pos[1]))
        det = pos + 0.05 * rng.standard_normal(pos.shape)
        if k % 2:
            det = det[::-1]  # detection order carries no identity
        for est in tracker.step(tick(t, det, truth_at([10, 20], pos, [v_a, v_b]))):
            seen.setdefault(est.track_id, set()).add(est.truth_id)
    assert 0.5 < min(gaps) < 0.6
    assert len(seen) == 2, seen
    assert sorted(next(iter(s)) for s in seen.values()) == [10, 20]
    assert all(len(s) == 1 for s in seen.values()), seen


def test_track_is_born_after_confirm_hits_and_deleted_after_timeout():
    s = TrackerSettings(confirm_hits=3, confirm_window=5, delete_after_s=0.5)
    tracker = EkfTracker(s)
    pos = np.array([2.0, 1.0])
    assert tracker.step(tick(0.0, [pos])) == []
    assert tracker.step(tick(0.1, [pos])) == []
    (est,) = tracker.step(tick(0.2, [pos]))  # third hit: confirmed
    assert est.track_id == 0
    alive = [len(tracker.step(tick(0.2 + DT_S * k, []))) for k in range(1, 9)]
    assert alive == [1, 1, 1, 1, 1, 0, 0, 0]  # 0.5 s after the last update, gone
    # a lone detection never confirms and its tentative track is dropped after the window
    tracker.step(tick(2.0, [[9.0, 9.0]]))
    for k in range(1, 6):
        assert tracker.step(tick(2.0 + DT_S * k, [])) == []
    assert tracker.tracks == []


@pytest.mark.parametrize("model", ["cv", "unicycle"])
def test_predict_paths_covariances_grow_with_the_horizon(model):
    rng = np.random.default_rng(5)
    tracker = make_tracker("fixed", motion_model=model)
    for k in range(30):
        t = k * DT_S
        pos = np.array([np.cos(0.3 * t), np.sin(0.3 * t)]) * 3.0
        tracks = tracker.step(tick(t, pos + 0.05 * rng.standard_normal(2)))
    (est,) = tracks
    (path,) = tracker.predict_paths(tracks, 20, 0.1, t)
    np.testing.assert_allclose(path.times_s, t + 0.1 * np.arange(1, 21))
    assert path.means_m.shape == (20, 2) and path.covariances.shape == (20, 2, 2)
    traces = np.trace(path.covariances, axis1=1, axis2=2)
    assert np.all(np.diff(traces) > 0)
    assert traces[0] > np.trace(est.covariance[:2, :2])
    for c in path.covariances:
        assert_symmetric_psd(c)
    assert np.linalg.norm(path.means_m[0] - est.position_m) < 0.2


def test_predict_paths_cv_mean_and_covariance_match_the_model():
    tracker = make_tracker("fixed", accel_psd_m2ps3=0.4)
    for k in range(5):
        tracks = tracker.step(tick(k * DT_S, [[0.5 * k * DT_S, 0.0]]))
    (est,) = tracks
    (path,) = tracker.predict_paths(tracks, 3, 0.2, 4 * DT_S)
    x = np.concatenate([est.position_m, est.velocity_mps])
    p = est.covariance
    for k in range(3):
        x = cv_transition(0.2) @ x
        p = cv_transition(0.2) @ p @ cv_transition(0.2).T + cv_process_noise(0.2, 0.4)
        np.testing.assert_allclose(path.means_m[k], x[:2], atol=1e-12)
        np.testing.assert_allclose(path.covariances[k], p[:2, :2], atol=1e-12)


def test_unicycle_beats_cv_on_a_circular_target():
    rng = np.random.default_rng(0)
    t = np.arange(300) * DT_S
    truth = 3.0 * np.column_stack([np.cos(0.5 * t), np.sin(0.5 * t)])
    z = truth + 0.1 * rng.standard_normal(truth.shape)
    rmse = {}
    for model in ("cv", "unicycle"):
        s = TrackerSettings(accel_psd_m2ps3=0.5, yaw_accel_psd_rad2ps3=0.01)
        res = filter_trajectory(t, z, model, make_r_estimator("fixed"), s, nominal_sigma_m=0.1)
        rmse[model] = np.sqrt(np.mean(np.sum((res.x[50:, :2] - truth[50:]) ** 2, axis=1)))
    assert rmse["unicycle"] < rmse["cv"] < 0.1


def test_measurement_cov_is_the_r_of_the_last_update():
    tracker = make_tracker("oracle", confirm_hits=1, confirm_window=1)
    tracker.step(tick(0.0, [[0.0, 0.0]], nominal=0.3))
    (est,) = tracker.step(tick(0.1, [[0.0, 0.0]], nominal=0.2))
    np.testing.assert_allclose(est.measurement_cov, 0.04 * np.eye(2))


def test_make_tracker_rejects_unknown_names_and_settings():
    with pytest.raises(ValueError, match="unknown R estimator"):
        make_tracker("magic")
    with pytest.raises(ValueError, match="unknown tracker settings"):
        make_tracker("fixed", gate=0.9)
    with pytest.raises(ValueError, match="motion model"):
        make_tracker("fixed", motion_model="bicycle")
    assert make_tracker("vb").name == "ekf-vb"


def _turning_target_tracks(handover_probability):
    """A target at 1 m/s that turns 90 degrees at once: its track's gate misses, a second track starts on it."""
    tracker = EkfTracker(TrackerSettings(handover_probability=handover_probability, gate_probability=0.99))
    return turning_target_track_counts(tracker, DT_S)


def test_a_second_track_on_one_target_is_handed_over_or_dropped():
    counts, ids = _turning_target_tracks(0.0)
    assert max(counts) == 2  # without hand-over: the stale track coasts beside the new one
    counts, ids = _turning_target_tracks(0.9999)
    assert max(counts) == 1 and ids == {0}  # one track throughout, and it keeps its id
