"""Offline tracking of recorded trajectories or sensor logs (``sdaenav track``).

Each id of a measurement log is filtered on its own time stamps (missing rows are gaps the filter predicts
across), with any estimator chosen by name: an R estimator name (``fixed``, ``oracle``, ``sage-husa``,
``innovation``, ``vb``, ``sdae``, ``sdae-paper``, ``dae``, ...) runs the EKF with that R; ``sdae-aq`` the EKF with
the SDAE R and adaptive process noise (``adaptive_q="whiteness"``), ``sdae-bank`` (the default) the same R with a
bank of filters over q per track (``adaptive_q="bank"``, :mod:`estimation.q_bank`) and Huber's robust update
(``robust_update="huber"``); ``pf`` runs
the particle filter with the fixed nominal R. Where the truth is known, metrics follow
(:func:`estimation.metrics.tracking_metrics`).

Large logs: the EKF estimators filter all ids of a batch in lockstep
(:mod:`estimation.trajectory_filter`), batches of about :data:`BATCH_ROWS` samples follow each other, and
``estimates.csv`` is written batch by batch, so time and memory stay linear in rows with small constants.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from estimation.noise import colored_noise
from estimation.registry import ADAPTIVE_Q_TRACKER_NAMES, NETWORK_R_NAMES, VARIANT_R_NAMES, VARIANT_SETTINGS

#: {id: (times (T,), positions (T, 2))}
Tracks = dict[int, tuple[np.ndarray, np.ndarray]]

ESTIMATE_COLUMNS = ("t", "id", "x", "y", "vx", "vy", "P_xx", "P_xy", "P_yy", "R_xx", "R_yy")
SUMMARY_KEYS = ("rmse", "mae", "ise", "iae", "max_error", "vel_rmse", "nees_pos_mean", "nis_mean")


def offline_estimator_names() -> list[str]:
    """Every name ``track_all`` accepts."""
    from estimation.r_estimators import R_ESTIMATORS

    return sorted(set(R_ESTIMATORS) | set(NETWORK_R_NAMES) | set(ADAPTIVE_Q_TRACKER_NAMES) | {"pf"})


def _filter_settings(name: str, accel_psd_m2ps3: float | None = None):
    """The TrackerSettings of estimator ``name`` offline: the defaults, with a variant's own fields over them.

    ``accel_psd_m2ps3`` (``None``: the tracker's default) replaces the white-acceleration PSD q0 of the motion
    model; with adaptive Q it is where each track's q starts, and the adaptation's bounds are multiples of it.
    """
    from estimation.kalman import TrackerSettings

    fields = dict(VARIANT_SETTINGS.get(name, {}))
    if accel_psd_m2ps3 is not None:
        fields["accel_psd_m2ps3"] = float(accel_psd_m2ps3)
    return TrackerSettings(**fields)


def add_noise(tracks: Tracks, kind: str, sigma_m: float, rng: np.random.Generator) -> Tracks:
    """Noisy copies of clean tracks: sigma * unit noise of ``kind`` per axis along each track's time axis."""
    if kind == "none" or sigma_m == 0.0:
        return {i: (t.copy(), xy.copy()) for i, (t, xy) in tracks.items()}
    out = {}
    for i, (t, xy) in sorted(tracks.items()):
        out[i] = (t.copy(), xy + sigma_m * colored_noise(kind, (2, len(t)), rng).T)
    return out


#: series filtered together in one lockstep batch hold at most about this many samples (memory: ~250 B each)
BATCH_ROWS = 200_000


@dataclass
class TrackOutput:
    """Estimates of every id and, where the truth is known, their metrics.

    Attributes:
        estimator: estimator name.
        estimates: id -> :class:`~estimation.trajectory_filter.FilterResult`; empty when the estimates were
            streamed to a file (``track_all(..., estimates_path=...)``).
        metrics: the summary of :func:`summarise` (empty without truth).
        num_filtered: ids filtered (those with at least ``min_samples`` samples).
    """

    estimator: str
    estimates: dict[int, Any] = field(default_factory=dict)  # id -> FilterResult
    metrics: dict[str, Any] = field(default_factory=dict)
    num_filtered: int = 0


def _r_estimator(name: str, r_settings: dict[str, Any] | None = None):
    """A fresh R estimator of estimator ``name`` (a variant's own R estimator; ``pf``: the fixed R)."""
    from estimation.r_estimators import make_r_estimator

    r_name = VARIANT_R_NAMES.get(name, name)
    if r_name in NETWORK_R_NAMES:
        import estimation.sdae_r  # noqa: F401  (registers the network R estimators)
    return make_r_estimator("fixed" if r_name == "pf" else r_name, **(r_settings or {}))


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


def _batches(ids: list[int], measurements: Tracks, max_rows: int) -> list[list[int]]:
    """Consecutive runs of ``ids`` holding about ``max_rows`` samples each (every run at least one id)."""
    runs: list[list[int]] = [[]]
    rows = 0
    for i in ids:
        if runs[-1] and rows + len(measurements[i][0]) > max_rows:
            runs.append([])
            rows = 0
        runs[-1].append(i)
        rows += len(measurements[i][0])
    return [r for r in runs if r]


def _progress_bar(total: int, enabled: bool):
    """A tqdm bar on stderr counting samples (a no-op object when disabled)."""
    from tqdm import tqdm

    return tqdm(total=total, unit="sample", unit_scale=True, disable=not enabled, file=sys.stderr, mininterval=0.5,
                desc="track", dynamic_ncols=True)  # fmt: skip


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
    estimates_path: Path | None = None,
    progress: bool = False,
    batch_rows: int = BATCH_ROWS,
    accel_psd_m2ps3: float | None = None,
) -> TrackOutput:
    """Filter every id of ``measurements`` with ``estimator``; add metrics for ids present in ``truth``.

    EKF estimators filter the ids in lockstep batches (:func:`estimation.trajectory_filter.filter_trajectories`,
    the same numbers as one id at a time); ``pf`` runs one id at a time
    (:func:`estimation.trajectory_filter.filter_trajectory`).

    Args:
        measurements: {id: (times (T,), positions (T, 2))}.
        estimator: a name of :func:`offline_estimator_names`.
        nominal_sigma_m: nominal sensor sigma [m].
        truth: true tracks for the metrics, or ``None``.
        true_sigma_m: true sigma [m] (the oracle's), or ``None``.
        model: ``"cv"`` or ``"unicycle"``.
        seed: seed of the particle filter (one child generator per id).
        min_samples: ids with fewer samples are skipped.
        r_settings: settings of the R estimator (e.g. ``{"checkpoint": "my_sdae.safetensors"}``).
        estimates_path: write ``estimates.csv`` here while filtering (then ``estimates`` stays empty: memory
            stays bounded by one batch), else keep every :class:`~estimation.trajectory_filter.FilterResult`.
        progress: show a progress bar (samples done) on stderr.
        batch_rows: about this many samples per lockstep batch.
        accel_psd_m2ps3: white-acceleration PSD q0 of the motion model [m^2/s^3] (``None``: the tracker's
            default, 0.5, set for the simulated obstacles; real pedestrians move straighter, see the README).
    """
    if estimator not in offline_estimator_names():
        raise ValueError(f"unknown estimator {estimator!r}; expected one of: {', '.join(offline_estimator_names())}")
    _r_estimator(estimator, r_settings)  # fail before any work on a bad name, setting or checkpoint
    settings = _filter_settings(estimator, accel_psd_m2ps3)  # and on a bad q
    out = TrackOutput(estimator)
    per_id: dict[int, dict[str, float]] = {}
    children = dict(zip(sorted(measurements), np.random.SeedSequence(seed).spawn(len(measurements)), strict=True))
    ids = [i for i in sorted(measurements) if len(measurements[i][0]) >= min_samples]
    out.num_filtered = len(ids)
    runner = _single_runner if estimator == "pf" else _batch_runner
    sink = open(estimates_path, "w", encoding="utf-8", newline="") if estimates_path is not None else None  # noqa: SIM115
    try:
        if sink is not None:
            sink.write(",".join(ESTIMATE_COLUMNS) + "\n")
        with _progress_bar(sum(len(measurements[i][0]) for i in ids), progress) as bar:
            for run in _batches(ids, measurements, batch_rows):
                results = runner(run, measurements, estimator, nominal_sigma_m, true_sigma_m, model, r_settings,
                                 settings, children, bar.update)  # fmt: skip
                for i, res in zip(run, results, strict=True):
                    _add_metrics(per_id, i, res, truth)
                    if sink is not None:
                        sink.write(estimate_lines(i, res))
                    else:
                        out.estimates[i] = res
                del results, res  # streaming: free this batch's arrays before the next one is allocated
    finally:
        if sink is not None:
            sink.close()
    if per_id:
        out.metrics = summarise(per_id)
    return out


