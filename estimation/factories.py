"""Components chosen by name: one small registry type behind estimators, R estimators and planners."""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from estimation.field_types import check_argument_types

T = TypeVar("T")


class FactoryRegistry(Generic[T]):
    """Factories (keyword settings -> component) by name; unknown names fail with the list of known ones.

    Attributes:
        kind: what the components are, for messages ("estimator", "R estimator", "planner").
        factories: the name -> factory dict itself (shared, so later registrations show everywhere).
    """

    def __init__(self, kind: str, factories: dict[str, Callable[..., T]] | None = None) -> None:
        """Start with ``factories`` (copied into the registry's own dict)."""
        self.kind = kind
        self.factories: dict[str, Callable[..., T]] = dict(factories or {})

    def register(self, name: str, factory: Callable[..., T]) -> None:
        """Make ``factory`` available under ``name`` (replacing any earlier one)."""
        self.factories[name] = factory

    def names(self) -> list[str]:
        """Every registered name, sorted."""
        return sorted(self.factories)

    def make(self, name: str, **settings: Any) -> T:
        """Build the component ``name`` with ``settings``; an unknown name raises ``ValueError``."""
        try:
            factory = self.factories[name]
        except KeyError:
            raise ValueError(f"unknown {self.kind} {name!r}; expected one of: {', '.join(self.names())}") from None
        return build_with_settings(self.kind, name, factory, settings)


def check_finite_settings(kind: str, name: str, settings: dict[str, Any]) -> None:
    """Number settings are finite (their types are checked by the settings dataclasses: estimation.field_types)."""
    for key, value in settings.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{kind} {name!r}: setting {key!r}: expected a finite number, got {value!r}")


def build_with_settings(kind: str, name: str, factory: Callable[..., T], settings: dict[str, Any]) -> T:
    """``factory(**settings)``; an unknown key, a wrong type or a value it refuses is a ``ValueError`` naming it.

    Settings dataclasses check their fields' types themselves (:func:`estimation.field_types.check_field_types`);
    another factory's arguments are checked against its annotations here (:func:`~estimation.field_types.
    check_argument_types`).
    """
    try:
        inspect.signature(factory).bind(**settings)
    except TypeError as exc:
        raise ValueError(f"{kind} {name!r}: {exc}") from None
    if not dataclasses.is_dataclass(factory):  # a class or function (the R estimators): its annotations
        check_argument_types(factory, settings, f"{kind} {name!r} settings")  # dataclasses check themselves
    check_finite_settings(kind, name, settings)
    try:
        return factory(**settings)
    except TypeError as exc:  # a setting of the wrong type met an operation (e.g. "x" >= 1)
        raise ValueError(f"{kind} {name!r}: invalid settings ({exc})") from None
