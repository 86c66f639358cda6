"""Adaptive process noise by a bank of filters over q (``adaptive_q="bank"``, ``estimation.q_bank``)."""

from dataclasses import replace

import numpy as np
import pytest

from benchmarks.tracking_harness import cv_white_acceleration_trajectory
from estimation.interfaces import EstimatorInput
from estimation.kalman import KalmanTrackFilter, TrackerSettings
from estimation.q_bank import bank_factors, bank_log_prior, bank_mixture
from estimation.r_estimators import make_r_estimator
from estimation.registry import make_estimator
from estimation.tracker import EkfTracker, filter_trajectory
from estimation.trajectory_filter import filter_trajectories

SIGMA_M = 0.1
BANK = TrackerSettings(adaptive_q="bank")


def noisy(truth: np.ndarray, seed: int) -> np.ndarray:
    return truth + SIGMA_M * np.random.default_rng(seed).standard_normal(truth.shape)


def line(n: int, dt_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    t = dt_s * np.arange(n)
    return t, np.column_stack([0.8 * t, 1.0 - 0.3 * t])


def test_the_members_lie_a_factor_two_apart_between_the_bounds():
    np.testing.assert_allclose(bank_factors(2.0**-8, 4.0), 2.0 ** np.arange(-8, 3))
    assert len(bank_factors(1.0, 1.0)) == 1


def test_the_members_lie_the_ratio_apart_and_the_q0_member_is_exactly_one():
    factors = bank_factors(4.0**-8, 4.0, 4.0)
    np.testing.assert_allclose(factors, 4.0 ** np.arange(-8, 2), rtol=1e-15)
    assert 1.0 in factors.tolist()  # the member "nominal-member" predicts with is q0 itself
    tracker = EkfTracker(TrackerSettings(adaptive_q="bank", q_bank_factors=(4.0**-8, 4.0), q_bank_ratio=4.0,
                                         adaptive_q_predictions="nominal-member"))  # fmt: skip
    assert tracker._bank_q[tracker._nominal_member] == tracker.settings.accel_psd_m2ps3


def test_a_bank_of_one_is_the_fixed_filter():
    t, truth = line(80)
    z = noisy(truth, 0)
    z[[10, 11, 40]] = np.nan
    plain = filter_trajectory(t, z, "cv", settings=TrackerSettings())
    one = filter_trajectory(t, z, "cv", settings=TrackerSettings(adaptive_q="bank", q_bank_factors=(1.0, 1.0)))
    for field in ("x", "P", "S"):
        np.testing.assert_allclose(getattr(one, field), getattr(plain, field), rtol=1e-12, atol=1e-15, err_msg=field)


def test_the_mixture_moments():
    rng = np.random.default_rng(1)
    xb = rng.standard_normal((2, 3, 4))
    a = rng.standard_normal((2, 3, 4, 4))
    pb = a @ a.swapaxes(-1, -2)
    log_w = np.log(np.array([[0.2, 0.3, 0.5], [1.0, 1.0, 2.0]]))
    q = np.array([[0.1, 0.2, 0.4]] * 2)
    x, p, q_mix, w = bank_mixture(xb, pb, log_w, q)
    np.testing.assert_allclose(w[1], [0.25, 0.25, 0.5])
    for u in range(2):
        samples_mean = (w[u][:, None] * xb[u]).sum(0)
        spread = sum(w[u, j] * np.outer(xb[u, j] - samples_mean, xb[u, j] - samples_mean) for j in range(3))
        np.testing.assert_allclose(x[u], samples_mean)
        np.testing.assert_allclose(p[u], (w[u][:, None, None] * pb[u]).sum(0) + spread)
        assert q_mix[u] == pytest.approx(w[u] @ q[u])


def test_batched_series_are_each_the_single_series_filter():
    series = []
    for n, (length, period) in enumerate([(90, 0.1), (40, 0.4), (60, 0.1)]):
        t, truth = line(length, period)
        z = noisy(truth, n)
        z[[5, 6]] = np.nan
        series.append((t, z))
    s = TrackerSettings(adaptive_q="bank", robust_update="huber")
    batch = filter_trajectories(series, make_r_estimator("sage-husa"), s, nominal_sigma_m=SIGMA_M)
    for n, (t, z) in enumerate(series):
        one = filter_trajectory(t, z, "cv", make_r_estimator("sage-husa"), s, nominal_sigma_m=SIGMA_M)
        for field in ("x", "P", "S", "R"):
            np.testing.assert_allclose(getattr(batch.track(n), field), getattr(one, field), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(("model", "unicycle_bank"), [("cv", True), ("unicycle", True), ("unicycle", False)])
def test_the_tracker_filters_a_target_as_the_offline_filter(model, unicycle_bank):
    t = 0.1 * np.arange(60)
    z = noisy(np.column_stack([3.0 * np.sin(0.5 * t), 0.9 * t]), 11)
    s = TrackerSettings(adaptive_q="bank", motion_model=model, q_bank_unicycle=unicycle_bank)
    tracker = EkfTracker(s)
    for k in range(len(t)):
        tracks = tracker.step(EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M))
        assert tracker._order == [0]  # one track from the first detection on (no re-birth, no hand-over)
    offline = filter_trajectory(t, z, model, settings=s, nominal_sigma_m=SIGMA_M)
    assert len(tracks) == 1
    np.testing.assert_allclose(tracks[0].position_m, offline.x[-1, :2], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tracks[0].velocity_mps, offline.x[-1, 2:], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tracks[0].covariance, offline.P[-1], rtol=1e-9, atol=1e-15)


def run_bank(truth: np.ndarray, dt_s: float, seed: int, q0: float = 0.5):
    """The tracker's weighted q (T,) and its squared errors, one target detected every step."""
    tracker = EkfTracker(TrackerSettings(adaptive_q="bank", accel_psd_m2ps3=q0))
    z = noisy(truth, seed)
    q, err2 = [], []
    for k in range(len(truth)):
        tracks = tracker.step(EstimatorInput(k * dt_s, z[k][None], np.zeros(2), SIGMA_M))
        slot = tracker._order[0]
        q.append(tracker._q_psd[slot])
        if tracks:
            err2.append(np.sum((tracks[0].position_m - truth[k]) ** 2))
    return np.array(q), np.array(err2)


def test_a_straight_walker_takes_the_low_q_members_and_a_maneuvering_one_the_high():
    dt = 0.1
    _, straight = line(200, dt)
    q_line, err_line = run_bank(straight, dt, 0)
    assert q_line[-50:].max() < 0.05 * 0.5  # measured 0.00023 m^2/s^3 (near the lowest member, q0 / 4096)
    agile = cv_white_acceleration_trajectory(200, dt, 4.0, 0.6, np.random.default_rng(2))
    q_agile, _ = run_bank(agile, dt, 0)
    assert np.median(q_agile[-100:]) > 1.0  # measured 1.96: the truth is 8 q0, the highest member 4 q0 = 2
    # on the line it filters better than the fixed q0 = 0.5 m^2/s^3
    fixed = EkfTracker(TrackerSettings())
    z = noisy(straight, 0)
    err_fixed = []
    for k in range(len(straight)):
        tr = fixed.step(EstimatorInput(k * dt, z[k][None], np.zeros(2), SIGMA_M))
        if tr:
            err_fixed.append(np.sum((tr[0].position_m - straight[k]) ** 2))
    assert np.sqrt(np.mean(err_line[-100:])) < 0.7 * np.sqrt(np.mean(err_fixed[-100:]))


def test_predicted_paths_use_the_mixtures_q():
    _, straight = line(100)
    tracker = EkfTracker(BANK)
    z = noisy(straight, 4)
    for k in range(len(straight)):
        tracks = tracker.step(EstimatorInput(0.1 * k, z[k][None], np.zeros(2), SIGMA_M))
    path = tracker.predict_paths(tracks, 20, 0.1, 9.9)[0]
    plain = EkfTracker(TrackerSettings())
    for k in range(len(straight)):
        plain_tracks = plain.step(EstimatorInput(0.1 * k, z[k][None], np.zeros(2), SIGMA_M))
    wide = plain.predict_paths(plain_tracks, 20, 0.1, 9.9)[0]
    assert np.trace(path.covariances[-1]) < 0.3 * np.trace(wide.covariances[-1])


def test_sdae_bank_is_registered_with_the_bank():
    est = make_estimator("sdae-bank")
    assert est.settings.adaptive_q == "bank" and est.name == "ekf-sdae-bank"


@pytest.mark.parametrize(
    "fields", [{"q_bank_factors": (0.0, 1.0)}, {"q_bank_factors": (2.0, 1.0)}, {"q_bank_factors": (1e-10, 1.0)},
               {"q_bank_memory_s": 0.0}, {"adaptive_q": "bank", "motion_model": "imm"}, {"q_bank_ratio": 1.0},
               {"q_bank_ratio": 0.5}, {"q_bank_ratio": float("nan")}, {"q_bank_ratio": float("inf")}],
)  # fmt: skip
def test_bad_bank_settings_raise(fields):
    with pytest.raises(ValueError):
        TrackerSettings(**fields)


def test_the_bank_is_refused_where_it_cannot_run():
    with pytest.raises(ValueError, match="bank"):
        KalmanTrackFilter(np.zeros(2), 0.0, SIGMA_M**2, BANK)
    t, truth = line(20)
    with pytest.raises(ValueError, match="bank"):
        filter_trajectory(t, truth, "cv", settings=BANK, method="pf")


def test_the_selection_script_runs_bank_rows_and_the_default_is_one_of_them(capsys):
    from dataclasses import replace

    from benchmarks import select_adaptive_q as sel
    from estimation.registry import VARIANT_SETTINGS

    (row,) = sel.bank_rows(["1/1048576:4:10:4"])
    assert row.key == "bank1/1048576-4-10s-x4" and row.r_name == "sdae"
    # the same filter (the selection scores tracking; the registered variant also sets how the planner's paths are made)
    chosen = replace(TrackerSettings(), **dict(row.tracker_overrides), adaptive_q_predictions="nominal-member")
    assert chosen == TrackerSettings(**VARIANT_SETTINGS["sdae-bank"])
    for spec in ("1/256:4", "4:1/256:10", "0:4:10", "1/0:4:10", "a:b:c", "1/256:4:10:1", "1/256:4:10:4:4"):
        assert sel.main(["--banks", spec]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_the_selection_script_has_huber_rows_and_every_benchmark_cell():
    from benchmarks import select_adaptive_q as sel
    from estimation.registry import VARIANT_SETTINGS

    off, c3 = sel.huber_rows(["off", "3"])
    assert TrackerSettings(**dict(off.tracker_overrides)).robust_update == "off"
    assert TrackerSettings(**dict(c3.tracker_overrides)) == TrackerSettings(
        **{k: v for k, v in VARIANT_SETTINGS["sdae-bank"].items() if k != "adaptive_q_predictions"})  # fmt: skip
    settings = sel.th.BenchmarkSettings(workers=1)
    bench = sel.selection_cells(settings, ["bench"], (100, 101), 0)
    assert len(bench) == len(sel.th.make_cells(settings, 0, 0)) and all(c.seeds == (100, 101) for _, c in bench)
    both = sel.selection_cells(settings, ["bench", "lines"], (100, 101), 0)  # the lines are bench cells: no repeats
    assert len(both) == len(bench)
    assert sel.main(["--huber", "x"]) == 2


def test_the_selection_script_has_colour_rows_and_the_default_is_one_of_them(capsys):
    from benchmarks import select_adaptive_q as sel
    from estimation.registry import VARIANT_SETTINGS

    white, chosen = sel.colour_rows(["0", "-0.4/0/0.7@0.95"])
    assert TrackerSettings(**dict(white.tracker_overrides)).q_bank_noise_correlations == (0.0,)
    assert chosen.key == "col-0.4/0/0.7@0.95"
    assert TrackerSettings(**dict(chosen.tracker_overrides)) == TrackerSettings(
        **{k: v for k, v in VARIANT_SETTINGS["sdae-bank"].items() if k != "adaptive_q_predictions"})  # fmt: skip
    for spec in ("0.5", "0/1.5", "0/0.5@0", "0/0.5@x", "a/b"):
        assert sel.main(["--colours", spec]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_bank_bounds_from_a_toml_list_are_a_tuple_of_floats():
    s = TrackerSettings(adaptive_q="bank", q_bank_factors=[1 / 64, 4])
    assert s.q_bank_factors == (1 / 64, 4.0) and isinstance(s.q_bank_factors[1], float)
    assert hash(s) == hash(TrackerSettings(adaptive_q="bank", q_bank_factors=(1 / 64, 4.0)))


@pytest.mark.parametrize("method", ["whiteness", "bank"])
def test_nominal_predictions_extrapolate_the_adapted_state_with_q0(method):
    from estimation.kalman import _cv_paths

    _, straight = line(100)
    z = noisy(straight, 4)
    paths = {}
    for how in ("adapted", "nominal"):
        s = TrackerSettings(adaptive_q=method, adaptive_q_predictions=how)
        tracker = EkfTracker(s)
        for k in range(len(straight)):
            tracks = tracker.step(EstimatorInput(0.1 * k, z[k][None], np.zeros(2), SIGMA_M))
        paths[how] = tracker.predict_paths(tracks, 20, 0.1, 9.9)[0]
        slot = tracker._order[0]
    x, p = tracker.x[slot, :4, 0][None], tracker.P[slot, :4, :4][None]
    q0_covs = _cv_paths(x, p, np.array([0.1]), 20, 0.1, TrackerSettings())[1][0]
    np.testing.assert_allclose(paths["nominal"].covariances, q0_covs, rtol=1e-12)
    np.testing.assert_allclose(paths["nominal"].means_m, paths["adapted"].means_m, rtol=1e-12)  # the same state
    assert np.trace(paths["adapted"].covariances[-1]) < np.trace(paths["nominal"].covariances[-1])


def test_a_bad_prediction_choice_raises():
    with pytest.raises(ValueError, match="adaptive_q_predictions"):
        TrackerSettings(adaptive_q_predictions="wide")


def test_nominal_member_predictions_take_the_q0_members_covariance_around_the_mixtures_mean():
    from estimation.kalman import _cv_paths

    _, straight = line(100)
    z = noisy(straight, 4)
    paths, trackers = {}, {}
    for how in ("nominal", "nominal-member"):
        tracker = EkfTracker(TrackerSettings(adaptive_q="bank", adaptive_q_predictions=how))
        for k in range(len(straight)):
            tracks = tracker.step(EstimatorInput(0.1 * k, z[k][None], np.zeros(2), SIGMA_M))
        paths[how], trackers[how] = tracker.predict_paths(tracks, 20, 0.1, 9.9)[0], tracker
    tracker = trackers["nominal-member"]
    slot = tracker._order[0]
    s = tracker.settings
    member = int(np.flatnonzero(bank_factors(*s.q_bank_factors, s.q_bank_ratio) == 1.0)[0])
    x, p = tracker.x[slot, :4, 0][None], tracker._Pb[slot, member][None]
    expected = _cv_paths(x, p, np.array([0.1]), 20, 0.1, TrackerSettings())[1][0]
    np.testing.assert_allclose(paths["nominal-member"].covariances, expected, rtol=1e-12)
    np.testing.assert_array_equal(paths["nominal-member"].means_m, paths["nominal"].means_m)  # the same mixture
    # on a straight line the weight sits on low-q members: the mixture is tighter than the q0 member
    assert np.trace(paths["nominal"].covariances[0]) < 0.8 * np.trace(paths["nominal-member"].covariances[0])
    # the q0 member is an ordinary q0 filter of the same measurements and R (while both gate the same detections)
    bank, plain = EkfTracker(TrackerSettings(adaptive_q="bank")), EkfTracker(TrackerSettings())
    compared = 0
    for k in range(len(straight)):
        for flt in (bank, plain):
            flt.step(EstimatorInput(0.1 * k, z[k][None], np.zeros(2), SIGMA_M))
        b, p = bank._order[0], plain._order[0]
        if bank._n_updates[b] != plain._n_updates[p]:
            break
        np.testing.assert_allclose(bank._Pb[b, member], plain.P[p, :4, :4], rtol=1e-9)
        np.testing.assert_allclose(bank._xb[b, member], plain.x[p, :4, 0], rtol=1e-9)
        compared += 1
    assert compared >= 50


@pytest.mark.parametrize(
    "fields", [{}, {"adaptive_q": "whiteness"}, {"adaptive_q": "bank", "q_bank_factors": (0.3, 4.0)},
               {"adaptive_q": "bank", "q_bank_factors": (2.0, 8.0)},
               {"adaptive_q": "bank", "q_bank_factors": (0.25, 0.5)},
               {"adaptive_q": "bank", "q_bank_factors": (0.125, 4.0), "q_bank_ratio": 4.0}],
)  # fmt: skip
def test_nominal_member_predictions_need_a_bank_with_a_member_at_q0(fields):
    with pytest.raises(ValueError, match="nominal-member"):
        TrackerSettings(adaptive_q_predictions="nominal-member", **fields)


def circle(n: int, dt_s: float = 0.1, radius_m: float = 2.0, speed_mps: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    t = dt_s * np.arange(n)
    a = speed_mps / radius_m * t
    return t, radius_m * np.column_stack([np.cos(a), np.sin(a)])


def test_the_unicycle_mixture_takes_the_circular_mean_of_the_headings():
    xb = np.zeros((1, 2, 5))
    xb[0, :, 2] = [np.pi - 0.01, -np.pi + 0.03]  # both headings point west, on either side of the wrap
    pb = np.broadcast_to(1e-4 * np.eye(5), (1, 2, 5, 5)).copy()
    x, p, _, _ = bank_mixture(xb, pb, np.zeros((1, 2)), np.ones((1, 2)))
    assert abs(abs(x[0, 2]) - (np.pi - 0.01)) < 1e-9 or abs(x[0, 2] - (-np.pi + 0.01)) < 1e-9
    np.testing.assert_allclose(np.cos(x[0, 2]), -np.cos(0.01), rtol=1e-12)  # the mean heading is west, not east
    assert p[0, 2, 2] == pytest.approx(1e-4 + 0.02**2, rel=1e-9)  # the spread of the wrapped offsets (+-0.02)


def test_a_unicycle_track_on_a_constant_turn_takes_the_low_q_members_and_beats_the_fixed_ekf():
    t, truth = circle(300)
    z = noisy(truth, 3)
    err = {}
    for name, s in (("bank", TrackerSettings(adaptive_q="bank", motion_model="unicycle")),
                    ("fixed", TrackerSettings(motion_model="unicycle"))):  # fmt: skip
        out = filter_trajectory(t, z, "unicycle", settings=s, nominal_sigma_m=SIGMA_M)
        err[name] = np.sqrt(np.mean(np.sum((out.x[100:, :2] - truth[100:]) ** 2, axis=1)))
    # measured 0.042 against 0.084 m (the CV bank 0.083): a noise-free turn is the unicycle model with q -> 0
    assert err["bank"] < 0.7 * err["fixed"]
    tracker = EkfTracker(TrackerSettings(adaptive_q="bank", motion_model="unicycle"))
    for k in range(len(t)):
        tracker.step(EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M))
    slot = tracker._order[0]
    assert tracker._unicycle[slot]
    w = np.exp(tracker._log_w[slot] - tracker._log_w[slot].max())
    w /= w.sum()
    # the weight sits on the low-q members: measured 0.00015 m^2/s^3, 93 % on the lowest (q0 / 4096)
    assert w @ tracker._bank_q < 0.01 * tracker.settings.accel_psd_m2ps3


def test_nominal_member_predictions_of_a_unicycle_track_take_its_q0_members_covariance():
    from estimation.kalman import _unicycle_paths

    t, truth = circle(120)
    z = noisy(truth, 5)
    s = TrackerSettings(adaptive_q="bank", motion_model="unicycle", adaptive_q_predictions="nominal-member")
    tracker = EkfTracker(s)
    for k in range(len(t)):
        tracks = tracker.step(EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M))
    path = tracker.predict_paths(tracks, 20, 0.1, float(t[-1]))[0]
    slot = tracker._order[0]
    x, p = tracker.x[slot, :5, 0][None], tracker._Pu[slot, tracker._nominal_member][None]
    means, covs = _unicycle_paths(x, p, np.array([0.1]), 20, 0.1, s)
    np.testing.assert_allclose(path.means_m, means[0], rtol=1e-12)
    np.testing.assert_allclose(path.covariances, 0.5 * (covs[0] + covs[0].swapaxes(-1, -2)), rtol=1e-12)


def test_without_the_unicycle_bank_a_unicycle_track_leaves_the_bank_after_its_cv_start():
    t, truth = circle(120)
    z = noisy(truth, 6)
    s = TrackerSettings(adaptive_q="bank", motion_model="unicycle", q_bank_unicycle=False)
    tracker = EkfTracker(s)
    for k in range(len(t)):
        tracker.step(EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M))
    slot = tracker._order[0]
    assert tracker._unicycle[slot] and tracker._xu.shape[1] == 0  # no unicycle members
    # after the conversion it is one unicycle EKF with the fixed PSDs: a plain unicycle filter but for its first
    # three updates (the CV bank's mixture at the conversion), which it forgets
    with_bank = filter_trajectory(t, z, "unicycle", settings=s, nominal_sigma_m=SIGMA_M)
    plain = filter_trajectory(t, z, "unicycle", settings=TrackerSettings(motion_model="unicycle"),
                              nominal_sigma_m=SIGMA_M)  # fmt: skip
    with_members = filter_trajectory(t, z, "unicycle", settings=replace(s, q_bank_unicycle=True),
                                     nominal_sigma_m=SIGMA_M)  # fmt: skip
    err = {name: np.sqrt(np.mean(np.sum((out.x[40:, :2] - truth[40:]) ** 2, axis=1)))
           for name, out in (("off", with_bank), ("plain", plain), ("on", with_members))}  # fmt: skip
    assert err["off"] == pytest.approx(err["plain"], rel=0.02)  # measured 0.0955 and 0.0955 (on: 0.0614 m)
    assert err["on"] < 0.8 * err["off"]


def ar1_noise(n: int, phi: float, sigma: float, seed: int) -> np.ndarray:
    """Stationary AR(1) noise (n, 2) of marginal sigma and lag-1 correlation phi, per axis."""
    rng = np.random.default_rng(seed)
    v = np.zeros((n, 2))
    v[0] = sigma * rng.standard_normal(2)
    xi = sigma * np.sqrt(1.0 - phi**2) * rng.standard_normal((n, 2))
    for k in range(1, n):
        v[k] = phi * v[k - 1] + xi[k]
    return v


def test_the_coloured_update_is_the_filter_that_carries_the_noise_in_its_state():
    from estimation.kalman import _H_I, _cv_f_q
    from estimation.q_bank import bank_predict, bank_update

    phi, r, q, dt = 0.7, SIGMA_M**2, 0.5, 0.1
    t, truth = line(40, dt)
    z = truth + ar1_noise(len(t), phi, SIGMA_M, 3)
    s = TrackerSettings()
    h, eye = _H_I["cv"]
    x = np.array([[[*z[0], 0.0, 0.0]]])
    p = np.diag([r, r, 1.5**2, 1.5**2])[None, None]
    # the reference: the noise as two more states, z = H x + v exactly (no further measurement noise)
    f4, q4 = _cv_f_q(dt, q)
    fa, qa = np.zeros((6, 6)), np.zeros((6, 6))
    fa[:4, :4], fa[4:, 4:] = f4, phi * np.eye(2)
    qa[:4, :4], qa[4:, 4:] = q4, (1.0 - phi**2) * r * np.eye(2)
    ha = np.zeros((2, 6))
    ha[:, :2], ha[:, 4:] = np.eye(2), np.eye(2)
    xa, pa = np.r_[x[0, 0], 0.0, 0.0], np.zeros((6, 6))
    pa[:4, :4], pa[4:, 4:] = p[0, 0], r * np.eye(2)
    vhat = None
    for k in range(len(t)):
        rr = r * np.eye(2)[None]
        if k:
            x, p, fph, hph = bank_predict(x, p, np.array([dt]), np.array([[q]]), memory=True)
            xa, pa = fa @ xa, fa @ pa @ fa.T + qa
        colour = None if k == 0 else (np.array([[phi]]), vhat, fph, hph, np.ones(1))
        if k:  # the first update is the white one in both (the noise state's prior is N(0, R), independent)
            x, p, _, _ = bank_update(x, p, z[k][None], rr, h, eye, s, colour)
        else:
            x, p, _, _ = bank_update(x, p, z[k][None], rr, h, eye, s)
        vhat = z[k][None, None] - x[:, :, :2]
        sa = ha @ pa @ ha.T
        ka = pa @ ha.T @ np.linalg.inv(sa)
        xa = xa + ka @ (z[k] - ha @ xa)
        pa = (np.eye(6) - ka @ ha) @ pa
        pa = 0.5 * (pa + pa.T)
        np.testing.assert_allclose(x[0, 0], xa[:4], rtol=1e-8, atol=1e-10, err_msg=f"x at step {k}")
        np.testing.assert_allclose(p[0, 0], pa[:4, :4], rtol=1e-7, atol=1e-12, err_msg=f"P at step {k}")


@pytest.mark.parametrize("model", ["cv", "unicycle"])
def test_the_tracker_with_coloured_members_filters_as_the_offline_filter(model):
    t = 0.1 * np.arange(60)
    z = np.column_stack([3.0 * np.sin(0.5 * t), 0.9 * t]) + ar1_noise(len(t), 0.6, SIGMA_M, 12)
    s = TrackerSettings(adaptive_q="bank", motion_model=model, q_bank_noise_correlations=(-0.4, 0.0, 0.6))
    tracker = EkfTracker(s)
    for k in range(len(t)):
        tracks = tracker.step(EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M))
    offline = filter_trajectory(t, z, model, settings=s, nominal_sigma_m=SIGMA_M)
    assert len(tracks) == 1 and tracker._xb.shape[1] == 3 * len(bank_factors(*s.q_bank_factors, s.q_bank_ratio))
    np.testing.assert_allclose(tracks[0].position_m, offline.x[-1, :2], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tracks[0].covariance, offline.P[-1], rtol=1e-9, atol=1e-15)


