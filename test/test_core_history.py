"""The one stamped history (``spiral_avoid.core.history``) the nodes and offline replay share:
``at`` (newest at or before), ``nearest`` (the earlier on a tie), depth, and integer ns stamps."""

from __future__ import annotations

import pytest

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.history import SNAP_S, StampedHistory

STAMPS = (1.0, 1.02, 1.06)  # uneven, so a midpoint is not a tie


def filled(stamps: tuple[float, ...] = STAMPS, depth: int | None = None) -> StampedHistory[float]:
    h: StampedHistory[float] = StampedHistory(depth, what="attitude")
    for s in reversed(stamps):  # arrival order does not matter
        h.add(s, s)
    return h


@pytest.mark.parametrize(
    ("t", "snap_s", "or_earliest", "expected"),
    [
        (1.02, SNAP_S, True, 1.02),
        (1.02 - SNAP_S / 2, SNAP_S, True, 1.02),  # within the snap: the tick's own sample
        (1.02 - SNAP_S / 2, 0.0, True, 1.0),  # no snap (offline, integer ns): strictly at or before
        (1.05, SNAP_S, True, 1.02),
        (9.0, SNAP_S, True, 1.06),
        (0.5, SNAP_S, True, 1.0),  # nothing before: the earliest, for the caller's age check
        (0.5, 0.0, False, None),  # nothing before, and the caller wants none (offline: NaN heading)
    ],
)
def test_at(t: float, snap_s: float, or_earliest: bool, expected: float | None) -> None:
    assert filled().at(t, snap_s=snap_s, or_earliest=or_earliest) == expected


@pytest.mark.parametrize(
    ("t", "max_gap_s", "expected"),
    [
        (1.0, 0.1, 1.0),
        (1.009, 0.1, 1.0),
        (1.011, 0.1, 1.02),
        (1.01, 0.1, 1.0),  # a tie: the earlier sample (as offline replay always paired them)
        (1.05, 0.1, 1.06),  # newer than the sample before: nearest looks ahead, unlike at()
        (0.95, 0.1, 1.0),
        (1.2, 0.15, 1.06),
    ],
)
def test_nearest(t: float, max_gap_s: float, expected: float) -> None:
    assert filled().nearest(t, max_gap_s) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("stamps", "t", "match"),
    [
        ((), 1.0, "no attitude received yet"),
        (STAMPS, 1.3, r"nearest attitude is 0\.240 s away from t=1\.300 s \(limit 0\.200 s\)"),
        (STAMPS, 0.7, r"nearest attitude is 0\.300 s away"),
    ],
)
def test_nearest_beyond_the_gap_is_an_input_error(stamps: tuple[float, ...], t: float, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        filled(stamps).nearest(t, 0.2)


def test_nearest_entry_gives_the_stamp_and_none_when_empty() -> None:
    assert filled().nearest_entry(1.05) == (1.06, 1.06)
    assert StampedHistory[float]().nearest_entry(1.0) is None


def test_unbounded_history_keeps_every_sample_with_integer_ns_stamps() -> None:
    """Offline replay: a whole bag, stamps in ns, exact comparisons (no snap)."""
    h: StampedHistory[int] = StampedHistory(depth=None)
    for k in range(2000):
        h.add(k * 25_000_000, k)
    assert len(h) == 2000
    assert h.at(1_000 * 25_000_000 - 1, snap_s=0, or_earliest=False) == 999
    assert h.at(1_000 * 25_000_000, snap_s=0, or_earliest=False) == 1000
    assert h.at(-1, snap_s=0, or_earliest=False) is None
    assert h.nearest_entry(12_500_001) == (25_000_000, 1)
    assert h.nearest_entry(12_500_000) == (0, 0)  # the tie goes to the earlier


def test_depth_drops_the_first_arrival_not_the_earliest_stamp() -> None:
    h = filled(depth=3)  # arrived 1.06, 1.02, 1.0
    h.add(2.0, 2.0)  # 1.06, the first to arrive, leaves; 1.0, the earliest stamp, stays
    assert len(h) == 3 and h.at(0.0) == 1.0 and h.at(1.5) == 1.02 and h.latest() == 2.0
    assert h.nearest(1.06, 0.05) == 1.02
    with pytest.raises(InvalidInputError, match=r"0\.040 s away"):
        h.nearest(1.06, 0.01)
