"""Aggregation rules against small hand-computed examples, ties and precondition failures."""

from __future__ import annotations

import numpy as np
import pytest

from fedserver.strategies import (
    AggregationError,
    Weights,
    bulyan,
    bulyan_select,
    centered_clip,
    coordinate_median,
    fedavg,
    geometric_median,
    krum,
    krum_select,
    trimmed_mean,
)
from fedserver.strategies.aggregate import _mean_nearest_median


def vec(*values: float) -> Weights:
    """One client's update as a single 1-D float64 tensor."""
    return [np.array(values, dtype=np.float64)]


def scalars(*values: float) -> list[Weights]:
    """A batch of one-coordinate updates."""
    return [vec(v) for v in values]


# --- fedavg -------------------------------------------------------------------------------


def test_fedavg_uniform_two_tensors() -> None:
    # Prepare
    deltas = [
        [np.array([[1.0, 2.0]]), np.array([3.0])],
        [np.array([[3.0, 4.0]]), np.array([5.0])],
    ]

    # Execute
    actual = fedavg(deltas)

    # Assert
    np.testing.assert_array_equal(actual[0], [[2.0, 3.0]])
    np.testing.assert_array_equal(actual[1], [4.0])


def test_fedavg_weighted_by_samples() -> None:
    # Prepare
    deltas = [vec(1.0, 2.0), vec(3.0, 4.0)]

    # Execute
    actual = fedavg(deltas, [1, 3])

    # Assert: 0.25 * [1, 2] + 0.75 * [3, 4]
    np.testing.assert_allclose(actual[0], [2.5, 3.5])


def test_fedavg_keeps_float32_and_leaves_inputs_alone() -> None:
    # Prepare
    deltas = [[np.full(5, 1.0, np.float32)], [np.full(5, 2.0, np.float32)]]
    before = [d[0].copy() for d in deltas]

    # Execute
    uniform = fedavg(deltas)
    weighted = fedavg(deltas, [3.0, 1.0])

    # Assert
    assert uniform[0].dtype == np.float32 and weighted[0].dtype == np.float32
    np.testing.assert_allclose(uniform[0], 1.5)
    np.testing.assert_allclose(weighted[0], 1.25)
    for d, b in zip(deltas, before, strict=True):
        np.testing.assert_array_equal(d[0], b)
    assert uniform[0] is not deltas[0][0]


def test_fedavg_non_contiguous_tensor() -> None:
    # Prepare: a transposed (Fortran-ordered) view
    base = np.arange(6.0).reshape(2, 3)
    deltas = [[base.T], [base.T * 3]]

    # Execute
    actual = fedavg(deltas, [1.0, 1.0])

    # Assert
    np.testing.assert_allclose(actual[0], base.T * 2)


def test_fedavg_weight_errors() -> None:
    deltas = scalars(1.0, 2.0)
    with pytest.raises(AggregationError, match="zero"):
        fedavg(deltas, [0, 0])
    with pytest.raises(ValueError, match=">= 0"):
        fedavg(deltas, [1, -1])
    with pytest.raises(ValueError, match="2 updates"):
        fedavg(deltas, [1])
    with pytest.raises(AggregationError, match="no updates"):
        fedavg([])


def test_mismatched_structure_is_an_aggregation_error() -> None:
    with pytest.raises(AggregationError, match="shape"):
        fedavg([vec(1.0, 2.0), vec(1.0)])
    with pytest.raises(AggregationError, match="tensors"):
        coordinate_median([vec(1.0), [np.zeros(1), np.zeros(1)]])


# --- coordinate median ----------------------------------------------------------------------


def test_median_odd_count_per_coordinate() -> None:
    # Prepare
    deltas = [vec(1.0, 9.0), vec(5.0, 2.0), vec(3.0, 2.0)]

    # Execute
    actual = coordinate_median(deltas)

    # Assert: column 0 sorted 1,3,5; column 1 sorted 2,2,9 (a tie)
    np.testing.assert_array_equal(actual[0], [3.0, 2.0])


