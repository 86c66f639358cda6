"""An interacting multiple model (IMM) single-target filter: constant velocity, coordinated turn, near-stationary.

The three models share one state, x = [x, y, vx, vy, omega] (position [m], Cartesian velocity [m/s], turn rate
[rad/s]), so filterpy's ``IMMEstimator`` can mix them (Bar-Shalom, Li & Kirubarajan 2001, ch. 11.6):

* ``cv``          constant velocity; omega is carried unchanged (with a small random walk) so a switch to the turn
  model starts from the last turn-rate estimate;
* ``ct``          the coordinated turn with the turn rate in the state, an EKF (F is the Jacobian at the prior mean);
* ``stationary``  a target standing (or shuffling): the velocity is forgotten each step (v' = 0) and the position
  takes a small random walk.

Mode switches follow a Markov chain whose probability of leaving a mode within one step is
1 - exp(-switch_rate dt) (split evenly over the other modes), so the chain does not depend on the sample period.
The measurement noise R comes from any :class:`~estimation.r_base.MeasurementNoiseEstimator` (the same interface
as :func:`estimation.tracker.filter_trajectory`): it sees the IMM's combined prior and posterior, and every model
is updated with the same R (Joseph form: filterpy's ``KalmanFilter.update``).

:func:`filter_trajectory_imm` returns the same :class:`~estimation.tracker.FilterResult` as
:func:`estimation.tracker.filter_trajectory` (the combined [x, y, vx, vy] and its covariance), with the per-model
states at the steps asked for (``snapshots``), from which :func:`predict_path` predicts the mixture's mean and
covariance over a horizon.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import IMMEstimator, KalmanFilter

from estimation.imm_models import (  # noqa: F401 - the models are re-exported: estimation.imm is the IMM's home
    H_IMM,
    MODES,
    SMALL_TURN_RAD,
    STATE_DIM,
    ImmSettings,
    ImmSnapshot,
    ct_motion_and_jacobian,
    cv_transition,
    mode_motion,
    predict_path,
    process_noise,
    stationary_transition,
    transition_matrix,
)
from estimation.r_base import MeasurementNoiseEstimator, RContext
from estimation.r_estimators import DEFAULT_FLOOR_M2, FixedR, clip_to_floor
from estimation.trajectory_filter import FilterResult, checked_series


class ModeFilter(KalmanFilter):
    """A filterpy ``KalmanFilter`` whose predict runs one mode's (possibly nonlinear) motion over ``dt_s``.

    ``IMMEstimator`` calls ``predict()`` without arguments: the step and the settings are set on the filter first.
    The update is filterpy's (Joseph form, so P stays symmetric PSD with an adaptive, suboptimal R).
    """

    def __init__(self, mode: str, settings: ImmSettings):
        super().__init__(dim_x=STATE_DIM, dim_z=2)
        self.mode = mode
        self.settings = settings
        self.dt_s = 0.0
        self.H = H_IMM.copy()

    def predict(self, u=None, B=None, F=None, Q=None):  # noqa: N803 - filterpy's signature
        """Predict: x = f(x, dt), P = F P F^T + Q (F the Jacobian at the prior mean for the coordinated turn)."""
        x_new, f = mode_motion(self.mode, self.x.ravel(), self.dt_s)
        self.F = f
        self.Q = process_noise(self.mode, self.dt_s, self.settings)
        self.x = x_new.reshape(STATE_DIM, 1)
        self.P = f @ self.P @ f.T + self.Q
        self.x_prior, self.P_prior = self.x.copy(), self.P.copy()

    @property
    def likelihood(self) -> float:
        """N(y; 0, S) of the last update, in closed form for the 2-D innovation (filterpy calls scipy per update).

        Floored at the smallest positive float, as filterpy does, so the mode probabilities stay defined.
        """
        y, s = self.y.ravel(), self.S
        det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
        d2 = (s[1, 1] * y[0] * y[0] - (s[0, 1] + s[1, 0]) * y[0] * y[1] + s[0, 0] * y[1] * y[1]) / det
        return max(math.exp(-0.5 * d2) / (2.0 * math.pi * math.sqrt(det)), sys.float_info.min)


@dataclass(frozen=True)
class ImmFilterResult(FilterResult):
    """A :class:`~estimation.tracker.FilterResult` with the IMM's per-model states at the steps asked for.

    Attributes:
        snapshots: {step: ImmSnapshot}.
        mode_probabilities: (T, 3) mode probabilities (cv, ct, stationary) after each step.
    """

    snapshots: dict[int, ImmSnapshot] = field(default_factory=dict)
    mode_probabilities: np.ndarray | None = None


# --------------------------------------------------------------------------------------------------------------
# The filter
# --------------------------------------------------------------------------------------------------------------


class ImmTrackFilter:
    """The IMM of one target: filterpy's ``IMMEstimator`` over the three :class:`ModeFilter` s."""

    def __init__(self, z: np.ndarray, t_s: float, pos_var_m2: float, settings: ImmSettings | None = None):
        self.settings = settings or ImmSettings()
        self.t_s = float(t_s)
        s = self.settings
        x0 = np.array([z[0], z[1], 0.0, 0.0, 0.0]).reshape(STATE_DIM, 1)
        p0 = np.diag([pos_var_m2, pos_var_m2, s.init_speed_sigma_mps**2, s.init_speed_sigma_mps**2,
                      s.init_yaw_rate_sigma_radps**2])  # fmt: skip
        filters = []
        for mode in MODES:
            flt = ModeFilter(mode, s)
            flt.x, flt.P, flt.R = x0.copy(), p0.copy(), pos_var_m2 * np.eye(2)
            filters.append(flt)
        self.imm = IMMEstimator(filters, np.asarray(s.initial_mode_probabilities, dtype=float),
                                transition_matrix(0.1, s))  # fmt: skip

    def predict(self, t_s: float) -> None:
        """Mix and predict every mode to ``t_s`` (no-op when ``t_s`` is not after the filter's time)."""
        dt = float(t_s) - self.t_s
        if dt <= 0.0:
            return
        for flt in self.imm.filters:
            flt.dt_s = dt
        self.imm.M = transition_matrix(dt, self.settings)
        self.imm._compute_mixing_probabilities()  # the mixing weights of this step's M (filterpy keeps last step's)
        self.imm.predict()
        self.t_s = float(t_s)

    def predicted_measurement(self) -> tuple[np.ndarray, np.ndarray]:
        """z_pred = H x (2,) and H P H^T (2, 2) of the combined estimate."""
        return self.imm.x[:2, 0].copy(), self.imm.P[:2, :2].copy()

    def update(self, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Update every mode with z and R, then the mode probabilities; returns (y, S) of the combined prior."""
        z_pred, hph = self.predicted_measurement()
        for flt in self.imm.filters:
            flt.R = np.asarray(r, dtype=float)
        self.imm.update(np.asarray(z, dtype=float).reshape(2, 1))
        return np.asarray(z, dtype=float) - z_pred, hph + r

    def position_velocity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (2,), velocity (2,) and the (4, 4) covariance of [x, y, vx, vy] of the combined estimate."""
        x = self.imm.x.ravel()
        return x[:2].copy(), x[2:4].copy(), self.imm.P[:4, :4].copy()

    def snapshot(self) -> ImmSnapshot:
        """The per-model states, covariances and mode probabilities now."""
        xs = np.array([f.x.ravel() for f in self.imm.filters])
        ps = np.array([f.P for f in self.imm.filters])
        return ImmSnapshot(self.t_s, xs, ps, self.imm.mu.copy(), self.settings)

    def predict_path(self, lead_times_s: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Mixture means (K, 2) and position covariances (K, 2, 2) at the lead times (see :func:`predict_path`)."""
        return predict_path(self.snapshot(), lead_times_s)


def _safe_r(r: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The estimator's R made symmetric PD above the floor; a malformed or non-finite R falls back to ``fallback``."""
    r = np.asarray(r, dtype=float)
    if r.shape != (2, 2) or not np.all(np.isfinite(r)):
        return fallback.copy()
    return clip_to_floor(r, DEFAULT_FLOOR_M2)


def filter_trajectory_imm(
    times_s,
    measurements_m,
    r_estimator: MeasurementNoiseEstimator | None = None,
    settings: ImmSettings | None = None,
    *,
    nominal_sigma_m=0.1,
    true_sigma_m=None,
    snapshot_steps: Sequence[int] = (),
) -> ImmFilterResult:
    """Filter one target's measurement series (NaN rows = missing) with the IMM; as ``filter_trajectory`` does.

    Args:
        times_s: (T,) non-decreasing times [s].
        measurements_m: (T, 2) measured positions [m]; rows with any non-finite value are missing.
        r_estimator: the R estimator (reset here); default the fixed nominal R.
        settings: IMM settings; default :class:`ImmSettings`.
        nominal_sigma_m: nominal sensor sigma [m], scalar or (T,).
        true_sigma_m: true sigma [m] (scalar or (T,)) for the oracle, or ``None``.
        snapshot_steps: steps whose per-model posterior is kept in ``snapshots`` (for :func:`predict_path`).
    """
    times, z_all = checked_series(times_s, measurements_m)
    n = len(times)
    nominal = np.broadcast_to(np.asarray(nominal_sigma_m, dtype=float), (n,))
    true_sigma = None if true_sigma_m is None else np.broadcast_to(np.asarray(true_sigma_m, dtype=float), (n,))
    est = r_estimator or FixedR()
    est.reset()
    shapes = {"x": (n, 4), "P": (n, 4, 4), "R": (n, 2, 2), "innovation": (n, 2), "S": (n, 2, 2), "mu": (n, 3)}
    out = {k: np.full(shape, np.nan) for k, shape in shapes.items()}
    updated = np.zeros(n, dtype=bool)
    keep, snapshots = set(int(k) for k in snapshot_steps), {}
    flt, last_r = None, None
    for k in range(n):
        z = z_all[k]
        finite = bool(np.all(np.isfinite(z)))
        if flt is None:
            if not finite:
                continue
            var = max(float(nominal[k]) ** 2, DEFAULT_FLOOR_M2)
            flt, last_r = ImmTrackFilter(z, times[k], var, settings), var * np.eye(2)
        else:
            flt.predict(times[k])
            if finite:
                z_pred, hph = flt.predicted_measurement()
                ctx = RContext(float(times[k]), z.copy(), z_pred, hph, float(nominal[k]),
                               None if true_sigma is None else float(true_sigma[k]))  # fmt: skip
                last_r = _safe_r(est.estimate(ctx), last_r)
                out["innovation"][k], out["S"][k] = flt.update(z, last_r)
                hx_post, hph_post = flt.predicted_measurement()
                est.feedback(ctx, z - hx_post, hph_post)
                out["R"][k], updated[k] = last_r, True
        out["x"][k][:2], out["x"][k][2:], out["P"][k] = flt.position_velocity()
        out["mu"][k] = flt.imm.mu
        if k in keep:
            snapshots[k] = flt.snapshot()
    return ImmFilterResult(times, out["x"], out["P"], out["R"], out["innovation"], out["S"], updated, "imm", "imm",
                           snapshots, out["mu"])  # fmt: skip
