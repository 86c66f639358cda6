"""Open-loop prediction check: record the detections of closed-loop episodes once, replay estimators on them.

Run: ``.venv/bin/python benchmarks/prediction_coverage.py [--seeds 1000:40] [--recorder sdae-bank]
[--planner mpc] [--candidate NAME[ JSON]] ... [--by-motion] [--workers 2]``, e.g.
``--candidate sdae-aq --candidate 'sdae-bank {"adaptive_q_predictions": "nominal-member"}'``.

Why: a closed-loop rate (``planning_failures.py``) says that an estimator plans worse, not why, and the loop's
chaos makes each episode a different scene. Here the scenes are fixed: ``random_mixed`` episodes run once with the
recorder (the default predictor and the MPC), and every candidate is fed the same per-tick detections, robot
positions and nominal sigma, open loop. Every predicted path of a confirmed track (the planner's horizon, 0.1 s
steps) is scored against the true future of the obstacle it follows (the one nearest to the track, within 1 m) at
``--horizons`` seconds ahead:

- RMSE and median of the position error [m];
- mean NEES e^T Sigma^-1 e (2 when the covariance is right) and the 95 % coverage (NEES < 5.99, 0.95 when right);
- ``miss``: how often the truth lies outside the disc the MPC keeps clear, z sqrt(lambda_max(Sigma)) with
  z = 1.645 (``MpcSettings.risk`` 0.05), before its cap and safety margin; and ``sd``, the median of
  sqrt(lambda_max), that disc's scale. A planner's margins are these discs: fewer misses at a similar ``sd`` is
  what an estimator can give it.

``--by-motion`` adds a line per obstacle motion model. Use selection seeds (1000 and up), never the benchmark's
report seeds 0-99. Asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

from estimation import DEFAULT_ESTIMATOR  # noqa: E402
from sim.checkout import benchmark_module  # noqa: E402

pf = benchmark_module("planning_failures")

MATCH_GATE_M = 1.0  # a track follows the true obstacle nearest to it, if within this [m]
COVERAGE_NEES = 5.991  # chi-square, 2 dof, 95 %
STEP_S = 0.1  # the prediction's step (the control period of random_mixed) [s]


@dataclass
class Stream:
    """What one recorded episode gives every candidate: per tick t, detections, robot xy, the truth."""

    seed: int
    settings: dict  # the scenario file's [estimator] settings (merged under each candidate's)
    nominal_sigma_m: float
    true_sigma_m: float | None
    motions: list[str]  # per obstacle
    ticks: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]  # t, dets, robot, truth xy, radii
    status: str
    collided: bool


def record(job: tuple[int, str, dict, str]) -> Stream:
    """Run one closed-loop episode with the recorder estimator and keep what an estimator would see."""
    from sim.episode import EpisodeSettings, _nominal_sigma, run_episode

    seed, recorder, recorder_settings, planner = job
    base = pf.episode_scenario(seed, recorder, planner, {}, {})[0].estimator.settings
    s, seed = pf.episode_scenario(seed, recorder, planner, recorder_settings, {})
    if s.control_period_s != STEP_S:  # the scoring pairs tick k + lead with the path's point lead - 1
        raise ValueError(f"{pf.SCENARIO}: control period {s.control_period_s} s, this script scores {STEP_S} s ticks")
    r = run_episode(s, EpisodeSettings(seed=seed, end_on_collision=False))
    ticks = [(t.t_s, t.detections_m, t.pose[:2].copy(), t.obstacle_xy_m, t.obstacle_radii_m) for t in r.ticks]
    true_sigma = None if s.noise.kind == "none" else s.noise.sigma_m
    return Stream(seed, dict(base), _nominal_sigma(s), true_sigma, [o.motion.model for o in s.moving_obstacles],
                  ticks, r.status, bool(r.metrics.get("collisions")))  # fmt: skip


def score(job: tuple[str, dict, list[Stream], tuple[int, ...]]) -> list[tuple[str, int, float, float, float]]:
    """Replay one candidate on every stream; per scored point (motion, lead steps, error, NEES, lambda_max)."""
    from estimation.interfaces import EstimatorInput, ObstacleTruth
    from estimation.registry import make_estimator

    name, settings, streams, leads = job
    horizon = max(leads)
    out = []
    for st in streams:
        est = make_estimator(name, **{**st.settings, **settings})
        est.reset()
        ticks = st.ticks
        for k, (t, dets, robot, truth, radii) in enumerate(ticks):
            vel = (truth - ticks[k - 1][3]) / STEP_S if k else np.zeros_like(truth)
            tick = EstimatorInput(t, dets, robot, st.nominal_sigma_m, ObstacleTruth(np.arange(len(truth)), truth,
                                  vel, radii), st.true_sigma_m)  # fmt: skip
            tracks = est.step(tick)
            for path in est.predict_paths(tracks, horizon, STEP_S, t):
                means, covs = np.asarray(path.means_m), np.asarray(path.covariances)
                gaps = np.hypot(*(truth - means[0]).T)
                if not gaps.size or gaps.min() > MATCH_GATE_M:
                    continue
                j = int(np.argmin(gaps))
                for lead in leads:
                    if k + lead >= len(ticks):
                        continue
                    e = ticks[k + lead][3][j] - means[lead - 1]
                    c = covs[lead - 1]
                    out.append((st.motions[j], lead, float(np.hypot(*e)), float(e @ np.linalg.solve(c, e)),
                                float(np.linalg.eigvalsh(c)[-1])))  # fmt: skip
    return out


def summary_lines(points, leads: tuple[int, ...], by_motion: bool, z: float) -> list[str]:
    """One line per lead time (and per motion model with ``by_motion``)."""
    groups: dict[tuple[str, int], list] = {}
    for motion, lead, err, nees, lam in points:
        groups.setdefault(("all", lead), []).append((err, nees, lam))
        if by_motion:
            groups.setdefault((motion, lead), []).append((err, nees, lam))
    lines = []
    for key in sorted(groups, key=lambda key: (key[0] != "all", key[0], key[1])):
        a = np.array(groups[key])
        err, nees, sd = a[:, 0], a[:, 1], np.sqrt(np.maximum(a[:, 2], 0.0))
        rmse, cover = np.sqrt(np.mean(err**2)), np.mean(nees < COVERAGE_NEES)
        lines.append(f"  {key[0]:>19s} {key[1] * STEP_S:4.1f} s  n {len(a):6d}  rmse {rmse:.3f}  "
                     f"median {np.median(err):.3f}  NEES {nees.mean():5.2f}  cov95 {cover:.3f}  "
                     f"miss {np.mean(err > z * sd):.3f}  sd {np.median(sd):.3f}")  # fmt: skip
    return lines


def _candidate(text: str) -> tuple[str, dict]:
    """``NAME`` or ``NAME JSON`` -> (name, settings), for argparse."""
    name, _, rest = text.strip().partition(" ")
    return name, (pf._settings_table(rest) if rest.strip() else {})


def _leads(text: str) -> tuple[int, ...]:
    """Comma-separated lead times [s], multiples of the 0.1 s step in (0, 10] -> steps, for argparse."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    steps = [round(v / STEP_S) for v in values]
    if not values or any(not (0 < v <= 10.0) or abs(n * STEP_S - v) > 1e-9 for v, n in zip(values, steps, strict=True)):
        raise argparse.ArgumentTypeError(f"expected lead times in (0, 10] s, multiples of 0.1 s, got {text!r}")
    return tuple(sorted(set(steps)))


