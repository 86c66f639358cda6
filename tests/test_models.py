"""Motion models: every Jacobian against central finite differences, plus basic properties."""

import numpy as np
import pytest

from estimation import models

EPS = 1e-6


def numerical_jacobian(fun, x, eps=EPS, angle_rows=()):
    """Central finite differences of fun at x (columns = inputs); angle outputs are differenced modulo 2 pi."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(len(x)):
        dx = np.zeros_like(x)
        dx[i] = eps
        diff = np.asarray(fun(x + dx)) - np.asarray(fun(x - dx))
        for r in angle_rows:
            diff[r] = models.wrap_angle(diff[r])
        cols.append(diff / (2 * eps))
    return np.column_stack(cols)


def random_unicycle_states(seed=0, n=12):
    rng = np.random.default_rng(seed)
    states = []
    omegas = [0.0, 1e-7, -1e-5, 3e-4, -9e-3, 1e-2, 0.7, -1.5]  # near zero, across the series threshold, large
    for k in range(n):
        omega = omegas[k] if k < len(omegas) else rng.uniform(-2, 2)
        states.append(
            np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-3.0, 3.0), rng.uniform(-2, 2), omega])
        )
    return states


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.5])
def test_unicycle_jacobian_matches_finite_differences(dt):
    for x in random_unicycle_states():
        analytic = models.unicycle_jacobian(x, dt)
        numeric = numerical_jacobian(lambda s, dt=dt: models.unicycle_motion(s, dt), x, angle_rows=(2,))
        np.testing.assert_allclose(analytic, numeric, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("dt", [0.1, 1.0])
def test_cv_transition_is_the_jacobian_of_cv_motion(dt):
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(size=4)
        np.testing.assert_allclose(models.cv_transition(dt) @ x, models.cv_motion(x, dt))
        numeric = numerical_jacobian(lambda s, dt=dt: models.cv_motion(s, dt), x)
        np.testing.assert_allclose(models.motion_jacobian("cv", x, dt), numeric, atol=1e-8)


def test_unicycle_to_cv_jacobian_matches_finite_differences():
    for x in random_unicycle_states(seed=2):
        numeric = numerical_jacobian(models.unicycle_to_cv, x)
        np.testing.assert_allclose(models.unicycle_to_cv_jacobian(x), numeric, atol=1e-7)


def test_cv_to_unicycle_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)

    def polar(x4):
        return np.array([x4[0], x4[1], np.arctan2(x4[3], x4[2]), np.hypot(x4[2], x4[3])])

    for _ in range(8):
        x4 = np.concatenate([rng.normal(size=2), rng.uniform(0.2, 2.0) * rng.choice([-1, 1], size=2)])
        numeric = numerical_jacobian(polar, x4, angle_rows=(2,))
        np.testing.assert_allclose(models.cv_to_unicycle_jacobian(x4), numeric, atol=1e-6)


def test_unicycle_motion_is_smooth_through_zero_turn_rate():
    x_straight = np.array([1.0, 2.0, 0.4, 1.5, 0.0])
    expected = np.array([1.0 + 1.5 * np.cos(0.4), 2.0 + 1.5 * np.sin(0.4), 0.4, 1.5, 0.0])
    np.testing.assert_allclose(models.unicycle_motion(x_straight, 1.0), expected, atol=1e-12)
    # the series and the exact formula agree on both sides of the threshold
    w = models.SMALL_TURN_RAD
    below = models.unicycle_motion(np.array([0, 0, 0.3, 1.0, 0.999 * w]), 1.0)
    above = models.unicycle_motion(np.array([0, 0, 0.3, 1.0, 1.001 * w]), 1.0)
    np.testing.assert_allclose(below[:2], above[:2], atol=1e-5)
    # a quarter circle of radius v/omega
    quarter = models.unicycle_motion(np.array([0.0, 0.0, 0.0, 1.0, np.pi / 2]), 1.0)
    np.testing.assert_allclose(quarter[:3], [2 / np.pi, 2 / np.pi, np.pi / 2], atol=1e-12)


def test_batch_motion_equals_per_state_motion():
    states = np.array(random_unicycle_states(seed=4))
    batch = models.unicycle_motion(states, 0.2)
    for row, x in zip(batch, states, strict=True):
        np.testing.assert_allclose(row, models.unicycle_motion(x, 0.2))


@pytest.mark.parametrize("model", models.MODELS)
def test_process_noise_is_symmetric_psd(model):
    x = np.array([0.0, 0.0, 0.8, 1.0, 0.2])[: models.STATE_DIM[model]]
    q = models.process_noise(model, x, 0.1, 0.5, 0.3)
    np.testing.assert_allclose(q, q.T)
    assert np.linalg.eigvalsh(q).min() > -1e-15


def test_to_position_velocity_uses_the_conversion_jacobian():
    x = np.array([1.0, -2.0, 0.6, 1.2, 0.1])
    p = np.diag([0.01, 0.02, 0.05, 0.03, 0.1])
    pos, vel, p4 = models.to_position_velocity("unicycle", x, p)
    np.testing.assert_allclose(pos, [1.0, -2.0])
    np.testing.assert_allclose(vel, [1.2 * np.cos(0.6), 1.2 * np.sin(0.6)])
    j = models.unicycle_to_cv_jacobian(x)
    np.testing.assert_allclose(p4, j @ p @ j.T)
    x4 = np.array([1.0, 2.0, 3.0, 4.0])
    pos, vel, p4 = models.to_position_velocity("cv", x4, np.eye(4))
    np.testing.assert_allclose(np.concatenate([pos, vel]), x4)


def test_cv_to_unicycle_caps_heading_variance_of_slow_targets():
    x5, p5 = models.cv_to_unicycle(np.array([0, 0, 1e-3, 0.0]), np.eye(4), 0.5)
    assert p5[2, 2] == pytest.approx(models.MAX_HEADING_VAR_RAD2)
    assert np.linalg.eigvalsh(p5).min() >= -1e-12
    x5, p5 = models.cv_to_unicycle(np.array([0, 0, 0.0, 0.0]), np.eye(4), 0.5)
    assert np.all(np.isfinite(p5)) and p5[2, 2] == pytest.approx(models.MAX_HEADING_VAR_RAD2)


def test_unknown_model_is_rejected():
    with pytest.raises(ValueError, match="unknown motion model"):
        models.measurement_matrix("bicycle")


def test_batched_unicycle_prediction_equals_the_single_state_functions():
    rng = np.random.default_rng(11)
    omega = np.concatenate([rng.normal(0, 1, 150), np.zeros(50)])  # turning and straight
    states = np.column_stack([rng.normal(0, 5, 200), rng.normal(0, 5, 200), rng.uniform(-np.pi, np.pi, 200),
                              rng.uniform(0, 2, 200), omega])  # fmt: skip
    dts = rng.uniform(0.01, 0.5, 200)
    fx, f_jac, q = models.unicycle_predict_batch(states, dts, 0.7, 0.3)
    for k in range(len(states)):
        np.testing.assert_allclose(fx[k], models.unicycle_motion(states[k], dts[k]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(f_jac[k], models.unicycle_jacobian(states[k], dts[k]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(q[k], models.unicycle_process_noise(states[k], dts[k], 0.7, 0.3), atol=1e-12)
