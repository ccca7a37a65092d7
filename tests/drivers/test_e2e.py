"""The E2E counter check (AUTOSAR E2E Profile 2 style): repeats and jumps are errors."""

from __future__ import annotations

from drivers.e2e import E2EState, E2EStatus, check, next_counter


def run(counters: list[int], max_delta: int = 2) -> list[E2EStatus]:
    state, out = E2EState(), []
    for c in counters:
        state, status = check(state, c, max_delta)
        out.append(status)
    return out


def test_sequence_wraps_at_16() -> None:
    seq = [(14 + i) % 16 for i in range(5)]
    assert run(seq) == [E2EStatus.INITIAL] + [E2EStatus.OK] * 4
    assert [next_counter(c) for c in (0, 14, 15)] == [1, 15, 0]


def test_repeat_loss_and_second_sender() -> None:
    assert run([3, 3]) == [E2EStatus.INITIAL, E2EStatus.REPEATED]
    assert run([3, 5]) == [E2EStatus.INITIAL, E2EStatus.OK_SOME_LOST]
    assert run([3, 6]) == [E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE]
    assert run([3, 2]) == [E2EStatus.INITIAL, E2EStatus.WRONG_SEQUENCE]  # backwards
    # Two senders interleaved, each counting on its own: nearly every frame is an error.
    a, b = [(i % 16) for i in range(10)], [((i + 7) % 16) for i in range(10)]
    mixed = [x for pair in zip(a, b, strict=True) for x in pair]
    assert sum(s.is_error for s in run(mixed)) >= len(mixed) - 2
