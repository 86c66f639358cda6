"""Seeded random scenarios: the ``[generator]`` table of a scenario, expanded at run time from the episode seed.

``expand_generator(scenario, seed)`` returns the scenario with its generated content; the same seed gives the same
scenario. Two kinds:

* ``crossing_flows``: ``num_obstacles`` constant-velocity obstacles cross the start-goal line from both sides. No
  static obstacles are generated, so the goal stays reachable.
* ``mixed``: a random start and goal at least ``start_goal_min_dist_m`` apart (the robot facing the goal), with
  probability ``static_prob`` between ``num_static_min`` and ``num_static_max`` static blocks (boxes and cylinders
  near the start-goal line, none within ``keep_out_m`` of the start or goal), and a uniform number in
  [``num_obstacles_min``, ``num_obstacles``] of moving obstacles whose motion models are drawn uniformly from
  :data:`MIXED_MODELS`. Each obstacle is aimed to meet the robot's straight way near the time the robot gets there.
  The start and goal stay connected: the free space (``FEASIBLE_CLEARANCE_M`` from every block and wall) is
  labelled on a grid and a block set that cuts the start off the goal is redrawn.

In both, no obstacle starts within ``keep_out_m`` of the start or the goal. In ``mixed``, no obstacle starts inside
a block, and the paths of all but the random-acceleration obstacles (which depend on the episode's own random
stream) keep clear of the blocks for the whole episode and do not end within ``keep_out_m`` of the start or goal;
random-acceleration obstacles bounce off the blocks as off the walls (``sim.motion.RandomAccelerationMotion``).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from scipy import ndimage

from sim.motion import inset_bounds, make_motion
from sim.scenario import MotionSpec, MovingObstacleSpec, Scenario, StaticObstacleSpec, validate_scenario
from sim.world import static_map

CROSSING_STREAM = 0x6E6176  # entropy word of the crossing_flows stream ("nav")
MIXED_STREAM = 0x6D6978  # entropy word of the mixed stream ("mix")
MIXED_MODELS = ("constant_velocity", "unicycle", "circular", "stop_and_go", "random_acceleration")
ROBOT_SPEED_GUESS_MPS = 0.8  # the robot reaches a point of its straight way after about distance / this [s]
START_GOAL_WALL_MARGIN_M = 1.0  # start and goal are drawn this far inside the walls [m]
OBSTACLE_WALL_MARGIN_M = 0.1  # obstacle centres start this far inside the walls, beyond their radius [m]
FEASIBLE_CLEARANCE_M = 0.5  # the robot (0.265 m) needs this much clearance: a passage at least 1 m wide [m]
FEASIBILITY_GRID_M = 0.1  # cell size of the connectivity check [m]
BLOCK_CLEARANCE_M = 0.05  # a moving obstacle's disc keeps this far from every block [m]
PATH_CHECK_DT_S = 0.1  # obstacle paths are checked at this time step [s]
BLOCK_LATERAL_M = 3.0  # blocks are centred up to this far to either side of the start-goal line [m]
BOX_PROB = 0.6  # a block is a box with this probability, else a cylinder
MAX_BLOCK_SETS = 30  # block sets drawn before giving up (the scenario then has no blocks)
ATTEMPTS_PER_OBSTACLE = 50  # obstacle draws per wanted obstacle before giving up on the rest


# ---------------------------------------------------------------------------------------------------------
# crossing_flows
# ---------------------------------------------------------------------------------------------------------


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


def _expand_crossing_flows(scenario: Scenario, seed: int) -> Scenario:
    """``crossing_flows``: constant-velocity obstacles over the start-goal line."""
    g = scenario.generator
    rng = np.random.default_rng(np.random.SeedSequence([seed, CROSSING_STREAM]))  # a stream of its own per seed
    start_xy, goal_xy = np.array(scenario.robot.start), np.array(scenario.robot.goal)
    if math.dist(scenario.robot.start, scenario.robot.goal) < 1.0:
        return scenario
    extra: list[MovingObstacleSpec] = []
    attempts = 0
    while len(extra) < g.num_obstacles and attempts < ATTEMPTS_PER_OBSTACLE * g.num_obstacles:
        attempts += 1
        spec = _crossing_obstacle(scenario, len(extra), rng, start_xy, goal_xy)
        if spec is not None:
            extra.append(spec)
    return replace(scenario, moving_obstacles=scenario.moving_obstacles + tuple(extra))


# ---------------------------------------------------------------------------------------------------------
# mixed: start and goal
# ---------------------------------------------------------------------------------------------------------


def _pair(xy: np.ndarray) -> tuple[float, float]:
    return (float(xy[0]), float(xy[1]))


def draw_start_goal(scenario: Scenario, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A start and a goal uniform in the arena (``START_GOAL_WALL_MARGIN_M`` inside), far enough apart.

    Rejection sampling; validation guarantees the distance fits, so it ends quickly (the last draw is kept if not).
    """
    a, m = scenario.arena, START_GOAL_WALL_MARGIN_M
    lo, hi = np.array([a.x_min + m, a.y_min + m]), np.array([a.x_max - m, a.y_max - m])
    start, goal = rng.uniform(lo, hi), rng.uniform(lo, hi)
    for _ in range(1000):
        if np.linalg.norm(goal - start) >= scenario.generator.start_goal_min_dist_m:
            break
        start, goal = rng.uniform(lo, hi), rng.uniform(lo, hi)
    return start, goal


