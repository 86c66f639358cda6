"""Settings dataclasses check every field against its type annotation when they are built.

A scenario file's ``[planner]`` / ``[estimator]`` tables and Python callers build the same settings dataclasses;
a value of the wrong type (``safety_margin_m = "x"``) is refused there, as one ``ValueError`` naming the field, the
value and the type, instead of failing later deep inside a solver. Each settings dataclass calls
:func:`check_field_types` first thing in its ``__post_init__``, before its checks of the values.

Hand-written (a page of code) because no library that does this is a dependency of the project: pydantic,
typeguard and beartype are not installed, and none is added for this.

What a value must be, by annotation:

* ``float``: an int or a float (numpy's too), not a bool; ``int``: an int (numpy's too), not a bool and not a
  float even with an integral value (``horizon_steps = 20.0`` is refused: a count is written as one);
  ``bool``: ``True`` or ``False``; ``str``: a string; ``Literal[...]``: one of its values.
* ``tuple[X, ...]``, ``tuple[X, Y]``, ``list[X]``: a tuple or a list (a TOML array arrives as a list) of the
  right length whose items are of their types.
* a dataclass: an instance of it (it checked itself when it was built), or a table (dict) of its fields, whose
  values are checked here under ``field.key`` (unknown keys are left to its constructor).
* ``X | Y`` (``X | None``, ``ShieldSettings | bool``): one of the members.
* any other class (``dict``, ``np.ndarray``): an instance of it.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
import types
import typing
from typing import Any, Literal, Union

#: scalar annotation -> (what a value must be an instance of, how messages name it)
_SCALARS: dict[type, tuple[type, str]] = {
    float: (numbers.Real, "a number"),
    int: (numbers.Integral, "an integer"),
    bool: (bool, "true or false"),
    str: (str, "a string"),
}

#: a field whose value does not fit: (dotted path of the field or item, the value, what was expected)
Mismatch = tuple[str, Any, str]


def check_field_types(settings: Any, what: str) -> None:
    """Every init field of the dataclass instance ``settings`` holds a value of its annotated type.

    Args:
        settings: the dataclass instance (called from its ``__post_init__``).
        what: how messages name the settings, e.g. ``"MPC settings"``.

    Raises:
        ValueError: ``invalid {what}: {field} = {value!r} is not {expected}`` for the first field that does not.
    """
    hints = _type_hints(type(settings))
    for f in dataclasses.fields(settings):
        if f.init and (bad := _mismatch(getattr(settings, f.name), hints[f.name], f.name)) is not None:
            raise _refusal(what, bad)


def check_argument_types(factory: Any, arguments: dict[str, Any], what: str) -> None:
    """The keyword ``arguments`` of a factory that is not a dataclass hold values of their annotated types.

    The factory is a class (its ``__init__`` is read) or a function. Arguments without an annotation, or with one
    this module cannot check, pass, and so do all of them when the factory's annotations do not resolve (a name
    imported only under ``TYPE_CHECKING``).

    Raises:
        ValueError: ``invalid {what}: {argument} = {value!r} is not {expected}`` for the first that does not.
    """
    try:
        hints = typing.get_type_hints(factory.__init__ if isinstance(factory, type) else factory)
    except (NameError, TypeError):  # annotations that do not resolve: nothing to check against
        return
    for key, value in arguments.items():
        if key not in hints:
            continue
        try:
            bad = _mismatch(value, hints[key], key)
        except TypeError:  # an annotation _mismatch does not know
            continue
        if bad is not None:
            raise _refusal(what, bad)


def _refusal(what: str, bad: Mismatch) -> ValueError:
    """The error for a mismatch: ``invalid {what}: {path} = {value!r} is not {expected}``."""
    path, value, expected = bad
    return ValueError(f"invalid {what}: {path} = {_short(value)} is not {expected}")


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """The resolved annotations of ``cls`` (strings under ``from __future__ import annotations``)."""
    return typing.get_type_hints(cls)


def _mismatch(value: Any, annotation: Any, path: str) -> Mismatch | None:
    """Why ``value`` (at ``path``) is not of type ``annotation``, or ``None`` when it is."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if annotation is Any:
        return None
    if origin in (Union, types.UnionType):
        return _union_mismatch(value, args, path)
    if origin is Literal:
        ok = any(type(value) is type(a) and value == a for a in args)
        return None if ok else (path, value, f"one of {', '.join(map(repr, args))}")
    if origin in (tuple, list):
        return _sequence_mismatch(value, annotation, path)
    if dataclasses.is_dataclass(annotation):
        return _dataclass_mismatch(value, annotation, path)
    if annotation in _SCALARS:
        allowed, name = _SCALARS[annotation]
        ok = isinstance(value, allowed) and (annotation is bool or not isinstance(value, bool))
        return None if ok else (path, value, f"{name} ({annotation.__name__})")
    if annotation is type(None):
        return None if value is None else (path, value, "None")
    if isinstance(origin or annotation, type):
        return None if isinstance(value, origin or annotation) else (path, value, f"a {_name(annotation)}")
    raise TypeError(f"{path}: annotation {annotation!r} is not supported by check_field_types")


def _union_mismatch(value: Any, members: tuple[Any, ...], path: str) -> Mismatch | None:
    """``value`` fits one of ``members``; else the deepest reason (an item of a table or array), or all of them."""
    reasons = []
    for member in members:
        bad = _mismatch(value, member, path)
        if bad is None:
            return None
        if bad[0] != path:  # the value has the member's shape, an item of it does not fit: say which
            return bad
        reasons.append(bad[2])
    return path, value, " or ".join(reasons)


def _sequence_mismatch(value: Any, annotation: Any, path: str) -> Mismatch | None:
    """``value`` is a tuple or list of the annotated length whose items have their annotated types."""
    args = typing.get_args(annotation)
    if not isinstance(value, tuple | list):
        return path, value, f"an array ({_name(annotation)})"
    if typing.get_origin(annotation) is list or (len(args) == 2 and args[1] is Ellipsis):
        args = (args[0],) * len(value)
    elif len(args) != len(value):
        return path, value, f"an array of {len(args)} ({_name(annotation)})"
    for k, (item, item_type) in enumerate(zip(value, args, strict=True)):
        if (bad := _mismatch(item, item_type, f"{path}[{k}]")) is not None:
            return bad
    return None


def _dataclass_mismatch(value: Any, cls: type, path: str) -> Mismatch | None:
    """An instance of the dataclass ``cls``, or a table whose known keys hold values of their fields' types."""
    if isinstance(value, cls):
        return None
    if not isinstance(value, dict):
        return path, value, f"a table of {cls.__name__} fields"
    hints = _type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.init and f.name in value and (bad := _mismatch(value[f.name], hints[f.name], f"{path}.{f.name}")):
            return bad
    return None


def _name(annotation: Any) -> str:
    """``tuple[float, float]`` rather than ``<class 'tuple'>``."""
    return annotation.__name__ if isinstance(annotation, type) else str(annotation).replace("typing.", "")


def _short(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
