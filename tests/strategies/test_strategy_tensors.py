"""Update hygiene helpers: global norm, norm clipping, finiteness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fedserver.strategies import clip_update_norm, global_norm, is_finite


def test_global_norm_spans_all_tensors() -> None:
    # Prepare: 3-4-5 split across two tensors of different shapes
    delta = [np.array([[3.0]]), np.array([0.0, 4.0], dtype=np.float32)]

    # Execute / Assert
    assert global_norm(delta) == pytest.approx(5.0)


def test_global_norm_does_not_overflow_float32() -> None:
    delta = [np.full(4, 1e30, dtype=np.float32)]  # squares overflow float32
    assert global_norm(delta) == pytest.approx(2e30, rel=1e-6)


def test_clip_scales_to_max_norm_and_keeps_dtype() -> None:
    # Prepare
    delta = [np.array([3.0], np.float32), np.array([[4.0]], np.float32)]

    # Execute
    clipped = clip_update_norm(delta, max_norm=1.0)

    # Assert: direction kept, norm 1, inputs untouched
    np.testing.assert_allclose(clipped[0], [0.6], rtol=1e-6)
    np.testing.assert_allclose(clipped[1], [[0.8]], rtol=1e-6)
    assert clipped[0].dtype == np.float32 and clipped[1].shape == (1, 1)
    assert global_norm(clipped) == pytest.approx(1.0, rel=1e-6)
    np.testing.assert_array_equal(delta[0], [3.0])


@pytest.mark.parametrize("max_norm", [5.0, 10.0])
def test_clip_leaves_small_updates_alone(max_norm: float) -> None:
    delta = [np.array([3.0, 4.0])]
    clipped = clip_update_norm(delta, max_norm)
    assert clipped[0] is delta[0]  # no copy when nothing is scaled


@pytest.mark.parametrize("max_norm", [0.0, -1.0, math.nan])
def test_clip_rejects_bad_max_norm(max_norm: float) -> None:
    with pytest.raises(ValueError, match="max_norm"):
        clip_update_norm([np.ones(2)], max_norm)


def test_clip_rejects_non_finite_update() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        clip_update_norm([np.array([1.0, math.inf])], 1.0)


def test_is_finite() -> None:
    assert is_finite([np.zeros(3), np.ones((2, 2), np.float32)])
    assert not is_finite([np.zeros(3), np.array([1.0, math.nan])])
    assert not is_finite([np.array([-math.inf])])
    assert is_finite([])
