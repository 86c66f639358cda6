"""The shared estimator interfaces: constant-velocity prediction against repeated one-step predictions."""

import numpy as np
import pytest

from estimation.interfaces import (
    EstimatorInput,
    GroundTruthEstimator,
    ObstacleTruth,
    TrackEstimate,
    constant_velocity_prediction,
)


@pytest.mark.parametrize("q", [0.0, 0.3])
def test_closed_form_prediction_equals_repeated_steps(q):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    p0 = a @ a.T + np.eye(4)
    track = TrackEstimate(3, np.array([1.0, 2.0]), np.array([0.5, -0.2]), p0)
    dt, k = 0.1, 12
    out = constant_velocity_prediction(track, k, dt, t_s=5.0, accel_psd=q)
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    qd = q * np.array([[dt**3 / 3, 0, dt**2 / 2, 0], [0, dt**3 / 3, 0, dt**2 / 2],
                       [dt**2 / 2, 0, dt, 0], [0, dt**2 / 2, 0, dt]])  # fmt: skip
    x, p = np.array([1.0, 2.0, 0.5, -0.2]), p0
    for i in range(k):
        x, p = f @ x, f @ p @ f.T + qd
        np.testing.assert_allclose(out.means_m[i], x[:2])
        np.testing.assert_allclose(out.covariances[i], p[:2, :2], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(out.times_s, 5.0 + dt * np.arange(1, k + 1))
    with pytest.raises(ValueError):
        constant_velocity_prediction(track, 0, dt, 0.0)


def test_ground_truth_estimator_copies_truth_and_needs_it():
    truth = ObstacleTruth(np.array([0, 1]), np.array([[1.0, 1.0], [2.0, 3.0]]), np.zeros((2, 2)), np.array([0.3, 0.4]))
    est = GroundTruthEstimator()
    tracks = est.step(EstimatorInput(0.0, np.zeros((0, 2)), np.zeros(2), 0.05, truth=truth))
    assert [t.truth_id for t in tracks] == [0, 1]
    np.testing.assert_array_equal(tracks[1].position_m, [2.0, 3.0])
    assert tracks[1].radius_m == 0.4
    with pytest.raises(ValueError, match="truth"):
        est.step(EstimatorInput(0.0, np.zeros((0, 2)), np.zeros(2), 0.05))
