"""The hindsight limit: a Kalman filter whose process noise and R scale are tuned on the truth of the run it scores.

Not an estimator anyone can run online: it is the benchmark row every other row is measured against, per cell, as
a ratio (the hindsight-optimised Kalman filter of Greenberg et al., NeurIPS 2023, is the anchor: a well-tuned KF
beat their learned trackers). The filter is the benchmark's own (:func:`estimation.tracker.filter_trajectory`: the
CV Kalman filter, or the unicycle EKF where the cell's filter model is the unicycle) with the ``fixed`` R estimator;
two numbers are tuned to minimise the position RMSE against the truth of the very run:

* q, the white-acceleration PSD [m^2/s^3] (for the unicycle the yaw-acceleration PSD is scaled by the same factor
  q / q_base, so one number sets the whole process noise), searched in log10 q;
* s, the R scale: R = (s sigma_nominal)^2 I, searched in log10 s (the initial position variance stays the nominal
  sigma^2, so s = 1 and q = q_base is exactly the ``fixed`` row).

Search (deterministic, per series): a coarse grid over (log10 q, log10 s) plus the base point (q_base, 1), then
Nelder-Mead from the best of them, inside the grid's bounds (:func:`nelder_mead_points`: the algorithm of
``scipy.optimize.minimize(method="Nelder-Mead")``, point for point). Since the base point is evaluated, the
hindsight RMSE is never above the ``fixed`` row's. The answer is the best point evaluated; the search stops when
the simplex is within ``refine_xatol`` in both log coordinates (a factor 10^0.03 = 1.07 in q and s) and within
1e-6 m in RMSE, or after ``refine_evaluations`` evaluations.

Cost (the search used to be ~60 % of the tracking benchmark's CPU): the search is the same, its evaluations are
cheaper and batched, and the numbers it compares are those of the plain search (one ``filter_trajectory`` run per
point), so it picks the same point:

* CV: :func:`cv_filter_rmse` runs one candidate in scalar Python (the 4-state filter is two 2-state axes sharing
  one covariance), ~20x cheaper than ``filter_trajectory``; it rounds differently (~1e-15 relative in the RMSE),
  which no comparison of the search has come near (``tests/test_hindsight.py`` checks the optimum, measured on
  benchmark cells).
* unicycle: candidates of one series run together in
  :func:`estimation.trajectory_filter.filter_candidate_positions` (the arithmetic of ``filter_trajectory``, bit
  for bit); the grid is one batch, and each Nelder-Mead round evaluates the point asked for with every point the
  next two steps may ask (:func:`nelder_mead_points` announces them), so ~36 filter runs become ~8 batches.
* many series (:func:`hindsight_filters`): the unicycle rounds of all series are one lockstep run of
  :func:`estimation.trajectory_filter.filter_trajectories` with a q and R per filter (guessing only the rest of
  each step: the lockstep's cost grows with its filters); about 0.6x the cost of the series one by one.

The filter output returned is ``filter_trajectory`` at the chosen point (one series) or the same numbers from the
lockstep run (many series).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Generator, Sequence
from dataclasses import dataclass, replace

import numpy as np

from estimation.metrics import tracking_metrics
from estimation.r_base import BatchNoiseEstimator, BatchRContext
from estimation.r_estimators import DEFAULT_FLOOR_M2, FixedR
from estimation.tracker import FilterResult, TrackerSettings
from estimation.trajectory_filter import (
    checked_series,
    filter_candidate_positions,
    filter_trajectories,
    filter_trajectory,
)

LOG10_Q_GRID = (-6.0, -3.0, -1.5, 0.0, 1.5)  # coarse grid of log10 q [log10 m^2/s^3]
LOG10_SCALE_GRID = (-0.5, 0.0, 0.5)  # coarse grid of log10 s (R sigma / nominal sigma) [-]
LOG10_Q_BOUNDS = (-8.0, 2.0)  # search bounds of log10 q [log10 m^2/s^3] (-4 until 2026-12-24: above the optimum of
# noise-free straight lines and circles, which an online bank with members below 1e-4 then beat)
LOG10_SCALE_BOUNDS = (-1.0, 1.0)  # search bounds of log10 s [-]
REFINE_FATOL_M = 1e-6  # Nelder-Mead's absolute tolerance on the RMSE [m]
KEY_DECIMALS = 12  # a point is evaluated (and remembered) at its coordinates rounded to this many decimals [-]

# Nelder-Mead coefficients (the standard ones, scipy's defaults): reflection, expansion, contraction, shrink
NM_RHO, NM_CHI, NM_PSI, NM_SIGMA = 1, 2, 0.5, 0.5


@dataclass(frozen=True)
class HindsightSettings:
    """How the hindsight filter searches its two numbers.

    Attributes:
        log10_q_grid: coarse grid of log10 q [log10 m^2/s^3].
        log10_scale_grid: coarse grid of log10 s [-].
        log10_q_bounds: (low, high) bounds of log10 q in the refinement [log10 m^2/s^3].
        log10_scale_bounds: (low, high) bounds of log10 s in the refinement [-].
        refine_evaluations: most filter runs of the Nelder-Mead refinement (0: grid only).
        refine_xatol: Nelder-Mead's absolute tolerance on (log10 q, log10 s) [-].
    """

    log10_q_grid: tuple[float, ...] = LOG10_Q_GRID
    log10_scale_grid: tuple[float, ...] = LOG10_SCALE_GRID
    log10_q_bounds: tuple[float, float] = LOG10_Q_BOUNDS
    log10_scale_bounds: tuple[float, float] = LOG10_SCALE_BOUNDS
    refine_evaluations: int = 24
    refine_xatol: float = 0.03


@dataclass(frozen=True)
class HindsightResult:
    """The tuned filter's output and what was tuned.

    Attributes:
        result: the filter output at the best (q, s).
        accel_psd_m2ps3: the best q [m^2/s^3].
        r_scale: the best s [-] (R = (s sigma_nominal)^2 I).
        rmse_m: the position RMSE at the best (q, s) [m].
        evaluations: distinct points the search asked for (the plain search's filter runs; points evaluated
            ahead in a batch and never asked for do not count).
    """

    result: FilterResult
    accel_psd_m2ps3: float
    r_scale: float
    rmse_m: float
    evaluations: int


def tuned_settings(tracker: TrackerSettings, accel_psd_m2ps3: float) -> TrackerSettings:
    """``tracker`` with acceleration PSD q; the unicycle's yaw PSD scaled by the same factor q / q_base."""
    yaw = _yaw_psd(tracker, accel_psd_m2ps3)
    return replace(tracker, accel_psd_m2ps3=float(accel_psd_m2ps3), yaw_accel_psd_rad2ps3=yaw)