def colour_weights(noise: np.ndarray, correlations: tuple[float, ...]) -> tuple[dict[float, float], float]:
    """The tracker's total weight per assumed correlation at the end of a line, and its position RMSE."""
    t, truth = line(len(noise))
    tracker = EkfTracker(TrackerSettings(adaptive_q="bank", q_bank_noise_correlations=correlations))
    err2 = []
    for k in range(len(t)):
        tracks = tracker.step(EstimatorInput(float(t[k]), (truth[k] + noise[k])[None], np.zeros(2), SIGMA_M))
        if tracks:
            err2.append(np.sum((tracks[0].position_m - truth[k]) ** 2))
    slot = tracker._order[0]
    w = np.exp(tracker._log_w[slot] - tracker._log_w[slot].max())
    w /= w.sum()
    return {c: float(w[tracker._bank_phi == c].sum()) for c in correlations}, float(np.sqrt(np.mean(err2)))


def test_the_bank_finds_the_noise_colour_and_tracks_better_for_it():
    grid = (-0.4, 0.0, 0.8)
    red = ar1_noise(300, 0.8, SIGMA_M, 5)
    weights, rmse = colour_weights(red, grid)
    assert weights[0.8] > 0.8
    _, rmse_white_bank = colour_weights(red, (0.0,))
    assert rmse < 0.95 * rmse_white_bank
    white = SIGMA_M * np.random.default_rng(6).standard_normal((300, 2))
    weights, rmse = colour_weights(white, grid)
    assert weights[0.0] > 0.5
    _, rmse_white_bank = colour_weights(white, (0.0,))
    assert rmse < 1.03 * rmse_white_bank


