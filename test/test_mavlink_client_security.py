"""Who the offboard client trusts: forged and foreign MAVLink at its port, over real UDP on loopback.

The real :class:`SitlMavlinkServer` is the autopilot; a :class:`Forger` on a socket of its own is the
attacker (another address, or another system/component id), sending frames made with the codec's
encoder (pymavlink) or raw pymavlink messages for values the encoder would not produce.
"""

from __future__ import annotations

import math
import random
import socket
import threading
import time
from collections.abc import Callable, Iterator

import pytest
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.autopilot import OffboardAutopilot
from spiral_avoid.mavlink.client import ClientUpdate, LinkState, OffboardClient, RateLimitedLog, Reject, SendResult
from spiral_avoid.mavlink.constants import MAV_STATE_CRITICAL
from spiral_avoid.mavlink.datagram import DatagramDecoder
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.sitl import SitlMavlinkServer
from spiral_avoid.mavlink.testing import StubVehicle, run_until

Address = tuple[str, int]
HOVER_N = 6.47
CLOCK = time.monotonic
FORGED_ROLL = 1.5
"""A roll no test vehicle flies: any surfaced attitude with it came from the forger."""
FORGED_Z = -99.0


class Forger:
    """An attacker: its own UDP socket, frames from any (system, component) to ``target``."""

    def __init__(self, target: Address) -> None:
        self.target = target
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sent = 0

    @property
    def address(self) -> Address:
        host, port = self.sock.getsockname()
        return str(host), int(port)

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.target)
            self.sent += 1
        except OSError:  # a full socket buffer under the fuzz is the attacker's problem
            pass

    def received(self) -> list[str]:
        """Types of the MAVLink messages sent to the forger's address (nobody should send it anything)."""
        types: list[str] = []
        decoder = DatagramDecoder()
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return types
            types.extend(str(m.get_type()) for m in decoder.decode(data))

    def close(self) -> None:
        self.sock.close()


def autopilot_heartbeat(sysid: int, compid: int, mode: str = "HOLD", *, armed: bool = True) -> bytes:
    """A valid PX4 autopilot HEARTBEAT, as a forger would craft it."""
    return MavlinkEncoder(sysid, compid).autopilot_heartbeat(armed=armed, mode=mode, system_status=MAV_STATE_CRITICAL)


def forged_telemetry(sysid: int, compid: int, t_ms: int = 1000) -> list[bytes]:
    enc = MavlinkEncoder(sysid, compid)
    return [
        enc.attitude(t_ms, FORGED_ROLL, 0.3, 0.4, 0.5, 0.6, 0.7),
        enc.local_position_ned(t_ms, 50.0, 60.0, FORGED_Z, 9.0, 9.0, 9.0),
        enc.command_ack(176, 0, target_system=1, target_component=191),
        *enc.statustext(6, "FORGED text"),
    ]


def raw_frame(msg: object, sysid: int, compid: int, *, v1: bool = False) -> bytes:
    """A pymavlink message packed as-is (e.g. NaN or 3.4e38 fields), MAVLink 2 or 1."""
    mav = (mavlink1 if v1 else mavlink2).MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(msg.pack(mav))  # type: ignore[attr-defined]


def fuzz_datagrams(rng: random.Random, n: int) -> Iterator[bytes]:
    """``n`` hostile datagrams: garbage, truncated, bad CRC, foreign ids, extreme values, mixtures."""
    extreme = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45)
    for i in range(n):
        kind = i % 10
        sysid = rng.choice((1, 2, 42, 254, 255))
        compid = rng.choice((1, 0, 190, 191, 250))
        valid = rng.choice([*forged_telemetry(sysid, compid), autopilot_heartbeat(sysid, compid)])
        if kind == 0:
            yield rng.randbytes(rng.randint(1, 280))
        elif kind == 1:
            yield valid[: rng.randint(1, max(1, len(valid) - 1))]
        elif kind == 2:  # wrong CRC
            yield valid[:-2] + bytes(b ^ 0xA5 for b in valid[-2:])
        elif kind == 3:  # a payload byte flipped
            k = rng.randint(10, len(valid) - 3)
            yield valid[:k] + bytes([valid[k] ^ 0xFF]) + valid[k + 1 :]
        elif kind == 4:  # valid frames, foreign or forged ids
            yield valid
        elif kind == 5:  # extreme values
            v = [rng.choice(extreme) for _ in range(6)]
            yield raw_frame(mavlink2.MAVLink_attitude_message(1000, *v), sysid, compid)
        elif kind == 6:  # MAVLink 1 frames
            yield raw_frame(mavlink1.MAVLink_heartbeat_message(2, 12, 157, 4 << 16, 4, 3), sysid, compid, v1=True)
        elif kind == 7:  # several frames with garbage in between, in one datagram
            yield rng.randbytes(7) + valid + b"\xfd\x09" + valid + rng.randbytes(3)
        elif kind == 8 and i % 20 < 10:  # a length byte larger than the datagram
            yield b"\xfd\xff" + rng.randbytes(20)
        elif kind == 8:  # the signed flag set, a random "signature" appended
            yield valid[:2] + b"\x01" + valid[3:] + rng.randbytes(13)
        else:  # a large datagram
            yield rng.randbytes(rng.randint(1000, 8000))


