"""One contract for every registered estimator (Stone Soup style): the same ticks, the same checks.

The situation: three obstacles on straight lines, well apart, detected every 0.1 s with N(0, 0.02^2) noise per axis
from a robot at the origin. Every tick carries the truth with its future, as the episode loop's ticks do
(``sim/episode.py``), so the ground-truth estimators run here too; trackers must not depend on it.

Step before reset: unlike a planner (whose step before reset raises), a new estimator is already in its reset state.
:class:`estimation.interfaces.ObstacleEstimator` does not ask for ``reset`` before ``step``, the EKF tracker resets in
its constructor and the predictors start empty, so the contract pins that a new estimator's first episode equals one
after ``reset``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimation.interfaces import EstimatorInput, ObstacleTruth, PredictedPath, TrackEstimate
from estimation.registry import estimator_names, make_estimator

DT_S = 0.1  # control period [s]
SIGMA_M = 0.02  # detection noise per axis [m]
N_TICKS = 25  # ticks of one test episode
HORIZON_STEPS = 10  # prediction horizon [steps of DT_S] (1 s)
START_M = np.array([[2.0, 2.0], [-2.0, 3.0], [4.0, -3.0]])  # true centres at t = 0 [m]
VELOCITY_MPS = np.array([[0.5, 0.0], [0.0, -0.4], [-0.3, 0.3]])  # true velocities [m/s]
RADIUS_M = 0.3  # true obstacle radius [m]
ORIGIN_M = np.zeros(2)  # robot position [m]
#: estimators that read the truth by design: they need it, and only they may depend on it
NEEDS_TRUTH = {"ground-truth", "ground-truth-future"}

POSITION_TOL_M = 0.15  # largest position error of a track from FIRST_CHECKED_TICK on (measured: 0.08 m, sdae-paper) [m]
# raw-cv differences two detections: velocity sigma sqrt(2) SIGMA_M / DT_S = 0.28 m/s per axis (measured 0.62 m/s)
VELOCITY_TOL_MPS = 1.0  # largest velocity error of a track after N_TICKS [m/s]
PREDICTION_TOL_M = 1.2  # largest error of the prediction HORIZON_STEPS ahead (measured 0.63 m, raw-cv) [m]
# an error must lie within COVER_SIGMAS sqrt(trace P) + COVER_FLOOR_M of its own covariance (measured: 1.9 sigmas)
COVER_SIGMAS = 4.0
COVER_FLOOR_M = 0.01  # [m] (half a detection sigma: a covariance of ~0 claims ~0 error)
FIRST_CHECKED_TICK = 5  # every estimator reports each obstacle by then (the EKF confirms on its 3rd hit) [ticks]
CLUTTER_M = np.array([6.0, 0.0])  # a one-off false detection, 3.5 m or more from every obstacle [m]
DROP_WITHIN_S = 2.0  # a track of an obstacle no longer seen is dropped within this time [s] (EKF: 1 s)
PSD_TOL = 1e-9  # smallest eigenvalue allowed, relative to the largest


# ---------------------------------------------------------------------------------------------------------
# The ticks
# ---------------------------------------------------------------------------------------------------------


def _true_positions(times_s: np.ndarray) -> np.ndarray:
    """(K, 3, 2) true centres at ``times_s`` (K,) [m]."""
    return START_M[None] + np.asarray(times_s, dtype=float).reshape(-1)[:, None, None] * VELOCITY_MPS[None]


def _truth(t_s: float) -> ObstacleTruth:
    """The truth at ``t_s`` with the future of the straight lines, as the episode loop gives it."""
    return ObstacleTruth(np.arange(3), _true_positions(t_s)[0], VELOCITY_MPS.copy(), np.full(3, RADIUS_M),
                         future_positions=_true_positions)  # fmt: skip


def _ticks(seed: int, n_ticks: int = N_TICKS) -> list[EstimatorInput]:
    """``n_ticks`` ticks of noisy detections of every obstacle, the noise from ``seed``."""
    rng = np.random.default_rng(seed)
    ticks = []
    for k in range(n_ticks):
        t = k * DT_S
        dets = _true_positions(t)[0] + SIGMA_M * rng.standard_normal((3, 2))
        ticks.append(EstimatorInput(t, dets, ORIGIN_M.copy(), SIGMA_M, truth=_truth(t), true_sigma_m=SIGMA_M))
    return ticks


def _odd(tick: EstimatorInput, kind: str) -> EstimatorInput:
    """``tick`` spoilt in one way: no detections, a NaN or inf row, no (or a NaN) robot position."""
    dets = tick.detections_m
    spoilt = {
        "no detections": {"detections_m": np.zeros((0, 2))},
        "NaN row": {"detections_m": np.vstack([dets[:1], [[np.nan, 1.0]], dets[1:]])},
        "inf row": {"detections_m": np.vstack([[[np.inf, -np.inf]], dets])},
        "no robot position": {"robot_xy_m": None},
        "NaN robot position": {"robot_xy_m": np.full(2, np.nan)},
    }
    return dataclasses.replace(tick, **spoilt[kind])


def _run(est, ticks: list[EstimatorInput]) -> list[tuple[list[TrackEstimate], list[PredictedPath]]]:
    """Step ``est`` through ``ticks`` (no reset here); per tick its tracks and their predicted paths."""
    out = []
    for tick in ticks:
        tracks = est.step(tick)
        out.append((tracks, est.predict_paths(tracks, HORIZON_STEPS, DT_S, tick.t_s)))
    return out


def _numbers(history) -> tuple[list, np.ndarray]:
    """Every id and every number of a run's outputs (None as NaN), for exact comparisons."""
    ids, values = [], []
    for tracks, paths in history:
        ids.append([(tr.track_id, tr.truth_id) for tr in tracks] + [p.track_id for p in paths])
        for tr in tracks:
            r = np.full((2, 2), np.nan) if tr.measurement_cov is None else tr.measurement_cov
            values += [tr.position_m, tr.velocity_mps, tr.covariance, r, [tr.radius_m]]
        for p in paths:
            values += [p.times_s, p.means_m, p.covariances, [p.radius_m]]
    return ids, np.concatenate([np.asarray(v, dtype=float).ravel() for v in values] or [np.zeros(0)])


