"""Where the innovation likelihood and the RMSE put a filter's q and R: a grid over both, on one benchmark cell.

Run: ``.venv/bin/python benchmarks/q_r_grid.py [--cell matched:unicycle:blue:0.2] [--seeds 100:12]
[--estimator sdae] [--q-factors 1/256,1/64,1/16,1/4,1,4] [--r-scales 1/4,1/2,1,2]``

A bank of filters over q (``adaptive_q = "bank"``) weighs its members by the Gaussian likelihood of their
innovations, so it can only find the q of least error where that likelihood peaks at the same q as the error
does. This script shows whether it does on a cell: for every q = f q0 (both unicycle PSDs scaled alike, as the
bank and the hindsight limit scale them) and every R = c x the estimator's own R, one fixed filter
(``adaptive_q = "off"``, :func:`estimation.trajectory_filter.filter_trajectory`) runs each seed; the table gives
the mean position RMSE [m] and the mean innovation log-likelihood sum(-(ln det S + y^T S^-1 y) / 2) per run, then
the likelihood's best point and the RMSE's. On white noise the two agree; on blue (anticorrelated) noise the
likelihood's q is 2-4x below the RMSE's (README, "A robust update in the default, and why the bank fails blue
noise on the unicycle"). Selection seeds only (20 and up): the benchmark reports seeds 0-19. Asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from fractions import Fraction

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

from estimation.metrics import tracking_metrics  # noqa: E402
from estimation.r_base import MeasurementNoiseEstimator, RContext  # noqa: E402
from estimation.trajectory_filter import filter_trajectory  # noqa: E402
from sim.checkout import benchmark_module  # noqa: E402

th = benchmark_module("tracking_harness")


class ScaledR(MeasurementNoiseEstimator):
    """Another estimator's R times a constant ``scale`` (its learning untouched)."""

    def __init__(self, inner: MeasurementNoiseEstimator, scale: float):
        self.inner, self.scale, self.name = inner, float(scale), f"{inner.name}x{scale:g}"

    def reset(self) -> None:
        self.inner.reset()

    def estimate(self, ctx: RContext) -> np.ndarray:
        return self.scale * np.asarray(self.inner.estimate(ctx), dtype=float)

    def feedback(self, ctx: RContext, residual: np.ndarray, p_post: np.ndarray) -> None:
        self.inner.feedback(ctx, residual, p_post)


def parse_cell(text: str) -> th.Cell:
    """EXPERIMENT:MOTION:NOISE:SIGMA[:NOMINAL] as a harness cell (seeds set later)."""
    parts = text.split(":")
    if len(parts) not in (4, 5):
        raise ValueError(f"--cell {text!r} is not EXPERIMENT:MOTION:NOISE:SIGMA[:NOMINAL]")
    sigma = float(parts[3])
    nominal = float(parts[4]) if len(parts) == 5 else sigma
    if not (sigma > 0.0 and nominal > 0.0) or parts[0] in th.ETH_EXPERIMENTS:
        raise ValueError(f"--cell {text!r}: sigmas must be > 0 and the cell simulated (not ETH/UCY)")
    motions = sorted({*th.MOTION_SOURCES, *th.MANEUVER_TRUTHS, "cv-white-accel"})  # the simulated truths
    for what, value, known in (("experiment", parts[0], sorted(set(th.EXPERIMENT_CODES) - set(th.ETH_EXPERIMENTS))),
                               ("motion", parts[1], motions), ("noise", parts[2], sorted(th.NOISE_CODES))):  # fmt: skip
        if value not in known:
            raise ValueError(f"--cell {text!r}: unknown {what} {value!r}; one of {', '.join(known)}")
    return th.Cell(parts[0], parts[1], parts[2], sigma, nominal, ())