def _batch_runner(run, measurements, estimator, nominal, true_sigma, model, r_settings, settings, children, advance):
    """FilterResults of the ids ``run``, filtered together in lockstep (EKF)."""
    from estimation.trajectory_filter import filter_trajectories

    batch = filter_trajectories(
        [measurements[i] for i in run], _r_estimator(estimator, r_settings), model=model, nominal_sigma_m=nominal,
        true_sigma_m=true_sigma, settings=settings,
        r_factory=lambda: _r_estimator(estimator, r_settings), on_step=advance,
    )  # fmt: skip
    return [batch.track(n) for n in range(len(run))]


def _single_runner(run, measurements, estimator, nominal, true_sigma, model, r_settings, settings, children, advance):
    """FilterResults of the ids ``run``, one id at a time (the particle filter)."""
    from estimation.pf import PfSettings
    from estimation.trajectory_filter import filter_trajectory

    results = []
    for i in run:
        t, z = measurements[i]
        results.append(filter_trajectory(
            t, z, model, _r_estimator(estimator, r_settings), settings, nominal_sigma_m=nominal,
            true_sigma_m=true_sigma, method="pf" if estimator == "pf" else "ekf",
            pf_settings=PfSettings(n_particles=500), rng=np.random.default_rng(children[i]),
        ))  # fmt: skip
        advance(len(t))
    return results


