"""Tracker speed: one ``EkfTracker.step`` and one ``predict_paths`` call with 8 and with 32 confirmed tracks.

Run: ``.venv/bin/python benchmarks/bench_tracker.py [--ticks 500] [--repeats 1] [--tracks 8,32] [--models cv,unicycle]
[--save out.npz]`` (``--models cv,unicycle,imm`` adds the interacting multiple model of ``estimation.imm``;
``imm-cv`` is the IMM predicting a CV tracker's paths from its state, ``imm_prediction_means`` and
``imm_prediction_covariance`` both ``"cv"``; ``cv-aq`` the CV tracker with adaptive process noise,
``adaptive_q="whiteness"``, and ``cv-aq-huber`` that with ``robust_update="huber"``: the settings of ``sdae-aq``;
``cv-bank`` the bank of filters over q, ``adaptive_q="bank"`` with ``adaptive_q_predictions="nominal-member"`` and
``robust_update="huber"``,
the settings of ``sdae-bank``, the default; ``cv-bank-white`` that bank with white-noise members only).

Scenario: N obstacles in parallel lanes 3 m apart, each at its own constant velocity, detected every tick
(0.1 s) with white noise of 0.05 m and in a shuffled order; the tracker (``fixed`` and ``sdae`` R, motion models
``cv`` and ``unicycle`` by default, ``--models`` picks them) warms up 20 ticks so all N tracks are confirmed, then
``step`` and ``predict_paths(tracks, 10, 0.1, t)`` are timed per call over ``--ticks`` ticks (median and p90 in
microseconds), with the machine's momentary speed before and after (``benchmarks.machine``). Prints its figures
and PASS/FAIL lines for the bars of issue 7 part 6, "one tracker tick with 8 tracks under 0.4 ms and with 32
tracks under 1.2 ms" (median ``step`` of ``sdae``, each motion model; ``step + predict`` is printed beside it);
asserts nothing.

``--save`` writes every tracker output of the run (track ids, positions, velocities, covariances, R, predicted
paths per tick) to an ``.npz``, so two versions of the tracker can be compared number for number (the 8-track
keys are those of the earlier single-count version of this script).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

import estimation.sdae_r  # noqa: E402, F401 - registers the "sdae" R estimator
from estimation.interfaces import EstimatorInput, ObstacleTruth  # noqa: E402
from estimation.models import TRACKER_MODELS  # noqa: E402
from estimation.registry import VARIANT_SETTINGS  # noqa: E402
from estimation.tracker import make_tracker  # noqa: E402
from sim.checkout import benchmark_module  # noqa: E402

gauge_line = benchmark_module("machine").gauge_line  # run as a script, this folder is not importable as a package

DT_S = 0.1
NOISE_SIGMA_M = 0.05
WARMUP_TICKS = 20
HORIZON_STEPS = 10
BAR_US = {8: 400.0, 32: 1200.0}  # issue 7 part 6: median tick per track count [us]
R_NAMES = ("fixed", "sdae")
MODELS = ("cv", "unicycle")  # the default of --models
#: --models names beyond the motion models: the tracker settings they stand for
MODEL_SETTINGS = {
    "imm-cv": {"motion_model": "imm", "imm_prediction_means": "cv", "imm_prediction_covariance": "cv"},
    "cv-aq": {"motion_model": "cv", "adaptive_q": "whiteness"},
    "cv-aq-huber": {"motion_model": "cv", "adaptive_q": "whiteness", "robust_update": "huber"},
    "cv-bank": {"motion_model": "cv", **VARIANT_SETTINGS["sdae-bank"]},  # the default's settings
    # the default's bank with white-noise members only (the default before 2026-12-24's colour members)
    "cv-bank-white": {"motion_model": "cv", **VARIANT_SETTINGS["sdae-bank"], "q_bank_noise_correlations": (0.0,)},
}


def scenario(n_ticks: int, seed: int = 0, n_obstacles: int = 8):
    """Per tick: (time, shuffled noisy detections (N, 2), truth) for N constant-velocity obstacles."""
    rng = np.random.default_rng(seed)
    p0 = np.column_stack([rng.uniform(-5.0, 5.0, n_obstacles), 3.0 * np.arange(n_obstacles)])
    speed = rng.uniform(0.5, 1.5, n_obstacles) * rng.choice([-1.0, 1.0], n_obstacles)
    vel = np.column_stack([speed, rng.uniform(-0.02, 0.02, n_obstacles)])
    ids = np.arange(n_obstacles)
    radii = np.full(n_obstacles, 0.3)
    ticks = []
    for k in range(n_ticks):
        t = (k + 1) * DT_S
        pos = p0 + t * vel
        det = pos + NOISE_SIGMA_M * rng.standard_normal(pos.shape)
        det = det[rng.permutation(n_obstacles)]
        ticks.append((t, det, ObstacleTruth(ids, pos.copy(), vel.copy(), radii)))
    return ticks


def run(
    r_name: str, model: str, ticks, record: dict | None = None, prefix: str = ""
) -> tuple[np.ndarray, np.ndarray, int]:
    """Per-call times [us] of ``step`` and ``predict_paths`` after the warm-up; also the confirmed-track count."""
    tracker = make_tracker(r_name, **MODEL_SETTINGS.get(model, {"motion_model": model}))
    tracker.reset()
    robot = np.zeros(2)
    t_step, t_pred = [], []
    n_confirmed = 0
    for k, (t, det, truth) in enumerate(ticks):
        tick = EstimatorInput(t, det, robot, NOISE_SIGMA_M, truth, NOISE_SIGMA_M)
        a = time.perf_counter_ns()
        tracks = tracker.step(tick)
        b = time.perf_counter_ns()
        paths = tracker.predict_paths(tracks, HORIZON_STEPS, DT_S, t)
        c = time.perf_counter_ns()
        if k >= WARMUP_TICKS:
            t_step.append((b - a) / 1e3)
            t_pred.append((c - b) / 1e3)
            n_confirmed = len(tracks)
        if record is not None:
            _record(record, f"{prefix}{r_name}/{model}/{k}", tracks, paths)
    return np.array(t_step), np.array(t_pred), n_confirmed


def _record(record: dict, key: str, tracks, paths) -> None:
    """Store one tick's outputs under ``key``."""
    record[key + "/ids"] = np.array([tr.track_id for tr in tracks])
    record[key + "/truth_ids"] = np.array([-1 if tr.truth_id is None else tr.truth_id for tr in tracks])
    record[key + "/pos"] = np.array([tr.position_m for tr in tracks]).reshape(-1, 2)
    record[key + "/vel"] = np.array([tr.velocity_mps for tr in tracks]).reshape(-1, 2)
    record[key + "/cov"] = np.array([tr.covariance for tr in tracks]).reshape(-1, 4, 4)
    record[key + "/R"] = np.array([tr.measurement_cov for tr in tracks]).reshape(-1, 2, 2)
    record[key + "/path_ids"] = np.array([p.track_id for p in paths])
    record[key + "/path_t"] = np.array([p.times_s for p in paths]).reshape(-1, HORIZON_STEPS)
    record[key + "/path_mean"] = np.array([p.means_m for p in paths]).reshape(-1, HORIZON_STEPS, 2)
    record[key + "/path_cov"] = np.array([p.covariances for p in paths]).reshape(-1, HORIZON_STEPS, 2, 2)


