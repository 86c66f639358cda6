"""Seeded bootstrap particle filter for one target: the paper's "Particle filter" row (Berntorp et al. 2016).

Dynamics are the tracker's motion models (:mod:`estimation.models`, constant velocity or unicycle) with their
process noise sampled per particle; the likelihood is Gaussian, N(z; H x_i, R), with R from the same
:class:`~estimation.r_base.MeasurementNoiseEstimator` interface as the EKF. Resampling (systematic or residual)
happens when the effective sample size 1 / sum w_i^2 drops below a fraction of the particle count.

:class:`ParticleFilter` has the per-target filter interface of ``kalman.KalmanTrackFilter`` (``predict``,
``predicted_measurement``, ``update``, ``position_velocity``), so
``trajectory_filter.filter_trajectory(..., method="pf")`` runs it and returns the same ``FilterResult``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from estimation import models
from estimation.kalman import TrackerSettings


@dataclass(frozen=True)
class PfSettings:
    """Settings of the bootstrap particle filter.

    Attributes:
        n_particles: number of particles.
        resampling: ``"systematic"`` or ``"residual"``.
        ess_fraction: resample when the effective sample size falls below this fraction of ``n_particles``.
        seed: seed of the generator used when none is injected.
    """

    n_particles: int = 1000
    resampling: str = "systematic"
    ess_fraction: float = 0.5
    seed: int = 0

    def __post_init__(self):
        if self.n_particles < 2:
            raise ValueError(f"n_particles must be >= 2, got {self.n_particles}")
        if self.resampling not in RESAMPLERS:
            raise ValueError(f"resampling must be one of {sorted(RESAMPLERS)}, got {self.resampling!r}")
        if not 0.0 < self.ess_fraction <= 1.0:
            raise ValueError(f"ess_fraction must be in (0, 1], got {self.ess_fraction}")


# filterpy.monte_carlo's resampling functions draw from the global np.random state; the house rule is one injected
# generator per component (same seed, same numbers), so these two are written against an explicit Generator.


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices drawn by systematic resampling: one uniform offset u, points (u + i) / N against the weight CDF."""
    n = len(weights)
    positions = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0  # guard against round-off leaving the last bin short of 1
    return np.searchsorted(cumulative, positions, side="right")


