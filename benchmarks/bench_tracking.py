"""Tracking benchmark (the paper's Tables 2-3 with honest peers), tracker tick cost and SDAE training time.

Run: ``.venv/bin/python benchmarks/bench_tracking.py [--quick] [--out DIR] [--no-train]`` (or ``sdaenav bench
tracking``); the ETH/UCY files are read from ``DIR/eth_ucy`` of ``--data-dir DIR`` or ``$SDAENAV_DATA/eth_ucy``
(``make`` sets it to ``../shared/data`` beside the repository). Writes ``tables.md``, ``results.csv`` and the figures
into ``--out`` (default ``out/bench_tracking``) and prints the tables and the PASS/FAIL line of every bar (the
paper's, then issue 7's against the hindsight limit), the CPU time per experiment and per row (from the sweep's
``results.csv``: the ``hindsight`` row's search is the one to watch). Asserts nothing: the bars are measured and
reported.

Timing: one :class:`estimation.tracker.EkfTracker` tick with 8 confirmed tracks, for ``fixed``, ``sdae`` and the
default estimator (``sdae-bank``; median over 500 ticks after 50 warm-up ticks; the bar, < 1 ms per tick, is on the
default; ``benchmarks/bench_tracker.py`` has issue 7's finer bars), and the
wall time of training the paper's SDAE configuration once (``train_sdae(TrainingConfig())``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from estimation import DEFAULT_ESTIMATOR
from estimation.interfaces import EstimatorInput
from estimation.registry import make_estimator
from estimation.tracker import EkfTracker
from sim.checkout import benchmark_module

harness = benchmark_module("tracking_harness")  # run as a script, this folder is not importable as a package
DATA_DIR_ENV = harness.DATA_DIR_ENV

REPO = Path(__file__).resolve().parents[1]
TICK_BAR_US = 1000.0  # one tick of the default tracker with 8 tracks must take less than this [us]
N_TRACKS = 8
DT_S = 0.1  # control tick [s]


def tracker_for(name: str) -> EkfTracker:
    """The registered tracker ``name`` (``make_estimator``); ``KeyError`` when it is not an EKF tracker."""
    tracker = make_estimator(name)
    if not isinstance(tracker, EkfTracker):
        raise KeyError(f"{name!r} is not an EKF tracker")
    return tracker


def tick_cost_us(name: str, n_ticks: int = 500, warmup: int = 50, sigma_m: float = 0.05) -> tuple[float, int]:
    """Median wall time [us] of one tick with ``N_TRACKS`` obstacles, and the confirmed tracks at the end."""
    tracker = tracker_for(name)
    rng = np.random.default_rng(7)
    start = np.column_stack([np.arange(N_TRACKS) * 4.0, np.zeros(N_TRACKS)])  # 4 m apart: no ambiguity
    vel = rng.uniform(-0.8, 0.8, size=(N_TRACKS, 2))
    times = []
    tracks = []
    for k in range(warmup + n_ticks):
        t = k * DT_S
        det = start + vel * t + sigma_m * rng.standard_normal((N_TRACKS, 2))
        tick = EstimatorInput(t, det, np.zeros(2), sigma_m)
        t0 = time.perf_counter()
        tracks = tracker.step(tick)
        if k >= warmup:
            times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times), len(tracks)


def training_seconds() -> str:
    """Wall time of one ``train_sdae(TrainingConfig())`` (the paper's Table 1 configuration)."""
    try:
        from estimation.sdae import TrainingConfig, train_sdae
    except ImportError as exc:
        return f"training skipped: {exc}"
    t0 = time.perf_counter()
    _, history = train_sdae(TrainingConfig(), progress=False)
    wall = time.perf_counter() - t0
    return f"train_sdae(TrainingConfig()): {wall:.1f} s wall ({history.get('train_seconds', wall):.1f} s inside)"


def cpu_by_row(results_csv: Path) -> dict[str, float]:
    """CPU seconds of the benchmark's sweep units summed per row (estimator), from the sweep's ``results.csv``."""
    import csv

    if not results_csv.is_file():
        return {}
    total: dict[str, float] = {}
    with results_csv.open(newline="") as f:
        for unit in csv.DictReader(f):
            if unit.get("unit_cpu_s"):
                total[unit["estimator"]] = total.get(unit["estimator"], 0.0) + float(unit["unit_cpu_s"])
    return total


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print its tables and bars, then the timing section."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 seeds, shorter runs, one noise level")
    parser.add_argument("--out", type=Path, default=REPO / "out" / "bench_tracking", help="output folder")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 20; 5 with --quick)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default min(2, CPUs))")
    parser.add_argument("--no-train", action="store_true", help="skip timing the SDAE training")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--data-dir", type=Path, default=None,
                        help=f"folder holding eth_ucy/ (default: ${DATA_DIR_ENV})")  # fmt: skip
    args = parser.parse_args(argv)

    if args.data_dir is not None:
        try:
            harness.use_data_dir(args.data_dir)  # the harness and its sweep workers read it
        except NotADirectoryError as exc:
            parser.error(str(exc))
    try:
        report = harness.run_tracking_benchmark(
            args.out, quick=args.quick, seeds=args.seeds, progress=not args.no_progress, workers=args.workers
        )
    except FileNotFoundError as exc:  # no ETH/UCY files: the harness's one line says where to get them
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    print(report.tables_md)
    cpu = report.cell_cpu_seconds
    print(f"benchmark: {report.elapsed_s:.0f} s wall, {sum(cpu.values()):.0f} s CPU in cells;",
          "CPU by experiment [s]:", ", ".join(f"{k} {v:.0f}" for k, v in cpu.items()))  # fmt: skip
    by_row = cpu_by_row(args.out / "sweep" / "results.csv")
    if by_row:
        print("CPU by row [s]:", ", ".join(f"{k} {v:.0f}" for k, v in sorted(by_row.items(), key=lambda kv: -kv[1])))
    if report.missing_rows:
        print("MISSING ROWS (R estimator not available):", report.missing_rows)
    print("\n## Bars")
    for bar in report.bars + report.limit_bars:
        print(bar.line())

    print(f"\n## Timing (one tracker tick, {N_TRACKS} tracks, median of 500 after 50 warm-up)")
    for name in dict.fromkeys(("fixed", "sdae", DEFAULT_ESTIMATOR)):
        try:
            us, n_confirmed = tick_cost_us(name)
        except KeyError:
            print(f"{name}: not available")
            continue
        verdict = "PASS" if us < TICK_BAR_US else "FAIL"
        bar = f"  [{verdict} < {TICK_BAR_US:.0f} us]" if name == DEFAULT_ESTIMATOR else ""
        print(f"{name}: {us:.0f} us per tick ({us / N_TRACKS:.0f} us per track, {n_confirmed} confirmed){bar}")
    if not args.no_train:
        print(training_seconds())
    print(f"\nwrote {', '.join(str(p) for p in report.paths.values())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
