"""Configuration sections as frozen keyword-only dataclasses, validated with clear errors.

The one validation idiom of every configuration section (server, robot, learner, task, bridge;
the strategy parameters use its ``require`` too). A section is a frozen keyword-only dataclass
whose fields have TOML-friendly types (``bool``, ``int``, ``float``, ``str``, ``Literal`` of
strings, ``Path``, tuples of them given as TOML arrays, ``X | None``, or another such section,
already built):

* :func:`build_options` turns a mapping (a TOML table) into the dataclass and raises
  ``ValueError`` naming every unknown key and listing the known ones;
* :func:`check_field_types` (call it first in ``__post_init__``) checks each value against its
  annotation, naming the key; an ``int`` is accepted (and stored as ``float``) where a ``float``
  is declared, a list where a tuple is declared, a string where a ``Path`` is, and ``bool`` is
  never taken for a number;
* :func:`require`, :func:`require_positive` and :func:`require_choice` state the rules on the
  values: ``ValueError("<key> <rule>, got <value>")``.

Callers add where the section came from (``"robot.toml: [task]: "``). Also here: the
``KEY=VALUE`` parsing of command-line options (:func:`parse_key_value`, :func:`toml_value`).
Only the standard library is imported: every package may use this module.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def build_options(cls: type[T], options: Mapping[str, object], *, owner: str) -> T:
    """Build the option dataclass ``cls`` from ``options``.

    Every ``ValueError`` (an unknown key, listing the known ones; an invalid value) starts with
    ``owner``, which names what the options are for (``"bridge 'sim'"``, ``"robot.toml: [task]"``).
    """
    known = [f.name for f in dataclasses.fields(cls) if f.init]  # type: ignore[arg-type]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(
            f"{owner}: unknown option{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(repr(k) for k in unknown)}; known options: {', '.join(known)}"
        )
    try:
        return cls(**options)
    except ValueError as exc:
        raise ValueError(f"{owner}: {exc}") from exc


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
        raise ValueError(f"{key} must be {_describe(hint)}, got {value!r}")
    if origin is tuple:
        (item, _ellipsis) = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{key} must be {_describe(hint)}, got {value!r}")
        return tuple(_convert(v, item, f"{key}[{i}]") for i, v in enumerate(value))
    if origin is typing.Literal:
        if value in typing.get_args(hint):
            return value
    elif origin is Mapping or hint is Any:
        if hint is Any or isinstance(value, Mapping):
            return value
    elif hint is type(None):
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
    elif hint is Path:
        if isinstance(value, Path):
            return value
        if isinstance(value, str):
            return Path(value)
    elif isinstance(hint, type) and dataclasses.is_dataclass(hint):  # a nested section
        if isinstance(value, hint):
            return value
    else:  # pragma: no cover - a field type this helper was not written for
        raise TypeError(f"{key}: unsupported option type {hint!r}")
    raise ValueError(f"{key} must be {_describe(hint)}, got {value!r}")


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    if origin is tuple:
        item = typing.get_args(hint)[0]
        plural = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}
        return f"a list of {plural.get(item, _describe(item))}"
    if origin is typing.Literal:
        return "one of " + ", ".join(map(repr, typing.get_args(hint)))
    if origin is Mapping:
        return "a table"
    names = {
        bool: "true or false",
        int: "an integer",
        float: "a number",
        str: "a string",
        Path: "a path",
        type(None): "nothing",
    }
    return names.get(hint, str(hint))


def require(condition: bool, key: str, message: str, value: object) -> None:
    """Raise ``ValueError("<key> <message>, got <value>")`` unless ``condition`` holds."""
    if not condition:
        raise ValueError(f"{key} {message}, got {value!r}")


def require_positive(key: str, value: float) -> None:
    """``value`` must be a finite number greater than zero."""
    require(math.isfinite(value) and value > 0, key, "must be a finite number > 0", value)


def require_choice(key: str, value: str, choices: Iterable[str]) -> None:
    """``value`` must be one of ``choices`` (listed in the message)."""
    allowed = list(choices)
    require(value in allowed, key, f"must be one of {', '.join(map(repr, allowed))}", value)


def parse_key_value(text: str, flag: str = "") -> tuple[str, str]:
    """``"KEY=VALUE"`` -> ``("KEY", "VALUE")`` (both stripped); ``ValueError`` naming ``flag``
    (the command-line option it came from) when there is no ``=`` or no key."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        where = f"{flag} " if flag else ""
        raise ValueError(f"{where}expects KEY=VALUE, got {text!r}")
    return key.strip(), value.strip()


def toml_value(raw: str) -> object:
    """The TOML value ``raw`` spells (``3``, ``0.5``, ``true``, ``[1, 2]``, ``"x"``), or the
    string itself when it is no TOML value (``corridor``): how ``--task KEY=VALUE`` reads."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw
