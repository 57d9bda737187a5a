r"""Aggregation math for federated learning, as pure numpy functions and composable strategies.

Nothing here knows about gRPC, protobuf or torch. Weights are ``list[np.ndarray]`` in the global
model's tensor order; a client's *delta* is its weights minus the global weights it started from.
A batch is ``deltas: Sequence[Weights]`` (n clients). Every function returns new arrays in the
deltas' dtype and never modifies its inputs.

Update hygiene (the server applies both to every update, whatever the strategy): ``is_finite(w)``
(updates with NaN/Inf are rejected) and ``clip_update_norm(delta, C)``, ``delta * min(1, C /
||delta||)`` with ``||.||`` the L2 norm over all tensors together (``tensors``).

Where things are (each module's docstring has its formulas):

* ``aggregate``: the aggregation rules as pure functions (mean, median, trimmed mean, Krum,
  Bulyan, geometric median, centered clipping), a batch of deltas in, a pseudo-gradient out;
* ``aggregators``: the same rules bound to their parameters (``Mean``, ``Krum``, ...), what a
  strategy holds;
* ``optimisers``: server optimisers applying a pseudo-gradient (SGD, AvgM, Adam, Yogi, Adagrad);
* ``staleness``: how much a stale update still counts, ``s(t)``;
* ``synchronous`` (``FedAvg``) and ``asynchronous`` (``FedAsync``, ``FedBuff``): the strategies;
* ``params``: how a parameter is declared, once, on the field it sets; ``registry``: strategies
  by name (``make_strategy(name, params)``, ``describe_strategies()``), derived from those
  declarations.

FedProx is any strategy with ``proximal_mu > 0``: ``client_config()`` announces
``{"proximal_mu": mu}`` and the client's learner adds ``(mu/2) ||w - w_global||^2`` to its loss
(Li et al. 2020).

References: McMahan et al., AISTATS 2017; Li et al., MLSys 2020 (FedProx); Hsu et al., 2019
(FedAvgM); Reddi et al., ICLR 2021 (FedAdam/FedYogi/FedAdagrad); Xie et al., 2019 (FedAsync);
Nguyen et al., AISTATS 2022 (FedBuff); Yin et al., ICML 2018 (median, trimmed mean); Blanchard
et al., NeurIPS 2017 (Krum); El Mhamdi et al., ICML 2018 (Bulyan); Pillutla et al., IEEE TSP 2022
(RFA); Karimireddy et al., ICML 2021 (centered clipping).
"""

from fedserver.strategies.aggregate import (
    bulyan,
    bulyan_select,
    centered_clip,
    coordinate_median,
    fedavg,
    geometric_median,
    geometric_median_coefficients,
    krum,
    krum_select,
    normalise_weights,
    trim_count,
    trimmed_mean,
)
from fedserver.strategies.aggregators import (
    Aggregator,
    Bulyan,
    CenteredClip,
    GeometricMedian,
    Krum,
    Mean,
    Median,
    TrimmedMean,
)
from fedserver.strategies.asynchronous import (
    FedAsync,
    FedAsyncConfig,
    FedBuff,
    FedBuffConfig,
    mix,
    mixing_weight,
)
from fedserver.strategies.base import AggregationError, ClientUpdate, Strategy, Weights
from fedserver.strategies.optimisers import SGD, Adagrad, Adam, AvgM, ServerOptimiser, Yogi
from fedserver.strategies.registry import (
    describe_strategies,
    make_strategy,
    parameter_help,
)
from fedserver.strategies.staleness import (
    ConstantStaleness,
    HingeStaleness,
    PolynomialStaleness,
    StalenessFunction,
    constant_staleness,
    hinge_staleness,
    polynomial_staleness,
)
from fedserver.strategies.streaming import RunningMean
from fedserver.strategies.synchronous import FedAvg, FedAvgConfig, PseudoGradientStrategy
from fedserver.strategies.tensors import clip_update_norm, global_norm, is_finite

__all__ = [
    "SGD",
    "Adagrad",
    "Adam",
    "AggregationError",
    "Aggregator",
    "AvgM",
    "Bulyan",
    "CenteredClip",
    "ClientUpdate",
    "ConstantStaleness",
    "FedAsync",
    "FedAsyncConfig",
    "FedAvg",
    "FedAvgConfig",
    "FedBuff",
    "FedBuffConfig",
    "GeometricMedian",
    "HingeStaleness",
    "Krum",
    "Mean",
    "Median",
    "PolynomialStaleness",
    "PseudoGradientStrategy",
    "RunningMean",
    "ServerOptimiser",
    "StalenessFunction",
    "Strategy",
    "TrimmedMean",
    "Weights",
    "Yogi",
    "bulyan",
    "bulyan_select",
    "centered_clip",
    "clip_update_norm",
    "constant_staleness",
    "coordinate_median",
    "describe_strategies",
    "fedavg",
    "geometric_median",
    "geometric_median_coefficients",
    "global_norm",
    "hinge_staleness",
    "is_finite",
    "krum",
    "krum_select",
    "make_strategy",
    "mix",
    "mixing_weight",
    "normalise_weights",
    "parameter_help",
    "polynomial_staleness",
    "trim_count",
    "trimmed_mean",
]
