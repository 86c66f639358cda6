"""Planners chosen by name (CLI ``--planner`` and the scenario's ``[planner] name``)."""

from __future__ import annotations

from collections.abc import Callable

from planning.interfaces import GoToGoalPlanner, Planner

_FACTORIES: dict[str, Callable[..., Planner]] = {
    "go-to-goal": GoToGoalPlanner,
}


def register_planner(name: str, factory: Callable[..., Planner]) -> None:
    """Make ``factory`` available under ``name``."""
    _FACTORIES[name] = factory


def planner_names() -> list[str]:
    """Names of every available planner, sorted."""
    return sorted(_FACTORIES)


def make_planner(name: str, **settings) -> Planner:
    """Build the planner called ``name``; unknown names raise ``ValueError`` listing the known ones."""
    try:
        factory = _FACTORIES[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}; expected one of: {', '.join(planner_names())}") from None
    return factory(**settings)