def test_median_even_count_averages_middle_pair() -> None:
    actual = coordinate_median(scalars(10.0, 1.0, 3.0, 2.0))
    np.testing.assert_array_equal(actual[0], [2.5])


def test_median_all_tied() -> None:
    actual = coordinate_median(scalars(4.0, 4.0, 4.0, 4.0))
    np.testing.assert_array_equal(actual[0], [4.0])


def test_median_float32_even_is_exact() -> None:
    deltas = [[np.array([1.0], np.float32)], [np.array([2.0], np.float32)]]
    actual = coordinate_median(deltas)
    assert actual[0].dtype == np.float32
    np.testing.assert_array_equal(actual[0], [1.5])


# --- trimmed mean -----------------------------------------------------------------------------


def test_trimmed_mean_drops_one_per_side() -> None:
    # Prepare: n=5, beta=0.2 -> floor(1.0) = 1 dropped from each end
    deltas = scalars(100.0, 2.0, 1.0, 4.0, 3.0)

    # Execute
    actual = trimmed_mean(deltas, beta=0.2)

    # Assert: mean of 2, 3, 4
    np.testing.assert_allclose(actual[0], [3.0])


def test_trimmed_mean_even_count() -> None:
    actual = trimmed_mean(scalars(1.0, 2.0, 3.0, 10.0), beta=0.25)
    np.testing.assert_allclose(actual[0], [2.5])


def test_trimmed_mean_rounding_guard() -> None:
    # 0.3 * 10 is 2.9999999999999996 in binary; three values per side must still go
    deltas = scalars(*range(10))
    actual = trimmed_mean(deltas, beta=0.3)
    np.testing.assert_allclose(actual[0], [4.5])  # mean of 3, 4, 5, 6


def test_trimmed_mean_ties() -> None:
    actual = trimmed_mean(scalars(5.0, 9.0, 5.0, 1.0, 5.0), beta=0.2)
    np.testing.assert_allclose(actual[0], [5.0])


def test_trimmed_mean_beta_zero_is_mean() -> None:
    actual = trimmed_mean(scalars(1.0, 2.0, 6.0), beta=0.0)
    np.testing.assert_allclose(actual[0], [3.0])


def test_trimmed_mean_refuses_to_trim_nothing() -> None:
    # n=4, beta=0.2 -> floor(0.8) = 0: not robust, and 5 updates are needed
    with pytest.raises(AggregationError, match="at least 5"):
        trimmed_mean(scalars(1.0, 2.0, 3.0, 4.0), beta=0.2)


@pytest.mark.parametrize("beta", [-0.1, 0.5, 0.7])
def test_trimmed_mean_beta_range(beta: float) -> None:
    with pytest.raises(ValueError, match="beta"):
        trimmed_mean(scalars(1.0, 2.0, 3.0), beta=beta)


# --- krum / multi-krum -------------------------------------------------------------------------


def test_krum_hand_scores_and_tie_break() -> None:
    # Prepare: n=5, f=1 -> each score sums the n - f - 2 = 2 nearest squared distances:
    # 0 -> 1+4=5, 1 -> 1+1=2, 2 -> 1+1=2, 3 -> 1+4=5, 100 -> 97^2+98^2.
    # 1 and 2 tie; 2 is closer to all others in total (9610 < 9807), so Krum picks it.
    deltas = scalars(0.0, 1.0, 2.0, 3.0, 100.0)

    # Execute
    chosen = krum_select(deltas, f=1)
    result = krum(deltas, f=1)

    # Assert
    assert chosen == [2]
    np.testing.assert_array_equal(result[0], [2.0])