def run_point(series, cell, settings, r_name: str, f: float, c: float) -> tuple[float, float]:
    """Mean RMSE [m] and mean innovation log-likelihood of the fixed filter at q = f q0, R = c R_est."""
    base = th.tracker_settings_for(cell, settings)
    trk = replace(base, adaptive_q="off", accel_psd_m2ps3=f * base.accel_psd_m2ps3,
                  yaw_accel_psd_rad2ps3=f * base.yaw_accel_psd_rad2ps3)  # fmt: skip
    rmse, loglik = [], []
    for times, truth, z, sigma in series:
        est = ScaledR(th.r_estimator_factory(r_name)(), c)
        res = filter_trajectory(times, z, th.filter_model(cell), est, trk, nominal_sigma_m=cell.nominal_m,
                                true_sigma_m=sigma)  # fmt: skip
        rmse.append(tracking_metrics(times, truth, res.x[:, :2])["rmse"])  # the benchmark's RMSE
        used = res.updated & np.isfinite(res.innovation).all(axis=1)
        y, s = res.innovation[used], res.S[used]
        d2 = np.einsum("ti,tij,tj->t", y, np.linalg.inv(s), y)
        loglik.append(float(np.sum(-0.5 * (np.log(np.linalg.det(s)) + d2))))
    return float(np.mean(rmse)), float(np.mean(loglik))


def _fractions(text: str) -> list[float]:
    return [float(Fraction(x)) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", default="matched:unicycle:blue:0.2", help="EXPERIMENT:MOTION:NOISE:SIGMA[:NOMINAL]")
    ap.add_argument("--seeds", default="100:12", help="simulated seeds START:COUNT (the report uses 0-19)")
    ap.add_argument("--estimator", default="sdae", help="R estimator whose R is scaled (e.g. fixed, sdae)")
    ap.add_argument("--q-factors", default="1/256,1/64,1/16,1/4,1,4", help="q as multiples of q0 (comma-separated)")
    ap.add_argument("--r-scales", default="1/4,1/2,1,2", help="R as multiples of the estimator's (comma-separated)")
    args = ap.parse_args(argv)
    try:
        cell = parse_cell(args.cell)
        start, _, count = args.seeds.partition(":")
        seeds = tuple(range(int(start), int(start) + int(count)))
        fs, cs = _fractions(args.q_factors), _fractions(args.r_scales)
        if not fs or not cs or min(fs + cs) <= 0.0 or not seeds:
            raise ValueError("--q-factors and --r-scales need positive numbers, --seeds a count")
        th.r_estimator_factory(args.estimator)
    except KeyError:
        print(f"q_r_grid: unknown R estimator {args.estimator!r}", file=sys.stderr)
        return 2
    except (ValueError, ZeroDivisionError) as exc:
        print(f"q_r_grid: {exc}", file=sys.stderr)
        return 2
    if min(seeds) < 20:
        print("q_r_grid: seeds below 20 are the benchmark's report seeds; use 20 and up", file=sys.stderr)
        return 2
    settings = th.BenchmarkSettings(workers=1)
    cell = replace(cell, seeds=seeds)
    times = np.arange(settings.n_steps) * settings.dt_s
    sigma = th.true_sigma_series(settings, cell, settings.n_steps)
    series = []
    for seed in seeds:
        truth = th.simulated_truth(settings, cell, seed)
        series.append((times, truth, truth + sigma[:, None] * th.unit_noise(settings, cell, seed, len(times)), sigma))
    table = {(f, c): run_point(series, cell, settings, args.estimator, f, c) for f in fs for c in cs}
    print(f"{args.cell}, R = c x {args.estimator}'s, {len(seeds)} seeds: mean RMSE [m] / mean log-likelihood")
    print("q / q0 \\ c " + "".join(f"{c:>20g}" for c in cs))
    for f in fs:
        print(f"{f:10.5g} " + "".join(f"{table[f, c][0]:11.4f} /{table[f, c][1]:7.1f}" for c in cs))
    best_ll = max(table, key=lambda k: table[k][1])
    best_rmse = min(table, key=lambda k: table[k][0])
    print(f"likelihood's best: q / q0 = {best_ll[0]:g}, c = {best_ll[1]:g}, RMSE {table[best_ll][0]:.4f} m")
    print(f"RMSE's best:       q / q0 = {best_rmse[0]:g}, c = {best_rmse[1]:g}, RMSE {table[best_rmse][0]:.4f} m")
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:
        print("interrupted: no table", file=sys.stderr)
        raise SystemExit(130) from None