@pytest.mark.parametrize("values", [(0.5,), (0.0, 1.0), (0.0, 0.5, 0.5), (), (0.0, -1.2)])
def test_bad_noise_correlations_raise(values):
    with pytest.raises(ValueError, match="q_bank_noise_correlations"):
        TrackerSettings(adaptive_q="bank", q_bank_noise_correlations=values)


def test_noise_correlations_from_a_toml_list_are_a_tuple_and_the_nominal_member_is_white():
    s = TrackerSettings(adaptive_q="bank", q_bank_noise_correlations=[0.5, 0, -0.4],
                        adaptive_q_predictions="nominal-member")  # fmt: skip
    assert s.q_bank_noise_correlations == (0.5, 0.0, -0.4)
    tracker = EkfTracker(s)
    m = tracker._nominal_member
    assert tracker._bank_phi[m] == 0.0 and tracker._bank_q[m] == s.accel_psd_m2ps3


def test_the_nominal_weight_is_a_lasting_prior_on_the_q0_member_of_each_correlation():
    from estimation.q_bank import bank_log_prior, bank_members

    assert bank_log_prior(TrackerSettings(adaptive_q="bank")) is None  # equal priors: the bank as before
    s = TrackerSettings(adaptive_q="bank", q_bank_nominal_weight=4.0)
    factors, _ = bank_members(s)
    p = np.exp(bank_log_prior(s))
    k = len(factors)
    np.testing.assert_allclose(p.sum(), 1.0)
    np.testing.assert_allclose(p[factors == 1.0], 4.0 / (4.0 + k - 1.0))
    np.testing.assert_allclose(p[factors != 1.0], 1.0 / (4.0 + k - 1.0))
    s = TrackerSettings(adaptive_q="bank", q_bank_noise_correlations=(-0.4, 0.0, 0.7), q_bank_nominal_weight=3.0)
    factors, phis = bank_members(s)
    p = np.exp(bank_log_prior(s))
    np.testing.assert_allclose(p.sum(), 1.0)
    np.testing.assert_allclose(p[phis == 0.0].sum(), s.q_bank_white_prior)
    for phi in (-0.4, 0.0, 0.7):
        block = p[phis == phi]
        np.testing.assert_allclose(block[factors[phis == phi] == 1.0] / block[factors[phis == phi] == 4.0], 3.0)
    white_prior_alone = np.exp(bank_log_prior(replace(s, q_bank_nominal_weight=1.0)))
    np.testing.assert_allclose(white_prior_alone[phis == 0.0], s.q_bank_white_prior / k)


