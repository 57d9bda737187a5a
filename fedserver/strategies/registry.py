"""Strategies by name, for the server's CLI flags and TOML files.

``make_strategy("fedbuff", {"buffer_size": "8", "aggregator": "median"})`` builds a strategy from
a name and parameters given either as real values (TOML) or as ``key=value`` strings (CLI):
``"0.1"``, ``"true"``, ``"3"`` and ``"none"`` parse; ``"3.5"`` for an integer does not.
``describe_strategies()`` lists every name with a one-line description of its parameters and
``parameter_help()`` what each parameter means.

Nothing about a parameter is written here: its type, default, range and help are declared once,
on the field of the class it configures (``fedserver.strategies.params``). This module only
says which classes a name can choose (:data:`CHOICES`: ``aggregator = "krum"`` is
``Krum(m=1)``) and which strategies exist (:data:`STRATEGIES`, some of them aliases that fix a
choice, such as ``fedadam``), and derives everything else from the declarations.

Every mistake raises ``ValueError`` naming the offending parameter: unknown strategy or parameter
(with the valid ones listed), ill-typed or out-of-range value, a parameter that does not apply to
the chosen options (``momentum`` without ``server_opt="avgm"``), or a parameter an alias fixes
(``server_opt`` for ``fedadam``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from fedrl.options import require
from fedserver.strategies import aggregators as agg
from fedserver.strategies import optimisers as opt
from fedserver.strategies import staleness as st
from fedserver.strategies.asynchronous import FedAsync, FedAsyncConfig, FedBuff, FedBuffConfig
from fedserver.strategies.base import Strategy
from fedserver.strategies.params import (
    COMPONENT,
    PARAM,
    Declared,
    Value,
    declared_params,
)
from fedserver.strategies.synchronous import FedAvg, FedAvgConfig


@dataclass(frozen=True, kw_only=True)
class Choice:
    """A name a component parameter accepts, and the class it builds."""

    name: str
    cls: type
    fixed: Mapping[str, Value] = field(default_factory=dict)
    """Parameters this choice settles (public names; not settable with it)."""
    defaults: Mapping[str, Value] = field(default_factory=dict)
    """Defaults that differ from the class's own (public names)."""

    def default(self, d: Declared) -> Value:
        return self.defaults.get(d.name, d.default)


def _choices(*classes: Any) -> tuple[Choice, ...]:
    """Each class (an Aggregator, ServerOptimiser or StalenessFunction) by its ``name``."""
    return tuple(Choice(name=c.name, cls=c) for c in classes)


CHOICES: dict[str, tuple[Choice, ...]] = {
    "aggregator": (
        *_choices(agg.Mean, agg.Median, agg.TrimmedMean),
        Choice(name="krum", cls=agg.Krum, fixed={"m": 1}),
        Choice(name="multikrum", cls=agg.Krum, defaults={"m": None}),
        *_choices(agg.Bulyan, agg.GeometricMedian, agg.CenteredClip),
    ),
    "server_opt": _choices(opt.SGD, opt.AvgM, opt.Adam, opt.Yogi, opt.Adagrad),
    "staleness": _choices(st.ConstantStaleness, st.PolynomialStaleness, st.HingeStaleness),
}
"""The names each component parameter (``Component.name``) accepts, in listing order."""
AGGREGATORS = tuple(c.name for c in CHOICES["aggregator"])
SERVER_OPTIMISERS = tuple(c.name for c in CHOICES["server_opt"])
STALENESS_FUNCTIONS = tuple(c.name for c in CHOICES["staleness"])


@dataclass(frozen=True, kw_only=True)
class Entry:
    """One parameter as a strategy's configuration class exposes it."""

    name: str
    help: str
    declared: Declared | None = None
    """The declaration (None: the parameter that picks a component)."""
    component: str | None = None
    """The component parameter this one picks (``declared`` None) or configures."""
    applies: tuple[str, ...] = ()
    """For a component's parameter: the choices that have it."""

    def parse(self, raw: object) -> Value:
        if self.declared is not None:
            return self.declared.parse(raw)
        names = tuple(c.name for c in CHOICES[self.component or ""])
        text = raw.strip().lower() if isinstance(raw, str) else None
        require(
            text in names, f"parameter {self.name!r}", f"must be one of {', '.join(names)}", raw
        )
        return text


def _config_entries(config: type) -> dict[str, Entry]:
    """Every parameter of a strategy configuration class, in field order."""
    entries: dict[str, Entry] = {}
    for f in dataclasses.fields(config):
        if PARAM in f.metadata:
            (d,) = [d for d in declared_params(config) if d.field == f.name]
            entries[d.name] = Entry(name=d.name, help=d.param.help, declared=d)
        elif COMPONENT in f.metadata:
            comp = f.metadata[COMPONENT]
            entries[comp.name] = Entry(name=comp.name, help=comp.help, component=comp.name)
            for choice in CHOICES[comp.name]:
                for d in declared_params(choice.cls):
                    if d.name in choice.fixed:
                        continue
                    known = entries.get(d.name)
                    applies = (*known.applies, choice.name) if known else (choice.name,)
                    entries[d.name] = Entry(
                        name=d.name,
                        help=d.param.help,
                        declared=known.declared if known else d,
                        component=comp.name,
                        applies=applies,
                    )
    return entries


