"""LoopTiming: period jitter of a control loop from (instant, wall time) ticks, missed ticks, trace."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest

from spiral_avoid.nodes.loop_timing import BIN_S, N_BINS, LoopTiming

T = 0.025


def feed(lt: LoopTiming, walls: dict[int, float]) -> None:
    for k in sorted(walls):
        lt.tick(k * T, walls[k])


def test_a_perfect_loop_has_zero_jitter_and_no_missed_ticks() -> None:
    lt = LoopTiming(T)
    feed(lt, {k: 100.0 + k * T for k in range(200)})
    assert lt.ticks == 200
    assert lt.intervals == 198  # the first two ticks only start the nominal estimate
    assert lt.missed == 0
    assert lt.max_s == pytest.approx(0.0, abs=1e-12)
    assert lt.percentiles_s(50.0, 99.0) == [pytest.approx(0.0, abs=1e-12)] * 2


def test_one_late_tick_shows_in_the_max_and_the_p99_but_not_the_median() -> None:
    walls = {k: k * T for k in range(101)}
    walls[50] += 0.003  # 3 ms late: the interval before is 3 ms long, the one after 3 ms short
    lt = LoopTiming(T)
    feed(lt, walls)
    p50, p99 = lt.percentiles_s(50.0, 99.0)
    assert p50 <= BIN_S
    assert 0.0029 <= lt.max_s <= 0.0031
    assert p99 >= 0.0028  # 2 of 99 intervals deviate: above the 99th percentile's rank
    assert lt.missed == 0


def test_the_nominal_period_follows_the_real_time_factor() -> None:
    lt = LoopTiming(T)
    feed(lt, {k: k * T / 2.0 for k in range(100)})  # rate 2: 12.5 ms of wall time per control period
    assert lt.max_s == pytest.approx(0.0, abs=1e-9)


def test_alternating_intervals_give_their_deviation_as_every_percentile() -> None:
    d = 0.0004
    walls = {k: k * T + (d if k % 2 else 0.0) for k in range(400)}  # intervals T + d, T - d, ...
    lt = LoopTiming(T)
    feed(lt, walls)
    p50, p99 = lt.percentiles_s(50.0, 99.0)
    assert p50 == pytest.approx(d, abs=2 * BIN_S)
    assert p99 == pytest.approx(d, abs=2 * BIN_S)


def test_skipped_instants_are_missed_ticks_and_start_a_new_run() -> None:
    walls = {k: k * T for k in range(40) if k not in (10, 20, 21)}
    lt = LoopTiming(T)
    feed(lt, walls)
    assert lt.missed == 3
    assert lt.max_s == pytest.approx(0.0, abs=1e-9)  # no interval spans a gap


def test_repeats_jumps_back_and_non_finite_ticks_count_nothing() -> None:
    lt = LoopTiming(T)
    feed(lt, {k: k * T for k in range(10)})
    lt.tick(9 * T, 9 * T + 0.01)  # the same instant again (a re-send): ignored
    lt.tick(math.nan, 1.0)
    lt.tick(T, math.inf)
    assert (lt.ticks, lt.missed, lt.intervals) == (10, 0, 8)
    lt.tick(0.0, 5.0)  # sim restarted: a new run, nothing missed, no interval across the jump
    lt.tick(T, 5.0 + T)
    assert (lt.ticks, lt.missed, lt.intervals) == (12, 0, 8)
    assert lt.max_s == pytest.approx(0.0, abs=1e-9)


def test_percentiles_are_nearest_rank_upper_bin_edges() -> None:
    lt = LoopTiming(T)
    for i in range(100):  # one deviation in each of the bins 0..99 (10 us wide)
        lt._count(i)
    lt.intervals, lt.max_s = 100, 99.5 * BIN_S
    p1, p50, p99, p100 = lt.percentiles_s(1.0, 50.0, 99.0, 100.0)
    assert p1 == pytest.approx(1 * BIN_S)  # rank 1: bin 0, upper edge
    assert p50 == pytest.approx(50 * BIN_S)  # rank 50: bin 49
    assert p99 == pytest.approx(99 * BIN_S)  # rank 99: bin 98
    assert p100 == pytest.approx(99.5 * BIN_S)  # rank 100: bin 99, capped at the max
    assert lt.percentiles_s(7.0) == [pytest.approx(7 * BIN_S)]  # 7 % of 100 is rank 7, not 8


def test_summary_before_and_after_ticks() -> None:
    lt = LoopTiming(T)
    assert lt.summary()["loop_jitter_p99_ms"] == "nan"
    walls = {k: k * T for k in range(50)}
    walls[30] += 0.002
    feed(lt, walls)
    s = lt.summary()
    assert set(s) == {"loop_jitter_p50_ms", "loop_jitter_p99_ms", "loop_jitter_max_ms", "loop_intervals",
                      "loop_ticks_missed"}
    assert float(s["loop_jitter_max_ms"]) == pytest.approx(2.0, abs=0.1)
    assert s["loop_intervals"] == "48" and s["loop_ticks_missed"] == "0"


def test_deviations_beyond_the_histogram_are_kept_in_the_max() -> None:
    walls = {k: k * T for k in range(20)}
    walls[10] += 0.5  # far beyond the 100 ms histogram
    lt = LoopTiming(T)
    feed(lt, walls)
    assert lt.max_s > 0.4
    assert lt.percentiles_s(100.0) == [lt.max_s]


def test_the_trace_holds_every_served_instant(tmp_path: Path) -> None:
    lt = LoopTiming(T)
    path = tmp_path / "sub" / "node.csv"
    lt.trace_to(path)
    feed(lt, {k: 10.0 + k * T for k in range(5)})
    lt.tick(4 * T, 99.0)  # a repeat is not an instant served
    lt.close()
    lt.tick(5 * T, 10.0 + 5 * T)  # after close: counted, not written, no error
    assert lt.summary().get("loop_trace_error") is None
    lines = path.read_text().splitlines()
    assert lines[0] == "instant_s,wall_s"
    assert [tuple(map(float, ln.split(","))) for ln in lines[1:]] == [
        (pytest.approx(k * T), pytest.approx(10.0 + k * T)) for k in range(5)
    ]


@pytest.mark.parametrize("period", [0.0, -1.0, math.nan, math.inf])
def test_a_bad_period_is_refused(period: float) -> None:
    with pytest.raises(ValueError, match="period_s"):
        LoopTiming(period)


def test_a_failing_trace_stops_tracing_but_not_the_loop(tmp_path: Path) -> None:
    class Full:
        def write(self, _text: str) -> int:
            raise OSError(28, "No space left on device")

        def close(self) -> None:
            raise OSError(28, "No space left on device")

    lt = LoopTiming(T)
    lt._trace = Full()  # type: ignore[assignment]
    feed(lt, {k: k * T for k in range(5)})
    assert lt.ticks == 5 and lt.intervals == 3
    assert "No space left" in lt.summary()["loop_trace_error"]
    lt.close()  # nothing left to close: no error


def test_a_failing_last_flush_is_recorded_not_raised() -> None:
    class FailsOnClose:
        def write(self, text: str) -> int:
            return len(text)

        def close(self) -> None:
            raise OSError(5, "Input/output error")

    lt = LoopTiming(T)
    lt._trace = FailsOnClose()  # type: ignore[assignment]
    lt.tick(0.0, 0.0)
    lt.close()
    assert "Input/output error" in lt.trace_error


def test_a_deviation_beyond_the_histogram_reads_as_the_max() -> None:
    """The last bin holds everything from (N_BINS - 1) bins up: its only bound is the largest deviation."""
    lt = LoopTiming(T)
    walls = {k: k * T for k in range(200)}
    walls[100] += 0.25  # a synthetic trace (one instant 250 ms late, the next on time): past the 100 ms bins
    feed(lt, walls)
    p50, p99, p100 = lt.percentiles_s(50.0, 99.0, 100.0)
    assert p50 == pytest.approx(1 * BIN_S)  # the on-time intervals: bin 0
    assert p99 == p100 == lt.max_s == pytest.approx(0.25, abs=2e-3)
    assert lt.counts[N_BINS - 1] == 2  # the late interval and the one after it


def test_percentiles_match_a_sorted_nearest_rank_across_blocks() -> None:
    """The two-level walk (blocks of BLOCK bins) against the definition, with ranks on block edges."""
    rng = random.Random(7)
    for _ in range(200):
        lt = LoopTiming(T)
        bins = [rng.choice([rng.randrange(0, 300), rng.randrange(95, 106), rng.randrange(0, N_BINS)])
                for _ in range(rng.randrange(1, 400))]
        for i in bins:
            lt._count(i)
        lt.intervals, lt.max_s = len(bins), (max(bins) + 0.5) * BIN_S
        ordered = sorted(bins)
        qs = [0.0, 1.0, 50.0, 99.0, 100.0, 100.0 * 100 / len(bins), rng.uniform(0.0, 100.0)]
        for q, got in zip(qs, lt.percentiles_s(*qs), strict=True):
            rank = min(len(bins), max(1, math.ceil(q * len(bins) / 100.0 - 1e-9)))
            i = ordered[rank - 1]
            want = lt.max_s if i == N_BINS - 1 else min((i + 1) * BIN_S, lt.max_s)
            assert got == pytest.approx(want), (q, rank, i)