def plain_filter_settings(tracker: TrackerSettings) -> TrackerSettings:
    """``tracker`` with the filter variants (adapted Q, robust update) off.

    The hindsight filter is the plain Kalman filter with a tuned q and R; its fast evaluations implement only it.
    """
    return replace(tracker, adaptive_q="off", robust_update="off")


def _yaw_psd(tracker: TrackerSettings, accel_psd_m2ps3: float) -> float:
    """The yaw-acceleration PSD that goes with acceleration PSD q: the base one times q / q_base [rad^2/s^3]."""
    base = tracker.accel_psd_m2ps3
    return float(tracker.yaw_accel_psd_rad2ps3 * (accel_psd_m2ps3 / base if base > 0 else 1.0))


# --------------------------------------------------------------------------------------------------------------
# Nelder-Mead as a generator (many searches share one batched evaluation)
# --------------------------------------------------------------------------------------------------------------


class _BudgetSpent(Exception):
    """The search has used its evaluations."""


def nelder_mead_points(
    initial_simplex: np.ndarray,
    bounds: Sequence[tuple[float, float]],
    max_evaluations: int,
    xatol: float,
    fatol: float,
    lookahead: bool = False,
) -> Generator[tuple[np.ndarray, list[np.ndarray]], float, tuple[np.ndarray, float]]:
    """Nelder-Mead over a box, as a generator: it yields each point to evaluate and is sent the value there.

    The algorithm and arithmetic of ``scipy.optimize.minimize(f, x0, method="Nelder-Mead", bounds=bounds,
    options={"initial_simplex": ..., "maxfev": ..., "xatol": ..., "fatol": ...})`` (coefficients rho 1, chi 2,
    psi 0.5, sigma 0.5; every new vertex clipped to the box; at most ``max_evaluations`` evaluations; stop when
    every vertex is within ``xatol`` of the best in every coordinate and within ``fatol`` in value), so the points
    asked for are scipy's (``tests/test_hindsight.py`` checks it). Written out here because scipy drives ``f``
    itself: a generator lets many searches be answered by one batched evaluation. Returns (best point, value).

    Each yield is (point, also): ``also`` lists points the search may ask next, for an evaluator that batches
    them (a guess, never needed for the answer): the rest of this step, and with ``lookahead`` the points of the
    step after it for every way this step can end.
    """
    lower, upper = np.asarray(bounds, dtype=float).T
    sim = np.array(initial_simplex, dtype=float)
    sim = np.clip(np.where(sim > upper, 2 * upper - sim, sim), lower, upper)  # vertices above the box reflected in
    n = sim.shape[1]
    fsim = np.full(n + 1, np.inf)
    calls = [0]

    def value_at(point: np.ndarray, also: Sequence[np.ndarray] = ()):
        """Yield (``point``, ``also``) and return the value sent back for ``point``; raise when the budget is spent."""
        if calls[0] >= max_evaluations:
            raise _BudgetSpent
        calls[0] += 1
        return (yield point.copy(), [a.copy() for a in also])

    orders = itertools.permutations(range(n + 1)) if lookahead else ()  # the first step, for every order of values
    first_step = [q for order in orders for q in _step_points(sim[list(order)], lower, upper)]
    try:
        for k in range(n + 1):
            fsim[k] = yield from value_at(sim[k], [*sim[k + 1 :], *first_step])
    except _BudgetSpent:
        pass
    order = np.argsort(fsim)
    sim, fsim = sim[order], fsim[order]
    while calls[0] < max_evaluations:
        if np.max(np.abs(sim[1:] - sim[0])) <= xatol and np.max(np.abs(fsim[0] - fsim[1:])) <= fatol:
            break
        try:
            yield from _nelder_mead_iteration(sim, fsim, lower, upper, value_at, lookahead)
        except _BudgetSpent:
            pass
        order = np.argsort(fsim)
        sim, fsim = sim[order], fsim[order]
    return sim[0], float(fsim[0])