# ---------------------------------------------------------------------------------------------------------
# mixed: static blocks
# ---------------------------------------------------------------------------------------------------------


def _draw_block(scenario: Scenario, rng: np.random.Generator, name: str) -> StaticObstacleSpec:
    """One box or cylinder centred near the start-goal line (uniform along it, up to BLOCK_LATERAL_M aside)."""
    g = scenario.generator
    start, goal = np.array(scenario.robot.start), np.array(scenario.robot.goal)
    along = goal - start
    normal = np.array([-along[1], along[0]]) / np.linalg.norm(along)
    centre = start + rng.uniform(0.15, 0.85) * along + rng.uniform(-BLOCK_LATERAL_M, BLOCK_LATERAL_M) * normal
    a = scenario.arena
    centre = np.clip(centre, [a.x_min, a.y_min], [a.x_max, a.y_max])
    if rng.random() < BOX_PROB:
        size = rng.uniform(g.static_size_min_m, g.static_size_max_m, size=2)
        return StaticObstacleSpec(name, "box", _pair(centre), size=_pair(size), yaw_rad=float(rng.uniform(0, np.pi)))
    radius = float(rng.uniform(g.static_size_min_m, g.static_size_max_m))
    return StaticObstacleSpec(name, "cylinder", _pair(centre), radius_m=radius)


def start_goal_connected(scenario: Scenario, clearance_m: float = FEASIBLE_CLEARANCE_M) -> bool:
    """Whether a robot needing ``clearance_m`` from every static surface can drive from the start to the goal.

    The free cells of a ``FEASIBILITY_GRID_M`` grid over the arena are labelled into 4-connected regions
    (``scipy.ndimage.label``: the breadth-first search a planner would run); start and goal must share one.
    """
    a = scenario.arena
    xs = np.arange(a.x_min, a.x_max + 1e-9, FEASIBILITY_GRID_M)
    ys = np.arange(a.y_min, a.y_max + 1e-9, FEASIBILITY_GRID_M)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    free = static_map(scenario).signed_distance(np.column_stack([gx.ravel(), gy.ravel()])) >= clearance_m
    labels, _ = ndimage.label(free.reshape(gx.shape))

    def label_at(xy: tuple[float, float]) -> int:
        i = int(np.clip(round((xy[0] - a.x_min) / FEASIBILITY_GRID_M), 0, len(xs) - 1))
        j = int(np.clip(round((xy[1] - a.y_min) / FEASIBILITY_GRID_M), 0, len(ys) - 1))
        return int(labels[i, j])

    start, goal = label_at(scenario.robot.start), label_at(scenario.robot.goal)
    return start != 0 and start == goal


def _block_clear_of_route(scenario: Scenario, block: StaticObstacleSpec) -> bool:
    """The block keeps ``keep_out_m`` from the start and the goal."""
    one = static_map(replace(scenario, static_obstacles=(block,), arena=replace(scenario.arena, walls=False)))
    d = one.signed_distance(np.array([scenario.robot.start, scenario.robot.goal]))
    return bool(d.min() >= scenario.generator.keep_out_m)


