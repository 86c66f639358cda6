"""Planning benchmark: the paper's Table 4 on its scenarios and a seeded random benchmark (planner x predictor).

Run: ``.venv/bin/python benchmarks/bench_planning.py [--quick] [--episodes N] [--workers N] [--planners a,b]
[--predictors a,b] [--out DIR]`` (or ``sdaenav bench planning``). Writes ``tables.md``, ``results.csv`` and the
figures into ``--out`` (default ``bench_out/planning``), then prints the tables and the PASS/FAIL/N/A line of every
bar. Asserts nothing: the bars are measured and reported. Episode seeds 0..N-1; planner tuning uses 1000-1999.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from sim.checkout import benchmark_module

harness = benchmark_module("planning_harness")  # run as a script, this folder is not importable as a package

REPO = Path(__file__).resolve().parents[1]


def _names(text: str | None) -> tuple[str, ...] | None:
    return None if text is None else tuple(n.strip() for n in text.split(",") if n.strip())


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print its tables and bars."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a handful of episodes, capped at 8 s")
    parser.add_argument("--episodes", type=int, default=None, help="random scenarios (default 100)")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default min(2, CPUs))")
    parser.add_argument("--planners", default=None, help="comma-separated planners (default: every registered)")
    parser.add_argument("--predictors", default=None, help="comma-separated predictors of the mpc sweep")
    parser.add_argument("--out", type=Path, default=REPO / "bench_out" / "planning", help="output folder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)

    changes = {
        key: value
        for key, value in (("episodes", args.episodes), ("workers", args.workers), ("planners", _names(args.planners)),
                           ("predictors", _names(args.predictors)))
        if value is not None
    }  # fmt: skip
    settings = harness.PlanningBenchSettings.for_run(args.quick, **changes)
    report = harness.run_planning_benchmark(args.out, settings, progress=not args.no_progress)
    print(report.tables_md)
    print("## Bars")
    for bar in report.bars:
        print(bar.line())
    if report.missing:
        print("skipped:", "; ".join(f"{k} ({v})" for k, v in report.missing.items()))
    print(f"\n{len(report.results)} episodes ({len(report.failed)} failed) in {report.elapsed_s:.0f} s")
    print(f"wrote {', '.join(str(p) for p in report.paths.values())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
