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
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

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
        if not 1 <= self.confirm_hits <= self.confirm_window:
            raise ValueError(f"need 1 <= confirm_hits <= confirm_window, got {self.confirm_hits}/{self.confirm_window}")
        if self.delete_after_s <= 0.0 or self.accel_psd_m2ps3 < 0.0 or self.yaw_accel_psd_rad2ps3 < 0.0:
            raise ValueError("delete_after_s must be > 0 and the noise PSDs >= 0")


def _safe_r(r: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """The estimator's R made symmetric PD; a malformed or non-finite R falls back to ``fallback``."""
    r = np.asarray(r, dtype=float)
    if r.shape != (2, 2) or not np.all(np.isfinite(r)):
        return fallback.copy()
    return clip_to_floor(r, DEFAULT_FLOOR_M2)


class KalmanTrackFilter:
    """The (extended) Kalman filter of one target, held in a ``filterpy.kalman.KalmanFilter`` (x, P, F, Q, R, H).

    Prediction: for ``"cv"`` filterpy's linear ``predict``; for the unicycle the EKF prediction is done here,
    x = f(x, dt), P = F P F^T + Q with F the Jacobian, because filterpy propagates the mean with F x. Update:
    filterpy's ``update`` (H is linear for both models), which uses the Joseph form
    P = (I - KH) P (I - KH)^T + K R K^T so P stays symmetric PSD even with an adaptive, suboptimal R.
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
        dt = float(t_s) - self.t_s
        if dt <= 0.0:
            return
        s = self.settings
        x = self.x
        self.kf.F = models.motion_jacobian(self.model, x, dt)
        self.kf.Q = models.process_noise(self.model, x, dt, s.accel_psd_m2ps3, s.yaw_accel_psd_rad2ps3)
        if self.model == "cv":
            self.kf.predict()
        else:
            self.kf.x = models.motion(self.model, x, dt).reshape(-1, 1)
            self.kf.P = self.kf.F @ self.kf.P @ self.kf.F.T + self.kf.Q
        self.t_s = float(t_s)

    def predicted_measurement(self) -> tuple[np.ndarray, np.ndarray]:
        """z_pred = H x (2,) and H P H^T (2, 2) at the current (prior) state."""
        h = self.kf.H
        return (h @ self.kf.x).ravel(), h @ self.kf.P @ h.T

    def update(self, z: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Kalman update with measurement ``z`` and covariance ``r``; returns (y, S), or ``None`` if rejected.

        A non-finite result (which a finite z and PD R cannot produce, but a pathological P could) leaves the
        filter at its prior, so a bad update never corrupts the track.
        """
        x_prior, p_prior = self.kf.x.copy(), self.kf.P.copy()
        self.kf.update(np.asarray(z, dtype=float), R=r)
        if not (np.all(np.isfinite(self.kf.x)) and np.all(np.isfinite(self.kf.P))):
            self.kf.x, self.kf.P = x_prior, p_prior
            return None
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)
        if self.model == "unicycle":
            self.kf.x[2, 0] = models.wrap_angle(self.kf.x[2, 0])
        self.kf.R = np.asarray(r, dtype=float)
        self.n_updates += 1
        y, s_mat = self.kf.y.ravel().copy(), self.kf.S.copy()
        if self.settings.motion_model == "unicycle" and self.model == "cv":
            if self.n_updates >= self.settings.unicycle_init_updates:
                x5, p5 = models.cv_to_unicycle(self.x, self.P, self.settings.init_yaw_rate_sigma_radps)
                self.kf = self._new_kf("unicycle", x5, p5, float(np.mean(np.diag(r))))
                self.model = "unicycle"
        return y, s_mat

    def position_velocity(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (2,), velocity (2,) and the (4, 4) covariance of [x, y, vx, vy]."""
        return models.to_position_velocity(self.model, self.x, self.P)

    def predict_path(self, horizon_steps: int, dt_s: float, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Times (K,), means (K, 2) and position covariances (K, 2, 2) at t_s + k dt_s, k = 1..K (with Q)."""
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        s = self.settings
        times = t_s + dt_s * np.arange(1, horizon_steps + 1)
        steps = np.full(horizon_steps, float(dt_s))
        steps[0] = max(float(times[0]) - self.t_s, 0.0)  # the filter may sit before t_s (coasting track)
        x, p = self.x.copy(), self.P.copy()
        means = np.empty((horizon_steps, 2))
        covs = np.empty((horizon_steps, 2, 2))
        f = q = None
        for k, dt in enumerate(steps):
            if self.model == "cv":  # linear: F and Q depend on dt only, so reuse them along the horizon
                if k <= 1:
                    f, q = models.cv_transition(dt), models.cv_process_noise(dt, s.accel_psd_m2ps3)
                x = f @ x
            else:
                f = models.unicycle_jacobian(x, dt)
                q = models.unicycle_process_noise(x, dt, s.accel_psd_m2ps3, s.yaw_accel_psd_rad2ps3)
                x = models.unicycle_motion(x, dt)
            p = f @ p @ f.T + q
            means[k], covs[k] = x[:2], 0.5 * (p[:2, :2] + p[:2, :2].T)
        return times, means, covs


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


def _gate_costs(tracks: list[ObstacleTrack], detections: np.ndarray, gate_d2: float) -> np.ndarray:
    """(n_tracks, n_detections) negative log-likelihood costs; pairs outside the gate get OUT_OF_GATE_COST."""
    costs = np.full((len(tracks), len(detections)), OUT_OF_GATE_COST)
    for i, tr in enumerate(tracks):
        z_pred, hph = tr.filter.predicted_measurement()
        s_mat = hph + tr.last_r
        y = detections - z_pred
        d2 = np.einsum("ij,ij->i", y @ np.linalg.inv(s_mat), y)
        inside = d2 <= gate_d2
        costs[i, inside] = d2[inside] + np.log(np.linalg.det(s_mat))
    return costs


def associate(
    tracks: list[ObstacleTrack], detections: np.ndarray, gate_d2: float
) -> tuple[list[tuple[int, int]], list[int]]:
    """Gate and assign (GNN); returns (track index, detection index) pairs and the unassigned detection indices."""
    if not tracks or len(detections) == 0:
        return [], list(range(len(detections)))
    costs = _gate_costs(tracks, detections, gate_d2)
    rows, cols = linear_sum_assignment(costs)
    pairs = [(int(i), int(j)) for i, j in zip(rows, cols, strict=True) if costs[i, j] < OUT_OF_GATE_COST]
    used = {j for _, j in pairs}
    return pairs, [j for j in range(len(detections)) if j not in used]


def _finite_detections(detections_m) -> np.ndarray:
    """Detections as an (M, 2) float array with every non-finite row dropped."""
    det = np.asarray(detections_m, dtype=float).reshape(-1, 2)
    return det[np.all(np.isfinite(det), axis=1)]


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
        self.gate_d2 = float(chi2.ppf(self.settings.gate_probability, df=2))
        self.reset()

    def reset(self) -> None:
        """Forget every track and restart the id counter."""
        self.tracks: list[ObstacleTrack] = []
        self._next_id = 0

    def step(self, tick: EstimatorInput) -> list[TrackEstimate]:
        """Predict to ``tick.t_s``, associate and update with its detections; return the confirmed tracks."""
        t = float(tick.t_s)
        detections = _finite_detections(tick.detections_m)
        for tr in self.tracks:
            tr.filter.predict(t)
        confirmed = [tr for tr in self.tracks if tr.confirmed]
        tentative = [tr for tr in self.tracks if not tr.confirmed]
        pairs, free = associate(confirmed, detections, self.gate_d2)
        assigned = {id(confirmed[i]): detections[j] for i, j in pairs}
        pairs_t, free_t = associate(tentative, detections[free], self.gate_d2)
        assigned.update({id(tentative[i]): detections[free][j] for i, j in pairs_t})
        for tr in self.tracks:
            z = assigned.get(id(tr))
            if z is not None:
                self._update_track(tr, z, tick)
            if not tr.confirmed:
                tr.hits.append(z is not None)
        self._confirm_and_delete(t)
        for j in free_t:
            self._birth(detections[free][j], tick)
        self._confirm_and_delete(t)
        return self.estimates(tick)

    def _context(self, tr: ObstacleTrack, z: np.ndarray, tick: EstimatorInput) -> RContext:
        """The R context of updating ``tr`` with ``z`` at ``tick``."""
        z_pred, hph = tr.filter.predicted_measurement()
        robot = np.asarray(tick.robot_xy_m, dtype=float).ravel()
        range_m = float(np.hypot(*(z - robot[:2]))) if robot.size >= 2 and np.all(np.isfinite(robot[:2])) else None
        return RContext(tick.t_s, z.copy(), z_pred, hph, tick.nominal_sigma_m, tick.true_sigma_m, range_m)

    def _update_track(self, tr: ObstacleTrack, z: np.ndarray, tick: EstimatorInput) -> None:
        """Update one track with its estimator's R, then feed the residual back to the estimator."""
        ctx = self._context(tr, z, tick)
        r = _safe_r(tr.r_estimator.estimate(ctx), tr.last_r)
        if tr.filter.update(z, r) is None:
            return
        hx_post, hph_post = tr.filter.predicted_measurement()
        tr.r_estimator.feedback(ctx, z - hx_post, hph_post)
        tr.last_r = r
        tr.last_update_s = float(tick.t_s)

    def _birth(self, z: np.ndarray, tick: EstimatorInput) -> None:
        """Start a tentative track at detection ``z`` (position variance = nominal sigma^2)."""
        var = max(float(tick.nominal_sigma_m) ** 2, DEFAULT_FLOOR_M2)
        est = self.r_factory()
        est.reset()
        flt = KalmanTrackFilter(z, tick.t_s, var, self.settings)
        self.tracks.append(ObstacleTrack(flt, est, var * np.eye(2), float(tick.t_s), float(tick.t_s)))

    def _confirm_and_delete(self, t_s: float) -> None:
        """Confirm tentative tracks with enough hits, drop failed tentative and stale tracks."""
        s = self.settings
        kept = []
        for tr in self.tracks:
            if not tr.confirmed and sum(tr.hits[: s.confirm_window]) >= s.confirm_hits:
                tr.track_id = self._next_id
                self._next_id += 1
            failed = not tr.confirmed and len(tr.hits) >= s.confirm_window
            if not failed and t_s - tr.last_update_s <= s.delete_after_s:
                kept.append(tr)
        self.tracks = kept

    def estimates(self, tick: EstimatorInput | None = None) -> list[TrackEstimate]:
        """The confirmed tracks as :class:`TrackEstimate` (truth ids matched by distance when ``tick`` has truth)."""
        out = []
        for tr in self.tracks:
            if not tr.confirmed:
                continue
            pos, vel, cov = tr.filter.position_velocity()
            truth_id = self._match_truth(pos, tick)
            out.append(TrackEstimate(tr.track_id, pos, vel, cov, tr.last_r.copy(), self.settings.radius_m, truth_id))
        return out

    def _match_truth(self, pos: np.ndarray, tick: EstimatorInput | None) -> int | None:
        """Id of the true obstacle nearest ``pos`` within ``truth_match_m``, else ``None``."""
        if tick is None or tick.truth is None or len(tick.truth.ids) == 0:
            return None
        dist = np.linalg.norm(np.asarray(tick.truth.positions_m, dtype=float) - pos, axis=1)
        k = int(np.argmin(dist))
        return int(tick.truth.ids[k]) if dist[k] <= self.settings.truth_match_m else None

    def predict_paths(
        self, tracks: list[TrackEstimate], horizon_steps: int, dt_s: float, t_s: float
    ) -> list[PredictedPath]:
        """Predicted means and position covariances of ``tracks`` over the horizon, with this tracker's model and Q.

        Tracks this tracker does not hold (e.g. made elsewhere) fall back to the constant-velocity prediction
        with the same acceleration PSD.
        """
        by_id = {tr.track_id: tr for tr in self.tracks if tr.confirmed}
        paths = []
        for est in tracks:
            tr = by_id.get(est.track_id)
            if tr is None:
                paths.append(constant_velocity_prediction(est, horizon_steps, dt_s, t_s, self.settings.accel_psd_m2ps3))
                continue
            times, means, covs = tr.filter.predict_path(horizon_steps, dt_s, t_s)
            paths.append(PredictedPath(est.track_id, times, means, covs, est.radius_m))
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
