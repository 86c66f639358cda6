"""R estimators: one contract test over all of them, and tracking of a step change in the true noise level."""

import numpy as np
import pytest

import estimation.sdae_r  # noqa: F401  (registers the SDAE/DAE estimators, so the contract covers them)
from estimation.r_base import MeasurementNoiseEstimator, RContext
from estimation.r_estimators import CLASSICAL_R_ESTIMATORS, R_ESTIMATORS, clip_to_floor, make_r_estimator, r_factory
from estimation.registry import NETWORK_R_NAMES
from estimation.tracker import TrackerSettings, filter_trajectory

VARIANTS = [(name, {}) for name in CLASSICAL_R_ESTIMATORS] + [("innovation", {"variant": "innovation"})]
IDS = [f"{n}-{kw.get('variant', 'default')}" if kw else n for n, kw in VARIANTS]
#: the contract covers every registered estimator, the network ones included
CONTRACT = VARIANTS + [(name, {}) for name in sorted(set(R_ESTIMATORS) - set(CLASSICAL_R_ESTIMATORS))]
CONTRACT_IDS = IDS + [name for name, _ in CONTRACT[len(VARIANTS) :]]


def context_sequence(seed=0, n=40):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        a = rng.normal(size=(2, 2)) * 0.05
        hph = a @ a.T + (1e-6 if k % 7 else 0.0) * np.eye(2)  # sometimes only PSD
        z_pred = rng.normal(size=2)
        scale = 10.0 if k == 13 else 0.1  # one outlier
        z = z_pred + scale * rng.normal(size=2)
        out.append(RContext(0.1 * k, z, z_pred, hph, 0.1, 0.07 if k % 2 else None, 3.0))
    return out


def run_sequence(est: MeasurementNoiseEstimator, contexts):
    est.reset()
    rs = []
    for ctx in contexts:
        r = est.estimate(ctx)
        rs.append(r)
        # feedback as a Kalman update with this R would give
        s = ctx.hph + r
        g = ctx.hph @ np.linalg.inv(s)
        hx_post = ctx.z_pred + g @ (ctx.z - ctx.z_pred)
        est.feedback(ctx, ctx.z - hx_post, ctx.hph - g @ ctx.hph)
    return np.array(rs)


@pytest.mark.parametrize(("name", "kw"), CONTRACT, ids=CONTRACT_IDS)
def test_contract_symmetric_pd_and_deterministic(name, kw):
    est = make_r_estimator(name, **kw)
    assert isinstance(est, MeasurementNoiseEstimator)
    assert est.name == name
    contexts = context_sequence()
    first = run_sequence(est, contexts)
    assert first.shape == (len(contexts), 2, 2)
    assert np.all(np.isfinite(first))
    np.testing.assert_array_equal(first, np.swapaxes(first, 1, 2))
    assert np.linalg.eigvalsh(first).min() >= 1e-8 * (1 - 1e-9)
    np.testing.assert_array_equal(run_sequence(est, contexts), first)  # after reset: same numbers
    np.testing.assert_array_equal(run_sequence(make_r_estimator(name, **kw), contexts), first)
    fac = r_factory(name, **kw)
    assert fac() is not fac()


def test_registry_lists_every_classical_estimator_and_rejects_unknown_names():
    assert set(CLASSICAL_R_ESTIMATORS) == {"fixed", "oracle", "sage-husa", "innovation", "vb"}
    assert set(CLASSICAL_R_ESTIMATORS) <= set(R_ESTIMATORS)
    assert set(NETWORK_R_NAMES) <= set(R_ESTIMATORS)  # every name the CLI offers exists
    with pytest.raises(ValueError, match="unknown R estimator"):
        make_r_estimator("magic")


def test_clip_to_floor_projects_indefinite_matrices():
    r = clip_to_floor(np.array([[1.0, 0.0], [0.0, -1.0]]), 1e-4)
    np.testing.assert_allclose(r, np.diag([1.0, 1e-4]))
    np.testing.assert_allclose(clip_to_floor(np.full((2, 2), np.nan), 1e-4), 1e-4 * np.eye(2))


# --------------------------------------------------------------------------------------------------------------
# Step change of the true noise: sigma 0.05 m -> 0.2 m halfway through a constant-velocity target
# --------------------------------------------------------------------------------------------------------------

N_STEPS, DT_S, SIGMA_LOW, SIGMA_HIGH, NOMINAL = 400, 0.1, 0.05, 0.2, 0.1


@pytest.fixture(scope="module")
def step_data():
    rng = np.random.default_rng(7)
    t = np.arange(N_STEPS) * DT_S
    truth = np.column_stack([1.0 + 0.5 * t, -2.0 + 0.3 * t])
    sigma = np.where(np.arange(N_STEPS) < N_STEPS // 2, SIGMA_LOW, SIGMA_HIGH)
    z = truth + sigma[:, None] * rng.standard_normal((N_STEPS, 2))
    return t, z, sigma


def settled_ratios(name, kw, step_data):
    t, z, sigma = step_data
    res = filter_trajectory(
        t, z, "cv", make_r_estimator(name, **kw), TrackerSettings(accel_psd_m2ps3=0.01),
        nominal_sigma_m=NOMINAL, true_sigma_m=sigma,
    )  # fmt: skip
    r_diag = np.diagonal(res.R, axis1=1, axis2=2)  # (T, 2)
    half = N_STEPS // 2
    before = r_diag[half - 60 : half] / SIGMA_LOW**2
    after = r_diag[-60:] / SIGMA_HIGH**2
    return before, after


ADAPTIVE = [(v, i) for v, i in zip(VARIANTS, IDS, strict=True) if v[0] != "fixed"]
# the network estimators with a proper variance estimate (the paper-literal ones are one-sample estimates)
ADAPTIVE += [((name, {}), name) for name in ("sdae", "dae", "sdae-sgd")]


@pytest.mark.parametrize(("name", "kw"), [v for v, _ in ADAPTIVE], ids=[i for _, i in ADAPTIVE])
def test_adaptive_estimators_follow_a_step_in_the_noise(name, kw, step_data):
    before, after = settled_ratios(name, kw, step_data)
    for ratios in (before, after):
        assert 0.5 <= np.mean(ratios) <= 2.0, ratios.mean(axis=0)
        assert 1 / 3 <= ratios.min() and ratios.max() <= 3.0


def test_fixed_estimator_does_not_follow_the_step(step_data):
    before, after = settled_ratios("fixed", {}, step_data)
    np.testing.assert_allclose(before, (NOMINAL / SIGMA_LOW) ** 2)
    np.testing.assert_allclose(after, (NOMINAL / SIGMA_HIGH) ** 2)
    assert np.mean(before) > 2.0 and np.mean(after) < 0.5
