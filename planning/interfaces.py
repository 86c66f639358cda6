"""Typed interfaces between the episode loop and the planners.

Pure numpy: planners never import MuJoCo. A planner is built once per episode from a :class:`PlanningProblem`
and asked for one :class:`PlannerCommand` per control tick::

    planner.reset(problem)
    cmd = planner.step(t_s, robot_state, predicted_paths)   # every control period

Predicted paths come from the estimator (``ObstacleEstimator.predict_paths``) over the planner's
``horizon_steps`` steps of ``control_period_s``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimation.interfaces import PredictedPath
from planning.geometry import StaticBox, StaticCircle, StaticMap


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
        robot_radius_m: radius of the robot footprint [m] (the default is the shipped robot's bumper, models/robot.xml).
        max_speed_mps: forward speed limit [m/s].
        max_turn_rate_radps: turn-rate limit [rad/s].
        control_period_s: time between two planner calls [s].
        walls: the arena border is a wall (otherwise the arena only bounds where planners look).
        seed: seed of the planner's own randomness (the PRM's samples); the episode's seed.
        wheel_separation_m: distance between the drive wheels [m] (``None``: unknown).
        max_wheel_speed_mps: fastest rim speed of a wheel [m/s] (``None``: unknown). With both known, a command
            is feasible only if |v| + |omega| wheel_separation / 2 <= max_wheel_speed; beyond, a wheel saturates
            and the robot turns less than it was told.
    """

    start_m: tuple[float, float]
    goal_m: tuple[float, float]
    goal_tolerance_m: float
    arena_m: tuple[float, float, float, float]
    static_circles: tuple[StaticCircle, ...] = ()
    static_boxes: tuple[StaticBox, ...] = ()
    robot_radius_m: float = 0.265
    max_speed_mps: float = 1.0
    max_turn_rate_radps: float = 2.0
    control_period_s: float = 0.1
    walls: bool = True
    seed: int = 0
    wheel_separation_m: float | None = None
    max_wheel_speed_mps: float | None = None

    def static_map(self) -> StaticMap:
        """The static geometry as a :class:`StaticMap`; the arena border counts as a wall for planning either way.

        Without physical walls the arena still bounds where a planner may go, so planners keep out of it too.
        """
        return StaticMap(self.arena_m, self.static_circles, self.static_boxes)


@dataclass(frozen=True)
class RobotState:
    """Robot state at a control tick: pose (x [m], y [m], theta [rad]) and measured (v [m/s], omega [rad/s])."""

    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    omega_radps: float


#: status words of a :class:`PlannerCommand`
PLANNER_STATUSES = ("ok", "fallback", "reached", "waiting")


@dataclass(frozen=True)
class PlannerCommand:
    """The planner's answer for one tick.

    Attributes:
        v_mps: commanded forward speed [m/s].
        omega_radps: commanded turn rate [rad/s].
        planned_path_m: (K, 2) planned positions over the horizon (for the recording), or ``None``.
        status: "ok"; "fallback" (the planner could not plan and sent a safe command instead; ``events`` says
            why); "reached" (at the goal, stopped); "waiting" (stopped on purpose, e.g. for an obstacle to pass).
        events: short human-readable messages for the recording's event log (re-plans, fallbacks, ...).
        replanned: the global path changed at this tick.
        global_path_m: (L, 2) the global path the planner follows now, or ``None`` if it has none.
        obstacle_discs_m: (M, 3) the obstacle discs the planner avoided at this tick, as (x, y, radius) [m]
            with the radius inflated by the robot, the margin and the prediction's uncertainty; ``None``: none.
    """

    v_mps: float
    omega_radps: float
    planned_path_m: np.ndarray | None = None
    status: str = "ok"
    events: tuple[str, ...] = ()
    replanned: bool = False
    global_path_m: np.ndarray | None = None
    obstacle_discs_m: np.ndarray | None = None


class Planner(abc.ABC):
    """Base class of every planner."""

    #: name under which the planner is chosen from the CLI or a scenario file
    name: str = ""

    #: how many steps of ``control_period_s`` the planner wants obstacle predictions for
    horizon_steps: int = 10

    @abc.abstractmethod
    def reset(self, problem: PlanningProblem) -> None:
        """Prepare for a new episode (a start or goal that cannot be reached raises ``ValueError``)."""

    @abc.abstractmethod
    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Return the command for this tick."""

    def statistics(self) -> dict[str, Any]:
        """Counters of the episode so far for ``episode.json`` (solver failures, re-plans, ...); none by default."""
        return {}


def stop_command(status: str, events: tuple[str, ...] = (), **fields: Any) -> PlannerCommand:
    """A zero-velocity command with ``status`` (the goal reached, a wait, or a braking fallback)."""
    return PlannerCommand(0.0, 0.0, status=status, events=events, **fields)


def invalid_state_fallback(robot: RobotState) -> PlannerCommand | None:
    """A braking fallback when the robot state is not finite (nothing can be planned from it), else ``None``."""
    values = (robot.x_m, robot.y_m, robot.theta_rad, robot.v_mps, robot.omega_radps)
    if all(np.isfinite(values)):
        return None
    return stop_command("fallback", (f"fallback: robot state is not finite ({robot}); braking",))


@dataclass
class _ProblemHolder:
    """Mixin for planners that keep the problem of the current episode."""

    _problem: PlanningProblem | None = field(default=None, init=False, repr=False)

    @property
    def problem(self) -> PlanningProblem:
        """The problem given to ``reset``; calling ``step`` before ``reset`` is an error."""
        if self._problem is None:
            raise RuntimeError(f"{type(self).__name__}.step called before reset")
        return self._problem