def _step_points(sim: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, ...]:
    """Reflection, expansion, outside and inside contraction of the worst vertex of a sorted simplex (N+1, N)."""
    xbar = np.add.reduce(sim[:-1], 0) / sim.shape[1]
    xr = np.clip((1 + NM_RHO) * xbar - NM_RHO * sim[-1], lower, upper)
    xe = np.clip((1 + NM_RHO * NM_CHI) * xbar - NM_RHO * NM_CHI * sim[-1], lower, upper)
    xc = np.clip((1 + NM_PSI * NM_RHO) * xbar - NM_PSI * NM_RHO * sim[-1], lower, upper)
    xcc = np.clip((1 - NM_PSI) * xbar + NM_PSI * sim[-1], lower, upper)
    return xr, xe, xc, xcc


def _next_step_points(sim: np.ndarray, xr, xe, xc, xcc, lower, upper) -> list[np.ndarray]:
    """The step points of the simplex after this step, for every way it can end (the new vertex's rank known).

    Expansion or reflection better than the best: the new vertex is first; reflection between: ranks 1..N-1;
    a contraction: any rank. (A shrink announces its own points.)
    """
    kept, n = sim[:-1], sim.shape[1]
    ends = [(xe, range(1)), (xr, range(1)), (xr, range(1, n)), (xc, range(n + 1)), (xcc, range(n + 1))]
    out = []
    for vertex, ranks in ends:
        for rank in ranks:
            out.extend(_step_points(np.concatenate([kept[:rank], vertex[None], kept[rank:]]), lower, upper))
    return out


def _nelder_mead_iteration(sim, fsim, lower, upper, value_at, lookahead: bool):
    """One Nelder-Mead step on the sorted simplex ``sim`` (N+1, N) with values ``fsim``, in place.

    Every point the step may ask for follows from the simplex alone, so all are formed first and the reflection
    announces the others (and, with ``lookahead``, those of the next step) for a batched evaluator.
    """
    xr, xe, xc, xcc = _step_points(sim, lower, upper)
    shrunk = [np.clip(sim[0] + NM_SIGMA * (sim[j] - sim[0]), lower, upper) for j in range(1, len(sim))]
    after = [*shrunk, *_next_step_points(sim, xr, xe, xc, xcc, lower, upper)] if lookahead else []
    fxr = yield from value_at(xr, [xe, xc, xcc, *after])
    if fxr < fsim[0]:
        fxe = yield from value_at(xe)
        sim[-1], fsim[-1] = (xe, fxe) if fxe < fxr else (xr, fxr)
        return
    if fxr < fsim[-2]:
        sim[-1], fsim[-1] = xr, fxr
        return
    if fxr < fsim[-1]:
        fxc = yield from value_at(xc)
        if fxc <= fxr:
            sim[-1], fsim[-1] = xc, fxc
            return
    else:
        fxcc = yield from value_at(xcc)
        if fxcc < fsim[-1]:
            sim[-1], fsim[-1] = xcc, fxcc
            return
    for j, point in enumerate(shrunk, start=1):  # shrink towards the best vertex
        sim[j] = point
        fsim[j] = yield from value_at(point, shrunk[j:])


