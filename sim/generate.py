"""Seeded random scenarios: moving obstacles in crossing flows over the start-goal line.

``expand_generator(scenario, seed)`` returns the scenario with the generated obstacles appended (the
scenario's ``[generator]`` table says how many and how fast); the same seed gives the same obstacles. The goal
stays reachable: there are no generated static obstacles, and no obstacle starts within ``keep_out_m`` of the
start or the goal.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from sim.scenario import MotionSpec, MovingObstacleSpec, Scenario, validate_scenario


def _crossing_obstacle(
    scenario: Scenario, index: int, rng: np.random.Generator, start_xy: np.ndarray, goal_xy: np.ndarray
) -> MovingObstacleSpec | None:
    """One obstacle that crosses the start-goal line at a random point and time, or None if it cannot fit."""
    g, a = scenario.generator, scenario.arena
    line = goal_xy - start_xy
    length = float(np.linalg.norm(line))
    along = line / length
    normal = np.array([-along[1], along[0]])
    radius = float(rng.uniform(g.radius_min_m, g.radius_max_m))
    speed = float(rng.uniform(g.speed_min_mps, g.speed_max_mps))
    side = 1.0 if index % 2 == 0 else -1.0  # alternate flows from both sides
    cross_point = start_xy + along * rng.uniform(0.25, 0.85) * length
    # the robot (about 1 m/s) reaches the crossing point after roughly its distance along the line
    t_cross = float(np.linalg.norm(cross_point - start_xy)) / 0.8 + rng.normal(0.0, 1.5)
    heading = -side * normal + rng.normal(0.0, 0.25) * along
    heading /= np.linalg.norm(heading)
    start = cross_point - heading * speed * max(t_cross, 0.5)
    lo = np.array([a.x_min, a.y_min]) + radius + 0.1
    hi = np.array([a.x_max, a.y_max]) - radius - 0.1
    start = np.clip(start, lo, hi)
    if min(np.linalg.norm(start - start_xy), np.linalg.norm(start - goal_xy)) < g.keep_out_m:
        return None
    motion = MotionSpec(
        model="constant_velocity",
        start=(float(start[0]), float(start[1])),
        velocity=(float(heading[0] * speed), float(heading[1] * speed)),
    )
    return MovingObstacleSpec(name=f"generated_{index:03d}", radius_m=radius, motion=motion)


def expand_generator(scenario: Scenario, seed: int) -> Scenario:
    """Return ``scenario`` with its generated obstacles appended (unchanged if it has no generator)."""
    g = scenario.generator
    if g.kind == "none" or g.num_obstacles == 0:
        return scenario
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6E6176]))  # a stream of its own per seed
    start_xy, goal_xy = np.array(scenario.robot.start), np.array(scenario.robot.goal)
    if math.dist(scenario.robot.start, scenario.robot.goal) < 1.0:
        return scenario
    extra: list[MovingObstacleSpec] = []
    attempts = 0
    while len(extra) < g.num_obstacles and attempts < 50 * g.num_obstacles:
        attempts += 1
        spec = _crossing_obstacle(scenario, len(extra), rng, start_xy, goal_xy)
        if spec is not None:
            extra.append(spec)
    out = replace(scenario, moving_obstacles=scenario.moving_obstacles + tuple(extra))
    validate_scenario(out)
    return out
