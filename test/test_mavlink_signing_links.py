"""MAVLink 2 signing wired end to end: the SITL server, the offboard client, their nodes and the launcher.

Real UDP on loopback, bounded loops. A :class:`Relay` sits between the client and the server's offboard
link, forwards every datagram and keeps a copy: frames *captured on the wire* are what the replay cases
send back, from the very address the server latched, so only the signature can stop them.
"""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import node_harness  # noqa: F401  (a ROS domain of this test process's own, inherited by the children)
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from node_harness import Harness, counter, node_status, sim_time_overrides, status_value
from pymavlink.dialects.v20 import common as mavlink2
from rclpy.parameter import Parameter

from spiral_avoid import launch
from spiral_avoid.mavlink.autopilot import OffboardAutopilot
from spiral_avoid.mavlink.client import HandshakeState, OffboardClient, Reject, SendResult, run_offboard_handshake
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.signing import SigningConfig, SigningState, signature_fields
from spiral_avoid.mavlink.sitl import SitlMavlinkServer
from spiral_avoid.mavlink.testing import StubVehicle, run_until
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import NodeConfigError
from spiral_avoid.nodes.mavlink_bridge import MavlinkBridgeNode
from spiral_avoid.nodes.quadrotor_sim import QuadrotorSimNode

ROOT = Path(__file__).resolve().parents[1]
THRUST_A, THRUST_B, YAW = 6.0, 6.47, 0.05
ATTITUDE_TARGET_ID = mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
COMMAND_LONG_ID = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG


def write_key(path: Path) -> Path:
    path.write_bytes(os.urandom(32))
    path.chmod(0o600)
    return path


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    return write_key(tmp_path / "link.key")


def signing(key: Path, tmp: Path, name: str, link_id: int) -> SigningConfig:
    return SigningConfig.from_files(key, link_id=link_id, timestamp_file=tmp / f"{name}.json")


def msgid(frame: bytes) -> int:
    return int.from_bytes(frame[7:10], "little")


def flip_and_fix_crc(frame: bytes, index: int, crc_extra: int) -> bytes:
    """Flip one payload byte and recompute the CRC, as an attacker without the key can (the signature stays)."""
    buf = bytearray(frame)
    buf[index] ^= 0x01
    n = 10 + buf[1]
    crc = mavlink2.x25crc(bytes(buf[1:n]))
    crc.accumulate(bytes([crc_extra]))
    buf[n : n + 2] = crc.crc.to_bytes(2, "little")
    return bytes(buf)


class Relay:
    """A UDP hop between the client and the server's offboard link that records both directions.

    The server sends to (and latches) the relay's address, the client learns it as the autopilot; ``inject``
    sends bytes from that same address, as an attacker on the path would.
    """

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.server: tuple[str, int] | None = None
        self.client: tuple[str, int] | None = None
        self.to_server: list[bytes] = []
        self.to_client: list[bytes] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def addr(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()
        return str(host), int(port)

    def connect(self, server_port: int, client_port: int) -> None:
        with self._lock:
            self.server, self.client = ("127.0.0.1", server_port), ("127.0.0.1", client_port)

    def _run(self) -> None:
        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.02)[0]:
                continue
            try:
                data, src = self.sock.recvfrom(65535)
            except OSError:
                return
            with self._lock:
                if src == self.client and self.server is not None:
                    self.to_server.append(data)
                    self.sock.sendto(data, self.server)
                elif src == self.server and self.client is not None:
                    self.to_client.append(data)
                    self.sock.sendto(data, self.client)

    def captured(self, direction: str, msg_id: int | None = None) -> list[bytes]:
        with self._lock:
            frames = list(self.to_server if direction == "to_server" else self.to_client)
        return [f for f in frames if msg_id is None or msgid(f) == msg_id]

    def inject(self, frames: list[bytes], *, to: str = "server") -> None:
        with self._lock:
            dest = self.server if to == "server" else self.client
        assert dest is not None
        for f in frames:
            self.sock.sendto(f, dest)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


