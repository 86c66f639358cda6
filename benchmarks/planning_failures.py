"""Why episodes fail: run a block of ``random_mixed`` seeds and describe every collision and timeout.

Run: ``.venv/bin/python benchmarks/planning_failures.py [--seeds 1000:160] [--estimator sdae-bank] [--planner mpc]
[--estimator-settings JSON] [--planner-settings JSON] [--workers 2]``. This is the tool the MPC's settings were
chosen with. Use it on selection seeds (1000 and up), never on the benchmark's report seeds 0-99.
``--seeds`` also takes a list (``--seeds 1023,1054,1057``), e.g. the failed seeds of a run. Re-running those with
a change is no test of it on its own: the closed loop is chaotic, and a change of a setting that matters to
nothing (``--planner-settings '{"w_omega": 0.0501}'``) turns about three quarters of the default's collisions into
successes. Run that null change beside the real one, or judge the change by its rates on unused seed blocks.

For each failed episode it prints:
- at the first contact, the obstacle's motion model and radius;
- how fast robot and obstacle were closing along the line between them [m/s];
- how long the obstacle's current track had existed, and how long the obstacle had been detected without a
  break [s];
- the planner's status.

With ``--last-ticks K`` it also prints the K ticks before the first contact, one line each: time, robot pose
and speed, the command, the planner's status, the nearest obstacle's gap and the planner's events.

Then the counts. JSON settings are merged over the scenario's ``[estimator]`` / ``[planner]`` tables, e.g.
``--estimator-settings '{"confirm_hits": 2}' --planner-settings '{"safety_margin_m": 0.15}'``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

from estimation import DEFAULT_ESTIMATOR  # noqa: E402

SCENARIO = "random_mixed"


def _run_lengths(ticks, j: int, k: int) -> tuple[float | None, float]:
    """Age of obstacle j's current track and time it has been detected without a break, at tick k [s]."""
    t = ticks[k]
    track = t.obstacle_tracks[j]
    age = None
    if track is not None:
        i = k
        while (
            i > 0
            and ticks[i - 1].obstacle_tracks[j] is not None
            and ticks[i - 1].obstacle_tracks[j].track_id == track.track_id
        ):
            i -= 1
        age = t.t_s - ticks[i].t_s
    i = k
    while i > 0 and ticks[i - 1].obstacle_detection[j] >= 0:
        i -= 1
    return age, t.t_s - ticks[i].t_s


def _tick_lines(ticks, k: int, count: int) -> list[str]:
    """One line per tick for the ``count`` ticks up to and including tick ``k`` (the first contact)."""
    lines = []
    for t in ticks[max(k - count + 1, 0) : k + 1]:
        gaps = np.hypot(*(t.obstacle_xy_m - t.pose[:2]).T) - t.obstacle_radii_m
        j = int(np.argmin(gaps))
        events = "; ".join(e.text for e in t.events)
        lines.append(
            f"    t={t.t_s:5.1f} pose ({t.pose[0]:.2f}, {t.pose[1]:.2f}, {t.pose[2]:+.2f}) v {t.v_mps:+.2f} "
            f"cmd ({t.command[0]:+.2f}, {t.command[1]:+.2f}) {t.planner_status}; obstacle {j} "
            f"{gaps[j]:.2f} m from the robot centre{'; ' + events if events else ''}"
        )
    return lines


def episode_scenario(seed: int, estimator: str, planner: str, est_settings: dict, plan_settings: dict):
    """The scenario of one seed with the estimator, the planner and their settings merged over the file's."""
    from dataclasses import replace

    from sim.config import resolve_scenario

    s, seed = resolve_scenario(SCENARIO, seed, estimator=estimator, planner=planner)
    if est_settings:
        s = replace(s, estimator=replace(s.estimator, settings={**s.estimator.settings, **est_settings}))
    if plan_settings:
        s = replace(s, planner=replace(s.planner, settings={**s.planner.settings, **plan_settings}))
    return s, seed