@pytest.mark.parametrize("model", ["cv", "unicycle"])
def test_the_tracker_with_a_nominal_weight_filters_as_the_offline_filter_and_leans_to_q0(model):
    t = 0.1 * np.arange(60)
    z = noisy(np.column_stack([3.0 * np.sin(0.5 * t), 0.9 * t]), 11)
    weights = {}
    for w in (1.0, 8.0):
        s = TrackerSettings(adaptive_q="bank", motion_model=model, q_bank_nominal_weight=w)
        tracker = EkfTracker(s)
        for k in range(len(t)):
            tracks = tracker.step(EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M))
            assert tracker._order == [0]  # one track throughout, as the offline filter's
        offline = filter_trajectory(t, z, model, settings=s, nominal_sigma_m=SIGMA_M)
        np.testing.assert_allclose(tracks[0].position_m, offline.x[-1, :2], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(tracks[0].covariance, offline.P[-1], rtol=1e-9, atol=1e-15)
        log_w = tracker._log_w[tracker._order[0]]
        weights[w] = float(np.exp(log_w[tracker._nominal_member] - np.logaddexp.reduce(log_w)))
    assert weights[8.0] > weights[1.0]


@pytest.mark.parametrize("weight", [0.0, -1.0, float("nan"), float("inf")])
def test_a_bad_nominal_weight_raises(weight):
    with pytest.raises(ValueError, match="q_bank_nominal_weight"):
        TrackerSettings(adaptive_q="bank", q_bank_nominal_weight=weight)


def test_the_selection_script_has_nominal_weight_rows():
    from benchmarks import select_adaptive_q as sel

    (row,) = sel.nominal_rows(["4"])
    assert row.key == "nom4" and TrackerSettings(**dict(row.tracker_overrides)).q_bank_nominal_weight == 4.0
    assert sel.main(["--nominal-weights", "0"]) == 2


def test_the_prior_over_q_is_a_gaussian_in_decades_around_q0():
    from estimation.q_bank import bank_log_prior, bank_members

    s = TrackerSettings(adaptive_q="bank", q_bank_prior_decades=1.5)
    factors, _ = bank_members(s)
    p = np.exp(bank_log_prior(s))
    expected = np.exp(-0.5 * (np.log10(factors) / 1.5) ** 2)
    np.testing.assert_allclose(p, expected / expected.sum())
    both = np.exp(bank_log_prior(replace(s, q_bank_nominal_weight=2.0)))
    expected[factors == 1.0] *= 2.0
    np.testing.assert_allclose(both, expected / expected.sum())
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="q_bank_prior_decades"):
            TrackerSettings(adaptive_q="bank", q_bank_prior_decades=bad)


