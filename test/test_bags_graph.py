"""Through the node graph: record a seeded encounter flown by the launcher, and replay bags into the graph.

Tolerance of graph replay against offline replay (stated here, measured on this machine):
the same decision and ``k_d``; ``k_s`` within 2 control steps; up to ``k_s``, the graph's
setpoint equals the offline setpoint of the same step or of the step before within 0.01 N and
0.01 rad/s for at least 95 % of the steps; and from ``k_d`` to ``k_s`` it equals the offline setpoint
of the same step to 1e-9 for at least 95 % of the steps. The supervisor and the VPC tick on the same
``/clock`` update, and the supervisor waits for the VPC output of its own step (lock step, see
``resolution_supervisor``), so while avoiding it applies the command of the same step as the
in-process pipeline (and offline replay) does: measured, every avoiding step of seed 107 (89/89;
of the earlier seed 0, 134/134) to 1e-9. The replay starts the supervisor with a long wait
(``SUPERVISOR_WAIT_S``, 0.2 s of wall time; half a control period in flight, which a loaded CI
machine overran in 11 of 134 steps);
a step whose wait still expired flies the previous step's command, the report counts those, and
the one-step slack is for them. The 0.01 covers regular control: before ``k_d`` the graph's
heading hold starts from a heading sampled at another step (about 2e-4 rad/s of yaw-rate offset
on the earlier seed 0), and after ``k_s`` it holds the heading it had when it resumed.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import signal
import struct
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from bag_fixtures import ROOT, child_env, filtered_copy, flight_bag, mcap_file, python
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from procfs import cmdline, proc_stats
from rosbags.highlevel import AnyReader

from spiral_avoid.bags.reader import read_bag
from spiral_avoid.bags.records import encounter_from_record
from spiral_avoid.bags.replay import main as replay_main

GRAPH_SEED = 107
GRAPH_DURATION_S = 8.0
GRAPH_RATE = 2.0
K_S_SLACK_GRAPH_RUN = 4
"""Control steps (0.1 s) between the graph's k_s and offline replay's k_s on the graph's own recording."""
pytestmark = pytest.mark.skipif(not (ROOT / "spiral_avoid" / "launch.py").exists(), reason="no launcher yet")


@pytest.fixture(scope="module")
def graph_bag(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict[str, Any]]]:
    """The launcher flying a seeded encounter with ``--record`` (and ``--plot``): (bag dir, outcome record)."""
    tmp = tmp_path_factory.mktemp("graph")
    env = child_env()
    launch = subprocess.run(
        [python(), "-m", "spiral_avoid.launch", "--encounter", "collision", "--seed", str(GRAPH_SEED),
         "--rate", str(GRAPH_RATE), "--duration", str(GRAPH_DURATION_S), "--domain-id", env["ROS_DOMAIN_ID"],
         "--record", str(tmp / "bag"), "--plot", str(tmp / "flight.png"),
         "--json", "--quiet", "--log-dir", str(tmp / "logs")],
        capture_output=True, text=True, env=env, timeout=240,
    )
    assert launch.returncode == 0, launch.stderr[-2000:]
    outcome = json.loads(launch.stdout.strip().splitlines()[-1])
    outcome["_stdout"] = launch.stdout
    yield tmp / "bag", outcome


