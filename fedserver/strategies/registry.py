"""Strategies by name, for the server's CLI flags and TOML files.

``make_strategy("fedbuff", {"buffer_size": "8", "aggregator": "median"})`` builds a strategy from
a name and parameters given either as real values (TOML) or as ``key=value`` strings (CLI):
``"0.1"``, ``"true"``, ``"3"`` and ``"none"`` parse; ``"3.5"`` for an integer does not.
``describe_strategies()`` lists every name with a one-line description of its parameters.

Every mistake raises ``ValueError`` naming the offending parameter: unknown strategy or parameter
(with the valid ones listed), ill-typed or out-of-range value, a parameter that does not apply to
the chosen options (``momentum`` without ``server_opt="avgm"``), or a parameter an alias fixes
(``server_opt`` for ``fedadam``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal

from fedserver.strategies import optimisers as opt
from fedserver.strategies import rules
from fedserver.strategies import staleness as st
from fedserver.strategies.asynchronous import (
    DEFAULT_MAX_STALENESS,
    FedAsync,
    FedAsyncConfig,
    FedBuff,
    FedBuffConfig,
)
from fedserver.strategies.base import Strategy
from fedserver.strategies.synchronous import FedAvg, FedAvgConfig

Value = bool | int | float | str | None

AGGREGATORS: tuple[str, ...] = ("mean", "median", "trimmed_mean", "krum", "multikrum")
AGGREGATORS += ("bulyan", "geomed", "centered_clip")
SERVER_OPTIMISERS = ("sgd", "avgm", "adam", "yogi", "adagrad")
STALENESS_FUNCTIONS = ("constant", "polynomial", "hinge")

_TRUE = frozenset({"true", "yes", "on", "1"})
_FALSE = frozenset({"false", "no", "off", "0"})

Kind = Literal["bool", "int", "float", "choice"]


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


@dataclass(frozen=True, kw_only=True)
class Param:
    """One configurable parameter: its type, default, valid range and when it applies."""

    name: str
    kind: Kind
    default: Value
    """None with ``default_text``: the chosen class's own default applies."""
    help: str
    choices: tuple[str, ...] = ()
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    nullable: bool = False
    """Accepts None (or the string "none") as a real value."""
    when: tuple[str, tuple[str, ...]] | None = None
    """Applies only when parameter ``when[0]`` has one of the values ``when[1]``."""
    default_text: str | None = None

    def describe(self) -> str:
        """``name=default`` with choices and applicability, for one-line listings."""
        text = f"{self.name}={self.default_text or repr(self.default)}"
        if self.choices:
            text += f" ({'|'.join(self.choices)})"
        if self.when:
            text += f" [if {self.when[0]}={'|'.join(self.when[1])}]"
        return text

    def parse(self, raw: object) -> Value:
        """The value ``raw`` stands for, or ``ValueError`` naming this parameter."""
        if self.nullable and (
            raw is None or (isinstance(raw, str) and raw.strip().lower() == "none")
        ):
            return None
        value: Value
        if self.kind == "bool":
            value, expected = _as_bool(raw), "a boolean (true/false)"
        elif self.kind == "int":
            value, expected = _as_int(raw), "an integer"
        elif self.kind == "float":
            value, expected = _as_float(raw), "a finite number"
        else:
            text = raw.strip().lower() if isinstance(raw, str) else None
            value = text if text in self.choices else None
            expected = f"one of {', '.join(self.choices)}"
        if value is None:
            raise ValueError(self._bad(raw, expected + (" or none" if self.nullable else "")))
        if isinstance(value, int | float) and not isinstance(value, bool):
            self._check_range(float(value))
        return value

    def _check_range(self, value: float) -> None:
        below = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        above = self.high is not None and (
            value >= self.high if self.high_open else value > self.high
        )
        if below or above:
            lo = "(" if self.low_open else "["
            hi = ")" if self.high_open else "]"
            low = "-inf" if self.low is None else f"{self.low:g}"
            high = "inf" if self.high is None else f"{self.high:g}"
            extra = " or none" if self.nullable else ""
            raise ValueError(self._bad(value, f"in {lo}{low}, {high}{hi}{extra}"))

    def _bad(self, raw: object, expected: str) -> str:
        return f"parameter {self.name!r} must be {expected}, got {raw!r}"