def _separable_members(rng, u: int, k: int):
    """Random CV members (U, K, 4), (U, K, 4, 4) whose covariances have no term between the x and y axes."""
    xb = rng.standard_normal((u, k, 4))
    pb = np.zeros((u, k, 4, 4))
    for axis in (0, 1):
        a = rng.standard_normal((u, k, 2, 2))
        block = a @ a.swapaxes(-1, -2) + 0.1 * np.eye(2)
        idx = np.array([axis, axis + 2])
        pb[:, :, idx[:, None], idx[None, :]] = block
    return xb, pb


@pytest.mark.parametrize("robust", ["off", "huber", "student-t"])
@pytest.mark.parametrize("coloured", [False, True])
def test_the_axis_by_axis_members_filter_as_the_matrices(robust, coloured):
    from estimation.kalman import _H_I
    from estimation.q_bank import _axis_separable, _matrix_bank_update, _matrix_predict, bank_predict, bank_update

    rng = np.random.default_rng(7)
    u, k = 3, 5
    xb, pb = _separable_members(rng, u, k)
    s = replace(TrackerSettings(), robust_update=robust)
    dt = np.array([0.1, 0.1, 0.3])
    q = rng.uniform(0.01, 2.0, (u, k))
    assert _axis_separable(pb)
    fast, slow = bank_predict(xb, pb, dt, q, memory=True), _matrix_predict(xb, pb, dt, q, True)
    for name, a, b in zip(("x", "P", "F P H^T", "H P H^T"), fast, slow, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14, err_msg=name)
    z = rng.standard_normal((u, 2))
    r = np.zeros((u, 2, 2))
    r[:, 0, 0], r[:, 1, 1] = rng.uniform(0.01, 0.2, u), rng.uniform(0.01, 0.2, u)
    colour = None
    if coloured:
        phi = np.where(rng.random((u, k)) < 0.3, 0.0, rng.uniform(-0.5, 0.8, (u, k)))
        colour = (phi, 0.1 * rng.standard_normal((u, k, 2)), fast[2], fast[3], rng.uniform(0.5, 2.0, k))
    h, eye = _H_I["cv"]
    got = bank_update(fast[0], fast[1], z, r, h, eye, s, colour)
    want = _matrix_bank_update(slow[0], slow[1], z, r, h, eye, s, colour)
    for name, a, b in zip(("x", "P", "log-likelihood", "ok"), got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13, err_msg=name)
    assert got[3].all()


