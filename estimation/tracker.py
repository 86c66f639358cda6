"""Multi-obstacle EKF tracker (filterpy) with pluggable R estimators, and a single-target filter for experiments.

One tick of :class:`EkfTracker` reads top to bottom:

1. predict every track to the tick time with its motion model (``"cv"`` or ``"unicycle"``, see
   :mod:`estimation.models`);
2. gate each track-detection pair with a chi-square test on the Mahalanobis distance
   d^2 = y^T S^-1 y, y = z - H x^-, S = H P^- H^T + R (R: the track's last R), threshold chi2.ppf(p, 2);
3. global-nearest-neighbour assignment (``scipy.optimize.linear_sum_assignment``) on the negative
   log-likelihood d^2 + ln det S, confirmed tracks first, then tentative ones on the leftover detections;
4. update every assigned track with the R its own estimator returns (one instance per track);
5. leftover detections start tentative tracks; a tentative track is confirmed after ``confirm_hits`` hits in its
   first ``confirm_window`` ticks (else dropped); tracks coast (covariance grows by Q) when missed and are
   deleted ``delete_after_s`` after their last update.

Non-finite detections are dropped before anything else, so NaN/inf never reaches a filter. Only confirmed tracks
are returned. :func:`filter_trajectory` runs the same per-track filter (or the particle filter of
:mod:`estimation.pf`) over one target's measurement series.

A unicycle track starts life as a constant-velocity filter: its heading and speed are unobservable from a single
position, so after ``unicycle_init_updates`` updates the CV state is converted (``models.cv_to_unicycle``).

Speed: a step costs well under a millisecond for a handful of tracks because nothing runs per track that can run
on all of them at once: the filters are predicted and updated as stacked batches per motion model
(:func:`predict_filters`, :func:`update_filters`), gating is one (tracks x detections) array expression, and
:meth:`EkfTracker.predict_paths` propagates every held track together (closed form over the horizon for CV).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment
from scipy.special import chdtri  # chi2 quantiles without importing scipy.stats (~0.5 s)

from estimation import models
from estimation.interfaces import (
    EstimatorInput,
    ObstacleEstimator,
    PredictedPath,
    TrackEstimate,
    constant_velocity_prediction,
)
from estimation.r_base import MeasurementNoiseEstimator, RContext
from estimation.r_estimators import DEFAULT_FLOOR_M2, R_ESTIMATORS, clip_to_floor, make_r_estimator

OUT_OF_GATE_COST = 1e9  # assignment cost of a pair outside the gate (finite: linear_sum_assignment needs it)


@dataclass(frozen=True)
class TrackerSettings:
    """Settings of the EKF tracker and of :func:`filter_trajectory`.

    Attributes:
        motion_model: ``"cv"`` (constant velocity) or ``"unicycle"`` (coordinated turn, eq. 7-8).
        accel_psd_m2ps3: PSD q of the white (longitudinal) acceleration noise [m^2/s^3].
        yaw_accel_psd_rad2ps3: PSD of the white angular acceleration noise, unicycle only [rad^2/s^3].
        gate_probability: probability mass of the chi-square validation gate (2 dof).
        handover_probability: a newly confirmed track inside this chi-square gate (2 dof) of a confirmed track that
            missed its detection this tick is handed to that track instead of getting a new id (0: never).
        confirm_hits: hits needed to confirm a tentative track.
        confirm_window: ticks since birth within which those hits must come, else the tentative track is dropped.
        delete_after_s: a track is deleted when this long without an update [s].
        init_speed_sigma_mps: prior sigma of each velocity component of a new track [m/s].
        init_yaw_rate_sigma_radps: prior sigma of omega when a unicycle track is started [rad/s].
        unicycle_init_updates: updates a unicycle track spends as a CV filter before conversion.
        radius_m: obstacle radius reported in every :class:`TrackEstimate` [m].
        truth_match_m: a confirmed track takes the id of the nearest true obstacle within this distance [m].
    """

    motion_model: str = "cv"
    accel_psd_m2ps3: float = 0.5
    yaw_accel_psd_rad2ps3: float = 0.5
    gate_probability: float = 0.99
    handover_probability: float = 0.9999
    confirm_hits: int = 3
    confirm_window: int = 5
    delete_after_s: float = 1.0
    init_speed_sigma_mps: float = 1.5
    init_yaw_rate_sigma_radps: float = 0.5
    unicycle_init_updates: int = 3
    radius_m: float = 0.3
    truth_match_m: float = 1.0

    def __post_init__(self):
        models.check_model(self.motion_model)
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must be in (0, 1), got {self.gate_probability}")
        if not 0.0 <= self.handover_probability < 1.0:
            raise ValueError(f"handover_probability must be in [0, 1), got {self.handover_probability}")
        if not 1 <= self.confirm_hits <= self.confirm_window:
            raise ValueError(f"need 1 <= confirm_hits <= confirm_window, got {self.confirm_hits}/{self.confirm_window}")
        if self.delete_after_s <= 0.0 or self.accel_psd_m2ps3 < 0.0 or self.yaw_accel_psd_rad2ps3 < 0.0:
            raise ValueError("delete_after_s must be > 0 and the noise PSDs >= 0")


def _safe_r(r: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The estimator's R made symmetric PD; a malformed or non-finite R falls back to ``fallback``.

    Same result as ``clip_to_floor(r, DEFAULT_FLOOR_M2)``, whose eigen-decomposition is skipped when the closed-form
    smallest eigenvalue of the symmetrised 2x2 R is clearly above the floor (the R is then returned symmetrised).
    """
    r = np.asarray(r, dtype=float)
    if r.shape != (2, 2):
        return fallback.copy()
    (r00, r01), (r10, r11) = r.tolist()
    if not (math.isfinite(r00) and math.isfinite(r01) and math.isfinite(r10) and math.isfinite(r11)):
        return fallback.copy()
    off = 0.5 * (r01 + r10)
    mid, half = 0.5 * (r00 + r11), 0.5 * (r00 - r11)
    lam_min = mid - math.sqrt(half * half + off * off)
    margin = 1e-9 * (abs(r00) + abs(r11) + abs(off)) + 1e-6 * DEFAULT_FLOOR_M2  # >> closed-form rounding error
    if lam_min > DEFAULT_FLOOR_M2 + margin:
        return np.array([[0.5 * (r00 + r00), off], [off, 0.5 * (r11 + r11)]])  # clip_to_floor's 0.5 (R + R^T)
    return clip_to_floor(r, DEFAULT_FLOOR_M2)


