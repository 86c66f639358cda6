"""Offline filtering of many recorded trajectories at once: every track advanced in lockstep by sample index.

:func:`filter_trajectories` gives, for each of N measurement series, the same numbers as
:func:`estimation.tracker.filter_trajectory` run on it alone (constant-velocity Kalman filter, Joseph-form update,
the R of any estimator), but computes step k of all N series together:

1. the series are ordered by length, longest first, so the tracks still running at step k are a prefix
   ``[0, n_k)`` of the stacked state arrays x (N, 4), P (N, 4, 4), its time stamps (N,) and last R (N, 2, 2);
2. the sample k of each running track is read from the flat input (its own time stamp: gaps and different sample
   periods stay per track); a track starts at its first finite sample (x = [z, 0, 0], P = diag(sigma^2, sigma^2,
   v0^2, v0^2)), then every step it is predicted to its sample time, x = F x, P = F P F^T + Q (F and Q of its own dt),
   and updated where the sample is finite;
3. the R of every update of the step comes from ONE call of a :class:`~estimation.r_base.BatchNoiseEstimator`
   (the SDAE's forward pass over a (U, 2W) batch of windows, or the classical estimators on arrays), is made
   symmetric positive definite as in the tracker, and the updates run as one stacked Joseph-form update.

Outputs go to flat per-sample arrays (the input's row order), so nothing per step is a Python object.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from estimation import models
from estimation.r_base import BatchNoiseEstimator, BatchRContext, MeasurementNoiseEstimator, batch_estimator
from estimation.r_estimators import DEFAULT_FLOOR_M2, make_r_estimator
from estimation.tracker import FilterResult, TrackerSettings, _joseph_update, safe_r_batch

_H_CV = models.measurement_matrix("cv")
_I4 = np.eye(4)


@dataclass(frozen=True)
class BatchFilterResult:
    """Per-sample output of :func:`filter_trajectories`, flat over all series (series n: rows offsets[n]:[n+1]).

    Attributes are those of :class:`~estimation.tracker.FilterResult`, stacked; :meth:`track` gives one series'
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
    """Predict a batch (U, 4), (U, 4, 4): x = F x, P = F P F^T + Q with each row's own dt (U,) (as models.cv_*)."""
    f = np.broadcast_to(_I4, (len(dt_s), 4, 4)).copy()
    f[:, 0, 2] = f[:, 1, 3] = dt_s
    a, b, c = dt_s**3 / 3.0, dt_s**2 / 2.0, dt_s
    q = np.zeros((len(dt_s), 4, 4))
    q[:, 0, 0] = q[:, 1, 1] = q_psd * a
    q[:, 0, 2] = q[:, 1, 3] = q[:, 2, 0] = q[:, 3, 1] = q_psd * b
    q[:, 2, 2] = q[:, 3, 3] = q_psd * c
    return (f @ x[:, :, None])[:, :, 0], f @ p @ f.swapaxes(-1, -2) + q


class _Lockstep:
    """The stacked filter state of N series (ordered longest first) and the flat per-sample outputs."""

    def __init__(self, starts: np.ndarray, n_rows: int, settings: TrackerSettings):
        n = len(starts)
        self.starts = starts
        self.settings = settings
        self.x, self.P = np.zeros((n, 4)), np.zeros((n, 4, 4))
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
        if idx.size:
            self.x[idx], self.P[idx] = _cv_predict(self.x[idx], self.P[idx], dt, self.settings.accel_psd_m2ps3)
            self.t_s[idx] = t[move]

    def update(self, idx: np.ndarray, rows: np.ndarray, ctx: BatchRContext, est: BatchNoiseEstimator) -> None:
        """R for every update from one call of ``est``, one Joseph-form update, then the estimator's feedback."""
        r = safe_r_batch(est.estimate(idx, ctx), self.last_r[idx])
        y, s, _, _, x_post, p_post = _joseph_update(
            self.x[idx][:, :, None], self.P[idx], ctx.z[:, :, None], r, _H_CV, _I4
        )
        ok = np.isfinite(x_post).all(axis=(1, 2)) & np.isfinite(p_post).all(axis=(1, 2))
        p_post = 0.5 * (p_post + p_post.swapaxes(-1, -2))
        good, rows = idx[ok], rows[ok]
        self.x[good], self.P[good], self.last_r[good] = x_post[ok, :, 0], p_post[ok], r[ok]
        self.out_r[rows], self.out_y[rows], self.out_s[rows] = r[ok], y[ok, :, 0], s[ok]
        self.updated[rows] = True
        if ok.any():
            sub = _take(ctx, ok)
            est.feedback(good, sub, sub.z - x_post[ok, :2, 0], p_post[ok, :2, :2])

    def record(self, idx: np.ndarray, rows: np.ndarray) -> None:
        """Write the states of filters ``idx`` to output ``rows`` (P symmetrised, as ``filter_states``)."""
        self.out_x[rows] = self.x[idx]
        p = self.P[idx]
        self.out_p[rows] = 0.5 * (p + p.swapaxes(-1, -2))


def _take(ctx: BatchRContext, keep: np.ndarray) -> BatchRContext:
    """The rows ``keep`` (mask or indices) of a batch context."""
    return BatchRContext(ctx.t_s[keep], ctx.z[keep], ctx.z_pred[keep], ctx.hph[keep], ctx.nominal_sigma_m[keep],
                         None if ctx.true_sigma_m is None else ctx.true_sigma_m[keep],
                         None if ctx.range_m is None else ctx.range_m[keep])  # fmt: skip


def _flat_inputs(series: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets (N+1,), times (R,) and measurements (R, 2) of N series, concatenated; times checked per series."""
    times = [np.asarray(t, dtype=float).ravel() for t, _ in series]
    z = [np.asarray(m, dtype=float).reshape(-1, 2) for _, m in series]
    for t_n, z_n in zip(times, z, strict=True):
        if len(t_n) != len(z_n):
            raise ValueError(f"times ({len(t_n)}) and measurements ({len(z_n)}) differ in length")
        if np.any(np.diff(t_n) < 0):
            raise ValueError("times must be non-decreasing")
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
    """Filter N measurement series (times (T_n,), positions (T_n, 2); NaN rows missing) in lockstep, CV model.

    Series n's result equals ``filter_trajectory(t_n, z_n, "cv", <fresh estimator>, settings, ...)`` to rounding.

    Args:
        series: the N (times, measurements) pairs; each series' times non-decreasing.
        r_estimator: a per-track estimator (its batched twin is used; without one, one instance per series from
            ``r_factory``) or a :class:`~estimation.r_base.BatchNoiseEstimator`; default the fixed nominal R.
        settings: filter settings (process noise, priors); default :class:`~estimation.tracker.TrackerSettings`.
        model: ``"cv"`` or ``None`` (the settings' model, which must be ``"cv"``).
        nominal_sigma_m: nominal sensor sigma [m].
        true_sigma_m: true sigma [m] for the oracle, or ``None``.
        r_factory: zero-argument factory of fresh per-track estimators, for estimators without a batched twin.
        on_step: called after each step with the number of samples it processed (progress display).
    """
    settings = settings or TrackerSettings()
    if model is not None:
        settings = replace(settings, motion_model=model)
    if settings.motion_model != "cv":
        raise ValueError(f"filter_trajectories runs the constant-velocity model, got {settings.motion_model!r}")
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
                             state.updated, "cv", "ekf")  # fmt: skip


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