def test_members_with_a_term_between_the_axes_take_the_matrices():
    from estimation.kalman import _H_I
    from estimation.q_bank import _axis_separable, _matrix_bank_update, bank_update

    rng = np.random.default_rng(8)
    xb, pb = _separable_members(rng, 2, 3)
    z, r = rng.standard_normal((2, 2)), np.array([[[0.05, 0.0], [0.0, 0.05]]] * 2)
    h, eye = _H_I["cv"]
    r_full = r.copy()
    r_full[:, 0, 1] = r_full[:, 1, 0] = 0.01  # an R with a correlation between the axes
    assert not _axis_separable(pb, r_full)
    got = bank_update(xb, pb, z, r_full, h, eye, TrackerSettings())
    want = _matrix_bank_update(xb, pb, z, r_full, h, eye, TrackerSettings(), None)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.abs(got[1][:, :, 0, 1]).max() > 0.0  # the posterior now couples the axes: the matrices from here on
    pb_cross = got[1]
    assert not _axis_separable(pb_cross)
    bad = pb.copy()
    bad[0, 0, 0, 1] = np.nan
    assert not _axis_separable(bad)  # a NaN is not a zero: the matrices, whose checks catch it


@pytest.mark.parametrize("r_name", ["sdae", "innovation"])
def test_the_tracker_filters_axis_by_axis_as_with_the_matrices(r_name):
    """The same tracker with its members in 4x4 matrices throughout; the innovation R has a term between the axes,
    which ends the axis-by-axis path for good at its first update."""
    import estimation.sdae_r  # noqa: F401 - registers the "sdae" R estimator
    from estimation.tracker import make_tracker

    t = 0.1 * np.arange(60)
    z = np.column_stack([3.0 * np.sin(0.5 * t), 0.9 * t]) + noisy(np.zeros((60, 2)), 21)
    settings = {"adaptive_q": "bank", "q_bank_noise_correlations": (-0.4, 0.0, 0.6), "robust_update": "huber"}
    fast, slow = make_tracker(r_name, **settings), make_tracker(r_name, **settings)
    slow._separable = False  # the matrices from the start
    for k in range(len(t)):
        tick = EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M)
        a, b = fast.step(tick), slow.step(tick)
        assert len(a) == len(b)
        for ta, tb in zip(a, b, strict=True):
            np.testing.assert_allclose(ta.position_m, tb.position_m, rtol=1e-10, atol=1e-13)
            np.testing.assert_allclose(ta.covariance, tb.covariance, rtol=1e-9, atol=1e-15)
    assert fast._separable == (r_name == "sdae")
    slot = fast._order[0]
    couples = np.abs(fast._Pb[slot, :, 0, 1]).max() > 0.0
    assert couples == (r_name == "innovation")  # only a correlated R couples the members' axes