def _assert_same(first, second) -> None:
    """Two runs gave the same ids and bit-identical numbers."""
    ids_a, values_a = _numbers(first)
    ids_b, values_b = _numbers(second)
    assert ids_a == ids_b
    np.testing.assert_array_equal(values_a, values_b)


# ---------------------------------------------------------------------------------------------------------
# The checks
# ---------------------------------------------------------------------------------------------------------


def _assert_covariance(cov: np.ndarray, shape: tuple[int, ...]) -> None:
    """``cov`` has ``shape`` (..., n, n), is finite, symmetric and positive semidefinite."""
    cov = np.asarray(cov, dtype=float)
    assert cov.shape == shape, cov.shape
    assert np.all(np.isfinite(cov))
    scale = max(float(np.abs(cov).max(initial=0.0)), 1e-12)
    np.testing.assert_allclose(cov, cov.swapaxes(-1, -2), rtol=0, atol=1e-9 * scale)
    assert np.linalg.eigvalsh(0.5 * (cov + cov.swapaxes(-1, -2))).min() >= -PSD_TOL * scale


def _check_tracks(tracks: list[TrackEstimate]) -> None:
    """Well-formed tracks: unique ids, finite (2,) position and velocity, (4, 4) covariance, optional (2, 2) R."""
    assert isinstance(tracks, list)
    assert len({tr.track_id for tr in tracks}) == len(tracks)
    for tr in tracks:
        assert isinstance(tr, TrackEstimate)
        for vec in (tr.position_m, tr.velocity_mps):
            assert np.shape(vec) == (2,) and np.all(np.isfinite(vec))
        _assert_covariance(tr.covariance, (4, 4))
        if tr.measurement_cov is not None:
            _assert_covariance(tr.measurement_cov, (2, 2))
        assert np.isfinite(tr.radius_m) and tr.radius_m > 0


