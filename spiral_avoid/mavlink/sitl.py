"""The simulator's MAVLink side, laid out like PX4 SITL (instance 0).

Ports (PX4's ``px4-rc.mavlink``): the *offboard* link binds 127.0.0.1:14580 and sends to
127.0.0.1:14540, where an offboard API (MAVSDK, MAVROS, :class:`~spiral_avoid.mavlink.client.OffboardClient`)
listens with ``udpin``; the *GCS* link binds 127.0.0.1:18570 and sends to 127.0.0.1:14550
(QGroundControl, ``mavutil.mavlink_connection('udpin:127.0.0.1:14550')``). Any port can be 0
(ephemeral); the bound ports are :attr:`SitlMavlinkServer.offboard_port` / ``gcs_port``.

Both links carry HEARTBEAT (1 Hz, MAV_TYPE_QUADROTOR / MAV_AUTOPILOT_PX4), ATTITUDE and
LOCAL_POSITION_NED (``telemetry_rate_hz``, default 50 Hz), STATUSTEXT for autopilot events and
COMMAND_ACK for commands. Setpoints and commands are accepted on both.

Who is listened to
    * **Each link latches its first peer.** Until then it streams to its configured remote. PX4's
      UDP link records the partner address only while ``get_client_source_initialized()`` is false
      and never clears it (``src/modules/mavlink/mavlink_receiver.cpp``, ``MavlinkReceiver::run``;
      ``src/modules/mavlink/mavlink_main.h``). Stricter than PX4, which latches whatever datagram
      comes first: here only a datagram holding at least one valid MAVLink frame from an allowed
      sender (below) latches, so garbage cannot take the telemetry away; and once latched, datagrams
      from any other address are dropped undecoded (``foreign_peer_datagram``), where PX4 would
      still parse them.
    * **Commands and setpoints only from configured senders.** ``setpoint_senders`` may send
      SET_ATTITUDE_TARGET, ``command_senders`` COMMAND_LONG and SET_MODE; a sender is a
      ``(sysid, compid)`` pair, ``compid None`` = any component. The defaults are the project's
      bridge (1/191, MAV_COMP_ID_ONBOARD_COMPUTER, :class:`~spiral_avoid.mavlink.client.OffboardClient`)
      for both, and a ground station at sysid 255 (QGroundControl 255/190, pymavlink 255/0) for
      commands. This is ArduPilot's ``SYSID_ENFORCE`` with ``SYSID_MYGCS`` = 255
      (``libraries/GCS_MAVLink/GCS_Common.cpp``, ``GCS_MAVLINK::accept_packet``: own sysid or
      the GCS sysid), narrowed to components; PX4 itself filters only on the target. Foreign
      ones are dropped without an ACK (``foreign_sender``). Frames addressed to another
      ``target_system`` / ``target_component`` (0 = broadcast) are ignored (``not_for_us``).
    * Datagrams longer than :data:`MAX_DATAGRAM_BYTES` are dropped undecoded (``malformed``).
    * **Setpoints are read as stock PX4 reads them** (``mavlink_receiver.cpp``,
      ``handle_message_set_attitude_target``; :func:`~spiral_avoid.mavlink.records.setpoint_kind`): an
      attitude setpoint (attitude, yaw rate and thrust in use:
      :data:`~spiral_avoid.mavlink.constants.SETPOINT_TYPE_MASK`, 3, what the bridge sends) flies the
      quaternion's roll and pitch, the yaw rate and the thrust; a mask with the attitude and both
      roll/pitch rates ignored (the old 131) flies nothing and refreshes no offboard stream, as on
      PX4 (``setpoint_ignored``, logged, no STATUSTEXT since PX4 sends none). Stricter than PX4:
      body-rate setpoints (not simulated), ignored throttle or yaw rate, ``thrust_body``, non-finite
      values, a quaternion of norm not 1 and a normalised thrust outside [0, 1] are refused
      (``bad_setpoint``); the autopilot limits the yaw rate
      (:class:`~spiral_avoid.mavlink.autopilot.OffboardAutopilot`).

Companion reports routed to the ground station
    COLLISION (247) and STATUSTEXT from the offboard link's ``setpoint_senders`` (the companion:
    the bridge reports an avoidance with them) are counted (:attr:`SitlStats.collision_reports`,
    ``companion_texts``; the latest COLLISION in :attr:`SitlMavlinkServer.last_collision`) and sent
    on to the GCS link with their own source ids, as PX4 routes with ``MAV_0_FORWARD`` enabled, at
    most :data:`ROUTE_MAX_PER_S` per type and second (``route_flood``). Such reports from anyone else
    are not routed (``not_routed``, logged only: answering a STATUSTEXT with one could ping-pong).

MAVLink 2 signing (``offboard_signing`` / ``gcs_signing``)
    A link given a :class:`~spiral_avoid.mavlink.signing.SigningConfig` signs every frame it sends
    and decodes only correctly signed frames with a fresh timestamp: unsigned, badly signed,
    replayed and too-old frames are dropped before any rule above sees them (``unsigned``,
    ``bad_signature``, ``replayed``, ``too_old``; per link in :meth:`SitlMavlinkServer.signing_counts`),
    so they can neither latch the link nor command anything, and a signed link never takes an
    unsigned frame. Each link has its own encoder, decoder and timestamp file: a signed frame carries
    its link's id and timestamp, so every frame is encoded once per link. Like PX4 with
    ``MAV_SIGN_CFG`` = 2 (always; ``src/modules/mavlink/mavlink_sign_control.cpp``,
    ``MavlinkSignControl::accept_unsigned``), stricter in that PX4 still takes unsigned RADIO_STATUS,
    ADSB_VEHICLE and COLLISION: here a signed link takes a COLLISION report only signed, like the rest.

Every rejection is counted per reason in :attr:`SitlStats.rejected` (``foreign_peer_datagram``,
``malformed``, ``foreign_sender``, ``bad_setpoint``, ``setpoint_ignored``, ``not_routed``,
``route_flood``, and the autopilot's ``disarm_refused``,
``arm_refused``, ``mode_refused``, ``command_unsupported``, ``command_invalid``; the ground-station
services' ``request_denied``, ``param_unknown``, ``param_read_only``, ``param_invalid``,
``param_type_mismatch``; ``yaw_rate_clamped`` is a limit, not a rejection).
Log lines and STATUSTEXT about it are rate-limited to one per
``report_interval_s`` per reason, the next one saying how many were held back
(:class:`ReportLimiter`); STATUSTEXT goes out only for what a legitimate sender should hear about
(its bad setpoints, commands refused, foreign senders on its link), never for undecodable or
foreign-address datagrams.

Ground station (what QGroundControl needs to connect; PX4's ``src/modules/mavlink/``)
    * Streams on the GCS link only, at PX4's default GCS-link rates (``mavlink_main.cpp``,
      ``configure_streams_to_default``): SYS_STATUS 1 Hz (``streams/SYS_STATUS.hpp``; sensors
      present/enabled/healthy = :data:`SYS_STATUS_SENSORS`, none healthy while the telemetry is
      invalid; no battery: voltage/current/remaining "unknown"), EXTENDED_SYS_STATE 1 Hz (VTOL
      state MC, landed state ON_GROUND / IN_AIR from the vehicle's ``landed``), GLOBAL_POSITION_INT
      5 Hz (the local NED position reprojected around :attr:`SitlMavlinkServer.home`, default
      :data:`DEFAULT_HOME`, with PX4's azimuthal-equidistant ``MapProjection::reproject``,
      ``src/lib/geo/geo.cpp``; altitude AMSL = home altitude - z, relative altitude = -z) and
      HOME_POSITION 0.5 Hz (home = the local origin; ``streams/HOME_POSITION.hpp``).
    * MAV_CMD_REQUEST_MESSAGE (param1 = message id) for AUTOPILOT_VERSION (148), HOME_POSITION (242),
      SYS_STATUS, EXTENDED_SYS_STATE and GLOBAL_POSITION_INT, and the legacy
      MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (520, as PX4 up to 1.17 maps it: AUTOPILOT_VERSION
      whatever param1 is; MAVROS still asks with it): the message goes out on the asking link, then
      COMMAND_ACK ACCEPTED; any other message id is DENIED, as PX4's
      ``MavlinkReceiver::handle_request_message_command`` answers for a message it has no stream
      for (``mavlink_receiver.cpp``). AUTOPILOT_VERSION claims only what
      this server does (:data:`AUTOPILOT_CAPABILITIES`): MAVLINK2, PARAM_FLOAT and byte-wise
      parameter encoding (PX4's), SET_ATTITUDE_TARGET (in the one form above). Not COMMAND_INT,
      missions or FTP, which PX4 has and this server does not; MAVLink has no capability bit for
      signing (a signed link is simply one that takes nothing unsigned).
    * The parameter protocol over a :class:`~spiral_avoid.mavlink.autopilot.ParameterTable`
      (the autopilot's :func:`~spiral_avoid.mavlink.autopilot.autopilot_parameters` plus what the
      simulator hands in as ``parameters``), as PX4's ``mavlink_parameters.cpp``, on either link:
      PARAM_REQUEST_LIST sends every parameter as PARAM_VALUE (``param_count``, ``param_index``),
      :data:`PARAM_BURST` per poll on the asking link (PX4 sends up to 20 per loop on UDP); a new
      request restarts the list. PARAM_REQUEST_READ by index (>= 0) or by name answers with one
      PARAM_VALUE; an unknown one is counted (``param_unknown``) and gets nothing. PARAM_SET of a
      settable parameter sets it and echoes PARAM_VALUE to every link. PX4 has no read-only
      parameters; here a read-only one, or a value out of range / non-finite / not integral for an
      INT32, is refused and answered with the unchanged value, so the ground station shows what
      holds (``param_read_only``, ``param_invalid``). A wrong ``param_type`` is ignored, as PX4 does
      (``param_type_mismatch``), and so is an unknown name (``param_unknown``; the newest PX4 answers
      PARAM_ERROR, which this server does not send). No ``_HASH_CHECK``
      is sent (QGC then reads the whole list). All of it goes through ``command_senders`` like a
      command: a foreign sender's PARAM_SET or list request is dropped (``foreign_sender``).

The server never owns the simulation clock: :meth:`SitlMavlinkServer.poll` does one non-blocking
round (read every pending datagram, run the autopilot, apply the active setpoint to the vehicle,
send whatever stream is due) and the simulator calls it from its own loop, at least at the
telemetry rate. :meth:`SitlMavlinkServer.start` runs the same in a background thread for tests.
"""

