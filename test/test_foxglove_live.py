"""Foxglove live view: a WebSocket client speaking the Foxglove WebSocket protocol (serverInfo, advertise,
subscribe, binary messageData) receives the flight's topics that real rclpy publishers send, as
ROS 2 CDR messages with complete ros2msg schemas; a bad or busy port is a one-line error (exit 2)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64, String
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from spiral_avoid import launch
from spiral_avoid.domain_lock import claim_domain
from spiral_avoid.nodes import topics
from spiral_avoid.viz.foxglove_layout import EPSILON_TOPIC, LAYOUT_PATH, default_epsilon, layout_topics, render
from spiral_avoid.viz.foxglove_live import LIVE_TOPICS, FoxgloveLive

ROOT = Path(__file__).resolve().parents[1]
SUBPROTOCOL = "foxglove.sdk.v1"
"""What foxglove-sdk's server speaks: the ws-protocol of ``foxglove.websocket.v1`` under its new name
(the SDK's handshake refuses the old one with HTTP 400); a client offers both, the server picks this."""
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
MESSAGE_DATA = 0x01  # binary opcode of messageData (ws-protocol spec)


def _recv_json(ws: ClientConnection, op: str, deadline: float) -> dict[str, Any]:
    while time.monotonic() < deadline:
        frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == op:
                return dict(msg)
    raise AssertionError(f"no {op} within the deadline")


def _poll(cond: Callable[[], bool], node: Node, executor: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        executor.spin_once(timeout_sec=0.02)
    return cond()


def test_client_receives_range_j_psi_mode_and_pose_from_real_publishers() -> None:
    domain = claim_domain()  # this test process's own: no other process publishes there
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    pub_node = Node("fake_graph", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(pub_node)
    pubs = {
        t.root_name: pub_node.create_publisher(cls, t.root_name, topics.qos_for(t))
        for t, cls in ((topics.TRUTH_RANGE, Float64), (topics.J_PSI, Float64), (topics.MODE, String),
                       (topics.TRUTH_OWN, PoseStamped))
    }
    live = FoxgloveLive(0)
    try:
        assert live.port > 0 and live.url == f"ws://127.0.0.1:{live.port}"
        assert live.attach(domain_id=domain)
        assert _poll(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), pub_node, executor, 10.0), (
            "the bridge did not subscribe to the published topics"
        )
        with connect(live.url, subprotocols=[LEGACY_SUBPROTOCOL, SUBPROTOCOL], open_timeout=5.0) as ws:  # type: ignore[list-item]
            assert ws.subprotocol == SUBPROTOCOL
            deadline = time.monotonic() + 10.0
            info = _recv_json(ws, "serverInfo", deadline)
            assert info["name"] == "spiral_avoid"
            adv = _recv_json(ws, "advertise", deadline)
            channels = {c["topic"]: c for c in adv["channels"]}
            assert set(channels) == {t.root_name for t in LIVE_TOPICS}
            for t in LIVE_TOPICS:
                c = channels[t.root_name]
                assert (c["encoding"], c["schemaEncoding"], c["schemaName"]) == ("cdr", "ros2msg", t.type_name)
            # Complete definitions: PoseStamped carries its dependencies, rosbag2-style.
            assert "MSG: geometry_msgs/Point" in channels[topics.TRUTH_OWN.root_name]["schema"]
            want = {topics.TRUTH_RANGE.root_name: Float64, topics.J_PSI.root_name: Float64,
                    topics.MODE.root_name: String, topics.TRUTH_OWN.root_name: PoseStamped}
            sub_topic = {i: name for i, name in enumerate(want, start=1)}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[name]["id"]} for i, name in sub_topic.items()
            ]}))
            got: dict[str, Any] = {}
            deadline = time.monotonic() + 10.0
            k = 0
            while len(got) < len(want) and time.monotonic() < deadline:
                k += 1
                pubs[topics.TRUTH_RANGE.root_name].publish(Float64(data=42.5))
                pubs[topics.J_PSI.root_name].publish(Float64(data=0.125))
                pubs[topics.MODE.root_name].publish(String(data="avoiding"))
                pose = PoseStamped()
                pose.header.frame_id = "odom_ned"
                pose.pose.position.x = 3.0
                pose.pose.position.z = -20.0
                pose.pose.orientation.w = 1.0
                pubs[topics.TRUTH_OWN.root_name].publish(pose)
                executor.spin_once(timeout_sec=0.0)
                end = time.monotonic() + 0.1
                while time.monotonic() < end:
                    try:
                        frame = ws.recv(timeout=0.02)
                    except TimeoutError:
                        continue
                    if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                        sub_id, log_ns = struct.unpack_from("<IQ", frame, 1)
                        assert log_ns > 0
                        name = sub_topic[sub_id]
                        got[name] = deserialize_message(frame[13:], want[name])
        assert set(got) == set(want), f"no message on {set(want) - set(got)} after {k} rounds"
        # A client that subscribes later gets the latched mode at once, as a late ROS 2 subscriber would.
        with connect(live.url, subprotocols=[SUBPROTOCOL], open_timeout=5.0) as ws:  # type: ignore[list-item]
            deadline = time.monotonic() + 5.0
            adv = _recv_json(ws, "advertise", deadline)
            mode_id = next(c["id"] for c in adv["channels"] if c["topic"] == topics.MODE.root_name)
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": mode_id}]}))
            late: Any = None
            while late is None and time.monotonic() < deadline:
                with contextlib.suppress(TimeoutError):
                    frame = ws.recv(timeout=0.1)
                    if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                        assert struct.unpack_from("<I", frame, 1)[0] == 7
                        late = deserialize_message(frame[13:], String)
            assert late is not None and late.data == "avoiding", late
        assert got[topics.TRUTH_RANGE.root_name].data == pytest.approx(42.5)
        assert got[topics.J_PSI.root_name].data == pytest.approx(0.125)
        assert got[topics.MODE.root_name].data == "avoiding"
        own = got[topics.TRUTH_OWN.root_name]
        assert own.header.frame_id == "odom_ned" and own.pose.position.z == pytest.approx(-20.0)
        rep = live.report()
        assert rep["port"] == live.port and rep["errors"] == []
        assert rep["messages"][topics.TRUTH_RANGE.root_name] >= 1
    finally:
        live.close()
        executor.shutdown(timeout_sec=1.0)
        pub_node.destroy_node()
        ctx.shutdown()
    # Stopped: nothing listens on the port any more (SO_REUSEADDR: the closed connection's TIME_WAIT
    # does not count, a listener would), within a deadline (the server stops on its own runtime).
    deadline = time.monotonic() + 3.0
    while True:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", live.port))
                s.listen()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
        time.sleep(0.05)