def _send(search: Generator, value: float | None) -> tuple[np.ndarray, list[np.ndarray]] | None:
    """What ``search`` asks next (point, points it may ask after) once sent ``value`` (``None`` primes it)."""
    try:
        return next(search) if value is None else search.send(value)
    except StopIteration:
        return None


# --------------------------------------------------------------------------------------------------------------
# Batched evaluation: candidates x series in one lockstep filter run
# --------------------------------------------------------------------------------------------------------------


class _PerFilterFixedR(BatchNoiseEstimator):
    """R = max(sigma_n^2, floor) I with each lockstep filter's own sigma (:class:`FixedR` with one sigma per filter).

    Args:
        sigma_m: (N,) sigma of each filter, in the lockstep order [m].
    """

    def __init__(self, sigma_m: np.ndarray):
        self.variance_m2 = np.maximum(np.asarray(sigma_m, dtype=float) ** 2, DEFAULT_FLOOR_M2)

    def _fresh_state(self, n_tracks: int) -> dict[str, np.ndarray]:
        """Stateless."""
        return {}

    def estimate(self, rows: np.ndarray, ctx: BatchRContext) -> np.ndarray:
        """sigma_n^2 I for the updates of filters ``rows``."""
        out = np.zeros((len(rows), 2, 2))
        out[:, 0, 0] = out[:, 1, 1] = self.variance_m2[rows]
        return out


@dataclass(frozen=True)
class _Series:
    """One series the search tunes a filter on: times (T,), measurements (T, 2), truth (T, 2)."""

    times_s: np.ndarray
    measurements_m: np.ndarray
    truth_m: np.ndarray


def _key(point) -> tuple[float, float]:
    """A point (log10 q, log10 s) as the rounded pair it is evaluated at and remembered by."""
    return round(float(point[0]), KEY_DECIMALS), round(float(point[1]), KEY_DECIMALS)


def _filter_jobs(series: Sequence[_Series], jobs: Sequence[tuple[int, tuple[float, float]]], model: str,
                 nominal_sigma_m: float, tracker: TrackerSettings) -> list[FilterResult]:  # fmt: skip
    """The filter output of every job (series index, (log10 q, log10 s)), all jobs in one lockstep run.

    Jobs go in longest series first (stable), the lockstep's own order, so filter j of the run is job j.
    """
    order = sorted(range(len(jobs)), key=lambda j: -len(series[jobs[j][0]].times_s))
    ordered = [jobs[j] for j in order]
    q = [10.0 ** key[0] for _, key in ordered]
    run = filter_trajectories(
        [(series[i].times_s, series[i].measurements_m) for i, _ in ordered],
        _PerFilterFixedR(np.array([nominal_sigma_m * 10.0 ** key[1] for _, key in ordered])),
        tracker,
        model=model,
        nominal_sigma_m=nominal_sigma_m,
        accel_psd_m2ps3=np.array(q, dtype=float),
        yaw_accel_psd_rad2ps3=np.array([_yaw_psd(tracker, q_j) for q_j in q], dtype=float),
    )
    results: list[FilterResult | None] = [None] * len(jobs)
    for position, j in enumerate(order):
        results[j] = run.track(position)
    return results


def _rmse(series: _Series, positions_m: np.ndarray) -> float:
    """Position RMSE of ``positions_m`` (T, 2) against the truth (+inf when not finite: the search avoids it)."""
    rmse = tracking_metrics(series.times_s, series.truth_m, positions_m)["rmse"]
    return rmse if math.isfinite(rmse) else math.inf