from __future__ import annotations

import functools
import logging
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Final, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid import __version__
from spiral_avoid.mavlink.autopilot import (
    AckFields,
    AutopilotEvent,
    OffboardAutopilot,
    Parameter,
    ParameterTable,
    SetOutcome,
    autopilot_parameters,
)
from spiral_avoid.mavlink.constants import (
    DEFAULT_THRUST_FULL_SCALE_N,
    IGNORE_BODY_YAW_RATE,
    IGNORE_THROTTLE,
    MAV_AUTOPILOT_PX4,
    MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_PROTOCOL_CAPABILITY_MAVLINK2,
    MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
    MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_SEVERITY_WARNING,
    MAV_TYPE_QUADROTOR,
    MAV_VTOL_STATE_MC,
    MSG_ID_AUTOPILOT_VERSION,
    MSG_ID_HOME_POSITION,
    SETPOINT_TYPE_MASK,
    THRUST_BODY_SET,
)
from spiral_avoid.mavlink.datagram import DatagramDecoder, DecodeStats
from spiral_avoid.mavlink.decoders import decode_message
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.param_wire import param_from_wire
from spiral_avoid.mavlink.records import (
    AttitudeSetpoint,
    Collision,
    CommandLong,
    DecodeError,
    MavMessage,
    ParamRequestList,
    ParamRequestRead,
    ParamSet,
    SetMode,
)
from spiral_avoid.mavlink.signing import SigningConfig, SigningState

_log = logging.getLogger(__name__)

Address = tuple[str, int]
TelemetryTuple = tuple[float, float, float, float, float, float, float, float, float, float, float, float]
Sender = tuple[int, int | None]
"""An allowed MAVLink source: ``(sysid, compid)``; compid ``None`` = any component of that system."""