class SignedRig:
    """A background signed SITL server and a signed client, through a :class:`Relay`."""

    def __init__(self, key: Path, tmp: Path, *, client_key: Path | None = None) -> None:
        self.relay = Relay()
        self.vehicle = StubVehicle()
        # a short proof-of-life stream (PX4: 1 s) keeps the tests quick; the rules are the same
        self.autopilot = OffboardAutopilot(min_stream_s=0.2)
        self.server = SitlMavlinkServer(
            self.vehicle,
            offboard_local_port=0,
            offboard_remote=self.relay.addr,
            gcs_remote=None,
            autopilot=self.autopilot,
            offboard_signing=signing(key, tmp, "sim_offboard", 2),
        ).start(period_s=0.002)
        self.client = OffboardClient(0, signing=signing(client_key or key, tmp, "bridge", 1))
        self.relay.connect(self.server.offboard_port, self.client.port)

    def handshake(self, thrust: float = THRUST_A) -> HandshakeState:
        return run_offboard_handshake(self.client, thrust, YAW, arm=True, stream_s=0.4, timeout_s=6.0).state

    def stream(self, seconds: float, thrust: float = THRUST_B, until: Any = None) -> bool:
        """40 Hz setpoints for ``seconds`` (or until ``until()``), polling the client."""
        next_t = [0.0]

        def tick(now: float) -> None:
            self.client.poll(now)
            if now >= next_t[0]:
                self.client.send_setpoint(thrust, YAW, now, now)
                next_t[0] = now + 0.025

        t0 = time.monotonic()
        return run_until(
            (lambda: time.monotonic() - t0 >= seconds) if until is None else until,
            seconds if until is not None else seconds + 1.0,
            tick=tick,
            socks=[self.client.socket],
        )

    def flown(self, thrust: float) -> bool:
        return any(abs(t - thrust) < 1e-3 for t, _ in set(self.vehicle.flown_values))

    def close(self) -> None:
        self.client.close()
        self.server.close()
        self.relay.close()


@pytest.fixture
def rig(key_file: Path, tmp_path: Path) -> Iterator[SignedRig]:
    r = SignedRig(key_file, tmp_path)
    yield r
    r.close()


# --- the signed link works -------------------------------------------------------------------------


def test_a_signed_server_and_client_fly_the_handshake_and_stream_setpoints(rig: SignedRig) -> None:
    assert rig.handshake() is HandshakeState.ACCEPTED
    assert rig.stream(3.0, until=lambda: rig.flown(THRUST_B))
    ap = rig.autopilot
    assert ap.mode == "OFFBOARD" and ap.armed
    assert rig.server.offboard_peer == rig.relay.addr and rig.client.peer is not None
    # every frame on the wire in both directions is signed, with each end's link id
    up, down = rig.relay.captured("to_server"), rig.relay.captured("to_client")
    assert up and down
    assert {signature_fields(f)[0] for f in up if signature_fields(f)} == {1}  # type: ignore[index]
    assert all(signature_fields(f) is not None for f in up)
    assert all(signature_fields(f) is not None and signature_fields(f)[0] == 2 for f in down)  # type: ignore[index]
    counts = rig.server.signing_counts()["offboard"]
    # how many went up depends on how soon the vehicle flew THRUST_B (23 on a loaded CI machine, 40+ idle)
    assert counts["signed"] > 10 and sum(v for k, v in counts.items() if k != "signed") == 0, counts
    d = rig.client.stats.decode
    assert d.signed > 10 and d.signing_rejected == 0
    assert rig.client.attitude is not None and rig.client.local_position is not None  # telemetry got through