def _default_choices(config: type) -> dict[str, str]:
    """The choice each component of ``config`` defaults to (its default factory's class)."""
    out = {}
    for f in dataclasses.fields(config):
        if COMPONENT in f.metadata:
            factory: Callable[[], Any] = f.default_factory  # type: ignore[assignment]
            out[f.metadata[COMPONENT].name] = str(factory().name)
    return out


def _choice(component: str, name: str) -> Choice:
    return next(c for c in CHOICES[component] if c.name == name)


def _text(value: Value) -> str:
    return "none" if value is None else repr(value)


@dataclass(frozen=True, kw_only=True)
class StrategySpec:
    """A registered name: the strategy it builds, and the values it fixes or defaults."""

    name: str
    summary: str
    strategy: Callable[[Any], Strategy]
    config: type
    fixed: Mapping[str, Value] = field(default_factory=dict)
    """Parameters this name settles (public names), e.g. ``server_opt="adam"``."""
    defaults: Mapping[str, Value] = field(default_factory=dict)
    """Defaults that differ from the declared ones (public names)."""

    @property
    def entries(self) -> dict[str, Entry]:
        """The parameters this name takes: the configuration's, minus what it fixes."""
        out = {}
        for name, entry in _config_entries(self.config).items():
            fixed = self.fixed.get(entry.component or "") if entry.declared else None
            if name in self.fixed or (fixed is not None and fixed not in entry.applies):
                continue
            out[name] = entry
        return out

    def chosen(self, values: Mapping[str, Value]) -> dict[str, str]:
        """The choice of every component, given resolved parameter ``values``."""
        defaults = _default_choices(self.config)
        return {comp: str(values.get(comp, default)) for comp, default in defaults.items()}

    def shown_default(self, entry: Entry) -> str:
        """The default of ``entry`` for this name, as text (per choice where they differ)."""
        if entry.name in self.defaults:
            return _text(self.defaults[entry.name])
        if entry.declared is None:
            return _text(self.chosen(self.fixed)[entry.component or ""])
        if entry.component is None:
            return _text(entry.declared.default)
        fixed = self.fixed.get(entry.component)
        names = (str(fixed),) if fixed is not None else entry.applies
        by_value: dict[str, list[str]] = {}
        for name in names:
            choice = _choice(entry.component, name)
            (d,) = [d for d in declared_params(choice.cls) if d.name == entry.name]
            by_value.setdefault(_text(choice.default(d)), []).append(name)
        first = self.chosen(self.fixed)[entry.component]
        main = next((v for v, ns in by_value.items() if first in ns), next(iter(by_value)))
        others = [f"{'|'.join(ns)}: {v}" for v, ns in by_value.items() if v != main]
        return main + (f" ({'; '.join(others)})" if others else "")

    def _conditional(self, entry: Entry) -> bool:
        """Whether ``entry`` applies to some but not all choices this name leaves open."""
        component = entry.component or ""
        return component not in self.fixed and len(entry.applies) < len(CHOICES[component])

    def describe(self) -> str:
        """One line: summary, fixed values, then every parameter with its default."""
        shown = []
        for entry in self.entries.values():
            text = f"{entry.name}={self.shown_default(entry)}"
            if entry.declared is None:
                text += f" ({'|'.join(c.name for c in CHOICES[entry.component or ''])})"
            elif entry.component is not None and self._conditional(entry):
                text += f" [if {entry.component}={'|'.join(entry.applies)}]"
            shown.append(text)
        fixed = "".join(f" {k}={v!r} fixed;" for k, v in self.fixed.items())
        return f"{self.summary};{fixed} params: {', '.join(shown)}"

    def resolve(self, params: Mapping[str, object]) -> dict[str, Value]:
        """Every value ``params`` (TOML values or CLI strings) set or this name fixes or
        defaults, by public name; ``ValueError`` naming the parameter at the first mistake."""
        entries = self.entries
        given: dict[str, Value] = {}
        for key, raw in params.items():
            if key in self.fixed:
                raise ValueError(
                    f"parameter {key!r} is fixed to {self.fixed[key]!r} by strategy "
                    f"{self.name!r}; use strategy 'fedavg' to choose it"
                )
            if key not in entries:
                raise ValueError(
                    f"unknown parameter {key!r} for strategy {self.name!r}; "
                    f"valid parameters: {', '.join(entries)}"
                )
            given[key] = entries[key].parse(raw)
        values = {**self.defaults, **self.fixed, **given}
        chosen = self.chosen(values)
        for key in given:
            entry = entries[key]
            if entry.declared is not None and entry.component is not None:
                now = chosen[entry.component]
                if now not in entry.applies:
                    raise ValueError(
                        f"parameter {key!r} applies only when {entry.component} is "
                        f"{' or '.join(entry.applies)} ({entry.component} is {now!r})"
                    )
        return values

    def build(self, values: Mapping[str, Value]) -> Strategy:
        """The strategy resolved ``values`` describe (the constructors check the combination)."""
        chosen = self.chosen(values)
        kwargs: dict[str, Any] = {}
        for f in dataclasses.fields(self.config):
            if COMPONENT in f.metadata:
                choice = _choice(f.metadata[COMPONENT].name, chosen[f.metadata[COMPONENT].name])
                settings = {**choice.defaults, **values, **choice.fixed}
                kwargs[f.name] = choice.cls(
                    **{
                        d.field: settings[d.name]
                        for d in declared_params(choice.cls)
                        if d.name in settings
                    }
                )
        for d in declared_params(self.config):
            if d.name in values:
                kwargs[d.field] = values[d.name]
        return self.strategy(self.config(**kwargs))