@functools.lru_cache(maxsize=32)
def _cv_f_q(dt_s: float, accel_psd_m2ps3: float) -> tuple[np.ndarray, np.ndarray]:
    """Read-only F and Q of the constant-velocity model over ``dt_s`` (cached: every track of a tick shares dt)."""
    f, q = models.cv_transition(dt_s), models.cv_process_noise(dt_s, accel_psd_m2ps3)
    f.setflags(write=False)
    q.setflags(write=False)
    return f, q


_ADJ_SIGN = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _gate_d2(track: ObstacleTrack, z: np.ndarray) -> float:
    """Squared Mahalanobis distance of a position z (2,) from a track, in its gate S = H P H^T + R (its last R)."""
    y = z - track.filter.kf.x[:2, 0]
    return float(y @ _inv_2x2(track.filter.kf.P[:2, :2] + track.last_r) @ y)


def _inv_2x2(s: np.ndarray) -> np.ndarray:
    """Closed-form inverse of a stack (..., 2, 2) of 2x2 matrices (``np.linalg.inv`` costs several times more)."""
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    return s[..., ::-1, ::-1].swapaxes(-1, -2) * _ADJ_SIGN / det[..., None, None]  # adjugate / det


class KalmanTrackFilter:
    """The (extended) Kalman filter of one target, held in a ``filterpy.kalman.KalmanFilter`` (x, P, F, Q, R, H).

    Prediction: x = f(x, dt), P = F P F^T + Q with F the (CV: exact, unicycle: Jacobian) transition. Update: the
    standard Kalman update in the Joseph form P = (I - KH) P (I - KH)^T + K R K^T, so P stays symmetric PSD even
    with an adaptive, suboptimal R (H is linear for both models).

    Both are written out (:func:`predict_filters`, :func:`update_filters`) on the filterpy container rather than
    calling ``KalmanFilter.predict`` / ``update``: with 4x4 and 2x2 matrices filterpy's generic machinery (reshaping
    z, ``np.linalg.inv`` of S, prior and posterior copies, ``deepcopy(z)``) costs several times the arithmetic, and a
    tracker step runs it for every track; written out, the tracker also runs all its tracks in one stacked batch.
    The equations and the attributes they leave behind (x, P, F, Q, R, y, S, SI, K) are filterpy's.
    """

    def __init__(self, z: np.ndarray, t_s: float, pos_var_m2: float, settings: TrackerSettings):
        self.settings = settings
        self.model = "cv"
        self.t_s = float(t_s)
        self.n_updates = 0
        v_var = settings.init_speed_sigma_mps**2
        self.kf = self._new_kf(
            "cv", np.array([z[0], z[1], 0.0, 0.0]), np.diag([pos_var_m2, pos_var_m2, v_var, v_var]), pos_var_m2
        )

    @staticmethod
    def _new_kf(model: str, x: np.ndarray, p: np.ndarray, r_var: float) -> KalmanFilter:
        """A filterpy KalmanFilter for ``model`` holding state ``x`` and covariance ``p``."""
        n = models.STATE_DIM[model]
        kf = KalmanFilter(dim_x=n, dim_z=2)
        kf.x = np.asarray(x, dtype=float).reshape(n, 1)
        kf.P = np.asarray(p, dtype=float).copy()
        kf.H = models.measurement_matrix(model)
        kf.R = r_var * np.eye(2)
        return kf

    @property
    def x(self) -> np.ndarray:
        """Current state (n,) in the filter's own model."""
        return self.kf.x.ravel()

    @property
    def P(self) -> np.ndarray:  # noqa: N802 - filterpy's name
        """Current state covariance (n, n)."""
        return self.kf.P

    def predict(self, t_s: float) -> None:
        """Predict to ``t_s`` (no-op when ``t_s`` is not after the filter's time)."""
        predict_filters([self], t_s)

    def predicted_measurement(self) -> tuple[np.ndarray, np.ndarray]:
        """z_pred = H x (2,) and H P H^T (2, 2) at the current (prior) state (H picks the position)."""
        return self.kf.x[:2, 0].copy(), self.kf.P[:2, :2].copy()

    def update(self, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Kalman update with measurement ``z`` and covariance ``r``; returns (y, S), or ``None`` if rejected.

        A non-finite result (which a finite z and PD R cannot produce, but a pathological P could) leaves the
        filter at its prior, so a bad update never corrupts the track.
        """
        return update_filters([self], [z], [r])[0]

    def _after_update(self, r: np.ndarray) -> None:
        """Bookkeeping of an accepted update: wrap the heading, keep R, count; start the unicycle filter when due."""
        if self.model == "unicycle":
            self.kf.x[2, 0] = (self.kf.x[2, 0] + math.pi) % (2.0 * math.pi) - math.pi  # models.wrap_angle
        self.kf.R = r
        self.n_updates += 1
        if self.settings.motion_model == "unicycle" and self.model == "cv":
            if self.n_updates >= self.settings.unicycle_init_updates:
                x5, p5 = models.cv_to_unicycle(self.x, self.P, self.settings.init_yaw_rate_sigma_radps)
                self.kf = self._new_kf("unicycle", x5, p5, float(np.mean(np.diag(r))))
                self.model = "unicycle"

    def position_velocity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (2,), velocity (2,) and the (4, 4) covariance of [x, y, vx, vy]."""
        return filter_states([self])[0]

    def predict_path(self, horizon_steps: int, dt_s: float, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Times (K,), means (K, 2) and position covariances (K, 2, 2) at t_s + k dt_s, k = 1..K (with Q)."""
        times, means, covs = predict_filter_paths([self], horizon_steps, dt_s, t_s)
        return times, means[0], covs[0]


def _groups(filters: list[KalmanTrackFilter]) -> list[list[int]]:
    """Indices of ``filters`` grouped by motion model and settings (each group runs as one stacked batch)."""
    groups: dict[tuple[str, int], list[int]] = {}
    for i, flt in enumerate(filters):
        groups.setdefault((flt.model, id(flt.settings)), []).append(i)
    return list(groups.values())


def predict_filters(filters: list[KalmanTrackFilter], t_s: float) -> None:
    """Predict every filter to ``t_s`` (those not before ``t_s`` stay): x = f(x, dt), P = F P F^T + Q, stacked.

    Constant velocity: filterpy's linear predict (alpha = 1) with F and Q cached per dt. Unicycle: the EKF
    prediction, the mean through f itself and P through its Jacobian F (filterpy would propagate the mean with F x).
    """
    t = float(t_s)
    todo = [flt for flt in filters if t - flt.t_s > 0.0]
    for idx in _groups(todo):
        group = [todo[i] for i in idx]
        s = group[0].settings
        dts = [t - flt.t_s for flt in group]
        x = np.array([flt.kf.x for flt in group])  # (N, n, 1)
        if group[0].model == "cv":
            fq = [_cv_f_q(dt, s.accel_psd_m2ps3) for dt in dict.fromkeys(dts)]
            if len(fq) == 1:  # the usual case: every track was last predicted at the previous tick
                F, Q = fq[0]  # filterpy's names; read-only, shared by the group
                Fs, Qs = [F] * len(group), [Q] * len(group)
            else:
                Fs, Qs = zip(*(_cv_f_q(dt, s.accel_psd_m2ps3) for dt in dts), strict=True)
                F, Q = np.array(Fs), np.array(Qs)
            x = F @ x
        else:
            x, F, Q = models.unicycle_predict_batch(x[:, :, 0], dts, s.accel_psd_m2ps3, s.yaw_accel_psd_rad2ps3)
            x, Fs, Qs = x[:, :, None], list(F), list(Q)
        P = F @ np.array([flt.kf.P for flt in group]) @ F.swapaxes(-1, -2) + Q
        for flt, f, q, xi, pi in zip(group, Fs, Qs, x, P, strict=True):
            flt.kf.F, flt.kf.Q, flt.kf.x, flt.kf.P = f, q, xi, pi
            flt.t_s = t


def update_filters(filters: list[KalmanTrackFilter], zs, rs) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Kalman-update each filter with its measurement z (2,) and covariance R (2, 2), stacked per model.

    Per filter, (y, S) of the update, or ``None`` where the result was non-finite (that filter keeps its prior).
    """
    results: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(filters)
    z_all = np.asarray(zs, dtype=float).reshape(-1, 2, 1)
    r_all = np.asarray(rs, dtype=float).reshape(-1, 2, 2)
    for idx in _groups(filters):
        group = [filters[i] for i in idx]
        kf0 = group[0].kf
        R = r_all[idx]
        x = np.array([flt.kf.x for flt in group])
        P = np.array([flt.kf.P for flt in group])
        y, S, SI, K, x_post, P_post = _joseph_update(x, P, z_all[idx], R, kf0.H, kf0._I)
        ok = (np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(P_post).all(axis=(1, 2))).tolist()
        P_post = 0.5 * (P_post + P_post.swapaxes(-1, -2))
        for n, (i, flt) in enumerate(zip(idx, group, strict=True)):
            if ok[n]:
                kf = flt.kf
                kf.y, kf.S, kf.SI, kf.K, kf.x, kf.P = y[n], S[n], SI[n], K[n], x_post[n], P_post[n]
                results[i] = y[n, :, 0], S[n]
                flt._after_update(R[n])
    return results


def _joseph_update(x, P, z, R, H, I):  # noqa: E741 - textbook names
    """Stacked Kalman update (filterpy's equations): y, S, S^-1, K, x_post, P_post (Joseph form, not symmetrised).

    y = z - H x, S = H P H^T + R, K = P H^T S^-1, x_post = x + K y, P_post = (I - KH) P (I - KH)^T + K R K^T,
    with H x = x[:2] and P H^T = P[:, :2] (H picks the position) and the closed-form 2x2 inverse of S.
    """
    y = z - x[:, :2]
    PHT = P[:, :, :2]
    S = PHT[:, :2] + R
    SI = _inv_2x2(S)
    K = PHT @ SI
    I_KH = I - K @ H
    P_post = I_KH @ P @ I_KH.swapaxes(-1, -2) + K @ R @ K.swapaxes(-1, -2)
    return y, S, SI, K, x + K @ y, P_post


def filter_states(filters: list[KalmanTrackFilter]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per filter: position (2,), velocity (2,) and the (4, 4) covariance of [x, y, vx, vy]."""
    x4, p4 = _stacked_states(filters)
    return list(zip(x4[:, :2], x4[:, 2:], p4, strict=True))


def _stacked_states(filters: list[KalmanTrackFilter]) -> tuple[np.ndarray, np.ndarray]:
    """States [x, y, vx, vy] (N, 4) and their covariances (N, 4, 4) of N filters, computed per model in one batch.

    For the unicycle the covariance is first-order, J P J^T (as :func:`estimation.models.to_position_velocity`).
    """
    x4, p4 = np.empty((len(filters), 4)), np.empty((len(filters), 4, 4))
    for idx in _groups(filters):
        group = [filters[i] for i in idx]
        x = np.array([flt.kf.x[:, 0] for flt in group])
        p = np.array([flt.kf.P for flt in group])
        if group[0].model == "unicycle":
            x, p = _unicycle_states_to_cv(x, p)
        x4[idx], p4[idx] = x, p
    return x4, 0.5 * (p4 + p4.swapaxes(-1, -2))


def _unicycle_states_to_cv(x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`estimation.models.unicycle_to_cv` and J P J^T of a batch of unicycle states (N, 5), (N, 5, 5)."""
    theta, v = x[:, 2], x[:, 3]
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    j = np.zeros((len(x), 4, 5))
    j[:, 0, 0] = j[:, 1, 1] = 1.0
    j[:, 2, 2], j[:, 2, 3], j[:, 3, 2], j[:, 3, 3] = -v * sin_t, cos_t, v * cos_t, sin_t
    x4 = np.empty((len(x), 4))
    x4[:, :2], x4[:, 2], x4[:, 3] = x[:, :2], v * cos_t, v * sin_t
    return x4, j @ p @ j.swapaxes(-1, -2)


def predict_filter_paths(
    filters: list[KalmanTrackFilter], horizon_steps: int, dt_s: float, t_s: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (K,), means (N, K, 2) and position covariances (N, K, 2, 2) of N filters at t_s + k dt_s, k = 1..K.

    Every filter is first predicted from its own time to t_s + dt_s (no step when it is already there or later),
    then by dt_s per point, adding Q at every step. The filters are processed in one batch per motion model.
    """
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
    times = t_s + dt_s * np.arange(1, horizon_steps + 1)
    means = np.empty((len(filters), horizon_steps, 2))
    covs = np.empty((len(filters), horizon_steps, 2, 2))
    for idx in _groups(filters):
        group = [filters[i] for i in idx]
        x = np.array([flt.kf.x[:, 0] for flt in group])
        p = np.array([flt.kf.P for flt in group])
        first = np.maximum(float(times[0]) - np.array([flt.t_s for flt in group]), 0.0)  # may sit before t_s
        predict = _cv_paths if group[0].model == "cv" else _unicycle_paths
        means[idx], covs[idx] = predict(x, p, first, horizon_steps, dt_s, group[0].settings)
    covs = 0.5 * (covs + covs.swapaxes(-1, -2))
    return times, means, covs


def _cv_paths(x, p, first, horizon_steps, dt_s, settings):
    """Constant-velocity paths of a batch, in closed form over the horizon.

    With T the time from the filter to a point, k one-step predictions compose exactly (white acceleration):
    x(T) = F(T) x, P(T) = F(T) P F(T)^T + Q(T), whose position block is
    Pxx + T (Pxv + Pvx) + T^2 Pvv + q T^3/3 I.
    """
    tau = first[:, None] + dt_s * np.arange(horizon_steps)[None, :]  # (N, K)
    means = x[:, None, :2] + tau[..., None] * x[:, None, 2:]
    cross = p[:, :2, 2:] + p[:, 2:, :2]
    covs = (
        p[:, None, :2, :2]
        + tau[..., None, None] * cross[:, None]
        + (tau**2)[..., None, None] * p[:, None, 2:, 2:]
        + (settings.accel_psd_m2ps3 * tau**3 / 3.0)[..., None, None] * np.eye(2)
    )
    return means, covs


def _unicycle_paths(x, p, first, horizon_steps, dt_s, settings):
    """Unicycle paths of a batch: EKF propagation step by step (F and Q at each step's prior state)."""
    means = np.empty((len(x), horizon_steps, 2))
    covs = np.empty((len(x), horizon_steps, 2, 2))
    qa, qy = settings.accel_psd_m2ps3, settings.yaw_accel_psd_rad2ps3
    for k in range(horizon_steps):
        x, f, q = models.unicycle_predict_batch(x, first if k == 0 else dt_s, qa, qy)
        p = f @ p @ f.swapaxes(-1, -2) + q
        means[:, k], covs[:, k] = x[:, :2], p[:, :2, :2]
    return means, covs


# --------------------------------------------------------------------------------------------------------------
# Multi-obstacle tracker
# --------------------------------------------------------------------------------------------------------------


@dataclass
class ObstacleTrack:
    """A track inside :class:`EkfTracker`: its filter, its own R estimator and its bookkeeping.

    Attributes:
        filter: the track's Kalman filter.
        r_estimator: the track's own R estimator instance.
        last_r: R used at the last update (also the R of the gate) [m^2].
        last_update_s: time of the last update (or birth) [s].
        born_s: time of birth [s].
        hits: per tick since birth, whether a detection was assigned (tentative tracks).
        track_id: stable id once confirmed, ``None`` while tentative.
    """

    filter: KalmanTrackFilter
    r_estimator: MeasurementNoiseEstimator
    last_r: np.ndarray
    last_update_s: float
    born_s: float
    hits: list[bool] = field(default_factory=lambda: [True])
    track_id: int | None = None

    @property
    def confirmed(self) -> bool:
        """Whether the track has been confirmed (has an id)."""
        return self.track_id is not None


def _track_priors(tracks: list[ObstacleTrack]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stacked z_pred = H x (T, 2), H P H^T (T, 2, 2) and gate covariance S = H P H^T + last R (T, 2, 2)."""
    z_pred = np.array([tr.filter.kf.x[:2, 0] for tr in tracks]).reshape(-1, 2)
    hph = np.array([tr.filter.kf.P[:2, :2] for tr in tracks]).reshape(-1, 2, 2)
    return z_pred, hph, hph + np.array([tr.last_r for tr in tracks]).reshape(-1, 2, 2)


def _stacked_gate_costs(z_pred: np.ndarray, s_mat: np.ndarray, detections: np.ndarray, gate_d2: float) -> np.ndarray:
    """(T, M) negative log-likelihood costs of T tracks and M detections; pairs outside the gate: OUT_OF_GATE_COST.

    From stacked z_pred (T, 2) and S = H P H^T + R (T, 2, 2): d2_ij = y_ij^T S_i^-1 y_ij with y_ij = z_j - z_pred_i
    and the closed-form 2x2 inverse, cost d2_ij + ln det S_i; computed as (M, T) on per-track vectors, transposed.
    """
    a, b, c, d = s_mat.reshape(-1, 4).T.copy()  # S = [[a, b], [c, d]] per track, (T,) each
    det = a * d - b * c
    y0 = detections[:, 0, None] - z_pred[:, 0]  # (M, T)
    y1 = detections[:, 1, None] - z_pred[:, 1]
    d2 = (y0 * y0 * d - y0 * y1 * (b + c) + y1 * y1 * a) / det
    return np.where(d2 <= gate_d2, d2 + np.log(det), OUT_OF_GATE_COST).T


def associate(
    tracks: list[ObstacleTrack], detections: np.ndarray, gate_d2: float
) -> tuple[list[tuple[int, int]], list[int]]:
    """Gate and assign (GNN); returns (track index, detection index) pairs and the unassigned detection indices."""
    if not tracks or len(detections) == 0:
        return [], list(range(len(detections)))
    z_pred, _, s_mat = _track_priors(tracks)
    return _assign(z_pred, s_mat, detections, gate_d2)


def _assign(
    z_pred: np.ndarray, s_mat: np.ndarray, detections: np.ndarray, gate_d2: float
) -> tuple[list[tuple[int, int]], list[int]]:
    """:func:`associate` from stacked track priors (see :func:`_stacked_gate_costs`)."""
    if len(z_pred) == 0 or len(detections) == 0:
        return [], list(range(len(detections)))
    costs = _stacked_gate_costs(z_pred, s_mat, detections, gate_d2)
    rows, cols = linear_sum_assignment(costs)
    inside = (costs[rows, cols] < OUT_OF_GATE_COST).tolist()
    pairs = [(i, j) for i, j, ok in zip(rows.tolist(), cols.tolist(), inside, strict=True) if ok]
    used = {j for _, j in pairs}
    return pairs, [j for j in range(len(detections)) if j not in used]


def _finite_detections(detections_m) -> np.ndarray:
    """Detections as an (M, 2) float array with every non-finite row dropped."""
    det = np.array(detections_m, dtype=float).reshape(-1, 2)
    finite = np.isfinite(det)
    return det if finite.all() else det[finite.all(axis=1)]


class EkfTracker(ObstacleEstimator):
    """Multi-obstacle EKF tracker: gating, GNN association, per-track R estimators, M-of-N birth, timed deletion.

    Args:
        settings: tracker settings (motion model, process noise, gate, birth and deletion).
        r_factory: zero-argument factory of the R estimator each new track gets; default the fixed (nominal) R.
    """

    name = "ekf"

    def __init__(
        self,
        settings: TrackerSettings | None = None,
        r_factory: Callable[[], MeasurementNoiseEstimator] | None = None,
    ):
        self.settings = settings or TrackerSettings()
        self.r_factory = r_factory or (lambda: make_r_estimator("fixed"))
        self.gate_d2 = float(chdtri(2, 1.0 - self.settings.gate_probability))  # chi2.ppf(p, 2)
        self.handover_d2 = float(chdtri(2, 1.0 - self.settings.handover_probability))
        self.reset()

    def reset(self) -> None:
        """Forget every track and restart the id counter."""
        self.tracks: list[ObstacleTrack] = []
        self._next_id = 0

    def step(self, tick: EstimatorInput) -> list[TrackEstimate]:
        """Predict to ``tick.t_s``, associate and update with its detections; return the confirmed tracks."""
        t = float(tick.t_s)
        detections = _finite_detections(tick.detections_m)
        predict_filters([tr.filter for tr in self.tracks], t)
        z_pred, hph, s_gate = _track_priors(self.tracks)
        confirmed = [i for i, tr in enumerate(self.tracks) if tr.confirmed]
        tentative = [i for i, tr in enumerate(self.tracks) if not tr.confirmed]
        pairs, free = _assign(z_pred[confirmed], s_gate[confirmed], detections, self.gate_d2)
        assigned = {confirmed[i]: j for i, j in pairs}  # track index -> detection index
        pairs_t, free_t = _assign(z_pred[tentative], s_gate[tentative], detections[free], self.gate_d2)
        assigned.update({tentative[i]: free[j] for i, j in pairs_t})
        self._update_tracks(sorted(assigned.items()), detections, z_pred, hph, tick)
        for i, tr in enumerate(self.tracks):
            if not tr.confirmed:
                tr.hits.append(i in assigned)
        self._confirm_and_delete(t)
        for j in free_t:
            self._birth(detections[free[j]], tick)
        self._confirm_and_delete(t)
        return self.estimates(tick)

    def _contexts(self, z: np.ndarray, z_pred: np.ndarray, hph: np.ndarray, tick: EstimatorInput) -> list[RContext]:
        """The R contexts of updates with measurements ``z`` (U, 2) of tracks at priors z_pred (U, 2), hph (U, 2, 2)."""
        robot = np.asarray(tick.robot_xy_m, dtype=float).ravel()
        if robot.size >= 2 and np.all(np.isfinite(robot[:2])):
            ranges = np.hypot(z[:, 0] - robot[0], z[:, 1] - robot[1]).tolist()
        else:
            ranges = [None] * len(z)
        t, nominal, true_sigma = tick.t_s, tick.nominal_sigma_m, tick.true_sigma_m
        return [
            RContext(t, zu, zp, hp, nominal, true_sigma, rng)
            for zu, zp, hp, rng in zip(z, z_pred, hph, ranges, strict=True)
        ]

    def _update_tracks(
        self,
        updates: list[tuple[int, int]],
        detections: np.ndarray,
        z_pred: np.ndarray,
        hph: np.ndarray,
        tick: EstimatorInput,
    ) -> None:
        """Update each (track index, detection index) with the track's own R, then feed the residual back.

        ``z_pred`` (N, 2) and ``hph`` (N, 2, 2) are the priors of all N tracks, H x and H P H^T.

        Each track has its own estimator, so asking all of them for R first, then updating all filters in one
        batch, then feeding back gives each estimator the same calls as a track-by-track loop. Contexts get
        their own copies of z, z_pred and H P H^T (rows of arrays made for this tick).
        """
        if not updates:
            return
        tracks = [self.tracks[i] for i, _ in updates]
        rows, cols = [i for i, _ in updates], [j for _, j in updates]
        ctxs = self._contexts(detections[cols], z_pred[rows], hph[rows], tick)
        rs = [_safe_r(tr.r_estimator.estimate(ctx), tr.last_r) for tr, ctx in zip(tracks, ctxs, strict=True)]
        filters = [tr.filter for tr in tracks]
        results = update_filters(filters, detections[cols], rs)
        residual = detections[cols] - np.array([flt.kf.x[:2, 0] for flt in filters])  # z - H x_post
        hph_post = np.array([flt.kf.P[:2, :2] for flt in filters])
        t = float(tick.t_s)
        for u, (tr, ctx, r, result) in enumerate(zip(tracks, ctxs, rs, results, strict=True)):
            if result is None:
                continue
            tr.r_estimator.feedback(ctx, residual[u], hph_post[u])
            tr.last_r = r
            tr.last_update_s = t

    def _birth(self, z: np.ndarray, tick: EstimatorInput) -> None:
        """Start a tentative track at detection ``z`` (position variance = nominal sigma^2)."""
        var = max(float(tick.nominal_sigma_m) ** 2, DEFAULT_FLOOR_M2)
        est = self.r_factory()
        est.reset()
        flt = KalmanTrackFilter(z, tick.t_s, var, self.settings)
        self.tracks.append(ObstacleTrack(flt, est, var * np.eye(2), float(tick.t_s), float(tick.t_s)))

    def _confirm_and_delete(self, t_s: float) -> None:
        """Confirm tentative tracks with enough hits (or hand them to a coasting track), drop failed and stale ones."""
        s = self.settings
        kept = []
        for tr in self.tracks:
            if not tr.confirmed and sum(tr.hits[: s.confirm_window]) >= s.confirm_hits:
                heir = self._coasting_track_at(tr, t_s)
                if heir is not None:
                    heir.filter, heir.r_estimator, heir.last_r = tr.filter, tr.r_estimator, tr.last_r
                    heir.last_update_s = tr.last_update_s
                    continue  # the coasting track lives on with the new track's state (and keeps its id)
                tr.track_id = self._next_id
                self._next_id += 1
            failed = not tr.confirmed and len(tr.hits) >= s.confirm_window
            if not failed and t_s - tr.last_update_s <= s.delete_after_s:
                kept.append(tr)
        self.tracks = [tr for tr in kept if not self._superseded(tr, kept, t_s)]

    def _superseded(self, tr: ObstacleTrack, tracks: list[ObstacleTrack], t_s: float) -> bool:
        """A confirmed track that missed this tick while another confirmed track, updated now, is inside its gate.

        The updated track holds the detections the coasting one would need: two tracks on one obstacle, of which
        the coasting one only drifts on a stale velocity until ``delete_after_s``; it goes now.
        """
        if not tr.confirmed or tr.last_update_s >= t_s or self.handover_d2 <= 0.0:
            return False
        return any(
            _gate_d2(tr, other.filter.kf.x[:2, 0]) < self.handover_d2
            for other in tracks
            if other is not tr and other.confirmed and other.last_update_s >= t_s
        )

    def _coasting_track_at(self, new: ObstacleTrack, t_s: float) -> ObstacleTrack | None:
        """The confirmed track, missed this tick, whose own gate (at ``handover_probability``) holds ``new``.

        A confirmed track that coasts on a stale velocity loses its obstacle's detections, which start a second
        track on the same obstacle; when that one is confirmed, the coasting track takes its state instead, so the
        obstacle keeps one track and its id (without this, about 5-10 % of obstacle-ticks in the paper's scenarios
        had a duplicate track for up to ``delete_after_s``).
        """
        z = new.filter.kf.x[:2, 0]
        best, best_d2 = None, self.handover_d2
        for tr in self.tracks:
            if not tr.confirmed or tr.last_update_s >= t_s:
                continue
            if (d2 := _gate_d2(tr, z)) < best_d2:
                best, best_d2 = tr, d2
        return best

    def estimates(self, tick: EstimatorInput | None = None) -> list[TrackEstimate]:
        """The confirmed tracks as :class:`TrackEstimate` (truth ids matched by distance when ``tick`` has truth)."""
        confirmed = [tr for tr in self.tracks if tr.confirmed]
        x4, p4 = _stacked_states([tr.filter for tr in confirmed])
        truth_ids = self._match_truth(x4[:, :2], tick)
        radius = self.settings.radius_m
        return [
            TrackEstimate(tr.track_id, pos, vel, cov, tr.last_r.copy(), radius, truth_id)
            for tr, pos, vel, cov, truth_id in zip(confirmed, x4[:, :2], x4[:, 2:], p4, truth_ids, strict=True)
        ]

    def _match_truth(self, positions: np.ndarray, tick: EstimatorInput | None) -> list[int | None]:
        """Per position (N, 2), the id of the nearest true obstacle within ``truth_match_m``, else ``None``."""
        if len(positions) == 0 or tick is None or tick.truth is None or len(tick.truth.ids) == 0:
            return [None] * len(positions)
        truth = np.asarray(tick.truth.positions_m, dtype=float)
        dx, dy = truth[:, 0] - positions[:, 0, None], truth[:, 1] - positions[:, 1, None]
        dist = np.sqrt(dx * dx + dy * dy)  # (tracks, truths), np.linalg.norm's arithmetic
        inside = (dist.min(axis=1) <= self.settings.truth_match_m).tolist()
        ids = np.asarray(tick.truth.ids).tolist()
        return [int(ids[k]) if ok else None for k, ok in zip(dist.argmin(axis=1).tolist(), inside, strict=True)]

    def predict_paths(
        self, tracks: list[TrackEstimate], horizon_steps: int, dt_s: float, t_s: float
    ) -> list[PredictedPath]:
        """Predicted means and position covariances of ``tracks`` over the horizon, with this tracker's model and Q.

        Tracks this tracker does not hold (e.g. made elsewhere) fall back to the constant-velocity prediction
        with the same acceleration PSD. The held ones are predicted in one batch (:func:`predict_filter_paths`).
        """
        by_id = {tr.track_id: tr for tr in self.tracks if tr.confirmed}
        held = [k for k, est in enumerate(tracks) if est.track_id in by_id]
        paths: list[PredictedPath | None] = [None] * len(tracks)
        if held:
            filters = [by_id[tracks[k].track_id].filter for k in held]
            times, means, covs = predict_filter_paths(filters, horizon_steps, dt_s, t_s)
            for n, k in enumerate(held):
                est = tracks[k]
                paths[k] = PredictedPath(est.track_id, times.copy(), means[n], covs[n], est.radius_m)
        for k, est in enumerate(tracks):
            if paths[k] is None:
                paths[k] = constant_velocity_prediction(est, horizon_steps, dt_s, t_s, self.settings.accel_psd_m2ps3)
        return paths


def tracker_settings_names() -> list[str]:
    """Names of the :class:`TrackerSettings` fields (what :func:`make_tracker` accepts besides ``r_settings``)."""
    return [f.name for f in fields(TrackerSettings)]


def make_tracker(r_name: str, r_settings: dict | None = None, **settings) -> EkfTracker:
    """An :class:`EkfTracker` whose tracks use the R estimator ``r_name`` (a key of ``R_FACTORIES``).

    Args:
        r_name: R estimator name (``fixed``, ``oracle``, ``sage-husa``, ``innovation``, ``vb``, or one registered
            later, such as the SDAE ones).
        r_settings: keyword settings of the R estimator.
        **settings: :class:`TrackerSettings` fields.
    """
    unknown = set(settings) - set(tracker_settings_names())
    if unknown:
        raise ValueError(f"unknown tracker settings {sorted(unknown)}; expected some of {tracker_settings_names()}")
    r_settings = dict(r_settings or {})
    make_r_estimator(r_name, **r_settings)  # fail now on a bad name or setting

    def factory() -> MeasurementNoiseEstimator:
        """A fresh R estimator for a new track."""
        return make_r_estimator(r_name, **r_settings)

    tracker = EkfTracker(TrackerSettings(**settings), factory)
    tracker.name = f"ekf-{r_name}"
    return tracker


#: R estimator factories by name (the same dict as ``r_estimators.R_ESTIMATORS``, so later registrations show)
R_FACTORIES = R_ESTIMATORS


# --------------------------------------------------------------------------------------------------------------
# Single-target filtering for offline experiments
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FilterResult:
    """Per-step output of :func:`filter_trajectory` (NaN before the first measurement and where not applicable).

    Attributes:
        times_s: (T,) times [s].
        x: (T, 4) posterior (or coasted) state [x, y, vx, vy] [m, m/s].
        P: (T, 4, 4) its covariance.
        R: (T, 2, 2) R used at the update of each step (NaN where no update) [m^2].
        innovation: (T, 2) y = z - H x^- (NaN where no update) [m].
        S: (T, 2, 2) innovation covariance H P^- H^T + R (NaN where no update) [m^2].
        updated: (T,) whether a measurement update happened at the step.
        model: motion model used.
        method: ``"ekf"`` or ``"pf"``.
    """

    times_s: np.ndarray
    x: np.ndarray
    P: np.ndarray  # noqa: N815 - filterpy's name
    R: np.ndarray  # noqa: N815 - filterpy's name
    innovation: np.ndarray
    S: np.ndarray  # noqa: N815 - filterpy's name
    updated: np.ndarray
    model: str
    method: str


def _per_step(value, n: int, name: str) -> np.ndarray | None:
    """Broadcast a scalar or (T,) value to (T,) (``None`` stays ``None``)."""
    if value is None:
        return None
    if np.ndim(value) > 1:
        raise ValueError(f"{name} must be a scalar or a (T,) array")
    return np.broadcast_to(np.asarray(value, dtype=float), (n,))


def _sensor_ranges(sensor_xy_m, measurements: np.ndarray) -> np.ndarray | None:
    """Range from the sensor to each measurement (T,), or ``None`` when no sensor position is given."""
    if sensor_xy_m is None:
        return None
    sensor = np.broadcast_to(np.asarray(sensor_xy_m, dtype=float), measurements.shape)
    return np.linalg.norm(measurements - sensor, axis=1)


def _make_filter(method: str, z, t_s, var, settings, pf_settings, rng):
    """The per-target filter of ``method`` started at ``z``."""
    if method == "ekf":
        return KalmanTrackFilter(z, t_s, var, settings)
    if method == "pf":
        from estimation.pf import ParticleFilter, PfSettings

        return ParticleFilter(z, t_s, var, settings, pf_settings or PfSettings(), rng)
    raise ValueError(f"unknown method {method!r}; expected 'ekf' or 'pf'")


def filter_trajectory(
    times_s,
    measurements_m,
    model: str | None = None,
    r_estimator: MeasurementNoiseEstimator | None = None,
    settings: TrackerSettings | None = None,
    *,
    nominal_sigma_m=0.1,
    true_sigma_m=None,
    sensor_xy_m=None,
    method: str = "ekf",
    pf_settings=None,
    rng: np.random.Generator | None = None,
) -> FilterResult:
    """Filter one target's measurement series (NaN rows = missing) with the tracker's filter or the particle filter.

    The filter starts at the first finite measurement (position variance = nominal sigma^2, velocity prior from
    ``settings``) and thereafter predicts to every time, updating where the measurement is finite.

    Args:
        times_s: (T,) increasing times [s].
        measurements_m: (T, 2) measured positions [m]; rows with any non-finite value are missing.
        model: ``"cv"`` or ``"unicycle"``; ``None`` keeps ``settings.motion_model``.
        r_estimator: the R estimator (reset here); default the fixed nominal R.
        settings: filter settings (process noise, priors); default :class:`TrackerSettings`.
        nominal_sigma_m: nominal sensor sigma [m], scalar or (T,).
        true_sigma_m: true sigma [m] (scalar or (T,)) for the oracle, or ``None``.
        sensor_xy_m: sensor position (2,) or (T, 2) for ``RContext.range_m``, or ``None``.
        method: ``"ekf"`` (Kalman/extended Kalman filter) or ``"pf"`` (bootstrap particle filter).
        pf_settings: :class:`estimation.pf.PfSettings` for ``method="pf"``.
        rng: generator of the particle filter (default: seeded from ``pf_settings.seed``).
    """
    settings = settings or TrackerSettings()
    if model is not None:
        settings = replace(settings, motion_model=model)
    times = np.asarray(times_s, dtype=float).ravel()
    z_all = np.asarray(measurements_m, dtype=float).reshape(-1, 2)
    n = len(times)
    if len(z_all) != n:
        raise ValueError(f"times ({n}) and measurements ({len(z_all)}) differ in length")
    if np.any(np.diff(times) < 0):
        raise ValueError("times must be non-decreasing")
    nominal = _per_step(nominal_sigma_m, n, "nominal_sigma_m")
    true_sigma = _per_step(true_sigma_m, n, "true_sigma_m")
    ranges = _sensor_ranges(sensor_xy_m, z_all)
    est = r_estimator or make_r_estimator("fixed")
    est.reset()
    out = {k: np.full(shape, np.nan) for k, shape in _result_shapes(n).items()}
    out["updated"] = np.zeros(n, dtype=bool)
    flt = None
    for k in range(n):
        z = z_all[k]
        finite = bool(np.all(np.isfinite(z)))
        if flt is None:
            if not finite:
                continue
            var = max(float(nominal[k]) ** 2, DEFAULT_FLOOR_M2)
            flt = _make_filter(method, z, times[k], var, settings, pf_settings, rng)
            last_r = var * np.eye(2)
        else:
            flt.predict(times[k])
            if finite:
                ctx = _trajectory_context(k, times, z, flt, nominal, true_sigma, ranges)
                last_r = _filter_step(flt, est, ctx, last_r, out, k)
        out["x"][k][:2], out["x"][k][2:], out["P"][k] = flt.position_velocity()
    return FilterResult(
        times, out["x"], out["P"], out["R"], out["innovation"], out["S"], out["updated"], settings.motion_model, method
    )


def _result_shapes(n: int) -> dict[str, tuple[int, ...]]:
    """Shapes of the per-step arrays of a :class:`FilterResult`."""
    return {"x": (n, 4), "P": (n, 4, 4), "R": (n, 2, 2), "innovation": (n, 2), "S": (n, 2, 2)}


def _trajectory_context(k, times, z, flt, nominal, true_sigma, ranges) -> RContext:
    """The R context of step ``k`` of :func:`filter_trajectory`."""
    z_pred, hph = flt.predicted_measurement()
    return RContext(
        float(times[k]),
        z.copy(),
        z_pred,
        hph,
        float(nominal[k]),
        None if true_sigma is None else float(true_sigma[k]),
        None if ranges is None else float(ranges[k]),
    )


def _filter_step(flt, est: MeasurementNoiseEstimator, ctx: RContext, last_r: np.ndarray, out: dict, k: int):
    """Update ``flt`` at step ``k`` with R from ``est``; record R, y, S; return the R now in force."""
    r = _safe_r(est.estimate(ctx), last_r)
    result = flt.update(ctx.z, r)
    if result is None:
        return last_r
    hx_post, hph_post = flt.predicted_measurement()
    est.feedback(ctx, ctx.z - hx_post, hph_post)
    out["R"][k], (out["innovation"][k], out["S"][k]) = r, result
    out["updated"][k] = True
    return r
