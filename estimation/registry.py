"""Estimators chosen by name (CLI ``--estimator`` and the scenario's ``[estimator] name``)."""

from __future__ import annotations

from collections.abc import Callable

from estimation.interfaces import GroundTruthEstimator, ObstacleEstimator

_FACTORIES: dict[str, Callable[..., ObstacleEstimator]] = {
    "ground-truth": GroundTruthEstimator,
}


def register_estimator(name: str, factory: Callable[..., ObstacleEstimator]) -> None:
    """Make ``factory`` available under ``name``."""
    _FACTORIES[name] = factory


def estimator_names() -> list[str]:
    """Names of every available estimator, sorted."""
    return sorted(_FACTORIES)


def make_estimator(name: str, **settings) -> ObstacleEstimator:
    """Build the estimator called ``name``; unknown names raise ``ValueError`` listing the known ones."""
    try:
        factory = _FACTORIES[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; expected one of: {', '.join(estimator_names())}") from None
    return factory(**settings)
