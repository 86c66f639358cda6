"""Offline filtering of recorded trajectories: one target's series, or many series at once in lockstep.

:func:`filter_trajectory` runs the tracker's filter (:class:`~estimation.kalman.KalmanTrackFilter`) or the
particle filter (:mod:`estimation.pf`) over one target's measurement series. :func:`filter_trajectories` gives,
for each of N measurement series, the same numbers as :func:`filter_trajectory` run on it alone (Kalman filter
with the constant-velocity or the unicycle model, Joseph-form update, the R of any estimator), but computes step k
of all N series together:

1. the series are ordered by length, longest first, so the tracks still running at step k are a prefix
   ``[0, n_k)`` of the stacked state arrays x (N, 5), P (N, 5, 5), its time stamps (N,) and last R (N, 2, 2);
2. the sample k of each running track is read from the flat input (its own time stamp: gaps and different sample
   periods stay per track); a track starts at its first finite sample (x = [z, 0, 0], P = diag(sigma^2, sigma^2,
   v0^2, v0^2)), then every step it is predicted to its sample time, x = f(x, dt), P = F P F^T + Q (its own dt),
   one batch per motion model, and updated where the sample is finite;
3. the R of every update of the step comes from ONE call of a :class:`~estimation.r_base.BatchNoiseEstimator`
   (the SDAE's forward pass over a (U, 2W) batch of windows, or the classical estimators on arrays), is made
   symmetric positive definite as in the tracker, and the updates run as one stacked Joseph-form update per
   motion model (a unicycle track is a CV filter for its first ``unicycle_init_updates`` updates).

Outputs go to flat per-sample arrays (the input's row order), so nothing per step is a Python object. With
``accel_psd_m2ps3`` / ``yaw_accel_psd_rad2ps3`` each series gets its own process noise.

:func:`filter_candidate_positions` runs C differently tuned filters (each its own fixed R and process noise) over
ONE series at about the cost of one run, the same numbers as C ``filter_trajectory`` runs: the evaluations of the
hindsight search (:mod:`estimation.hindsight`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from estimation import models
from estimation.kalman import (
    _H_I,
    KalmanTrackFilter,
    TrackerSettings,
    _cv_f_q,
    _cv_f_q_batch,
    _joseph_update,
    _safe_r,
    _unicycle_states_to_cv,
    adapted_accel_psd,
    kalman_update,
    safe_r_batch,
)
from estimation.pf import ParticleFilter, PfSettings
from estimation.q_bank import (
    bank_colour_groups,
    bank_log_prior,
    bank_members,
    bank_mixture,
    bank_predict,
    bank_prior_q,
    bank_to_unicycle,
    bank_unicycle_predict,
    bank_update,
    faded_log_weights,
)
from estimation.r_base import BatchNoiseEstimator, BatchRContext, MeasurementNoiseEstimator, RContext, batch_estimator
from estimation.r_estimators import DEFAULT_FLOOR_M2, make_r_estimator

# --------------------------------------------------------------------------------------------------------------
# One target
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
        return ParticleFilter(z, t_s, var, settings, pf_settings or PfSettings(), rng)
    raise ValueError(f"unknown method {method!r}; expected 'ekf' or 'pf'")


def _single_model_settings(settings: TrackerSettings | None, model: str | None) -> TrackerSettings:
    """The settings with ``model``; the IMM is refused (offline it is ``estimation.imm.filter_trajectory_imm``)."""
    settings = settings or TrackerSettings()
    if model is not None:
        settings = replace(settings, motion_model=model)
    if settings.motion_model not in ("cv", "unicycle"):
        raise ValueError(f"motion model {settings.motion_model!r}: offline filtering here runs 'cv' or 'unicycle'; "
                         "for the IMM use estimation.imm.filter_trajectory_imm")  # fmt: skip
    return settings


def checked_series(times_s, measurements_m) -> tuple[np.ndarray, np.ndarray]:
    """Times (T,) and measurements (T, 2) of one series as float arrays; unequal lengths or times going back raise."""
    times = np.asarray(times_s, dtype=float).ravel()
    z_all = np.asarray(measurements_m, dtype=float).reshape(-1, 2)
    if len(z_all) != len(times):
        raise ValueError(f"times ({len(times)}) and measurements ({len(z_all)}) differ in length")
    if np.any(np.diff(times) < 0):
        raise ValueError("times must be non-decreasing")
    return times, z_all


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
    settings = _single_model_settings(settings, model)
    if settings.adaptive_q == "bank":  # a bank of filters per target: the lockstep filter holds it
        return _bank_trajectory(times_s, measurements_m, r_estimator, settings, nominal_sigma_m, true_sigma_m,
                                sensor_xy_m, method)  # fmt: skip
    times, z_all = checked_series(times_s, measurements_m)
    n = len(times)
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


def _bank_trajectory(
    times_s, measurements_m, r_estimator, settings, nominal_sigma_m, true_sigma_m, sensor_xy_m, method: str
) -> FilterResult:
    """:func:`filter_trajectory` with ``adaptive_q="bank"``: :func:`filter_trajectories` of the one series."""
    if method != "ekf":
        raise ValueError(f"adaptive_q='bank' is a bank of Kalman filters; method {method!r} has none")
    if sensor_xy_m is not None:
        raise ValueError("adaptive_q='bank': sensor_xy_m is not taken (the lockstep filter gives no ranges)")
    nominal = np.unique(np.asarray(nominal_sigma_m, dtype=float))
    if nominal.size != 1:
        raise ValueError("adaptive_q='bank': nominal_sigma_m must be one number")
    true_sigma = None if true_sigma_m is None else [true_sigma_m]
    est = r_estimator or make_r_estimator("fixed")
    est.reset()
    batch = filter_trajectories([(times_s, measurements_m)], est, settings, nominal_sigma_m=float(nominal[0]),
                                true_sigma_m=true_sigma, r_factory=lambda: est)  # fmt: skip
    return batch.track(0)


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


# --------------------------------------------------------------------------------------------------------------
# Many targets in lockstep
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BatchFilterResult:
    """Per-sample output of :func:`filter_trajectories`, flat over all series (series n: rows offsets[n]:[n+1]).

    Attributes are those of :class:`FilterResult`, stacked; :meth:`track` gives one series'
    :class:`FilterResult` (views, no copy).
    """

    offsets: np.ndarray
    times_s: np.ndarray
    x: np.ndarray
    P: np.ndarray  # noqa: N815 - filterpy's name
    R: np.ndarray  # noqa: N815 - filterpy's name
    innovation: np.ndarray
    S: np.ndarray  # noqa: N815 - filterpy's name
    updated: np.ndarray
    model: str
    method: str

    def __len__(self) -> int:
        """Number of series."""
        return len(self.offsets) - 1

    def track(self, n: int) -> FilterResult:
        """The result of series ``n`` as a :class:`FilterResult` (views into the stacked arrays)."""
        a, b = int(self.offsets[n]), int(self.offsets[n + 1])
        sl = slice(a, b)
        return FilterResult(self.times_s[sl], self.x[sl], self.P[sl], self.R[sl], self.innovation[sl], self.S[sl],
                            self.updated[sl], self.model, self.method)  # fmt: skip


def _cv_predict(x: np.ndarray, p: np.ndarray, dt_s: np.ndarray, q_psd) -> tuple[np.ndarray, np.ndarray]:
    """Predict a batch (U, 4), (U, 4, 4): x = F x, P = F P F^T + Q with each row's own dt (U,).

    F and Q come from the tracker's cache (:func:`estimation.kalman._cv_f_q_batch`, one pair per distinct dt), so
    every number is the per-track filter's. ``q_psd`` is one PSD or one per row (U,): then Q = q_u Q(dt, 1), whose
    entries q_u * (dt^3 / 3) etc. are the products :func:`estimation.models.cv_process_noise` forms.
    """
    f, q = _cv_f_q_batch(dt_s, q_psd)
    return (f @ x[:, :, None])[:, :, 0], f @ p @ f.swapaxes(-1, -2) + q


def _unicycle_predict(x: np.ndarray, dt_s: np.ndarray, accel_psd, yaw_psd) -> tuple[np.ndarray, ...]:
    """f(x), F, Q of a batch as ``models.unicycle_predict_batch``; the PSDs scalar or one per row (U,)."""
    if np.ndim(accel_psd) == 0:
        return models.unicycle_predict_batch(x, dt_s, accel_psd, yaw_psd)
    x_next, f, _ = models.unicycle_predict_batch(x, dt_s, 0.0, 0.0)  # f(x) and F do not depend on the PSDs
    return x_next, f, models.unicycle_process_noise_rows(x[:, 2], dt_s, np.asarray(accel_psd), np.asarray(yaw_psd))


class _Lockstep:
    """The stacked filter state of N series (ordered longest first) and the flat per-sample outputs.

    States are held 5 wide (x (N, 5), P (N, 5, 5)): a CV filter uses the leading 4 x 4 block, a unicycle one
    (after ``unicycle_init_updates`` updates as a CV filter, as :class:`~estimation.kalman.KalmanTrackFilter`) all.
    """

    def __init__(self, starts: np.ndarray, n_rows: int, settings: TrackerSettings, psd=None):
        n = len(starts)
        self.starts = starts
        self.settings = settings
        # process-noise PSDs: the settings' scalars, or one (accel, yaw) pair per filter (arrays (N,))
        self.accel_psd, self.yaw_psd = psd or (settings.accel_psd_m2ps3, settings.yaw_accel_psd_rad2ps3)
        self.adaptive = settings.adaptive_q != "off"  # then accel_psd is per filter, matched at every CV update
        if self.adaptive:
            self.accel_psd0 = np.broadcast_to(np.asarray(self.accel_psd, dtype=float), (n,)).copy()
            self.accel_psd = self.accel_psd0.copy()
            self.u_prev = np.zeros((n, 2))  # whitened innovation of each filter's last update
        self.bank = settings.adaptive_q == "bank"  # then each CV filter is the mixture of a bank over q
        self.coloured = False  # the bank's members assume correlated noise (set with the bank)
        self.bank_uni = self.bank and settings.q_bank_unicycle and settings.motion_model == "unicycle"  # and unicycle
        if self.bank:  # members' q (N, K), states (N, K, 4), (N, K, 4, 4) and faded log-likelihoods (N, K)
            factors, self.bank_phi = bank_members(settings)
            self.bank_q = self.accel_psd0[:, None] * factors[None, :]
            self.bank_yaw_q = np.broadcast_to(np.asarray(self.yaw_psd, dtype=float), (n,))[:, None] * factors[None, :]
            k = self.bank_q.shape[1]
            self.xb, self.pb, self.log_w = np.zeros((n, k, 4)), np.zeros((n, k, 4, 4)), np.zeros((n, k))
            # the members of unicycle filters (after their CV start), each member converted on its own
            ku = k if self.bank_uni else 0
            self.xu, self.pu = np.zeros((n, ku, 5)), np.zeros((n, ku, 5, 5))
            # members that assume correlated noise (q_bank_noise_correlations): each one's last posterior residual,
            # F P H^T and H P H^T of its posterior before the prediction, and whether the filter was updated at its
            # last sample (fresh) and so at the step being updated (ready): coloured_noise_update differences then
            self.coloured = bool(np.any(self.bank_phi != 0.0))
            self.r_scale = None  # (K,) set at the first update, from the R estimator (update)
            self.log_prior = bank_log_prior(settings)
            self.colour_groups = bank_colour_groups(settings, self.bank_phi)
            kc = k if self.coloured else 0
            self.vhat, self.fph, self.hph = np.zeros((n, kc, 2)), np.zeros((n, kc, 5, 2)), np.zeros((n, kc, 2, 2))
            self.fresh, self.ready = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        self.t_update = np.zeros(n)  # time of each filter's last update (or start) [s]
        self.x, self.P = np.zeros((n, 5)), np.zeros((n, 5, 5))
        self.unicycle = np.zeros(n, dtype=bool)
        self.n_updates = np.zeros(n, dtype=np.int64)
        self.t_s = np.zeros(n)
        self.last_r = np.zeros((n, 2, 2))
        self.started = np.zeros(n, dtype=bool)
        self.out_x = np.full((n_rows, 4), np.nan)
        self.out_p = np.full((n_rows, 4, 4), np.nan)
        self.out_r = np.full((n_rows, 2, 2), np.nan)
        self.out_y = np.full((n_rows, 2), np.nan)
        self.out_s = np.full((n_rows, 2, 2), np.nan)
        self.updated = np.zeros(n_rows, dtype=bool)

    def start(self, idx: np.ndarray, z: np.ndarray, t: np.ndarray, nominal: np.ndarray) -> None:
        """Start the filters ``idx`` at their first finite samples z (U, 2) (as ``KalmanTrackFilter.__init__``)."""
        var = np.maximum(nominal**2, DEFAULT_FLOOR_M2)
        v_var = self.settings.init_speed_sigma_mps**2
        self.x[idx] = 0.0
        self.x[idx, :2] = z
        self.P[idx] = 0.0
        self.P[idx, 0, 0] = self.P[idx, 1, 1] = var
        self.P[idx, 2, 2] = self.P[idx, 3, 3] = v_var
        self.last_r[idx] = var[:, None, None] * np.eye(2)
        self.t_s[idx] = self.t_update[idx] = t
        self.started[idx] = True
        if self.bank:  # every member starts from the same prior, with equal weights
            self.xb[idx] = self.x[idx, None, :4]
            self.pb[idx] = self.P[idx, None, :4, :4]
            self.log_w[idx] = 0.0 if self.log_prior is None else self.log_prior
            self.accel_psd[idx] = bank_prior_q(self.bank_q[idx], self.log_prior)
            self.fresh[idx] = self.ready[idx] = False

    def predict(self, idx: np.ndarray, t: np.ndarray) -> None:
        """Predict the filters ``idx`` to times t (U,) (those already there stay, as ``predict_filters``)."""
        dt = t - self.t_s[idx]
        move = dt > 0.0
        idx, dt = idx[move], dt[move]
        if not idx.size:
            return
        uni = self.unicycle[idx]
        cv, dt_cv = (idx, dt) if not uni.any() else (idx[~uni], dt[~uni])
        if self.bank and self.coloured:  # the filters updated at their last sample difference at this one
            self.ready[idx] = self.fresh[idx]
            self.fresh[idx] = False
        if cv.size and self.bank:
            out = bank_predict(self.xb[cv], self.pb[cv], dt_cv, self.bank_q[cv], memory=self.coloured)
            self.xb[cv], self.pb[cv] = out[:2]
            if self.coloured:  # F P H^T, H P H^T of the posteriors just predicted, for the differenced update
                self.fph[cv, :, :4], self.hph[cv] = out[2:]
        if cv.size:  # a bank filter's mixture predicted with its q: the predicted members' mixture (as the tracker)
            self.x[cv, :4], self.P[cv, :4, :4] = _cv_predict(self.x[cv, :4], self.P[cv, :4, :4], dt_cv,
                                                             self._psd(self.accel_psd, cv))  # fmt: skip
        if uni.any() and self.bank_uni:
            un = idx[uni]
            out = bank_unicycle_predict(self.xu[un], self.pu[un], dt[uni], self.bank_q[un], self.bank_yaw_q[un],
                                        memory=self.coloured)  # fmt: skip
            self.xu[un], self.pu[un] = out[:2]
            if self.coloured:
                self.fph[un], self.hph[un] = out[2:]
            self.x[un], self.P[un], _, _ = bank_mixture(self.xu[un], self.pu[un], self.log_w[un], self.bank_q[un])
        elif uni.any():
            un = idx[uni]
            accel = self.accel_psd0 if self.adaptive else self.accel_psd  # whiteness / matching: CV filters only
            x, f, q = _unicycle_predict(self.x[un], dt[uni], self._psd(accel, un), self._psd(self.yaw_psd, un))
            self.x[un], self.P[un] = x, f @ self.P[un] @ f.swapaxes(-1, -2) + q
        self.t_s[idx] = t[move]

    def update(self, idx: np.ndarray, rows: np.ndarray, ctx: BatchRContext, est: BatchNoiseEstimator) -> None:
        """R for every update from one call of ``est``, one Joseph-form update per model, the estimator's feedback."""
        if self.coloured and self.r_scale is None:  # each member's R factor: its phi's marginal over est's R
            self.r_scale = 1.0 / np.asarray(est.colour_ratios(self.bank_phi), dtype=float)
        r = safe_r_batch(est.estimate(idx, ctx), self.last_r[idx])
        uni = self.unicycle[idx]
        ok = np.zeros(len(idx), dtype=bool)
        for model, part in (("cv", ~uni), ("unicycle", uni)):
            if part.any():
                ok[part] = self._joseph(idx[part], rows[part], ctx.z[part], r[part], model)
        good = idx[ok]
        self.last_r[good] = r[ok]
        self.n_updates[good] += 1
        if self.settings.motion_model == "unicycle":
            self._start_unicycles(good)
        if ok.any():
            sub = ctx.take(ok)
            est.feedback(good, sub, sub.z - self.x[good, :2], self.P[good, :2, :2])  # z - H x_post, H P_post H^T

    def _joseph(self, idx, rows, z, r, model: str) -> np.ndarray:
        """Joseph-form update of filters ``idx`` of one model; records y, S, R at ``rows``; returns ok (U,)."""
        if self.bank and (model == "cv" or self.bank_uni):
            return self._bank_update(idx, rows, z, r, model)
        n = models.STATE_DIM[model]
        h, eye = _H_I[model]
        y, s, _, k, x_post, p_post, _ = kalman_update(self.x[idx, :n, None], self.P[idx, :n, :n], z[:, :, None], r,
                                                      h, eye, self.settings)  # fmt: skip
        ok = np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(p_post).all(axis=(1, 2))
        if self.adaptive and model == "cv":  # as update_filters: dt since the last update, only where ok
            dt = self.t_s[idx] - self.t_update[idx]
            q, u = adapted_accel_psd(self.accel_psd[idx], self.accel_psd0[idx], k, s, y, self.u_prev[idx], dt,
                                     self.settings)  # fmt: skip
            self.accel_psd[idx[ok]], self.u_prev[idx[ok]] = q[ok], u[ok]
        self.t_update[idx[ok]] = self.t_s[idx[ok]]
        p_post = 0.5 * (p_post + p_post.swapaxes(-1, -2))
        if model == "unicycle":
            x_post[:, 2, 0] = models.wrap_angle(x_post[:, 2, 0])
        good, rows = idx[ok], rows[ok]
        self.x[good, :n], self.P[good, :n, :n] = x_post[ok, :, 0], p_post[ok]
        self.out_r[rows], self.out_y[rows], self.out_s[rows] = r[ok], y[ok, :, 0], s[ok]
        self.updated[rows] = True
        return ok

    def _bank_update(self, idx, rows, z, r, model: str) -> np.ndarray:
        """The ``"bank"`` update of filters ``idx`` of one model (:mod:`estimation.q_bank`): every member, the mixture.

        Records the mixture prior's innovation and S at ``rows`` (what the R estimator was given); returns ok (U,).
        """
        h, eye = _H_I[model]
        xs, ps = (self.xb, self.pb) if model == "cv" else (self.xu, self.pu)
        n = models.STATE_DIM[model]
        colour = None
        if self.coloured:
            phi = np.where(self.ready[idx, None], self.bank_phi[None, :], 0.0)
            colour = (phi, self.vhat[idx], self.fph[idx, :, :n], self.hph[idx], self.r_scale)
        xb, pb, loglik, ok = bank_update(xs[idx], ps[idx], z, r, h, eye, self.settings, colour)
        good, rows = idx[ok], rows[ok]
        if self.coloured:  # each member's posterior residual, the noise estimate the next update differences with
            self.vhat[good] = z[ok, None, :] - xb[ok, :, :2]
            self.fresh[good], self.ready[good] = True, False
        held = self.settings.q_bank_evidence_after  # updates whose evidence is held back (n_updates: before this)
        evidence = self.n_updates[good] >= held if held else None
        log_w = faded_log_weights(self.log_w[good], loglik[ok], self.t_s[good] - self.t_update[good],
                                  self.settings.q_bank_memory_s, self.log_prior, evidence,
                                  self.colour_groups)  # fmt: skip
        y, s = z[ok] - self.x[good, :2], self.P[good, :2, :2] + r[ok]
        xs[good], ps[good], self.log_w[good] = xb[ok], pb[ok], log_w
        self.x[good, :n], self.P[good, :n, :n], self.accel_psd[good], _ = bank_mixture(xb[ok], pb[ok], log_w,
                                                                                      self.bank_q[good])  # fmt: skip
        self.t_update[good] = self.t_s[good]
        self.out_r[rows], self.out_y[rows], self.out_s[rows] = r[ok], y, s
        self.updated[rows] = True
        return ok

    def _start_unicycles(self, idx: np.ndarray) -> None:
        """Convert CV filters to unicycle ones after ``unicycle_init_updates`` updates (``models.cv_to_unicycle``)."""
        s = self.settings
        due = ~self.unicycle[idx] & (self.n_updates[idx] >= s.unicycle_init_updates)
        for n in idx[due].tolist():
            if self.bank_uni:  # every member converted on its own; the track is their mixture
                self.xu[n], self.pu[n], self.x[n], self.P[n] = bank_to_unicycle(
                    self.xb[n], self.pb[n], self.log_w[n], self.bank_q[n], s.init_yaw_rate_sigma_radps)  # fmt: skip
            else:
                self.x[n], self.P[n] = models.cv_to_unicycle(self.x[n, :4], self.P[n, :4, :4],
                                                             s.init_yaw_rate_sigma_radps)  # fmt: skip
            self.unicycle[n] = True

    @staticmethod
    def _psd(value, idx: np.ndarray):
        """A PSD of the filters ``idx``: the scalar as it is, or the per-filter array's entries."""
        return value if np.ndim(value) == 0 else value[idx]

    def record(self, idx: np.ndarray, rows: np.ndarray) -> None:
        """Write [x, y, vx, vy] and its covariance of filters ``idx`` to output ``rows`` (as ``filter_states``)."""
        x4, p4 = self.x[idx, :4], self.P[idx, :4, :4]
        uni = self.unicycle[idx]
        if uni.any():
            x4[uni], p4[uni] = _unicycle_states_to_cv(self.x[idx[uni]], self.P[idx[uni]])
        self.out_x[rows] = x4
        self.out_p[rows] = 0.5 * (p4 + p4.swapaxes(-1, -2))