def _add_metrics(per_id: dict[int, dict[str, float]], i: int, res, truth: Tracks | None) -> None:
    """Metrics of id ``i`` against the truth, when it is known there."""
    from estimation.metrics import tracking_metrics

    known = _truth_at(truth, i, res.times_s) if truth else None
    if known is None:
        return
    pos, vel = known
    ok = np.all(np.isfinite(pos), axis=1)
    if ok.sum() >= 2:
        per_id[i] = tracking_metrics(res.times_s[ok], pos[ok], res.x[ok, :2], res.P[ok], vel[ok], res.x[ok, 2:],
                                     res.innovation[ok], res.S[ok])  # fmt: skip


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


def estimate_lines(track_id: int, res) -> str:
    """The ``estimates.csv`` lines of one id's FilterResult (rows whose state is not finite are left out).

    Numbers are written ``%.6g`` (as :func:`_fmt`); a non-finite number (R where no update) is an empty field.
    """
    keep = np.all(np.isfinite(res.x), axis=1)
    if not keep.any():
        return ""
    p, r = res.P[keep], res.R[keep]
    cols = np.column_stack([res.times_s[keep], res.x[keep], p[:, 0, 0], p[:, 0, 1], p[:, 1, 1], r[:, 0, 0], r[:, 1, 1]])
    template = "%.6g," + str(int(track_id)) + ",%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g,%.6g\n"
    text = "".join(template % tuple(row) for row in cols.tolist())
    if not np.all(np.isfinite(cols)):  # %g writes nan / inf / -inf where _fmt leaves the field empty
        text = text.replace("-inf", "").replace("inf", "").replace("nan", "")
    return text


def write_estimates(path: Path, output: TrackOutput) -> None:
    """``estimates.csv``: one row per measurement time per track (columns :data:`ESTIMATE_COLUMNS`)."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        f.write(",".join(ESTIMATE_COLUMNS) + "\n")
        for i, res in sorted(output.estimates.items()):
            f.write(estimate_lines(i, res))


def write_metrics(path: Path, output: TrackOutput, config: dict[str, Any]) -> None:
    """``metrics.json``: the configuration and the metrics."""
    doc = {"config": config, "estimator": output.estimator, "metrics": output.metrics}
    path.write_text(json.dumps(doc, indent=2, sort_keys=True, default=float) + "\n", encoding="utf-8")
