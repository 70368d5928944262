"""The offboard side of the link, as used by the ROS bridge (no rclpy).

:class:`OffboardClient` behaves like MAVSDK/MAVROS on ``udpin``: it binds ``127.0.0.1:14540`` (PX4
SITL's offboard remote port), waits for the autopilot's HEARTBEAT, learns the autopilot's address
from it and sends everything there. It sends its own HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) at
1 Hz once the autopilot is known.

Link supervision: ``WAITING`` until the first autopilot heartbeat, ``CONNECTED`` while heartbeats
arrive, ``LOST`` after ``link_timeout_s`` (3 s) without one. While LOST it keeps listening and goes
back to CONNECTED on the next heartbeat, from whatever address it now comes (an autopilot restart
may change the port). Both transitions are reported by :meth:`OffboardClient.poll`.

Stale-command guard: :meth:`OffboardClient.send_setpoint` takes the command's own timestamp and
refuses (and counts) a command older than ``max_command_age_s`` (3 control periods = 75 ms) or
stamped more than that in the future (a clock mix-up), so a stalled controller can never have an
old command forwarded as if it were current.

PX4 accepts OFFBOARD only after setpoints have streamed for a while, so switching is a handshake:
:class:`OffboardHandshake` (non-blocking, one :meth:`~OffboardHandshake.step` per control tick) or
:func:`run_offboard_handshake` (blocking) stream setpoints, optionally arm, then request OFFBOARD
and wait for the COMMAND_ACK, re-sending the request if no ACK comes.
"""

from __future__ import annotations

import enum
import math
import select
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from spiral_avoid.mavlink.codec import (
    DEFAULT_THRUST_FULL_SCALE_N,
    MAV_AUTOPILOT_INVALID,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_RESULT_ACCEPTED,
    MAV_STATE_ACTIVE,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
    PX4_MODES,
    Attitude,
    CommandAck,
    DatagramDecoder,
    DecodeError,
    DecodeStats,
    Heartbeat,
    LocalPosition,
    MavlinkEncoder,
    StatusText,
    StatusTextAssembler,
    decode_message,
)

Address = tuple[str, int]


class LinkState(enum.Enum):
    WAITING = "WAITING"
    """No autopilot heartbeat seen yet."""
    CONNECTED = "CONNECTED"
    LOST = "LOST"


@dataclass(frozen=True, slots=True)
class LinkStatus:
    state: LinkState
    seconds_since_heartbeat: float | None
    autopilot_address: Address | None


@dataclass(frozen=True, slots=True)
class LinkEvent:
    """A link state transition, stamped with the poll time it was detected at."""

    t: float
    state: LinkState
    previous: LinkState
    seconds_since_heartbeat: float | None


class SendResult(enum.Enum):
    SENT = "SENT"
    STALE = "STALE"
    """Older than ``max_command_age_s``: dropped."""
    FUTURE = "FUTURE"
    """Stamped more than ``max_command_age_s`` ahead of ``now`` (clock mix-up): dropped."""
    INVALID = "INVALID"
    """Non-finite thrust, yaw rate or stamp: dropped."""
    NO_LINK = "NO_LINK"
    """No autopilot address known yet: dropped."""
    SEND_ERROR = "SEND_ERROR"


@dataclass(frozen=True, slots=True)
class AckRecord:
    t: float
    """Client time the ACK was received."""
    ack: CommandAck


@dataclass(frozen=True, slots=True)
class StatusRecord:
    t: float
    status: StatusText


@dataclass
class ClientStats:
    sent: int = 0
    dropped_stale: int = 0
    dropped_future: int = 0
    dropped_invalid: int = 0
    dropped_no_link: int = 0
    send_errors: int = 0
    commands_sent: int = 0
    rx_datagrams: int = 0
    rx_messages: int = 0
    rejected_messages: int = 0
    """Messages that decoded to a :class:`~spiral_avoid.mavlink.codec.DecodeError` (e.g. NaN telemetry)."""
    foreign_messages: int = 0
    """Messages from another system id."""
    decode: DecodeStats = field(default_factory=DecodeStats)


