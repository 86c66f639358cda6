"""Typed interfaces between the episode loop and the planners, plus the go-to-goal baseline.

Pure numpy: planners never import MuJoCo. A planner is built once per episode from a :class:`PlanningProblem`
and asked for one :class:`PlannerCommand` per control tick.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from estimation.interfaces import PredictedPath


@dataclass(frozen=True)
class StaticCircle:
    """A static circular obstacle: centre (x, y) [m] and radius [m]."""

    center_m: tuple[float, float]
    radius_m: float


@dataclass(frozen=True)
class StaticBox:
    """A static box obstacle: centre (x, y) [m], half extents (hx, hy) [m], yaw [rad]."""

    center_m: tuple[float, float]
    half_extents_m: tuple[float, float]
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class PlanningProblem:
    """What a planner knows before the episode starts.

    Attributes:
        start_m: robot start (x, y) [m].
        goal_m: goal (x, y) [m].
        goal_tolerance_m: distance at which the goal counts as reached [m].
        arena_m: (x_min, x_max, y_min, y_max) [m].
        static_circles: static cylinders.
        static_boxes: static boxes.
        robot_radius_m: radius of the robot footprint [m].
        max_speed_mps: forward speed limit [m/s].
        max_turn_rate_radps: turn-rate limit [rad/s].
        control_period_s: time between two planner calls [s].
    """

    start_m: tuple[float, float]
    goal_m: tuple[float, float]
    goal_tolerance_m: float
    arena_m: tuple[float, float, float, float]
    static_circles: tuple[StaticCircle, ...] = ()
    static_boxes: tuple[StaticBox, ...] = ()
    robot_radius_m: float = 0.23
    max_speed_mps: float = 1.0
    max_turn_rate_radps: float = 2.0
    control_period_s: float = 0.1


@dataclass(frozen=True)
class RobotState:
    """Robot state at a control tick: pose (x [m], y [m], theta [rad]) and measured (v [m/s], omega [rad/s])."""

    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    omega_radps: float


@dataclass(frozen=True)
class PlannerCommand:
    """The planner's answer for one tick.

    Attributes:
        v_mps: commanded forward speed [m/s].
        omega_radps: commanded turn rate [rad/s].
        planned_path_m: (K, 2) planned positions for the recording, or ``None``.
        status: short word for the recording and the logs ("ok", "fallback", "reached", ...).
    """

    v_mps: float
    omega_radps: float
    planned_path_m: np.ndarray | None = None
    status: str = "ok"


class Planner(abc.ABC):
    """Base class of every planner."""

    #: name under which the planner is chosen from the CLI or a scenario file
    name: str = ""

    #: how many steps of ``control_period_s`` the planner wants obstacle predictions for
    horizon_steps: int = 10

    @abc.abstractmethod
    def reset(self, problem: PlanningProblem) -> None:
        """Prepare for a new episode."""

    @abc.abstractmethod
    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Return the command for this tick."""


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return float((angle_rad + np.pi) % (2.0 * np.pi) - np.pi)


@dataclass
class GoToGoalPlanner(Planner):
    """Steers straight at the goal, slowing near it; ignores obstacles (the episode's smoke-test baseline).

    Attributes:
        heading_gain: omega = heading_gain * heading error [1/s].
        slow_radius_m: within this distance of the goal the speed ramps down linearly [m].
    """

    heading_gain: float = 2.0
    slow_radius_m: float = 1.0
    name: str = field(default="go-to-goal", init=False)

    def __post_init__(self) -> None:
        """Start without a problem; ``reset`` supplies it."""
        self._problem: PlanningProblem | None = None

    def reset(self, problem: PlanningProblem) -> None:
        """Remember the goal and the limits."""
        self._problem = problem

    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Turn towards the goal, drive when roughly facing it, stop inside the goal tolerance."""
        pb = self._problem
        if pb is None:
            raise RuntimeError("GoToGoalPlanner.step called before reset")
        dx, dy = pb.goal_m[0] - robot.x_m, pb.goal_m[1] - robot.y_m
        dist = float(np.hypot(dx, dy))
        if dist <= pb.goal_tolerance_m:
            return PlannerCommand(0.0, 0.0, None, "reached")
        err = wrap_angle(np.arctan2(dy, dx) - robot.theta_rad)
        omega = float(np.clip(self.heading_gain * err, -pb.max_turn_rate_radps, pb.max_turn_rate_radps))
        speed = pb.max_speed_mps * min(1.0, dist / self.slow_radius_m) * max(0.0, np.cos(err))
        path = np.array([[robot.x_m, robot.y_m], list(pb.goal_m)])
        return PlannerCommand(float(speed), omega, path, "ok")
