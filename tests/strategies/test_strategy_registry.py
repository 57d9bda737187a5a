"""Building strategies by name from TOML values and CLI strings; every error names its cause."""

from __future__ import annotations

import numpy as np
import pytest

from fedserver.strategies import (
    SGD,
    Adagrad,
    Adam,
    AvgM,
    Bulyan,
    CenteredClip,
    ClientUpdate,
    FedAsync,
    FedAvg,
    FedBuff,
    GeometricMedian,
    HingeStaleness,
    Krum,
    Mean,
    Median,
    PolynomialStaleness,
    TrimmedMean,
    Weights,
    Yogi,
    describe_strategies,
    make_strategy,
    parameter_help,
)
from fedserver.strategies.synchronous import PseudoGradientStrategy

REQUIRED = {
    "fedavg", "fedavgm", "fedadam", "fedyogi", "fedadagrad", "fedprox", "median",
    "trimmed_mean", "krum", "multikrum", "bulyan", "geomed", "fedasync", "fedbuff",
}  # fmt: skip


def composed(name: str, params: dict[str, object] | None = None) -> PseudoGradientStrategy:
    strategy = make_strategy(name, params or {})
    assert isinstance(strategy, PseudoGradientStrategy)
    return strategy


def test_every_name_is_described_on_one_line_and_builds_with_defaults() -> None:
    described = describe_strategies()
    assert set(described) >= REQUIRED
    for name, line in described.items():
        assert "\n" not in line and line
        assert make_strategy(name, {}).name in {"fedavg", "fedasync", "fedbuff"}


def test_fedavg_defaults_are_the_paper() -> None:
    strategy = composed("fedavg")
    assert isinstance(strategy, FedAvg)
    assert strategy.aggregator == Mean(weighted=False)
    assert strategy.optimiser == SGD(lr=1.0)
    assert strategy.client_config() == {}


def test_cli_strings_parse() -> None:
    strategy = composed("fedavg", {"weighted": "true", "server_lr": "0.5", "proximal_mu": "1e-2"})
    assert strategy.aggregator == Mean(weighted=True)
    assert strategy.optimiser == SGD(lr=0.5)
    assert strategy.client_config() == {"proximal_mu": 0.01}


def test_toml_values_parse() -> None:
    strategy = composed("fedavg", {"aggregator": "multikrum", "f": 2, "m": 3, "server_lr": 1})
    assert strategy.aggregator == Krum(f=2, m=3)


@pytest.mark.parametrize(
    ("name", "params", "optimiser"),
    [
        ("fedavgm", {}, AvgM(lr=1.0, momentum=0.9)),
        ("fedavgm", {"momentum": "0.5"}, AvgM(momentum=0.5)),
        ("fedadam", {}, Adam(lr=0.01, beta1=0.9, beta2=0.99, tau=1e-3)),
        ("fedadam", {"server_lr": "0.1", "beta1": "0", "tau": "1e-9"},
         Adam(lr=0.1, beta1=0.0, tau=1e-9)),
        ("fedyogi", {"beta2": 0.9}, Yogi(beta2=0.9)),
        ("fedadagrad", {}, Adagrad(lr=0.01, beta1=0.0, tau=1e-3)),
        ("fedavg", {"server_opt": "yogi"}, Yogi()),
    ],
)  # fmt: skip
def test_optimiser_aliases(name: str, params: dict[str, object], optimiser: object) -> None:
    assert composed(name, params).optimiser == optimiser


@pytest.mark.parametrize(
    ("name", "params", "aggregator"),
    [
        ("median", {}, Median()),
        ("trimmed_mean", {"beta": "0.2"}, TrimmedMean(beta=0.2)),
        ("krum", {"f": "2"}, Krum(f=2, m=1)),
        ("multikrum", {}, Krum(f=1, m=None)),
        ("multikrum", {"m": "none"}, Krum(f=1, m=None)),
        ("bulyan", {"f": 0}, Bulyan(f=0)),
        ("geomed", {"geomed_iters": "7"}, GeometricMedian(max_iter=7)),
        ("centered_clip", {"clip_tau": "0.5"}, CenteredClip(tau=0.5)),
        ("fedavg", {"aggregator": "centered_clip", "clip_iters": 1}, CenteredClip(iters=1)),
    ],
)  # fmt: skip
def test_aggregator_aliases(name: str, params: dict[str, object], aggregator: object) -> None:
    assert composed(name, params).aggregator == aggregator


@pytest.mark.parametrize(
    ("name", "params"),
    [
        ("geomed", {"weighted": "true"}),
        ("fedavg", {"aggregator": "geomed", "weighted": True}),
        ("fedbuff", {"aggregator": "geomed", "weighted": "yes", "buffer_size": "3"}),
    ],
)
def test_weighted_geomed_is_refused_saying_why(name: str, params: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=r"weighted must be false for geomed.*half of the weight"):
        make_strategy(name, params)


def test_fedprox_announces_mu() -> None:
    assert make_strategy("fedprox", {}).client_config() == {"proximal_mu": 0.01}
    assert make_strategy("fedprox", {"proximal_mu": "0.5"}).client_config() == {"proximal_mu": 0.5}


def test_fedasync_from_params() -> None:
    strategy = make_strategy(
        "fedasync", {"alpha": "0.9", "staleness": "hinge", "a": "2", "b": "1", "max_staleness": 5}
    )
    assert isinstance(strategy, FedAsync)
    assert strategy.config.alpha == 0.9
    assert strategy.config.staleness == HingeStaleness(a=2.0, b=1)
    assert strategy.max_staleness == 5
    unbounded = make_strategy("fedasync", {"max_staleness": "none"})
    assert unbounded.max_staleness is None


