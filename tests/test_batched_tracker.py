"""The stacked-slot EkfTracker: batched R estimates equal one estimator per track; slots are reused and grown."""

import numpy as np
import pytest

import estimation.sdae_r  # noqa: F401 - registers the network R estimators
from estimation.interfaces import EstimatorInput
from estimation.r_base import PerTrackBatch
from estimation.r_estimators import make_r_estimator
from estimation.tracker import EkfTracker, TrackerSettings

DT_S = 0.1


class _NoTwin:
    """A per-track estimator whose batched twin is hidden (the tracker falls back to one instance per track)."""

    def __init__(self, name):
        self.inner = make_r_estimator(name)
        self.name = name

    def reset(self):
        self.inner.reset()

    def estimate(self, ctx):
        return self.inner.estimate(ctx)

    def feedback(self, ctx, residual, p_post):
        self.inner.feedback(ctx, residual, p_post)

    def batched(self):
        return None


def crowd(n_ticks=90, seed=0):
    """Obstacles that come and go: 12 lanes, each present for its own window of ticks, some detections missed."""
    rng = np.random.default_rng(seed)
    p0 = np.column_stack([rng.uniform(-4, 4, 12), 2.5 * np.arange(12)])
    vel = np.column_stack([rng.uniform(-1, 1, 12), rng.uniform(-0.1, 0.1, 12)])
    start, stop = rng.integers(0, 40, 12), rng.integers(50, n_ticks + 20, 12)
    ticks = []
    for k in range(n_ticks):
        t = k * DT_S
        on = (start <= k) & (k < stop) & (rng.random(12) > 0.1)
        det = (p0 + t * vel)[on] + 0.05 * rng.standard_normal((int(on.sum()), 2))
        ticks.append(EstimatorInput(t, det[rng.permutation(len(det))], np.zeros(2), 0.05, None, 0.05))
    return ticks


def run(tracker, ticks):
    """Per tick: (ids, positions, covariances, R) of the confirmed tracks."""
    out = []
    for tick in ticks:
        est = tracker.step(tick)
        out.append(([e.track_id for e in est], np.array([e.position_m for e in est]).reshape(-1, 2),
                    np.array([e.covariance for e in est]).reshape(-1, 4, 4),
                    np.array([e.measurement_cov for e in est]).reshape(-1, 2, 2)))  # fmt: skip
    return out


@pytest.mark.parametrize("name", ["sdae", "innovation", "sage-husa", "vb"])
@pytest.mark.parametrize("model", ["cv", "unicycle"])
def test_batched_r_equals_one_estimator_per_track(name, model):
    ticks = crowd()
    s = TrackerSettings(motion_model=model)
    batched = EkfTracker(s, lambda: make_r_estimator(name))
    looped = EkfTracker(s, lambda: _NoTwin(name))
    assert isinstance(looped.r_batch, PerTrackBatch) and not isinstance(batched.r_batch, PerTrackBatch)
    a, b = run(batched, ticks), run(looped, ticks)
    confirmed = 0
    for (ids_a, *arrays_a), (ids_b, *arrays_b) in zip(a, b, strict=True):
        assert ids_a == ids_b
        confirmed += len(ids_a)
        for x, y in zip(arrays_a, arrays_b, strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-7, atol=1e-12)
    assert confirmed > 500


def test_slots_grow_and_are_reused_with_stable_ids():
    ticks = crowd(n_ticks=120, seed=3)
    tracker = EkfTracker(TrackerSettings(), lambda: make_r_estimator("sdae"))
    tracker.reset(capacity=2)  # every birth past the second grows the arrays
    seen_ids, lengths = set(), []
    for tick in ticks:
        est = tracker.step(tick)
        ids = [e.track_id for e in est]
        assert len(ids) == len(set(ids))
        seen_ids.update(ids)
        lengths.append(len(est))
        assert tracker.r_batch.n_tracks == len(tracker.x) >= len(tracker.tracks)
    assert max(lengths) >= 8 and lengths[-1] < max(lengths)  # tracks came and went
    assert len(tracker.x) < 4 * max(lengths)  # deleted tracks' slots were reused, not appended forever
    assert sorted(seen_ids) == list(range(len(seen_ids)))


def test_tracks_snapshots_and_reset():
    tracker = EkfTracker(TrackerSettings(confirm_hits=2, confirm_window=3))
    tracker.step(EstimatorInput(0.0, np.array([[1.0, 2.0]]), np.zeros(2), 0.1, None, None))
    (tentative,) = tracker.tracks
    assert not tentative.confirmed and tentative.hits == (True,) and tentative.model == "cv"
    np.testing.assert_allclose(tentative.x, [1.0, 2.0, 0.0, 0.0])
    tracker.step(EstimatorInput(0.1, np.array([[1.0, 2.0]]), np.zeros(2), 0.1, None, None))
    (track,) = tracker.tracks
    assert track.confirmed and track.track_id == 0 and track.last_update_s == 0.1
    tracker.reset()
    assert tracker.tracks == [] and tracker.step(EstimatorInput(0.2, np.zeros((0, 2)), np.zeros(2), 0.1)) == []