_ROBUST_F = ("krum", "multikrum", "bulyan")
_ADAPTIVE = ("adam", "yogi", "adagrad")

PARAMS: dict[str, Param] = {
    p.name: p
    for p in (
        Param(name="aggregator", kind="choice", default="mean", choices=AGGREGATORS,
              help="rule that turns a batch of deltas into one pseudo-gradient"),
        Param(name="weighted", kind="bool", default=False, when=("aggregator", ("mean", "geomed")),
              help="weight each update by its num_samples (false: uniform, as in the paper)"),
        Param(name="f", kind="int", default=1, low=0, when=("aggregator", _ROBUST_F),
              help="faulty updates tolerated (krum: n > 2f+2, bulyan: n >= 4f+3)"),
        Param(name="m", kind="int", default=None, default_text="none", low=1, nullable=True,
              when=("aggregator", ("multikrum",)),
              help="updates multi-krum averages (none: n - f)"),
        Param(name="beta", kind="float", default=0.1, low=0.0, high=0.5, high_open=True,
              when=("aggregator", ("trimmed_mean",)),
              help="fraction trimmed from each end of every coordinate"),
        Param(name="clip_tau", kind="float", default=1.0, low=0.0, low_open=True,
              when=("aggregator", ("centered_clip",)),
              help="centered-clipping radius (units of update L2 norm)"),
        Param(name="clip_iters", kind="int", default=3, low=1,
              when=("aggregator", ("centered_clip",)), help="centered-clipping iterations"),
        Param(name="geomed_eps", kind="float", default=1e-6, low=0.0, low_open=True,
              when=("aggregator", ("geomed",)), help="Weiszfeld smoothing nu"),
        Param(name="geomed_iters", kind="int", default=100, low=1,
              when=("aggregator", ("geomed",)), help="Weiszfeld iterations at most"),
        Param(name="server_opt", kind="choice", default="sgd", choices=SERVER_OPTIMISERS,
              help="server optimiser applied to the pseudo-gradient"),
        Param(name="server_lr", kind="float", default=None, low=0.0, low_open=True,
              default_text="1.0 (adam|yogi|adagrad: 0.01)", help="server learning rate eta"),
        Param(name="momentum", kind="float", default=0.9, low=0.0, high=1.0, high_open=True,
              when=("server_opt", ("avgm",)), help="FedAvgM server momentum"),
        Param(name="beta1", kind="float", default=None, default_text="0.9 (adagrad: 0.0)",
              low=0.0, high=1.0, high_open=True, when=("server_opt", _ADAPTIVE),
              help="first-moment decay"),
        Param(name="beta2", kind="float", default=0.99, low=0.0, high=1.0, high_open=True,
              when=("server_opt", ("adam", "yogi")), help="second-moment decay"),
        Param(name="tau", kind="float", default=1e-3, low=0.0, low_open=True,
              when=("server_opt", _ADAPTIVE), help="adaptivity floor"),
        Param(name="proximal_mu", kind="float", default=0.0, low=0.0,
              help="FedProx mu announced to clients (0: no proximal term)"),
        Param(name="alpha", kind="float", default=0.6, low=0.0, high=1.0, low_open=True,
              help="FedAsync base mixing weight"),
        Param(name="staleness", kind="choice", default="polynomial", choices=STALENESS_FUNCTIONS,
              help="staleness function s(t)"),
        Param(name="a", kind="float", default=None, default_text="0.5 (hinge: 10)", low=0.0,
              low_open=True, when=("staleness", ("polynomial", "hinge")),
              help="staleness decay: (1+t)^-a, or hinge slope"),
        Param(name="b", kind="int", default=4, low=0, when=("staleness", ("hinge",)),
              help="hinge: versions tolerated at full weight"),
        Param(name="buffer_size", kind="int", default=10, low=1,
              help="updates per FedBuff aggregation"),
        Param(name="max_staleness", kind="int", default=DEFAULT_MAX_STALENESS, low=0,
              nullable=True, help="reject updates more versions behind (none: never)"),
    )
}  # fmt: skip


