"""Particle filter: reproducible for a seed, resamplers are correct, accuracy comparable with the KF."""

import numpy as np
import pytest

from estimation.pf import PfSettings, effective_sample_size, residual_resample, systematic_resample
from estimation.r_estimators import make_r_estimator
from estimation.tracker import TrackerSettings, filter_trajectory

DT_S, N_STEPS, SIGMA = 0.1, 150, 0.1


@pytest.fixture(scope="module")
def cv_target():
    rng = np.random.default_rng(4)
    t = DT_S * np.arange(N_STEPS)
    truth = np.column_stack([1.0 + 0.6 * t, 2.0 - 0.3 * t])
    z = truth + SIGMA * rng.standard_normal(truth.shape)
    z[[20, 21, 90]] = np.nan
    return t, truth, z


def run_pf(t, z, seed, model="cv", resampling="systematic", n=400):
    pf = PfSettings(n_particles=n, resampling=resampling, seed=seed)
    return filter_trajectory(
        t, z, model, make_r_estimator("fixed"), TrackerSettings(accel_psd_m2ps3=0.1), nominal_sigma_m=SIGMA,
        method="pf", pf_settings=pf,
    )  # fmt: skip


def rmse(res, truth, skip=20):
    return float(np.sqrt(np.mean(np.sum((res.x[skip:, :2] - truth[skip:]) ** 2, axis=1))))


def test_same_seed_same_numbers(cv_target):
    t, _, z = cv_target
    a, b = run_pf(t, z, seed=1), run_pf(t, z, seed=1)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    assert not np.array_equal(a.x, run_pf(t, z, seed=2).x)
    assert a.method == "pf" and a.updated.sum() == N_STEPS - 4


def test_injected_generator_is_used(cv_target):
    """The injected generator drives the filter: one seed reproduces, another seed (same settings) does not."""
    t, _, z = cv_target
    kw = dict(nominal_sigma_m=SIGMA, method="pf", pf_settings=PfSettings(n_particles=200, seed=0))
    a = filter_trajectory(t, z, "cv", rng=np.random.default_rng(9), **kw)
    b = filter_trajectory(t, z, "cv", rng=np.random.default_rng(9), **kw)
    c = filter_trajectory(t, z, "cv", rng=np.random.default_rng(10), **kw)
    own = filter_trajectory(t, z, "cv", **kw)  # no generator: the settings' seed
    np.testing.assert_array_equal(a.x, b.x)
    finite = np.isfinite(a.x).all(axis=1)
    assert np.abs(a.x[finite] - c.x[finite]).max() > 1e-6  # a filter ignoring its generator gives c == a
    assert np.abs(a.x[finite] - own.x[finite]).max() > 1e-6


@pytest.mark.parametrize("resampling", ["systematic", "residual"])
def test_pf_rmse_is_within_a_sane_factor_of_the_kf(cv_target, resampling):
    t, truth, z = cv_target
    kf = filter_trajectory(
        t, z, "cv", make_r_estimator("fixed"), TrackerSettings(accel_psd_m2ps3=0.1), nominal_sigma_m=SIGMA
    )
    pf = run_pf(t, z, seed=0, resampling=resampling)
    assert rmse(pf, truth) < 1.5 * rmse(kf, truth)
    assert rmse(kf, truth) < SIGMA  # the filter does filter
    for p in pf.P[1:]:
        assert np.linalg.eigvalsh(p).min() > 0


def test_pf_with_unicycle_dynamics_tracks_a_turning_target():
    rng = np.random.default_rng(2)
    t = DT_S * np.arange(N_STEPS)
    truth = 3.0 * np.column_stack([np.cos(0.4 * t), np.sin(0.4 * t)])
    z = truth + SIGMA * rng.standard_normal(truth.shape)
    res = run_pf(t, z, seed=0, model="unicycle", n=600)
    assert np.all(np.isfinite(res.x))
    assert rmse(res, truth, skip=30) < 1.2 * SIGMA


@pytest.mark.parametrize("resample", [systematic_resample, residual_resample])
def test_resamplers_keep_expected_counts_and_are_reproducible(resample):
    rng = np.random.default_rng(0)
    w = rng.random(1000) ** 4
    w /= w.sum()
    idx = resample(w, np.random.default_rng(1))
    assert idx.shape == (1000,) and idx.min() >= 0 and idx.max() < 1000
    counts = np.bincount(idx, minlength=1000)
    assert np.all(counts >= np.floor(1000 * w))  # both schemes keep at least floor(N w) copies
    if resample is systematic_resample:
        assert np.all(np.abs(counts - 1000 * w) < 1.0)
    np.testing.assert_array_equal(idx, resample(w, np.random.default_rng(1)))


def test_effective_sample_size():
    assert effective_sample_size(np.full(10, 0.1)) == pytest.approx(10.0)
    assert effective_sample_size(np.array([1.0, 0.0, 0.0])) == pytest.approx(1.0)