GCS_SYSTEM_ID: Final[int] = 255
"""The ground station's system id (QGroundControl's default; ArduPilot's ``SYSID_MYGCS`` default)."""
DEFAULT_SETPOINT_SENDERS: Final[tuple[Sender, ...]] = ((1, MAV_COMP_ID_ONBOARD_COMPUTER),)
"""Who may send SET_ATTITUDE_TARGET: the project's bridge (``OffboardClient``: 1/191)."""
DEFAULT_COMMAND_SENDERS: Final[tuple[Sender, ...]] = ((1, MAV_COMP_ID_ONBOARD_COMPUTER), (GCS_SYSTEM_ID, None))
"""Who may send COMMAND_LONG / SET_MODE: the bridge and a ground station at sysid 255 (any component)."""

_SETPOINT_TYPES: Final[frozenset[str]] = frozenset({"SET_ATTITUDE_TARGET"})
_COMMAND_TYPES: Final[frozenset[str]] = frozenset(
    {"COMMAND_LONG", "SET_MODE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"}
)
"""Sent only by ``command_senders``: commands, mode changes and the parameter protocol."""
_ROUTED_TYPES: Final[frozenset[str]] = frozenset({"COLLISION", "STATUSTEXT"})
"""Reports of the companion (``setpoint_senders``, offboard link) routed to the ground station."""
ROUTE_MAX_PER_S: Final[int] = 20
"""Routed reports per message type and second at most; more are dropped (``route_flood``)."""
STATUSTEXT_REASONS: Final[frozenset[str]] = frozenset({"foreign_sender", "bad_setpoint"})
"""Server-side rejections that also raise a (rate-limited) STATUSTEXT; the others are only logged."""
MAX_DATAGRAM_BYTES: Final[int] = 1500
"""Longer datagrams are dropped undecoded (``malformed``). PX4 reads up to 8000 bytes ("1500 is the Wifi
MTU", ``mavlink_receiver.cpp``); a client sends one frame (<= 280 bytes) per datagram, and parsing
kilobytes of garbage costs the simulator's loop a millisecond each."""
SIGNING_COUNTERS: Final[tuple[str, ...]] = ("signed", "unsigned_rejected", "bad_signature", "replayed", "too_old")
"""Per-link signing counters (:class:`~spiral_avoid.mavlink.datagram.DecodeStats` fields): accepted, then rejected."""
_SIGNING_REASONS: Final[dict[str, tuple[str, str]]] = {
    "unsigned_rejected": ("unsigned", "unsigned"),
    "bad_signature": ("bad_signature", "badly signed"),
    "replayed": ("replayed", "replayed (timestamp not newer than its stream's last)"),
    "too_old": ("too_old", "too old (timestamp over a minute behind)"),
}
"""Signing counter -> (rejection reason, what the log line calls such a frame)."""
_SOCKET_RCVBUF: Final[int] = 1 << 20
"""Receive buffer asked for per link (the kernel caps it at ``net.core.rmem_max``): room for a burst."""


@dataclass(frozen=True, slots=True)
class GeoPoint:
    """WGS-84 latitude and longitude [deg] and altitude AMSL [m]."""

    lat_deg: float
    lon_deg: float
    alt_m: float


