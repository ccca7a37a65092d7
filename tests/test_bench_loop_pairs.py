"""bench.loop's paired verdicts on synthetic samples with known answers (no timing)."""

from __future__ import annotations

import pytest

from bench.loop import (
    MIN_BLOCK_TICKS,
    STALL_NS,
    pair_blocks,
    paired_ratios,
    paired_verdict,
    stall_free_rounds,
)


def block_with_p99(p99: int, ticks: int = 100) -> list[int]:
    """``ticks`` lateness values (ns, small enough to be binned exactly) whose nearest-rank
    p99 is ``p99``: the rest are 10, the last (largest) 250."""
    rank = -(-99 * ticks // 100)  # ceil(0.99 * ticks)
    return [10] * (rank - 1) + [p99] + [250] * (ticks - rank)


def two_rounds(values: list[int]) -> list[list[int]]:
    """Split a block's 100 values over two rounds: the first holds only 10s, the second the
    p99 value and the max, so that a round alone has p99 10 or 250: only a pairing that keeps
    both rounds of a block together finds the block's p99."""
    return [values[:50], values[50:]]


def test_pair_blocks_are_consecutive_rounds_of_near_equal_size() -> None:
    assert pair_blocks(12, 6) == [range(i, i + 2) for i in range(0, 12, 2)]
    assert [len(b) for b in pair_blocks(11, 5)] == [3, 2, 2, 2, 2]
    assert pair_blocks(3, 5) == [range(0, 1), range(1, 2), range(2, 3)]  # no empty blocks
    with pytest.raises(ValueError):
        pair_blocks(0, 5)


def test_known_ratios_give_the_known_median_spread_and_pairs() -> None:
    ratios = [1.0, 2.0, 1.5, 0.5, 3.0]
    a_rounds: list[list[int]] = []
    b_rounds: list[list[int]] = []
    for r in ratios:
        a_rounds += two_rounds(block_with_p99(40))
        b_rounds += two_rounds(block_with_p99(round(40 * r)))
    paired = paired_ratios(a_rounds, b_rounds, pairs=5)
    assert paired.ratios == pytest.approx(tuple(ratios))
    assert paired.pairs == 5 and paired.pairs_without_ratio == 0
    assert paired.rounds_per_block == (2, 2, 2, 2, 2)
    assert paired.block_ticks_a == (100,) * 5 and paired.block_ticks_b == (100,) * 5
    assert paired.median == pytest.approx(1.5)
    d = paired.as_dict()
    assert d["min"] == pytest.approx(0.5) and d["max"] == pytest.approx(3.0)
    assert d["iqr"] == pytest.approx([1.0, 2.0]) and d["iqr_width"] == pytest.approx(1.0)
    assert d["pair_ratios"] == pytest.approx(ratios)


def test_even_number_of_pairs_takes_the_mean_of_the_middle_two() -> None:
    a = [block_with_p99(40) for _ in range(6)]
    b = [block_with_p99(40 * k) for k in (1, 1, 2, 3, 4, 5)]
    assert paired_ratios(a, b, pairs=6).median == pytest.approx(2.5)


def test_median_is_not_moved_by_one_disturbed_pair_where_the_pooled_ratio_is() -> None:
    """One block of B hit by noise (every tick late) fails a pooled p99 ratio; the median of
    the pairs stays at the true 1.0."""
    a = [block_with_p99(40) for _ in range(5)]
    b = [block_with_p99(40) for _ in range(4)] + [[200] * 100]
    paired = paired_ratios(a, b, pairs=5)
    assert paired.median == pytest.approx(1.0)
    assert max(paired.ratios) == pytest.approx(5.0)
    pooled = paired_ratios([[v for r in a for v in r]], [[v for r in b for v in r]], pairs=1)
    assert pooled.ratios[0] > 2.0  # the same data, pooled: 200 / 40


def test_an_empty_block_has_no_ratio_and_is_counted() -> None:
    a = [block_with_p99(40), [], block_with_p99(40)]
    b = [block_with_p99(80), block_with_p99(80), block_with_p99(40)]
    paired = paired_ratios(a, b, pairs=3)
    assert paired.ratios == pytest.approx((2.0, 1.0))
    assert paired.pairs == 2 and paired.pairs_without_ratio == 1


def test_rounds_must_match() -> None:
    with pytest.raises(ValueError):
        paired_ratios([[1]], [[1], [2]], pairs=1)


def test_stall_free_rounds_split_by_segment_and_drop_stalls_and_unwitnessed_ticks() -> None:
    samples = [(0, 100), (1, 101), (2, 102), (5, 105), (6, 106), (9, 109)]
    starts = [0, 3, 5]  # rounds: ticks 0-2, 5-6, 9
    witness = {0: 0, 1: STALL_NS + 1, 2: STALL_NS, 5: 10, 9: 10}  # 6 unwitnessed
    assert stall_free_rounds(samples, starts, witness) == [[100, 102], [105], [109]]
    assert stall_free_rounds([], [0, 0], {}) == [[], []]


def big_run(ratio: float, pairs: int, ticks: int) -> tuple[list[list[int]], list[list[int]]]:
    a = [block_with_p99(40, ticks) for _ in range(pairs)]
    b = [block_with_p99(round(40 * ratio), ticks) for _ in range(pairs)]
    return a, b


def test_verdict_comes_from_the_median_when_the_run_can_decide() -> None:
    a, b = big_run(1.05, 5, MIN_BLOCK_TICKS)
    v = paired_verdict(paired_ratios(a, b, pairs=5), target=1.1)
    assert v["met"] is True and "reason" not in v
    assert v["median"] == pytest.approx(42 / 40)
    a, b = big_run(1.2, 5, MIN_BLOCK_TICKS)
    v = paired_verdict(paired_ratios(a, b, pairs=5), target=1.1)
    assert v["met"] is False and v["median_within_target"] is False and "reason" not in v


@pytest.mark.parametrize(
    ("pairs", "ticks", "why"),
    [(4, MIN_BLOCK_TICKS, "4 pairs with a ratio, fewer than 5"), (5, 100, "smallest block 100")],
)
def test_no_verdict_from_too_few_pairs_or_too_small_blocks(
    pairs: int, ticks: int, why: str
) -> None:
    a, b = big_run(1.0, pairs, ticks)
    v = paired_verdict(paired_ratios(a, b, pairs=pairs), target=1.1)
    assert v["median_within_target"] is True
    assert v["met"] is False
    assert isinstance(v["reason"], str) and why in v["reason"]