def draw_blocks(scenario: Scenario, rng: np.random.Generator) -> tuple[StaticObstacleSpec, ...]:
    """With probability ``static_prob``, a set of blocks off the start and goal that keeps them connected."""
    g = scenario.generator
    if g.num_static_max == 0 or rng.random() >= g.static_prob:
        return ()
    for _ in range(MAX_BLOCK_SETS):
        count = int(rng.integers(g.num_static_min, g.num_static_max + 1))
        blocks: list[StaticObstacleSpec] = []
        for _ in range(ATTEMPTS_PER_OBSTACLE * max(count, 1)):
            if len(blocks) == count:
                break
            block = _draw_block(scenario, rng, f"block_{len(blocks)}")
            if _block_clear_of_route(scenario, block):
                blocks.append(block)
        candidate = replace(scenario, static_obstacles=scenario.static_obstacles + tuple(blocks))
        if len(blocks) == count and start_goal_connected(candidate):
            return tuple(blocks)
    return ()


# ---------------------------------------------------------------------------------------------------------
# mixed: moving obstacles
# ---------------------------------------------------------------------------------------------------------


def _crossing_geometry(scenario: Scenario, rng: np.random.Generator, side: float) -> tuple[np.ndarray, ...]:
    """A crossing point on the start-goal line, when the robot gets there [s], and a heading across the line."""
    start, goal = np.array(scenario.robot.start), np.array(scenario.robot.goal)
    line = goal - start
    along = line / np.linalg.norm(line)
    normal = np.array([-along[1], along[0]])
    cross = start + rng.uniform(0.2, 0.85) * line
    t_cross = max(float(np.linalg.norm(cross - start)) / ROBOT_SPEED_GUESS_MPS + rng.normal(0.0, 1.5), 0.5)
    heading = -side * normal + rng.normal(0.0, 0.3) * along
    return cross, np.array(t_cross), heading / np.linalg.norm(heading), normal


def _mixed_motion(model: str, scenario: Scenario, rng: np.random.Generator, side: float, speed: float) -> MotionSpec:
    """Motion of one obstacle of ``model`` that meets the robot's straight way near the time the robot is there."""
    cross, t_cross, heading, normal = _crossing_geometry(scenario, rng, side)
    t = float(t_cross)
    if model == "constant_velocity":
        return MotionSpec(model, start=_pair(cross - heading * speed * t), velocity=_pair(heading * speed))
    if model == "stop_and_go":
        go_s, stop_s = float(rng.uniform(1.5, 4.0)), float(rng.uniform(1.0, 3.0))
        mean_speed = speed * go_s / (go_s + stop_s)
        return MotionSpec(model, start=_pair(cross - heading * mean_speed * t), velocity=_pair(heading * speed),
                          go_s=go_s, stop_s=stop_s)  # fmt: skip
    if model == "unicycle":
        return MotionSpec(
            model, start=_pair(cross - heading * speed * t), heading_rad=math.atan2(heading[1], heading[0]),
            speed_mps=speed, speed_amplitude_mps=float(rng.uniform(0.0, 0.3 * speed)),
            speed_period_s=float(rng.uniform(4.0, 10.0)), turn_rate_radps=float(rng.normal(0.0, 0.1)),
            turn_rate_amplitude_radps=float(rng.uniform(0.0, 0.4)), turn_rate_period_s=float(rng.uniform(4.0, 10.0)),
        )  # fmt: skip
    if model == "circular":
        # a circle through the crossing point, at the phase that puts the obstacle there at t_cross
        circle_r = float(rng.uniform(1.0, 3.0))
        towards = float(rng.uniform(-np.pi, np.pi))
        centre = cross + circle_r * np.array([math.cos(towards), math.sin(towards)])
        omega = float(rng.choice([-1.0, 1.0])) * speed / circle_r
        at_cross = math.atan2(cross[1] - centre[1], cross[0] - centre[0])
        return MotionSpec(model, center=_pair(centre), circle_radius_m=circle_r, angular_speed_radps=omega,
                          phase_rad=float(at_cross - omega * t))  # fmt: skip
    # random_acceleration: starts beside the line, heading for it
    start = cross + side * normal * float(rng.uniform(1.5, 4.0))
    return MotionSpec(model, start=_pair(start), velocity=_pair(-side * normal * speed),
                      accel_sigma_mps2=float(rng.uniform(0.2, 0.5)),
                      max_speed_mps=scenario.generator.speed_max_mps)  # fmt: skip


def _clip_start(motion: MotionSpec, scenario: Scenario, radius_m: float) -> MotionSpec:
    """Move the start of a start-based motion inside the arena (inset by the radius and a margin)."""
    if motion.model == "circular":
        return motion
    x_lo, x_hi, y_lo, y_hi = inset_bounds(scenario.arena, radius_m + OBSTACLE_WALL_MARGIN_M)
    return replace(motion, start=(min(max(motion.start[0], x_lo), x_hi), min(max(motion.start[1], y_lo), y_hi)))