def test_fedbuff_from_params() -> None:
    strategy = make_strategy(
        "fedbuff",
        {"buffer_size": "7", "aggregator": "bulyan", "f": "1", "server_lr": "0.3", "a": "1"},
    )
    assert isinstance(strategy, FedBuff)
    assert strategy.buffer_size == 7
    assert strategy.aggregator == Bulyan(f=1)
    assert strategy.optimiser == SGD(lr=0.3)
    assert strategy.staleness == PolynomialStaleness(a=1.0)


def test_registry_strategy_computes() -> None:
    # Prepare
    strategy = make_strategy("median", {})
    zero: Weights = [np.zeros(1)]
    updates = [
        ClientUpdate(
            client_id=str(v), weights=[np.array([v])], delta=[np.array([v])], num_samples=1
        )
        for v in (1.0, 2.0, 50.0)
    ]

    # Execute / Assert
    np.testing.assert_allclose(strategy.aggregate(zero, updates)[0], np.array([2.0]))


def test_name_is_case_insensitive() -> None:
    assert isinstance(make_strategy(" FedAvg ", {}), FedAvg)


# --- errors ---------------------------------------------------------------------------------


def test_unknown_strategy_lists_valid_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown strategy 'fedsgd'.*fedavg.*fedbuff"):
        make_strategy("fedsgd", {})


def test_unknown_parameter_lists_valid_ones() -> None:
    with pytest.raises(
        ValueError, match=r"unknown parameter 'lr' for strategy 'fedavg'.*server_lr"
    ):
        make_strategy("fedavg", {"lr": 0.1})
    with pytest.raises(ValueError, match="unknown parameter 'f' for strategy 'median'"):
        make_strategy("median", {"f": 1})


def test_alias_fixed_parameter() -> None:
    with pytest.raises(ValueError, match=r"'server_opt' is fixed to 'adam' by strategy 'fedadam'"):
        make_strategy("fedadam", {"server_opt": "sgd"})


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"f": "two", "aggregator": "krum"}, r"'f' must be an integer, got 'two'"),
        ({"f": 2.5, "aggregator": "krum"}, r"'f' must be an integer, got 2.5"),
        ({"f": True, "aggregator": "krum"}, r"'f' must be an integer"),
        ({"f": -1, "aggregator": "krum"}, r"'f' must be in \[0, inf\]"),
        ({"weighted": "maybe"}, r"'weighted' must be a boolean"),
        ({"weighted": 1}, r"'weighted' must be a boolean"),
        ({"server_lr": "0"}, r"'server_lr' must be in \(0, inf\]"),
        ({"server_lr": "nan"}, r"'server_lr' must be a finite number"),
        ({"server_lr": [1]}, r"'server_lr' must be a finite number"),
        ({"aggregator": "mode"}, r"'aggregator' must be one of mean, median"),
        ({"aggregator": "trimmed_mean", "beta": 0.5}, r"'beta' must be in \[0, 0.5\)"),
        ({"server_opt": "avgm", "momentum": 1.0}, r"'momentum' must be in \[0, 1\)"),
        ({"m": 2}, r"'m' applies only when aggregator is multikrum \(aggregator is 'mean'\)"),
        ({"momentum": 0.5}, r"'momentum' applies only when server_opt is avgm"),
        ({"tau": 0.1, "server_opt": "avgm"}, r"'tau' applies only when server_opt is adam"),
    ],
)
def test_bad_values_name_the_parameter(params: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_strategy("fedavg", params)


def test_bad_async_values() -> None:
    with pytest.raises(ValueError, match=r"'alpha' must be in \(0, 1\]"):
        make_strategy("fedasync", {"alpha": 0})
    with pytest.raises(ValueError, match=r"'b' applies only when staleness is hinge"):
        make_strategy("fedasync", {"b": 3})
    with pytest.raises(ValueError, match=r"'max_staleness' must be an integer or none"):
        make_strategy("fedbuff", {"max_staleness": "never"})
    with pytest.raises(ValueError, match=r"'max_staleness' must be in \[0, inf\] or none"):
        make_strategy("fedbuff", {"max_staleness": -1})


def test_cross_parameter_error_names_buffer_size() -> None:
    with pytest.raises(ValueError, match=r"strategy 'fedbuff': buffer_size=5 is too small"):
        make_strategy("fedbuff", {"buffer_size": 5, "aggregator": "krum", "f": 2})


def test_listing_shows_each_default_where_it_is_declared() -> None:
    described = describe_strategies()
    assert "buffer_size=10" in described["fedbuff"]
    assert "f=1 [if aggregator=krum|multikrum|bulyan]" in described["fedbuff"]
    assert "proximal_mu=0.01" in described["fedprox"]
    assert "proximal_mu=0.0" in described["fedavg"]
    # the server learning rate defaults differ per optimiser: the listing says so
    assert "server_lr=1.0 (adam|yogi|adagrad: 0.01)" in described["fedavg"]
    assert "server_lr=0.01," in described["fedadam"] and "momentum" not in described["fedadam"]
    assert "m=none [if aggregator=multikrum]" in described["fedavg"]
    assert "aggregator='mean' (mean|median|trimmed_mean|krum|multikrum|" in described["fedavg"]
    # the listing's defaults are the constructors' own
    assert make_strategy("fedadam", {}).optimiser == Adam()  # type: ignore[attr-defined]
    assert Adam().lr == 0.01 and SGD().lr == 1.0


def test_every_parameter_has_help() -> None:
    helps = parameter_help()
    for spec in describe_strategies().values():
        for text in spec.split("params: ", 1)[1].split(", "):
            name = text.split("=", 1)[0]
            if name.isidentifier():
                assert helps[name], name
    assert "trimmed" in helps["beta"] and "FedProx" in helps["proximal_mu"]