@pytest.mark.parametrize("model", ["cv", "unicycle"])
def test_the_first_updates_give_no_evidence_about_q_and_the_rest_do(model):
    """``q_bank_evidence_after``: the weights stay at the prior through a track's first N updates, online and
    offline alike; from the next update on they move as before."""
    t = 0.1 * np.arange(60)
    z = np.column_stack([3.0 * np.sin(0.5 * t), 0.9 * t]) + ar1_noise(len(t), 0.6, SIGMA_M, 12)
    s = TrackerSettings(adaptive_q="bank", motion_model=model, q_bank_noise_correlations=(-0.4, 0.0, 0.6),
                        q_bank_prior_decades=2.0, q_bank_evidence_after=6)  # fmt: skip
    tracker = EkfTracker(s)
    prior = bank_log_prior(s)
    for k in range(len(t)):
        tracks = tracker.step(EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M))
        slot = tracker._order[0]
        log_w = tracker._log_w[slot]
        at_prior = np.allclose(log_w - log_w.max(), prior - prior.max(), rtol=0, atol=1e-12)
        assert at_prior == (tracker._n_updates[slot] <= 6), k  # born at k = 0; updates 1..6 are no evidence
    offline = filter_trajectory(t, z, model, settings=s, nominal_sigma_m=SIGMA_M)
    np.testing.assert_allclose(tracks[0].position_m, offline.x[-1, :2], rtol=1e-9, atol=1e-12)
    plain = filter_trajectory(t, z, model, settings=replace(s, q_bank_evidence_after=0), nominal_sigma_m=SIGMA_M)
    assert not np.allclose(plain.x[-1], offline.x[-1], rtol=0, atol=1e-9)  # the setting changes the estimate