def test_the_ground_station_link_is_signed_on_its_own_with_its_own_link_id(key_file: Path, tmp_path: Path) -> None:
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.setblocking(False)
    signed_gcs = MavlinkEncoder(255, 190, signing=signing(key_file, tmp_path, "qgc", 4))
    decoder = DatagramDecoder(signing=signed_gcs.signing)
    ap = OffboardAutopilot()
    server = SitlMavlinkServer(
        StubVehicle(), offboard_local_port=0, offboard_remote=("127.0.0.1", 9), gcs_local_port=0,
        gcs_remote=gcs.getsockname(), autopilot=ap,
        offboard_signing=signing(key_file, tmp_path, "sim_offboard", 2),
        gcs_signing=signing(key_file, tmp_path, "sim_gcs", 3),
    ).start(period_s=0.002)
    frames: list[bytes] = []
    acks: list[Any] = []

    def drain(_: float) -> None:
        while True:
            try:
                data, _addr = gcs.recvfrom(65535)
            except BlockingIOError:
                return
            frames.append(data)
            acks.extend(m for m in decoder.decode(data) if m.get_type() == "COMMAND_ACK")

    try:
        port = server.gcs_port
        assert port is not None
        gcs.sendto(MavlinkEncoder(255, 190).set_mode_command("HOLD"), ("127.0.0.1", port))  # unsigned: ignored
        assert run_until(lambda: server.signing_counts()["gcs"]["unsigned_rejected"] == 1, 3.0, tick=drain)
        assert server.stats.commands == 0 and server.gcs_peer is None and ap.mode == "POSCTL"
        gcs.sendto(signed_gcs.set_mode_command("HOLD"), ("127.0.0.1", port))  # signed: the pilot is obeyed
        assert run_until(lambda: bool(acks), 3.0, tick=drain, socks=[gcs])
        assert acks[0].command == mavlink2.MAV_CMD_DO_SET_MODE and ap.mode == "HOLD"
        assert server.gcs_peer == gcs.getsockname() and server.stats.accepted_commands["gcs"] == 1
        assert all(signature_fields(f) is not None and signature_fields(f)[0] == 3 for f in frames)  # type: ignore[index]
        assert server.signing_counts()["gcs"]["signed"] == 1 and server.signing_counts()["offboard"]["signed"] == 0
    finally:
        server.close()
        signed_gcs.close()
        decoder.close()
        gcs.close()


# --- nothing unsigned, tampered, replayed or foreign is acted on -------------------------------------


def test_the_signed_server_rejects_and_counts_unsigned_tampered_replayed_stale_and_foreign_key_frames(
    rig: SignedRig, key_file: Path, tmp_path: Path
) -> None:
    assert rig.handshake(THRUST_A) is HandshakeState.ACCEPTED
    # stream until the new thrust is flown and 20 setpoints have crossed the relay (what gets replayed below)
    assert rig.stream(3.0, THRUST_B, until=lambda: rig.flown(THRUST_B)
                      and len(rig.relay.captured("to_server", ATTITUDE_TARGET_ID)) >= 20)
    srv, ap = rig.server, rig.autopilot
    old_setpoints = [f for f in rig.relay.captured("to_server", ATTITUDE_TARGET_ID)][:20]
    old_commands = rig.relay.captured("to_server", COMMAND_LONG_ID)  # the ARM and the DO_SET_MODE(OFFBOARD)
    assert len(old_setpoints) == 20 and len(old_commands) >= 2
    # Whoever has no key: the bridge's own ids, unsigned; a captured frame altered, CRC fixed; a foreign key.
    unsigned = MavlinkEncoder(1, 191)
    foreign = MavlinkEncoder(1, 191, signing=signing(write_key(tmp_path / "other.key"), tmp_path, "foreign", 1))
    # The right key but a timestamp two minutes old, on a stream the server has not seen: a stale capture.
    stale = MavlinkEncoder(1, 191, signing=SigningState(
        SigningConfig(key_file.read_bytes(), 7), wall_clock=lambda: time.time() - 120.0
    ))
    grounding = [  # each would switch to HOLD, disarm in flight or drop the thrust to 0 if obeyed
        lambda e: e.set_mode_command("HOLD"), lambda e: e.arm_disarm(False, force=True),
        lambda e: e.set_attitude_target(0.0, 3.0, 0),
    ]
    tampered = [flip_and_fix_crc(f, 10 + 35, mavlink2.MAVLink_set_attitude_target_message.crc_extra)
                for f in old_setpoints[:5]]  # the last byte of the thrust float
    tampered += [flip_and_fix_crc(old_commands[-1], 10 + 8, mavlink2.MAVLink_command_long_message.crc_extra)]
    attacks = {
        "unsigned_rejected": [g(unsigned) for g in grounding],
        "bad_signature": [g(foreign) for g in grounding] + tampered,
        "replayed": old_setpoints + old_commands,
        "too_old": [g(stale) for g in grounding],
    }
    before = dict(srv.signing_counts()["offboard"])
    commands_before, rejected_before = srv.stats.commands, srv.rejection_counts()
    with rig.vehicle._lock:
        rig.vehicle.flown_values.clear()
    for frames in attacks.values():
        rig.relay.inject(frames)  # from the latched address: only the signature stops them
    expected = {k: before[k] + len(v) for k, v in attacks.items()}

    def all_counted() -> bool:
        now = srv.signing_counts()["offboard"]
        return all(now[k] >= n for k, n in expected.items())

    assert rig.stream(3.0, THRUST_B, until=all_counted), (srv.signing_counts(), expected)
    assert rig.stream(0.3, THRUST_B)  # and whatever else was in flight
    after = srv.signing_counts()["offboard"]
    assert {k: after[k] for k in expected} == expected, after
    assert after["signed"] > before["signed"]  # the legitimate stream went on being verified
    # none of it was acted on
    assert ap.mode == "OFFBOARD" and ap.armed and not ap.failsafe
    assert srv.stats.commands == commands_before  # no command reached the autopilot (none was answered)
    assert {round(t, 3) for t, _ in rig.vehicle.flown_values} == {round(THRUST_B, 3)}, rig.vehicle.flown_values
    assert srv.offboard_peer == rig.relay.addr
    rejected = srv.rejection_counts()
    for reason in ("unsigned", "bad_signature", "replayed", "too_old"):
        assert rejected.get(reason, 0) > rejected_before.get(reason, 0), (reason, rejected)
    assert rejected.get("malformed", 0) == rejected_before.get("malformed", 0)  # counted as what they are
    for enc in (unsigned, foreign, stale):
        enc.close()


