"""Two vehicles in one ROS domain: ``spiral-avoid-launch --namespace /uav1`` and ``/uav2``, run concurrently.

Each graph runs under its namespace (topics ``/uav1/...``, sim clock ``/uav1/clock``), and the
shared ``/diagnostics`` is matched by fully qualified node names, so the two flights must not see
each other: each launcher's decision, k_d and k_s are those of its own encounter flown in-process,
with the tolerances of ``test_launch_graph.py`` (same branch and k_d, k_s within 0.5 s), the two
encounters taking different branches (a graph that flew on the other's clock, inputs or setpoints
would not). A test node in the same domain sees each graph's nodes only under its namespace, and
nothing of the contract in the root namespace. Each records a bag: it holds its own namespace's
topics only and its own encounter, and replays (offline) to the same outputs.

Bounded: ``--duration 4`` of encounter time (k_s comes before 3 s in both) at rate 0.5, about 12 s of
wall time each once started; both start-ups overlap: about 30 s in all on this 2-core machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from std_msgs.msg import String

from spiral_avoid.bags.reader import read_bag
from spiral_avoid.bags.records import encounter_from_record
from spiral_avoid.bags.replay import main as replay_main
from spiral_avoid.campaign.encounter_run import EncounterRunner
from spiral_avoid.core.params import load_params
from spiral_avoid.domain_lock import claim_domain
from spiral_avoid.sim.encounters import EncounterConfig, generate_encounter

ROOT = Path(__file__).resolve().parents[1]
VEHICLES = {"/uav1": ("collision", 150), "/uav2": ("collision", 221)}
"""Namespace -> encounter: below/divergent (k_s 2.15 s) and above/static (k_s 2.925 s) in-process."""
DURATION_S = 4.0
RATE = 0.5
"""Half real time: two graphs (14 Python processes) share 2 cores; at rate 1 a loaded machine moved k_s by 0.6 s."""
K_S_TOL_S = 0.5
NODES = {"quadrotor_sim", "mavlink_bridge", "feature_ingest", "avoidance_decision", "vpc_controller",
         "resolution_supervisor", "recorder"}
TIMEOUT_S = 110.0


def in_process(kind: str, seed: int) -> Any:
    """The encounter and its in-process run; precondition: insensitive to the graph's 0-75 ms of extra latency."""
    params = load_params()
    enc = generate_encounter(kind, seed, EncounterConfig.from_params(params["quadrotor_sim"]))
    ref = EncounterRunner(params).run(enc)
    assert ref.k_s_s is not None and ref.k_s_s < DURATION_S - 0.5, ref
    for extra in (0.025, 0.075):
        delayed = {k: dict(v) for k, v in params.items()}
        delayed["quadrotor_sim"]["thrust_delay_s"] += extra
        delayed["quadrotor_sim"]["yaw_rate_cmd_delay_s"] += extra
        d = EncounterRunner(delayed).run(enc)
        assert (d.decision_branch, d.k_d_s) == (ref.decision_branch, ref.k_d_s), (kind, seed, extra)
        assert d.k_s_s is not None and abs(d.k_s_s - ref.k_s_s) < K_S_TOL_S, (kind, seed, extra, d.k_s_s)
    return enc, ref


