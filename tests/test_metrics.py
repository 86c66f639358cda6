"""Metrics: hand-computed error integrals, KF consistency inside its chi-square bounds, PCRB = steady-state KF."""

import json

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are
from scipy.stats import chi2

from estimation import metrics
from estimation.models import H_CV, cv_process_noise, cv_transition
from estimation.r_estimators import make_r_estimator
from estimation.tracker import TrackerSettings, filter_trajectory


def test_error_integrals_match_hand_computed_values():
    times = np.array([0.0, 1.0, 2.0, 4.0])
    truth = np.zeros((4, 2))
    est = np.array([[0.6, 0.8], [0.0, 2.0], [0.0, 0.0], [-1.0, 0.0]])  # e = 1, 2, 0, 1
    e = metrics.position_errors(truth, est)
    np.testing.assert_allclose(e, [1.0, 2.0, 0.0, 1.0])
    # ISE = (1 + 4)/2 * 1 + (4 + 0)/2 * 1 + (0 + 1)/2 * 2 = 5.5; IAE = 1.5 + 1 + 1 = 3.5
    assert metrics.integral_squared_error(times, e) == pytest.approx(5.5)
    assert metrics.integral_absolute_error(times, e) == pytest.approx(3.5)
    assert metrics.mean_absolute_error(e) == pytest.approx(1.0)
    assert metrics.root_mean_square_error(e) == pytest.approx(np.sqrt(6 / 4))
    out = metrics.tracking_metrics(times, truth, est)
    assert out == pytest.approx({"ise": 5.5, "iae": 3.5, "mae": 1.0, "rmse": np.sqrt(1.5), "max_error": 2.0, "n": 4.0})


def test_tracking_metrics_skip_nan_rows_and_are_json_friendly():
    times = np.arange(5.0)
    truth = np.zeros((5, 2))
    est = np.array([[np.nan, np.nan], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    p = np.broadcast_to(np.eye(4), (5, 4, 4)).copy()
    y = np.ones((5, 2))
    s = np.broadcast_to(2 * np.eye(2), (5, 2, 2)).copy()
    out = metrics.tracking_metrics(
        times, truth, est, est_P=p, truth_v=np.zeros((5, 2)), est_v=np.zeros((5, 2)), innovation=y, S=s,
        pcrb_bound_m=np.full(5, 0.5),
    )  # fmt: skip
    json.dumps(out)
    assert all(isinstance(v, float) for v in out.values())
    assert out["n"] == 4 and out["ise"] == pytest.approx(3.0) and out["mae"] == pytest.approx(1.0)
    assert out["nees_pos_mean"] == pytest.approx(1.0) and out["nees_full_mean"] == pytest.approx(1.0)
    assert out["nis_mean"] == pytest.approx(1.0) and out["nis_n"] == 5
    assert out["rmse_over_pcrb"] == pytest.approx(2.0)


def test_chi2_bounds():
    lo, hi = metrics.chi2_average_bounds(dof=2, n_samples=50)
    assert lo == pytest.approx(chi2.ppf(0.025, 100) / 50) and hi == pytest.approx(chi2.ppf(0.975, 100) / 50)
    assert lo < 2 < hi


def simulate_cv_runs(n_runs, n_steps, dt, q, sigma, v0, seed):
    """Monte Carlo of the linear-Gaussian CV model the filter assumes (initial velocity from its prior)."""
    rng = np.random.default_rng(seed)
    f = cv_transition(dt)
    chol = np.linalg.cholesky(cv_process_noise(dt, q))
    runs = []
    for _ in range(n_runs):
        x = np.concatenate([rng.uniform(-5, 5, 2), v0 * rng.standard_normal(2)])
        states = [x]
        for _ in range(n_steps - 1):
            x = f @ x + chol @ rng.standard_normal(4)
            states.append(x)
        states = np.array(states)
        z = states[:, :2] + sigma * rng.standard_normal((n_steps, 2))
        runs.append((states, z))
    return runs


def test_anees_of_a_correctly_tuned_kf_lies_inside_its_bounds():
    n_runs, n_steps, dt, q, sigma, v0 = 60, 80, 0.1, 0.5, 0.1, 1.0
    times = dt * np.arange(n_steps)
    s = TrackerSettings(accel_psd_m2ps3=q, init_speed_sigma_mps=v0)
    nees_pos, nees_full, nis = [], [], []
    for states, z in simulate_cv_runs(n_runs, n_steps, dt, q, sigma, v0, seed=11):
        res = filter_trajectory(times, z, "cv", make_r_estimator("fixed"), s, nominal_sigma_m=sigma)
        err = res.x - states
        nees_pos.append(metrics.normalized_squared_error(err[:, :2], res.P[:, :2, :2]))
        nees_full.append(metrics.normalized_squared_error(err, res.P))
        nis.append(metrics.normalized_squared_error(res.innovation[1:], res.S[1:]))
    nees_pos, nees_full, nis = np.array(nees_pos), np.array(nees_full), np.array(nis)
    # per time step, over the runs: ANEES inside the 95 % bounds for N = n_runs samples at (nearly) every step
    for values, dof in ((nees_pos, 2), (nees_full, 4), (nis, 2)):
        lo, hi = metrics.chi2_average_bounds(dof, n_runs)
        per_step = values.mean(axis=0)
        assert np.mean((lo <= per_step) & (per_step <= hi)) >= 0.9
        final = metrics.average_consistency(values[:, -1], dof)
        assert final["inside"] == 1.0, final
    # and the grand mean is close to the dof
    assert nees_pos.mean() == pytest.approx(2.0, rel=0.1)
    assert nees_full.mean() == pytest.approx(4.0, rel=0.1)


def test_pcrb_equals_the_steady_state_kf_covariance():
    dt, q, sigma = 0.1, 0.5, 0.1
    r = sigma**2 * np.eye(2)
    f, qm = cv_transition(dt), cv_process_noise(dt, q)
    p_prior = solve_discrete_are(f.T, H_CV.T, qm, r)  # steady-state prior covariance (independent computation)
    p_post = p_prior - p_prior @ H_CV.T @ np.linalg.solve(H_CV @ p_prior @ H_CV.T + r, H_CV @ p_prior)
    times = dt * np.arange(400)
    bound = metrics.pcrb_information(times, q, r, np.diag([sigma**2, sigma**2, 1.0, 1.0]))
    np.testing.assert_allclose(bound[-1], p_post, rtol=1e-8, atol=1e-12)
    rmse_bound = metrics.pcrb_position_rmse(times, q, r, np.diag([sigma**2, sigma**2, 1.0, 1.0]))
    assert rmse_bound[-1] == pytest.approx(np.sqrt(p_post[0, 0] + p_post[1, 1]))
    assert np.all(rmse_bound[1:] < rmse_bound[0])  # information accumulates after the first measurement


def test_pcrb_equals_the_kf_covariance_step_by_step_with_gaps():
    dt, q, sigma, v0 = 0.1, 0.5, 0.1, 1.0
    times = dt * np.arange(60)
    z = np.column_stack([times, 0.5 * times])
    z[[10, 11, 40]] = np.nan
    s = TrackerSettings(accel_psd_m2ps3=q, init_speed_sigma_mps=v0)
    res = filter_trajectory(times, z, "cv", make_r_estimator("fixed"), s, nominal_sigma_m=sigma)
    bound = metrics.pcrb_information(
        times, q, sigma**2 * np.eye(2), np.diag([sigma**2, sigma**2, v0**2, v0**2]), measured=res.updated | (times == 0)
    )
    np.testing.assert_allclose(bound, res.P, rtol=1e-8, atol=1e-12)