def test_a_signed_link_never_falls_back_to_unsigned(key_file: Path, tmp_path: Path) -> None:
    # An unsigned client as the signed server's configured remote, and an unsigned attacker elsewhere.
    vehicle, ap = StubVehicle(), OffboardAutopilot(min_stream_s=0.2)
    plain = OffboardClient(0)
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    attacker.setblocking(False)
    server = SitlMavlinkServer(
        vehicle, offboard_local_port=0, offboard_remote=("127.0.0.1", plain.port), gcs_remote=None, autopilot=ap,
        offboard_signing=signing(key_file, tmp_path, "sim_offboard", 2),
    ).start(period_s=0.002)
    try:
        # It hears the (signed) heartbeats, so it tries the whole handshake: nothing is answered.
        status = run_offboard_handshake(plain, THRUST_B, arm=True, stream_s=0.3, timeout_s=3.5)
        enc = MavlinkEncoder(1, 191)
        for _ in range(20):
            attacker.sendto(enc.heartbeat(mav_type=18, autopilot=8, base_mode=0, custom_mode=0, system_status=4),
                            ("127.0.0.1", server.offboard_port))
            attacker.sendto(enc.set_attitude_target(0.0, 1.0, 0), ("127.0.0.1", server.offboard_port))
        assert run_until(lambda: server.signing_counts()["offboard"]["unsigned_rejected"] >= plain.stats.sent + 40,
                         3.0, tick=lambda now: plain.poll(now))
        assert status.state is HandshakeState.TIMEOUT and status.result is None
        assert ap.mode == "POSCTL" and not ap.armed and vehicle.flown == 0
        assert server.stats.commands == 0 and server.stats.setpoints == 0
        assert server.offboard_peer is None  # nothing unsigned latched the link ...
        seen = server.stats.tx_datagrams
        assert run_until(lambda: server.stats.tx_datagrams > seen + 20, 3.0)
        with pytest.raises(BlockingIOError):
            attacker.recvfrom(65535)  # ... so no telemetry went to the attacker
        assert plain.stats.decode.messages > 0  # it kept going where it was configured to go
    finally:
        server.close()
        plain.close()
        attacker.close()

    # The other way round: a signed client never learns an unsigned autopilot, so it sends nothing.
    client = OffboardClient(0, signing=signing(key_file, tmp_path, "bridge", 1))
    unsigned_server = SitlMavlinkServer(
        StubVehicle(), offboard_local_port=0, offboard_remote=("127.0.0.1", client.port), gcs_remote=None
    ).start(period_s=0.002)
    try:
        updates: list[Any] = []
        assert run_until(lambda: client.stats.decode.unsigned_rejected >= 20, 3.0,
                         tick=lambda now: updates.append(client.poll(now)), socks=[client.socket])
        assert client.peer is None and client.heartbeat is None and client.attitude is None
        assert client.send_setpoint(THRUST_B, YAW, time.monotonic()) is SendResult.NO_LINK
        assert sum(u.rejections.get(Reject.SIGNATURE, 0) for u in updates) == client.stats.decode.unsigned_rejected
        assert unsigned_server.stats.rx_datagrams == 0
    finally:
        unsigned_server.close()
        client.close()


