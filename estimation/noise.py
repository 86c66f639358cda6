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


#: heavy-tailed noise kinds (:func:`heavy_tailed_noise`): Student-t per axis, and white noise with clutter outliers
HEAVY_TAILED_KINDS = ("student-t", "clutter")
STUDENT_T_DOF = 3.0  # degrees of freedom of the "student-t" kind (finite variance, infinite kurtosis) [-]
CLUTTER_PROBABILITY = 0.05  # fraction of "clutter" samples that are outliers [-]
CLUTTER_RADIUS_SIGMAS = 10.0  # an outlier lies uniformly in a disc of this radius, in units of sigma [-]


def heavy_tailed_noise(kind: str, n_steps: int, rng: np.random.Generator) -> np.ndarray:
    """Heavy-tailed 2-D noise (n_steps, 2), to be scaled by sigma like :func:`colored_noise`'s unit noise.

    ``"student-t"``: each axis Student-t with ``STUDENT_T_DOF`` degrees of freedom, scaled to unit variance
    (t sqrt((nu - 2) / nu)). ``"clutter"``: unit white Gaussian noise of which a fraction ``CLUTTER_PROBABILITY``
    of the samples (both axes at once) is replaced by an outlier uniform in the disc of radius
    ``CLUTTER_RADIUS_SIGMAS`` (a spurious detection near the target: beyond the bulk, often inside a tracker's gate).
    """
    if kind == "student-t":
        nu = STUDENT_T_DOF
        return rng.standard_t(nu, (n_steps, 2)) * np.sqrt((nu - 2.0) / nu)
    if kind == "clutter":
        out = rng.standard_normal((n_steps, 2))
        outlier = rng.random(n_steps) < CLUTTER_PROBABILITY
        radius = CLUTTER_RADIUS_SIGMAS * np.sqrt(rng.random(n_steps))  # uniform over the disc's area
        angle = rng.uniform(-np.pi, np.pi, n_steps)
        out[outlier] = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)[outlier]
        return out
    raise ValueError(f"unknown heavy-tailed noise kind {kind!r}; expected one of: {', '.join(HEAVY_TAILED_KINDS)}")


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
