"""The motion models of the IMM (constant velocity, coordinated turn, near-stationary) and its path prediction.

Pure numpy: the tracker's stacked IMM (:mod:`estimation.tracker`) and the single-target filterpy IMM
(:mod:`estimation.imm`) both take their models from here, so an episode that does not run an IMM never imports
filterpy (whose package import pulls in ``scipy.stats``, about 0.3 s). The state, the models and the mode chain are
described in :mod:`estimation.imm`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from estimation import models
from estimation.field_types import check_field_types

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

    def __post_init__(self) -> None:
        """Refuse a setting of the wrong type, naming it."""
        check_field_types(self, "IMM settings")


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