def _one_series_rmse(data: _Series, keys: Sequence[tuple[float, float]], model, nominal_sigma_m, tracker) -> list:
    """RMSE of every candidate ``keys`` on one series, in one :func:`filter_candidate_positions` batch.

    A candidate that batch reports failed is run alone (``filter_trajectories``), as the per-series filter runs.
    """
    q = np.array([10.0 ** key[0] for key in keys])
    sigma = np.array([nominal_sigma_m * 10.0 ** key[1] for key in keys])
    positions, failed = filter_candidate_positions(
        data.times_s, data.measurements_m, np.maximum(sigma**2, DEFAULT_FLOOR_M2), q,
        np.array([_yaw_psd(tracker, q_c) for q_c in q.tolist()]), tracker, model=model,
        nominal_sigma_m=nominal_sigma_m,
    )  # fmt: skip
    out = [_rmse(data, positions[c]) for c in range(len(keys))]
    for c in np.flatnonzero(failed).tolist():
        out[c] = _rmse(data, _filter_jobs([data], [(0, keys[c])], model, nominal_sigma_m, tracker)[0].x[:, :2])
    return out


def cv_filter_rmse(times_s: np.ndarray, measurements_m: np.ndarray, truth_m: np.ndarray, r_var_m2: float,
                   accel_psd_m2ps3: float, tracker: TrackerSettings, nominal_sigma_m: float) -> float:  # fmt: skip
    """Position RMSE of the CV Kalman filter with R = r I and PSD q on one series, in scalar Python (~1 ms).

    ``times_s`` (T,) [s], ``measurements_m`` (T, 2) (NaN rows missing) and ``truth_m`` (T, 2) [m] as checked by
    :func:`estimation.trajectory_filter.checked_series`; R variance [m^2]; q [m^2/s^3]; nominal sigma [m] (the
    initial position variance).

    The filter of ``filter_trajectory(..., "cv", FixedR(sigma_m=sqrt(r)), ...)`` written out: with an isotropic R,
    a diagonal start and the same Q on both axes, the 4-state filter is two 2-state filters (position, velocity)
    with ONE covariance P = [[p00, p01], [p01, p11]] shared by both axes. Per sample (dt > 0)::

        predict:  p = x + dt v,  P = F P F^T + q [[dt^3/3, dt^2/2], [dt^2/2, dt]],  F = [[1, dt], [0, 1]]
        update:   S = p00 + r,  K = [p00, p01] / S,  x += K (z - p),
                  P = (I - K H) P (I - K H)^T + r K K^T  (Joseph form, H = [1, 0]),  then symmetrised

    The same equations as the matrix filter, rounded differently (relative differences ~1e-15 in the RMSE): the
    search's comparisons come out the same, and the chosen filter is run by ``filter_trajectory`` itself.
    """
    times, z, truth = np.asarray(times_s).tolist(), np.asarray(measurements_m).tolist(), np.asarray(truth_m).tolist()
    finite = np.isfinite(measurements_m).all(axis=1).tolist()
    if True not in finite:
        return math.inf
    k0 = finite.index(True)
    r, q = float(r_var_m2), float(accel_psd_m2ps3)
    p00, p01, p11 = max(float(nominal_sigma_m) ** 2, DEFAULT_FLOOR_M2), 0.0, tracker.init_speed_sigma_mps**2
    (px, py), vx, vy, t_last = z[k0], 0.0, 0.0, times[k0]
    sq_sum, count = 0.0, 0
    for k in range(k0, len(times)):
        dt = times[k] - t_last
        if dt > 0.0:  # predict (a sample at the filter's own time is not predicted to)
            px, py, t_last = px + dt * vx, py + dt * vy, times[k]
            f01 = p01 + dt * p11
            p00, p01 = p00 + dt * p01 + dt * f01 + q * (dt**3 / 3.0), f01 + q * (dt**2 / 2.0)
            p11 += q * dt
        if finite[k] and k > k0:  # update
            s = p00 + r
            k_p, k_v = p00 / s, p01 / s
            (zx, zy), a = z[k], 1.0 - k_p
            yx, yy = zx - px, zy - py
            px, py, vx, vy = px + k_p * yx, py + k_p * yy, vx + k_v * yx, vy + k_v * yy
            m10, m11 = p01 - k_v * p00, p11 - k_v * p01  # rows of (I - K H) P
            n01, n10 = -(a * p00) * k_v + a * p01 + k_p * k_v * r, m10 * a + k_p * k_v * r
            p00, p11 = a * p00 * a + k_p * k_p * r, -m10 * k_v + m11 + k_v * k_v * r
            p01 = 0.5 * (n01 + n10)
        tx, ty = truth[k]
        if math.isfinite(tx) and math.isfinite(ty):
            sq_sum += (px - tx) ** 2 + (py - ty) ** 2
            count += 1
    rmse = math.sqrt(sq_sum / count) if count else math.nan
    return rmse if math.isfinite(rmse) else math.inf


