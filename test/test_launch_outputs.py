"""The launcher's outputs without a graph: the FlightLog built from the monitor's series (``--plot``),
and the checks of ``--record`` / ``--plot`` arguments. (Through the graph: ``test_bags_graph.py``.)"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import time
import types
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


def series(*, steps: int = 20, drop_intruder: int | None = 3) -> FlightSeries:
    """An encounter of ``steps`` control periods as the monitor would have collected it."""
    s = FlightSeries()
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


def supervised(s: FlightSeries, k_d: int, k_s: int, *, missing: tuple[int, ...] = ()) -> FlightSeries:
    """The supervisor's stamped state of every step (J_psi* from k_d to k_s), but the ``missing`` ones."""
    for k in range(START_K - 40, START_K + 23):
        if k in missing:
            continue
        if k < k_d:
            s.states[k] = ("regular", math.nan)
        elif k < k_s:
            s.states[k] = ("avoiding", 10.0 / (k - k_d + 1))
        else:
            s.states[k] = ("resolved", 10.0 / (k - k_d + 1) if k == k_s else math.nan)
    return s


def test_j_psi_and_modes_are_those_of_each_samples_own_step() -> None:
    k_d, k_s = START_K + 4, START_K + 12
    s = supervised(series(steps=20, drop_intruder=None), k_d, k_s)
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


def test_a_step_whose_state_did_not_arrive_has_no_j_psi_and_the_mode_before_it() -> None:
    k_d, k_s = START_K + 4, START_K + 12
    s = supervised(series(steps=20, drop_intruder=None), k_d, k_s, missing=(k_d + 2, k_s))
    log = build_flight_log(s, encounter_start_s=START_K * DT, dt=DT, duration_s=20 * DT)
    assert math.isnan(log.j_psi[6]) and math.isnan(log.j_psi[12])
    assert sum(math.isfinite(v) for v in log.j_psi) == 7
    assert log.mode[6] is Mode.AVOIDING and log.mode[12] is Mode.AVOIDING and log.mode[13] is Mode.RESOLVED


def test_the_built_log_plots(tmp_path: Path) -> None:
    s = supervised(series(steps=40, drop_intruder=None), START_K + 5, START_K + 29)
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
    assert names == {topics.TRUTH_OWN.root_name, topics.TRUTH_INTRUDER.root_name, topics.TRUTH_RANGE.root_name,
                     topics.CAMERA_BEARING.root_name, topics.CAMERA_ANGULAR_SIZE.root_name}
    assert {t.publisher for t in topics.ALL_TOPICS if t.root_name in names} == {"quadrotor_sim"}


# --- node failures (fail-operational) ----------------------------------------------------------


class _Mon:
    """What the failure watch and the take-over report read of the monitor (plain data)."""

    def __init__(self, sim: dict[str, str] | None = None, sup: dict[str, str] | None = None) -> None:
        self.diagnostics: dict[str, dict[str, str]] = {"quadrotor_sim": sim or {}, "resolution_supervisor": sup or {}}
        self.diag_wall: dict[str, float] = {}
        self.mode = "avoiding"
        self.t = 12.0
        self.own_down: list[tuple[float, float]] = []

    def sim(self) -> dict[str, str]:
        return self.diagnostics["quadrotor_sim"]

    def sim_time_s(self) -> float:
        return self.t


