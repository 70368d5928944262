"""The simulator's MAVLink side, laid out like PX4 SITL (instance 0).

Ports (PX4's ``px4-rc.mavlink``): the *offboard* link binds 127.0.0.1:14580 and sends to
127.0.0.1:14540, where an offboard API (MAVSDK, MAVROS, :class:`~spiral_avoid.mavlink.client.OffboardClient`)
listens with ``udpin``; the *GCS* link binds 127.0.0.1:18570 and sends to 127.0.0.1:14550
(QGroundControl, ``mavutil.mavlink_connection('udpin:127.0.0.1:14550')``). Each link replies to
the address of whoever last sent to it, as PX4's UDP transport does. Any port can be 0
(ephemeral); the bound ports are :attr:`SitlMavlinkServer.offboard_port` / ``gcs_port``.

Both links carry HEARTBEAT (1 Hz, MAV_TYPE_QUADROTOR / MAV_AUTOPILOT_PX4), ATTITUDE and
LOCAL_POSITION_NED (``telemetry_rate_hz``, default 50 Hz), STATUSTEXT for autopilot events and
COMMAND_ACK for commands. Setpoints and commands are accepted on both.

The server never owns the simulation clock: :meth:`SitlMavlinkServer.poll` does one non-blocking
round (read every pending datagram, run the autopilot, apply the active setpoint to the vehicle,
send whatever stream is due) and the simulator calls it from its own loop, at least at the
telemetry rate. :meth:`SitlMavlinkServer.start` runs the same in a background thread for tests.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from spiral_avoid.mavlink.autopilot import AckFields, AutopilotEvent, OffboardAutopilot
from spiral_avoid.mavlink.codec import (
    DEFAULT_THRUST_FULL_SCALE_N,
    MAV_AUTOPILOT_PX4,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_TYPE_QUADROTOR,
    AttitudeSetpoint,
    CommandLong,
    DatagramDecoder,
    DecodeError,
    DecodeStats,
    MavlinkEncoder,
    SetMode,
    decode_message,
)

_log = logging.getLogger(__name__)

Address = tuple[str, int]
TelemetryTuple = tuple[float, float, float, float, float, float, float, float, float, float, float, float]


class VehicleLike(Protocol):
    """What the server needs of the simulated vehicle."""

    def telemetry(self) -> tuple[float, ...]:
        """``(roll, pitch, yaw, rollspeed, pitchspeed, yawspeed, x, y, z, vx, vy, vz)``: rad, rad/s, m, m/s.

        Attitude of body FRD w.r.t. NED; position and velocity in the local NED frame.
        """
        ...

    def apply_setpoint(self, thrust_n: float | None, yaw_rate: float | None) -> None:
        """Fly ``(thrust [N], yaw rate [rad/s])``; ``None`` = the vehicle's own hover/hold controller."""
        ...


@dataclass
class SitlStats:
    """Counters of one server."""

    rx_datagrams: int = 0
    rx_messages: int = 0
    setpoints: int = 0
    setpoints_rejected: int = 0
    commands: int = 0
    not_for_us: int = 0
    tx_datagrams: int = 0
    tx_errors: int = 0
    rx_errors: int = 0
    decode: DecodeStats = field(default_factory=DecodeStats)
    last_reject_reason: str | None = None


class _Link:
    """One UDP endpoint: bound locally, sending to a configured remote until someone talks to it."""

    def __init__(self, name: str, bind: Address, remote: Address) -> None:
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # No SO_REUSEADDR: on Linux it would let two servers share a UDP port and split its traffic.
            self.sock.bind(bind)
            self.sock.setblocking(False)
        except OSError:
            self.sock.close()
            raise
        self.remote: Address = remote
        self.peer: Address | None = None

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    @property
    def destination(self) -> Address:
        return self.peer if self.peer is not None else self.remote

    def close(self) -> None:
        self.sock.close()


