"""ORCA (optimal reciprocal collision avoidance) through the ``pyrvo`` binding of the RVO2 library.

J. van den Berg, S. J. Guy, M. Lin and D. Manocha, "Reciprocal n-body collision avoidance", ISRR 2009. Every
tick the robot is one ORCA agent: its preferred velocity points at a lookahead point on a static route (the
decision planner's grid-Dijkstra route, :func:`planning.decision.static_route`), each predicted obstacle is an
agent at its first predicted mean moving with the velocity of its first two means, and the static boxes,
cylinders (as circumscribed polygons) and arena walls are RVO2 polygon obstacles. RVO2's linear program
returns the velocity closest to the preferred one outside every velocity obstacle within the time horizons;
a heading controller turns that planar velocity into (v, omega) for the unicycle.

Two known limits, kept as they are: ORCA assumes the other agents take half of every avoidance manoeuvre,
which moving obstacles that ignore the robot do not (``moving_margin_m`` pads their radius instead), and its
velocities are holonomic, so a sideways answer costs the unicycle a turn first (no NH-ORCA radius bound here).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyrvo

from estimation.field_types import check_field_types
from estimation.interfaces import PredictedPath
from planning.apf import obstacle_states, unicycle_command
from planning.decision import project_on_path, static_route
from planning.geometry import StaticBox, StaticCircle, arc_lengths, point_at_arc_length
from planning.interfaces import (
    Planner,
    PlannerCommand,
    PlanningProblem,
    RobotState,
    _ProblemHolder,
    invalid_state_fallback,
    stop_command,
)

CIRCLE_SIDES = 16  # a static cylinder becomes a polygon with this many sides, around the circle
WALL_THICKNESS_M = 1.0  # the arena walls become boxes this thick outside the arena [m]
PROJECTION_BACK_M = 0.5  # route progress is searched this far back ... [m]
PROJECTION_AHEAD_M = 2.0  # ... and this far ahead of the previous progress [m]
PLAN_PREVIEW_S = 1.0  # the recorded planned path holds the commanded velocity this long [s]


def box_polygon(box: StaticBox) -> list[tuple[float, float]]:
    """Corners of a (rotated) box, counter-clockwise as RVO2 wants obstacle polygons."""
    hx, hy = box.half_extents_m
    c, s = np.cos(box.yaw_rad), np.sin(box.yaw_rad)
    local = ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))
    return [(box.center_m[0] + c * x - s * y, box.center_m[1] + s * x + c * y) for x, y in local]


def circle_polygon(circle: StaticCircle, sides: int = CIRCLE_SIDES) -> list[tuple[float, float]]:
    """A regular polygon around a circle (its edges touch it), counter-clockwise."""
    r = circle.radius_m / np.cos(np.pi / sides)
    angles = 2.0 * np.pi * np.arange(sides) / sides
    return [(circle.center_m[0] + r * np.cos(a), circle.center_m[1] + r * np.sin(a)) for a in angles]


def wall_boxes(arena_m: tuple[float, float, float, float]) -> list[StaticBox]:
    """The four arena walls as boxes just outside the arena's inner faces."""
    x_lo, x_hi, y_lo, y_hi = arena_m
    t = WALL_THICKNESS_M
    cx, cy = 0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi)
    hx, hy = 0.5 * (x_hi - x_lo) + t, 0.5 * (y_hi - y_lo) + t
    return [
        StaticBox((x_lo - t / 2, cy), (t / 2, hy)),
        StaticBox((x_hi + t / 2, cy), (t / 2, hy)),
        StaticBox((cx, y_lo - t / 2), (hx, t / 2)),
        StaticBox((cx, y_hi + t / 2), (hx, t / 2)),
    ]