def _child(name: str, tmp_path: Path) -> launch.Child:
    log = tmp_path / f"{name}.log"
    f = log.open("wb")
    p = subprocess.Popen(["sleep", "30"], stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    return launch.Child(name, p, log, f)


def test_the_failure_watch_reports_a_killed_a_stopped_and_a_silent_child_once_each(tmp_path: Path) -> None:
    graph = launch.Graph.__new__(launch.Graph)  # only its children: real processes
    graph.children = {n: _child(n, tmp_path) for n in ("vpc_controller", "feature_ingest", "avoidance_decision")}
    mon = _Mon(sim={"phase": "running", "encounter_start_s": "2.0"})
    t0 = time.monotonic()
    watch = launch.FailureWatch(graph, t0, hang_timeout_s=0.5)
    try:
        mon.diag_wall = {n: t0 for n in graph.children}
        assert watch.check(mon, t0) == []  # nothing wrong yet
        os.kill(graph.children["vpc_controller"].pid, signal.SIGKILL)
        os.kill(graph.children["feature_ingest"].pid, signal.SIGSTOP)
        graph.children["vpc_controller"].popen.wait(timeout=5)
        deadline = time.monotonic() + 5.0
        while launch.process_state(graph.children["feature_ingest"].pid) != "T" and time.monotonic() < deadline:
            time.sleep(0.01)
        new = watch.check(mon, t0 + 0.1)
        assert [(f.node, f.kind, f.how, f.signal, f.exit_code) for f in new] == [
            ("vpc_controller", "died", "killed by SIGKILL", "SIGKILL", -9),
            ("feature_ingest", "hung", "process stopped (state T)", None, None)]
        assert new[0].sim_time_s == 12.0 and new[0].encounter_time_s == 10.0 and new[0].wall_s == pytest.approx(0.1)
        assert watch.check(mon, t0 + 0.2) == []  # each reported once
        # avoidance_decision: alive but silent for longer than the hang timeout, while the encounter runs.
        mon.diag_wall.update({"feature_ingest": t0 + 0.3})
        assert [(f.node, f.kind) for f in watch.check(mon, t0 + 0.6)] == [("avoidance_decision", "hung")]
        mon.sim()["phase"] = "preroll"
        assert watch.check(mon, t0 + 5.0) == []  # (and silence does not count before the encounter)
        mon.sim()["phase"] = "running"
        # feature_ingest continues and reports again: recovered, and may fail again later.
        os.kill(graph.children["feature_ingest"].pid, signal.SIGCONT)
        while launch.process_state(graph.children["feature_ingest"].pid) == "T" and time.monotonic() < deadline:
            time.sleep(0.01)
        mon.diag_wall.update({"feature_ingest": t0 + 0.7, "avoidance_decision": t0 + 0.7})
        assert watch.check(mon, t0 + 0.8) == []
        assert [f.recovered_wall_s for f in watch.failures] == [None, pytest.approx(0.8), pytest.approx(0.8)]
    finally:
        for c in graph.children.values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(c.pid, signal.SIGKILL)
            c.popen.wait(timeout=5)
            c.log_file.close()


def test_what_took_over_comes_from_the_supervisors_and_the_simulators_reports() -> None:
    sim = {"encounter_start_s": "2.0", "mode": "HOLD", "failsafe": "true"}
    sup = {"lost_vpc_controller_at_s": "3.9", "regular_fallback_since_s": "3.575", "regular_fallback_until_s": "",
           "regular_fallback_reason": "VPC output stale or missing", "last_vpc_output_s": "3.5"}
    mon = _Mon(sim=sim, sup=sup)

    def failure(node: str, enc_t: float = 1.45) -> launch.NodeFailure:
        return launch.NodeFailure(node, "died", "killed by SIGKILL", 9.0, enc_t + 2.0, enc_t, -9, "SIGKILL")

    f = failure("vpc_controller")
    launch.resolve_takeover(f, mon, {"vpc_controller"})  # type: ignore[arg-type]
    assert (f.last_output_s, f.regular_since_s, f.detected_s) == (1.5, 1.575, 1.9)
    assert f.took_over == ("regular control by resolution_supervisor from t=1.575 s to the end (VPC output stale "
                           "or missing); the supervisor lost its heartbeat at t=1.900 s")
    # A stretch of regular control that ended before the failure is not what took over.
    mon.diagnostics["resolution_supervisor"] = {**sup, "regular_fallback_until_s": "3.2", "lost_feature_ingest_at_s":
                                                "4.0"}
    mon.mode = "regular"
    g = failure("feature_ingest", enc_t=1.6)
    launch.resolve_takeover(g, mon, {"feature_ingest"})  # type: ignore[arg-type]
    assert g.regular_since_s is None and g.detected_s == 2.0 and g.last_output_s is None
    assert g.took_over.startswith("regular control by resolution_supervisor (in 'regular' mode: it was flying it")
    for node in ("resolution_supervisor", "mavlink_bridge"):
        h = failure(node)
        launch.resolve_takeover(h, mon, {node})  # type: ignore[arg-type]
        assert h.took_over == ("the autopilot's offboard-loss failsafe: no fresh setpoint reaches it "
                               "(autopilot mode HOLD, failsafe true at the end)")
    s = failure("quadrotor_sim")
    launch.resolve_takeover(s, mon, {"quadrotor_sim"})  # type: ignore[arg-type]
    assert s.took_over.startswith("nothing: the simulator is the flight")


def test_the_altitude_lost_after_a_failure() -> None:
    down = [(1.0, -10.0), (1.5, -10.2), (2.0, -9.7), (2.5, -9.9), (3.0, -10.4)]  # NED: down positive
    assert launch.altitude_loss(down, 1.6) == pytest.approx(0.5)  # from -10.2 at the failure down to -9.7
    assert launch.altitude_loss(down, 2.9) == 0.0  # it only climbed after
    assert launch.altitude_loss(down, 0.5) is None and launch.altitude_loss(down, 3.5) is None
    assert launch.altitude_loss(down, None) is None


def test_the_launchers_overrides_make_the_supervisor_watch_the_avoidance_nodes_heartbeats() -> None:
    from spiral_avoid.sim.encounters import generate_encounter

    ov = launch.Graph(launch.GraphConfig(encounter=generate_encounter("collision", 1), overtaking=True,
                                         offboard_port=14999)).overrides()
    assert ov["resolution_supervisor"]["ros__parameters"] == {
        "heartbeat_timeout_s": launch.SUPERVISOR_HEARTBEAT_TIMEOUT_S,
        "watched_nodes": "feature_ingest,avoidance_decision,vpc_controller"}
    for node in launch.AVOIDANCE_NODES:
        assert ov[node]["ros__parameters"]["diagnostics_period_s"] == launch.HEARTBEAT_PERIOD_S
    # a loss is seen within 0.5 s of the last report: 4 periods of silence, plus the 50 ms check
    assert launch.SUPERVISOR_HEARTBEAT_TIMEOUT_S + 0.05 <= 0.5
    assert launch.SUPERVISOR_HEARTBEAT_TIMEOUT_S >= 3 * launch.HEARTBEAT_PERIOD_S
    assert ov["avoidance_decision"]["ros__parameters"]["overtaking"] is True  # merged, not replaced


def test_k_s_and_the_plot_follow_the_users_control_period(tmp_path: Path) -> None:
    """The outcome's k_s (the supervisor's step index times T_s) and the plot's time axis use the T_s of
    the ``--params-file`` the nodes ran with, not the package's default."""
    import yaml

    from spiral_avoid.core.params import params_dir
    from spiral_avoid.sim.encounters import generate_encounter

    doc = yaml.safe_load((params_dir() / "spiral_avoid.yaml").read_text(encoding="utf-8"))
    doc["/**"]["ros__parameters"]["control_period_s"] = 0.05
    doc["/**"]["ros__parameters"]["image_period_s"] = 0.1
    user = tmp_path / "user.yaml"
    user.write_text(yaml.safe_dump(doc), encoding="utf-8")
    enc = generate_encounter("collision", 1)
    graph = launch.Graph(launch.GraphConfig(encounter=enc, domain_id=7, params_file=user, log_dir=tmp_path / "logs",
                                            plot_path=tmp_path / "f.png"))
    assert float(graph.params["resolution_supervisor"]["control_period_s"]) == 0.05
    mon = types.SimpleNamespace(
        sim=lambda: {"encounter_start_s": "1.0", "min_range_m": "0.9", "t_min_range_s": "2.0"},
        reference_stamp=2.0, diagnostics={"resolution_supervisor": {"k_s": "80"}}, mode_sim_t={},
        decision=None, min_j_psi=math.inf, encounter_json=None, bad_states=0,
    )
    rec = launch.outcome_record(mon, graph, status="finished", exit_codes={}, wall_s=1.0)  # type: ignore[arg-type]
    assert rec["k_s_stamp_s"] == pytest.approx(80 * 0.05) and rec["k_s_s"] == pytest.approx(80 * 0.05 - 1.0)
    assert rec["outcome"] == "successful"
    s = FlightSeries()
    for k in range(20, 60):  # the encounter starts at sim time 1.0 s = 20 periods of 0.05 s
        s.own[k * 50_000_000] = (0.0, 0.0, -10.0)
        s.intruder[k * 50_000_000] = (3.0, 0.0, -10.0)
    mon.flight = s
    mon.sim = lambda: {"encounter_start_s": "1.0"}
    plot = launch.write_plot(mon, graph)  # type: ignore[arg-type]
    assert plot["samples"] == 40 and plot["path"] == str(tmp_path / "f.png")
    assert plot["k_d"] == 20  # (2.0 s - 1.0 s) / 0.05 s; the package's 0.025 s would put it at 40