def residual_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices drawn by residual resampling: floor(N w_i) copies of each, the rest multinomially on the remainders."""
    n = len(weights)
    copies = np.floor(n * np.asarray(weights)).astype(int)
    indices = np.repeat(np.arange(n), copies)
    n_rest = n - len(indices)
    if n_rest > 0:
        residual = n * np.asarray(weights) - copies
        residual /= residual.sum()
        cumulative = np.cumsum(residual)
        cumulative[-1] = 1.0
        indices = np.concatenate([indices, np.searchsorted(cumulative, rng.random(n_rest), side="right")])
    return indices


RESAMPLERS = {"systematic": systematic_resample, "residual": residual_resample}  # resampling schemes by name


def _matrix_sqrt(q: np.ndarray) -> np.ndarray:
    """A square root L with L L^T = q for a symmetric PSD ``q`` (eigen-decomposition: works when q is singular)."""
    eigval, eigvec = np.linalg.eigh(0.5 * (q + q.T))
    return eigvec * np.sqrt(np.maximum(eigval, 0.0))


def effective_sample_size(weights: np.ndarray) -> float:
    """Effective sample size 1 / sum w_i^2 of normalised weights."""
    return float(1.0 / np.sum(np.square(weights)))


class ParticleFilter:
    """Bootstrap particle filter of one target with constant-velocity or unicycle dynamics.

    Args:
        z: (2,) first measurement [m]; particles start around it.
        t_s: time of ``z`` [s].
        pos_var_m2: variance of the initial position spread [m^2].
        settings: the tracker settings (motion model, process noise PSDs, velocity and turn-rate priors).
        pf_settings: particle count, resampling scheme, ESS threshold, seed.
        rng: the injected generator; default ``np.random.default_rng(pf_settings.seed)``.
    """

    def __init__(
        self,
        z: np.ndarray,
        t_s: float,
        pos_var_m2: float,
        settings: TrackerSettings,
        pf_settings: PfSettings | None = None,
        rng: np.random.Generator | None = None,
    ):
        self.settings = settings
        self.pf_settings = pf_settings or PfSettings()
        self.rng = rng if rng is not None else np.random.default_rng(self.pf_settings.seed)
        self.model = settings.motion_model
        self.t_s = float(t_s)
        n = self.pf_settings.n_particles
        pos = np.asarray(z, dtype=float) + np.sqrt(pos_var_m2) * self.rng.standard_normal((n, 2))
        vel = settings.init_speed_sigma_mps * self.rng.standard_normal((n, 2))
        if self.model == "cv":
            self.particles = np.hstack([pos, vel])
        else:  # same velocity prior, in polar form, plus a turn rate
            omega = settings.init_yaw_rate_sigma_radps * self.rng.standard_normal(n)
            heading = np.arctan2(vel[:, 1], vel[:, 0])
            self.particles = np.column_stack([pos, heading, np.hypot(vel[:, 0], vel[:, 1]), omega])
        self.weights = np.full(n, 1.0 / n)
        self.n_resamples = 0

    def predict(self, t_s: float) -> None:
        """Propagate every particle to ``t_s`` through the motion model plus sampled process noise."""
        dt = float(t_s) - self.t_s
        if dt <= 0.0:
            return
        s = self.settings
        if self.model == "cv":
            noise = (
                self.rng.standard_normal(self.particles.shape)
                @ _matrix_sqrt(models.cv_process_noise(dt, s.accel_psd_m2ps3)).T
            )
            self.particles = models.cv_motion(self.particles, dt) + noise
        else:
            self.particles = self._unicycle_step(dt)
        self.t_s = float(t_s)

    def _unicycle_step(self, dt: float) -> np.ndarray:
        """Unicycle motion plus noise from :func:`models.unicycle_process_noise`, sampled per particle."""
        s = self.settings
        kernel = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
        along = self.rng.standard_normal((len(self.particles), 2)) @ _matrix_sqrt(s.accel_psd_m2ps3 * kernel).T
        turn = self.rng.standard_normal((len(self.particles), 2)) @ _matrix_sqrt(s.yaw_accel_psd_rad2ps3 * kernel).T
        heading = self.particles[:, 2]
        out = models.unicycle_motion(self.particles, dt)
        out[:, 0] += along[:, 0] * np.cos(heading)
        out[:, 1] += along[:, 0] * np.sin(heading)
        out[:, 3] += along[:, 1]
        out[:, 2] = models.wrap_angle(out[:, 2] + turn[:, 0])
        out[:, 4] += turn[:, 1]
        return out

    def predicted_measurement(self) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mean (2,) and covariance (2, 2) of the particle positions (H x and H P H^T)."""
        pos = self.particles[:, :2]
        mean = self.weights @ pos
        d = pos - mean
        return mean, (d * self.weights[:, None]).T @ d

    def update(self, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Reweight by N(z; H x_i, R), resample if the ESS is low; returns (y, S) or ``None`` if rejected.

        A measurement that every particle finds impossible (all log-likelihoods -inf or NaN) is rejected and the
        weights are left alone.
        """
        z = np.asarray(z, dtype=float)
        z_pred, hph = self.predicted_measurement()
        d = z - self.particles[:, :2]
        log_lik = -0.5 * np.einsum("ij,ij->i", d @ np.linalg.inv(r), d)
        log_w = np.log(np.maximum(self.weights, 1e-300)) + log_lik
        total = logsumexp(log_w)
        if not np.isfinite(total):
            return None
        self.weights = np.exp(log_w - total)
        if effective_sample_size(self.weights) < self.pf_settings.ess_fraction * len(self.weights):
            idx = RESAMPLERS[self.pf_settings.resampling](self.weights, self.rng)
            self.particles = self.particles[idx]
            self.weights = np.full(len(idx), 1.0 / len(idx))
            self.n_resamples += 1
        return z - z_pred, hph + r

    def position_velocity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Weighted mean position (2,), velocity (2,) and (4, 4) covariance of [x, y, vx, vy] over the particles."""
        p = self.particles
        if self.model == "cv":
            x4 = p
        else:
            x4 = np.column_stack([p[:, 0], p[:, 1], p[:, 3] * np.cos(p[:, 2]), p[:, 3] * np.sin(p[:, 2])])
        mean = self.weights @ x4
        d = x4 - mean
        cov = (d * self.weights[:, None]).T @ d
        return mean[:2], mean[2:], 0.5 * (cov + cov.T)
