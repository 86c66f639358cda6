"""Sweep throughput: the same episode sweep with 1 and with N local workers, and Ray's scheduling overhead per task.

Run: ``.venv/bin/python benchmarks/bench_sweep.py [--episodes 100] [--workers 2] [--ray]``. Prints its figures and
the issue-8 bars against them; asserts nothing. The sweep is ``--episodes`` seeds of ``--scenario`` (default paper
scenario 1, its own planner and estimator, recording off, as every sweep runs). ``--workers 1`` runs the units in
this process, as ``sdaenav sweep --workers 1`` does; N workers are a process pool. Per unit, a worker's overhead is
the unit's wall time minus the episode's own (``worker_overhead_s``: building the scenario, the estimator and the
planner, the metrics and the row). ``--ray`` also times empty tasks and a sweep of the same spec on a local Ray
instance (the optional extra ``pip install -e .[ray]``).

Timings depend on the machine and on what else runs on it: run it on a quiet machine and read the ratios.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

from sim.sweep import make_spec, run_sweep  # noqa: E402

SPEEDUP_BAR = 1.8  # 2 local workers against 1, on a 100-episode sweep of paper scenario 1
OVERHEAD_BAR_S = 0.2  # per-episode worker overhead (not counting the episode's own stepping)


def episode_spec(scenario: str, episodes: int):
    """The benchmark's spec: ``episodes`` seeds of ``scenario``, nothing else changed."""
    points = [{"scenario": scenario, "seed": seed} for seed in range(episodes)]
    return make_spec("bench_sweep", "episode", points, where="benchmarks/bench_sweep.py", time_budget_s=600.0)


def timed_sweep(spec, workers: int, backend: str = "local") -> dict[str, float]:
    """Run ``spec`` into a fresh folder; wall time, failures and the per-unit overhead figures."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run = run_sweep(spec, Path(tmp) / "sweep", backend=backend, workers=workers, progress=True)
        wall = time.perf_counter() - t0
    ok = [r for r in run.rows if r.get("status") == "ok"]
    overhead = sorted(float(r["worker_overhead_s"]) for r in ok if r.get("worker_overhead_s") is not None)
    episode = [float(r["wall_time_s"]) for r in ok if r.get("wall_time_s") is not None]
    return {
        "wall_s": wall,
        "failed": float(run.failed),
        "overhead_median_s": statistics.median(overhead) if overhead else float("nan"),
        "overhead_p95_s": overhead[int(0.95 * (len(overhead) - 1))] if overhead else float("nan"),
        "episode_median_s": statistics.median(episode) if episode else float("nan"),
        "episode_sum_s": sum(episode),
    }


def ray_task_overhead(n_tasks: int, cpus: int) -> float:
    """Mean wall time per empty task [ms] on a local Ray instance, after a warm-up (scheduling and return)."""
    import ray

    @ray.remote
    def nothing() -> None:
        return None

    ray.get([nothing.remote() for _ in range(4 * cpus)])  # start the workers
    t0 = time.perf_counter()
    ray.get([nothing.remote() for _ in range(n_tasks)])
    return 1e3 * (time.perf_counter() - t0) / n_tasks


def _line(label: str, fig: dict[str, float]) -> str:
    return (f"{label:24s} wall {fig['wall_s']:7.1f} s  episodes {fig['episode_sum_s']:7.1f} s "
            f"(median {fig['episode_median_s']:.2f} s)  worker overhead median {fig['overhead_median_s']:.3f} s, "
            f"p95 {fig['overhead_p95_s']:.3f} s  failed {fig['failed']:.0f}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Run the sweeps, print the figures and the bars."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100, help="seeds in the sweep (default 100)")
    ap.add_argument("--scenario", default="paper_scenario1", help="shipped scenario name or TOML file")
    ap.add_argument("--workers", type=int, default=2, help="the pool to compare with 1 worker (default 2)")
    ap.add_argument("--ray", action="store_true", help="also time empty Ray tasks and the sweep on Ray")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.workers < 2:
        ap.error("--episodes must be >= 1 and --workers >= 2")
    spec = episode_spec(args.scenario, args.episodes)
    print(f"sweep: {args.episodes} episodes of {args.scenario} (recording off); {os.cpu_count()} CPUs here")
    one = timed_sweep(spec, 1)
    print(_line("1 worker (in process)", one))
    many = timed_sweep(spec, args.workers)
    print(_line(f"{args.workers} workers (pool)", many))
    speedup = one["wall_s"] / many["wall_s"]
    print(f"speed-up {speedup:.2f}x with {args.workers} workers; efficiency {speedup / args.workers:.0%}")
    if args.workers == 2:
        print(f"bar: {SPEEDUP_BAR}x with 2 workers: {'PASS' if speedup >= SPEEDUP_BAR else 'FAIL'} ({speedup:.2f}x)")
    worst = max(one["overhead_median_s"], many["overhead_median_s"])
    print(f"bar: worker overhead per episode < {OVERHEAD_BAR_S} s: {'PASS' if worst < OVERHEAD_BAR_S else 'FAIL'}"
          f" (median {worst:.3f} s)")  # fmt: skip
    if args.ray:
        ray_fig = timed_sweep(spec, args.workers, backend="ray")
        print(_line(f"ray, {args.workers} CPUs", ray_fig))
        print(f"ray: {ray_task_overhead(2000, args.workers):.2f} ms per empty task (scheduling and return)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
