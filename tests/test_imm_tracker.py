"""The IMM inside the multi-target tracker: EkfTracker(motion_model="imm") against estimation.imm, by name, stacked."""

from pathlib import Path

import numpy as np
import pytest
from conftest import turning_target_track_counts

from estimation import imm
from estimation.interfaces import EstimatorInput
from estimation.kalman import TrackerSettings, imm_combine, imm_mix, imm_mixing_probabilities
from estimation.r_estimators import make_r_estimator
from estimation.registry import estimator_names, make_estimator
from estimation.tracker import EkfTracker, make_tracker

DT_S = 0.1
SIGMA_M = 0.05
WIDE_GATE = 1.0 - 1e-12  # the filter comparisons must not depend on a detection falling outside the gate
#: IMM process noise about as large as the CV tracker's (measured for the planner, see the README)
PLANNING_IMM = {"cv_accel_psd_m2ps3": 0.5, "ct_accel_psd_m2ps3": 1.0, "stationary_pos_psd_m2ps": 0.05}


def _circle(n: int, centre=(0.0, 0.0), radius_m=3.0, rate_radps=0.6, seed=3) -> tuple[np.ndarray, np.ndarray]:
    """Times (n,) and noisy detections (n, 2) of a target on a circle, two detections missing."""
    rng = np.random.default_rng(seed)
    t = DT_S * np.arange(n)
    truth = np.column_stack([np.cos(rate_radps * t), np.sin(rate_radps * t)]) * radius_m + np.asarray(centre)
    z = truth + SIGMA_M * rng.standard_normal((n, 2))
    z[30:32] = np.nan
    return t, z


def _tick(t_s: float, detections: np.ndarray) -> EstimatorInput:
    """An estimator input at ``t_s`` with the finite rows of ``detections``."""
    det = detections[np.all(np.isfinite(detections), axis=1)]
    return EstimatorInput(t_s, det, np.zeros(2), SIGMA_M, None, SIGMA_M)