DEFAULT_HOME: Final[GeoPoint] = GeoPoint(47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (``PX4_HOME_LAT`` / ``_LON`` / ``_ALT``: Zurich): the local NED origin."""
EARTH_RADIUS_M: Final[float] = 6371000.0
"""PX4's ``CONSTANTS_RADIUS_OF_EARTH`` (``src/lib/geo/geo.h``)."""
SYS_STATUS_SENSORS: Final[int] = (
    int(mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO)
    | int(mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL)
    | int(mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL)
    | int(mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION)
    | int(mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION)
    | int(mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL)
    | int(mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)
    | int(mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
)
"""What the simulated vehicle has and runs: rate gyro, accelerometer (its true state), rate, attitude,
yaw, altitude and horizontal-velocity control, motors. No GPS, magnetometer, baro, RC or battery."""
AUTOPILOT_CAPABILITIES: Final[int] = (
    MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
)
"""AUTOPILOT_VERSION ``capabilities``: only what this server implements (see the module docstring)."""
FLIGHT_SW_VERSION: Final[int] = (
    sum(int(part) << shift for part, shift in zip(__version__.split(".")[:3], (24, 16, 8), strict=False))
    | int(mavlink2.FIRMWARE_VERSION_TYPE_DEV)
)
"""The package version in PX4's layout (major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE)."""
PARAM_BURST: Final[int] = 5
"""PARAM_VALUEs of a list request sent per poll and link (at the 50 Hz poll rate: 250 per second)."""
SYS_STATUS_RATE_HZ: Final[float] = 1.0
EXTENDED_SYS_STATE_RATE_HZ: Final[float] = 1.0
GLOBAL_POSITION_RATE_HZ: Final[float] = 5.0
HOME_POSITION_RATE_HZ: Final[float] = 0.5


def ned_to_global(home: GeoPoint, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
    """Local NED [m] around ``home`` -> (lat [deg], lon [deg], alt AMSL [m]).

    PX4's ``MapProjection::reproject`` (``src/lib/geo/geo.cpp``, azimuthal equidistant projection).
    """
    lat0, lon0 = math.radians(home.lat_deg), math.radians(home.lon_deg)
    x_rad, y_rad = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
    c = math.hypot(x_rad, y_rad)
    if c > 0.0:
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * math.sin(lat0) + x_rad * sin_c * math.cos(lat0) / c)
        lon = lon0 + math.atan2(y_rad * sin_c, c * math.cos(lat0) * cos_c - x_rad * math.sin(lat0) * sin_c)
    else:
        lat, lon = lat0, lon0
    return math.degrees(lat), math.degrees(lon), home.alt_m - down_m


def parse_senders(text: str) -> tuple[Sender, ...]:
    """``"1:191,255:*"`` -> ``((1, 191), (255, None))``; raises ValueError naming the bad entry.

    sysid 1..255, compid 0..255 or ``*`` (any component); at least one entry.
    """
    out: list[Sender] = []
    for raw in text.split(","):
        item = raw.strip()
        if not item:
            continue
        sys_s, sep, comp_s = item.partition(":")
        try:
            sysid = int(sys_s.strip())
            compid = None if comp_s.strip() == "*" else int(comp_s.strip())
        except ValueError:
            sysid, compid, sep = -1, None, ""
        if not sep or not 1 <= sysid <= 255 or (compid is not None and not 0 <= compid <= 255):
            raise ValueError(f"sender {item!r}: expected <sysid 1..255>:<compid 0..255 or *>")
        out.append((sysid, compid))
    if not out:
        raise ValueError("no sender given (expected e.g. '1:191,255:*')")
    return tuple(out)


def format_senders(senders: Iterable[Sender]) -> str:
    """The inverse of :func:`parse_senders`."""
    return ",".join(f"{s}:{'*' if c is None else c}" for s, c in senders)


def sender_allowed(src: tuple[int, int], senders: Iterable[Sender]) -> bool:
    return any(src[0] == s and (c is None or src[1] == c) for s, c in senders)


def _unflyable(kind: str, mask: int) -> str | None:
    """Why this vehicle cannot fly a setpoint PX4 would take (None: it can)."""
    if kind == "body_rate":
        return f"body-rate setpoints are not simulated (send the attitude: type_mask {SETPOINT_TYPE_MASK})"
    if mask & IGNORE_THROTTLE:
        return "throttle ignored: PX4 would fly zero thrust"
    if mask & THRUST_BODY_SET:
        return "thrust_body is not in this MAVLink dialect: send the collective thrust"
    if mask & IGNORE_BODY_YAW_RATE:
        return "yaw rate ignored: the simulated vehicle yaws by rate only"
    return None


class VehicleLike(Protocol):
    """What the server needs of the simulated vehicle.

    A vehicle may also have a ``landed`` attribute (bool; PX4's land detector); without one it is
    taken to be in the air, so a disarm needs the force magic number.
    """

    def telemetry(self) -> tuple[float, ...]:
        """``(roll, pitch, yaw, rollspeed, pitchspeed, yawspeed, x, y, z, vx, vy, vz)``: rad, rad/s, m, m/s.

        Attitude of body FRD w.r.t. NED; position and velocity in the local NED frame.
        """
        ...

    def apply_setpoint(
        self, thrust_n: float | None, yaw_rate: float | None, attitude: tuple[float, float] | None = None
    ) -> None:
        """Fly ``(thrust [N], yaw rate [rad/s])`` at ``attitude`` = ``(roll, pitch)`` rad (FRD w.r.t.
        NED; None: the vehicle's own velocity hold); thrust ``None`` = its own hover/hold controller."""
        ...


class ReportLimiter:
    """At most one report per key every ``interval_s`` (server clock, s); counts what it held back."""

    def __init__(self, interval_s: float = 1.0) -> None:
        if not interval_s >= 0.0:
            raise ValueError(f"interval_s must be >= 0, got {interval_s}")
        self.interval_s = float(interval_s)
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self.suppressed = 0
        """Reports held back in total."""

    def allow(self, key: str, now: float) -> int | None:
        """``None``: hold this one back (counted). Else report it; the value is how many were held since."""
        last = self._last.get(key)
        if last is not None and 0.0 <= now - last < self.interval_s:
            self._held[key] = self._held.get(key, 0) + 1
            self.suppressed += 1
            return None
        self._last[key] = now
        return self._held.pop(key, 0)


@dataclass
class SitlStats:
    """Counters of one server."""

    rx_datagrams: int = 0
    rx_messages: int = 0
    setpoints: int = 0
    """Setpoints accepted (all from allowed senders)."""
    setpoints_rejected: int = 0
    """Setpoints of allowed senders that were not valid (also in ``rejected['bad_setpoint']``)."""
    setpoints_ignored: int = 0
    """Setpoints whose mask PX4 flies nothing with (also in ``rejected['setpoint_ignored']``)."""
    commands: int = 0
    """Commands of allowed senders, addressed to this autopilot, handled (answered with an ACK)."""
    commands_accepted: int = 0
    not_for_us: int = 0
    tx_datagrams: int = 0
    tx_errors: int = 0
    rx_errors: int = 0
    decode: DecodeStats = field(default_factory=DecodeStats)
    last_reject_reason: str | None = None
    rejected: dict[str, int] = field(default_factory=dict)
    """Rejected traffic by reason (see the module docstring); the autopilot's refusals are merged in."""
    accepted: dict[str, int] = field(default_factory=dict)
    """Setpoints and commands that took effect (ACCEPTED), by link name (``offboard``, ``gcs``)."""
    accepted_commands: dict[str, int] = field(default_factory=dict)
    """The commands among ``accepted``, by link name."""
    statustext_suppressed: int = 0
    collision_reports: int = 0
    """COLLISION reports of the companion received (and routed to the ground station)."""
    companion_texts: int = 0
    """STATUSTEXT frames of the companion received (and routed to the ground station)."""
    routed: int = 0
    """Companion reports sent on to the ground-station link."""
    log_suppressed: int = 0
    params_sent: int = 0
    """PARAM_VALUEs sent (list, reads, echoes), over all links."""
    params_set: int = 0
    """PARAM_SETs that changed a parameter."""


class _Link:
    """One UDP endpoint: bound locally, sending to a configured remote until it latches its peer."""

    def __init__(
        self,
        name: str,
        bind: Address,
        remote: Address,
        *,
        ids: tuple[int, int],
        stats: DecodeStats,
        signing: SigningConfig | None = None,
    ) -> None:
        self.name = name
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # No SO_REUSEADDR: on Linux it would let two servers share a UDP port and split its traffic.
            self.sock.bind(bind)
            self.sock.setblocking(False)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _SOCKET_RCVBUF)
        except OSError:
            self.sock.close()
            raise
        self.remote: Address = remote
        self.peer: Address | None = None
        """The latched peer (never changes once set)."""
        try:
            state = SigningState.acquire(signing) if signing is not None else None
        except BaseException:
            self.sock.close()
            raise
        self.encoder = MavlinkEncoder(ids[0], ids[1], signing=state)
        self.decoder = DatagramDecoder(stats, signing=state)
        if state is not None:
            state.release()  # the encoder and decoder hold their own references
        self.signing: dict[str, int] | None = None if state is None else dict.fromkeys(SIGNING_COUNTERS, 0)
        """Signed links: frames accepted and rejected, by :data:`SIGNING_COUNTERS` key; None = unsigned link."""

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    @property
    def destination(self) -> Address:
        return self.peer if self.peer is not None else self.remote

    def close(self) -> None:
        self.sock.close()
        self.encoder.close()
        self.decoder.close()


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
        setpoint_senders: Iterable[Sender] = DEFAULT_SETPOINT_SENDERS,
        command_senders: Iterable[Sender] = DEFAULT_COMMAND_SENDERS,
        report_interval_s: float = 1.0,
        on_warning: Callable[[str], None] | None = None,
        offboard_signing: SigningConfig | None = None,
        gcs_signing: SigningConfig | None = None,
        parameters: Iterable[Parameter] = (),
        home: GeoPoint = DEFAULT_HOME,
    ) -> None:
        """``gcs_remote=None`` disables the GCS link. ``clock`` returns seconds (monotonic).

        ``report_interval_s``: at most one log line and one STATUSTEXT per rejection reason (and per
        autopilot event kind) this often, server clock. ``on_warning`` takes those log lines (default:
        this module's :mod:`logging` logger), e.g. a node's logger. ``offboard_signing`` /
        ``gcs_signing`` make that link a signed one (see the module docstring); opening a timestamp
        file may raise :class:`~spiral_avoid.core.errors.ParameterError`. ``parameters`` are shown
        after the autopilot's own (see the module docstring; names must not repeat); ``home`` is the
        geographic position of the local NED origin.
        """
        if not (telemetry_rate_hz > 0 and heartbeat_rate_hz > 0):
            raise ValueError("stream rates must be > 0")
        self.setpoint_senders = tuple(setpoint_senders)
        self.command_senders = tuple(command_senders)
        if not self.setpoint_senders or not self.command_senders:
            raise ValueError("setpoint_senders and command_senders must name at least one sender")
        self.vehicle = vehicle
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.autopilot = (
            autopilot if autopilot is not None else OffboardAutopilot(system_id=system_id, component_id=component_id)
        )
        self.thrust_full_scale_n = float(thrust_full_scale_n)
        self.parameters = ParameterTable([*autopilot_parameters(self.autopilot), *parameters])
        self.home = home
        self._param_cursor: dict[str, int] = {}
        """Link name -> index of the next PARAM_VALUE of a list request in progress."""
        self.stats = SitlStats()
        self._clock = clock
        self._telemetry_period = 1.0 / float(telemetry_rate_hz)
        self._heartbeat_period = 1.0 / float(heartbeat_rate_hz)
        self._max_datagrams = int(max_datagrams_per_poll)
        self._warn = on_warning if on_warning is not None else _log.warning
        self._log_limiter = ReportLimiter(report_interval_s)
        self._text_limiter = ReportLimiter(report_interval_s)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        self.last_error: BaseException | None = None
        self._links: list[_Link] = []
        self._gcs: _Link | None = None
        self.last_collision: Collision | None = None
        """The companion's latest COLLISION report."""
        self._route_window: dict[str, tuple[int, int]] = {}
        try:
            ids, decode_stats = (self.system_id, self.component_id), self.stats.decode
            self._offboard = _Link("offboard", (bind_host, int(offboard_local_port)), offboard_remote,
                                   ids=ids, stats=decode_stats, signing=offboard_signing)
            self._links.append(self._offboard)
            if gcs_remote is not None:
                self._gcs = _Link("gcs", (bind_host, int(gcs_local_port)), gcs_remote,
                                  ids=ids, stats=decode_stats, signing=gcs_signing)
                self._links.append(self._gcs)
        except BaseException:  # a port taken, a timestamp file in use: release what was opened
            self.close()
            raise
        for link in self._links:
            self.stats.accepted[link.name] = 0
            self.stats.accepted_commands[link.name] = 0
        self._boot_t = clock()
        self._next_heartbeat = self._boot_t
        self._next_telemetry = self._boot_t
        self._next_gcs_due: dict[str, float] = dict.fromkeys(
            ("SYS_STATUS", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT", "HOME_POSITION"), self._boot_t
        )
        self._last_values: tuple[float, ...] | None = None
        self._statustext_id = 0
        self._last_heartbeat_fields: tuple[int, int, int] | None = None
        self._update_landed()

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
        """Address the offboard link latched (it replies there), or None before anyone valid spoke."""
        return self._offboard.peer

    @property
    def gcs_peer(self) -> Address | None:
        """Address the GCS link latched, or None."""
        return self._gcs.peer if self._gcs is not None else None

    def time_boot_ms(self, now: float) -> int:
        """Milliseconds since boot, rounded (not truncated: 0.35 s is 349.99... ms in floating point), mod 2^32."""
        return round(max(0.0, now - self._boot_t) * 1000.0) & 0xFFFFFFFF

    def signing_counts(self) -> dict[str, dict[str, int]]:
        """Signed links only: link name -> frames accepted (``signed``) and rejected, by :data:`SIGNING_COUNTERS`."""
        with self._lock:
            return {link.name: dict(link.signing) for link in self._links if link.signing is not None}

    def rejection_counts(self) -> dict[str, int]:
        """Rejected traffic by reason: the server's own and the autopilot's refusals and limits."""
        out = dict(self.stats.rejected)
        for key, n in getattr(self.autopilot, "counters", {}).items():
            if key != "bad_setpoint":  # the server counts those itself (they reached it as bad_setpoint)
                out[key] = out.get(key, 0) + int(n)
        return out

    # --- the loop ------------------------------------------------------------------------------
    def poll(self, now: float | None = None) -> None:
        """One non-blocking round: receive, run the autopilot, drive the vehicle, send due streams."""
        with self._lock:
            if self._closed:
                return
            if now is None:
                now = self._clock()
            self._update_landed()
            for link in self._links:
                self._receive(link, now)
            for event in self.autopilot.tick(now):
                self._send_statustext(event, now)
            self._drive_vehicle(now)
            self._send_streams(now)

    def _update_landed(self) -> None:
        set_landed = getattr(self.autopilot, "set_landed", None)
        if set_landed is not None:
            set_landed(bool(getattr(self.vehicle, "landed", False)))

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
            src: Address = (str(addr[0]), int(addr[1]))
            if link.peer is not None and src != link.peer:
                self._reject(
                    "foreign_peer_datagram",
                    f"{link.name} link: datagram from {src[0]}:{src[1]} dropped (latched to "
                    f"{link.peer[0]}:{link.peer[1]})",
                    now,
                )
                continue
            if len(data) > MAX_DATAGRAM_BYTES:
                self._reject("malformed", f"{link.name} link: {len(data)} B datagram from {src[0]}:{src[1]} "
                             f"(> {MAX_DATAGRAM_BYTES} B) dropped", now)
                continue
            errors_before = self.stats.decode.errors
            signing_before = _signing_snapshot(self.stats.decode) if link.signing is not None else ()
            messages = link.decoder.decode(data)
            unverified = self._count_signing(link, signing_before, src, now)
            if self.stats.decode.errors - errors_before > unverified or (not messages and not unverified):
                what = f"{len(data)} B datagram from {src[0]}:{src[1]}"
                self._reject("malformed", f"{link.name} link: {what} is not (only) valid MAVLink", now)
            if link.peer is None and any(self._from_allowed_sender(m) for m in messages):
                link.peer = src
                _log.info("%s link: partner %s:%d latched", link.name, src[0], src[1])
            for msg in messages:
                self.stats.rx_messages += 1
                self._handle(msg, link, now)

    def _count_signing(self, link: _Link, before: tuple[int, ...], src: Address, now: float) -> int:
        """Add one datagram's signing verdicts to ``link``'s counters and report each kind of rejection
        (rate-limited, never a STATUSTEXT); returns how many of its frames were rejected."""
        if link.signing is None:
            return 0
        rejected = 0
        for key, n_before in zip(SIGNING_COUNTERS, before, strict=True):
            n = int(getattr(self.stats.decode, key)) - n_before
            if n <= 0:
                continue
            link.signing[key] += n
            if key in _SIGNING_REASONS:
                rejected += n
                reason, what = _SIGNING_REASONS[key]
                self._reject(reason, f"{link.name} link: {n} {what} frame(s) from {src[0]}:{src[1]} dropped", now)
        return rejected

    def _from_allowed_sender(self, msg: MavMessage) -> bool:
        src = _source(msg)
        return sender_allowed(src, self.setpoint_senders) or sender_allowed(src, self.command_senders)

    def _addressed(self, msg: MavMessage) -> bool:
        try:
            target_system = int(getattr(msg, "target_system", 0))
            target_component = int(getattr(msg, "target_component", 0))
        except (TypeError, ValueError):
            return False
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)

    def _handle(self, msg: MavMessage, link: _Link, now: float) -> None:
        try:
            msg_type = str(msg.get_type())
        except AttributeError:
            return
        if msg_type in _ROUTED_TYPES:
            self._route(msg, msg_type, link, now)
            return
        is_setpoint = msg_type in _SETPOINT_TYPES
        if not is_setpoint and msg_type not in _COMMAND_TYPES:
            return  # HEARTBEATs and anything else from the clients need no answer and change nothing
        if not self._addressed(msg):
            self.stats.not_for_us += 1
            return
        src = _source(msg)
        if not sender_allowed(src, self.setpoint_senders if is_setpoint else self.command_senders):
            self._reject("foreign_sender", f"{msg_type} from {src[0]}/{src[1]} on the {link.name} link ignored", now)
            return
        decoded = decode_message(msg, thrust_full_scale_n=self.thrust_full_scale_n)
        if isinstance(decoded, DecodeError):
            if is_setpoint:
                self._bad_setpoint(decoded.reason, now)
            else:
                self._reject("malformed", f"{decoded.msg_type}: {decoded.reason}", now)
            return
        if isinstance(decoded, AttitudeSetpoint):
            self._on_setpoint(decoded, link, now)
        elif isinstance(decoded, CommandLong):
            if decoded.command in (MAV_CMD_REQUEST_MESSAGE, MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
                self._answer(self._on_request(decoded, link, now), link)
            else:
                self._answer(self.autopilot.on_command_long(now, decoded), link)
        elif isinstance(decoded, ParamRequestList):
            self._param_cursor[link.name] = 0  # a new request restarts the list (PX4: _send_all_index = 0)
        elif isinstance(decoded, ParamRequestRead):
            self._on_param_read(decoded, link, now)
        elif isinstance(decoded, ParamSet):
            self._on_param_set(decoded, link, now)
        elif isinstance(decoded, SetMode):
            ack = self.autopilot.on_set_mode(
                now,
                decoded.base_mode,
                decoded.custom_mode,
                target_system=decoded.target_system,
                source=(decoded.src_system, decoded.src_component),
            )
            self._answer(ack, link)

    # --- ground-station services ----------------------------------------------------------------
    def _on_request(self, cmd: CommandLong, link: _Link, now: float) -> AckFields:
        """MAV_CMD_REQUEST_MESSAGE / _AUTOPILOT_CAPABILITIES: send the message on ``link``, then the ACK."""
        if cmd.command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            # PX4 <= 1.17 maps the legacy command to AUTOPILOT_VERSION whatever param1 says (mavlink_receiver.cpp)
            msg_id: int | None = MSG_ID_AUTOPILOT_VERSION
        else:
            msg_id = _integral(cmd.params[0])
        encode = self._message_encoder(msg_id, now) if msg_id is not None else None
        if encode is None:
            self._reject("request_denied", f"{link.name} link: message {cmd.params[0]!r} requested, not available", now)
            result = MAV_RESULT_DENIED
        else:
            self._send_on(link, encode)
            result = MAV_RESULT_ACCEPTED
        return AckFields(cmd.command, result, target_system=cmd.src_system, target_component=cmd.src_component)

    def _message_encoder(self, msg_id: int, now: float) -> Callable[[MavlinkEncoder], bytes] | None:
        """How to encode the requestable message ``msg_id`` now, or None (not available)."""
        if msg_id == MSG_ID_AUTOPILOT_VERSION:
            uid = (0x5341 << 48) | (self.system_id << 8) | self.component_id  # "SA", then this vehicle's ids
            return lambda enc: enc.autopilot_version(AUTOPILOT_CAPABILITIES, FLIGHT_SW_VERSION, uid=uid)
        if msg_id == MSG_ID_HOME_POSITION:
            return self._home_position_encoder(now)
        if msg_id == int(mavlink2.MAVLINK_MSG_ID_SYS_STATUS):
            return self._sys_status_encoder()
        if msg_id == int(mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
            return self._extended_sys_state_encoder()
        if msg_id == int(mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            return self._global_position_encoder(now)
        return None

    def _home_position_encoder(self, now: float) -> Callable[[MavlinkEncoder], bytes]:
        home, t_us = self.home, round(max(0.0, now - self._boot_t) * 1e6)
        return lambda enc: enc.home_position(home.lat_deg, home.lon_deg, home.alt_m, (0.0, 0.0, 0.0), t_us)

    def _sys_status_encoder(self) -> Callable[[MavlinkEncoder], bytes]:
        values = self._last_values
        healthy = SYS_STATUS_SENSORS if values is not None and _valid_telemetry(values) else 0
        return lambda enc: enc.sys_status(SYS_STATUS_SENSORS, healthy)

    def _extended_sys_state_encoder(self) -> Callable[[MavlinkEncoder], bytes]:
        landed = MAV_LANDED_STATE_ON_GROUND if getattr(self.vehicle, "landed", False) else MAV_LANDED_STATE_IN_AIR
        return lambda enc: enc.extended_sys_state(MAV_VTOL_STATE_MC, landed)

    def _global_position_encoder(self, now: float) -> Callable[[MavlinkEncoder], bytes] | None:
        values = self._last_values
        if values is None or not _valid_telemetry(values):
            return None  # no position estimate: PX4 sends no GLOBAL_POSITION_INT either
        lat, lon, alt = ned_to_global(self.home, values[6], values[7], values[8])
        t_ms, rel, vel, yaw = self.time_boot_ms(now), -values[8], (values[9], values[10], values[11]), values[2]
        return lambda enc: enc.global_position_int(t_ms, lat, lon, alt, rel, vel, yaw)

    def _send_param(self, index: int, send: Callable[[Callable[[MavlinkEncoder], bytes]], None]) -> None:
        p, count = self.parameters[index], len(self.parameters)
        value = float(p.get())
        send(lambda enc: enc.param_value(p.name, value, p.param_type, count, index))
        self.stats.params_sent += 1

    def _on_param_read(self, req: ParamRequestRead, link: _Link, now: float) -> None:
        index = req.param_index if req.param_index >= 0 else self.parameters.index_of(req.param_id)
        if index is None or index >= len(self.parameters):
            what = f"index {req.param_index}" if req.param_index >= 0 else repr(req.param_id)
            self._reject("param_unknown", f"{link.name} link: PARAM_REQUEST_READ of unknown parameter {what}", now)
            return
        self._send_param(index, lambda encode: self._send_on(link, encode))

    def _on_param_set(self, req: ParamSet, link: _Link, now: float) -> None:
        try:
            value = param_from_wire(req.param_value, req.param_type)
        except (OverflowError, ValueError, struct.error):
            value = math.nan  # refused below as param_invalid
        outcome, index = self.parameters.set(req.param_id, value, req.param_type)
        if outcome is SetOutcome.SET and index is not None:
            self.stats.params_set += 1
            _log.info("parameter %s set to %g by %d/%d", req.param_id, value, req.src_system, req.src_component)
            self._send_param(index, self._broadcast)  # every client learns the new value (PX4: all instances)
            return
        self._reject(str(outcome), f"{link.name} link: PARAM_SET {req.param_id!r} = {value!r} "
                     f"(type {req.param_type}) refused", now)
        if index is not None and outcome in (SetOutcome.READ_ONLY, SetOutcome.INVALID):
            self._send_param(index, lambda encode: self._send_on(link, encode))  # the value stays what it was

    def _send_param_lists(self) -> None:
        for link in self._links:
            start = self._param_cursor.get(link.name)
            if start is None:
                continue
            end = min(len(self.parameters), start + PARAM_BURST)
            send = functools.partial(self._send_on, link)
            for index in range(start, end):
                self._send_param(index, send)
            if end >= len(self.parameters):
                del self._param_cursor[link.name]
            else:
                self._param_cursor[link.name] = end

    def _send_gcs_streams(self, now: float) -> None:
        gcs = self._gcs
        if gcs is None:
            return
        makers: dict[str, Callable[[], Callable[[MavlinkEncoder], bytes] | None]] = {
            "SYS_STATUS": self._sys_status_encoder,
            "EXTENDED_SYS_STATE": self._extended_sys_state_encoder,
            "GLOBAL_POSITION_INT": lambda: self._global_position_encoder(now),
            "HOME_POSITION": lambda: self._home_position_encoder(now),
        }
        rates = {"SYS_STATUS": SYS_STATUS_RATE_HZ, "EXTENDED_SYS_STATE": EXTENDED_SYS_STATE_RATE_HZ,
                 "GLOBAL_POSITION_INT": GLOBAL_POSITION_RATE_HZ, "HOME_POSITION": HOME_POSITION_RATE_HZ}
        for name, make in makers.items():
            if now < self._next_gcs_due[name]:
                continue
            self._next_gcs_due[name] = _next_due(self._next_gcs_due[name], 1.0 / rates[name], now)
            encode = make()
            if encode is not None:
                self._send_on(gcs, encode)

    def _route(self, msg: MavMessage, msg_type: str, link: _Link, now: float) -> None:
        """A companion's COLLISION or STATUSTEXT: kept, counted and routed to the ground station with
        its own source ids, as PX4 forwards with ``MAV_0_FORWARD`` (``mavlink_main.cpp``,
        ``Mavlink::forward_message``), at most :data:`ROUTE_MAX_PER_S` per type and second. Only from
        the offboard link's ``setpoint_senders``: anyone else's reports are dropped."""
        src = _source(msg)
        if link is not self._offboard or not sender_allowed(src, self.setpoint_senders):
            self._reject("not_routed", f"{msg_type} from {src[0]}/{src[1]} on the {link.name} link not routed", now)
            return
        decoded = decode_message(msg)
        if isinstance(decoded, DecodeError):
            self._reject("malformed", f"{decoded.msg_type}: {decoded.reason}", now)
            return
        if isinstance(decoded, Collision):
            self.stats.collision_reports += 1
            self.last_collision = decoded
        else:
            self.stats.companion_texts += 1
        second = math.floor(now)
        window, n = self._route_window.get(msg_type, (second, 0))
        n = n + 1 if window == second else 1
        self._route_window[msg_type] = (second, n)
        if n > ROUTE_MAX_PER_S:
            self._reject("route_flood", f"{msg_type} from {src[0]}/{src[1]}: over {ROUTE_MAX_PER_S}/s, not routed", now)
            return
        if self._gcs is not None:
            self._send_on(self._gcs, lambda enc: enc.forward(msg, *src))
            self.stats.routed += 1

    def _on_setpoint(self, sp: AttitudeSetpoint, link: _Link, now: float) -> None:
        """Fly what stock PX4 flies (:func:`~spiral_avoid.mavlink.records.setpoint_kind`), refuse the rest.

        As ``mavlink_receiver.cpp``: a mask with the attitude and both roll/pitch rates ignored
        (e.g. :data:`~spiral_avoid.mavlink.constants.LEGACY_TYPE_MASK`) publishes nothing, not even
        offboard proof of life, and PX4 says nothing on the link: counted (``setpoint_ignored``) and
        logged here, no STATUSTEXT. Setpoints PX4 would fly but this vehicle cannot are refused with
        a reason (``bad_setpoint``, STATUSTEXT): body rates (not simulated), throttle ignored (PX4
        would fly zero thrust), ``thrust_body`` (not in this dialect), yaw rate ignored (the
        simulated yaw is flown by rate, eq. 23; PX4 would hold the quaternion's yaw).
        """
        kind, mask = sp.kind, sp.type_mask
        if kind == "none":
            self.stats.setpoints_ignored += 1
            self._reject(
                "setpoint_ignored",
                f"SET_ATTITUDE_TARGET type_mask {mask}: attitude and body rates ignored, PX4 flies nothing "
                f"(send the attitude: type_mask {SETPOINT_TYPE_MASK})",
                now,
            )
            return
        refusal = _unflyable(kind, mask)
        if refusal is not None:
            self._bad_setpoint(f"type_mask {mask}: {refusal}", now)
            return
        if self.autopilot.on_setpoint(now, sp.thrust_n, sp.yaw_rate_radps, attitude=(sp.roll_rad, sp.pitch_rad)):
            self.stats.setpoints += 1
            self.stats.accepted[link.name] += 1
        else:
            self._bad_setpoint(f"thrust {sp.thrust_n} N, yaw rate {sp.yaw_rate_radps} rad/s refused", now)

    def _bad_setpoint(self, reason: str, now: float) -> None:
        self.stats.setpoints_rejected += 1
        self._reject("bad_setpoint", f"SET_ATTITUDE_TARGET: {reason}", now)

    def _answer(self, ack: AckFields | None, link: _Link) -> None:
        if ack is None:
            self.stats.not_for_us += 1
            return
        self.stats.commands += 1
        if ack.result == MAV_RESULT_ACCEPTED:
            self.stats.commands_accepted += 1
            self.stats.accepted[link.name] += 1
            self.stats.accepted_commands[link.name] += 1
        self._send_ack(ack)

    def _reject(self, reason: str, detail: str, now: float) -> None:
        """Count a rejection; log it (and STATUSTEXT it, for :data:`STATUSTEXT_REASONS`), rate-limited per reason."""
        self.stats.rejected[reason] = self.stats.rejected.get(reason, 0) + 1
        self.stats.last_reject_reason = detail
        held = self._log_limiter.allow(reason, now)
        if held is None:
            self.stats.log_suppressed += 1
        else:
            total = self.stats.rejected[reason]
            self._warn(f"rejected ({reason}, {total} so far{_held_note(held)}): {detail}")
        if reason in STATUSTEXT_REASONS:
            self._send_statustext(AutopilotEvent(MAV_SEVERITY_WARNING, _statustext_of(reason, detail), reason), now)

    def _drive_vehicle(self, now: float) -> None:
        setpoint = self.autopilot.active_setpoint(now)
        if setpoint is None:
            self.vehicle.apply_setpoint(None, None)
        else:
            self.vehicle.apply_setpoint(setpoint[0], setpoint[1], self.autopilot.last_attitude)

    def _send_ack(self, ack: AckFields) -> None:
        """COMMAND_ACK to every client, addressed to the one that asked."""
        self._broadcast(
            lambda enc: enc.command_ack(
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
                lambda enc: enc.heartbeat(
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
            valid = _valid_telemetry(values)
            self._last_values = values
            self.autopilot.set_estimate_valid(valid)
            if valid:
                t_ms = self.time_boot_ms(now)
                self._broadcast(lambda enc: enc.attitude(t_ms, *values[:6]))
                self._broadcast(lambda enc: enc.local_position_ned(t_ms, *values[6:]))
        self._send_gcs_streams(now)
        self._send_param_lists()

    def _send_statustext(self, event: AutopilotEvent, now: float) -> None:
        """STATUSTEXT to every client, at most one per event kind per ``report_interval_s``."""
        held = self._text_limiter.allow(event.key or event.text, now)
        if held is None:
            self.stats.statustext_suppressed += 1
            return
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        text, chunk_id = event.text + _held_note(held), self._statustext_id
        self._broadcast(lambda enc: enc.statustext(event.severity, text, chunk_id=chunk_id))

    def _broadcast(self, encode: Callable[[MavlinkEncoder], bytes | list[bytes]]) -> None:
        """Send to every link's client; ``encode`` runs once per link (a signed frame carries the link's id)."""
        for link in self._links:
            self._send_on(link, encode)

    def _send_on(self, link: _Link, encode: Callable[[MavlinkEncoder], bytes | list[bytes]]) -> None:
        """Send to one link's client (its latched peer, else its configured remote)."""
        frames = encode(link.encoder)
        for data in (frames,) if isinstance(frames, bytes) else frames:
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


def _source(msg: MavMessage) -> tuple[int, int]:
    """``(sysid, compid)`` of a parsed frame's header; ``(-1, -1)`` for a message without one."""
    try:
        return int(msg.get_srcSystem()), int(msg.get_srcComponent())
    except (AttributeError, TypeError, ValueError):
        return -1, -1


def _valid_telemetry(values: tuple[float, ...]) -> bool:
    return len(values) == 12 and all(math.isfinite(v) for v in values)


def _integral(value: float) -> int | None:
    """A command parameter that encodes a non-negative integer (a message id), or None."""
    if not math.isfinite(value) or not 0.0 <= value < 2**24 or value != round(value):
        return None
    return round(value)


def _signing_snapshot(stats: DecodeStats) -> tuple[int, ...]:
    return tuple(int(getattr(stats, key)) for key in SIGNING_COUNTERS)


def _held_note(held: int) -> str:
    return f" (+{held} similar suppressed)" if held else ""


def _statustext_of(reason: str, detail: str) -> str:
    if reason == "foreign_sender":
        return "Rejected: " + detail.replace(" ignored", "")
    return "Offboard setpoint rejected: " + detail.removeprefix("SET_ATTITUDE_TARGET: ")


def _next_due(due: float, period: float, now: float) -> float:
    """Next deadline of a periodic stream; re-phases instead of bursting after a stall."""
    due += period
    return due if due > now else now + period