def env(domain: int) -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in e.get("PYTHONPATH", "").split(os.pathsep) if p]])
    e["ROS_DOMAIN_ID"] = str(domain)
    e["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    e.pop("ROS_LOCALHOST_ONLY", None)
    return e


class GraphProbe:
    """A plain node in the launchers' domain listing the graph, as ``ros2 node list`` / ``ros2 topic list`` do."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("namespace_probe", context=self.context)

    def nodes(self) -> set[tuple[str, str]]:
        return set(self.node.get_node_names_and_namespaces())

    def topics(self) -> set[str]:
        return {name for name, _ in self.node.get_topic_names_and_types()}

    def close(self) -> None:
        from rclpy.utilities import try_shutdown

        self.node.destroy_node()  # type: ignore[no-untyped-call]
        try_shutdown(context=self.context)


CHECKED_TOPICS = ("camera/bearing", "vehicle/attitude", "setpoint/active", "sim/encounter", "clock")
"""Topics that must exist under each namespace and not in the root one."""


def test_two_namespaced_graphs_in_one_domain_fly_their_own_encounters(tmp_path: Path) -> None:
    refs = {ns: in_process(kind, seed) for ns, (kind, seed) in VEHICLES.items()}
    assert refs["/uav1"][1].decision_branch != refs["/uav2"][1].decision_branch  # cross-talk would show
    domain = claim_domain()
    procs: dict[str, subprocess.Popen[str]] = {}
    for ns, (kind, seed) in VEHICLES.items():
        name = ns.strip("/")
        procs[ns] = subprocess.Popen(
            [sys.executable, "-m", "spiral_avoid.launch", "--namespace", ns, "--domain-id", str(domain),
             "--encounter", kind, "--seed", str(seed), "--duration", str(DURATION_S), "--rate", str(RATE),
             "--json", "--quiet",
             "--record", str(tmp_path / f"bag_{name}"), "--log-dir", str(tmp_path / f"log_{name}")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(domain), cwd=ROOT,
        )
    probe = GraphProbe(domain)
    seen_nodes: set[tuple[str, str]] = set()
    seen_topics: set[str] = set()
    try:
        # While both fly: every node of each graph under its namespace (polled until all are seen or both exit).
        want = {(n, ns) for n in NODES for ns in VEHICLES}
        # a node's publishers are discovered after the node itself: poll until both are all seen
        want_topics = {f"{ns}/{rel}" for rel in CHECKED_TOPICS for ns in VEHICLES}
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and not (want <= seen_nodes and want_topics <= seen_topics):
            seen_nodes |= probe.nodes()
            seen_topics |= probe.topics()
            if all(p.poll() is not None for p in procs.values()):
                break
            time.sleep(0.2)
        seen_topics |= probe.topics()
    finally:
        probe.close()
        outs = {}
        for ns, p in procs.items():
            try:
                outs[ns] = p.communicate(timeout=max(5.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                outs[ns] = p.communicate()
    assert want <= seen_nodes, f"missing from the graph: {sorted(want - seen_nodes)}"
    ours = {(n, ns) for n, ns in seen_nodes if n in NODES}
    assert ours == want, f"a node outside its namespace: {sorted(ours - want)}"
    for rel in CHECKED_TOPICS:
        assert {f"{ns}/{rel}" for ns in VEHICLES} <= seen_topics, (rel, sorted(seen_topics))
        assert f"/{rel}" not in seen_topics, f"/{rel} is in the root namespace"

    for ns, (_, seed) in VEHICLES.items():
        stdout, stderr = outs[ns]
        enc, ref = refs[ns]
        assert stdout.strip(), stderr[-3000:]
        rec = json.loads(stdout.strip().splitlines()[-1])
        context = f"{ns}: {json.dumps({k: rec.get(k) for k in ('status', 'sim', 'log_dir')})}\n{stderr[-3000:]}"
        assert procs[ns].returncode == 0 and rec["status"] == "finished", context
        assert rec["namespace"] == ns and f"namespace {ns}" in stderr, context
        # What this graph's simulator published is this launcher's encounter, not the other's.
        assert rec["encounter"] == rec["encounter_received"] == enc.to_dict(), context
        assert rec["sim"]["start_reason"] == "armed in OFFBOARD" and rec["sim"]["steps_own_controller"] == "0", context
        assert rec["decision"]["branch"] == ref.decision_branch, context
        assert rec["k_d_s"] == pytest.approx(ref.k_d_s, abs=1e-9), context
        assert rec["k_s_s"] is not None and abs(rec["k_s_s"] - ref.k_s_s) < K_S_TOL_S, (rec["k_s_s"], ref.k_s_s,
                                                                                          context)
        assert rec["recording_complete"] is True, context

        # The bag: this namespace's topics only (read as the root namespace's), its own encounter record.
        bag_dir = tmp_path / f"bag_{ns.strip('/')}"
        bag = read_bag(bag_dir)
        assert bag.namespace == ns and not bag.problems, (bag.namespace, bag.problems)
        other = next(o for o in VEHICLES if o != ns)
        meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        recorded = {t["topic_metadata"]["name"] for t in meta["topics_with_message_count"]}
        assert f"{ns}/camera/bearing" in recorded and not any(t.startswith(other + "/") for t in recorded), recorded
        (first,) = bag.on("/sim/encounter")[:1]
        msg = bag.decode(first)
        assert isinstance(msg, String) and json.loads(msg.data)["seed"] == seed
        assert f"{ns}/sim/encounter_record" in recorded and "/sim/encounter_record" not in recorded, recorded
        (typed,) = bag.on("/sim/encounter_record")  # its typed twin, read as the root namespace's too
        assert encounter_from_record(typed.data).seed == seed
        # Replay (offline) reads the namespaced bag with no --map: its inputs, the recorded outputs, and this
        # vehicle's statuses on the shared /diagnostics (the sim's encounter start, the supervisor's k_s).
        # (The setpoint verdict's tolerance for graph bags is not this test's business.)
        report = tmp_path / f"replay_{ns.strip('/')}.json"
        assert replay_main([str(bag_dir), "--no-bag", "--report", str(report)]) in (0, 1)
        rep = json.loads(report.read_text())
        assert rep["namespace"] == ns and all(n > 0 for n in rep["inputs"].values()), rep
        assert rep["encounter_start_s"] is not None, rep
        assert rep["recorded"]["decision"] == rep["decision"]["branch"] == ref.decision_branch, rep
        assert rep["recorded"]["k_d"] == rep["k_d"] and rep["recorded"]["k_s"] is not None, rep


# --- the naming rules, pure ----------------------------------------------------------------------


@pytest.mark.parametrize(("given", "expected"), [("", ""), ("/", ""), ("/uav1", "/uav1"),
                                                 ("/fleet/uav_2", "/fleet/uav_2"), ("/_a", "/_a")])
def test_a_valid_namespace_is_normalized(given: str, expected: str) -> None:
    from spiral_avoid.nodes.naming import check_namespace

    assert check_namespace(given) == expected


@pytest.mark.parametrize("bad", ["uav1", "/uav1/", "/a//b", "/uav-1", "/1uav", "/uav 1", "/~", "/" + "a" * 200])
def test_an_invalid_namespace_is_refused_and_rcl_agrees(bad: str) -> None:
    from rclpy.exceptions import InvalidNamespaceException
    from rclpy.validate_namespace import validate_namespace

    from spiral_avoid.nodes.naming import check_namespace

    with pytest.raises(ValueError):
        check_namespace(bad)
    if len(bad) < 200:  # rcl's own limit is longer; ours leaves room for the contract's names
        with pytest.raises(InvalidNamespaceException):
            validate_namespace(bad)


def test_status_names_are_fully_qualified_and_unchanged_in_the_root_namespace() -> None:
    from spiral_avoid.nodes.naming import clock_topic, ros_args, status_name

    assert status_name("/", "quadrotor_sim") == status_name("", "quadrotor_sim") == "quadrotor_sim"
    assert status_name("/uav1", "quadrotor_sim") == "uav1/quadrotor_sim"
    assert status_name("/uav1", "/uav2/quadrotor_sim") == "uav2/quadrotor_sim"  # absolute: as given
    assert ros_args("") == [] and clock_topic("") == "/clock"
    assert ros_args("/uav1") == ["-r", "__ns:=/uav1", "-r", "/clock:=/uav1/clock"]
    assert clock_topic("/uav1") == "/uav1/clock"


def test_contract_names_resolve_in_a_namespace_and_the_root_is_unchanged() -> None:
    from spiral_avoid import launch
    from spiral_avoid.nodes import topics

    assert topics.CAMERA_BEARING.name == "camera/bearing" and topics.CAMERA_BEARING.root_name == "/camera/bearing"
    assert topics.CAMERA_BEARING.resolved("/uav1") == "/uav1/camera/bearing"
    assert topics.CLOCK.resolved("/uav1") == topics.CLOCK.root_name == "/clock"
    assert topics.DIAGNOSTICS.resolved("/uav1") == "/diagnostics"
    root = launch.graph_topics()
    assert "/camera/bearing" in root and "/clock" in root and all(t.startswith("/") for t in root)
    uav1 = launch.graph_topics("/uav1")
    assert uav1 == [f"/uav1{t}" for t in root]
    assert launch.namespaced_sections({"/**": 1, "feature_ingest": 2}, "/uav1") == {"/**": 1, "/uav1/feature_ingest": 2}
    assert launch.namespaced_sections({"feature_ingest": 2}, "") == {"feature_ingest": 2}


def test_a_bag_reader_strips_one_namespace_and_names_several() -> None:
    from spiral_avoid.bags.reader import detect_namespace

    problems: list[str] = []
    names = ["/uav1/camera/bearing", "/uav1/clock", "/uav1/extra", "/diagnostics", "/rosout"]
    ns, renamed = detect_namespace(names, problems)
    assert (ns, problems) == ("/uav1", [])
    assert renamed == {"/uav1/camera/bearing": "/camera/bearing", "/uav1/clock": "/clock", "/uav1/extra": "/extra"}
    assert detect_namespace(["/camera/bearing", "/uav1/camera/bearing"], problems) == ("", {})  # a root bag
    ns, renamed = detect_namespace(["/uav1/camera/bearing", "/uav2/vehicle/attitude"], problems)
    assert (ns, renamed) == ("", {}) and "several namespaces (/uav1, /uav2)" in problems[-1]
