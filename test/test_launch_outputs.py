"""The launcher's outputs without a graph: the FlightLog built from the monitor's series (``--plot``),
and the checks of ``--record`` / ``--plot`` arguments. (Through the graph: ``test_bags_graph.py``.)"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from spiral_avoid import launch
from spiral_avoid.campaign.plots import plot_flight
from spiral_avoid.core.supervisor import Mode
from spiral_avoid.launch import FlightSeries, build_flight_log

DT = 0.025
DT_NS = 25_000_000
START_K = 70
"""The encounter starts at sim time 70 * T_s = 1.75 s (after the pre-roll)."""
WALL0 = 1_760_000_000_000_000_000


def wall(k: float) -> int:
    """Wall-clock source timestamp (ns) of ``/clock = k T_s``: one control period of wall time per step."""
    return WALL0 + round(k * DT_NS)


def series(*, steps: int = 20, drop_intruder: int | None = 3) -> FlightSeries:
    """An encounter of ``steps`` control periods as the monitor would have collected it."""
    s = FlightSeries()
    for k in range(START_K - 5, START_K + steps + 3):  # pre-roll clocks, the encounter, 2 instants after its end
        s.clock.append((wall(k), k * DT_NS))
    for i in range(-2, steps + 3):  # poses from before the start (never published, but ignore them) and after
        k = START_K + i
        s.own[k * DT_NS] = (0.1 * DT * i, 0.0, -10.0)
        if i != drop_intruder:
            s.intruder[k * DT_NS] = (4.0 - 0.3 * DT * i, 1.0, -10.0)
    return s


def test_one_sample_per_instant_of_the_encounter_at_which_both_poses_arrived() -> None:
    s = series(steps=20, drop_intruder=3)
    log = build_flight_log(s, encounter_start_s=START_K * DT, dt=DT, duration_s=20 * DT)
    assert len(log.t) == 20  # instants 0..20 of the encounter, minus the one without an intruder pose
    assert log.t[0] == 0.0 and log.t[-1] == pytest.approx(20 * DT, abs=1e-12)
    assert pytest.approx(3 * DT) not in log.t
    assert len(log.own) == len(log.intruder) == len(log.range_m) == len(log.j_psi) == len(log.mode) == 20
    for o, r, d in zip(log.own, log.intruder, log.range_m, strict=True):
        assert d == float(np.linalg.norm(r - o))
    # No minimum from the sim: the sampled one.
    i = int(np.argmin(log.range_m))
    assert (log.min_range_m, log.t_min_range_s) == (log.range_m[i], log.t[i])
    assert all(math.isnan(v) for v in log.j_psi) and log.mode == [Mode.REGULAR] * 20


def test_j_psi_and_modes_go_to_the_instant_their_publisher_was_in() -> None:
    s = series(steps=20, drop_intruder=None)
    k_d, k_s = START_K + 4, START_K + 12
    # The supervisor's step: setpoint (stamped t_k), then J_psi*, 0.3 of a wall step after the /clock of t_k,
    # arriving (monitor clock) one instant late.
    for k in range(START_K, START_K + 21):
        src = wall(k + 0.3)
        if k in (k_d + 5, k_d + 6):
            src = wall(k + 1.2)  # steps that ran after the next /clock was out (waiting for a late VPC output)
        s.setpoints.append((src, k * DT_NS))
        if k_d <= k <= k_s:
            s.j_psi.append((src + 1000, (k + 1) * DT, 10.0 / (k - k_d + 1)))
    s.modes += [(wall(START_K - 40), 0.0, "regular"), (wall(k_d + 0.3) + 2000, (k_d + 1) * DT, "avoiding"),
                (wall(k_s + 0.3) + 2000, (k_s + 1) * DT, "resolved")]
    log = build_flight_log(s, encounter_start_s=START_K * DT, dt=DT, duration_s=20 * DT,
                           k_d_stamp_s=k_d * DT, k_s_stamp_s=k_s * DT, min_range_m=0.9, t_min_range_s=0.123)
    assert len(log.t) == 21
    assert (log.k_d, log.k_s) == (4, 12) and log.k_d_s == pytest.approx(0.1) and log.k_s_s == pytest.approx(0.3)
    for i, v in enumerate(log.j_psi):
        if 4 <= i <= 12:
            assert v == pytest.approx(10.0 / (i - 4 + 1)), i
        else:
            assert math.isnan(v), i
    assert log.min_j_psi == pytest.approx(10.0 / 9)
    assert log.mode == [Mode.REGULAR] * 4 + [Mode.AVOIDING] * 8 + [Mode.RESOLVED] * 9
    assert (log.min_range_m, log.t_min_range_s) == (0.9, 0.123)  # the sim's segment-exact values


def test_a_stretch_of_clocks_the_monitor_missed_is_bridged() -> None:
    s = series(steps=20, drop_intruder=None)
    s.clock = [c for c in s.clock if not START_K + 5 <= c[1] // DT_NS <= START_K + 12]
    s.j_psi += [(wall(START_K + i + 0.3), 0.0, float(i)) for i in range(2, 16)]
    log = build_flight_log(s, encounter_start_s=START_K * DT, dt=DT, duration_s=20 * DT)
    assert log.j_psi[2:16] == [float(i) for i in range(2, 16)]
    assert sum(math.isfinite(v) for v in log.j_psi) == 14


def test_without_source_timestamps_the_arrival_clock_is_used() -> None:
    s = series(steps=8, drop_intruder=None)
    s.clock.clear()
    s.j_psi += [(None, (START_K + 2) * DT, 1.0), (None, (START_K + 3) * DT, 0.5)]
    log = build_flight_log(s, encounter_start_s=START_K * DT, dt=DT, duration_s=8 * DT)
    assert log.j_psi[2:4] == [1.0, 0.5] and sum(math.isfinite(v) for v in log.j_psi) == 2


def test_the_built_log_plots(tmp_path: Path) -> None:
    s = series(steps=40, drop_intruder=None)
    s.j_psi += [(wall(START_K + k + 0.3), 0.0, 5.0 / k) for k in range(5, 30)]
    log = build_flight_log(s, encounter_start_s=START_K * DT, dt=DT, duration_s=40 * DT,
                           k_d_stamp_s=(START_K + 5) * DT, k_s_stamp_s=(START_K + 29) * DT)
    out = plot_flight(log, tmp_path / "f.png", title="synthetic", epsilon=0.15)
    assert out.stat().st_size > 20_000


def test_record_into_an_existing_directory_or_plot_to_a_non_png_is_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert launch.main(["--record", str(tmp_path), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert launch.main(["--plot", str(tmp_path / "f.svg"), "--quiet"]) == 2
    assert "expected a .png" in capsys.readouterr().err


SIM_REPORT = {"instants": "321", "frames": "80", "sizes": "80"}
ALL_WRITTEN = {"count:/sim/own/pose": "321", "count:/sim/intruder/pose": "321", "count:/sim/range": "321",
               "count:/camera/bearing": "80", "count:/camera/angular_size": "80"}
ALL_SIM = ["/sim/own/pose", "/sim/intruder/pose", "/sim/range", "/camera/bearing", "/camera/angular_size"]


@pytest.mark.parametrize(
    ("sim", "recorder", "behind"),
    [
        (SIM_REPORT, ALL_WRITTEN, []),
        (SIM_REPORT, {**ALL_WRITTEN, "count:/sim/own/pose": "320"}, ["/sim/own/pose"]),  # the last instant lost
        (SIM_REPORT, {**ALL_WRITTEN, "count:/camera/bearing": "81"}, []),  # more than published: pre-roll extras
        (SIM_REPORT, {k: v for k, v in ALL_WRITTEN.items() if k != "count:/sim/range"}, ["/sim/range"]),
        (SIM_REPORT, {}, ALL_SIM),  # no report yet
        ({}, ALL_WRITTEN, ALL_SIM),  # no sim report
        ({"instants": "x", "frames": "80", "sizes": "80"}, ALL_WRITTEN,
         ["/sim/own/pose", "/sim/intruder/pose", "/sim/range"]),
        (SIM_REPORT, {**ALL_WRITTEN, "count:/camera/angular_size": "79"}, ["/camera/angular_size"]),
    ],
    ids=["complete", "one-missing", "extra", "topic-absent", "no-recorder-report", "no-sim-report", "garbled",
         "size-missing"],
)
def test_recording_behind_names_the_sim_topics_the_recorder_lacks(
        sim: dict[str, str], recorder: dict[str, str], behind: list[str]) -> None:
    assert launch.recording_behind(sim, recorder) == behind


def test_the_sim_data_counts_name_the_contracts_topics() -> None:
    from spiral_avoid.nodes import topics

    names = {t for t, _ in launch.sim_data_counts()}
    assert names == {topics.TRUTH_OWN.name, topics.TRUTH_INTRUDER.name, topics.TRUTH_RANGE.name,
                     topics.CAMERA_BEARING.name, topics.CAMERA_ANGULAR_SIZE.name}
    assert {t.publisher for t in topics.ALL_TOPICS if t.name in names} == {"quadrotor_sim"}
