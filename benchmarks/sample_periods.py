"""The trackers at sample periods between and beyond the SDAE's networks: RMSE against ``fixed`` and R's bias.

Run: ``.venv/bin/python benchmarks/sample_periods.py [--periods 0.05,0.1,...] [--sigmas 0.05,0.1,0.3]
[--estimators fixed,sdae,sdae-bank,oracle] [--tracks 40] [--duration 30] [--seed 7000] [--eth-dir DIR]
[--r-settings JSON] [--quick]``; ``--r-settings`` goes to the network estimators' R (e.g. ``'{"min_noise_share": 0}'``).

Why: the SDAE reads the motion between two samples as part of the signal only at the period its network was
trained at, and each track takes the network nearest to its own period (README, "Sample periods"). Tracks sampled
between two networks, or beyond the last, get an R inflated by the motion the network was not trained to see, and
the default bank of filters over q weighs its q under that R. This script measures how much that costs at any
period, on motions no network was trained on:

- synthetic walkers: a heading and a speed of 0.8-1.4 m/s, plus a velocity that wanders as an Ornstein-Uhlenbeck
  process (correlation time 3 s, 0.3 m/s per axis), integrated every 0.01 s and sampled every period, with white
  noise of each sigma (the networks train on unicycle motions with other turn-rate statistics);
- with ``--eth-dir`` (default ``$SDAENAV_DATA``, when set), real pedestrians: the ETH/UCY files recorded at 0.4 s,
  as recorded and with every second row dropped (0.8 s), and ``biwi_eth.txt`` at its 0.667 s, with the same noise.

Per sigma, one line per period: each estimator's mean RMSE over the tracks as a ratio to ``fixed`` (the filter
given the true sigma), and, for the network estimators, the geometric mean of R_xx / sigma^2 over every update (1
when R is right; a median would hide an R that sits at the nominal half the time and far off the rest). A ``!``
marks a ratio more than 2 % above ``fixed``. Asserts nothing; the default seed is a selection seed (use another to
report).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from estimation import DEFAULT_ESTIMATOR
from estimation.offline import add_noise, offline_estimator_names, track_all
from estimation.registry import NETWORK_R_NAMES, VARIANT_R_NAMES
from sim.checkout import benchmark_module

PERIODS_S = (0.05, 0.1, 0.14, 0.2, 0.28, 0.4, 0.57, 0.8)
SIGMAS_M = (0.05, 0.1, 0.3)
FINE_STEP_S = 0.01  # integration step of the synthetic walkers [s]
WANDER_TIME_S = 3.0  # correlation time of the walkers' velocity wander [s]
WANDER_SD_MPS = 0.3  # stationary standard deviation of the wander, per axis [m/s]
ETH_MIN_SAMPLES = 20  # real tracks with fewer samples (after dropping rows) are left out
ETH_TRACKS = 120  # at most this many real tracks per row, drawn evenly over the files (seeded)
WORSE_THAN_FIXED = 1.02  # a ratio above this is marked


def walkers(n: int, period_s: float, duration_s: float, rng: np.random.Generator) -> dict:
    """{id: (times (T,), positions (T, 2))} of ``n`` synthetic walkers sampled every ``period_s``."""
    steps = int(round(duration_s / FINE_STEP_S))
    every = max(int(round(period_s / FINE_STEP_S)), 1)
    decay = np.exp(-FINE_STEP_S / WANDER_TIME_S)  # exact OU step over one fine step
    kick = WANDER_SD_MPS * np.sqrt(1.0 - decay**2)
    out = {}
    for i in range(n):
        heading = rng.uniform(0.0, 2.0 * np.pi)
        base = rng.uniform(0.8, 1.4) * np.array([np.cos(heading), np.sin(heading)])
        shocks = kick * rng.standard_normal((steps, 2))
        wander = np.zeros((steps, 2))
        for k in range(1, steps):  # a linear recursion numpy has no one call for (scipy.signal.lfilter would do)
            wander[k] = decay * wander[k - 1] + shocks[k]
        xy = np.cumsum((base + wander) * FINE_STEP_S, axis=0)
        idx = np.arange(0, steps, every)
        out[i] = (idx * FINE_STEP_S, xy[idx])
    return out


def eth_rows(eth_dir: Path, rng: np.random.Generator) -> list[tuple[str, float, dict]]:
    """(label, period, tracks) of the real-pedestrian rows: 0.4 s files as recorded and halved, biwi_eth at 0.667 s.

    ``eth_dir`` is the folder holding ``eth_ucy/`` or that folder itself; the files are found as the tracking
    benchmark finds them (its one-line message when there are none).
    """
    from estimation.training_data import read_eth_ucy

    harness = benchmark_module("tracking_harness")
    settings = harness.BenchmarkSettings(eth_dir=eth_dir / "eth_ucy" if (eth_dir / "eth_ucy").is_dir() else eth_dir)
    try:
        files, at_04 = harness.eth_ucy_files(settings), harness.eth_ucy_files(settings, 0.4)
    except FileNotFoundError as exc:
        raise SystemExit(f"sample_periods: {exc} (this script's option: --eth-dir)") from None
    other = [f for f in files if f not in at_04]
    rows = []
    for label, chosen, drop in (("ETH/UCY", at_04, 1), ("ETH/UCY halved", at_04, 2), ("biwi_eth", other, 1)):
        pool = []
        for path in chosen:
            try:
                tracks = read_eth_ucy(path)
            except ValueError as exc:  # names the file and the line
                raise SystemExit(f"sample_periods: {exc}") from None
            for t, xy in tracks.values():
                t, xy = t[::drop], xy[::drop]
                if len(t) >= ETH_MIN_SAMPLES:
                    pool.append((t - t[0], xy))
        if not pool:
            continue
        keep = sorted(rng.permutation(len(pool))[:ETH_TRACKS].tolist())
        period = float(np.median(np.diff(pool[0][0])))
        rows.append((label, period, {i: pool[j] for i, j in enumerate(keep)}))
    return rows


def score(truth: dict, sigma_m: float, estimators: list[str], rng: np.random.Generator, r_settings: dict | None = None):
    """Per estimator: (mean RMSE [m], geometric mean of R_xx / sigma^2, NaN for estimators without a network)."""
    measured = add_noise(truth, "white", sigma_m, rng)
    out = []
    for name in estimators:
        network = VARIANT_R_NAMES.get(name, name) in NETWORK_R_NAMES
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a period far from every network warns once; this table shows it
            res = track_all(measured, name, sigma_m, truth=truth, true_sigma_m=sigma_m,
                            r_settings=r_settings if network else None)  # fmt: skip
        bias = float("nan")
        if network:
            r = np.concatenate([e.R[:, 0, 0] for e in res.estimates.values()])
            bias = float(np.exp(np.mean(np.log(r[np.isfinite(r)] / sigma_m**2))))
        out.append((res.metrics["mean_rmse"], bias))
    return out


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(np.isfinite(v) and v > 0.0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
    return values


def _line(label: str, period: float, scores: list[tuple[float, float]], estimators: list[str]) -> str:
    base = scores[estimators.index("fixed")][0]
    cells = []
    for rmse, bias in scores:
        ratio = rmse / base
        mark = "!" if ratio > WORSE_THAN_FIXED else " "
        cells.append(f"{ratio:6.3f}{mark}" + (f" R {bias:5.2f}" if np.isfinite(bias) else " " * 8))
    return f"{label:>15s} {period:6.3f}  {base:7.4f}  " + "  ".join(cells)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--periods", type=_floats, default=list(PERIODS_S), help="sample periods of the walkers [s]")
    ap.add_argument("--sigmas", type=_floats, default=list(SIGMAS_M), help="white-noise sigmas [m]")
    ap.add_argument("--estimators", default=f"fixed,sdae,{DEFAULT_ESTIMATOR},oracle",
                    help="estimator names (sdaenav track's); 'fixed' is added if missing")  # fmt: skip
    ap.add_argument("--tracks", type=int, default=40, help="synthetic walkers per period")
    ap.add_argument("--duration", type=float, default=30.0, help="length of each walker [s]")
    ap.add_argument("--seed", type=int, default=7000, help="seed of the walkers and the noise")
    ap.add_argument("--eth-dir", type=Path, default=os.environ.get("SDAENAV_DATA"),
                    help="folder holding eth_ucy/, for the real-pedestrian rows (default: $SDAENAV_DATA)")  # fmt: skip
    settings_table = benchmark_module("planning_failures")._settings_table  # a JSON object, or a usage error
    ap.add_argument("--r-settings", type=settings_table, default=None,
                    help="JSON settings of the network estimators' R")  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="10 walkers of 15 s, one sigma (0.1 m), no real rows")
    args = ap.parse_args(argv)
    estimators = [e.strip() for e in args.estimators.split(",") if e.strip()]
    if "fixed" not in estimators:
        estimators.insert(0, "fixed")
    unknown = sorted(set(estimators) - set(offline_estimator_names()) | ({"pf"} & set(estimators)))
    if unknown:
        ap.error(f"unknown or unsupported estimators: {', '.join(unknown)} (pf is not supported here)")
    for name in estimators:  # bad settings fail here, in one line, before any work (track_all checks them first)
        if args.r_settings is not None and VARIANT_R_NAMES.get(name, name) in NETWORK_R_NAMES:
            try:
                track_all({}, name, 0.1, r_settings=args.r_settings)
            except (TypeError, ValueError) as exc:
                ap.error(f"--r-settings: {exc}")
    if args.tracks < 1 or not (args.duration > 0.0):
        ap.error("--tracks must be at least 1 and --duration positive")
    if args.quick:
        args.tracks, args.duration, args.sigmas, args.eth_dir = 10, 15.0, [0.1], None
    if any(p >= args.duration / 3.0 for p in args.periods):
        ap.error("every period must be under a third of --duration (a track needs a few samples)")
    real = eth_rows(Path(args.eth_dir), np.random.default_rng(args.seed)) if args.eth_dir else []
    header = f"{'tracks':>15s} {'period':>6s}  {'fixed m':>7s}  " + "  ".join(f"{e:>15s}" for e in estimators)
    for sigma in args.sigmas:
        print(
            f"\nwhite noise, sigma {sigma:g} m: RMSE / fixed's (! more than 2 % above), "
            "R = geometric mean of R_xx / sigma^2"
        )
        print(header, flush=True)
        for period in args.periods:
            rng = np.random.default_rng([args.seed, int(round(period * 1e6)), int(round(sigma * 1e6))])
            truth = walkers(args.tracks, period, args.duration, rng)
            scores = score(truth, sigma, estimators, rng, args.r_settings)
            print(_line("walkers", period, scores, estimators), flush=True)
        for label, period, truth in real:
            rng = np.random.default_rng([args.seed, int(round(period * 1e6)), int(round(sigma * 1e6)), 1])
            scores = score(truth, sigma, estimators, rng, args.r_settings)
            print(_line(label, period, scores, estimators), flush=True)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)