# --- restart ---------------------------------------------------------------------------------------------


def test_after_a_restart_from_the_same_key_and_timestamp_files_the_link_works_and_old_frames_are_replays(
    key_file: Path, tmp_path: Path
) -> None:
    first = SignedRig(key_file, tmp_path)
    try:
        assert first.handshake() is HandshakeState.ACCEPTED
        assert first.stream(3.0, THRUST_A, until=lambda: first.flown(THRUST_A))
    finally:
        first.close()
    up, down = first.relay.captured("to_server"), first.relay.captured("to_client")
    assert len(up) > 20 and len(down) > 20
    for name in ("sim_offboard", "bridge"):
        doc = json.loads((tmp_path / f"{name}.json").read_text())
        assert doc["clean"] is True and doc["streams"], doc  # closed cleanly, the peer's stream remembered

    second = SignedRig(key_file, tmp_path)  # new processes: new ports, the same key and timestamp files
    try:
        assert second.handshake(THRUST_B) is HandshakeState.ACCEPTED  # the link works again
        assert second.stream(3.0, THRUST_B, until=lambda: second.flown(THRUST_B))
        srv, cli = second.server.signing_counts()["offboard"], second.client.stats.decode
        assert srv["replayed"] == srv["bad_signature"] == srv["too_old"] == 0 and cli.signing_rejected == 0
        with second.vehicle._lock:
            second.vehicle.flown_values.clear()
        commands = second.server.stats.commands
        second.relay.inject(up)  # everything the bridge sent before the restart, handshake included
        second.relay.inject(down, to="client")  # and everything the autopilot sent
        assert second.stream(
            3.0, THRUST_B,
            until=lambda: second.server.signing_counts()["offboard"]["replayed"] >= len(up)
            and second.client.stats.decode.replayed >= len(down),
        ), (second.server.signing_counts(), second.client.stats.decode)
        assert second.server.signing_counts()["offboard"]["replayed"] == len(up)
        assert second.client.stats.decode.replayed == len(down)
        assert second.server.stats.commands == commands
        assert {round(t, 3) for t, _ in second.vehicle.flown_values} == {round(THRUST_B, 3)}
        assert second.autopilot.mode == "OFFBOARD" and second.autopilot.armed
    finally:
        second.close()


# --- nodes -----------------------------------------------------------------------------------------------


