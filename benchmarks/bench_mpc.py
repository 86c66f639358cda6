"""MPC solve time against the number of obstacles in the scene (kinematic closed loop, true predictions).

    python benchmarks/bench_mpc.py [--episodes 5] [--solver ipopt|fatrop]

For 1, 2, 4, 8, 16 and 32 moving discs crossing the way in a 16 x 14 m arena, drives the MPC from start to goal
in `planning.kinematic.run_kinematic` over several seeds and prints the solve time (median, p95, p99, max [ms]),
how many obstacles entered the problem (at most `max_obstacles`, 8 by default, whatever the scene holds) and the
outcome. The solve time is the solver call alone; `planner ms` adds the per-tick set-up (reference, obstacle
selection, linearised static constraints, global re-planning).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from planning.interfaces import PlanningProblem
from planning.kinematic import constant_velocity_disc, run_kinematic
from planning.mpc import SOLVERS, MpcPlanner, MpcSettings

PROBLEM = PlanningProblem(
    start_m=(0.0, 0.0), goal_m=(12.0, 10.0), goal_tolerance_m=0.3, arena_m=(-2.0, 14.0, -2.0, 12.0)
)


def crossing_discs(num: int, rng: np.random.Generator):
    """Discs that cross the start-goal line at random points and times, from both sides."""
    start, goal = np.array(PROBLEM.start_m), np.array(PROBLEM.goal_m)
    along = (goal - start) / np.linalg.norm(goal - start)
    normal = np.array([-along[1], along[0]])
    discs = []
    for i in range(num):
        cross = start + along * rng.uniform(0.2, 0.9) * np.linalg.norm(goal - start)
        speed = rng.uniform(0.3, 0.8)
        side = 1.0 if i % 2 == 0 else -1.0
        t_cross = np.linalg.norm(cross - start) / 0.9 + rng.normal(0.0, 1.5)
        vel = -side * normal * speed
        discs.append(constant_velocity_disc(cross - vel * t_cross, vel, rng.uniform(0.25, 0.4)))
    return discs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--solver", choices=SOLVERS, default=MpcSettings().solver, help="the MPC's NLP solver")
    args = parser.parse_args()
    planner = MpcPlanner(MpcSettings(solver=args.solver))
    s = planner.settings
    print(f"solver {s.solver}, horizon {s.horizon_steps}, at most {s.max_obstacles} obstacles in the problem")
    print(
        "| obstacles in scene | solve ms median | p95 | p99 | max | planner ms median | max in problem | reached "
        "| collisions |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for num in (1, 2, 4, 8, 16, 32):
        solve, tick, in_problem, reached, collided = [], [], 0, 0, 0
        for seed in range(args.episodes):
            discs = crossing_discs(num, np.random.default_rng(seed))
            result = run_kinematic(planner, PROBLEM, discs, duration_s=40.0, stop_on_collision=False)
            stats = planner.statistics()
            solve.extend(planner.solve_ms)
            tick.extend(result.planner_ms)
            in_problem = max(in_problem, stats["max_obstacles_in_problem"])
            reached += result.status == "reached"
            collided += result.min_clearance_m < 0
        s = np.array(solve)
        print(
            f"| {num} | {np.median(s):.1f} | {np.percentile(s, 95):.1f} | {np.percentile(s, 99):.1f} | {s.max():.1f} "
            f"| {np.median(tick):.1f} | {in_problem} | {reached}/{args.episodes} | {collided}/{args.episodes} |"
        )


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:
        print("interrupted: the table stops at the last finished row", file=sys.stderr)
        sys.exit(130)