@pytest.mark.parametrize("port", ["70000", "-1", "x"])
def test_bad_port_is_one_line_exit_2(port: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        code = launch.main(["--foxglove", port, "--quiet"])
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--foxglove" in err


def test_port_in_use_is_one_line_exit_2_before_start(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code = launch.main(["--foxglove", str(port), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--foxglove {port}" in err and "in use" in err
    assert "started" not in err  # nothing started


def test_launcher_foxglove_serves_the_flight_to_a_websocket_client(tmp_path: Path) -> None:
    """``spiral-avoid-launch --foxglove 0``: the real launcher and graph (a short flight, ~15 s wall). Rate 1:
    J_psi* exists only while avoiding (k_d 1.1 s to k_s 2.2 s), and the bridge's subscriptions need a moment
    after the client's; at rate 2 that window was 0.55 s of wall time and was missed now and then."""
    env = dict(os.environ)
    env.pop("ROS_DOMAIN_ID", None)  # the launcher claims a free domain of its own (spiral_avoid.domain_lock)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    proc = subprocess.Popen(
        [sys.executable, "-m", "spiral_avoid.launch", "--seed", "150", "--rate", "1",
         "--duration", "4", "--foxglove", "0", "--json", "--quiet", "--log-dir", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT,
    )
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(proc.stderr or []), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60.0
        port = 0
        while not port and time.monotonic() < deadline and proc.poll() is None:
            for line in list(err):
                m = re.search(r"Foxglove live view on ws://127\.0\.0\.1:(\d+)", line)
                if m:
                    port = int(m.group(1))
            time.sleep(0.02)
        assert port, "".join(err)
        want = {topics.TRUTH_RANGE.root_name: Float64, topics.J_PSI.root_name: Float64, topics.MODE.root_name: String,
                topics.TRUTH_OWN.root_name: PoseStamped, topics.DECISION.root_name: DiagnosticStatus}
        got: dict[str, list[Any]] = {name: [] for name in want}
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                     open_timeout=10.0) as ws:
            adv = _recv_json(ws, "advertise", time.monotonic() + 10.0)
            channels = {c["topic"]: c["id"] for c in adv["channels"]}
            assert set(channels) == {t.root_name for t in LIVE_TOPICS}
            sub_topic = {i: name for i, name in enumerate(want, start=1)}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": channels[name]} for i, name in sub_topic.items()
            ]}))
            deadline = time.monotonic() + 90.0
            def complete() -> bool:  # J_psi* and the decision come with "avoiding": wait for all three
                return all(got.values()) and any(m.data == "avoiding" for m in got[topics.MODE.root_name])

            while time.monotonic() < deadline and not complete():
                try:
                    frame = ws.recv(timeout=1.0)
                except TimeoutError:
                    assert proc.poll() is None, f"the launcher ended before every channel delivered:\n{''.join(err)}"
                    continue
                except ConnectionClosed:
                    break
                if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    (sub_id,) = struct.unpack_from("<I", frame, 1)
                    name = sub_topic[sub_id]
                    got[name].append(deserialize_message(frame[13:], want[name]))
        out, _ = proc.communicate(timeout=90.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert all(got.values()), ({k: len(v) for k, v in got.items()}, "".join(err)[-3000:])
    ranges = [m.data for m in got[topics.TRUTH_RANGE.root_name]]
    assert all(math.isfinite(r) and 0.0 < r < 1000.0 for r in ranges)
    assert all(math.isfinite(m.data) and m.data >= 0.0 for m in got[topics.J_PSI.root_name])
    modes = {m.data for m in got[topics.MODE.root_name]}
    assert "avoiding" in modes and modes <= {"regular", "avoiding", "resolved"}, modes
    assert all(m.header.frame_id == "odom_ned" for m in got[topics.TRUTH_OWN.root_name])
    rec = json.loads(out.strip().splitlines()[-1])
    assert proc.returncode == 0 and rec["status"] == "finished", "".join(err)[-3000:]
    # The decision the client saw is the one the launcher reports.
    decision = {kv.key: kv.value for kv in got[topics.DECISION.root_name][-1].values}
    assert decision["branch"] == str(rec["decision"]["branch"]), (decision, rec["decision"])
    fox = rec["foxglove"]
    assert (fox["url"], fox["port"], fox["errors"]) == (f"ws://127.0.0.1:{port}", port, [])
    assert fox["messages"][topics.TRUTH_RANGE.root_name] >= len(ranges)


def test_the_shipped_layout_is_current_and_reads_only_topics_served_live_and_recorded() -> None:
    shipped = LAYOUT_PATH.read_text(encoding="utf-8")
    assert shipped == render(), "foxglove/spiral_avoid_layout.json is stale: python -m spiral_avoid.viz.foxglove_layout"
    layout = json.loads(shipped)
    used = layout_topics(layout)
    # What the brief asks the layout to show: tracks, range, J_psi*, mode, decision.
    assert {topics.TRUTH_OWN.root_name, topics.TRUTH_INTRUDER.root_name, topics.TRUTH_RANGE.root_name,
            topics.J_PSI.root_name, topics.MODE.root_name, topics.DECISION.root_name} <= used
    live = {t.root_name for t in LIVE_TOPICS}
    recorded = set(launch.graph_topics())  # what --record records
    assert used <= live and used <= recorded, (used - live, used - recorded)
    # Every panel of the mosaic has a config, and the J_psi* plot's epsilon is the supervisor's.
    ids = set(re.findall(r'"((?:3D|Plot|StateTransitions|RawMessages)![a-z0-9]+)"', json.dumps(layout["layout"])))
    assert ids == set(layout["configById"])
    (script,) = layout["userNodes"].values()
    assert f"epsilon: {default_epsilon()!r}" in script["sourceCode"]
    assert f'inputs = ["{topics.J_PSI.root_name}"]' in script["sourceCode"]
    assert f"{EPSILON_TOPIC}.epsilon" in json.dumps(layout["configById"]["Plot!jpsi"])


def test_a_failing_forward_is_logged_once_and_never_raised() -> None:
    """Failures of the live view stay in the live view: reported once, counted, no exception."""
    import io

    log = io.StringIO()
    with FoxgloveLive(0, log=log) as live:
        for _ in range(3):
            live.forward("/not/served", b"\x00\x01\x00\x00")  # no such channel: KeyError inside
        live.forward(topics.TRUTH_RANGE.root_name, b"\x00\x01\x00\x00" + struct.pack("<d", 1.0))
        rep = live.report()
    assert len(log.getvalue().splitlines()) == 1 and "/not/served" in log.getvalue()
    assert "the flight goes on" in log.getvalue()
    assert len(rep["errors"]) == 1 and rep["messages"][topics.TRUTH_RANGE.root_name] == 1


def test_foxglove_without_a_port_means_8765_and_other_flags_still_parse() -> None:
    args = launch.build_parser().parse_args(["--foxglove", "--quiet"])
    assert (args.foxglove, args.quiet) == (8765, True)
    assert launch.build_parser().parse_args(["--foxglove", "0"]).foxglove == 0
    assert launch.build_parser().parse_args([]).foxglove is None
