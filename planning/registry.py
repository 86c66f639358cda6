"""Planners chosen by name (CLI ``--planner`` and the scenario's ``[planner] name``)."""

from __future__ import annotations

from estimation.factories import FactoryRegistry
from planning.interfaces import GoToGoalPlanner, Planner

PLANNERS: FactoryRegistry[Planner] = FactoryRegistry("planner", {"go-to-goal": GoToGoalPlanner})
register_planner = PLANNERS.register
planner_names = PLANNERS.names
make_planner = PLANNERS.make
