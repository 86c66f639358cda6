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

from estimation import models
from estimation.r_base import MeasurementNoiseEstimator, RContext
from estimation.r_estimators import DEFAULT_FLOOR_M2, FixedR, clip_to_floor
from estimation.trajectory_filter import FilterResult, checked_series

MODES = ("cv", "ct", "stationary")  # the models, in the order of the mode probabilities
STATE_DIM = 5  # [x, y, vx, vy, omega]
H_IMM = np.array([[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0]])  # position measurement
SMALL_TURN_RAD = 1e-4  # |omega dt| [rad] below which the turn terms use their Taylor series (no 0/0)


@dataclass(frozen=True)
class ImmSettings:
    """Settings of the IMM filter.

    Tuned by a coordinate search (two rounds, then a check beyond the grid's edges) minimising the geometric mean
    of the RMSE (fixed R, nominal = true sigma) over seeds 100-105, disjoint from the benchmark's reported 0-19, of
    the maneuver cells (turns, figure-of-eight, stop-and-go; sigma 0.1 m), matched linear (0.05, 0.2 m), unicycle
    (0.2 m) and circular (0.05 m) motion, white noise. The CV mode ends with a small q (it is the "straight" mode;
    the turn and stationary modes take the maneuvers) and modes are left rarely (0.1 per second).

    Attributes:
        cv_accel_psd_m2ps3: white-acceleration PSD of the constant-velocity model [m^2/s^3].
        ct_accel_psd_m2ps3: white-acceleration PSD of the coordinated-turn model [m^2/s^3].
        ct_yaw_accel_psd_rad2ps3: PSD of the turn-rate random walk of the coordinated-turn model [rad^2/s^3].
        cv_yaw_psd_rad2ps3: PSD of the turn-rate random walk carried by the other models [rad^2/s^3].
        stationary_pos_psd_m2ps: PSD of the position random walk of the stationary model [m^2/s].
        stationary_speed_sigma_mps: velocity sigma the stationary model leaves after forgetting it [m/s].
        switch_rate_per_s: rate of leaving the current mode [1/s].
        initial_mode_probabilities: mode probabilities at the first measurement (cv, ct, stationary).
        init_speed_sigma_mps: prior sigma of each velocity component [m/s].
        init_yaw_rate_sigma_radps: prior sigma of omega [rad/s].
    """

    cv_accel_psd_m2ps3: float = 0.003
    ct_accel_psd_m2ps3: float = 0.1
    ct_yaw_accel_psd_rad2ps3: float = 0.03
    cv_yaw_psd_rad2ps3: float = 0.01
    stationary_pos_psd_m2ps: float = 0.001
    stationary_speed_sigma_mps: float = 0.05
    switch_rate_per_s: float = 0.1
    initial_mode_probabilities: tuple[float, float, float] = (0.6, 0.2, 0.2)
    init_speed_sigma_mps: float = 1.5
    init_yaw_rate_sigma_radps: float = 0.5


# --------------------------------------------------------------------------------------------------------------
# The three motion models on the common state
# --------------------------------------------------------------------------------------------------------------


def _turn_terms(w: float) -> tuple[float, float, float, float]:
    """sin(w)/w, (1 - cos w)/w and their derivatives in w (Taylor series near w = 0)."""
    if abs(w) < SMALL_TURN_RAD:
        return 1.0 - w * w / 6.0, w / 2.0, -w / 3.0, 0.5 - w * w / 8.0
    s, c = math.sin(w), math.cos(w)
    return s / w, (1.0 - c) / w, (w * c - s) / (w * w), (w * s - 1.0 + c) / (w * w)


