"""Tracking metrics: the paper's error integrals (eq. 20-21), consistency (NEES, NIS) and the posterior CRLB.

All functions take plain arrays (time along the first axis); :func:`tracking_metrics` bundles them into a dict of
JSON-friendly floats. Samples where the estimate is not finite (before a filter starts) are left out.

* e(t) = |p_true(t) - p_est(t)| (Euclidean position error) [m]
* ISE = integral e^2 dt [m^2 s], IAE = integral |e| dt [m s] (trapezoid rule over the sample times)
* MAE = mean |e| [m], RMSE = sqrt(mean e^2) [m]
* NEES_k = e_k^T P_k^-1 e_k (position: 2 dof; full state [x, y, vx, vy]: 4 dof); ANEES = mean NEES, whose
  two-sided 95 % interval for N independent samples of d dof is [chi2.ppf(0.025, N d), chi2.ppf(0.975, N d)] / N
* NIS_k = y_k^T S_k^-1 y_k (2 dof), same bounds
* PCRB for the linear-Gaussian constant-velocity model (information-matrix Riccati recursion)
"""

from __future__ import annotations

import numpy as np
from scipy.special import chdtri  # chi2 quantiles without importing scipy.stats (~0.5 s)

from estimation import models


def position_errors(truth_xy: np.ndarray, est_xy: np.ndarray) -> np.ndarray:
    """e(t) = Euclidean distance between true and estimated positions, (T,) [m]."""
    d = np.asarray(est_xy, dtype=float) - np.asarray(truth_xy, dtype=float)
    return np.linalg.norm(d.reshape(len(d), -1), axis=1)


def integral_squared_error(times_s: np.ndarray, errors: np.ndarray) -> float:
    """ISE = integral e(t)^2 dt by the trapezoid rule (eq. 20) [m^2 s]."""
    return float(np.trapezoid(np.square(errors), np.asarray(times_s, dtype=float)))


def integral_absolute_error(times_s: np.ndarray, errors: np.ndarray) -> float:
    """IAE = integral |e(t)| dt by the trapezoid rule (eq. 21) [m s]."""
    return float(np.trapezoid(np.abs(errors), np.asarray(times_s, dtype=float)))


def mean_absolute_error(errors: np.ndarray) -> float:
    """MAE = mean |e| [m]."""
    return float(np.mean(np.abs(errors)))


def root_mean_square_error(errors: np.ndarray) -> float:
    """RMSE = sqrt(mean e^2) [m]."""
    return float(np.sqrt(np.mean(np.square(errors))))


