"""Option dataclasses built from keyword arguments (a TOML section), with clear errors.

Every bridge's options, and the navigation task's configuration, are frozen keyword-only
dataclasses whose fields have TOML-friendly types (``bool``, ``int``, ``float``, ``str`` and
tuples of them, given as TOML arrays). Two helpers keep the validation in one place:

* :func:`build_options` turns a mapping (``make_bridge(type, **section)``) into the dataclass
  and raises ``ValueError`` naming every unknown key and listing the known ones;
* :func:`check_field_types` (call it first in ``__post_init__``) checks each value against its
  annotation, naming the key; an ``int`` is accepted (and stored as ``float``) where a ``float``
  is declared, a list where a tuple is declared, and ``bool`` is never taken for a number.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")


def build_options(cls: type[T], options: Mapping[str, object], *, owner: str) -> T:
    """Build the option dataclass ``cls`` from ``options``; unknown keys are a ``ValueError``.

    ``owner`` names what the options are for in messages (for example ``"bridge 'sim'"``).
    """
    known = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(
            f"{owner}: unknown option{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(repr(k) for k in unknown)}; known options: {', '.join(known)}"
        )
    return cls(**options)


def check_field_types(obj: object) -> None:
    """Check (and normalise) every field of the frozen dataclass ``obj`` against its annotation."""
    hints = typing.get_type_hints(type(obj))
    for field in dataclasses.fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, field.name)
        converted = _convert(value, hints[field.name], field.name)
        if converted is not value:
            object.__setattr__(obj, field.name, converted)


def _convert(value: object, hint: Any, key: str) -> object:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(hint):
            try:
                return _convert(value, option, key)
            except ValueError:
                continue
        raise ValueError(f"{key}: expected {_describe(hint)}, got {value!r}")
    if origin is tuple:
        (item, _ellipsis) = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{key}: expected a list of {_describe(item)}, got {value!r}")
        return tuple(_convert(v, item, f"{key}[{i}]") for i, v in enumerate(value))
    if hint is type(None):
        if value is None:
            return value
    elif hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value) if isinstance(value, int) else value
    elif hint is str:
        if isinstance(value, str):
            return value
    else:  # pragma: no cover - a field type this helper was not written for
        raise TypeError(f"{key}: unsupported option type {hint!r}")
    raise ValueError(f"{key}: expected {_describe(hint)}, got {value!r}")


def _describe(hint: Any) -> str:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    if typing.get_origin(hint) is tuple:
        return f"a list of {_describe(typing.get_args(hint)[0])}"
    names = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}
    return names.get(hint, "nothing" if hint is type(None) else str(hint))


def require(condition: bool, key: str, message: str, value: object) -> None:
    """Raise ``ValueError("<key> <message>, got <value>")`` unless ``condition`` holds."""
    if not condition:
        raise ValueError(f"{key} {message}, got {value!r}")


def require_positive(key: str, value: float) -> None:
    """``value`` must be a finite number greater than zero."""
    require(math.isfinite(value) and value > 0, key, "must be a finite number > 0", value)


def require_choice(key: str, value: str, choices: typing.Iterable[str]) -> None:
    """``value`` must be one of ``choices`` (listed in the message)."""
    allowed = list(choices)
    require(value in allowed, key, f"must be one of {', '.join(map(repr, allowed))}", value)