def _fedavg(name: str, summary: str, **fixed: Value) -> StrategySpec:
    return StrategySpec(
        name=name, summary=summary, strategy=FedAvg, config=FedAvgConfig, fixed=fixed
    )


_SPECS: tuple[StrategySpec, ...] = (
    _fedavg("fedavg",
            "synchronous rounds: aggregator over the round's deltas, then server optimiser"),
    _fedavg("fedavgm", "FedAvg with server momentum (Hsu et al. 2019)", server_opt="avgm"),
    _fedavg("fedadam", "FedAvg with server Adam (Reddi et al. 2021)", server_opt="adam"),
    _fedavg("fedyogi", "FedAvg with server Yogi (Reddi et al. 2021)", server_opt="yogi"),
    _fedavg("fedadagrad", "FedAvg with server Adagrad (Reddi 2021)", server_opt="adagrad"),
    StrategySpec(
        name="fedprox",
        summary="FedAvg announcing FedProx's proximal_mu to clients (Li et al. 2020)",
        strategy=FedAvg,
        config=FedAvgConfig,
        defaults={"proximal_mu": 0.01},
    ),
    _fedavg("median", "synchronous coordinate-wise median", aggregator="median"),
    _fedavg("trimmed_mean", "synchronous coordinate-wise trimmed mean (Yin et al. 2018)",
            aggregator="trimmed_mean"),
    _fedavg("krum", "synchronous Krum (Blanchard et al. 2017)", aggregator="krum"),
    _fedavg("multikrum", "synchronous Multi-Krum", aggregator="multikrum"),
    _fedavg("bulyan", "synchronous Bulyan (El Mhamdi et al. 2018)", aggregator="bulyan"),
    _fedavg("geomed", "synchronous geometric median, RFA (Pillutla et al. 2022); unweighted",
            aggregator="geomed"),
    _fedavg("centered_clip", "synchronous centered clipping (Karimireddy et al. 2021)",
            aggregator="centered_clip"),
    StrategySpec(
        name="fedasync",
        summary="asynchronous: each update's model mixed in with weight alpha * s(staleness)",
        strategy=FedAsync,
        config=FedAsyncConfig,
    ),
    StrategySpec(
        name="fedbuff",
        summary="asynchronous: aggregate buffer_size staleness-scaled deltas, then server step",
        strategy=FedBuff,
        config=FedBuffConfig,
    ),
)  # fmt: skip
STRATEGIES: dict[str, StrategySpec] = {spec.name: spec for spec in _SPECS}


def _lookup(name: str) -> StrategySpec:
    spec = STRATEGIES.get(name.strip().lower())
    if spec is None:
        raise ValueError(f"unknown strategy {name!r}; valid strategies: {', '.join(STRATEGIES)}")
    return spec


def make_strategy(name: str, params: Mapping[str, object] | None = None) -> Strategy:
    """Build the strategy registered as ``name`` from TOML values or CLI strings.

    Raises:
        ValueError: unknown name or parameter, or a value that is ill-typed, out of range, not
            applicable to the chosen options, or inconsistent with another (e.g. a FedBuff
            ``buffer_size`` too small for its robust aggregator). The message names the parameter.
    """
    spec = _lookup(name)
    values = spec.resolve(params or {})
    try:
        return spec.build(values)
    except ValueError as error:
        raise ValueError(f"strategy {spec.name!r}: {error}") from error


def describe_strategies() -> dict[str, str]:
    """Strategy name -> one line: what it does, its parameters and their defaults."""
    return {name: spec.describe() for name, spec in STRATEGIES.items()}


def parameter_help() -> dict[str, str]:
    """Every parameter name of every strategy -> what it means (its declared help)."""
    out: dict[str, str] = {}
    for spec in STRATEGIES.values():
        for name, entry in _config_entries(spec.config).items():
            out.setdefault(name, entry.help)
    return out
