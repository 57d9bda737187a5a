r"""Aggregation math for federated learning, as pure numpy functions and composable strategies.

Nothing here knows about gRPC, protobuf or torch. Weights are ``list[np.ndarray]`` in the global
model's tensor order; a client's *delta* is its weights minus the global weights it started from.
A batch is ``deltas: Sequence[Weights]`` (n clients). Every function returns new arrays in the
deltas' dtype and never modifies its inputs.

Update hygiene (the server applies both to every update, whatever the strategy)
------------------------------------------------------------------------------
* ``is_finite(w)``: no NaN/Inf anywhere; updates failing it are rejected.
* ``clip_update_norm(delta, C)``: ``delta * min(1, C / ||delta||)``, with ``||.||`` the L2 norm
  over all tensors together (``global_norm``).

Aggregators: batch of deltas -> pseudo-gradient ``g``
-----------------------------------------------------
``x_i`` is delta i, ``n`` the batch size, ``f`` the number of faulty (Byzantine) updates a rule
tolerates. Batch-dependent preconditions raise ``AggregationError`` (a ``ValueError``) with the
numbers; parameter errors raise ``ValueError``.

* ``fedavg(deltas, weights=None)``: ``g = sum_i p_i x_i`` with ``p_i = 1/n`` (McMahan et al. 2017,
  the seed paper's rule) or ``p_i = w_i / sum w`` (e.g. ``w_i = num_samples``). Blocked in-place
  accumulation keeps it at memory bandwidth: for 100 x 1M float32, about 0.9x (uniform) and
  1.4x (weighted) the time of a bare ``acc += x_i`` loop (``bench/bench_strategies.py``).
* ``coordinate_median(deltas)``: per coordinate, the median; the mean of the two middle values for
  even n. Any ``f < n/2`` faulty values leave every coordinate within the honest values' range
  (Yin et al. 2018).
* ``trimmed_mean(deltas, beta)``: per coordinate, sort, drop ``k = floor(beta n)`` from each end,
  average the other ``n - 2k``. ``0 <= beta < 0.5`` (so ``2k < n``); with ``beta > 0`` the batch
  must be large enough that ``k >= 1``. Tolerates ``f <= k``, with the same range guarantee
  (Yin et al. 2018).
* ``krum(deltas, f, m=1)``: score(i) = sum of squared distances from ``x_i`` to its ``n - f - 2``
  nearest other deltas; Krum returns the best-scored delta, Multi-Krum (``m > 1``; ``None`` means
  ``n - f``) the mean of the ``m`` best. Needs ``n > 2f + 2`` and ``m <= n - f`` (Blanchard et al.
  2017). ``krum_select`` returns the chosen indices.
* ``bulyan(deltas, f)``: select ``theta = n - 2f`` deltas by repeated Krum, then per coordinate
  average the ``theta - 2f`` selected values nearest their median. Needs ``n >= 4f + 3``
  (El Mhamdi et al. 2018). ``bulyan_select`` returns the selection.
* ``geometric_median(deltas, weights=None, eps, max_iter, tol)``: RFA's smoothed geometric median
  ``argmin_v sum_i a_i max(eps, ||v - x_i||)`` by Weiszfeld iterations
  ``v <- sum_i b_i x_i / sum_i b_i``, ``b_i = a_i / max(eps, ||v - x_i||)`` (Pillutla et al. 2022).
  Breakdown point 1/2: with h honest and ``n - h < h`` faulty deltas, ``||v - z|| <= 2 h r /
  (2h - n)`` for ``r`` the honest deltas' largest distance from any point ``z``.
* ``centered_clip(deltas, tau, center=None, iters=3)``: ``v <- v + (1/n) sum_i clip_tau(x_i - v)``
  with ``clip_tau(z) = z min(1, tau/||z||)``, from ``v = center`` (Karimireddy et al. 2021); the
  strategies use the previous aggregate as center. ``||v - center|| <= iters * tau`` always.

Krum, Bulyan, geometric median and centered clipping get every distance from one float64 Gram
matrix of the batch (``||x_i - x_j||^2 = G_ii + G_jj - 2 G_ij``, centred on the coordinate median
to keep rounding small next to far outliers), so iterations cost O(n^2), not O(n d). Building it
is a BLAS ``syrk`` per column block: on a host whose cores are busy, run the server with
``OPENBLAS_NUM_THREADS=1`` (worker threads that wait for a core made it 5-15x slower in our
benchmark). Exact score ties in Krum go to the delta closer to all others, then to the earlier
one.

Server optimisers: ``w_new = w + step(g)`` (Reddi et al. 2021, Algorithm 2; Hsu et al. 2019)
-----------------------------------------------------------------------------------------
``SGD(lr)``: ``w + lr g``. ``AvgM(lr, momentum)``: ``m = momentum m + g; w + lr m``.
``Adam / Yogi / Adagrad(lr, beta1, [beta2], tau)``: ``m = beta1 m + (1 - beta1) g``, then
``v = beta2 v + (1-beta2) g^2`` (Adam), ``v - (1-beta2) g^2 sign(v - g^2)`` (Yogi) or ``v + g^2``
(Adagrad), from ``m = 0, v = tau^2``; ``w + lr m / (sqrt(v) + tau)``. No bias correction.
Their state is part of the strategy's ``state_dict``.

Staleness and asynchronous schedules (Xie et al. 2019; Nguyen et al. 2022)
-------------------------------------------------------------------------
``s(t)`` for an update ``t`` versions behind: ``constant`` 1; ``polynomial`` ``(1 + t)^-a``;
``hinge`` 1 for ``t <= b`` else ``1 / (a (t - b) + 1)``.

* ``FedAsync``: per update, ``a_t = alpha s(t)``, ``w <- (1 - a_t) w + a_t w_client``.
* ``FedBuff``: every ``buffer_size`` updates, ``g = aggregator([s(t_i) x_i])``, then the server
  optimiser (SGD's lr is FedBuff's eta). Robust aggregators work here as in synchronous rounds.
* Both reject updates more than ``max_staleness`` versions behind (``accepts_staleness``).

Strategies and the registry
---------------------------
``FedAvg(FedAvgConfig(aggregator=..., optimiser=..., proximal_mu=...))`` runs synchronous rounds;
``FedAsync(FedAsyncConfig(...))`` and ``FedBuff(FedBuffConfig(...))`` asynchronous ones. FedProx
is any of them with ``proximal_mu > 0``: ``client_config()`` announces ``{"proximal_mu": mu}`` and
the client's learner adds ``(mu/2) ||w - w_global||^2`` to its loss (Li et al. 2020).
``make_strategy(name, params)`` builds any of them from CLI/TOML values and
``describe_strategies()`` lists the names and parameters.

References: McMahan et al., AISTATS 2017; Li et al., MLSys 2020 (FedProx); Hsu et al., 2019
(FedAvgM); Reddi et al., ICLR 2021 (FedAdam/FedYogi/FedAdagrad); Xie et al., 2019 (FedAsync);
Nguyen et al., AISTATS 2022 (FedBuff); Yin et al., ICML 2018 (median, trimmed mean); Blanchard
et al., NeurIPS 2017 (Krum); El Mhamdi et al., ICML 2018 (Bulyan); Pillutla et al., IEEE TSP 2022
(RFA); Karimireddy et al., ICML 2021 (centered clipping).
"""

from fedserver.strategies.aggregators import (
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
    describe_parameters,
    describe_strategies,
    make_strategy,
)
from fedserver.strategies.rules import (
    Aggregator,
    Bulyan,
    CenteredClip,
    GeometricMedian,
    Krum,
    Mean,
    Median,
    TrimmedMean,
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
    "describe_parameters",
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
    "polynomial_staleness",
    "trim_count",
    "trimmed_mean",
]