class Values:
    """Resolved parameter values with typed accessors (for the builders)."""

    def __init__(self, values: Mapping[str, Value]) -> None:
        self._values = dict(values)

    def __getitem__(self, name: str) -> Value:
        return self._values[name]

    def text(self, name: str) -> str:
        return str(self._values[name])

    def flag(self, name: str) -> bool:
        return bool(self._values[name])

    def number(self, name: str) -> float:
        value = self.maybe_number(name)
        if value is None:
            raise ValueError(f"parameter {name!r} needs a value")
        return value

    def maybe_number(self, name: str) -> float | None:
        value = self._values[name]
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"parameter {name!r} must be a number, got {value!r}")
        return float(value)

    def integer(self, name: str) -> int:
        value = self.maybe_integer(name)
        if value is None:
            raise ValueError(f"parameter {name!r} needs a value")
        return value

    def maybe_integer(self, name: str) -> int | None:
        value = self._values[name]
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"parameter {name!r} must be an integer, got {value!r}")
        return value


def _given(**values: float | None) -> dict[str, float]:
    """Keyword arguments without the Nones, so the class's own default applies."""
    return {k: v for k, v in values.items() if v is not None}


def build_aggregator(v: Values) -> rules.Aggregator:
    """The aggregator the resolved parameters describe."""
    kind = v.text("aggregator")
    if kind == "mean":
        return rules.Mean(weighted=v.flag("weighted"))
    if kind == "median":
        return rules.Median()
    if kind == "trimmed_mean":
        return rules.TrimmedMean(beta=v.number("beta"))
    if kind == "krum":
        return rules.Krum(f=v.integer("f"), m=1)
    if kind == "multikrum":
        return rules.Krum(f=v.integer("f"), m=v.maybe_integer("m"))
    if kind == "bulyan":
        return rules.Bulyan(f=v.integer("f"))
    if kind == "geomed":
        return rules.GeometricMedian(
            weighted=v.flag("weighted"),
            eps=v.number("geomed_eps"),
            max_iter=v.integer("geomed_iters"),
        )
    return rules.CenteredClip(tau=v.number("clip_tau"), iters=v.integer("clip_iters"))


def build_optimiser(v: Values) -> opt.ServerOptimiser:
    """The server optimiser the resolved parameters describe (None: the class default)."""
    kind, lr = v.text("server_opt"), v.maybe_number("server_lr")
    if kind == "sgd":
        return opt.SGD(**_given(lr=lr))
    if kind == "avgm":
        return opt.AvgM(**_given(lr=lr, momentum=v.maybe_number("momentum")))
    first = _given(lr=lr, beta1=v.maybe_number("beta1"), tau=v.maybe_number("tau"))
    if kind == "adagrad":
        return opt.Adagrad(**first)
    cls = opt.Adam if kind == "adam" else opt.Yogi
    return cls(**first, **_given(beta2=v.maybe_number("beta2")))


def build_staleness(v: Values) -> st.StalenessFunction:
    """The staleness function the resolved parameters describe."""
    kind = v.text("staleness")
    if kind == "constant":
        return st.ConstantStaleness()
    if kind == "polynomial":
        return st.PolynomialStaleness(**_given(a=v.maybe_number("a")))
    return st.HingeStaleness(**_given(a=v.maybe_number("a")), b=v.integer("b"))


def _build_fedavg(v: Values) -> Strategy:
    return FedAvg(
        FedAvgConfig(
            aggregator=build_aggregator(v),
            optimiser=build_optimiser(v),
            proximal_mu=v.number("proximal_mu"),
        )
    )


def _build_fedasync(v: Values) -> Strategy:
    return FedAsync(
        FedAsyncConfig(
            alpha=v.number("alpha"),
            staleness=build_staleness(v),
            max_staleness=v.maybe_integer("max_staleness"),
            proximal_mu=v.number("proximal_mu"),
        )
    )


