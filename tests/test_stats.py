"""Interval and test values against textbook figures."""

from __future__ import annotations

import pytest

from demoforge.evaluators.stats import (
    PairedCounts,
    mcnemar_exact,
    paired_difference_interval,
    wilson_interval,
)


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [  # Newcombe (1998), Statistics in Medicine 17:857-872, Table I, Wilson score method
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0000, 0.1611),
        (1, 29, 0.0061, 0.1718),
    ],
)
def test_wilson_interval_matches_newcombe(k, n, low, high):
    interval = wilson_interval(k, n)
    assert interval.low == pytest.approx(low, abs=5e-5)
    assert interval.high == pytest.approx(high, abs=5e-5)


def test_mcnemar_exact_is_the_two_sided_binomial():
    assert mcnemar_exact(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 4096)
    assert mcnemar_exact(0, 5) == pytest.approx(0.0625)
    assert mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(0, 0) == 1.0


def test_newcombe_paired_interval_properties():
    counts = PairedCounts(both=12, only_a=2, only_b=1, neither=0)
    interval = paired_difference_interval(counts)
    assert interval.estimate == pytest.approx(1 / 15)
    assert interval.low < 0 < interval.estimate < interval.high <= 1
    # swapping A and B mirrors the interval
    mirrored = paired_difference_interval(PairedCounts(both=12, only_a=1, only_b=2, neither=0))
    assert mirrored.low == pytest.approx(-interval.high) and mirrored.high == pytest.approx(
        -interval.low
    )
    # 10 of 10 against 0 of 10: the difference is 1 and the interval stays inside [0, 1]
    sure = paired_difference_interval(PairedCounts(both=0, only_a=10, only_b=0, neither=0))
    assert sure.estimate == 1.0 and 0.6 < sure.low < 1.0 and sure.high == 1.0
    # more pairs, narrower interval
    big = paired_difference_interval(PairedCounts(both=120, only_a=20, only_b=10, neither=0))
    assert big.high - big.low < interval.high - interval.low


def test_invalid_counts():
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    with pytest.raises(ValueError):
        wilson_interval(0, 0)


def test_balanced_accuracy_sees_through_a_constant_gripper():
    import numpy as np

    from demoforge.evaluators.offline import balanced_accuracy, chunk_mse_by_horizon, chunk_targets

    recorded = np.array([False] * 52 + [True] * 48)  # 52% open frames
    always_open = np.zeros(100, dtype=bool)
    assert np.mean(always_open == recorded) == 0.52
    assert balanced_accuracy(always_open, recorded) == 0.5
    assert balanced_accuracy(recorded.copy(), recorded) == 1.0
    assert balanced_accuracy(always_open, np.zeros(100, dtype=bool)) is None
    # chunks (T=3, H=2, A=1): step h of the chunk at frame t is compared with frame t + h
    chunks = np.array([[[1.0], [2.0]], [[2.0], [3.0]], [[3.0], [9.0]]])
    pred, target = chunk_targets(chunks, np.array([[1.0], [2.0], [4.0]]))
    by_h = chunk_mse_by_horizon(pred, target, np.ones(1))
    assert by_h["pairs"] == [3, 2]
    assert by_h["mse_per_dim"] == [[1 / 3], [0.5]]