def test_multikrum_mean_of_best() -> None:
    # Order by score: 2, 1 (tie, above), then 3 (score 5, total 9423) before 0 (score 5, 10014)
    deltas = scalars(0.0, 1.0, 2.0, 3.0, 100.0)

    assert krum_select(deltas, f=1, m=3) == [2, 1, 3]
    np.testing.assert_allclose(krum(deltas, f=1, m=3)[0], [2.0])
    # m=None selects n - f = 4: 2, 1, 3, 0
    np.testing.assert_allclose(krum(deltas, f=1, m=None)[0], [1.5])


def test_krum_exact_tie_goes_to_earlier_update() -> None:
    # -1 and 1 tie in score (5) and in total distance (14): batch order decides
    forward = scalars(-2.0, -1.0, 1.0, 2.0)
    backward = scalars(2.0, 1.0, -1.0, -2.0)

    assert krum_select(forward, f=0) == [1]
    assert krum_select(backward, f=0) == [1]
    np.testing.assert_array_equal(krum(forward, f=0)[0], [-1.0])
    np.testing.assert_array_equal(krum(backward, f=0)[0], [1.0])


def test_krum_two_dimensional() -> None:
    # Three honest points near the origin, two far away; f=1, n=5, 2 neighbours each.
    deltas = [vec(0.0, 0.0), vec(1.0, 0.0), vec(0.0, 1.0), vec(50.0, 50.0), vec(51.0, 50.0)]
    # scores: (0,0): 1+1=2; (1,0): 1+2=3; (0,1): 1+2=3; far ones >= 1 + 4901
    assert krum_select(deltas, f=1) == [0]


def test_krum_f_at_its_limit() -> None:
    # n > 2f + 2: f=1 needs 5 updates, f=2 needs 7
    assert len(krum_select(scalars(*range(5)), f=1)) == 1
    with pytest.raises(AggregationError, match=r"n > 2f \+ 2 = 4 updates, got 4"):
        krum(scalars(*range(4)), f=1)
    assert len(krum_select(scalars(*range(7)), f=2)) == 1
    with pytest.raises(AggregationError, match="got 6"):
        krum(scalars(*range(6)), f=2)


def test_multikrum_m_limits() -> None:
    deltas = scalars(*range(5))
    with pytest.raises(AggregationError, match="at most n - f = 4"):
        krum(deltas, f=1, m=5)
    with pytest.raises(ValueError, match="m"):
        krum(deltas, f=1, m=0)
    with pytest.raises(ValueError, match="f"):
        krum(deltas, f=-1)


# --- bulyan -----------------------------------------------------------------------------------


def test_bulyan_selection_by_repeated_krum() -> None:
    # Prepare: n=7, f=1 -> theta=5 picks, beta=3 values per coordinate.
    # Round 1 (k=4): 2 and 3 score 10; 3 is closer in total -> 3.
    # Round 2 (k=3): 2 scores 9 -> 2.  Round 3 (k=2): 1 and 4 score 10; 4 closer -> 4.
    # Round 4 (k=1): 0 and 1 score 1; 1 closer -> 1.  Round 5 (k=1): 0 and 5 score 25; 5 closer.
    deltas = scalars(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 1000.0)

    # Execute
    chosen = bulyan_select(deltas, f=1)
    result = bulyan(deltas, f=1)

    # Assert: values 1..5, the 3 nearest their median 3 are 2, 3, 4
    assert chosen == [3, 2, 4, 1, 5]
    np.testing.assert_allclose(result[0], [3.0])


def test_bulyan_nearest_to_median_with_tie() -> None:
    # Sorted column 0,3,5,6,7 (median 5), drop 2: 0 is farthest (5); then 3 and 7 are both 2
    # away and the larger goes -> 3, 5, 6.
    row = np.array([[0.0, 3.0, 5.0, 6.0, 7.0]])
    actual = _mean_nearest_median(row, drop=2)
    np.testing.assert_allclose(actual, [14.0 / 3.0])