def _flat_inputs(series: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets (N+1,), times (R,) and measurements (R, 2) of N series, concatenated; times checked per series."""
    checked = [checked_series(t, m) for t, m in series]
    times, z = [t for t, _ in checked], [m for _, m in checked]
    offsets = np.concatenate([[0], np.cumsum([len(t_n) for t_n in times], dtype=np.int64)]).astype(np.int64)
    if not series:
        return offsets, np.zeros(0), np.zeros((0, 2))
    return offsets, np.concatenate(times), np.concatenate(z)


def filter_trajectories(
    series: Sequence[tuple[np.ndarray, np.ndarray]],
    r_estimator: MeasurementNoiseEstimator | BatchNoiseEstimator | None = None,
    settings: TrackerSettings | None = None,
    *,
    model: str | None = None,
    nominal_sigma_m: float = 0.1,
    true_sigma_m: float | Sequence | None = None,
    r_factory: Callable[[], MeasurementNoiseEstimator] | None = None,
    on_step: Callable[[int], None] | None = None,
    accel_psd_m2ps3: Sequence[float] | None = None,
    yaw_accel_psd_rad2ps3: Sequence[float] | None = None,
) -> BatchFilterResult:
    """Filter N measurement series (times (T_n,), positions (T_n, 2); NaN rows missing) in lockstep.

    Series n's result equals ``filter_trajectory(t_n, z_n, model, <fresh estimator>, settings, ...)`` (the same
    arithmetic, written on stacked arrays; ``tests/test_batched_filtering.py`` checks it).

    Args:
        series: the N (times, measurements) pairs; each series' times non-decreasing.
        r_estimator: a per-track estimator (its batched twin is used; without one, one instance per series from
            ``r_factory``) or a :class:`~estimation.r_base.BatchNoiseEstimator`; default the fixed nominal R.
        settings: filter settings (process noise, priors); default :class:`~estimation.kalman.TrackerSettings`.
        model: ``"cv"``, ``"unicycle"`` or ``None`` (the settings' model).
        nominal_sigma_m: nominal sensor sigma [m].
        true_sigma_m: true sigma [m] for the oracle: one number, one per sample of each series (a sequence of N
            arrays (T_n,) or numbers), or ``None``.
        r_factory: zero-argument factory of fresh per-track estimators, for estimators without a batched twin.
        on_step: called after each step with the number of samples it processed (progress display).
        accel_psd_m2ps3: one white-acceleration PSD per series (N,) [m^2/s^3] instead of the settings' one (a
            batch of differently tuned filters, as :mod:`estimation.hindsight` searches them); ``None``: the settings'.
        yaw_accel_psd_rad2ps3: one unicycle yaw-acceleration PSD per series (N,) [rad^2/s^3], with
            ``accel_psd_m2ps3`` (default: the settings' value for every series).

    A batch estimator's ``rows`` are the filters' positions in the lockstep order (longest series first, ties in
    input order): the input order itself when the series come sorted so.
    """
    settings = _single_model_settings(settings, model)
    est = _batch_of(r_estimator, r_factory)
    offsets, times, z_all = _flat_inputs(series)
    lengths = np.diff(offsets)
    order = np.argsort(-lengths, kind="stable")  # longest first: the running tracks of step k are a prefix
    running = np.sort(lengths)[::-1]
    psd = _per_series_psd(accel_psd_m2ps3, yaw_accel_psd_rad2ps3, settings, len(series))
    psd = None if psd is None else (psd[0][order], psd[1][order])  # in the lockstep's order
    state = _Lockstep(offsets[:-1][order], len(times), settings, psd)
    true_all = _flat_true_sigma(true_sigma_m, offsets)
    est.reset(len(series))
    finite_all = np.isfinite(z_all).all(axis=1)
    for k in range(int(running[0]) if len(running) else 0):
        n_k = int(np.searchsorted(-running, -k, side="left"))  # series with more than k samples
        idx = np.arange(n_k)
        rows = state.starts[:n_k] + k
        t, z, finite = times[rows], z_all[rows], finite_all[rows]
        was = state.started[:n_k].copy()
        _step(state, est, idx, rows, t, z, finite, was, nominal_sigma_m, None if true_all is None else true_all[rows])
        if on_step is not None:
            on_step(n_k)
    return BatchFilterResult(offsets, times, state.out_x, state.out_p, state.out_r, state.out_y, state.out_s,
                             state.updated, settings.motion_model, "ekf")  # fmt: skip


def _flat_true_sigma(true_sigma_m, offsets: np.ndarray) -> np.ndarray | None:
    """The true sigma of every sample (R,) from one number or one array (T_n,) per series; ``None`` stays."""
    if true_sigma_m is None:
        return None
    if np.ndim(true_sigma_m) == 0:
        return np.full(int(offsets[-1]), float(true_sigma_m))
    per_series = [np.broadcast_to(np.asarray(s, dtype=float), (int(b - a),))
                  for s, a, b in zip(true_sigma_m, offsets[:-1], offsets[1:], strict=True)]  # fmt: skip
    return np.concatenate(per_series) if per_series else np.zeros(0)


def _per_series_psd(accel_psd, yaw_psd, settings: TrackerSettings, n: int):
    """(accel (N,), yaw (N,)) PSD arrays of N series, or ``None`` when neither is given (the settings' scalars)."""
    if accel_psd is None and yaw_psd is None:
        return None
    accel = np.full(n, settings.accel_psd_m2ps3) if accel_psd is None else np.asarray(accel_psd, dtype=float)
    yaw = np.full(n, settings.yaw_accel_psd_rad2ps3) if yaw_psd is None else np.asarray(yaw_psd, dtype=float)
    if accel.shape != (n,) or yaw.shape != (n,):
        raise ValueError(f"per-series PSDs must have shape ({n},), got {accel.shape} and {yaw.shape}")
    return accel, yaw


def _step(state: _Lockstep, est, idx, rows, t, z, finite, was, nominal_sigma_m, true_sigma) -> None:
    """One lockstep step: start, predict, update (one R call), record (``true_sigma``: per row, or ``None``)."""
    new = ~was & finite
    if new.any():
        state.start(idx[new], z[new], t[new], np.full(int(new.sum()), float(nominal_sigma_m)))
    if was.any():
        state.predict(idx[was], t[was])
        upd = was & finite
        if upd.any():
            u = idx[upd]
            n_u = len(u)
            ctx = BatchRContext(
                t[upd],
                z[upd],
                state.x[u, :2].copy(),
                state.P[u, :2, :2].copy(),
                np.full(n_u, float(nominal_sigma_m)),
                None if true_sigma is None else true_sigma[upd],
                None,
            )
            state.update(u, rows[upd], ctx, est)
    live = state.started[idx]
    state.record(idx[live], rows[live])


def _batch_of(r_estimator, r_factory) -> BatchNoiseEstimator:
    """The batched estimator to run: a batch estimator as given, else the twin of a per-track one (or a loop)."""
    if isinstance(r_estimator, BatchNoiseEstimator):
        return r_estimator
    if r_estimator is None:
        r_estimator = make_r_estimator("fixed")
        r_factory = r_factory or (lambda: make_r_estimator("fixed"))
    if r_factory is None:
        twin = r_estimator.batched()
        if twin is None:
            raise ValueError(f"R estimator {r_estimator.name!r} has no batched twin: pass r_factory")
        return twin
    return batch_estimator(r_estimator, r_factory)


# --------------------------------------------------------------------------------------------------------------
# Many differently tuned filters over one series
# --------------------------------------------------------------------------------------------------------------


def filter_candidate_positions(
    times_s,
    measurements_m,
    r_var_m2,
    accel_psd_m2ps3,
    yaw_accel_psd_rad2ps3,
    settings: TrackerSettings | None = None,
    *,
    model: str | None = None,
    nominal_sigma_m: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions of C Kalman filters over ONE series, filter c with fixed R = r_c I and its own process noise.

    Filter c gives the positions of ``filter_trajectory(times, z, model, FixedR(sigma_m=sqrt(r_c)), settings with
    q_c, nominal_sigma_m=...)`` (the same arithmetic as :func:`filter_trajectories`), at about the cost of one run:
    the C filters share the series' time stamps and missing samples, so every step is one batch and nothing is
    per filter but the numbers. A filter whose update turns non-finite (which the per-series filter would skip,
    then go on differently) is reported as failed, its positions NaN.

    Args:
        times_s: (T,) non-decreasing times [s].
        measurements_m: (T, 2) measured positions [m]; rows with any non-finite value are missing.
        r_var_m2: (C,) R variance of each filter [m^2] (made symmetric PD as the tracker does).
        accel_psd_m2ps3: (C,) white-acceleration PSD of each filter [m^2/s^3].
        yaw_accel_psd_rad2ps3: (C,) yaw-acceleration PSD of each filter (unicycle) [rad^2/s^3].
        settings: filter settings (priors; its PSDs are not used); default :class:`TrackerSettings`.
        model: ``"cv"``, ``"unicycle"`` or ``None`` (the settings' model).
        nominal_sigma_m: nominal sensor sigma [m] (initial position variance).

    Returns:
        positions (C, T, 2) [m] (NaN before the first measurement and for failed filters) and failed (C,).

    Only the plain Kalman filter: settings asking for an adapted Q or a robust update are refused.
    """
    settings = _single_model_settings(settings, model)
    for name in ("adaptive_q", "robust_update"):  # filter variants this batch does not implement
        if getattr(settings, name) != "off":
            raise ValueError(f"the candidate batch is the plain Kalman filter; got {name}={getattr(settings, name)!r}")
    times, z_all = checked_series(times_s, measurements_m)
    qa, qy = np.asarray(accel_psd_m2ps3, dtype=float), np.asarray(yaw_accel_psd_rad2ps3, dtype=float)
    n_c = len(qa)
    r_var = np.asarray(r_var_m2, dtype=float)
    r = np.zeros((n_c, 2, 2))
    r[:, 0, 0] = r[:, 1, 1] = r_var
    r = safe_r_batch(r, r)
    out = np.full((n_c, len(times), 2), np.nan)
    failed = np.zeros(n_c, dtype=bool)
    finite = np.isfinite(z_all).all(axis=1)
    if not finite.any():
        return out, failed
    k0 = int(np.argmax(finite))
    var = max(float(nominal_sigma_m) ** 2, DEFAULT_FLOOR_M2)
    x, p = np.zeros((n_c, 5)), np.zeros((n_c, 5, 5))
    x[:, :2] = z_all[k0]
    p[:, 0, 0] = p[:, 1, 1] = var
    p[:, 2, 2] = p[:, 3, 3] = settings.init_speed_sigma_mps**2
    out[:, k0] = x[:, :2]
    state = {"t_s": float(times[k0]), "model": "cv", "n_updates": 0}
    for k in range(k0 + 1, len(times)):
        _candidates_predict(x, p, state, float(times[k]), qa, qy)
        if finite[k]:
            failed |= _candidates_update(x, p, state, z_all[k], r, settings)
        out[:, k] = x[:, :2]
    out[failed] = np.nan
    return out, failed


def _candidates_predict(x, p, state: dict, t_s: float, qa: np.ndarray, qy: np.ndarray) -> None:
    """Predict the C filters (in place) to ``t_s`` (no-op when not after their time), as the lockstep does."""
    dt = t_s - state["t_s"]
    if not dt > 0.0:
        return
    if state["model"] == "cv":  # _cv_predict with its one (F, Q) pair: F shared, Q = q_c Q(dt, 1)
        f, q_unit = _cv_f_q(dt, 1.0)
        x[:, :4] = (f @ x[:, :4, None])[:, :, 0]
        p[:, :4, :4] = f @ p[:, :4, :4] @ f.swapaxes(-1, -2) + qa[:, None, None] * q_unit
    else:
        x_next, f, cos_sin = _unicycle_motion_rows(x, dt)
        q = models.unicycle_process_noise_rows(x[:, 2], dt, qa, qy, cos_sin)
        x[:], p[:] = x_next, f @ p @ f.swapaxes(-1, -2) + q
    state["t_s"] = t_s


def _unicycle_motion_rows(x: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """f(x) (C, 5), its Jacobian F (C, 5, 5) and (cos, sin) of the headings of C unicycle states over one ``dt_s``.

    ``models.unicycle_predict_batch`` (which loops over the states in scalar Python) written elementwise with
    the same products in the same order, the sines and cosines from ``math`` as there and the Taylor branch of
    the turn terms where |omega dt| < ``models.SMALL_TURN_RAD``, so every number is the same.
    """
    px, py, theta, v, omega = x.T
    w = omega * dt_s
    s, c, ds, dc = _turn_terms_rows(w)
    cos_t, sin_t = models.cos_sin(theta)
    a = cos_t * s - sin_t * c
    b = sin_t * s + cos_t * c
    vdt, vdt2 = v * dt_s, v * dt_s**2
    x_next = np.stack([px + vdt * a, py + vdt * b, models.wrap_angle(theta + omega * dt_s), v, omega], axis=1)
    f = np.zeros((len(x), 5, 5))
    f[:, range(5), range(5)] = 1.0
    f[:, 0, 2], f[:, 0, 3], f[:, 0, 4] = -vdt * b, dt_s * a, vdt2 * (cos_t * ds - sin_t * dc)
    f[:, 1, 2], f[:, 1, 3], f[:, 1, 4] = vdt * a, dt_s * b, vdt2 * (sin_t * ds + cos_t * dc)
    f[:, 2, 4] = dt_s
    return x_next, f, (cos_t, sin_t)


def _turn_terms_rows(w: np.ndarray) -> tuple[np.ndarray, ...]:
    """``models._turn_terms_scalar`` (s, c, ds/dw, dc/dw) of each w, elementwise (a branch computed only if used)."""
    small = np.abs(w) < models.SMALL_TURN_RAD
    exact = series = None
    if not small.all():
        w_safe = np.where(small, 1.0, w)
        sin_w, cos_w = models.cos_sin(w_safe)[::-1]
        w_w = w_safe * w_safe
        exact = (sin_w / w_safe, (1.0 - cos_w) / w_safe, (w_safe * cos_w - sin_w) / w_w,
                 (w_safe * sin_w - (1.0 - cos_w)) / w_w)  # fmt: skip
    if small.any():
        w2 = w * w
        series = (1.0 - w2 / 6.0 + w2 * w2 / 120.0, w / 2.0 - w * w2 / 24.0 + w * w2 * w2 / 720.0,
                  -w / 3.0 + w * w2 / 30.0, 0.5 - w2 / 8.0 + w2 * w2 / 144.0)  # fmt: skip
    if series is None or exact is None:
        return exact or series
    return tuple(np.where(small, a, b) for a, b in zip(series, exact, strict=True))


def _candidates_update(x, p, state: dict, z: np.ndarray, r: np.ndarray, settings: TrackerSettings) -> np.ndarray:
    """Joseph-form update of the C filters (in place) with measurement z (2,); returns the failed ones (C,)."""
    model = state["model"]
    n = models.STATE_DIM[model]
    h, eye = _H_I[model]
    _, _, _, _, x_post, p_post = _joseph_update(x[:, :n, None], p[:, :n, :n], z[None, :, None], r, h, eye)
    ok = np.isfinite(x_post.reshape(len(x), -1).sum(axis=1) + p_post.reshape(len(x), -1).sum(axis=1))  # inf/NaN sum
    p_post = 0.5 * (p_post + p_post.swapaxes(-1, -2))
    if model == "unicycle":
        x_post[:, 2, 0] = models.wrap_angle(x_post[:, 2, 0])
    if ok.all():
        x[:, :n], p[:, :n, :n] = x_post[:, :, 0], p_post
    else:
        x[ok, :n], p[ok, :n, :n] = x_post[ok, :, 0], p_post[ok]
    state["n_updates"] += 1
    if settings.motion_model == "unicycle" and model == "cv" and state["n_updates"] >= settings.unicycle_init_updates:
        for c in range(len(x)):
            x[c], p[c] = models.cv_to_unicycle(x[c, :4], p[c, :4, :4], settings.init_yaw_rate_sigma_radps)
        state["model"] = "unicycle"
    return ~ok