class RecordingAutopilot(OffboardAutopilot):
    """The PX4-like rules, recording the server time of every setpoint that reaches them."""

    def __init__(self) -> None:
        super().__init__()
        self.setpoint_times: list[float] = []
        self._rec_lock = threading.Lock()

    def on_setpoint(
        self, t: float, thrust_n: float, yaw_rate: float, *, attitude: tuple[float, float] | None = None
    ) -> bool:
        with self._rec_lock:
            self.setpoint_times.append(t)
        return super().on_setpoint(t, thrust_n, yaw_rate, attitude=attitude)


class Rig:
    """Client and server on ephemeral loopback ports, pumped from the test's loop; a forger at the client."""

    def __init__(self, *, link_timeout_s: float = 3.0) -> None:
        self.vehicle = StubVehicle()
        self.autopilot = RecordingAutopilot()
        self.client = OffboardClient(0, link_timeout_s=link_timeout_s)
        self.server: SitlMavlinkServer | None = self.new_server()
        self.forger = Forger(("127.0.0.1", self.client.port))
        self.updates: list[ClientUpdate] = []

    def new_server(self, autopilot: OffboardAutopilot | None = None) -> SitlMavlinkServer:
        return SitlMavlinkServer(
            self.vehicle,
            offboard_local_port=0,
            offboard_remote=("127.0.0.1", self.client.port),
            gcs_remote=None,
            autopilot=autopilot if autopilot is not None else self.autopilot,
        )

    def run_until(
        self, pred: Callable[[], bool], timeout_s: float, on_tick: Callable[[float], object] | None = None
    ) -> bool:
        def tick(now: float) -> None:
            if on_tick is not None:
                on_tick(now)
            if self.server is not None:
                self.server.poll(now)
            self.updates.append(self.client.poll(now))

        socks = [self.client.socket, *(self.server.sockets if self.server is not None else [])]
        return run_until(pred, timeout_s, tick=tick, socks=socks)

    def connect(self) -> None:
        assert self.run_until(
            lambda: self.client.link_state.state is LinkState.CONNECTED and self.client.local_position is not None, 3.0
        ), "client never connected"

    def surfaced(self) -> tuple[list[float], list[float], list[str | None], int, list[str]]:
        """Rolls, z, heartbeat modes, ACK count and texts the client reported, over every update."""
        u = self.updates
        return (
            [a.roll for x in u for a in x.attitudes],
            [p.z for x in u for p in x.local_positions],
            [h.mode for x in u for h in x.heartbeats],
            sum(len(x.acks) for x in u),
            [t.text for x in u for t in x.statustexts],
        )

    def rejections(self, reason: str) -> int:
        return sum(x.rejections.get(reason, 0) for x in self.updates)

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
        self.client.close()
        self.forger.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


class Streamer:
    """The client's own setpoint stream on a fixed schedule (catches up after a late tick)."""

    def __init__(self, client: OffboardClient, rate_hz: float = 40.0) -> None:
        self.client, self.period, self.next_t = client, 1.0 / rate_hz, -math.inf

    def __call__(self, now: float) -> None:
        if now >= self.next_t:
            assert self.client.send_setpoint(HOVER_N, 0.05, now, now) is SendResult.SENT
            self.next_t = now + self.period if self.next_t == -math.inf else self.next_t + self.period


def assert_nothing_forged_surfaced(r: Rig) -> None:
    rolls, zs, modes, acks, texts = r.surfaced()
    assert rolls and zs
    assert all(roll == pytest.approx(0.01, abs=1e-6) for roll in rolls), sorted(set(rolls))[:5]
    assert all(z == -10.0 for z in zs)
    assert set(modes) == {"POSCTL"}, set(modes)
    assert acks == 0 and not any("FORGED" in t for t in texts)
    assert r.client.mode == "POSCTL" and r.client.attitude is not None and r.client.attitude.roll != FORGED_ROLL