@pytest.mark.parametrize("r_name", ["fixed", "sage-husa"])
def test_one_target_through_the_tracker_is_the_single_target_imm(r_name):
    t, z = _circle(70)
    ref = imm.filter_trajectory_imm(
        t, z, make_r_estimator(r_name), nominal_sigma_m=SIGMA_M, true_sigma_m=SIGMA_M, snapshot_steps=range(70)
    )
    tracker = make_tracker(r_name, motion_model="imm", gate_probability=WIDE_GATE)
    tracker.reset()
    n_paths = 0
    for k in range(len(t)):
        estimates = tracker.step(_tick(t[k], z[k : k + 1]))
        (track,) = tracker.tracks
        assert track.model == "imm"
        np.testing.assert_allclose(track.x[:4], ref.x[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(track.P[:4, :4], ref.P[k], rtol=0, atol=1e-9)
        if ref.updated[k]:  # the same R from the same estimator
            np.testing.assert_allclose(track.last_r, ref.R[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(tracker._mu[tracker._order[0]], ref.mode_probabilities[k], rtol=0, atol=1e-9)
        if estimates:  # the combined [x, y, vx, vy] and its 4x4 covariance are the outputs
            np.testing.assert_allclose(estimates[0].position_m, ref.x[k, :2], rtol=0, atol=1e-9)
            np.testing.assert_allclose(estimates[0].covariance, ref.P[k], rtol=0, atol=1e-9)
            (path,) = tracker.predict_paths(estimates, 20, DT_S, t[k])
            means, covs = imm.predict_path(ref.snapshots[k], DT_S * np.arange(1, 21))
            np.testing.assert_allclose(path.means_m, means, rtol=0, atol=1e-9)
            np.testing.assert_allclose(path.covariances, covs, rtol=0, atol=1e-9)
            n_paths += 1
    assert n_paths >= 60
    assert ref.mode_probabilities[-1, imm.MODES.index("ct")] > 0.5  # the comparison did exercise the turn model


def test_tracks_are_stacked_rows_each_the_single_target_imm():
    # three targets far apart, detections shuffled: every track is its own IMM, whatever its row
    centres = [(0.0, 0.0), (20.0, 0.0), (0.0, 20.0)]
    runs = [_circle(50, c, radius_m=2.0 + i, rate_radps=0.3 * (i + 1), seed=i) for i, c in enumerate(centres)]
    t = runs[0][0]
    rng = np.random.default_rng(0)
    tracker = make_tracker("fixed", motion_model="imm", gate_probability=WIDE_GATE)
    tracker.reset(capacity=1)  # the slot arrays must grow
    for k in range(len(t)):
        tracker.step(_tick(t[k], np.array([z[k] for _, z in runs])[rng.permutation(3)]))
    assert sorted(tr.track_id for tr in tracker.tracks) == [0, 1, 2]
    for _, z in runs:
        ref = imm.filter_trajectory_imm(t, z, make_r_estimator("fixed"), nominal_sigma_m=SIGMA_M)
        track = min(tracker.tracks, key=lambda tr: np.hypot(*(tr.x[:2] - ref.x[-1, :2])))  # this target's track
        np.testing.assert_allclose(track.x[:4], ref.x[-1], rtol=0, atol=1e-9)
        np.testing.assert_allclose(track.P[:4, :4], ref.P[-1], rtol=0, atol=1e-9)


def test_the_stacked_mixing_is_filterpys_on_random_modes():
    rng = np.random.default_rng(1)
    m_matrix = imm.transition_matrix(0.3, imm.ImmSettings(switch_rate_per_s=0.7))
    filters = []
    for mode in imm.MODES:
        flt = imm.ModeFilter(mode, imm.ImmSettings())
        a = rng.standard_normal((5, 5))
        flt.x, flt.P = rng.standard_normal((5, 1)), a @ a.T + np.eye(5)
        filters.append(flt)
    est = imm.IMMEstimator(filters, np.array([0.5, 0.3, 0.2]), m_matrix)
    xm, pm = np.array([f.x.ravel() for f in filters])[None], np.array([f.P for f in filters])[None]
    cbar, omega = imm_mixing_probabilities(est.mu[None], m_matrix[None])
    np.testing.assert_allclose(cbar[0], est.cbar, atol=1e-14)
    np.testing.assert_allclose(omega[0], est.omega, atol=1e-14)
    x, p = imm_combine(est.mu[None], xm, pm)
    np.testing.assert_allclose(x[0], est.x.ravel(), atol=1e-12)
    np.testing.assert_allclose(p[0], est.P, atol=1e-12)
    x0, p0 = imm_mix(omega, xm, pm)
    for f in filters:
        f.dt_s = 0.0  # predict() by zero time: stationary forgets velocity, so read the mixed inputs off cv and ct
    est.predict()
    np.testing.assert_allclose(x0[0, 0], filters[0].x.ravel(), atol=1e-12)  # cv over dt 0 keeps the mixed state
    np.testing.assert_allclose(p0[0, 0], filters[0].P, atol=1e-12)


def test_a_stopped_target_goes_stationary_and_its_prediction_stays_put():
    rng = np.random.default_rng(5)
    tracker = make_estimator("fixed", motion_model="imm")
    tracker.reset()
    for k in range(80):
        estimates = tracker.step(_tick(DT_S * k, np.array([[2.0, 1.0]]) + SIGMA_M * rng.standard_normal((1, 2))))
    (path,) = tracker.predict_paths(estimates, 20, DT_S, DT_S * 79)
    assert tracker._mu[tracker._order[0], imm.MODES.index("stationary")] > 0.5
    assert np.all(np.hypot(*(path.means_m - [2.0, 1.0]).T) < 0.1)
    assert np.all(np.linalg.eigvalsh(path.covariances) > 0.0)


def test_on_a_circle_the_imm_predicts_two_seconds_ahead_better_than_cv():
    # lead error over many ticks of a steady turn (radius 2 m at 0.5 rad/s, 1 m/s): the turn mode pays off
    errors = {}
    for model in ("cv", "imm"):
        tracker = make_tracker("fixed", motion_model=model)
        tracker.reset()
        rng = np.random.default_rng(2)
        t = DT_S * np.arange(140)
        truth = 2.0 * np.column_stack([np.cos(0.5 * t), np.sin(0.5 * t)])
        err = []
        for k in range(len(t) - 20):
            estimates = tracker.step(_tick(t[k], truth[k : k + 1] + SIGMA_M * rng.standard_normal((1, 2))))
            if k >= 40 and estimates:
                (path,) = tracker.predict_paths(estimates, 20, DT_S, t[k])
                err.append(np.hypot(*(path.means_m[-1] - truth[k + 20])))
        errors[model] = float(np.mean(err))
    assert errors["imm"] < 0.7 * errors["cv"], errors


def test_imm_settings_come_as_a_table_and_bad_models_are_refused():
    table = {"switch_rate_per_s": 0.3, "initial_mode_probabilities": [0.5, 0.3, 0.2]}  # as TOML gives it
    settings = TrackerSettings(motion_model="imm", imm_settings=table)
    assert settings.imm_settings == imm.ImmSettings(switch_rate_per_s=0.3, initial_mode_probabilities=(0.5, 0.3, 0.2))
    assert EkfTracker(settings).imm_settings.switch_rate_per_s == 0.3
    with pytest.raises(ValueError, match="imm"):
        TrackerSettings(motion_model="imm2")
    with pytest.raises(TypeError):
        TrackerSettings(motion_model="imm", imm_settings={"no_such_field": 1.0})


def test_sdae_imm_by_name_and_by_the_estimator_table():
    assert "sdae-imm" in estimator_names()
    by_name = make_estimator("sdae-imm")
    by_table = make_estimator("sdae", motion_model="imm")
    assert by_name.settings.motion_model == by_table.settings.motion_model == "imm"
    assert (by_name.name, by_table.name) == ("ekf-sdae-imm", "ekf-sdae")  # the name says which estimator ran
    assert make_estimator("sdae-imm", motion_model="cv").settings.motion_model == "cv"  # the table still wins


def test_a_scenario_may_choose_the_imm_either_way():
    from sim.scenario import read_scenario_data, scenario_from_dict

    data = read_scenario_data(Path(__file__).parents[1] / "scenarios" / "random_mixed.toml")
    for table in (
        {"name": "sdae-imm"},
        {"name": "sdae", "motion_model": "imm", "imm_settings": {"switch_rate_per_s": 0.2}},
    ):
        scenario = scenario_from_dict({**data, "estimator": table})
        tracker = make_estimator(scenario.estimator.name, **scenario.estimator.settings)
        assert tracker.settings.motion_model == "imm"


@pytest.mark.parametrize("name", ["sdae-imm"])
def test_the_imm_tracker_keeps_the_estimator_contract(name):
    tracker = make_estimator(name)
    tracker.reset()
    rng = np.random.default_rng(4)
    bad = np.array([[np.nan, 1.0], [np.inf, 0.0]])
    for k in range(30):
        det = np.array([[0.5 * DT_S * k, 0.0], [5.0, 0.3 * DT_S * k]]) + SIGMA_M * rng.standard_normal((2, 2))
        estimates = tracker.step(_tick(DT_S * k, np.vstack([det, bad]) if k % 7 == 0 else det))
    assert sorted(e.track_id for e in estimates) == [0, 1]
    for est in estimates:
        assert np.all(np.isfinite(est.position_m)) and np.all(np.isfinite(est.velocity_mps))
        assert est.covariance.shape == (4, 4) and np.all(np.linalg.eigvalsh(est.covariance) > 0.0)
    paths = tracker.predict_paths(estimates, 10, DT_S, DT_S * 29)
    assert [p.track_id for p in paths] == [e.track_id for e in estimates]
    for path in paths:
        assert path.means_m.shape == (10, 2) and path.covariances.shape == (10, 2, 2)
        np.testing.assert_allclose(path.times_s, DT_S * 29 + DT_S * np.arange(1, 11))
        assert np.all(np.diff(np.linalg.det(path.covariances)) > 0.0)  # uncertainty grows along the horizon
    assert np.hypot(*(paths[0].means_m[-1] - [0.5 * DT_S * 39, 0.0])) < 0.3
    tracker.reset()
    assert tracker.step(_tick(0.0, np.zeros((0, 2)))) == []


def _turning_target_imm_tracks(handover_probability):
    """A target at 1 m/s that turns 90 degrees at once: the IMM track's gate misses, a second track starts on it.

    With process noise large enough that the coasting track's gate grows over the new track's three hits (with the
    IMM's own small noise, 0.003 m^2/s^3 for its CV mode, it does not, and neither a hand-over nor a drop happens).
    """
    tracker = make_tracker("fixed", motion_model="imm", handover_probability=handover_probability,
                           imm_settings=dict(PLANNING_IMM))  # fmt: skip
    return turning_target_track_counts(tracker, DT_S)


def test_an_imm_track_is_handed_over_like_the_others():
    counts, _ = _turning_target_imm_tracks(0.0)
    assert max(counts) == 2  # without hand-over: the stale track coasts beside the new one
    counts, ids = _turning_target_imm_tracks(0.9999)
    assert max(counts) == 1 and ids == {0}  # one track throughout, and it keeps its id


def test_prediction_settings_widen_the_paths_but_not_the_filter():
    t, z = _circle(40)
    plain = make_tracker("fixed", motion_model="imm")
    wide = make_tracker("fixed", motion_model="imm", imm_prediction_settings=dict(PLANNING_IMM))
    for tracker in (plain, wide):
        tracker.reset()
        for k in range(len(t)):
            estimates = tracker.step(_tick(t[k], z[k : k + 1]))
    np.testing.assert_array_equal(plain.tracks[0].x, wide.tracks[0].x)  # the filter is the same
    (p_plain,) = plain.predict_paths(plain.estimates(), 20, DT_S, t[-1])
    (p_wide,) = wide.predict_paths(estimates, 20, DT_S, t[-1])
    # the same modes and weights propagated with more process noise: the same mean path in a wider cone
    np.testing.assert_allclose(p_wide.means_m, p_plain.means_m, rtol=0, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(p_wide.covariances[-1] - p_plain.covariances[-1]) > 0.1)


def _circle_tracker(**settings) -> tuple[EkfTracker, list, float]:
    """An IMM tracker (fixed R) run over the circle target: the tracker, its last estimates and the last time."""
    t, z = _circle(40)
    tracker = make_tracker("fixed", motion_model="imm", **settings)
    tracker.reset()
    for k in range(len(t)):
        estimates = tracker.step(_tick(t[k], z[k : k + 1]))
    return tracker, estimates, float(t[-1])


def test_the_mixture_prediction_covariance_is_the_default_and_unchanged():
    default, estimates, t_s = _circle_tracker()
    mixture, _, _ = _circle_tracker(imm_prediction_covariance="mixture")
    slot = default._order[0]
    posterior = imm.ImmSnapshot(float(default._t[slot]), default._xm[slot], default._Pm[slot], default._mu[slot],
                                default.imm_settings)  # fmt: skip
    first = t_s + DT_S - default._t[slot]  # the lead times as predict_paths forms them
    means, covs = imm.predict_path(posterior, first + DT_S * np.arange(20))
    for tracker in (default, mixture):  # bit for bit the mixture prediction of the track's modes, as before
        (path,) = tracker.predict_paths(estimates, 20, DT_S, t_s)
        np.testing.assert_array_equal(path.means_m, means)
        np.testing.assert_array_equal(path.covariances, 0.5 * (covs + covs.swapaxes(-1, -2)))


def test_the_cv_prediction_covariance_is_the_cv_trackers_from_the_combined_posterior():
    mixture, estimates, t_s = _circle_tracker()
    cv_cov, _, _ = _circle_tracker(imm_prediction_covariance="cv")
    np.testing.assert_array_equal(cv_cov.tracks[0].x, mixture.tracks[0].x)  # the filter is the same
    (p_mixture,) = mixture.predict_paths(estimates, 20, DT_S, t_s)
    (p_cv,) = cv_cov.predict_paths(estimates, 20, DT_S, t_s)
    # the CV tracker (its own settings, q = accel_psd_m2ps3) holding the IMM's combined [x, y, vx, vy] and P
    cv = make_tracker("fixed")
    t, z = _circle(40)
    cv.reset()
    for k in range(len(t)):
        cv_estimates = cv.step(_tick(t[k], z[k : k + 1]))
    imm_slot, cv_slot = cv_cov._order[0], cv._order[0]
    cv.x[cv_slot, :4], cv.P[cv_slot, :4, :4] = cv_cov.x[imm_slot, :4], cv_cov.P[imm_slot, :4, :4]
    cv._t[cv_slot] = cv_cov._t[imm_slot]
    (p_ref,) = cv.predict_paths(cv_estimates, 20, DT_S, t_s)
    np.testing.assert_array_equal(p_cv.means_m, p_mixture.means_m)  # the mixture's means
    np.testing.assert_allclose(p_cv.covariances, p_ref.covariances, rtol=0, atol=1e-15)  # the CV tracker's room
    assert not np.allclose(p_cv.covariances, p_mixture.covariances, rtol=0.1)  # and not the mixture's


def test_cv_prediction_means_are_the_cv_extrapolation_of_the_combined_posterior():
    mixture, estimates, t_s = _circle_tracker()
    cv_means, _, _ = _circle_tracker(imm_prediction_means="cv")
    both, _, _ = _circle_tracker(imm_prediction_means="cv", imm_prediction_covariance="cv")
    np.testing.assert_array_equal(cv_means.tracks[0].x, mixture.tracks[0].x)  # the filter is the same
    (p_mixture,) = mixture.predict_paths(estimates, 20, DT_S, t_s)
    (p_means,) = cv_means.predict_paths(estimates, 20, DT_S, t_s)
    (p_both,) = both.predict_paths(estimates, 20, DT_S, t_s)
    slot = cv_means._order[0]
    x = cv_means.x[slot, :4, 0]
    tau = p_means.times_s - cv_means._t[slot]
    np.testing.assert_allclose(p_means.means_m, x[:2] + tau[:, None] * x[2:], rtol=0, atol=1e-12)  # straight on
    np.testing.assert_array_equal(p_means.covariances, p_mixture.covariances)  # the mixture's room kept
    np.testing.assert_array_equal(p_both.means_m, p_means.means_m)
    assert not np.allclose(p_both.covariances, p_mixture.covariances, rtol=0.1)  # the CV tracker's room
    assert not np.allclose(p_means.means_m[-1], p_mixture.means_m[-1], atol=1e-3)  # the circle: the modes turn


def test_a_bad_prediction_covariance_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"^imm_prediction_covariance must be one of \('mixture', 'cv'\), got 'CV'$"):
        make_estimator("sdae-imm", imm_prediction_covariance="CV")
    with pytest.raises(ValueError, match="imm_prediction_covariance = 1 is not a string"):
        TrackerSettings(motion_model="imm", imm_prediction_covariance=1)
    with pytest.raises(ValueError, match=r"^imm_prediction_means must be one of \('mixture', 'cv'\), got 'ct'$"):
        make_estimator("sdae-imm", imm_prediction_means="ct")