@dataclass
class OrcaPlanner(_ProblemHolder, Planner):
    """ORCA (RVO2 via ``pyrvo``) towards a lookahead point on a static route, moving obstacles as agents.

    Attributes:
        cell_m: grid cell of the static route's Dijkstra search [m].
        route_margin_m: the route keeps this much beyond the robot's radius from static surfaces [m].
        lookahead_m: the preferred velocity points at the route this far ahead of the robot's progress [m].
        cruise_fraction: preferred speed as a fraction of the robot's speed limit [-].
        goal_slow_radius_m: within this distance of the goal the preferred speed ramps down linearly [m].
        time_horizon_s: ORCA's time horizon for other agents (moving obstacles) [s].
        time_horizon_obst_s: ORCA's time horizon for static obstacles [s].
        neighbor_dist_m: agents and obstacles farther than this are ignored [m].
        max_neighbors: at most this many agents are taken into account.
        robot_margin_m: the robot's agent radius is its footprint plus this [m].
        moving_margin_m: moving obstacles' agent radius is theirs (plus ``sigma_inflation`` sigmas) plus this [m].
        sigma_inflation: obstacle radii grow by this many standard deviations of the prediction [-].
        heading_gain_ps: omega = heading_gain_ps * heading error towards ORCA's velocity [1/s].
        horizon_steps: prediction steps wanted (the first two give position and velocity).
    """

    cell_m: float = 0.1
    route_margin_m: float = 0.2
    lookahead_m: float = 1.0
    cruise_fraction: float = 1.0
    goal_slow_radius_m: float = 1.0
    time_horizon_s: float = 3.0
    time_horizon_obst_s: float = 1.0
    neighbor_dist_m: float = 10.0
    max_neighbors: int = 10
    robot_margin_m: float = 0.1
    moving_margin_m: float = 0.2
    sigma_inflation: float = 2.0
    heading_gain_ps: float = 6.0
    horizon_steps: int = 2
    name: str = field(default="orca", init=False)

    def __post_init__(self) -> None:
        """Refuse a setting of the wrong type, naming it."""
        check_field_types(self, f"{self.name} settings")

    def reset(self, problem: PlanningProblem) -> None:
        """Plan the static route and turn the static geometry into RVO2 polygons (once per episode)."""
        self._problem = problem
        self._route = static_route(problem, self.cell_m, self.route_margin_m)
        self._s_cum = arc_lengths(self._route)
        self._s_m = 0.0
        self._route_changed = True
        boxes = list(problem.static_boxes) + (wall_boxes(problem.arena_m) if problem.walls else [])
        self._polygons = [box_polygon(b) for b in boxes] + [circle_polygon(c) for c in problem.static_circles]
        self._stats = {"fallbacks": 0}
        self._omega_cmd_radps = 0.0

    def _simulator(self):
        """A fresh RVO2 simulator with the static polygons.

        Built anew every tick: pyrvo 0.4.3's ``clear_agents`` frees the agents but leaves them in RVO2's agent
        k-d tree (which only ever grows), so reusing a cleared simulator reads freed memory.
        """
        sim = pyrvo.RVOSimulator()
        sim.set_time_step(self.problem.control_period_s)
        for polygon in self._polygons:
            sim.add_obstacle(polygon)
        sim.process_obstacles()
        return sim

    def statistics(self) -> dict[str, int]:
        """Ticks on which RVO2 returned no finite velocity (the robot braked)."""
        return dict(self._stats)

    def _add_agent(self, sim, xy: np.ndarray, vel: np.ndarray, radius_m: float, pref: np.ndarray, max_speed: float):
        """Add one agent with this tick's position, velocity, radius and preferred velocity."""
        k = sim.add_agent(
            (float(xy[0]), float(xy[1])), self.neighbor_dist_m, self.max_neighbors, self.time_horizon_s,
            self.time_horizon_obst_s, float(radius_m), float(max_speed), (float(vel[0]), float(vel[1])),
        )  # fmt: skip
        sim.set_agent_pref_velocity(k, (float(pref[0]), float(pref[1])))

    def _preferred_velocity(self, p_m: np.ndarray, dist_goal_m: float) -> np.ndarray:
        """Cruise speed (ramped down near the goal) towards the route's lookahead point."""
        pb = self.problem
        self._s_m = project_on_path(self._route, self._s_cum, p_m, self._s_m - PROJECTION_BACK_M,
                                    self._s_m + PROJECTION_AHEAD_M)  # fmt: skip
        to_target = point_at_arc_length(self._route, self._s_cum, self._s_m + self.lookahead_m) - p_m
        speed = self.cruise_fraction * pb.max_speed_mps * min(1.0, dist_goal_m / self.goal_slow_radius_m)
        return speed * to_target / max(float(np.hypot(*to_target)), 1e-9)

    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """One ORCA step from the robot's current velocity; follow the new velocity with the unicycle."""
        pb = self.problem
        if (fallback := invalid_state_fallback(robot)) is not None:
            return fallback
        p = np.array([robot.x_m, robot.y_m])
        dist_goal = float(np.hypot(*(np.asarray(pb.goal_m) - p)))
        replanned, self._route_changed = self._route_changed, False
        if dist_goal <= pb.goal_tolerance_m:
            return stop_command("reached", replanned=replanned, global_path_m=self._route)
        v_now = robot.v_mps * np.array([np.cos(robot.theta_rad), np.sin(robot.theta_rad)])
        obstacles = obstacle_states(predictions, self.sigma_inflation)
        sim = self._simulator()
        self._add_agent(sim, p, v_now, pb.robot_radius_m + self.robot_margin_m, self._preferred_velocity(p, dist_goal),
                        pb.max_speed_mps)  # fmt: skip
        for x, y, vx, vy, radius in obstacles:  # obstacles keep their course: preferred = current velocity
            vel = np.array([vx, vy])
            self._add_agent(
                sim, np.array([x, y]), vel, radius + self.moving_margin_m, vel, max(float(np.hypot(*vel)), 1e-3)
            )
        sim.do_step()
        new_v = sim.get_agent_velocity(0)
        u = np.array([new_v.x, new_v.y])
        discs = None
        if len(obstacles):
            discs = np.column_stack([obstacles[:, :2], obstacles[:, 4] + self.moving_margin_m + pb.robot_radius_m])
        common = dict(replanned=replanned, global_path_m=self._route, obstacle_discs_m=discs)
        if not np.all(np.isfinite(u)):
            self._stats["fallbacks"] += 1
            return stop_command("fallback", ("fallback: RVO2 returned no finite velocity; braking",), **common)
        v_cmd, omega = unicycle_command(u, robot.theta_rad, self.heading_gain_ps, pb.max_speed_mps,
                                        pb.max_turn_rate_radps, self._omega_cmd_radps)  # fmt: skip
        self._omega_cmd_radps = omega
        preview = p[None, :] + u[None, :] * np.linspace(0.0, PLAN_PREVIEW_S, 11)[:, None]
        return PlannerCommand(v_cmd, omega, preview, "ok", **common)