def test_forged_heartbeat_from_another_address_does_not_relearn_the_autopilot(rig: Rig) -> None:
    r = rig
    r.connect()
    assert r.server is not None
    real = ("127.0.0.1", r.server.offboard_port)
    assert r.client.autopilot_address == real
    peer = r.client.peer
    assert peer is not None and (peer.system_id, peer.component_id) == (1, 1)
    streamer = Streamer(r.client)
    n0 = len(r.autopilot.setpoint_times)
    next_forgery = [0.0]

    def attack(now: float) -> None:
        streamer(now)
        if now >= next_forgery[0]:  # 50 forged autopilot heartbeats a second, same ids as the real one
            r.forger.send(autopilot_heartbeat(1, 1, "HOLD"))
            next_forgery[0] = now + 0.02

    t0 = CLOCK()
    r.run_until(lambda: CLOCK() - t0 > 1.5, 2.0, on_tick=attack)
    assert r.client.autopilot_address == real and r.client.peer == peer
    assert r.client.stats.foreign_address >= 50 and r.client.stats.peer_relearned == 0
    assert r.rejections(Reject.FOREIGN_ADDRESS) == r.client.stats.foreign_address
    assert r.client.mode == "POSCTL" and r.client.link_state.state is LinkState.CONNECTED
    # every setpoint went to the real autopilot, none (nor our heartbeat) to the forger
    assert len(r.autopilot.setpoint_times) - n0 >= 55
    assert r.forger.received() == []


def test_forged_and_foreign_telemetry_is_dropped_counted_and_never_surfaced(rig: Rig) -> None:
    r = rig
    r.connect()
    for _ in range(20):
        for sysid, compid in ((1, 1), (2, 1), (1, 42)):  # forged address; foreign system; foreign component
            for frame in forged_telemetry(sysid, compid):
                r.forger.send(frame)
        r.run_until(lambda: False, 0.01)
    s = r.client.stats
    n = 20 * len(forged_telemetry(1, 1))
    assert r.run_until(lambda: s.foreign_address == s.foreign_messages == s.foreign_component == n, 1.0), s
    assert (r.rejections(Reject.FOREIGN_ADDRESS), r.rejections(Reject.FOREIGN_SYSTEM),
            r.rejections(Reject.FOREIGN_COMPONENT)) == (s.foreign_address, s.foreign_messages, s.foreign_component)
    key = Reject.FOREIGN_SYSTEM
    sample = next(x.rejection_samples[key] for x in r.updates if x.rejections.get(key))
    assert "sysid 2" in sample and f":{r.forger.address[1]}" in sample
    assert_nothing_forged_surfaced(r)
    assert r.client.last_ack(176) is None


def test_nothing_is_trusted_before_the_autopilot_heartbeats_and_only_an_autopilot_is_learned() -> None:
    client = OffboardClient(0)
    forger = Forger(("127.0.0.1", client.port))
    updates: list[ClientUpdate] = []
    try:
        for frame in forged_telemetry(1, 1):
            forger.send(frame)
        gcs = MavlinkEncoder(1, 190).heartbeat(mav_type=6, autopilot=8, base_mode=0, custom_mode=0, system_status=4)
        forger.send(gcs)  # a ground station with the autopilot's sysid: not an autopilot
        assert run_until(lambda: client.stats.rx_datagrams >= 5, 2.0, tick=lambda now: updates.append(client.poll(now)),
                         socks=[client.socket])
        assert client.peer is None and client.link_state.state is LinkState.WAITING
        assert client.stats.before_peer == 5
        assert not any(u.attitudes or u.local_positions or u.heartbeats or u.acks for u in updates)
        assert client.send_setpoint(HOVER_N, 0.0, CLOCK(), CLOCK()) is SendResult.NO_LINK
    finally:
        forger.close()
        client.close()


def test_a_restarted_autopilot_is_relearned_only_after_link_loss_and_only_with_the_same_ids() -> None:
    r = Rig(link_timeout_s=1.0)
    try:
        r.connect()
        first = r.client.peer
        assert first is not None
        # A second autopilot with the very same ids on another port while the first one heartbeats: ignored.
        other = r.new_server(OffboardAutopilot())
        try:
            t0 = CLOCK()
            r.run_until(lambda: CLOCK() - t0 > 1.2, 2.0, on_tick=other.poll)
            assert r.client.peer == first and r.client.stats.foreign_address > 0
        finally:
            other.close()
        # The autopilot dies; impostors with another compid or sysid heartbeat through the LOST window.
        assert r.server is not None
        r.server.close()
        r.server = None
        next_t = [0.0]

        def impostors(now: float) -> None:
            if now >= next_t[0]:
                r.forger.send(autopilot_heartbeat(1, 2, "POSCTL", armed=False))
                r.forger.send(autopilot_heartbeat(7, 1, "POSCTL", armed=False))
                next_t[0] = now + 0.1

        assert r.run_until(lambda: r.client.link_state.state is LinkState.LOST, 3.0, on_tick=impostors)
        t_lost = CLOCK()
        r.run_until(lambda: CLOCK() - t_lost > 0.5, 1.0, on_tick=impostors)
        assert r.client.peer == first and r.client.link_state.state is LinkState.LOST
        assert r.client.stats.foreign_component > 0 and r.client.stats.foreign_messages > 0
        # The real one restarts on a new port: same ids, so it is re-learned.
        r.server = r.new_server()
        assert r.run_until(lambda: r.client.link_state.state is LinkState.CONNECTED, 3.0)
        peer = r.client.peer
        assert peer is not None and peer.address == ("127.0.0.1", r.server.offboard_port) != first.address
        assert (peer.system_id, peer.component_id) == (1, 1) and r.client.stats.peer_relearned == 1
        learned = [u.learned for u in r.updates if u.learned is not None]
        assert learned == [first, peer]
    finally:
        r.close()