def _check_paths(paths: list[PredictedPath], tracks: list[TrackEstimate], t_s: float, steps: int) -> None:
    """One path per track, in track order: times t_s + k dt (k = 1..steps), finite means, covariances PSD."""
    assert [p.track_id for p in paths] == [tr.track_id for tr in tracks]
    for p, tr in zip(paths, tracks, strict=True):
        assert isinstance(p, PredictedPath)
        times = np.asarray(p.times_s, dtype=float)
        assert times.shape == (steps,)
        assert times[0] > t_s and np.all(np.diff(times) > 0)
        np.testing.assert_allclose(times, t_s + DT_S * np.arange(1, steps + 1), rtol=0, atol=1e-9)
        assert np.shape(p.means_m) == (steps, 2) and np.all(np.isfinite(p.means_m))
        _assert_covariance(p.covariances, (steps, 2, 2))
        assert p.radius_m == tr.radius_m


def _check_history(history, ticks: list[EstimatorInput]) -> None:
    """Every tick of a run gave well-formed tracks and paths."""
    for (tracks, paths), tick in zip(history, ticks, strict=True):
        _check_tracks(tracks)
        _check_paths(paths, tracks, tick.t_s, HORIZON_STEPS)


def _nearest(tracks: list[TrackEstimate], t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per true obstacle, the index of the nearest track and its distance [m]."""
    pos = np.array([tr.position_m for tr in tracks]).reshape(-1, 2)
    dist = np.linalg.norm(pos[None, :, :] - _true_positions(t_s)[0][:, None, :], axis=2)  # (obstacles, tracks)
    return dist.argmin(axis=1), dist.min(axis=1)


def _assert_covered(error_m: float, cov: np.ndarray) -> None:
    """An error within COVER_SIGMAS of the spread its covariance claims (plus a floor)."""
    assert error_m <= COVER_FLOOR_M + COVER_SIGMAS * np.sqrt(np.trace(cov)), (error_m, cov)


def _assert_one_track_per_obstacle(tracks: list[TrackEstimate], t_s: float) -> np.ndarray:
    """Exactly one track near each obstacle (within POSITION_TOL_M); returns the track index per obstacle."""
    nearest, dist = _nearest(tracks, t_s)
    assert len(tracks) == 3 and sorted(nearest.tolist()) == [0, 1, 2], (t_s, [tr.position_m for tr in tracks])
    assert np.all(dist <= POSITION_TOL_M), (t_s, dist)
    return nearest


def _assert_follows_the_truth(tracks: list[TrackEstimate], t_s: float) -> None:
    """One track per obstacle, near it in position and velocity, its error within its covariance."""
    nearest = _assert_one_track_per_obstacle(tracks, t_s)
    for obstacle, k in enumerate(nearest):
        tr = tracks[k]
        _assert_covered(float(np.linalg.norm(tr.position_m - _true_positions(t_s)[0, obstacle])), tr.covariance[:2, :2])
        assert np.linalg.norm(tr.velocity_mps - VELOCITY_MPS[obstacle]) <= VELOCITY_TOL_MPS


# ---------------------------------------------------------------------------------------------------------
# The contract
# ---------------------------------------------------------------------------------------------------------


@pytest.fixture(params=estimator_names())
def name(request) -> str:
    return request.param


def test_the_name_says_which_estimator_runs(name):
    """``name`` is the registered name (a tracker: ``ekf-<name>``), so an episode's outputs say what ran."""
    assert make_estimator(name).name in (name, f"ekf-{name}")


def test_step_before_reset_acts_as_after_reset(name):
    """A new estimator is in its reset state (see the module docstring): the same episode with or without reset."""
    ticks = _ticks(seed=0, n_ticks=12)
    fresh = _run(make_estimator(name), ticks)
    est = make_estimator(name)
    est.reset()
    _assert_same(fresh, _run(est, ticks))


def test_tracks_follow_targets_on_straight_lines(name):
    est = make_estimator(name)
    est.reset()
    ticks = _ticks(seed=0)
    history = _run(est, ticks)
    _check_history(history, ticks)
    _assert_follows_the_truth(history[-1][0], ticks[-1].t_s)


def test_one_track_per_obstacle_on_every_tick_with_stable_ids(name):
    """From FIRST_CHECKED_TICK on, each obstacle has exactly one track near it, and it keeps its id."""
    est = make_estimator(name)
    est.reset()
    ticks = _ticks(seed=0)
    ids = set()
    for tick, (tracks, _) in list(zip(ticks, _run(est, ticks), strict=True))[FIRST_CHECKED_TICK:]:
        nearest = _assert_one_track_per_obstacle(tracks, tick.t_s)
        ids.add(tuple(tracks[k].track_id for k in nearest))
    assert len(ids) == 1, ids


def test_predicted_paths_reach_the_true_future(name):
    est = make_estimator(name)
    est.reset()
    ticks = _ticks(seed=0)
    tracks, paths = _run(est, ticks)[-1]
    t = ticks[-1].t_s
    future = _true_positions([t + HORIZON_STEPS * DT_S])[0]
    for obstacle, k in enumerate(_nearest(tracks, t)[0]):
        error = float(np.linalg.norm(paths[k].means_m[-1] - future[obstacle]))
        assert error <= PREDICTION_TOL_M, (obstacle, error)
        _assert_covered(error, paths[k].covariances[-1])
    one = est.predict_paths(tracks, 1, DT_S, t)
    _check_paths(one, tracks, t, 1)
    np.testing.assert_allclose([p.means_m[0] for p in one], [p.means_m[0] for p in paths], rtol=0, atol=1e-9)
    assert est.predict_paths([], HORIZON_STEPS, DT_S, t) == []


def test_a_horizon_below_one_step_is_an_error(name):
    est = make_estimator(name)
    est.reset()
    tracks = _run(est, _ticks(seed=0, n_ticks=8))[-1][0]
    assert tracks
    with pytest.raises(ValueError, match="horizon_steps"):
        est.predict_paths(tracks, 0, DT_S, 0.7)


@pytest.mark.parametrize("kind", ["no detections", "NaN row", "inf row", "no robot position", "NaN robot position"])
def test_odd_ticks_give_finite_output(name, kind):
    """Five spoilt ticks amid good ones: no exception, well-formed output; where the detections stay, good tracks."""
    est = make_estimator(name)
    est.reset()
    ticks = _ticks(seed=0)
    ticks[15:20] = [_odd(tick, kind) for tick in ticks[15:20]]
    history = _run(est, ticks)
    _check_history(history, ticks)
    if kind != "no detections":  # the real detections are all there: the tracks are as good as ever
        _assert_follows_the_truth(history[-1][0], ticks[-1].t_s)


def test_a_one_off_clutter_detection_never_becomes_a_track(name):
    """One stray detection far from every obstacle: no track is ever reported near it."""
    est = make_estimator(name)
    est.reset()
    ticks = _ticks(seed=0)
    ticks[10] = dataclasses.replace(ticks[10], detections_m=np.vstack([ticks[10].detections_m, CLUTTER_M]))
    history = _run(est, ticks)
    _check_history(history, ticks)
    for tracks, _ in history:
        assert all(np.linalg.norm(tr.position_m - CLUTTER_M) > 1.0 for tr in tracks)


def test_tracks_of_vanished_obstacles_are_dropped(name):
    """After the obstacles leave (no detections, no truth), every track is gone within DROP_WITHIN_S."""
    est = make_estimator(name)
    est.reset()
    gone = ObstacleTruth(np.zeros(0, dtype=int), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
                         future_positions=lambda times_s: np.zeros((np.size(times_s), 0, 2)))  # fmt: skip
    ticks = _ticks(seed=0, n_ticks=11 + round(DROP_WITHIN_S / DT_S))
    ticks[10:] = [dataclasses.replace(tick, detections_m=np.zeros((0, 2)), truth=gone) for tick in ticks[10:]]
    history = _run(est, ticks)
    _check_history(history, ticks)
    assert len(history[9][0]) == 3
    assert history[-1] == ([], [])


def test_the_truth_steers_only_the_ground_truth_estimators(name):
    """Without the truth the trackers give the same tracks (truth ids aside); the ground-truth ones say they need it."""
    ticks = _ticks(seed=0, n_ticks=12)
    blind = [dataclasses.replace(tick, truth=None) for tick in ticks]
    est = make_estimator(name)
    est.reset()
    if name in NEEDS_TRUTH:
        with pytest.raises(ValueError, match="truth"):
            est.step(blind[0])
        return
    seen = _run(est, ticks)
    est.reset()
    unseen = _run(est, blind)
    _check_history(unseen, blind)
    assert all(tr.truth_id is None for tracks, _ in unseen for tr in tracks)
    strip = [([dataclasses.replace(tr, truth_id=None) for tr in tracks], paths) for tracks, paths in seen]
    _assert_same(strip, unseen)


def test_same_inputs_give_the_same_outputs(name):
    ticks = _ticks(seed=3)
    first, second = make_estimator(name), make_estimator(name)
    first.reset()
    second.reset()
    _assert_same(_run(first, ticks), _run(second, ticks))


def test_reset_forgets_the_previous_episode(name):
    """Episode A, reset, a different and spoilt episode B, reset, episode A again: the same numbers as the first A."""
    ticks_a = _ticks(seed=0)
    ticks_b = [_odd(tick, "NaN row") for tick in _ticks(seed=1, n_ticks=15)]
    est = make_estimator(name)
    est.reset()
    first = _run(est, ticks_a)
    est.reset()
    _run(est, ticks_b)
    est.reset()
    _assert_same(first, _run(est, ticks_a))


def _copied(item):
    """``item`` (a track or a path) with every array field copied."""
    arrays = {f.name: v.copy() for f in dataclasses.fields(item) if isinstance(v := getattr(item, f.name), np.ndarray)}
    return dataclasses.replace(item, **arrays)


def _scribble(item) -> None:
    """Overwrite every writeable array field of ``item`` (a caller may: the outputs are its own)."""
    for f in dataclasses.fields(item):
        arr = getattr(item, f.name)
        if isinstance(arr, np.ndarray) and arr.flags.writeable:
            arr[...] = 99.0


def test_outputs_and_inputs_are_not_shared_with_the_state(name):
    """Writing into the returned arrays changes nothing later; the estimator never writes into its inputs."""
    ticks = _ticks(seed=0)
    reference = _run(make_estimator(name), ticks)
    est = make_estimator(name)
    est.reset()
    history = []
    for tick in ticks:
        inputs = (tick.detections_m.copy(), tick.robot_xy_m.copy(), tick.truth.positions_m.copy())
        tracks = est.step(tick)
        paths = est.predict_paths(tracks, HORIZON_STEPS, DT_S, tick.t_s)
        for before, after in zip(inputs, (tick.detections_m, tick.robot_xy_m, tick.truth.positions_m), strict=True):
            np.testing.assert_array_equal(after, before)
        history.append(([_copied(tr) for tr in tracks], [_copied(p) for p in paths]))
        for item in tracks + paths:
            _scribble(item)
    _assert_same(reference, history)
