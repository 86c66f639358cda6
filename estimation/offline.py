"""Offline tracking of recorded trajectories or sensor logs (``sdaenav track``).

Each id of a measurement log is filtered on its own time stamps (missing rows are gaps the filter predicts
across), with any estimator chosen by name: an R estimator name (``fixed``, ``oracle``, ``sage-husa``,
``innovation``, ``vb``, ``sdae``, ``sdae-paper``, ``dae``, ...) runs the EKF with that R; ``pf`` runs the particle
filter with the fixed nominal R. Where the truth is known, metrics follow (:func:`estimation.metrics.tracking_metrics`).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimation.noise import colored_noise
from estimation.registry import NETWORK_R_NAMES

#: {id: (times (T,), positions (T, 2))}
Tracks = dict[int, tuple[np.ndarray, np.ndarray]]

ESTIMATE_COLUMNS = ("t", "id", "x", "y", "vx", "vy", "P_xx", "P_xy", "P_yy", "R_xx", "R_yy")
SUMMARY_KEYS = ("rmse", "mae", "ise", "iae", "max_error", "vel_rmse", "nees_pos_mean", "nis_mean")


def offline_estimator_names() -> list[str]:
    """Every name ``track_all`` accepts."""
    from estimation.r_estimators import R_ESTIMATORS

    return sorted(set(R_ESTIMATORS) | set(NETWORK_R_NAMES) | {"pf"})


def add_noise(tracks: Tracks, kind: str, sigma_m: float, rng: np.random.Generator) -> Tracks:
    """Noisy copies of clean tracks: sigma * unit noise of ``kind`` per axis along each track's time axis."""
    if kind == "none" or sigma_m == 0.0:
        return {i: (t.copy(), xy.copy()) for i, (t, xy) in tracks.items()}
    out = {}
    for i, (t, xy) in sorted(tracks.items()):
        out[i] = (t.copy(), xy + sigma_m * colored_noise(kind, (2, len(t)), rng).T)
    return out


@dataclass
class TrackOutput:
    """Estimates of every id and, where the truth is known, their metrics."""

    estimator: str
    estimates: dict[int, Any] = field(default_factory=dict)  # id -> FilterResult
    metrics: dict[str, Any] = field(default_factory=dict)


def _r_estimator(name: str, r_settings: dict[str, Any] | None = None):
    from estimation.r_estimators import make_r_estimator

    if name in NETWORK_R_NAMES:
        import estimation.sdae_r  # noqa: F401  (registers the network R estimators)
    return make_r_estimator("fixed" if name == "pf" else name, **(r_settings or {}))


def _truth_at(truth: Tracks, track_id: int, times: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """True positions and velocities of ``track_id`` at ``times`` (linear interpolation), or None if unknown."""
    if track_id not in truth:
        return None
    t, xy = truth[track_id]
    if len(t) < 2:
        return None
    pos = np.column_stack([np.interp(times, t, xy[:, 0]), np.interp(times, t, xy[:, 1])])
    v = np.gradient(xy, t, axis=0)
    vel = np.column_stack([np.interp(times, t, v[:, 0]), np.interp(times, t, v[:, 1])])
    inside = (times >= t[0]) & (times <= t[-1])
    pos[~inside] = np.nan
    return pos, vel


def track_all(
    measurements: Tracks,
    estimator: str,
    nominal_sigma_m: float,
    *,
    truth: Tracks | None = None,
    true_sigma_m: float | None = None,
    model: str = "cv",
    seed: int = 0,
    min_samples: int = 2,
    r_settings: dict[str, Any] | None = None,
) -> TrackOutput:
    """Filter every id of ``measurements`` with ``estimator``; add metrics for ids present in ``truth``.

    ``r_settings`` go to the R estimator (e.g. ``{"checkpoint": "my_sdae.safetensors"}`` for the network ones).
    """
    from estimation.metrics import tracking_metrics
    from estimation.pf import PfSettings
    from estimation.tracker import filter_trajectory

    if estimator not in offline_estimator_names():
        raise ValueError(f"unknown estimator {estimator!r}; expected one of: {', '.join(offline_estimator_names())}")
    _r_estimator(estimator, r_settings)  # fail before any work on a bad name, setting or checkpoint
    out = TrackOutput(estimator)
    per_id: dict[int, dict[str, float]] = {}
    children = np.random.SeedSequence(seed).spawn(len(measurements))
    for child, (i, (t, z)) in zip(children, sorted(measurements.items()), strict=True):
        if len(t) < min_samples:
            continue
        res = filter_trajectory(
            t, z, model, _r_estimator(estimator, r_settings), nominal_sigma_m=nominal_sigma_m,
            true_sigma_m=true_sigma_m, method="pf" if estimator == "pf" else "ekf",
            pf_settings=PfSettings(n_particles=500), rng=np.random.default_rng(child),
        )  # fmt: skip
        out.estimates[i] = res
        known = _truth_at(truth, i, t) if truth else None
        if known is not None:
            pos, vel = known
            ok = np.all(np.isfinite(pos), axis=1)
            if ok.sum() >= 2:
                per_id[i] = tracking_metrics(t[ok], pos[ok], res.x[ok, :2], res.P[ok], vel[ok], res.x[ok, 2:],
                                             res.innovation[ok], res.S[ok])  # fmt: skip
    if per_id:
        out.metrics = summarise(per_id)
    return out


def summarise(per_id: dict[int, dict[str, float]]) -> dict[str, Any]:
    """Mean over ids of the headline metrics, the pooled RMSE, and the per-id metrics."""
    summary: dict[str, Any] = {"num_tracks": len(per_id)}
    for key in SUMMARY_KEYS:
        vals = [m[key] for m in per_id.values() if key in m and math.isfinite(m[key])]
        if vals:
            summary[f"mean_{key}"] = float(np.mean(vals))
    n = np.array([m["n"] for m in per_id.values()], dtype=float)
    r = np.array([m["rmse"] for m in per_id.values()], dtype=float)
    summary["pooled_rmse"] = float(np.sqrt(np.sum(n * r**2) / np.sum(n)))
    summary["per_track"] = {str(i): m for i, m in sorted(per_id.items())}
    return summary


def _fmt(v: float) -> str:
    return f"{v:.6g}" if math.isfinite(v) else ""


def write_estimates(path: Path, output: TrackOutput) -> None:
    """``estimates.csv``: one row per measurement time per track (columns :data:`ESTIMATE_COLUMNS`)."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(ESTIMATE_COLUMNS)
        for i, res in sorted(output.estimates.items()):
            for k, t in enumerate(res.times_s):
                x, p, r = res.x[k], res.P[k], res.R[k]
                if not np.all(np.isfinite(x)):
                    continue
                w.writerow([_fmt(t), str(i), *(_fmt(v) for v in (*x, p[0, 0], p[0, 1], p[1, 1], r[0, 0], r[1, 1]))])


def write_metrics(path: Path, output: TrackOutput, config: dict[str, Any]) -> None:
    """``metrics.json``: the configuration and the metrics."""
    doc = {"config": config, "estimator": output.estimator, "metrics": output.metrics}
    path.write_text(json.dumps(doc, indent=2, sort_keys=True, default=float) + "\n", encoding="utf-8")