def _build_fedbuff(v: Values) -> Strategy:
    return FedBuff(
        FedBuffConfig(
            buffer_size=v.integer("buffer_size"),
            aggregator=build_aggregator(v),
            optimiser=build_optimiser(v),
            staleness=build_staleness(v),
            max_staleness=v.maybe_integer("max_staleness"),
            proximal_mu=v.number("proximal_mu"),
        )
    )


_AGGREGATOR_PARAMS: tuple[str, ...] = (
    "aggregator",
    "weighted",
    "f",
    "m",
    "beta",
    "clip_tau",
    "clip_iters",
)
_AGGREGATOR_PARAMS += ("geomed_eps", "geomed_iters")
_OPTIMISER_PARAMS = ("server_opt", "server_lr", "momentum", "beta1", "beta2", "tau")
_SYNC_PARAMS = (*_AGGREGATOR_PARAMS, *_OPTIMISER_PARAMS, "proximal_mu")
_STALENESS_PARAMS = ("staleness", "a", "b", "max_staleness")


@dataclass(frozen=True, kw_only=True)
class StrategySpec:
    """A registered name: which parameters it takes, which it fixes, and how it is built."""

    name: str
    summary: str
    params: tuple[str, ...]
    build: Callable[[Values], Strategy]
    fixed: Mapping[str, Value] = field(default_factory=dict)
    defaults: Mapping[str, Value] = field(default_factory=dict)
    """Defaults that differ from the parameter's own."""
    default_texts: Mapping[str, str] = field(default_factory=dict)
    """How to show context-dependent defaults that the fixed values settle."""

    def default(self, name: str) -> Value:
        return self.defaults[name] if name in self.defaults else PARAMS[name].default

    def param(self, name: str) -> Param:
        """Parameter ``name`` as this strategy presents it (its defaults, its fixed values)."""
        param = PARAMS[name]
        if name in self.defaults:
            param = replace(param, default=self.defaults[name], default_text=None)
        if name in self.default_texts:
            param = replace(param, default_text=self.default_texts[name])
        if param.when is not None and param.when[0] in self.fixed:
            param = replace(param, when=None)
        return param

    def describe(self) -> str:
        """One line: summary, fixed values, then every parameter with its default."""
        shown = [self.param(name).describe() for name in self.params]
        fixed = "".join(f" {k}={v!r} fixed;" for k, v in self.fixed.items())
        return f"{self.summary};{fixed} params: {', '.join(shown)}"


def _applicable(name: str, fixed: Mapping[str, Value]) -> bool:
    """Whether parameter ``name`` can matter once ``fixed`` values are set."""
    when = PARAMS[name].when
    return name not in fixed and (when is None or when[0] not in fixed or fixed[when[0]] in when[1])


def _sync_alias(name: str, summary: str, **fixed: Value) -> StrategySpec:
    params = tuple(p for p in _SYNC_PARAMS if _applicable(p, fixed))
    texts = {}
    if fixed.get("server_opt") in _ADAPTIVE:
        texts = {"server_lr": "0.01", "beta1": "0.0" if fixed["server_opt"] == "adagrad" else "0.9"}
    elif "server_opt" in fixed:
        texts = {"server_lr": "1.0"}
    return StrategySpec(
        name=name,
        summary=summary,
        params=params,
        build=_build_fedavg,
        fixed=fixed,
        default_texts=texts,
    )