def test_quadrotor_sim_and_mavlink_bridge_nodes_interoperate_over_a_signed_link(key_file: Path, tmp_path: Path) -> None:
    with Harness() as h:
        diags: list[DiagnosticArray] = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        bridge = MavlinkBridgeNode(context=h.context, parameter_overrides=sim_time_overrides(
            listen_port=0, diagnostics_period_s=0.1, signing_key_file=str(key_file),
            signing_timestamp_file=str(tmp_path / "bridge.json"),
        ))
        h.add(bridge)
        sim = QuadrotorSimNode(context=h.context, parameter_overrides=[Parameter(k, value=v) for k, v in {
            "offboard_local_port": 0, "offboard_remote_port": bridge.client.port, "gcs_local_port": 0,
            "gcs_remote_port": 0, "real_time_factor": 2.0, "diagnostics_period_s": 0.1,
            "offboard_signing_key_file": str(key_file),
            "offboard_signing_timestamp_file": str(tmp_path / "sim_offboard.json"),
        }.items()])
        h.add(sim)

        def running() -> bool:
            st = node_status(diags, "quadrotor_sim")
            return status_value(st, "phase") == "running" and int(status_value(st, "offboard_signed", "0")) > 100 \
                and int(status_value(node_status(diags, "mavlink_bridge"), "mavlink_signed", "0")) > 50

        assert h.spin_until(running, 20.0), (node_status(diags, "quadrotor_sim"), node_status(diags, "mavlink_bridge"))
        sim_st = node_status(diags, "quadrotor_sim")
        assert status_value(sim_st, "start_reason") == "armed in OFFBOARD"
        assert status_value(sim_st, "offboard_signing") == "on" and status_value(sim_st, "gcs_signing") == "off"
        assert int(status_value(sim_st, "setpoints_received")) > 0
        assert status_value(node_status(diags, "mavlink_bridge"), "mavlink_signing") == "on"
        for key in ("offboard_unsigned_rejected", "offboard_bad_signature", "offboard_replayed", "offboard_too_old"):
            assert status_value(sim_st, key) == "0", key
        assert counter(diags, "mavlink_bridge", "rejected_mavlink_signature") == 0
        assert sim.server.autopilot.mode == "OFFBOARD" and sim.server.autopilot.armed


def test_a_signed_node_needs_a_timestamp_file(key_file: Path) -> None:
    with Harness() as h, pytest.raises(NodeConfigError, match="signing_timestamp_file is empty"):
        MavlinkBridgeNode(context=h.context, parameter_overrides=sim_time_overrides(
            listen_port=0, signing_key_file=str(key_file)))