def describe(args: tuple[int, str, str, dict, dict, int]) -> tuple[int, str, str]:
    """Run one seed; (seed, status, description of the failure or "")."""
    from sim.episode import EpisodeSettings, run_episode

    seed, estimator, planner, est_settings, plan_settings, last_ticks = args
    s, seed = episode_scenario(seed, estimator, planner, est_settings, plan_settings)
    r = run_episode(s, EpisodeSettings(seed=seed, end_on_collision=True))
    if r.status == "reached" and not r.metrics.get("collisions"):
        return seed, r.status, ""
    if not r.metrics.get("collisions"):
        return seed, r.status, f"goal {r.ticks[-1].goal_dist_m:.1f} m away at the end"
    k = next(i for i, t in enumerate(r.ticks) if t.min_clearance_m < 0)
    t, before = r.ticks[k], r.ticks[max(k - 3, 0)]
    robot = t.pose[:2]
    gaps = np.hypot(*(t.obstacle_xy_m - robot).T) - t.obstacle_radii_m
    j = int(np.argmin(gaps))
    normal = (t.obstacle_xy_m[j] - robot) / max(float(np.linalg.norm(t.obstacle_xy_m[j] - robot)), 1e-9)
    dt = max(t.t_s - before.t_s, 1e-9)
    robot_v = (robot - before.pose[:2]) / dt
    obstacle_v = (t.obstacle_xy_m[j] - before.obstacle_xy_m[j]) / dt
    age, seen = _run_lengths(r.ticks, j, k)
    o = s.moving_obstacles[j]
    age_text = "untracked" if age is None else f"{age:.1f} s"
    return (
        seed,
        r.status,
        (
            f"t={t.t_s:.1f} s {o.motion.model} r={o.radius_m:.2f} m; closing: robot {float(robot_v @ normal):+.2f}, "
            f"obstacle {float(-obstacle_v @ normal):+.2f} m/s; track age {age_text}, detected for {seen:.1f} s; "
            f"planner {before.planner_status}"
        )
        + "".join("\n" + line for line in _tick_lines(r.ticks, k, last_ticks)),
    )


def _seeds_arg(text: str) -> list[int]:
    """``FIRST:COUNT`` or a comma-separated list ``A,B,C`` -> the seeds, for argparse (malformed: a usage error)."""
    expected = f"expected FIRST:COUNT (integers, FIRST >= 0, COUNT >= 1) or a list A,B,C of seeds, got {text!r}"
    if "," in text:
        try:
            seeds = [int(part) for part in text.split(",") if part.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(expected) from None
        if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
            raise argparse.ArgumentTypeError(expected + " (seeds >= 0, each once)")
        return seeds
    first, sep, count = text.partition(":")
    try:
        block = int(first), int(count)
    except ValueError:
        block = None
    if not sep or block is None or block[0] < 0 or block[1] < 1:
        raise argparse.ArgumentTypeError(expected)
    return list(range(block[0], block[0] + block[1]))


def _settings_table(text: str) -> dict:
    """A JSON object of settings, for argparse."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object of settings, got {text!r}")
    return value


def _check_components(ap: argparse.ArgumentParser, args: argparse.Namespace, first: int) -> None:
    """Build the estimator and the planner of the first seed once: a bad name or setting is a usage error."""
    from estimation.registry import make_estimator
    from planning.registry import make_planner
    from sim.scenario import ScenarioError

    try:
        s, _ = episode_scenario(first, args.estimator, args.planner, args.estimator_settings, args.planner_settings)
        make_estimator(s.estimator.name, **s.estimator.settings)
        make_planner(s.planner.name, **s.planner.settings)
    except (ScenarioError, ValueError, TypeError) as exc:
        ap.error(str(exc))


def main(argv: list[str] | None = None) -> int:
    """Run the block, print the failures and the counts."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=_seeds_arg, default="1000:160", metavar="FIRST:COUNT|A,B,C",
                    help="a seed block (default 1000:160, selection seeds) or a list of seeds")  # fmt: skip
    ap.add_argument("--estimator", default=DEFAULT_ESTIMATOR)
    ap.add_argument("--planner", default="mpc")
    ap.add_argument("--estimator-settings", type=_settings_table, default={}, metavar="JSON")
    ap.add_argument("--planner-settings", type=_settings_table, default={}, metavar="JSON")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--last-ticks", type=int, default=0, metavar="K", help="print the K ticks before a contact")
    args = ap.parse_args(argv)
    seeds = args.seeds
    if min(seeds) < 100:
        ap.error("--seeds: 0-99 are the benchmark's report seeds; choose settings on others")
    if args.last_ticks < 0:
        ap.error("--last-ticks: a count >= 0")
    if args.workers < 1:
        ap.error("--workers: at least 1")
    _check_components(ap, args, seeds[0])
    jobs = [(seed, args.estimator, args.planner, args.estimator_settings, args.planner_settings, args.last_ticks)
            for seed in seeds]  # fmt: skip
    try:
        with ProcessPoolExecutor(args.workers) as pool:
            results = list(pool.map(describe, jobs))
    except KeyboardInterrupt:
        print("interrupted: no counts (the block did not finish)", file=sys.stderr)
        return 130
    for seed, status, text in results:
        if text:
            print(f"{seed}: {status}: {text}")
    statuses = [status for _, status, _ in results]
    reached, collided = statuses.count("reached"), statuses.count("collision")
    count = len(seeds)
    contiguous = seeds == list(range(seeds[0], seeds[0] + count))
    named = f"{seeds[0]}-{seeds[-1]}" if contiguous else ",".join(map(str, seeds))
    print(f"{args.estimator} + {args.planner}, seeds {named}: reached {reached}/{count}, "
          f"collisions {collided}, other {count - reached - collided}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