@pytest.mark.parametrize("bad", [-1, 2.5, True])
def test_a_bad_evidence_count_raises(bad):
    with pytest.raises((ValueError, TypeError), match="q_bank_evidence_after"):
        TrackerSettings(adaptive_q="bank", q_bank_evidence_after=bad)


def test_early_updates_can_still_weigh_the_noise_colour():
    """``q_bank_early_evidence="colour"``: through the first N updates each correlation's members move together
    (their weights over q within it stay the prior's) while the correlations' shares move with the data."""
    t = 0.1 * np.arange(30)
    z = np.column_stack([0.8 * t, 1.0 - 0.3 * t]) + ar1_noise(len(t), -0.4, SIGMA_M, 5)
    s = TrackerSettings(adaptive_q="bank", q_bank_noise_correlations=(-0.4, 0.0, 0.6), q_bank_prior_decades=2.0,
                        q_bank_evidence_after=40, q_bank_early_evidence="colour")  # fmt: skip
    tracker = EkfTracker(s)
    prior = bank_log_prior(s)
    for k in range(len(t)):
        tracker.step(EstimatorInput(float(t[k]), z[k][None], np.zeros(2), SIGMA_M))
    slot = tracker._order[0]
    log_w, phis = tracker._log_w[slot], tracker._bank_phi
    for phi in (-0.4, 0.0, 0.6):  # within a correlation: the prior's ratios
        m = phis == phi
        np.testing.assert_allclose(log_w[m] - log_w[m].max(), prior[m] - prior[m].max(), rtol=0, atol=1e-9)
    w = np.exp(log_w - log_w.max())
    share = {phi: w[phis == phi].sum() / w.sum() for phi in (-0.4, 0.0, 0.6)}
    assert share[-0.4] > np.exp(prior[phis == -0.4]).sum()  # the blue set gained on blue noise
    with pytest.raises(ValueError, match="q_bank_early_evidence"):
        TrackerSettings(adaptive_q="bank", q_bank_early_evidence="q")
