"""Rangefinder range noise: per-ray coloured noise along time, range-dependent sigma, dropouts.

One :class:`RangeNoise` serves one episode. It pre-draws, for every ray, a unit-variance noise sequence over the
whole episode with :func:`estimation.noise.colored_noise`, so pink, brown and blue noise are correlated in time
per ray (the spectrum is along the tick axis), plus one uniform number per ray and tick for the dropouts.
At tick k a true range r becomes r + (sigma_m + sigma_per_m r) n_k.
"""

from __future__ import annotations

import numpy as np

from estimation.noise import colored_noise
from sim.scenario import NOISE_KINDS, NoiseSpec

MIN_RANGE_M = 1e-3  # a noisy reading at or below zero is clipped to this [m]


class RangeNoise:
    """Noise model of one rangefinder ring for one episode.

    Ticks at or beyond ``num_ticks`` are served from further blocks of ``num_ticks`` ticks, drawn from the same
    generator in order when first needed, so results stay deterministic for a seed whatever the query order
    (the coloured spectrum is not continuous across a block boundary; size ``num_ticks`` to the episode).
    """

    def __init__(
        self, spec: NoiseSpec, num_rays: int, max_range_m: float, num_ticks: int, rng: np.random.Generator
    ) -> None:
        if spec.kind not in NOISE_KINDS:
            raise ValueError(f"unknown noise kind {spec.kind!r}; expected one of: {', '.join(NOISE_KINDS)}")
        if num_rays < 1 or num_ticks < 1:
            raise ValueError(f"num_rays and num_ticks must be >= 1, got {num_rays}, {num_ticks}")
        if max_range_m <= 0:
            raise ValueError(f"max_range_m must be positive, got {max_range_m}")
        if not 0.0 <= spec.dropout_prob < 1.0:
            raise ValueError(f"dropout_prob must lie in [0, 1), got {spec.dropout_prob}")
        self.spec = spec
        self.num_rays = int(num_rays)
        self.max_range_m = float(max_range_m)
        self.num_ticks = int(num_ticks)
        self._rng = rng
        self._unit_blocks: list[np.ndarray] = []
        self._dropout_blocks: list[np.ndarray] = []
        if spec.kind != "none":
            self._draw_block()

    def _draw_block(self) -> None:
        shape = (self.num_rays, self.num_ticks)
        self._unit_blocks.append(colored_noise(self.spec.kind, shape, self._rng))
        self._dropout_blocks.append(self._rng.random(shape))

    def unit_noise(self, tick_index: int) -> tuple[np.ndarray, np.ndarray]:
        """(R,) unit-variance noise and (R,) uniform dropout draws of tick ``tick_index``."""
        if tick_index < 0:
            raise ValueError(f"tick_index must be >= 0, got {tick_index}")
        if self.spec.kind == "none":
            return np.zeros(self.num_rays), np.ones(self.num_rays)
        block, column = divmod(int(tick_index), self.num_ticks)
        while len(self._unit_blocks) <= block:
            self._draw_block()
        return self._unit_blocks[block][:, column], self._dropout_blocks[block][:, column]

    def sigma_m(self, ranges_m: np.ndarray) -> np.ndarray:
        """Standard deviation of the range noise at the true ranges [m]: sigma_m + sigma_per_m * range."""
        if self.spec.kind == "none":
            return np.zeros_like(np.asarray(ranges_m, dtype=float))
        return self.spec.sigma_m + self.spec.sigma_per_m * np.asarray(ranges_m, dtype=float)

    def apply(self, tick_index: int, ranges_m: np.ndarray, hit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noisy ranges (R,) [m] and hit flags (R,) for the true ranges of tick ``tick_index``.

        Misses (input misses, negative or non-finite input ranges such as MuJoCo's -1, dropouts, noisy readings
        beyond ``max_range_m``) report ``max_range_m`` with hit False; noisy readings at or below zero are clipped
        to ``MIN_RANGE_M``. Kind ``none`` adds no noise and no dropouts and only normalises misses (use ``white``
        with sigma 0 for dropouts alone).
        """
        r = np.asarray(ranges_m, dtype=float)
        h = np.asarray(hit, dtype=bool)
        if r.shape != (self.num_rays,) or h.shape != (self.num_rays,):
            raise ValueError(f"ranges and hit must have shape ({self.num_rays},), got {r.shape} and {h.shape}")
        valid = h & np.isfinite(r) & (r >= 0.0) & (r <= self.max_range_m)
        r = np.where(valid, r, self.max_range_m)
        if self.spec.kind == "none":
            return r, valid
        unit, uniform = self.unit_noise(tick_index)
        noisy = np.maximum(r + self.sigma_m(r) * unit, MIN_RANGE_M)
        out_hit = valid & (uniform >= self.spec.dropout_prob) & (noisy <= self.max_range_m)
        return np.where(out_hit, noisy, self.max_range_m), out_hit


def spectral_slope(x: np.ndarray, fs_hz: float = 1.0) -> float:
    """Spectral exponent alpha of ``x`` (PSD ~ 1/f^alpha): the negated log-log slope of its Welch PSD.

    ``x`` is one sequence (T,) or several (..., T) whose PSDs are averaged. The line is fitted over the middle of
    the band, fs/64 to fs/4, with Welch segments of min(256, T) samples.
    """
    a = np.asarray(x, dtype=float)
    n = a.shape[-1]
    if n < 64:
        raise ValueError(f"need at least 64 samples along the last axis, got {n}")
    from scipy.signal import welch  # imported here: scipy.signal costs ~0.5 s of every run's start-up

    freqs, psd = welch(a, fs=fs_hz, nperseg=min(256, n), axis=-1)
    psd = psd.reshape(-1, psd.shape[-1]).mean(axis=0)
    band = (freqs >= fs_hz / 64) & (freqs <= fs_hz / 4) & (psd > 0)
    if band.sum() < 3:
        raise ValueError("too few frequency bins in the fitting band; use longer sequences")
    slope = np.polyfit(np.log(freqs[band]), np.log(psd[band]), 1)[0]
    return float(-slope)
