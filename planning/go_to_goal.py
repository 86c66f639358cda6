"""Go-to-goal: steer straight at the goal and ignore every obstacle (the obstacle-blind smoke-test baseline)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimation.field_types import check_field_types
from estimation.interfaces import PredictedPath
from estimation.models import wrap_angle
from planning.interfaces import (
    Planner,
    PlannerCommand,
    PlanningProblem,
    RobotState,
    _ProblemHolder,
    invalid_state_fallback,
    stop_command,
)


@dataclass
class GoToGoalPlanner(_ProblemHolder, Planner):
    """Steers straight at the goal, slowing near it; ignores obstacles.

    Attributes:
        heading_gain: omega = heading_gain * heading error [1/s].
        slow_radius_m: within this distance of the goal the speed ramps down linearly [m].
    """

    heading_gain: float = 2.0
    slow_radius_m: float = 1.0
    name: str = field(default="go-to-goal", init=False)

    def __post_init__(self) -> None:
        """Refuse a setting of the wrong type, naming it."""
        check_field_types(self, f"{self.name} settings")

    def reset(self, problem: PlanningProblem) -> None:
        """Remember the goal and the limits."""
        self._problem = problem

    def step(self, t_s: float, robot: RobotState, predictions: list[PredictedPath]) -> PlannerCommand:
        """Turn towards the goal, drive when roughly facing it, stop inside the goal tolerance."""
        pb = self.problem
        if (fallback := invalid_state_fallback(robot)) is not None:
            return fallback
        dx, dy = pb.goal_m[0] - robot.x_m, pb.goal_m[1] - robot.y_m
        dist = float(np.hypot(dx, dy))
        if dist <= pb.goal_tolerance_m:
            return stop_command("reached")
        err = float(wrap_angle(np.arctan2(dy, dx) - robot.theta_rad))
        omega = float(np.clip(self.heading_gain * err, -pb.max_turn_rate_radps, pb.max_turn_rate_radps))
        speed = pb.max_speed_mps * min(1.0, dist / self.slow_radius_m) * max(0.0, np.cos(err))
        path = np.array([[robot.x_m, robot.y_m], list(pb.goal_m)])
        return PlannerCommand(float(speed), omega, path, "ok")
