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

Outputs go to flat per-sample arrays (the input's row order), so nothing per step is a Python object.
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
    _joseph_update,
    _safe_r,
    _unicycle_states_to_cv,
    safe_r_batch,
)
from estimation.pf import ParticleFilter, PfSettings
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


def _cv_predict(x: np.ndarray, p: np.ndarray, dt_s: np.ndarray, q_psd: float) -> tuple[np.ndarray, np.ndarray]:
    """Predict a batch (U, 4), (U, 4, 4): x = F x, P = F P F^T + Q with each row's own dt (U,).

    F and Q come from the tracker's cache (:func:`estimation.kalman._cv_f_q`, one pair per distinct dt), so
    every number is the per-track filter's.
    """
    dts, inverse = np.unique(dt_s, return_inverse=True)
    pairs = [_cv_f_q(float(dt), q_psd) for dt in dts.tolist()]
    if len(pairs) == 1:
        f, q = pairs[0]
    else:
        f, q = np.array([fq[0] for fq in pairs])[inverse], np.array([fq[1] for fq in pairs])[inverse]
    return (f @ x[:, :, None])[:, :, 0], f @ p @ f.swapaxes(-1, -2) + q


class _Lockstep:
    """The stacked filter state of N series (ordered longest first) and the flat per-sample outputs.

    States are held 5 wide (x (N, 5), P (N, 5, 5)): a CV filter uses the leading 4 x 4 block, a unicycle one
    (after ``unicycle_init_updates`` updates as a CV filter, as :class:`~estimation.kalman.KalmanTrackFilter`) all.
    """

    def __init__(self, starts: np.ndarray, n_rows: int, settings: TrackerSettings):
        n = len(starts)
        self.starts = starts
        self.settings = settings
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
        self.t_s[idx] = t
        self.started[idx] = True

    def predict(self, idx: np.ndarray, t: np.ndarray) -> None:
        """Predict the filters ``idx`` to times t (U,) (those already there stay, as ``predict_filters``)."""
        dt = t - self.t_s[idx]
        move = dt > 0.0
        idx, dt = idx[move], dt[move]
        if not idx.size:
            return
        s = self.settings
        uni = self.unicycle[idx]
        cv, dt_cv = (idx, dt) if not uni.any() else (idx[~uni], dt[~uni])
        if cv.size:
            self.x[cv, :4], self.P[cv, :4, :4] = _cv_predict(self.x[cv, :4], self.P[cv, :4, :4], dt_cv,
                                                             s.accel_psd_m2ps3)  # fmt: skip
        if uni.any():
            un = idx[uni]
            x, f, q = models.unicycle_predict_batch(self.x[un], dt[uni], s.accel_psd_m2ps3, s.yaw_accel_psd_rad2ps3)
            self.x[un], self.P[un] = x, f @ self.P[un] @ f.swapaxes(-1, -2) + q
        self.t_s[idx] = t[move]

    def update(self, idx: np.ndarray, rows: np.ndarray, ctx: BatchRContext, est: BatchNoiseEstimator) -> None:
        """R for every update from one call of ``est``, one Joseph-form update per model, the estimator's feedback."""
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
        n = models.STATE_DIM[model]
        h, eye = _H_I[model]
        y, s, _, _, x_post, p_post = _joseph_update(self.x[idx, :n, None], self.P[idx, :n, :n], z[:, :, None], r, h,
                                                    eye)  # fmt: skip
        ok = np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(p_post).all(axis=(1, 2))
        p_post = 0.5 * (p_post + p_post.swapaxes(-1, -2))
        if model == "unicycle":
            x_post[:, 2, 0] = models.wrap_angle(x_post[:, 2, 0])
        good, rows = idx[ok], rows[ok]
        self.x[good, :n], self.P[good, :n, :n] = x_post[ok, :, 0], p_post[ok]
        self.out_r[rows], self.out_y[rows], self.out_s[rows] = r[ok], y[ok, :, 0], s[ok]
        self.updated[rows] = True
        return ok

    def _start_unicycles(self, idx: np.ndarray) -> None:
        """Convert CV filters to unicycle ones after ``unicycle_init_updates`` updates (``models.cv_to_unicycle``)."""
        s = self.settings
        due = ~self.unicycle[idx] & (self.n_updates[idx] >= s.unicycle_init_updates)
        for n in idx[due].tolist():
            self.x[n], self.P[n] = models.cv_to_unicycle(self.x[n, :4], self.P[n, :4, :4], s.init_yaw_rate_sigma_radps)
            self.unicycle[n] = True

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
    true_sigma_m: float | None = None,
    r_factory: Callable[[], MeasurementNoiseEstimator] | None = None,
    on_step: Callable[[int], None] | None = None,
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
        true_sigma_m: true sigma [m] for the oracle, or ``None``.
        r_factory: zero-argument factory of fresh per-track estimators, for estimators without a batched twin.
        on_step: called after each step with the number of samples it processed (progress display).
    """
    settings = _single_model_settings(settings, model)
    est = _batch_of(r_estimator, r_factory)
    offsets, times, z_all = _flat_inputs(series)
    lengths = np.diff(offsets)
    order = np.argsort(-lengths, kind="stable")  # longest first: the running tracks of step k are a prefix
    running = np.sort(lengths)[::-1]
    state = _Lockstep(offsets[:-1][order], len(times), settings)
    est.reset(len(series))
    finite_all = np.isfinite(z_all).all(axis=1)
    for k in range(int(running[0]) if len(running) else 0):
        n_k = int(np.searchsorted(-running, -k, side="left"))  # series with more than k samples
        idx = np.arange(n_k)
        rows = state.starts[:n_k] + k
        t, z, finite = times[rows], z_all[rows], finite_all[rows]
        was = state.started[:n_k].copy()
        _step(state, est, idx, rows, t, z, finite, was, nominal_sigma_m, true_sigma_m)
        if on_step is not None:
            on_step(n_k)
    return BatchFilterResult(offsets, times, state.out_x, state.out_p, state.out_r, state.out_y, state.out_s,
                             state.updated, settings.motion_model, "ekf")  # fmt: skip


def _step(state: _Lockstep, est, idx, rows, t, z, finite, was, nominal_sigma_m, true_sigma_m) -> None:
    """One lockstep step: start, predict, update (one R call), record."""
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
                None if true_sigma_m is None else np.full(n_u, float(true_sigma_m)),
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