class SitlMavlinkServer:
    """PX4-SITL-like MAVLink endpoint around a simulated vehicle."""

    def __init__(
        self,
        vehicle: VehicleLike,
        *,
        offboard_local_port: int = 14580,
        offboard_remote: Address = ("127.0.0.1", 14540),
        gcs_remote: Address | None = ("127.0.0.1", 14550),
        gcs_local_port: int = 18570,
        system_id: int = 1,
        component_id: int = MAV_COMP_ID_AUTOPILOT1,
        clock: Callable[[], float] = time.monotonic,
        autopilot: OffboardAutopilot | None = None,
        telemetry_rate_hz: float = 50.0,
        heartbeat_rate_hz: float = 1.0,
        thrust_full_scale_n: float = DEFAULT_THRUST_FULL_SCALE_N,
        bind_host: str = "127.0.0.1",
        max_datagrams_per_poll: int = 1000,
    ) -> None:
        """``gcs_remote=None`` disables the GCS link. ``clock`` returns seconds (monotonic)."""
        if not (telemetry_rate_hz > 0 and heartbeat_rate_hz > 0):
            raise ValueError("stream rates must be > 0")
        self.vehicle = vehicle
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.autopilot = (
            autopilot if autopilot is not None else OffboardAutopilot(system_id=system_id, component_id=component_id)
        )
        self.thrust_full_scale_n = float(thrust_full_scale_n)
        self.stats = SitlStats()
        self._clock = clock
        self._encoder = MavlinkEncoder(self.system_id, self.component_id)
        self._decoder = DatagramDecoder(self.stats.decode)
        self._telemetry_period = 1.0 / float(telemetry_rate_hz)
        self._heartbeat_period = 1.0 / float(heartbeat_rate_hz)
        self._max_datagrams = int(max_datagrams_per_poll)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        self.last_error: BaseException | None = None
        self._links: list[_Link] = []
        self._gcs: _Link | None = None
        try:
            self._offboard = _Link("offboard", (bind_host, int(offboard_local_port)), offboard_remote)
            self._links.append(self._offboard)
            if gcs_remote is not None:
                self._gcs = _Link("gcs", (bind_host, int(gcs_local_port)), gcs_remote)
                self._links.append(self._gcs)
        except OSError:
            self.close()
            raise
        self._boot_t = clock()
        self._next_heartbeat = self._boot_t
        self._next_telemetry = self._boot_t
        self._statustext_id = 0
        self._last_heartbeat_fields: tuple[int, int, int] | None = None

    # --- addresses -----------------------------------------------------------------------------
    @property
    def offboard_port(self) -> int:
        """Bound local port of the offboard link (useful with port 0)."""
        return self._offboard.port

    @property
    def gcs_port(self) -> int | None:
        return self._gcs.port if self._gcs is not None else None

    @property
    def sockets(self) -> list[socket.socket]:
        """The link sockets, for ``select()`` in the simulator's loop (do not read from them)."""
        return [link.sock for link in self._links]

    @property
    def offboard_peer(self) -> Address | None:
        """Address the offboard link last heard from (it replies there)."""
        return self._offboard.peer

    def time_boot_ms(self, now: float) -> int:
        """Milliseconds since boot, rounded (not truncated: 0.35 s is 349.99... ms in floating point), mod 2^32."""
        return round(max(0.0, now - self._boot_t) * 1000.0) & 0xFFFFFFFF

    # --- the loop ------------------------------------------------------------------------------
    def poll(self, now: float | None = None) -> None:
        """One non-blocking round: receive, run the autopilot, drive the vehicle, send due streams."""
        with self._lock:
            if self._closed:
                return
            if now is None:
                now = self._clock()
            for link in self._links:
                self._receive(link, now)
            for event in self.autopilot.tick(now):
                self._send_statustext(event)
            self._drive_vehicle(now)
            self._send_streams(now)

    def _receive(self, link: _Link, now: float) -> None:
        for _ in range(self._max_datagrams):
            try:
                data, addr = link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.stats.rx_errors += 1
                return
            self.stats.rx_datagrams += 1
            link.peer = (str(addr[0]), int(addr[1]))
            for msg in self._decoder.decode(data):
                self.stats.rx_messages += 1
                self._handle(msg, now)

    def _handle(self, msg: object, now: float) -> None:
        decoded = decode_message(msg, thrust_full_scale_n=self.thrust_full_scale_n)
        if isinstance(decoded, DecodeError):
            if decoded.msg_type == "SET_ATTITUDE_TARGET":
                self.stats.setpoints_rejected += 1
            self.stats.last_reject_reason = f"{decoded.msg_type}: {decoded.reason}"
            return
        if isinstance(decoded, AttitudeSetpoint):
            if decoded.target_system not in (0, self.system_id) or decoded.target_component not in (
                0,
                self.component_id,
            ):
                self.stats.not_for_us += 1
                return
            if self.autopilot.on_setpoint(now, decoded.thrust_n, decoded.yaw_rate_radps):
                self.stats.setpoints += 1
            else:
                self.stats.setpoints_rejected += 1
        elif isinstance(decoded, CommandLong):
            self.stats.commands += 1
            ack = self.autopilot.on_command_long(now, decoded)
            if ack is None:
                self.stats.not_for_us += 1
            else:
                self._send_ack(ack)
        elif isinstance(decoded, SetMode):
            self.stats.commands += 1
            ack = self.autopilot.on_set_mode(
                now,
                decoded.base_mode,
                decoded.custom_mode,
                target_system=decoded.target_system,
                source=(decoded.src_system, decoded.src_component),
            )
            if ack is None:
                self.stats.not_for_us += 1
            else:
                self._send_ack(ack)
        # HEARTBEATs and anything else from the clients need no answer.

    def _drive_vehicle(self, now: float) -> None:
        setpoint = self.autopilot.active_setpoint(now)
        if setpoint is None:
            self.vehicle.apply_setpoint(None, None)
        else:
            self.vehicle.apply_setpoint(setpoint[0], setpoint[1])

    def _send_ack(self, ack: AckFields) -> None:
        """COMMAND_ACK to every client, addressed to the one that asked."""
        self._broadcast(
            self._encoder.command_ack(
                ack.command, ack.result, target_system=ack.target_system, target_component=ack.target_component
            )
        )

    def _send_streams(self, now: float) -> None:
        fields = self.autopilot.heartbeat_fields()
        changed = fields != self._last_heartbeat_fields
        if now >= self._next_heartbeat or changed:
            # Beyond the 1 Hz beat, an extra HEARTBEAT goes out at once when mode/arming/status change,
            # so a client sees a failsafe without waiting up to a second.
            if now >= self._next_heartbeat:
                self._next_heartbeat = _next_due(self._next_heartbeat, self._heartbeat_period, now)
            self._last_heartbeat_fields = fields
            base_mode, custom_mode, status = fields
            self._broadcast(
                self._encoder.heartbeat(
                    mav_type=MAV_TYPE_QUADROTOR,
                    autopilot=MAV_AUTOPILOT_PX4,
                    base_mode=base_mode,
                    custom_mode=custom_mode,
                    system_status=status,
                )
            )
        if now >= self._next_telemetry:
            self._next_telemetry = _next_due(self._next_telemetry, self._telemetry_period, now)
            values = tuple(float(v) for v in self.vehicle.telemetry())
            valid = len(values) == 12 and all(math.isfinite(v) for v in values)
            self.autopilot.set_estimate_valid(valid)
            if valid:
                t_ms = self.time_boot_ms(now)
                self._broadcast(self._encoder.attitude(t_ms, *values[:6]))
                self._broadcast(self._encoder.local_position_ned(t_ms, *values[6:]))

    def _send_statustext(self, event: AutopilotEvent) -> None:
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        for frame in self._encoder.statustext(event.severity, event.text, chunk_id=self._statustext_id):
            self._broadcast(frame)

    def _broadcast(self, data: bytes) -> None:
        for link in self._links:
            try:
                link.sock.sendto(data, link.destination)
                self.stats.tx_datagrams += 1
            except OSError:
                self.stats.tx_errors += 1

    # --- background runner and lifetime ----------------------------------------------------------
    def start(self, period_s: float = 0.002) -> SitlMavlinkServer:
        """Run :meth:`poll` in a daemon thread, waking on incoming data or every ``period_s``."""
        if self._thread is not None:
            raise RuntimeError("already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(float(period_s),), name="sitl-mavlink", daemon=True)
        self._thread.start()
        return self

    def _run(self, period_s: float) -> None:
        socks = [link.sock for link in self._links]
        while not self._stop.is_set():
            try:
                select.select(socks, [], [], period_s)
                self.poll()
            except Exception as exc:  # keep the test vehicle alive, remember why
                self.last_error = exc
                _log.exception("SITL MAVLink poll failed")
                self._stop.wait(period_s)

    def stop(self) -> None:
        """Stop the background thread (if any); the sockets stay open."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def close(self) -> None:
        """Stop and close the sockets. Idempotent."""
        self.stop()
        with self._lock:
            self._closed = True
            for link in self._links:
                link.close()

    def __enter__(self) -> SitlMavlinkServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _next_due(due: float, period: float, now: float) -> float:
    """Next deadline of a periodic stream; re-phases instead of bursting after a stall."""
    due += period
    return due if due > now else now + period