def test_a_bad_key_file_makes_either_node_exit_2_with_one_line(tmp_path: Path) -> None:
    short = tmp_path / "short.key"
    short.write_bytes(b"0123456789")
    cases = {
        "mavlink_bridge": (["-p", f"signing_key_file:={short}", "-p", f"signing_timestamp_file:={tmp_path}/b.json"],
                           "signing_key_file", "expected exactly 32 raw bytes or 64 hex digits"),
        "quadrotor_sim": (["-p", f"offboard_signing_key_file:={tmp_path}/missing.key", "-p",
                           f"offboard_signing_timestamp_file:={tmp_path}/s.json"],
                          "offboard_signing_key_file", "no such file"),
    }
    procs = {node: subprocess.Popen([sys.executable, "-m", f"spiral_avoid.nodes.{node}", "--ros-args", *args],
                                    cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for node, (args, _, _) in cases.items()}
    for node, proc in procs.items():
        try:
            out, err = proc.communicate(timeout=60)
        finally:
            proc.kill()
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert proc.returncode == 2, err
        assert len(lines) == 1 and lines[0].startswith(f"[ERROR] {node}"), err
        assert all(s in lines[0] for s in cases[node][1:]), lines[0]
        assert "Traceback" not in err and out == ""
        assert "0123456789" not in err  # never a byte of the key file
    assert not (tmp_path / "b.json").exists() and not (tmp_path / "s.json").exists()


# --- launcher ---------------------------------------------------------------------------------------------


@pytest.fixture
def no_graph(monkeypatch: pytest.MonkeyPatch) -> None:
    def tripwire(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the launcher started the graph")

    monkeypatch.setattr(launch, "run_graph", tripwire)


@pytest.mark.usefixtures("no_graph")
@pytest.mark.parametrize("case", ["short", "missing", "zero", "state-dir-under-a-file", "state-dir-alone", "in-use"])
def test_the_launcher_refuses_bad_signing_arguments_in_one_line(
    case: str, key_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = tmp_path / "state"
    args = ["--signing-key", str(key_file), "--signing-state-dir", str(state)]
    expect = {"short": "--signing-key", "missing": "no such file", "zero": "all-zero key",
              "state-dir-under-a-file": "--signing-state-dir", "state-dir-alone": "only used with --signing-key",
              "in-use": "in use by another process"}[case]
    holder: SigningState | None = None
    if case == "short":
        key_file.write_bytes(b"abc")
    elif case == "missing":
        args[1] = str(tmp_path / "nope.key")
    elif case == "zero":
        key_file.write_bytes(bytes(32))
    elif case == "state-dir-under-a-file":
        args[3] = str(key_file / "state")
    elif case == "state-dir-alone":
        args = args[2:]
    else:  # another launch's simulator holds the offboard link's timestamp file
        state.mkdir()
        holder = SigningState(SigningConfig.from_files(key_file, link_id=2,
                                                       timestamp_file=state / "quadrotor_sim.offboard.json"))
    try:
        code = launch.main([*args, "--log-dir", str(tmp_path / "logs")])
    finally:
        if holder is not None:
            holder.close()
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("spiral-avoid-launch: ") and expect in err, err
    assert not (tmp_path / "logs").exists()


def test_the_launcher_gives_every_signed_link_its_own_timestamp_file(key_file: Path, tmp_path: Path) -> None:
    args = launch.build_parser().parse_args(
        ["--signing-key", str(key_file), "--signing-state-dir", str(tmp_path / "s"), "--gcs-port", "14550"])
    cfg = launch.config_from_args(args)
    over = launch.launch_overrides(cfg, offboard_port=14540, waited_for=[])
    sim, bridge = over["quadrotor_sim"]["ros__parameters"], over["mavlink_bridge"]["ros__parameters"]
    files = {bridge["signing_timestamp_file"], sim["offboard_signing_timestamp_file"],
             sim["gcs_signing_timestamp_file"]}
    assert len(files) == 3 and all(Path(f).parent == (tmp_path / "s").absolute() for f in files)
    assert {bridge["signing_key_file"], sim["offboard_signing_key_file"], sim["gcs_signing_key_file"]} == {
        str(key_file.absolute())}
    assert not (tmp_path / "s").exists()  # created only when the graph starts
    unsigned = launch.launch_overrides(launch.config_from_args(launch.build_parser().parse_args([])),
                                       offboard_port=14540, waited_for=[])
    assert not any("signing" in k for body in unsigned.values() for k in body["ros__parameters"])


def test_the_launcher_exits_2_on_a_bad_signing_key_before_anything_starts(tmp_path: Path) -> None:
    bad = tmp_path / "bad.key"
    bad.write_text("not a key\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "spiral_avoid.launch", "--signing-key", str(bad), "--log-dir",
                           str(tmp_path / "logs"), "--signing-state-dir", str(tmp_path / "state")],
                          capture_output=True, text=True, timeout=30, env=env, cwd=ROOT)
    assert time.monotonic() - t0 < 15.0
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "--signing-key" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "logs").exists() and not (tmp_path / "state").exists() and proc.stdout == ""


def test_a_short_signed_graph_flight_is_successful(key_file: Path, tmp_path: Path) -> None:
    """Seed 150 (t_cpa 10.1 s): the in-process run resolves at k_s = 3.0 s, so 5 s of flight is enough."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    state = tmp_path / "state"
    domain = 1 + (int(os.environ["ROS_DOMAIN_ID"]) + 50) % 100  # not this test process's own
    proc = subprocess.run(
        [sys.executable, "-m", "spiral_avoid.launch", "--domain-id", str(domain),
         "--encounter", "collision", "--seed", "150", "--duration", "5", "--json", "--quiet",
         "--log-dir", str(tmp_path / "logs"), "--signing-key", str(key_file), "--signing-state-dir", str(state)],
        capture_output=True, text=True, timeout=150, env=env, cwd=ROOT,
    )
    assert proc.stdout.strip(), proc.stderr
    rec = json.loads(proc.stdout.strip().splitlines()[-1])
    context = f"{json.dumps({k: rec.get(k) for k in ('status', 'sim', 'signing')})}\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0 and rec["status"] == "finished", context
    assert rec["outcome"] == "successful" and rec["sim"]["steps_own_controller"] == "0", context
    links = rec["signing"]["links"]
    assert set(links) == {"mavlink_bridge", "quadrotor_sim.offboard"}, context
    for name, c in links.items():
        assert c["signed"] is not None and c["signed"] > 100, (name, context)
        assert c["unsigned_rejected"] == c["bad_signature"] == c["replayed"] == c["too_old"] == 0, (name, context)
    assert sorted(p.name for p in state.glob("*.json")) == ["mavlink_bridge.json", "quadrotor_sim.offboard.json"]
    assert (state.stat().st_mode & 0o777) == 0o700
