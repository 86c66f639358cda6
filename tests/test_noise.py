"""Rangefinder range noise: spectra, sigma scaling, dropouts, clean outputs, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from sim.noise import MIN_RANGE_M, RangeNoise, spectral_slope
from sim.scenario import NOISE_ALPHA, NoiseSpec

NUM_RAYS = 64
MAX_RANGE_M = 5.0


def make_noise(kind: str, seed: int = 0, num_ticks: int = 200, **spec: float) -> RangeNoise:
    return RangeNoise(NoiseSpec(kind=kind, **spec), NUM_RAYS, MAX_RANGE_M, num_ticks, np.random.default_rng(seed))


@pytest.mark.parametrize("kind", ["white", "pink", "brown", "blue"])
def test_spectral_slope_per_ray_along_time(kind: str) -> None:
    num_ticks = 4096
    noise = make_noise(kind, seed=1, num_ticks=num_ticks, sigma_m=0.01)
    ranges = np.full(NUM_RAYS, 2.0)
    hit = np.ones(NUM_RAYS, dtype=bool)
    errors = np.stack([noise.apply(k, ranges, hit)[0] - ranges for k in range(num_ticks)], axis=1)
    assert abs(spectral_slope(errors) - NOISE_ALPHA[kind]) < 0.15
    # unit variance in theory; a brown sequence's sample variance scatters widely (its power sits at low f)
    assert abs(np.sqrt(np.mean(errors**2)) / 0.01 - 1.0) < (0.3 if kind == "brown" else 0.1)


def test_sigma_grows_with_range() -> None:
    noise = make_noise("white", seed=2, num_ticks=2000, sigma_m=0.01, sigma_per_m=0.02)
    hit = np.ones(NUM_RAYS, dtype=bool)
    for true_range in (0.5, 2.0, 4.0):
        ranges = np.full(NUM_RAYS, true_range)
        errors = np.concatenate([noise.apply(k, ranges, hit)[0] - ranges for k in range(2000)])
        expected = 0.01 + 0.02 * true_range
        assert abs(errors.std() / expected - 1.0) < 0.03
        np.testing.assert_allclose(noise.sigma_m(ranges), expected)


def test_dropout_rate() -> None:
    noise = make_noise("pink", seed=3, num_ticks=500, sigma_m=0.0, dropout_prob=0.2)
    ranges = np.full(NUM_RAYS, 1.0)
    hit = np.ones(NUM_RAYS, dtype=bool)
    hits = np.stack([noise.apply(k, ranges, hit)[1] for k in range(500)])
    assert abs(1.0 - hits.mean() - 0.2) < 0.01
    outs = np.stack([noise.apply(k, ranges, hit)[0] for k in range(500)])
    np.testing.assert_array_equal(outs[~hits], MAX_RANGE_M)
    np.testing.assert_array_equal(outs[hits], 1.0)


@pytest.mark.parametrize("kind", ["none", "white", "brown", "blue"])
def test_outputs_are_clean(kind: str) -> None:
    noise = make_noise(kind, seed=4, num_ticks=50, sigma_m=0.5, sigma_per_m=0.2, dropout_prob=0.1)
    rng = np.random.default_rng(5)
    for k in range(120):  # beyond num_ticks too
        ranges = rng.uniform(0.01, MAX_RANGE_M, NUM_RAYS)
        ranges[:4] = [-1.0, np.nan, np.inf, MAX_RANGE_M + 1.0]  # MuJoCo's -1 for a miss, and worse
        hit = rng.random(NUM_RAYS) < 0.8
        hit[:4] = True
        out, out_hit = noise.apply(k, ranges, hit)
        assert np.all(np.isfinite(out)) and np.all(out >= MIN_RANGE_M) and np.all(out <= MAX_RANGE_M)
        np.testing.assert_array_equal(out[~out_hit], MAX_RANGE_M)
        assert not out_hit[:4].any() and not (out_hit & ~hit).any()


def test_none_leaves_valid_inputs_unchanged() -> None:
    noise = make_noise("none", sigma_m=1.0, dropout_prob=0.5)
    ranges = np.linspace(0.1, MAX_RANGE_M, NUM_RAYS)
    hit = np.arange(NUM_RAYS) % 3 > 0
    ranges[~hit] = MAX_RANGE_M
    out, out_hit = noise.apply(7, ranges, hit)
    np.testing.assert_array_equal(out, ranges)
    np.testing.assert_array_equal(out_hit, hit)


def test_same_seed_same_numbers_and_deterministic_extension() -> None:
    ranges = np.full(NUM_RAYS, 3.0)
    hit = np.ones(NUM_RAYS, dtype=bool)
    a = make_noise("pink", seed=11, num_ticks=20, sigma_m=0.05, dropout_prob=0.1)
    b = make_noise("pink", seed=11, num_ticks=20, sigma_m=0.05, dropout_prob=0.1)
    c = make_noise("pink", seed=12, num_ticks=20, sigma_m=0.05, dropout_prob=0.1)
    late_first = b.apply(45, ranges, hit)  # b draws its extension blocks before any early tick
    for k in range(50):
        np.testing.assert_array_equal(a.apply(k, ranges, hit)[0], b.apply(k, ranges, hit)[0])
    np.testing.assert_array_equal(a.apply(45, ranges, hit)[0], late_first[0])
    assert not np.array_equal(a.apply(3, ranges, hit)[0], c.apply(3, ranges, hit)[0])
    with pytest.raises(ValueError, match="tick_index"):
        a.apply(-1, ranges, hit)


def test_spectral_slope_of_known_sequences() -> None:
    rng = np.random.default_rng(0)
    white = rng.standard_normal((16, 4096))
    assert abs(spectral_slope(white)) < 0.1
    assert abs(spectral_slope(np.cumsum(white, axis=1)) - 2.0) < 0.15  # a random walk is brown