def main(argv: list[str] | None = None) -> int:
    """Record the episodes, replay every candidate, print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=pf._seeds_arg, default="1000:40", metavar="FIRST:COUNT|A,B,C",
                    help="random_mixed seeds (default 1000:40, selection seeds)")  # fmt: skip
    ap.add_argument("--recorder", default=DEFAULT_ESTIMATOR, help="the estimator the episodes are run with")
    ap.add_argument("--recorder-settings", type=pf._settings_table, default={}, metavar="JSON")
    ap.add_argument("--planner", default="mpc", help="the planner the episodes are run with (default mpc)")
    ap.add_argument("--candidate", type=_candidate, action="append", metavar="'NAME[ JSON]'",
                    help="an estimator to replay, with JSON settings (repeatable; default the recorder)")  # fmt: skip
    ap.add_argument("--horizons", type=_leads, default="0.5,1,2", metavar="S,S,...", help="lead times [s]")
    ap.add_argument("--by-motion", action="store_true", help="a line per obstacle motion model too")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    if min(args.seeds) < 100:
        ap.error("--seeds: 0-99 are the benchmark's report seeds; choose settings on others")
    if args.workers < 1:
        ap.error("--workers: at least 1")
    candidates = args.candidate or [(args.recorder, args.recorder_settings)]
    from estimation.registry import make_estimator
    from planning.mpc import MpcSettings
    from sim.scenario import ScenarioError

    pf._check_components(ap, argparse.Namespace(estimator=args.recorder, planner=args.planner, planner_settings={},
                                                estimator_settings=args.recorder_settings), args.seeds[0])  # fmt: skip
    base = pf.episode_scenario(args.seeds[0], args.recorder, args.planner, {}, {})[0].estimator.settings
    for name, settings in candidates:
        try:
            make_estimator(name, **{**base, **settings})
        except (ScenarioError, ValueError, TypeError) as exc:
            ap.error(f"--candidate {name}: {exc}")
    z = statistics.NormalDist().inv_cdf(1.0 - MpcSettings().risk)
    try:
        with ProcessPoolExecutor(args.workers) as pool:
            streams = []
            episodes = [(seed, args.recorder, args.recorder_settings, args.planner) for seed in args.seeds]
            for n, st in enumerate(pool.map(record, episodes)):
                streams.append(st)
                print(f"\rrecorded {n + 1}/{len(args.seeds)} episodes", end="", file=sys.stderr, flush=True)
            print(file=sys.stderr)
            chunks = [streams[i :: args.workers] for i in range(args.workers)]
            jobs = [(name, settings, chunk, args.horizons) for name, settings in candidates for chunk in chunks]
            results = list(pool.map(score, jobs))
    except KeyboardInterrupt:
        print("interrupted: no table (the replay did not finish)", file=sys.stderr)
        return 130
    reached, collided = sum(st.status == "reached" for st in streams), sum(st.collided for st in streams)
    print(f"{len(streams)} random_mixed episodes recorded with {args.recorder} + {args.planner} "
          f"({reached} reached, {collided} with a contact); "
          f"miss = truth outside {z:.3f} sqrt(lambda_max)")  # fmt: skip
    for c, (name, settings) in enumerate(candidates):
        points = [p for r in results[c * len(chunks) : (c + 1) * len(chunks)] for p in r]
        print(f"{name} {json.dumps(settings) if settings else ''}".rstrip())
        print("\n".join(summary_lines(points, args.horizons, args.by_motion, z)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
