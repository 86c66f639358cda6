"""The IMM filter (estimation.imm): models, Jacobian, mode switching, R plumbing and the mixture prediction.

Margins measured on the data below: on a circle of radius 3 m at 1 m/s (white noise sigma 0.1 m, 20 s) the IMM's
RMSE is 11-12 % below the CV Kalman filter's (seeds 4-6); on a target standing still for the last 10 s the
stationary mode holds a probability of about 0.92 there, and about 0.006 while it moves.
"""

import math

import numpy as np
import pytest

from estimation import imm
from estimation.r_estimators import FixedR, OracleR
from estimation.tracker import FilterResult, TrackerSettings, filter_trajectory

DT_S = 0.1


@pytest.mark.parametrize("omega", [0.7, -1.3, 1e-6, 0.0])
def test_ct_jacobian_matches_finite_differences(omega):
    x = np.array([1.0, -2.0, 0.8, -0.4, omega])
    _, f = imm.ct_motion_and_jacobian(x, 0.4)
    num = np.empty((5, 5))
    for j in range(5):
        h = np.zeros(5)
        h[j] = 1e-6
        num[:, j] = (imm.ct_motion_and_jacobian(x + h, 0.4)[0] - imm.ct_motion_and_jacobian(x - h, 0.4)[0]) / 2e-6
    assert np.allclose(f, num, atol=1e-6)


def test_ct_closes_a_circle_and_matches_cv_without_turning():
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.5])  # 1 m/s, 0.5 rad/s: radius 2 m, period 4 pi s
    for _ in range(100):
        x = imm.ct_motion_and_jacobian(x, 4.0 * math.pi / 100)[0]
    assert np.allclose(x[:4], [0.0, 0.0, 1.0, 0.0], atol=1e-9)
    straight = np.array([1.0, 2.0, 0.3, -0.2, 0.0])
    assert np.allclose(imm.ct_motion_and_jacobian(straight, 0.5)[0], imm.cv_transition(0.5) @ straight)


def test_transition_matrix_is_a_markov_matrix_of_the_switch_rate():
    settings = imm.ImmSettings(switch_rate_per_s=0.5)
    m = imm.transition_matrix(0.4, settings)
    assert np.allclose(m.sum(axis=0), 1.0) and np.allclose(np.diag(m), math.exp(-0.2))
    two_steps = imm.transition_matrix(0.2, settings)
    assert two_steps[0, 0] > m[0, 0]  # a shorter step leaves the mode less often


def _circle(n: int, seed: int = 4):
    times = DT_S * np.arange(n)
    truth = 3.0 * np.stack([np.cos(times / 3.0), np.sin(times / 3.0)], axis=1)
    z = truth + 0.1 * np.random.default_rng(seed).standard_normal(truth.shape)
    return times, truth, z


def _rmse(truth, result) -> float:
    return float(np.sqrt(np.nanmean(np.sum((result.x[:, :2] - truth) ** 2, axis=1))))


def test_result_is_a_filter_result_and_follows_a_turn_better_than_cv():
    times, truth, z = _circle(200)
    z[50:53] = np.nan  # missing measurements are predicted across
    z[0] = np.nan  # the filter starts at the first finite measurement
    out = imm.filter_trajectory_imm(times, z, FixedR(), nominal_sigma_m=0.1, snapshot_steps=(100,))
    assert isinstance(out, FilterResult) and out.model == "imm" and out.x.shape == (200, 4)
    assert np.all(np.isnan(out.x[0])) and np.all(np.isfinite(out.x[1:]))
    assert not out.updated[51] and out.updated[60] and np.isnan(out.R[51]).all()
    assert np.allclose(out.R[60], 0.01 * np.eye(2))
    assert np.allclose(out.mode_probabilities[1:].sum(axis=1), 1.0) and set(out.snapshots) == {100}
    cv = filter_trajectory(times, z, "cv", FixedR(), TrackerSettings(), nominal_sigma_m=0.1)
    assert _rmse(truth, out) < 0.95 * _rmse(truth, cv), "IMM not 5 % below the CV KF on a circle (measured 11 %)"


def test_stationary_mode_takes_over_when_the_target_stops():
    times = DT_S * np.arange(200)
    truth = np.stack([np.minimum(times, 10.0) * 0.8, np.zeros_like(times)], axis=1)
    z = truth + 0.05 * np.random.default_rng(1).standard_normal(truth.shape)
    out = imm.filter_trajectory_imm(times, z, FixedR(), nominal_sigma_m=0.05)
    stationary = imm.MODES.index("stationary")
    assert np.mean(out.mode_probabilities[150:, stationary]) > 0.8
    assert np.mean(out.mode_probabilities[60:95, stationary]) < 0.05


def test_any_r_estimator_sets_r():
    times, _, z = _circle(40)
    out = imm.filter_trajectory_imm(times, z, OracleR(), nominal_sigma_m=0.5, true_sigma_m=0.1)
    assert np.allclose(out.R[1:], 0.01 * np.eye(2))
    assert np.allclose(out.S[1:, :2, :2] - out.R[1:], np.transpose(out.S[1:] - out.R[1:], (0, 2, 1)))


def test_predict_path_of_the_mixture():
    settings = imm.ImmSettings()
    xs = np.array([[0.0, 0.0, 1.0, 0.5, 0.0], [0.0, 0.0, 1.0, 0.5, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    ps = np.stack([0.01 * np.eye(5)] * 3)
    lead = np.array([0.5, 1.0, 2.0])
    only_cv = imm.ImmSnapshot(0.0, xs, ps, np.array([1.0, 0.0, 0.0]), settings)
    means, covs = imm.predict_path(only_cv, lead)
    assert np.allclose(means, lead[:, None] * np.array([1.0, 0.5]))
    f, q = imm.cv_transition(2.0), imm.process_noise("cv", 2.0, settings)
    assert np.allclose(covs[-1], (f @ ps[0] @ f.T + q)[:2, :2])  # the lead times chain to the same 2 s prediction
    half = imm.ImmSnapshot(0.0, xs, ps, np.array([0.5, 0.0, 0.5]), settings)
    means, covs = imm.predict_path(half, lead)
    assert np.allclose(means, 0.5 * lead[:, None] * np.array([1.0, 0.5]))
    spread = np.outer([1.0, 0.5], [1.0, 0.5]) * (lead[-1] / 2) ** 2  # (m_j - m)(m_j - m)^T, the same for both
    p_cv = (f @ ps[0] @ f.T + q)[:2, :2]
    p_st = (
        ps[2][:2, :2]
        + sum(  # the position only takes its random walk
            imm.process_noise("stationary", d, settings)[:2, :2] for d in (0.5, 0.5, 1.0)
        )
    )
    assert np.allclose(covs[-1], 0.5 * (p_cv + spread) + 0.5 * (p_st + spread))