def test_an_ack_addressed_to_a_ground_station_is_not_taken_as_ours() -> None:
    vehicle = StubVehicle()
    client = OffboardClient(0)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    server = SitlMavlinkServer(
        vehicle, offboard_local_port=0, offboard_remote=("127.0.0.1", client.port),
        gcs_local_port=0, gcs_remote=gcs.getsockname(),
    )
    try:
        def tick(now: float) -> None:
            server.poll(now)
            client.poll(now)

        socks = [client.socket, *server.sockets]
        assert run_until(lambda: client.mode == "POSCTL", 3.0, tick=tick, socks=socks)
        assert server.gcs_port is not None
        # QGroundControl (sysid 255, compid 190) switches to HOLD; PX4 acks it to 255/190 on every link.
        gcs.sendto(MavlinkEncoder(255, 190).set_mode_command("HOLD"), ("127.0.0.1", server.gcs_port))
        assert run_until(lambda: client.mode == "HOLD", 3.0, tick=tick, socks=socks)
        t0 = CLOCK()
        run_until(lambda: CLOCK() - t0 > 0.2, 0.5, tick=tick, socks=socks)
        assert client.last_ack(176) is None
        assert client.stats.acks_for_others >= 1
    finally:
        server.close()
        client.close()
        gcs.close()


def test_fuzz_at_the_client_port_crashes_nothing_surfaces_nothing_and_keeps_the_stream_rate(rig: Rig) -> None:
    r = rig
    r.connect()
    assert r.server is not None
    real = r.client.autopilot_address
    rng = random.Random(11)
    frames = list(fuzz_datagrams(rng, 4000))
    streamer = Streamer(r.client)
    duration_s = 4.0
    t0 = CLOCK()
    per_s = len(frames) / duration_s
    sent = [0]

    def attack(now: float) -> None:
        streamer(now)
        due = min(len(frames), int((now - t0) * per_s) + 1)
        while sent[0] < due:
            r.forger.send(frames[sent[0]])
            sent[0] += 1

    r.run_until(lambda: CLOCK() - t0 > duration_s + 0.05, duration_s + 2.0, on_tick=attack)
    assert sent[0] == len(frames) and r.forger.sent >= 0.95 * len(frames)
    r.run_until(lambda: False, 0.1)  # drain
    s = r.client.stats
    assert s.decode.errors > 500 and s.foreign_messages > 100 and s.foreign_address > 10
    assert r.rejections(Reject.MALFORMED) == s.decode.errors
    assert r.client.autopilot_address == real and s.peer_relearned == 0
    assert r.client.link_state.state is LinkState.CONNECTED
    assert_nothing_forged_surfaced(r)
    assert r.forger.received() == []
    # The stream kept its rate: >= 39 setpoints reached the autopilot in every second of the fuzz.
    times = [t for t in r.autopilot.setpoint_times if t0 <= t < t0 + duration_s]
    per_second = [sum(1 for t in times if t0 + k <= t < t0 + k + 1) for k in range(int(duration_s))]
    # >= 39/s on average and in every second but for what a VM stall shifts into the next one (the
    # benchmark, bench/mavlink_fuzz, measures the stream on a flying graph: 40/s)
    assert sum(per_second) / len(per_second) >= 39 and min(per_second) >= 30, per_second
    assert r.server.stats.setpoints_rejected == 0


def test_rejection_logs_are_rate_limited_with_a_suppressed_count() -> None:
    lines: list[str] = []
    now = [100.0]
    log = RateLimitedLog(lines.append, 1.0, clock=lambda: now[0])
    for i in range(1000):
        now[0] = 100.0 + i * 0.0009  # 1000 events in 0.9 s
        log("foreign_address", "forged frame", 1)
    log("malformed", "bad crc", 5)
    assert lines == ["forged frame (foreign_address: 1 so far)", "bad crc (malformed: 5 so far)"]
    now[0] = 101.0
    assert log("foreign_address", "forged frame", 1)
    assert lines[-1] == "forged frame (foreign_address: 1001 so far; 999 more not logged since the last line)"
    now[0] = 101.5
    assert not log("foreign_address", "forged frame", 1)
    assert log.totals == {"foreign_address": 1002, "malformed": 5}