def normalized_squared_error(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per-sample e_k^T C_k^-1 e_k for errors (T, d) and covariances (T, d, d): NEES (state) or NIS (innovation)."""
    err = np.asarray(err, dtype=float)
    cov = np.asarray(cov, dtype=float)
    sol = np.linalg.solve(cov, err[..., None])[..., 0]
    return np.einsum("...i,...i->...", err, sol)


def chi2_average_bounds(dof: int, n_samples: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of the average of ``n_samples`` independent chi-square(``dof``) values (ANEES, ANIS)."""
    alpha = 1.0 - confidence
    total = dof * n_samples
    # chi2.ppf(q, k) = chdtri(k, 1 - q)
    return float(chdtri(total, 1 - alpha / 2) / n_samples), float(chdtri(total, alpha / 2) / n_samples)


def average_consistency(values: np.ndarray, dof: int, confidence: float = 0.95) -> dict[str, float]:
    """Mean of NEES/NIS ``values`` (any shape: runs x steps or steps) with its chi-square bounds and verdict."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {}
    lo, hi = chi2_average_bounds(dof, v.size, confidence)
    mean = float(np.mean(v))
    return {"mean": mean, "lower": lo, "upper": hi, "inside": float(lo <= mean <= hi), "n": float(v.size)}


def pcrb_information(
    times_s: np.ndarray,
    accel_psd_m2ps3: float,
    meas_cov: np.ndarray,
    initial_cov: np.ndarray,
    measured: np.ndarray | None = None,
) -> np.ndarray:
    """Posterior Cramer-Rao bound matrices J_k^-1 (T, 4, 4) of the constant-velocity linear-Gaussian model.

    With J_0 = ``initial_cov``^-1 (the information after the first measurement) and, per step,
    F, Q from :func:`models.cv_transition` / :func:`models.cv_process_noise` over dt_k::

        J_{k+1} = (Q + F J_k^-1 F^T)^-1 + H^T R_{k+1}^-1 H          (the H term only where measured)

    For this model the bound equals the Kalman filter's posterior covariance (the filter is efficient).

    Args:
        times_s: (T,) times [s].
        accel_psd_m2ps3: white-acceleration PSD q of the true motion [m^2/s^3].
        meas_cov: true measurement covariance R, (2, 2) or per step (T, 2, 2) [m^2].
        initial_cov: (4, 4) covariance at the first time (after its measurement).
        measured: (T,) bool, which steps carry a measurement (default all).
    """
    times = np.asarray(times_s, dtype=float).ravel()
    n = len(times)
    r = np.broadcast_to(np.asarray(meas_cov, dtype=float), (n, 2, 2))
    measured = np.ones(n, dtype=bool) if measured is None else np.asarray(measured, dtype=bool)
    h = models.H_CV
    bounds = np.empty((n, 4, 4))
    p = np.asarray(initial_cov, dtype=float).copy()
    bounds[0] = p
    for k in range(1, n):
        dt = times[k] - times[k - 1]
        f = models.cv_transition(dt)
        p_prior = models.cv_process_noise(dt, accel_psd_m2ps3) + f @ p @ f.T
        info = np.linalg.inv(p_prior)
        if measured[k]:
            info = info + h.T @ np.linalg.solve(r[k], h)
        p = np.linalg.inv(info)
        p = 0.5 * (p + p.T)
        bounds[k] = p
    return bounds


def pcrb_position_rmse(
    times_s: np.ndarray,
    accel_psd_m2ps3: float,
    meas_cov: np.ndarray,
    initial_cov: np.ndarray,
    measured: np.ndarray | None = None,
) -> np.ndarray:
    """Lower bound on the position RMSE per step, sqrt(trace of the position block of J_k^-1), (T,) [m]."""
    bounds = pcrb_information(times_s, accel_psd_m2ps3, meas_cov, initial_cov, measured)
    return np.sqrt(bounds[:, 0, 0] + bounds[:, 1, 1])


def _valid_rows(*arrays) -> np.ndarray:
    """Rows where every given array (None ignored) is finite."""
    mask = None
    for a in arrays:
        if a is None:
            continue
        a = np.asarray(a, dtype=float)
        ok = np.all(np.isfinite(a.reshape(len(a), -1)), axis=1)
        mask = ok if mask is None else mask & ok
    return mask


def _consistency_metrics(prefix: str, err: np.ndarray, cov: np.ndarray, dof: int) -> dict[str, float]:
    """``{prefix}_anees``-style entries for errors (T, d) and covariances (T, d, d)."""
    stats = average_consistency(normalized_squared_error(err, cov), dof)
    return {f"{prefix}_{k}": v for k, v in stats.items()}


def tracking_metrics(
    times_s,
    truth_xy,
    est_xy,
    est_P=None,  # noqa: N803 - the covariance's usual name
    truth_v=None,
    est_v=None,
    innovation=None,
    S=None,  # noqa: N803
    pcrb_bound_m=None,
) -> dict[str, float]:
    """Error, consistency and efficiency metrics of one estimated trajectory, as JSON-friendly floats.

    Args:
        times_s: (T,) times [s].
        truth_xy: (T, 2) true positions [m].
        est_xy: (T, 2) estimated positions [m] (NaN rows, e.g. before the filter starts, are skipped).
        est_P: (T, 4, 4) covariance of [x, y, vx, vy] or (T, 2, 2) of the position: adds position NEES, and full
            NEES when it is 4x4 and both velocities are given.
        truth_v: (T, 2) true velocities [m/s].
        est_v: (T, 2) estimated velocities [m/s] (adds ``vel_rmse``).
        innovation: (T, 2) innovations y (NaN where no update), with ``S``: adds NIS.
        S: (T, 2, 2) innovation covariances.
        pcrb_bound_m: (T,) PCRB position-RMSE bound (:func:`pcrb_position_rmse`): adds ``pcrb_rmse`` and
            ``rmse_over_pcrb``.

    Returns:
        ``ise``, ``iae``, ``mae``, ``rmse``, ``max_error``, ``n``, and where inputs allow ``vel_rmse``,
        ``nees_pos_mean/lower/upper/inside/n``, ``nees_full_*``, ``nis_*``, ``pcrb_rmse``, ``rmse_over_pcrb``.
    """
    times = np.asarray(times_s, dtype=float).ravel()
    truth_xy = np.asarray(truth_xy, dtype=float)
    est_xy = np.asarray(est_xy, dtype=float)
    ok = _valid_rows(est_xy, truth_xy)
    e = position_errors(truth_xy[ok], est_xy[ok])
    if e.size == 0:
        return {"n": 0.0}
    out = {
        "ise": integral_squared_error(times[ok], e),
        "iae": integral_absolute_error(times[ok], e),
        "mae": mean_absolute_error(e),
        "rmse": root_mean_square_error(e),
        "max_error": float(np.max(e)),
        "n": float(e.size),
    }
    if truth_v is not None and est_v is not None:
        okv = ok & _valid_rows(truth_v, est_v)
        out["vel_rmse"] = root_mean_square_error(position_errors(np.asarray(truth_v)[okv], np.asarray(est_v)[okv]))
    if est_P is not None:
        p = np.asarray(est_P, dtype=float)
        okp = ok & _valid_rows(p)
        out |= _consistency_metrics("nees_pos", (est_xy - truth_xy)[okp], p[okp][:, :2, :2], 2)
        if p.shape[1] == 4 and truth_v is not None and est_v is not None:
            okf = okp & _valid_rows(truth_v, est_v)
            err4 = np.hstack([est_xy - truth_xy, np.asarray(est_v, dtype=float) - np.asarray(truth_v, dtype=float)])
            out |= _consistency_metrics("nees_full", err4[okf], p[okf], 4)
    if innovation is not None and S is not None:
        oki = _valid_rows(innovation, S)
        out |= _consistency_metrics("nis", np.asarray(innovation, dtype=float)[oki], np.asarray(S, dtype=float)[oki], 2)
    if pcrb_bound_m is not None:
        bound = np.asarray(pcrb_bound_m, dtype=float)[ok]
        out["pcrb_rmse"] = float(np.sqrt(np.mean(np.square(bound))))
        out["rmse_over_pcrb"] = out["rmse"] / out["pcrb_rmse"] if out["pcrb_rmse"] > 0 else float("nan")
    return out