def test_graph_recording_is_a_readable_rosbag2_bag(graph_bag: tuple[Path, dict[str, Any]]) -> None:
    path, _ = graph_bag
    bag = read_bag(path)
    assert not bag.damaged
    for topic in ("/camera/bearing", "/vehicle/attitude", "/vehicle/velocity", "/clock", "/setpoint/active",
                  "/avoidance/decision", "/avoidance/reference", "/supervisor/mode", "/sim/encounter",
                  "/sim/range", "/diagnostics"):
        assert bag.topics[topic].count > 0, topic
    with AnyReader([path]) as reader:
        n = sum(1 for conn, _, raw in reader.messages() if reader.deserialize(raw, conn.msgtype) is not None)
    assert n == len(bag.messages)
    with mcap_file(path).open("rb") as f:
        decoded = sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert decoded == len(bag.messages)
    # log time = the recorder's sim clock at arrival: the sim sends the data of t_k just before /clock = t_k,
    # so it is one control period behind the stamp, or a few periods ahead if delivery lags
    lags = []
    for m in bag.on("/camera/bearing"):
        st = bag.decode(m).header.stamp
        lags.append(m.log_time_ns - (st.sec * 10**9 + st.nanosec))
    lags.sort()
    assert -25_000_000 <= lags[len(lags) // 2] <= 100_000_000


def _stamp(bag: Any, m: Any) -> int:
    st = bag.decode(m).header.stamp
    return int(st.sec) * 10**9 + int(st.nanosec)


CONTROL_PERIOD_S = 0.025
IMAGE_PERIOD_S = 0.1


def test_the_launcher_records_the_whole_run_and_its_replay_command_reproduces_the_decision(
        graph_bag: tuple[Path, dict[str, Any]], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path, outcome = graph_bag
    # The recorder was a child of the launcher, stopped last and cleanly: a closed bag with its metadata.
    assert set(outcome["nodes_exit_codes"]) == {"recorder", "quadrotor_sim", "mavlink_bridge", "feature_ingest",
                                                "avoidance_decision", "vpc_controller", "resolution_supervisor"}
    assert outcome["nodes_exit_codes"]["recorder"] == 0
    # The graph was stopped only once the recorder had every message the sim published.
    assert outcome["recording_complete"] is True
    # The sim waited for the recorder (and the monitor): it started on OFFBOARD, not on a start-up timeout.
    assert outcome["sim"]["start_reason"] == "armed in OFFBOARD"
    assert outcome["bag"] == str(path)
    bag = read_bag(path)
    assert not bag.damaged and (path / "metadata.yaml").is_file()
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == len(bag.messages)
    assert outcome["recorder_summary"].startswith(f"recorded {len(bag.messages)} messages")
    # The encounter: its exact record, and every camera frame from the encounter's first instant on, because
    # sim time started only once the recorder reported (inputs from the pre-roll are there too).
    assert json.loads(bag.decode(bag.on("/sim/encounter")[0]).data) == outcome["encounter"]
    # the recorder adds the bag-only typed twin (msg_defs/EncounterRecord.msg) of that JSON
    (record,) = bag.on("/sim/encounter_record")
    assert encounter_from_record(record.data).to_dict() == outcome["encounter"]
    start_ns = round(outcome["encounter_start_sim_s"] * 1e9)
    frames = sorted(_stamp(bag, m) for m in bag.on("/camera/bearing"))
    assert len(frames) == int(outcome["sim"]["frames"]) == round(GRAPH_DURATION_S / IMAGE_PERIOD_S)
    assert frames[0] == start_ns
    for topic in ("/vehicle/attitude", "/vehicle/velocity"):
        stamps = sorted(_stamp(bag, m) for m in bag.on(topic))
        assert stamps[0] < start_ns, topic
        assert sum(1 for s in stamps if s >= start_ns) >= round(GRAPH_DURATION_S / CONTROL_PERIOD_S), topic
    # The printed replay command, run as printed, takes the launcher's decision.
    assert outcome["replay_command"] == f"spiral-avoid-replay {path}"
    assert f"replay it with: spiral-avoid-replay {path}" in outcome["_stdout"]
    argv = shlex.split(outcome["replay_command"])
    code = replay_main([*argv[1:], "--no-bag", "--report", str(tmp_path / "r.json")])
    capsys.readouterr()
    assert code == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["decision"]["branch"] == outcome["decision"]["branch"]
    fused = {_stamp(bag, m) for m in bag.on("/avoidance/features")}
    if all(f in fused for f in frames):  # the live graph fused every frame: the very same k_d
        assert rep["k_d_s"] == pytest.approx(outcome["k_d_s"], abs=1e-9)
    else:
        assert rep["k_d_s"] <= outcome["k_d_s"] + 1e-9


def test_the_launcher_plots_the_flight_from_every_instant(graph_bag: tuple[Path, dict[str, Any]]) -> None:
    import matplotlib.image

    path, outcome = graph_bag
    png = path.parent / "flight.png"
    plot = outcome["plot"]
    assert plot["path"] == str(png)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and struct.unpack(">II", data[16:24]) == (1210, 880)
    assert len(data) > 40_000
    img = matplotlib.image.imread(png)[:, :, :3]
    drawn = (img < 0.9).any(axis=2).mean()
    red = ((img[:, :, 0] > 0.8) & (img[:, :, 1] < 0.3) & (img[:, :, 2] < 0.3)).sum()  # intruder, r_min
    green = ((img[:, :, 1] > 0.4) & (img[:, :, 0] < 0.2) & (img[:, :, 2] < 0.2)).sum()  # k_s marks
    assert drawn > 0.03 and red > 500 and green > 200, (drawn, red, green)
    # One sample per control instant of the encounter (0 .. duration), as the sim published them.
    bag = read_bag(path)
    start_ns = round(outcome["encounter_start_sim_s"] * 1e9)
    own = [s for s in (_stamp(bag, m) for m in bag.on("/sim/own/pose")) if s >= start_ns]
    instants = round(GRAPH_DURATION_S / CONTROL_PERIOD_S) + 1
    assert plot["samples"] == instants == len(own) == int(outcome["sim"]["instants"])
    assert plot["k_d"] == round(outcome["k_d_s"] / CONTROL_PERIOD_S)
    assert plot["k_s"] == round(outcome["k_s_s"] / CONTROL_PERIOD_S)
    # Every J_psi* the supervisor published is plotted on its own step (from /supervisor/state).
    assert plot["j_psi_samples"] == bag.topics["/supervisor/j_psi"].count, plot
    assert plot["bad_states"] == 0 and plot["states_received"] >= plot["samples"], plot
    states = [bag.decode(m) for m in bag.on("/supervisor/state")]
    assert all(round(_stamp(bag, m) / (CONTROL_PERIOD_S * 1e9)) == int(st.position[0])
               for m, st in zip(bag.on("/supervisor/state"), states, strict=True))


def test_offline_replay_reproduces_the_graph_run(graph_bag: tuple[Path, dict[str, Any]], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path, outcome = graph_bag
    bag = read_bag(path)
    fused = {_stamp(bag, m) for m in bag.on("/avoidance/features")}
    rejected = [m for m in bag.on("/camera/bearing") if _stamp(bag, m) not in fused]
    with capsys.disabled():
        print(f"\ngraph run: feature_ingest rejected {len(rejected)} of {bag.topics['/camera/bearing'].count} frames")
    # The recording as it is: offline replay fuses every frame (all attitude samples are known
    # offline), so it can only detect earlier than the live graph, never later.
    code = replay_main([str(path), "--no-bag", "--report", str(tmp_path / "r.json")])
    assert code == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["encounter"]["seed"] == GRAPH_SEED
    assert rep["encounter_start_s"] == pytest.approx(outcome["encounter_start_sim_s"])
    # a graph bag is judged with the graph's tolerance, which the report states with its reason; when the live
    # graph fused every frame, decision and k_d agree exactly (what may differ is after the stop: seed 107's
    # J_psi* crawls along epsilon, and regular control after k_s starts from another state)
    assert rep["tolerance"]["k_s_steps"] == 3 and "node graph" in rep["tolerance"]["why"]
    if not rejected:
        assert not [d for d in rep["differences"] if d.startswith(("decision", "k_d"))], rep["differences"]
    assert rep["recorded"]["decision"] == outcome["decision"]["branch"]
    assert rep["recorded"]["k_d_s"] == pytest.approx(outcome["k_d_s"], abs=1e-9)
    assert rep["k_d_s"] <= outcome["k_d_s"] + 1e-9
    # Given the frames the graph fused, offline replay reproduces its decision, k_d and k_s.
    fused_only = filtered_copy(bag, tmp_path / "fused", lambda m: m.topic != "/camera/bearing"
                               or _stamp(bag, m) in fused)
    code = replay_main([str(fused_only), "--no-bag", "--report", str(tmp_path / "f.json")])
    capsys.readouterr()
    assert code == 0
    rep = json.loads((tmp_path / "f.json").read_text())
    assert rep["decision"]["branch"] == outcome["decision"]["branch"] == rep["recorded"]["decision"]
    assert rep["k_d_s"] == pytest.approx(outcome["k_d_s"], abs=1e-9)
    assert rep["k_d"] == rep["recorded"]["k_d"]
    assert rep["time_base"]["name"] == "encounter"  # the simulator's status is in a graph bag
    assert outcome["k_s_s"] is not None
    assert rep["recorded"]["k_s_s"] == pytest.approx(outcome["k_s_s"], abs=1e-9)
    # k_s: the live graph's VPC works on features extrapolated from the last frame and on telemetry, and
    # when its output of a step is late (a loaded machine) the supervisor flies that step with the previous
    # step's output, or regular control without evaluating J_psi* when none is fresh, which can only delay
    # k_s. Offline replay evaluates every step.
    stale = _supervisor_counter(bag, "dropped_stale_vpc_output")
    with capsys.disabled():
        print(f"graph run: k_s graph {rep['recorded']['k_s']}, offline {rep['k_s']}; "
              f"supervisor steps without a fresh VPC output: {stale}")
    assert rep["k_s"] <= rep["recorded"]["k_s"] + 2
    if stale == 0:
        assert abs(rep["k_s"] - rep["recorded"]["k_s"]) <= K_S_SLACK_GRAPH_RUN


def _supervisor_counter(bag: Any, key: str) -> int:
    """Last value of a resolution_supervisor counter on /diagnostics (0 if never reported)."""
    value = 0
    for m in bag.on("/diagnostics"):
        for st in bag.decode(m).status:
            if st.name == "resolution_supervisor":
                for kv in st.values:
                    if kv.key == key:
                        value = int(kv.value)
    return value


def _setpoints(path: Path) -> dict[int, tuple[float, float]]:
    bag = read_bag(path)
    out = {}
    for m in bag.on("/setpoint/active"):
        msg = bag.decode(m)
        out[round((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec) / 25e6)] = (
            float(msg.position[0]), float(msg.position[1]))
    return out


def _child_pids(module: str) -> list[int]:
    """Pids of this process's children running ``python -m <module>``."""
    me = os.getpid()
    return [pid for pid, fields in proc_stats() if int(fields[1]) == me and module.encode() in cmdline(pid)]


class Stalls(threading.Thread):
    """Stop each child process running one of ``modules`` in turn for ``stop_s``, then all run for
    ``gap_s`` (SIGSTOP/SIGCONT): a loaded machine on demand."""

    def __init__(self, *modules: str, stop_s: float = 0.03, gap_s: float = 0.02) -> None:
        super().__init__(daemon=True)
        self.modules, self.stop_s, self.gap_s = modules, stop_s, gap_s
        self.done = threading.Event()
        self.stalls = 0

    def run(self) -> None:
        while not self.done.is_set():
            for pid in (pid for m in self.modules for pid in _child_pids(m)):
                try:
                    os.kill(pid, signal.SIGSTOP)
                    self.done.wait(self.stop_s)
                finally:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGCONT)
                self.stalls += 1
            self.done.wait(self.gap_s)

    def __enter__(self) -> Stalls:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.done.set()
        self.join()


def test_graph_replay_agrees_with_offline_replay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "flight"
    flight_bag(bag, duration_s=GRAPH_DURATION_S)
    code = replay_main([str(bag), "--out", str(tmp_path / "off"), "--report", str(tmp_path / "off.json")])
    assert code == 0
    # The VPC is stopped for 30 ms in every 50 ms, longer than a control period (a loaded machine): the
    # replay stays in lock step (the supervisor waits for the VPC's output of its step) and the VPC takes
    # the inputs queued before it computes, so the graph still flies every step's own command. Measured:
    # with the supervisor's flight wait (12.5 ms) 110/134; before the nodes took queued inputs first,
    # 123/134 in 3 of 10 runs (feature_ingest paired a frame with an older attitude).
    with Stalls("spiral_avoid.nodes.vpc_controller") as stalls:
        code = replay_main([str(bag), "--mode", "graph", "--start-nodes", "--rate", "50", "--settle", "1.5",
                            "--out", str(tmp_path / "graph"), "--report", str(tmp_path / "graph.json")])
    capsys.readouterr()
    assert code == 0
    assert stalls.stalls >= 10
    off = json.loads((tmp_path / "off.json").read_text())
    gr = json.loads((tmp_path / "graph.json").read_text())
    assert gr["mode"] == "graph" and gr["inputs"] == off["inputs"]
    assert gr["decision"]["branch"] == off["decision"]["branch"]
    assert gr["decision"]["sigma_ref"] == pytest.approx(off["decision"]["sigma_ref"], abs=1e-12)
    assert gr["k_d"] == off["k_d"]
    assert off["k_s"] is not None and abs(gr["k_s"] - off["k_s"]) <= 2
    a, g = _setpoints(tmp_path / "off"), _setpoints(tmp_path / "graph")
    assert len(set(a) & set(g)) >= 0.95 * len(a)
    # Up to the stop: afterwards regular control holds the heading of the (maybe one step later) k_s.
    end = min(off["k_s"], gr["k_s"])
    common = [k for k in g if k in a and k - 1 in a and k <= end]

    def close(x: tuple[float, float], y: tuple[float, float]) -> bool:
        return abs(x[0] - y[0]) <= 0.01 and abs(x[1] - y[1]) <= 0.01

    matched = sum(1 for k in common if close(g[k], a[k]) or close(g[k], a[k - 1]))
    # While avoiding, the supervisor steps in lock step with the VPC: the setpoint of the same step, exactly.
    avoiding = [k for k in common if k >= off["k_d"]]
    same = sum(1 for k in avoiding if max(abs(g[k][0] - a[k][0]), abs(g[k][1] - a[k][1])) <= 1e-9)
    with capsys.disabled():
        print(f"\ngraph replay: {matched}/{len(common)} setpoints up to k_s within tolerance; while avoiding "
              f"{same}/{len(avoiding)} equal to the same step's to 1e-9; k_s offline {off['k_s']}, graph {gr['k_s']}; "
              f"VPC stalled {stalls.stalls} times, supervisor waits expired {gr['supervisor_waits_expired']}")
    # A step whose wait expired (the VPC output of its step came more than SUPERVISOR_WAIT_S late) flies the
    # previous step's command, and the report says how many there were; on an unloaded machine none.
    n_expired = gr["supervisor_waits_expired"]
    assert (n_expired > 0) == any("wait for the VPC output" in p for p in gr["problems"])
    unequal = {k: (g[k][0] - a[k][0], g[k][1] - a[k][1], g[k] == a[k - 1]) for k in avoiding
               if max(abs(g[k][0] - a[k][0]), abs(g[k][1] - a[k][1])) > 1e-9}
    # DDS orders messages per writer only: a message of one node may reach another after a /clock (the
    # replayer's) published later, e.g. the reference at k_d (then the supervisor flies k_d under regular
    # control) or a frame's features (then the VPC predicts from the frame before): rare, so a little slack.
    unexplained = [k for k in unequal if k != off["k_d"]]
    assert same >= 0.95 * len(avoiding) and len(unexplained) <= n_expired + 2, (
        f"{same}/{len(avoiding)} avoiding steps equal, {n_expired} waits expired; "
        f"step: (thrust diff, yaw-rate diff, previous step's?) {unequal}")
    assert matched >= 0.95 * len(common), f"{matched}/{len(common)} steps within tolerance"
