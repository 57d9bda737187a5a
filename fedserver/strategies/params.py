"""Strategy parameters, declared once: on the fields of the classes they configure.

A configurable field is written ``beta: float = param(0.1, low=0.0, high=0.5, high_open=True,
help="...")``: its type is the annotation, its default the constructor's, and its range and
help text the declaration's. ``check_params(self)`` in ``__post_init__`` enforces the range for
direct construction; the registry (``fedserver.strategies.registry``) reads the same
declarations to parse CLI strings and TOML values, to list parameters (``fedserver
--list-strategies``) and to build the classes. ``name=`` gives the public name where the field
name would be ambiguous among all strategies' parameters (``CenteredClip.tau`` is
``clip_tau``). A field that holds a part chosen by name (an aggregator, a server optimiser, a
staleness function) is declared with :func:`component`.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from fedrl.options import require

PARAM = "fedrl.param"
COMPONENT = "fedrl.component"

Value = bool | int | float | str | None
Kind = Literal["bool", "int", "float"]

_EXPECTED: dict[Kind, str] = {
    "bool": "a boolean (true/false)",
    "int": "an integer",
    "float": "a finite number",
}
_TRUE = frozenset({"true", "yes", "on", "1"})
_FALSE = frozenset({"false", "no", "off", "0"})


@dataclass(frozen=True, kw_only=True)
class Param:
    """The declaration of one parameter (see the module docstring)."""

    help: str
    name: str | None = None
    """Public name (CLI and TOML); None: the field's name."""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def interval(self) -> str:
        """The valid range as text, e.g. ``[0, 0.5)`` or ``(0, inf]``."""
        low = "-inf" if self.low is None else f"{self.low:g}"
        high = "inf" if self.high is None else f"{self.high:g}"
        return f"{'(' if self.low_open else '['}{low}, {high}{')' if self.high_open else ']'}"

    def check(self, label: str, value: float, *, nullable: bool = False) -> None:
        """``value`` must be finite and in range; the ``ValueError`` starts with ``label``."""
        extra = " or none" if nullable else ""
        require(math.isfinite(value), label, f"must be a finite number{extra}", value)
        below = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        above = self.high is not None and (
            value >= self.high if self.high_open else value > self.high
        )
        require(not (below or above), label, f"must be in {self.interval()}{extra}", value)


@dataclass(frozen=True, kw_only=True)
class Component:
    """The declaration of a field holding a part chosen by name (e.g. ``aggregator``)."""

    name: str
    """Public name of the choice (``aggregator``, ``server_opt``, ``staleness``)."""
    help: str


def param(
    default: Any,
    *,
    help: str,
    name: str | None = None,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> Any:
    """A dataclass field with a parameter declaration (see the module docstring)."""
    declared = Param(
        help=help, name=name, low=low, high=high, low_open=low_open, high_open=high_open
    )
    return dataclasses.field(default=default, metadata={PARAM: declared})


def component(default_factory: Callable[[], Any], *, name: str, help: str) -> Any:
    """A dataclass field holding a part chosen by name, built by ``default_factory``."""
    declared = Component(name=name, help=help)
    return dataclasses.field(default_factory=default_factory, metadata={COMPONENT: declared})


@dataclass(frozen=True, kw_only=True)
class Declared:
    """A declared parameter of one class: its field, public name, kind and default."""

    field: str
    name: str
    kind: Kind
    nullable: bool
    default: Value
    param: Param

    def label(self) -> str:
        """How a constructor error names it: the field, and the public name if it differs."""
        return self.field if self.field == self.name else f"{self.field} ({self.name})"

    def parse(self, raw: object) -> Value:
        """The value ``raw`` (a TOML value or a CLI string) stands for, range-checked;
        ``ValueError`` naming the public parameter otherwise."""
        label = f"parameter {self.name!r}"
        if self.nullable and (
            raw is None or (isinstance(raw, str) and raw.strip().lower() == "none")
        ):
            return None
        value = _PARSERS[self.kind](raw)
        extra = " or none" if self.nullable else ""
        require(value is not None, label, f"must be {_EXPECTED[self.kind]}{extra}", raw)
        if self.kind != "bool" and isinstance(value, int | float):
            self.param.check(label, value, nullable=self.nullable)
        return value


def declared_params(cls: type) -> list[Declared]:
    """The parameters ``cls`` declares, in field order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        declared = f.metadata.get(PARAM)
        if declared is None:
            continue
        kind, nullable = _kind(hints[f.name], f"{cls.__name__}.{f.name}")
        out.append(
            Declared(
                field=f.name,
                name=declared.name or f.name,
                kind=kind,
                nullable=nullable,
                default=f.default,  # type: ignore[arg-type]
                param=declared,
            )
        )
    return out


def declared_components(cls: type) -> list[tuple[str, Component]]:
    """``(field name, declaration)`` of the component fields of ``cls``, in field order."""
    return [
        (f.name, f.metadata[COMPONENT]) for f in dataclasses.fields(cls) if COMPONENT in f.metadata
    ]


def check_params(obj: object) -> None:
    """Range-check every declared parameter of the dataclass ``obj`` (call in ``__post_init__``)."""
    for declared in declared_params(type(obj)):
        value = getattr(obj, declared.field)
        if value is None and declared.nullable:
            continue
        if declared.kind != "bool":
            declared.param.check(declared.label(), value, nullable=declared.nullable)


def _kind(hint: Any, where: str) -> tuple[Kind, bool]:
    args = typing.get_args(hint)
    nullable = type(None) in args
    if nullable:
        (hint,) = [a for a in args if a is not type(None)]
    kinds: dict[Any, Kind] = {bool: "bool", int: "int", float: "float"}
    if hint not in kinds:  # pragma: no cover - a declaration this module was not written for
        raise TypeError(f"{where}: parameters must be bool, int or float (or None), not {hint}")
    return kinds[hint], nullable


def _as_bool(raw: object) -> bool | None:
    if isinstance(raw, bool):
        return raw
    if isinstance(raw, str) and raw.strip().lower() in _TRUE | _FALSE:
        return raw.strip().lower() in _TRUE
    return None


def _as_int(raw: object) -> int | None:
    if isinstance(raw, bool):
        return None
    if isinstance(raw, int):
        return raw
    if isinstance(raw, str):
        try:
            return int(raw.strip())
        except ValueError:
            return None
    return None


def _as_float(raw: object) -> float | None:
    value: float | None = None
    if isinstance(raw, int | float) and not isinstance(raw, bool):
        value = float(raw)
    elif isinstance(raw, str):
        try:
            value = float(raw.strip())
        except ValueError:
            value = None
    return value if value is not None and math.isfinite(value) else None


_PARSERS: dict[Kind, Callable[[object], Value]] = {
    "bool": _as_bool,
    "int": _as_int,
    "float": _as_float,
}