def obstacle_path(spec: MovingObstacleSpec, scenario: Scenario) -> np.ndarray:
    """(T, 2) centres every ``PATH_CHECK_DT_S`` over the episode, held inside the walls as the simulation does.

    Random-acceleration paths depend on the episode's stream; this uses a fixed stream (for the start only).
    """
    times = np.arange(0.0, scenario.duration_s + 1e-9, PATH_CHECK_DT_S)
    motion = make_motion(spec.motion, scenario, spec.radius_m, np.random.default_rng(0))
    pos, _ = motion.states(times)
    x_lo, x_hi, y_lo, y_hi = inset_bounds(scenario.arena, spec.radius_m)
    return np.clip(pos, [x_lo, y_lo], [x_hi, y_hi])


def obstacle_acceptable(spec: MovingObstacleSpec, scenario: Scenario) -> bool:
    """The obstacle starts off the start, goal and blocks; its path keeps clear of the blocks and ends off the route.

    For random-acceleration obstacles only the start is checked (their path is the episode's to draw).
    """
    keep = scenario.generator.keep_out_m
    route = np.array([scenario.robot.start, scenario.robot.goal])
    path = obstacle_path(spec, scenario)
    checked = path[:1] if spec.motion.model == "random_acceleration" else path
    ends = path[[0]] if spec.motion.model == "random_acceleration" else path[[0, -1]]
    if np.min(np.linalg.norm(ends[:, None, :] - route[None, :, :], axis=2)) < keep:
        return False
    if not scenario.static_obstacles:
        return True
    blocks = static_map(replace(scenario, arena=replace(scenario.arena, walls=False)))
    return bool(blocks.signed_distance(checked).min() >= spec.radius_m + BLOCK_CLEARANCE_M)


def draw_moving_obstacles(scenario: Scenario, rng: np.random.Generator) -> tuple[MovingObstacleSpec, ...]:
    """``num_obstacles_min``..``num_obstacles`` obstacles, each with a motion model drawn from MIXED_MODELS."""
    g = scenario.generator
    wanted = int(rng.integers(g.num_obstacles_min, g.num_obstacles + 1))
    out: list[MovingObstacleSpec] = []
    for _ in range(ATTEMPTS_PER_OBSTACLE * wanted):
        if len(out) == wanted:
            break
        model = MIXED_MODELS[int(rng.integers(len(MIXED_MODELS)))]
        radius = float(rng.uniform(g.radius_min_m, g.radius_max_m))
        speed = float(rng.uniform(g.speed_min_mps, g.speed_max_mps))
        side = 1.0 if len(out) % 2 == 0 else -1.0  # alternate sides of the line
        motion = _clip_start(_mixed_motion(model, scenario, rng, side, speed), scenario, radius)
        spec = MovingObstacleSpec(name=f"generated_{len(out):03d}", radius_m=radius, motion=motion)
        if obstacle_acceptable(spec, scenario):
            out.append(spec)
    return tuple(out)


def _expand_mixed(scenario: Scenario, seed: int) -> Scenario:
    """``mixed``: random start and goal, sometimes static blocks, obstacles with mixed motion models."""
    route_rng, block_rng, obstacle_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence([seed, MIXED_STREAM]).spawn(3)
    )  # one stream per part: the obstacles' draws do not shift when the block draws change
    start, goal = draw_start_goal(scenario, route_rng)
    heading = math.atan2(goal[1] - start[1], goal[0] - start[0])
    robot = replace(scenario.robot, start=_pair(start), goal=_pair(goal), start_heading_rad=heading)
    out = replace(scenario, robot=robot)
    out = replace(out, static_obstacles=out.static_obstacles + draw_blocks(out, block_rng))
    return replace(out, moving_obstacles=out.moving_obstacles + draw_moving_obstacles(out, obstacle_rng))


def expand_generator(scenario: Scenario, seed: int) -> Scenario:
    """Return ``scenario`` with its generated content (unchanged if it has no generator).

    The result's generator is ``kind = "none"``: it lists what was generated, and expanding it again changes nothing
    (so the CLI, a sweep and :func:`sim.episode.run_episode` may each expand without doubling the obstacles).
    """
    g = scenario.generator
    if g.kind == "mixed":
        out = _expand_mixed(scenario, seed)
    elif g.kind == "crossing_flows" and g.num_obstacles > 0:
        out = _expand_crossing_flows(scenario, seed)
    else:
        return scenario
    out = replace(out, generator=replace(g, kind="none"))
    validate_scenario(out)
    return out