def test_bulyan_f_at_its_limit() -> None:
    assert len(bulyan_select(scalars(*range(7)), f=1)) == 5
    with pytest.raises(AggregationError, match=r"n >= 4f \+ 3 = 7 updates, got 6"):
        bulyan(scalars(*range(6)), f=1)
    with pytest.raises(AggregationError, match="= 11 updates, got 10"):
        bulyan(scalars(*range(10)), f=2)


def test_bulyan_f_zero_is_mean() -> None:
    np.testing.assert_allclose(bulyan(scalars(1.0, 2.0, 9.0), f=0)[0], [4.0])


# --- geometric median -----------------------------------------------------------------------


def test_geomed_collinear_is_median() -> None:
    actual = geometric_median(scalars(0.0, 1.0, 2.0, 3.0, 100.0))
    np.testing.assert_allclose(actual[0], [2.0], atol=1e-5)


def test_geomed_square_centre() -> None:
    deltas = [vec(0.0, 0.0), vec(2.0, 0.0), vec(0.0, 2.0), vec(2.0, 2.0)]
    np.testing.assert_allclose(geometric_median(deltas)[0], [1.0, 1.0], atol=1e-6)


def test_geomed_obtuse_triangle_is_the_vertex() -> None:
    # The angle at the origin exceeds 120 degrees, so the Fermat point is the origin itself
    deltas = [vec(0.0, 0.0), vec(1.0, 0.0), vec(-1.0, 0.1)]
    np.testing.assert_allclose(geometric_median(deltas)[0], [0.0, 0.0], atol=1e-4)


def test_geomed_weighted_majority() -> None:
    # One-dimensional weighted geometric median = weighted median: weight 5 of 7 sits on 2
    actual = geometric_median(scalars(0.0, 1.0, 2.0), weights=[1, 1, 5])
    np.testing.assert_allclose(actual[0], [2.0], atol=1e-5)


def test_geomed_parameter_errors() -> None:
    with pytest.raises(ValueError, match="eps"):
        geometric_median(scalars(1.0), eps=0.0)
    with pytest.raises(ValueError, match="max_iter"):
        geometric_median(scalars(1.0), max_iter=0)


# --- centered clipping --------------------------------------------------------------------------


def test_centered_clip_large_tau_is_mean() -> None:
    actual = centered_clip(scalars(0.0, 2.0, 4.0), tau=10.0, iters=1)
    np.testing.assert_allclose(actual[0], [2.0])


def test_centered_clip_mixed_clipping() -> None:
    # From 0: 0.5 stays, 4 is clipped to 1 -> v = (0.5 + 1) / 2
    actual = centered_clip(scalars(0.5, 4.0), tau=1.0, iters=1)
    np.testing.assert_allclose(actual[0], [0.75])


def test_centered_clip_moves_tau_per_iteration() -> None:
    # 3 and 5 are both farther than tau from v = 0, 1, 2: each iteration moves v by 1
    for iters, expected in [(1, 1.0), (2, 2.0), (3, 3.0)]:
        actual = centered_clip(scalars(3.0, 5.0), tau=1.0, iters=iters)
        np.testing.assert_allclose(actual[0], [expected])


def test_centered_clip_around_given_center() -> None:
    # Differences 0.5, 1, -10 -> clipped 0.5, 1, -1 -> mean 1/6
    actual = centered_clip(scalars(10.5, 11.0, 0.0), tau=1.0, center=vec(10.0), iters=1)
    np.testing.assert_allclose(actual[0], [10.0 + 0.5 / 3.0])


def test_centered_clip_parameter_errors() -> None:
    with pytest.raises(ValueError, match="tau"):
        centered_clip(scalars(1.0), tau=0.0)
    with pytest.raises(ValueError, match="iters"):
        centered_clip(scalars(1.0), tau=1.0, iters=0)
    with pytest.raises(AggregationError, match="shape"):
        centered_clip(scalars(1.0), tau=1.0, center=vec(1.0, 2.0))