def _evaluate(series, jobs, model, nominal_sigma_m, tracker) -> dict[tuple[int, tuple[float, float]], float]:
    """RMSE of every distinct job (series index, point key): one batch per round.

    CV: :func:`cv_filter_rmse` per job. Unicycle: jobs of one series in one :func:`filter_candidate_positions`
    batch; of several series, one lockstep run of them all.
    """
    todo = list(dict.fromkeys(jobs))
    if not todo:
        return {}
    if model == "cv":
        return {(i, key): cv_filter_rmse(series[i].times_s, series[i].measurements_m, series[i].truth_m,
                                         max((nominal_sigma_m * 10.0 ** key[1]) ** 2, DEFAULT_FLOOR_M2), 10.0 ** key[0],
                                         tracker, nominal_sigma_m) for i, key in todo}  # fmt: skip
    if len({i for i, _ in todo}) == 1:
        i = todo[0][0]
        values = _one_series_rmse(series[i], [key for _, key in todo], model, nominal_sigma_m, tracker)
    else:
        results = _filter_jobs(series, todo, model, nominal_sigma_m, tracker)
        values = [_rmse(series[i], result.x[:, :2]) for (i, _), result in zip(todo, results, strict=True)]
    return dict(zip(todo, values, strict=True))


# --------------------------------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------------------------------


def hindsight_filters(
    series: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    model: str,
    nominal_sigma_m: float,
    tracker: TrackerSettings | None = None,
    settings: HindsightSettings | None = None,
) -> list[HindsightResult]:
    """:func:`hindsight_filter` of many series (times, measurements, truth), the searches evaluated together.

    Every round of the searches (the grid, then one Nelder-Mead step of each unfinished search, with the points
    that step may ask next) is one batched filter run, and each series' result is what :func:`hindsight_filter`
    gives on it alone.
    """
    tracker = plain_filter_settings(tracker or TrackerSettings())
    settings = settings or HindsightSettings()
    data = []
    for times_s, measurements_m, truth_m in series:
        times, z = checked_series(times_s, measurements_m)
        data.append(_Series(times, z, np.asarray(truth_m, dtype=float).reshape(-1, 2)))
    caches: list[dict[tuple[float, float], float]] = [{} for _ in data]  # RMSE by point asked, in asking order

    def evaluate(jobs) -> dict:
        """The RMSE of ``jobs`` (series, point key)."""
        return _evaluate(data, jobs, model, nominal_sigma_m, tracker)

    base = (math.log10(max(tracker.accel_psd_m2ps3, 1e-12)), 0.0)
    starts = [base] + [(lq, ls) for lq in settings.log10_q_grid for ls in settings.log10_scale_grid]
    for (i, key), value in evaluate([(i, _key(p)) for i in range(len(data)) for p in starts]).items():
        caches[i][key] = value
    best = [min(starts, key=lambda p, c=cache: c[_key(p)]) for cache in caches]
    if settings.refine_evaluations > 0:
        # a scalar CV run costs per point: no guesses; one unicycle series: a batch costs about one run, so guess
        # two steps ahead; many: the lockstep's cost grows with its filters, so guess only the rest of each step
        _refine(best, caches, settings, evaluate, speculate=model != "cv", lookahead=len(data) == 1)
    chosen = [min(cache.items(), key=lambda item: item[1]) for cache in caches]
    final = [_final_run(data[0], chosen[0][0], model, nominal_sigma_m, tracker)] if len(data) == 1 else _filter_jobs(
        data, [(i, key) for i, (key, _) in enumerate(chosen)], model, nominal_sigma_m, tracker)  # fmt: skip
    return [HindsightResult(_copied(result), 10.0**lq, 10.0**ls, _rmse(one, result.x[:, :2]), len(cache))
            for ((lq, ls), _), result, cache, one in zip(chosen, final, caches, data, strict=True)]  # fmt: skip


