"""Gaussian noise with a power-law spectrum (white, pink, brown, blue), drawn from an injected generator.

Shared by the simulator's range noise and by the tracking experiments (training data, ``sdaenav track
--noise``). The spectra come from the ``colorednoise`` package (Timmer & Koenig's method).
"""

from __future__ import annotations

import colorednoise
import numpy as np

#: spectral exponent alpha of every noise kind: power spectral density ~ 1 / f^alpha
NOISE_ALPHA: dict[str, float] = {"white": 0.0, "pink": 1.0, "brown": 2.0, "blue": -1.0}


def noise_alpha(kind: str) -> float:
    """Spectral exponent of ``kind``; unknown kinds raise ``ValueError`` listing the known ones."""
    try:
        return NOISE_ALPHA[kind]
    except KeyError:
        raise ValueError(f"unknown noise kind {kind!r}; expected one of: {', '.join(NOISE_ALPHA)}") from None


def colored_noise(kind: str, size: int | tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Zero-mean noise of unit theoretical variance whose spectrum along the last axis is 1/f^alpha(kind).

    White noise is drawn directly from ``rng``; the others through ``colorednoise.powerlaw_psd_gaussian`` with
    ``rng`` as its random state, so the same generator state gives the same numbers.
    """
    alpha = noise_alpha(kind)
    if not isinstance(rng, np.random.Generator):
        raise TypeError("rng must be a numpy.random.Generator (randomness is injected, never global)")
    shape = (size,) if isinstance(size, int | np.integer) else tuple(size)
    if shape[-1] < 2 or alpha == 0.0:
        return rng.standard_normal(shape)
    return np.asarray(colorednoise.powerlaw_psd_gaussian(alpha, shape, random_state=rng), dtype=float)


def parse_noise_arg(text: str) -> tuple[str, float]:
    """Parse the CLI form ``KIND:SIGMA`` (e.g. ``pink:0.05``; ``none`` alone means no noise)."""
    if text.strip() == "none":
        return "none", 0.0
    kind, sep, sigma_txt = text.partition(":")
    if not sep:
        raise ValueError(f"noise {text!r}: expected KIND:SIGMA, e.g. pink:0.05")
    noise_alpha(kind)
    try:
        sigma = float(sigma_txt)
    except ValueError:
        raise ValueError(f"noise {text!r}: SIGMA must be a number of metres, got {sigma_txt!r}") from None
    if not np.isfinite(sigma) or sigma < 0:
        raise ValueError(f"noise {text!r}: SIGMA must be a non-negative number of metres")
    return kind, sigma