def main() -> None:
    """Time every configuration at every track count; print the figures and the bar verdicts."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=500, help="timed ticks per run (after the warm-up)")
    parser.add_argument("--repeats", type=int, default=1, help="runs per configuration (times are pooled)")
    parser.add_argument("--tracks", default="8,32", help="comma-separated obstacle counts")
    parser.add_argument("--models", default=",".join(MODELS),
                        help=f"comma-separated models ({', '.join((*TRACKER_MODELS, *MODEL_SETTINGS))})")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--save", default=None, help="write every output of the first run to this .npz")
    args = parser.parse_args()
    known = (*TRACKER_MODELS, *MODEL_SETTINGS)
    if unknown := [m for m in args.models.split(",") if m not in known]:
        parser.error(f"--models: unknown {', '.join(unknown)}; expected some of {', '.join(known)}")
    record = {} if args.save else None
    verdicts = []
    print(gauge_line("before"))
    for n_obstacles in (int(n) for n in args.tracks.split(",")):
        ticks = scenario(WARMUP_TICKS + args.ticks, args.seed, n_obstacles)
        print(f"{n_obstacles} obstacles, {args.ticks} timed ticks x {args.repeats}, predict_paths horizon "
              f"{HORIZON_STEPS} x {DT_S} s")  # fmt: skip
        print(f"{'R':>6} {'model':>9} {'tracks':>6} | {'step med':>9} {'p90':>8} | {'predict med':>11} {'p90':>8} |"
              f" {'step+predict med':>16}  [us]")  # fmt: skip
        for r_name in R_NAMES:
            for model in args.models.split(","):
                steps, preds = [], []
                for rep in range(args.repeats):
                    rec = record if rep == 0 else None
                    prefix = "" if n_obstacles == 8 else f"n{n_obstacles}/"
                    s, p, n = run(r_name, model, ticks, rec, prefix)
                    steps.append(s)
                    preds.append(p)
                s, p = np.concatenate(steps), np.concatenate(preds)
                s_med, p_med = np.median(s), np.median(p)
                print(f"{r_name:>6} {model:>9} {n:>6} | {s_med:9.0f} {np.percentile(s, 90):8.0f} |"
                      f" {p_med:11.0f} {np.percentile(p, 90):8.0f} | {np.median(s + p):16.0f}")  # fmt: skip
                if r_name == "sdae":
                    verdicts.append((n_obstacles, model, s_med, n))
    print(gauge_line("after"))
    for n_obstacles, model, s_med, n in verdicts:
        bar = BAR_US.get(n_obstacles)
        if bar is None:
            continue
        verdict = "PASS" if s_med < bar and n == n_obstacles else "FAIL"
        print(f"{verdict}: sdae/{model} step with {n} tracks, median {s_med:.0f} us vs bar {bar:.0f} us")
    if args.save:
        np.savez(args.save, **record)
        print(f"outputs saved to {args.save}")


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        print("interrupted: the tables stop at the last finished row (no --save file written)", file=sys.stderr)
        sys.exit(130)