def ct_motion_and_jacobian(x: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Coordinated turn over ``dt_s`` of x = [x, y, vx, vy, omega] (5,) and its Jacobian F (5, 5).

    With w = omega dt, a = sin(w)/w, b = (1 - cos w)/w (velocity rotated by w, position by its integral)::

        x'  = x + dt (a vx - b vy)          vx' = cos(w) vx - sin(w) vy
        y'  = y + dt (b vx + a vy)          vy' = sin(w) vx + cos(w) vy
        omega' = omega

    dF/domega uses da/dw and db/dw times dt (chain rule through w = omega dt).
    """
    px, py, vx, vy, om = (float(v) for v in x)
    w = om * dt_s
    a, b, da, db = _turn_terms(w)
    cw, sw = math.cos(w), math.sin(w)
    new = np.array([px + dt_s * (a * vx - b * vy), py + dt_s * (b * vx + a * vy), cw * vx - sw * vy,
                    sw * vx + cw * vy, om])  # fmt: skip
    f = np.eye(STATE_DIM)
    f[0, 2], f[0, 3], f[1, 2], f[1, 3] = dt_s * a, -dt_s * b, dt_s * b, dt_s * a
    f[2, 2], f[2, 3], f[3, 2], f[3, 3] = cw, -sw, sw, cw
    f[0, 4] = dt_s * dt_s * (da * vx - db * vy)
    f[1, 4] = dt_s * dt_s * (db * vx + da * vy)
    f[2, 4] = dt_s * (-sw * vx - cw * vy)
    f[3, 4] = dt_s * (cw * vx - sw * vy)
    return new, f


def cv_transition(dt_s: float) -> np.ndarray:
    """F (5, 5) of constant velocity on the common state: p' = p + v dt, v' = v, omega' = omega."""
    f = np.eye(STATE_DIM)
    f[:4, :4] = models.cv_transition(dt_s)
    return f


def stationary_transition() -> np.ndarray:
    """F (5, 5) of the stationary model: p' = p, v' = 0, omega' = omega."""
    return np.diag([1.0, 1.0, 0.0, 0.0, 1.0])


def process_noise(mode: str, dt_s: float, settings: ImmSettings) -> np.ndarray:
    """Q (5, 5) of ``mode`` over ``dt_s``: white acceleration (cv, ct), a position random walk (stationary).

    The turn rate takes a random walk of PSD ``ct_yaw_accel_psd_rad2ps3`` in ``ct`` and ``cv_yaw_psd_rad2ps3``
    otherwise: Q_omega = psd dt.
    """
    q = np.zeros((STATE_DIM, STATE_DIM))
    if mode == "stationary":
        q[0, 0] = q[1, 1] = settings.stationary_pos_psd_m2ps * dt_s
        q[2, 2] = q[3, 3] = settings.stationary_speed_sigma_mps**2
        q[4, 4] = settings.cv_yaw_psd_rad2ps3 * dt_s
        return q
    psd = settings.cv_accel_psd_m2ps3 if mode == "cv" else settings.ct_accel_psd_m2ps3
    q[:4, :4] = models.cv_process_noise(dt_s, psd)
    q[4, 4] = (settings.ct_yaw_accel_psd_rad2ps3 if mode == "ct" else settings.cv_yaw_psd_rad2ps3) * dt_s
    return q


def mode_motion(mode: str, x: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The motion x' = f(x) (5,) and F (5, 5) of ``mode`` over ``dt_s`` (F is the Jacobian for ``ct``)."""
    if mode == "ct":
        return ct_motion_and_jacobian(x, dt_s)
    f = cv_transition(dt_s) if mode == "cv" else stationary_transition()
    return f @ x, f


def transition_matrix(dt_s: float, settings: ImmSettings) -> np.ndarray:
    """Markov matrix M (3, 3), M[i, j] = P(mode i at k+1 | mode j at k) (filterpy's convention), over ``dt_s``."""
    n = len(MODES)
    leave = 1.0 - math.exp(-settings.switch_rate_per_s * max(dt_s, 0.0))
    m = np.full((n, n), leave / (n - 1))
    np.fill_diagonal(m, 1.0 - leave)
    return m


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
class ImmSnapshot:
    """The per-model posterior of an IMM at one step (what :func:`predict_path` starts from).

    Attributes:
        t_s: time of the state [s].
        xs: (3, 5) state of each mode.
        Ps: (3, 5, 5) covariance of each mode.
        mu: (3,) mode probabilities.
        settings: the filter's settings (process noise of each mode).
    """

    t_s: float
    xs: np.ndarray
    Ps: np.ndarray  # noqa: N815 - the covariances' usual name
    mu: np.ndarray
    settings: ImmSettings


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


def predict_path(snapshot: ImmSnapshot, lead_times_s: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Means (K, 2) and position covariances (K, 2, 2) of the IMM mixture at increasing lead times (K,) [s].

    Every mode is predicted by its own model (with its Q) and the modes are combined with the current mode
    probabilities (no switching within the horizon, the usual IMM prediction):
    m = sum_j mu_j m_j, P = sum_j mu_j (P_j + (m_j - m)(m_j - m)^T).
    """
    lead = np.asarray(lead_times_s, dtype=float)
    means, covs = np.zeros((len(lead), 2)), np.zeros((len(lead), 2, 2))
    per_mode = []
    for j, mode in enumerate(MODES):
        x, p, t_prev = snapshot.xs[j].copy(), snapshot.Ps[j].copy(), 0.0
        mj, pj = np.empty((len(lead), 2)), np.empty((len(lead), 2, 2))
        for k, t in enumerate(lead):
            x, f = mode_motion(mode, x, float(t) - t_prev)
            p = f @ p @ f.T + process_noise(mode, float(t) - t_prev, snapshot.settings)
            mj[k], pj[k], t_prev = x[:2], p[:2, :2], float(t)
        per_mode.append((mj, pj))
        means += snapshot.mu[j] * mj
    for j, (mj, pj) in enumerate(per_mode):
        d = mj - means
        covs += snapshot.mu[j] * (pj + d[:, :, None] * d[:, None, :])
    return means, covs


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
