"""Large-input speed of ``sdaenav track``: wall time and peak memory on a seeded 10^6-row trajectory log.

Run: ``.venv/bin/python benchmarks/bench_track_large.py [--tracks 1000] [--samples 1000]
[--estimators sdae,fixed] [--model cv|unicycle] [--mode trajectory|measurements] [--keep DIR]``.

The log is a trajectory CSV (``t,id,x,y``) of ``--tracks`` targets, each ``--samples`` rows at 0.1 s, every
target a constant-velocity walk with small random accelerations (seed 0), written to a temporary folder. Each
estimator runs the real CLI in a subprocess (``sdaenav track --trajectory LOG --noise white:0.1``, so noise is
added and the metrics are computed against the log; ``--mode measurements`` gives the log as already noisy
measurements, no metrics). Peak memory is the child's maximum resident set size from ``/usr/bin/time -v`` when
it exists, else ``resource.getrusage(RUSAGE_CHILDREN)``. Prints seconds and MB per estimator and a PASS/FAIL line
against the bar of issue 9 part 8 (under 60 s and 300 MB); asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DT_S = 0.1  # sample period of the generated log [s]
ACCEL_SIGMA_MPS2 = 0.3  # std of the random acceleration per sample [m/s^2]
BAR_S = 60.0  # issue 9 part 8: wall time [s]
BAR_MB = 300.0  # issue 9 part 8: peak resident memory [MB]
PROGRESS_FLAG = ["--no-progress"]  # the bar would go to the captured stderr
REPO = Path(__file__).resolve().parents[1]


def write_log(path: Path, n_tracks: int, n_samples: int, seed: int = 0) -> int:
    """Write the seeded trajectory CSV (t,id,x,y) of ``n_tracks`` x ``n_samples`` rows; return the row count."""
    rng = np.random.default_rng(seed)
    t = DT_S * np.arange(n_samples)
    with open(path, "w", encoding="utf-8") as f:
        f.write("t,id,x,y\n")
        for track_id in range(n_tracks):
            p0 = rng.uniform(-20.0, 20.0, 2)
            v0 = rng.uniform(-1.5, 1.5, 2)
            accel = ACCEL_SIGMA_MPS2 * rng.standard_normal((n_samples, 2))
            v = v0 + DT_S * np.cumsum(accel, axis=0)
            xy = p0 + DT_S * np.cumsum(v, axis=0)
            block = np.column_stack([t, np.full(n_samples, track_id), xy])
            f.write("\n".join(f"{a:.3f},{int(b)},{c:.6f},{d:.6f}" for a, b, c, d in block.tolist()))
            f.write("\n")
    return n_tracks * n_samples


def run_track(log: Path, estimator: str, mode: str, out: Path, model: str = "cv") -> tuple[float, float, int, str]:
    """Run ``sdaenav track`` once; (wall seconds, peak RSS MB, exit status, last stdout line)."""
    source = ["--measurements", str(log)]
    if mode == "trajectory":
        source = ["--trajectory", str(log), "--noise", "white:0.1"]
    cmd = [sys.executable, "-m", "sim.cli", "track", *source, "--estimator", estimator, "--model", model]
    cmd += ["--out", str(out)]
    cmd += PROGRESS_FLAG
    timer = shutil.which("time") or ("/usr/bin/time" if Path("/usr/bin/time").exists() else None)
    env = {**os.environ, "MUJOCO_GL": "disable"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    proc = subprocess.run(
        [timer, "-v", *cmd] if timer else cmd, cwd=REPO, env=env, capture_output=True, text=True, check=False
    )
    seconds = time.perf_counter() - start
    match = re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr)
    if match:
        peak_kb = int(match.group(1))
    else:  # ru_maxrss of children is the largest child so far [kB on Linux]
        peak_kb = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, before)
    lines = proc.stdout.strip().splitlines() or proc.stderr.strip().splitlines()[-1:] or [""]
    return seconds, peak_kb / 1024.0, proc.returncode, lines[0]


def main() -> None:
    """Generate the log, run each estimator, print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracks", type=int, default=1000, help="targets in the log")
    parser.add_argument("--samples", type=int, default=1000, help="rows per target")
    parser.add_argument("--estimators", default="sdae,fixed", help="comma-separated estimator names")
    parser.add_argument("--mode", choices=("trajectory", "measurements"), default="trajectory")
    parser.add_argument("--model", choices=("cv", "unicycle"), default="cv", help="the filter's motion model")
    parser.add_argument("--keep", type=Path, default=None, help="keep the log and outputs in this folder")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_track_large_"))
    work = args.keep or tmp
    work.mkdir(parents=True, exist_ok=True)
    try:
        log = work / "log.csv"
        t0 = time.perf_counter()
        rows = write_log(log, args.tracks, args.samples)
        print(f"log: {rows} rows ({args.tracks} tracks x {args.samples} samples), written in "
              f"{time.perf_counter() - t0:.1f} s; mode {args.mode}, model {args.model}")  # fmt: skip
        for name in args.estimators.split(","):
            seconds, mb, code, line = run_track(log, name, args.mode, work / f"out_{name}", args.model)
            ok = code == 0 and seconds < BAR_S and mb < BAR_MB
            print(f"{'PASS' if ok else 'FAIL'}: {name}: {seconds:.1f} s, {mb:.0f} MB peak RSS (bar {BAR_S:.0f} s, "
                  f"{BAR_MB:.0f} MB), exit {code}: {line}")  # fmt: skip
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