@dataclass
class ClientUpdate:
    """What one :meth:`OffboardClient.poll` received, in arrival order."""

    attitudes: list[Attitude] = field(default_factory=list)
    local_positions: list[LocalPosition] = field(default_factory=list)
    heartbeats: list[Heartbeat] = field(default_factory=list)
    statustexts: list[StatusText] = field(default_factory=list)
    acks: list[CommandAck] = field(default_factory=list)
    link_events: list[LinkEvent] = field(default_factory=list)
    errors: list[DecodeError] = field(default_factory=list)

    @property
    def attitude(self) -> Attitude | None:
        return self.attitudes[-1] if self.attitudes else None

    @property
    def local_position(self) -> LocalPosition | None:
        return self.local_positions[-1] if self.local_positions else None

    @property
    def heartbeat(self) -> Heartbeat | None:
        return self.heartbeats[-1] if self.heartbeats else None


class OffboardClient:
    """MAVLink offboard endpoint (``udpin`` semantics) for one autopilot."""

    def __init__(
        self,
        listen_port: int = 14540,
        *,
        listen_host: str = "127.0.0.1",
        system_id: int = 1,
        component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int = 1,
        target_component: int = 1,
        thrust_full_scale_n: float = DEFAULT_THRUST_FULL_SCALE_N,
        link_timeout_s: float = 3.0,
        max_command_age_s: float = 0.075,
        heartbeat_rate_hz: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``listen_port=0`` binds an ephemeral port (see :attr:`port`). ``clock`` returns seconds."""
        if not (link_timeout_s > 0 and max_command_age_s > 0 and heartbeat_rate_hz > 0):
            raise ValueError("link_timeout_s, max_command_age_s and heartbeat_rate_hz must be > 0")
        self.target_system = int(target_system)
        self.target_component = int(target_component)
        self.thrust_full_scale_n = float(thrust_full_scale_n)
        self.link_timeout_s = float(link_timeout_s)
        self.max_command_age_s = float(max_command_age_s)
        self.stats = ClientStats()
        self._clock = clock
        self._boot_t = clock()
        self._heartbeat_period = 1.0 / float(heartbeat_rate_hz)
        self._next_heartbeat = self._boot_t
        self._encoder = MavlinkEncoder(system_id, component_id)
        self._decoder = DatagramDecoder(self.stats.decode)
        self._texts = StatusTextAssembler()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((listen_host, int(listen_port)))
            self._sock.setblocking(False)
        except OSError:
            self._sock.close()
            raise
        self._autopilot_addr: Address | None = None
        self._state = LinkState.WAITING
        self._last_hb_t: float | None = None
        self._confirmation: dict[int, int] = {}
        self._acks: dict[int, AckRecord] = {}
        self.statustexts: deque[StatusRecord] = deque(maxlen=64)
        """The most recent whole STATUSTEXTs, with their receive times."""
        self.heartbeat: Heartbeat | None = None
        self.heartbeat_t: float | None = None
        self.attitude: Attitude | None = None
        self.local_position: LocalPosition | None = None
        self._closed = False

    # --- addresses and state -------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The bound listen port."""
        return int(self._sock.getsockname()[1])

    @property
    def socket(self) -> socket.socket:
        """The UDP socket, for ``select()`` in an owner's event loop (do not read from it)."""
        return self._sock

    @property
    def autopilot_address(self) -> Address | None:
        return self._autopilot_addr

    @property
    def mode(self) -> str | None:
        """Autopilot mode from its last heartbeat (``POSCTL`` / ``OFFBOARD`` / ``HOLD`` / None)."""
        return self.heartbeat.mode if self.heartbeat is not None else None

    @property
    def armed(self) -> bool | None:
        return self.heartbeat.armed if self.heartbeat is not None else None

    def link_status(self, now: float | None = None) -> LinkStatus:
        """State as of the last :meth:`poll`, with the heartbeat age at ``now``."""
        if now is None:
            now = self._clock()
        age = None if self._last_hb_t is None else max(0.0, now - self._last_hb_t)
        return LinkStatus(self._state, age, self._autopilot_addr)

    @property
    def link_state(self) -> LinkStatus:
        return self.link_status()

    def last_ack(self, command: int) -> AckRecord | None:
        """The last COMMAND_ACK received for ``command``."""
        return self._acks.get(int(command))

    def time_boot_ms(self, now: float | None = None) -> int:
        """Milliseconds since the client started, rounded (as the SITL server does), mod 2^32."""
        if now is None:
            now = self._clock()
        return round(max(0.0, now - self._boot_t) * 1000.0) & 0xFFFFFFFF

    # --- receiving -----------------------------------------------------------------------------
    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is pending or ``timeout_s`` passes; True if one is pending."""
        if self._closed:
            return False
        readable, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        return bool(readable)

    def poll(self, now: float | None = None) -> ClientUpdate:
        """Read every pending datagram, update the link state, send our heartbeat when due."""
        update = ClientUpdate()
        if self._closed:
            return update
        if now is None:
            now = self._clock()
        got_heartbeat = False
        for _ in range(10000):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self.stats.rx_datagrams += 1
            for msg in self._decoder.decode(data):
                got_heartbeat |= self._handle(msg, (str(addr[0]), int(addr[1])), now, update)
        previous = self._state
        if got_heartbeat:
            if previous is not LinkState.CONNECTED:
                self._state = LinkState.CONNECTED
                update.link_events.append(LinkEvent(now, LinkState.CONNECTED, previous, 0.0))
        elif previous is LinkState.CONNECTED and self._last_hb_t is not None:
            age = now - self._last_hb_t
            if age > self.link_timeout_s:
                self._state = LinkState.LOST
                update.link_events.append(LinkEvent(now, LinkState.LOST, previous, age))
        if self._autopilot_addr is not None and now >= self._next_heartbeat:
            self._next_heartbeat = max(self._next_heartbeat + self._heartbeat_period, now)
            self._send(
                self._encoder.heartbeat(
                    mav_type=MAV_TYPE_ONBOARD_CONTROLLER,
                    autopilot=MAV_AUTOPILOT_INVALID,
                    base_mode=0,
                    custom_mode=0,
                    system_status=MAV_STATE_ACTIVE,
                )
            )
        return update

    def _handle(self, msg: object, addr: Address, now: float, update: ClientUpdate) -> bool:
        """Dispatch one message; True if it was an autopilot heartbeat."""
        self.stats.rx_messages += 1
        try:
            src_system = int(msg.get_srcSystem())  # type: ignore[attr-defined]
        except (AttributeError, TypeError, ValueError):
            src_system = -1
        if src_system != self.target_system:
            self.stats.foreign_messages += 1
            return False
        decoded = decode_message(msg, thrust_full_scale_n=self.thrust_full_scale_n)
        if decoded is None:
            return False
        if isinstance(decoded, DecodeError):
            self.stats.rejected_messages += 1
            update.errors.append(decoded)
            return False
        if isinstance(decoded, Heartbeat):
            if decoded.autopilot == MAV_AUTOPILOT_INVALID or decoded.mav_type in (
                MAV_TYPE_GCS,
                MAV_TYPE_ONBOARD_CONTROLLER,
            ):
                return False
            self._autopilot_addr = addr
            self._last_hb_t = now
            self.heartbeat = decoded
            self.heartbeat_t = now
            update.heartbeats.append(decoded)
            return True
        if isinstance(decoded, Attitude):
            self.attitude = decoded
            update.attitudes.append(decoded)
        elif isinstance(decoded, LocalPosition):
            self.local_position = decoded
            update.local_positions.append(decoded)
        elif isinstance(decoded, StatusText):
            whole = self._texts.push(decoded, src=src_system)
            if whole is not None:
                self.statustexts.append(StatusRecord(now, whole))
                update.statustexts.append(whole)
        elif isinstance(decoded, CommandAck):
            self._acks[decoded.command] = AckRecord(now, decoded)
            update.acks.append(decoded)
        return False

    # --- sending ---------------------------------------------------------------------------------
    def _send(self, data: bytes) -> SendResult:
        if self._autopilot_addr is None or self._closed:
            return SendResult.NO_LINK
        try:
            self._sock.sendto(data, self._autopilot_addr)
        except OSError:
            self.stats.send_errors += 1
            return SendResult.SEND_ERROR
        return SendResult.SENT

    def send_setpoint(
        self, thrust_n: float, yaw_rate_radps: float, stamp_s: float, now: float | None = None
    ) -> SendResult:
        """Send one yaw-rate + thrust setpoint unless it is stale, invalid or there is no link.

        ``stamp_s`` is when the controller computed the command and ``now`` the current time, on the
        same clock (default: the client's clock). The MAVLink ``time_boot_ms`` always comes from the
        client's own clock.
        """
        if now is None:
            now = self._clock()
        if not all(math.isfinite(v) for v in (thrust_n, yaw_rate_radps, stamp_s, now)):
            self.stats.dropped_invalid += 1
            return SendResult.INVALID
        age = now - stamp_s
        if age > self.max_command_age_s:
            self.stats.dropped_stale += 1
            return SendResult.STALE
        if age < -self.max_command_age_s:
            self.stats.dropped_future += 1
            return SendResult.FUTURE
        if self._autopilot_addr is None:
            self.stats.dropped_no_link += 1
            return SendResult.NO_LINK
        result = self._send(
            self._encoder.set_attitude_target(
                thrust_n,
                yaw_rate_radps,
                self.time_boot_ms(),
                self.target_system,
                self.target_component,
                thrust_full_scale_n=self.thrust_full_scale_n,
            )
        )
        if result is SendResult.SENT:
            self.stats.sent += 1
        return result

    def _next_confirmation(self, command: int, retry: bool) -> int:
        confirmation = self._confirmation.get(command, -1) + 1 if retry else 0
        self._confirmation[command] = min(confirmation, 255)
        return self._confirmation[command]

    def request_arm(self, arm: bool = True, *, force: bool = False, retry: bool = False) -> bool:
        """Send MAV_CMD_COMPONENT_ARM_DISARM; the answer arrives as a COMMAND_ACK (:meth:`last_ack`)."""
        data = self._encoder.arm_disarm(
            arm,
            target_system=self.target_system,
            target_component=self.target_component,
            force=force,
            confirmation=self._next_confirmation(MAV_CMD_COMPONENT_ARM_DISARM, retry),
        )
        return self._command(data)

    def request_mode(self, mode: str, *, retry: bool = False) -> bool:
        """Send MAV_CMD_DO_SET_MODE for ``POSCTL`` / ``OFFBOARD`` / ``HOLD``."""
        if mode not in PX4_MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {sorted(PX4_MODES)}")
        data = self._encoder.set_mode_command(
            mode,
            target_system=self.target_system,
            target_component=self.target_component,
            confirmation=self._next_confirmation(MAV_CMD_DO_SET_MODE, retry),
        )
        return self._command(data)

    def request_offboard(self, *, retry: bool = False) -> bool:
        """Request OFFBOARD now. PX4 rejects it unless setpoints already stream: see :class:`OffboardHandshake`."""
        return self.request_mode("OFFBOARD", retry=retry)

    def _command(self, data: bytes) -> bool:
        ok = self._send(data) is SendResult.SENT
        if ok:
            self.stats.commands_sent += 1
        return ok

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._sock.close()

    def __enter__(self) -> OffboardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- the offboard handshake ---------------------------------------------------------------------
class HandshakeState(enum.Enum):
    ARMING = "ARMING"
    STREAMING = "STREAMING"
    REQUESTED = "REQUESTED"
    ACCEPTED = "ACCEPTED"
    REJECTED = "REJECTED"
    TIMEOUT = "TIMEOUT"

    @property
    def done(self) -> bool:
        return self in (HandshakeState.ACCEPTED, HandshakeState.REJECTED, HandshakeState.TIMEOUT)


@dataclass(frozen=True, slots=True)
class HandshakeStatus:
    state: HandshakeState
    result: int | None = None
    """MAV_RESULT of the deciding COMMAND_ACK, if any."""
    reason: str | None = None
    """The autopilot's STATUSTEXT explaining a rejection, if it sent one."""
    attempts: int = 0


class OffboardHandshake:
    """Non-blocking offboard entry: stream, (arm,) request OFFBOARD, wait for the ACK.

    Call :meth:`step` once per control tick with the setpoint to stream; it sends that setpoint
    every call (also after the handshake is over). The owner must keep calling
    :meth:`OffboardClient.poll`, which is where ACKs and heartbeats come in.
    """

    def __init__(
        self,
        client: OffboardClient,
        *,
        arm: bool = False,
        stream_s: float = 1.2,
        ack_timeout_s: float = 1.0,
        max_attempts: int = 3,
    ) -> None:
        self.client = client
        self.arm = arm
        self.stream_s = float(stream_s)
        self.ack_timeout_s = float(ack_timeout_s)
        self.max_attempts = int(max_attempts)
        self._t0: float | None = None
        self._sent_t = 0.0
        self._attempts = 0
        self._status = HandshakeStatus(HandshakeState.ARMING if arm else HandshakeState.STREAMING)

    @property
    def status(self) -> HandshakeStatus:
        return self._status

    def _reason_since(self, t: float) -> str | None:
        texts = [r.status.text for r in self.client.statustexts if r.t >= t]
        return texts[-1] if texts else None

    def _fresh_ack(self, command: int) -> CommandAck | None:
        rec = self.client.last_ack(command)
        return rec.ack if rec is not None and rec.t >= self._sent_t else None

    def _issue(self, now: float, state: HandshakeState) -> None:
        retry = self._attempts > 0
        if state is HandshakeState.ARMING:
            self.client.request_arm(True, retry=retry)
        else:
            self.client.request_offboard(retry=retry)
        self._attempts += 1
        self._sent_t = now
        self._status = HandshakeStatus(state, attempts=self._attempts)

    def _await(self, now: float, command: int, state: HandshakeState, on_accept: HandshakeState) -> None:
        ack = self._fresh_ack(command)
        if ack is not None:
            if ack.result == MAV_RESULT_ACCEPTED:
                self._status = HandshakeStatus(on_accept, ack.result, None, self._attempts)
                self._attempts = 0
            else:
                self._status = HandshakeStatus(
                    HandshakeState.REJECTED, ack.result, self._reason_since(self._sent_t), self._attempts
                )
        elif now - self._sent_t > self.ack_timeout_s:
            if self._attempts >= self.max_attempts:
                self._status = HandshakeStatus(HandshakeState.TIMEOUT, None, None, self._attempts)
            else:
                self._issue(now, state)

    def step(self, now: float, thrust_n: float, yaw_rate_radps: float) -> HandshakeStatus:
        """Send the setpoint (stamped ``now``) and advance the handshake."""
        sent = self.client.send_setpoint(thrust_n, yaw_rate_radps, now, now)
        if self._t0 is None and sent is SendResult.SENT:
            self._t0 = now  # the stream PX4 counts starts with the first setpoint that went out
        state = self._status.state
        if state.done:
            return self._status
        if state is HandshakeState.ARMING:
            if self._attempts == 0:
                if self.client.armed:
                    self._status = HandshakeStatus(HandshakeState.STREAMING)
                else:
                    self._issue(now, HandshakeState.ARMING)
            else:
                self._await(now, MAV_CMD_COMPONENT_ARM_DISARM, HandshakeState.ARMING, HandshakeState.STREAMING)
        elif state is HandshakeState.STREAMING:
            if self._t0 is not None and now - self._t0 >= self.stream_s:
                self._issue(now, HandshakeState.REQUESTED)
        elif state is HandshakeState.REQUESTED:
            self._await(now, MAV_CMD_DO_SET_MODE, HandshakeState.REQUESTED, HandshakeState.ACCEPTED)
        return self._status


def run_offboard_handshake(
    client: OffboardClient,
    thrust_n: float,
    yaw_rate_radps: float = 0.0,
    *,
    arm: bool = False,
    rate_hz: float = 40.0,
    stream_s: float = 1.2,
    timeout_s: float = 6.0,
    clock: Callable[[], float] = time.monotonic,
) -> HandshakeStatus:
    """Blocking :class:`OffboardHandshake` at ``rate_hz`` (polls the client itself). ``clock`` must be the client's."""
    handshake = OffboardHandshake(client, arm=arm, stream_s=stream_s)
    period = 1.0 / rate_hz
    start = clock()
    next_tick = start
    status = handshake.status
    while True:
        now = clock()
        client.poll(now)
        if now >= next_tick:
            status = handshake.step(now, thrust_n, yaw_rate_radps)
            if status.state.done:
                return status
            next_tick = next_tick + period if next_tick + period > now else now + period
        if now - start > timeout_s:
            return HandshakeStatus(HandshakeState.TIMEOUT, None, None, status.attempts)
        client.wait(max(0.0, next_tick - clock()))
