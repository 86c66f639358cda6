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

Search (deterministic): a coarse grid over (log10 q, log10 s) plus the base point (q_base, 1), then Nelder-Mead
(``scipy.optimize.minimize``) from the best of them, inside the grid's bounds. Since the base point is evaluated,
the hindsight RMSE is never above the ``fixed`` row's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import optimize

from estimation.metrics import tracking_metrics
from estimation.r_estimators import FixedR
from estimation.tracker import FilterResult, TrackerSettings, filter_trajectory

LOG10_Q_GRID = (-3.0, -1.5, 0.0, 1.5)  # coarse grid of log10 q [log10 m^2/s^3]
LOG10_SCALE_GRID = (-0.5, 0.0, 0.5)  # coarse grid of log10 s (R sigma / nominal sigma) [-]
LOG10_Q_BOUNDS = (-4.0, 2.0)  # search bounds of log10 q [log10 m^2/s^3]
LOG10_SCALE_BOUNDS = (-1.0, 1.0)  # search bounds of log10 s [-]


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
        evaluations: filter runs spent.
    """

    result: FilterResult
    accel_psd_m2ps3: float
    r_scale: float
    rmse_m: float
    evaluations: int


def tuned_settings(tracker: TrackerSettings, accel_psd_m2ps3: float) -> TrackerSettings:
    """``tracker`` with acceleration PSD q; the unicycle's yaw PSD scaled by the same factor q / q_base."""
    base = tracker.accel_psd_m2ps3
    yaw = tracker.yaw_accel_psd_rad2ps3 * (accel_psd_m2ps3 / base if base > 0 else 1.0)
    return replace(tracker, accel_psd_m2ps3=float(accel_psd_m2ps3), yaw_accel_psd_rad2ps3=float(yaw))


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
        tracker: base filter settings (q_base = its acceleration PSD); default :class:`TrackerSettings`.
        settings: the search; default :class:`HindsightSettings`.
    """
    tracker = tracker or TrackerSettings()
    settings = settings or HindsightSettings()
    times = np.asarray(times_s, dtype=float)
    truth = np.asarray(truth_m, dtype=float)
    cache: dict[tuple[float, float], tuple[float, FilterResult]] = {}

    def run(point) -> tuple[float, FilterResult]:
        """RMSE and filter output at (log10 q, log10 s), each point run once."""
        key = (round(float(point[0]), 12), round(float(point[1]), 12))
        if key not in cache:
            flt = filter_trajectory(
                times,
                measurements_m,
                model,
                FixedR(sigma_m=nominal_sigma_m * 10.0 ** key[1]),
                tuned_settings(tracker, 10.0 ** key[0]),
                nominal_sigma_m=nominal_sigma_m,
            )
            rmse = tracking_metrics(times, truth, flt.x[:, :2])["rmse"]
            cache[key] = (rmse if math.isfinite(rmse) else math.inf, flt)
        return cache[key]

    base = (math.log10(max(tracker.accel_psd_m2ps3, 1e-12)), 0.0)
    starts = [base] + [(lq, ls) for lq in settings.log10_q_grid for ls in settings.log10_scale_grid]
    best = min(starts, key=lambda p: run(p)[0])
    if settings.refine_evaluations > 0:
        bounds = (settings.log10_q_bounds, settings.log10_scale_bounds)
        step = np.array([_grid_step(settings.log10_q_grid), _grid_step(settings.log10_scale_grid)]) / 2
        simplex = np.array([best, best + np.array([step[0], 0.0]), best + np.array([0.0, step[1]])])
        simplex = np.clip(simplex, [b[0] for b in bounds], [b[1] for b in bounds])
        optimize.minimize(
            lambda p: run(p)[0],
            np.asarray(best),
            method="Nelder-Mead",
            bounds=bounds,
            options={"maxfev": settings.refine_evaluations, "xatol": settings.refine_xatol, "fatol": 1e-6,
                     "initial_simplex": simplex},
        )  # fmt: skip
    (lq, ls), (rmse, flt) = min(cache.items(), key=lambda item: item[1][0])
    return HindsightResult(flt, 10.0**lq, 10.0**ls, rmse, len(cache))


def _grid_step(grid: tuple[float, ...]) -> float:
    """Spacing of a coarse grid (1 for a single point)."""
    return float(np.min(np.diff(sorted(grid)))) if len(grid) > 1 else 1.0