_SPECS: tuple[StrategySpec, ...] = (
    StrategySpec(
        name="fedavg",
        summary="synchronous rounds: aggregator over the round's deltas, then server optimiser",
        params=_SYNC_PARAMS,
        build=_build_fedavg,
    ),
    _sync_alias("fedavgm", "FedAvg with server momentum (Hsu et al. 2019)", server_opt="avgm"),
    _sync_alias("fedadam", "FedAvg with server Adam (Reddi et al. 2021)", server_opt="adam"),
    _sync_alias("fedyogi", "FedAvg with server Yogi (Reddi et al. 2021)", server_opt="yogi"),
    _sync_alias("fedadagrad", "FedAvg with server Adagrad (Reddi 2021)", server_opt="adagrad"),
    StrategySpec(
        name="fedprox",
        summary="FedAvg announcing FedProx's proximal_mu to clients (Li et al. 2020)",
        params=_SYNC_PARAMS,
        build=_build_fedavg,
        defaults={"proximal_mu": 0.01},
    ),
    _sync_alias("median", "synchronous coordinate-wise median", aggregator="median"),
    _sync_alias("trimmed_mean", "synchronous coordinate-wise trimmed mean (Yin et al. 2018)",
                aggregator="trimmed_mean"),
    _sync_alias("krum", "synchronous Krum (Blanchard et al. 2017)", aggregator="krum"),
    _sync_alias("multikrum", "synchronous Multi-Krum", aggregator="multikrum"),
    _sync_alias("bulyan", "synchronous Bulyan (El Mhamdi et al. 2018)", aggregator="bulyan"),
    _sync_alias("geomed", "synchronous geometric median, RFA (Pillutla et al. 2022)",
                aggregator="geomed"),
    _sync_alias(
        "centered_clip", "synchronous centered clipping (Karimireddy et al. 2021)",
        aggregator="centered_clip",
    ),
    StrategySpec(
        name="fedasync",
        summary="asynchronous: each update's model mixed in with weight alpha * s(staleness)",
        params=("alpha", *_STALENESS_PARAMS, "proximal_mu"),
        build=_build_fedasync,
    ),
    StrategySpec(
        name="fedbuff",
        summary="asynchronous: aggregate buffer_size staleness-scaled deltas, then server step",
        params=("buffer_size", *_STALENESS_PARAMS, *_SYNC_PARAMS),
        build=_build_fedbuff,
    ),
)  # fmt: skip
STRATEGIES: dict[str, StrategySpec] = {spec.name: spec for spec in _SPECS}


def _lookup(name: str) -> StrategySpec:
    spec = STRATEGIES.get(name.strip().lower())
    if spec is None:
        raise ValueError(f"unknown strategy {name!r}; valid strategies: {', '.join(STRATEGIES)}")
    return spec


def _resolve(spec: StrategySpec, params: Mapping[str, object]) -> Values:
    given: dict[str, Value] = {}
    for key, raw in params.items():
        if key in spec.fixed:
            raise ValueError(
                f"parameter {key!r} is fixed to {spec.fixed[key]!r} by strategy {spec.name!r}; "
                f"use strategy 'fedavg' to choose it"
            )
        if key not in spec.params:
            raise ValueError(
                f"unknown parameter {key!r} for strategy {spec.name!r}; "
                f"valid parameters: {', '.join(spec.params)}"
            )
        given[key] = PARAMS[key].parse(raw)
    resolved = {name: spec.default(name) for name in spec.params} | dict(spec.fixed) | given
    for key in given:
        when = PARAMS[key].when
        if when is not None and resolved[when[0]] not in when[1]:
            raise ValueError(
                f"parameter {key!r} applies only when {when[0]} is {' or '.join(when[1])} "
                f"({when[0]} is {resolved[when[0]]!r})"
            )
    return Values(resolved)


def make_strategy(name: str, params: Mapping[str, object] | None = None) -> Strategy:
    """Build the strategy registered as ``name`` from TOML values or CLI strings.

    Raises:
        ValueError: unknown name or parameter, or a value that is ill-typed, out of range, not
            applicable to the chosen options, or inconsistent with another (e.g. a FedBuff
            ``buffer_size`` too small for its robust aggregator). The message names the parameter.
    """
    spec = _lookup(name)
    values = _resolve(spec, params or {})
    try:
        return spec.build(values)
    except ValueError as error:
        raise ValueError(f"strategy {spec.name!r}: {error}") from error


def describe_strategies() -> dict[str, str]:
    """Strategy name -> one line: what it does, its parameters and their defaults."""
    return {name: spec.describe() for name, spec in STRATEGIES.items()}


def describe_parameters(name: str) -> dict[str, str]:
    """Parameter -> help text for one strategy (for ``--help``-style listings)."""
    spec = _lookup(name)
    return {p: f"{PARAMS[p].help}; {spec.param(p).describe()}" for p in spec.params}