def _refine(best, caches, settings: HindsightSettings, evaluate, speculate: bool, lookahead: bool) -> None:
    """Nelder-Mead from each series' best start, all searches in lockstep (one batched evaluation per round).

    With ``speculate`` a round evaluates the point each search asks for and the points it says it may ask next
    (with ``lookahead``, those of the next step too); those wait in ``spare`` and enter the search's cache (the
    points it asked, in order) only when asked, so the answer and the evaluation count are those of the search run
    one point at a time.
    """
    bounds = (settings.log10_q_bounds, settings.log10_scale_bounds)
    step = np.array([_grid_step(settings.log10_q_grid), _grid_step(settings.log10_scale_grid)]) / 2
    lows, highs = [b[0] for b in bounds], [b[1] for b in bounds]
    searches, asked = [], {}
    spare: list[dict[tuple[float, float], float]] = [{} for _ in best]
    for i, start in enumerate(best):
        simplex = np.clip(np.array([start, start + np.array([step[0], 0.0]), start + np.array([0.0, step[1]])]), lows,
                          highs)  # fmt: skip
        searches.append(nelder_mead_points(simplex, bounds, settings.refine_evaluations, settings.refine_xatol,
                                           REFINE_FATOL_M, lookahead=speculate and lookahead))  # fmt: skip
        asked[i] = _send(searches[i], None)
    while True:
        for i in list(asked):
            asked[i] = _answer_known(searches[i], asked[i], caches[i], spare[i])
        asked = {i: item for i, item in asked.items() if item is not None}
        if not asked:
            return
        jobs = [(i, _key(p)) for i, (point, also) in asked.items() for p in (point, *(also if speculate else ()))
                if _key(p) not in caches[i] and _key(p) not in spare[i]]  # fmt: skip
        for (i, key), value in evaluate(jobs).items():
            spare[i][key] = value


def _final_run(data: _Series, key: tuple[float, float], model, nominal_sigma_m, tracker) -> FilterResult:
    """The filter at point ``key`` on one series (``filter_trajectory``: one run is cheapest so)."""
    return filter_trajectory(data.times_s, data.measurements_m, model, FixedR(sigma_m=nominal_sigma_m * 10.0 ** key[1]),
                             tuned_settings(tracker, 10.0 ** key[0]), nominal_sigma_m=nominal_sigma_m)  # fmt: skip


def _answer_known(search: Generator, item, cache: dict, spare: dict):
    """Send ``search`` the values of the points it asks for that are known; return the first one not known.

    Its ``also`` is extended by that of the last known point answered (an expansion asked after a known
    reflection is announced there), so a batched evaluator still gets the step's other points.
    """
    hint: list[np.ndarray] = []
    while item is not None:
        key = _key(item[0])
        if key not in cache:
            if key not in spare:
                return item[0], [*item[1], *hint]
            cache[key] = spare.pop(key)  # asked now: it joins the search's evaluations, in order
        hint = item[1] or hint
        item = _send(search, cache[key])
    return None


def hindsight_filter(
    times_s: np.ndarray,
    measurements_m: np.ndarray,
    truth_m: np.ndarray,
    model: str,
    nominal_sigma_m: float,
    tracker: TrackerSettings | None = None,
    settings: HindsightSettings | None = None,
) -> HindsightResult:
    """Filter ``measurements_m`` with the q and R scale that minimise the position RMSE against ``truth_m``.

    Args:
        times_s: (T,) times [s].
        measurements_m: (T, 2) measured positions [m] (NaN rows are missing).
        truth_m: (T, 2) true positions [m] (what the search looks at: hindsight).
        model: ``"cv"`` or ``"unicycle"``.
        nominal_sigma_m: nominal sensor sigma [m] (R = (s nominal)^2 I; initial position variance nominal^2).
        tracker: base filter settings (q_base = its acceleration PSD; an adapted Q or a robust update is turned
            off, :func:`plain_filter_settings`); default :class:`TrackerSettings`.
        settings: the search; default :class:`HindsightSettings`.
    """
    return hindsight_filters([(times_s, measurements_m, truth_m)], model, nominal_sigma_m, tracker, settings)[0]


def _copied(result: FilterResult) -> FilterResult:
    """``result`` with its own arrays (not views into a batch run's)."""
    return replace(result, **{name: np.array(getattr(result, name)) for name in ("times_s", "x", "P", "R", "innovation",
                                                                               "S", "updated")})  # fmt: skip


def _grid_step(grid: tuple[float, ...]) -> float:
    """Spacing of a coarse grid (1 for a single point)."""
    return float(np.min(np.diff(sorted(grid)))) if len(grid) > 1 else 1.0
