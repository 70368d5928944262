"""The offboard side of the link, as used by the ROS bridge (no rclpy).

:class:`OffboardClient` behaves like MAVSDK/MAVROS on ``udpin``: it binds ``127.0.0.1:14540`` (PX4
SITL's offboard remote port), waits for the autopilot's HEARTBEAT, learns the autopilot from it and
sends everything there. It sends its own HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) at 1 Hz once the
autopilot is known.

Who is trusted (peer latching)
    The autopilot is learned ONCE: the first valid autopilot HEARTBEAT (not a GCS, not an onboard
    controller, autopilot field not INVALID) whose system id is ``target_system`` (the expected
    sysid: the one the setpoints are addressed to) fixes the peer: its UDP address, its system id
    and its component id (:class:`AutopilotPeer`). From then on only messages from exactly that
    address *and* those ids are used. Everything else is dropped and counted by reason
    (:class:`ClientStats`, :attr:`ClientUpdate.rejections`): another system id
    (``foreign_system``), the peer's system id with another component id (``foreign_component``),
    the peer's ids from another address (``foreign_address``, e.g. a forged HEARTBEAT trying to
    redirect the setpoints), anything but a HEARTBEAT before the peer is known (``before_peer``),
    frames that do not decode (``malformed``), and COMMAND_ACKs the autopilot addressed to someone
    else (``ack_for_other``). Forged telemetry is therefore never surfaced in a
    :class:`ClientUpdate`, and a forged HEARTBEAT never moves the setpoint stream.

Autopilot restart on a new port
    A restarted autopilot (PX4 SITL, a new process) may come back from another UDP port. The client
    re-learns the *address* only while the link is LOST, i.e. after the learned peer has been silent
    (no heartbeat) for ``link_timeout_s`` (3 s), and only from a HEARTBEAT with the same system and
    component id; never from a different sysid or compid. While the learned peer heartbeats, no
    other address is ever taken (counted as ``foreign_address``). Without MAVLink signing, whoever
    heartbeats first (or first during a LOST window) with the right ids is believed: that residual
    risk is what signing closes.

MAVLink 2 signing (``signing``, a :class:`~spiral_avoid.mavlink.signing.SigningConfig`)
    Every frame sent is signed, and only correctly signed frames with a fresh timestamp are decoded
    at all (:class:`~spiral_avoid.mavlink.datagram.DatagramDecoder` verifies each one itself); the rest
    are dropped before any of the rules above sees them and counted by kind in
    ``stats.decode`` (``unsigned_rejected``, ``bad_signature``, ``replayed``, ``too_old``; reason
    ``signature`` in :attr:`ClientUpdate.rejections`). So the peer (and a re-learned address) can
    only come from a frame signed with the shared key, and a signed client never falls back to
    unsigned. The encoder and decoder share one
    :class:`~spiral_avoid.mavlink.signing.SigningState`, whose timestamp file keeps a restarted
    client from accepting frames it accepted before, or signing below what it signed before.

Link supervision: ``WAITING`` until the first autopilot heartbeat, ``CONNECTED`` while heartbeats
arrive, ``LOST`` after ``link_timeout_s`` without one. While LOST it keeps listening and goes back
to CONNECTED on the next heartbeat of the peer (possibly from a new address, see above). Both
transitions are reported by :meth:`OffboardClient.poll`.

Stale-command guard: :meth:`OffboardClient.send_setpoint` takes the command's own timestamp and
refuses (and counts) a command older than ``max_command_age_s`` (3 control periods = 75 ms) or
stamped more than that in the future (a clock mix-up), so a stalled controller can never have an
old command forwarded as if it were current.

PX4 accepts OFFBOARD only after setpoints have streamed for a while, so switching is a handshake:
:class:`OffboardHandshake` (non-blocking, one :meth:`~OffboardHandshake.step` per control tick) or
:func:`run_offboard_handshake` (blocking) stream setpoints, optionally arm, then request OFFBOARD
and wait for the COMMAND_ACK, re-sending the request if no ACK comes. The stream duration is
measured on the client's clock (the autopilot's time base, on which PX4 counts it); the ACK
timeout that triggers a re-send on the monotonic clock, so that a frozen or jumping sim clock can
neither stall nor hasten a retry.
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
from typing import Final

from spiral_avoid.mavlink.constants import (
    DEFAULT_THRUST_FULL_SCALE_N,
    MAV_AUTOPILOT_INVALID,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_RESULT_ACCEPTED,
    MAV_STATE_ACTIVE,
    MAV_TYPE_GCS,
    MAV_TYPE_ONBOARD_CONTROLLER,
)
from spiral_avoid.mavlink.datagram import DatagramDecoder, DecodeStats
from spiral_avoid.mavlink.decoders import decode_heartbeat, decode_message
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.px4_modes import PX4_MODES
from spiral_avoid.mavlink.records import Attitude, CommandAck, DecodeError, Heartbeat, LocalPosition, StatusText
from spiral_avoid.mavlink.signing import SigningConfig, SigningState
from spiral_avoid.mavlink.statustext import StatusTextAssembler

Address = tuple[str, int]


class LinkState(enum.Enum):
    WAITING = "WAITING"
    """No autopilot heartbeat seen yet."""
    CONNECTED = "CONNECTED"
    LOST = "LOST"


@dataclass(frozen=True, slots=True)
class AutopilotPeer:
    """The one autopilot the client trusts: where it sends from and who it says it is."""

    address: Address
    system_id: int
    component_id: int

    def __str__(self) -> str:
        return f"{self.address[0]}:{self.address[1]} (sysid {self.system_id}, compid {self.component_id})"


@dataclass(frozen=True, slots=True)
class LinkStatus:
    state: LinkState
    seconds_since_heartbeat: float | None
    autopilot_address: Address | None
    peer: AutopilotPeer | None = None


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


class Reject:
    """Why received traffic was not used (keys of :attr:`ClientUpdate.rejections`)."""

    FOREIGN_SYSTEM: Final[str] = "foreign_system"
    """Another system id than ``target_system``."""
    FOREIGN_COMPONENT: Final[str] = "foreign_component"
    """The peer's system id, another component id."""
    FOREIGN_ADDRESS: Final[str] = "foreign_address"
    """The peer's ids from another UDP address (while the peer is alive)."""
    BEFORE_PEER: Final[str] = "before_peer"
    """Anything but an autopilot HEARTBEAT before the autopilot is known."""
    MALFORMED: Final[str] = "malformed"
    """Datagrams' bytes that did not decode (garbage, truncated, bad CRC, bad length or payload)."""
    SIGNATURE: Final[str] = "signature"
    """Signed link only: frames without a valid, fresh MAVLink 2 signature (unsigned, badly signed, replayed,
    too old; by kind in :attr:`DecodeStats.unsigned_rejected` ... ``too_old``)."""
    INVALID: Final[str] = "invalid"
    """A message of the peer that decoded to a :class:`~spiral_avoid.mavlink.records.DecodeError` (e.g. NaN)."""
    ACK_FOR_OTHER: Final[str] = "ack_for_other"
    """A COMMAND_ACK of the peer addressed to another system/component (a GCS's command)."""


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
    """Messages of the peer that decoded to a :class:`~spiral_avoid.mavlink.records.DecodeError`."""
    foreign_messages: int = 0
    """Messages from another system id."""
    foreign_component: int = 0
    foreign_address: int = 0
    before_peer: int = 0
    acks_for_others: int = 0
    peer_relearned: int = 0
    """Times the peer's address was re-learned after the link was LOST (autopilot restart)."""
    decode: DecodeStats = field(default_factory=DecodeStats)


@dataclass
class ClientUpdate:
    """What one :meth:`OffboardClient.poll` received, in arrival order (from the peer only)."""

    attitudes: list[Attitude] = field(default_factory=list)
    local_positions: list[LocalPosition] = field(default_factory=list)
    heartbeats: list[Heartbeat] = field(default_factory=list)
    statustexts: list[StatusText] = field(default_factory=list)
    acks: list[CommandAck] = field(default_factory=list)
    link_events: list[LinkEvent] = field(default_factory=list)
    errors: list[DecodeError] = field(default_factory=list)
    rejections: dict[str, int] = field(default_factory=dict)
    """How many received messages (datagrams for ``malformed``) were dropped, per :class:`Reject` reason."""
    rejection_samples: dict[str, str] = field(default_factory=dict)
    """One example per reason (the first of this poll), e.g. ``"HEARTBEAT from 127.0.0.1:5000 sysid 1 compid 1"``."""
    learned: AutopilotPeer | None = None
    """Set when this poll learned (or, after LOST, re-learned) the peer."""

    @property
    def attitude(self) -> Attitude | None:
        return self.attitudes[-1] if self.attitudes else None

    @property
    def local_position(self) -> LocalPosition | None:
        return self.local_positions[-1] if self.local_positions else None

    @property
    def heartbeat(self) -> Heartbeat | None:
        return self.heartbeats[-1] if self.heartbeats else None

    def reject(self, reason: str, sample: Callable[[], str], n: int = 1) -> None:
        """Count ``n`` rejections for ``reason``; ``sample`` (built lazily, once per reason) describes one."""
        self.rejections[reason] = self.rejections.get(reason, 0) + n
        if reason not in self.rejection_samples:
            self.rejection_samples[reason] = sample()


class RateLimitedLog:
    """At most one line per key every ``period_s`` (monotonic clock), saying how many were not logged.

    ``emit`` gets the text; the line ends with the key's running total and the number of events
    suppressed since the previous line of that key, so a flood costs one line a second per reason.
    """

    def __init__(
        self, emit: Callable[[str], None], period_s: float = 1.0, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self._emit = emit
        self.period_s = float(period_s)
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self.totals: dict[str, int] = {}

    def __call__(self, key: str, text: str, n: int = 1) -> bool:
        """Record ``n`` events of ``key``; log ``text`` unless a line of ``key`` went out within ``period_s``."""
        total = self.totals[key] = self.totals.get(key, 0) + n
        now = self._clock()
        if now - self._last.get(key, -math.inf) < self.period_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + n
            return False
        suppressed = self._suppressed.pop(key, 0)
        self._last[key] = now
        tail = f"; {suppressed} more not logged since the last line" if suppressed else ""
        self._emit(f"{text} ({key}: {total} so far{tail})")
        return True


def _msg_source(msg: object) -> tuple[int, int]:
    """``(system id, component id)`` of a pymavlink message, ``(-1, -1)`` if it has none."""
    try:
        return int(msg.get_srcSystem()), int(msg.get_srcComponent())  # type: ignore[attr-defined]
    except (AttributeError, TypeError, ValueError):
        return -1, -1


def _msg_type(msg: object) -> str:
    try:
        return str(msg.get_type())  # type: ignore[attr-defined]
    except AttributeError:
        return "?"


def _is_autopilot(hb: Heartbeat) -> bool:
    return hb.autopilot != MAV_AUTOPILOT_INVALID and hb.mav_type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER)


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
        signing: SigningConfig | None = None,
    ) -> None:
        """``listen_port=0`` binds an ephemeral port (see :attr:`port`). ``clock`` returns seconds.

        ``target_system`` is also the expected autopilot system id: the peer is learned only from a
        heartbeat of that system (see the module docstring). ``signing`` makes the link a signed one
        (see the module docstring); opening its timestamp file may raise
        :class:`~spiral_avoid.core.errors.ParameterError` (unwritable, in use by another process).
        """
        if not (link_timeout_s > 0 and max_command_age_s > 0 and heartbeat_rate_hz > 0):
            raise ValueError("link_timeout_s, max_command_age_s and heartbeat_rate_hz must be > 0")
        self.system_id = int(system_id)
        self.component_id = int(component_id)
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
        # One state for the encoder and the decoder (also without a timestamp file): the local
        # timestamp follows the newest accepted frame, as the signing spec asks.
        state = SigningState.acquire(signing) if signing is not None else None
        try:
            self._encoder = MavlinkEncoder(system_id, component_id, signing=state)
            self._decoder = DatagramDecoder(self.stats.decode, signing=state)
        finally:
            if state is not None:
                state.release()  # the encoder and decoder hold their own references
        self.signed = state is not None
        """True for a signed link (every frame sent is signed; only verified frames are received)."""
        self._texts = StatusTextAssembler()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((listen_host, int(listen_port)))
            self._sock.setblocking(False)
        except OSError:
            self._sock.close()
            self._encoder.close()
            self._decoder.close()
            raise
        self._peer: AutopilotPeer | None = None
        self._state = LinkState.WAITING
        self._last_hb_t: float | None = None
        self._confirmation: dict[int, int] = {}
        self._text_id = 0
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
    def peer(self) -> AutopilotPeer | None:
        """The learned autopilot (address and ids), or None before its first heartbeat."""
        return self._peer

    @property
    def autopilot_address(self) -> Address | None:
        return self._peer.address if self._peer is not None else None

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
        return LinkStatus(self._state, age, self.autopilot_address, self._peer)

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

    def poll(self, now: float | None = None, *, max_datagrams: int = 10000) -> ClientUpdate:
        """Read up to ``max_datagrams`` pending datagrams, update the link state, send our heartbeat when due.

        An owner that shares a lock with other work (the bridge) passes a small ``max_datagrams`` so
        a flood cannot hold the lock for long; the rest stays queued for the next call.
        """
        update = ClientUpdate()
        if self._closed:
            return update
        if now is None:
            now = self._clock()
        got_heartbeat = False
        decode_errors = self.stats.decode.errors
        signing_rejected = self.stats.decode.signing_rejected
        for _ in range(max(1, int(max_datagrams))):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self.stats.rx_datagrams += 1
            src = (str(addr[0]), int(addr[1]))
            for msg in self._decoder.decode(data):
                got_heartbeat |= self._handle(msg, src, now, update)
        d = self.stats.decode
        unverified = d.signing_rejected - signing_rejected
        bad = d.errors - decode_errors - unverified
        if bad > 0:
            update.reject(
                Reject.MALFORMED,
                lambda: f"undecodable bytes (so far: {d.bad_crc} bad CRC, {d.truncated} truncated, "
                f"{d.garbage_runs} garbage runs, {d.malformed} malformed)",
                bad,
            )
        if unverified > 0:
            update.reject(
                Reject.SIGNATURE,
                lambda: f"frames without a valid signature (so far: {d.unsigned_rejected} unsigned, "
                f"{d.bad_signature} bad signature, {d.replayed} replayed, {d.too_old} too old)",
                unverified,
            )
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
        if self._peer is not None and now >= self._next_heartbeat:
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
        """Check who sent one message and use it only if it is the peer; True if it was its heartbeat."""
        self.stats.rx_messages += 1
        src = _msg_source(msg)

        def sample() -> str:
            return f"{_msg_type(msg)} from {addr[0]}:{addr[1]} sysid {src[0]} compid {src[1]}"

        if src[0] != self.target_system:
            self.stats.foreign_messages += 1
            update.reject(Reject.FOREIGN_SYSTEM, sample)
            return False
        peer = self._peer
        if peer is not None and src[1] == peer.component_id and addr == peer.address:
            return self._from_peer(msg, src[0], now, update)
        hb = self._autopilot_heartbeat(msg)
        if peer is None:
            if hb is None:
                self.stats.before_peer += 1
                update.reject(Reject.BEFORE_PEER, sample)
                return False
            return self._learn(AutopilotPeer(addr, src[0], src[1]), hb, now, update)
        if src[1] != peer.component_id:
            self.stats.foreign_component += 1
            update.reject(Reject.FOREIGN_COMPONENT, sample)
            return False
        if hb is not None and self._state is LinkState.LOST:
            # The learned autopilot has been silent for link_timeout_s: a restart on a new port.
            self.stats.peer_relearned += 1
            return self._learn(AutopilotPeer(addr, src[0], src[1]), hb, now, update)
        self.stats.foreign_address += 1
        update.reject(Reject.FOREIGN_ADDRESS, sample)
        return False

    @staticmethod
    def _autopilot_heartbeat(msg: object) -> Heartbeat | None:
        """The message as an autopilot's HEARTBEAT, or None (another type, a GCS, a companion, malformed)."""
        if _msg_type(msg) != "HEARTBEAT":
            return None
        hb = decode_heartbeat(msg)
        return hb if isinstance(hb, Heartbeat) and _is_autopilot(hb) else None

    def _learn(self, peer: AutopilotPeer, hb: Heartbeat, now: float, update: ClientUpdate) -> bool:
        self._peer = peer
        update.learned = peer
        self._accept_heartbeat(hb, now, update)
        return True

    def _accept_heartbeat(self, hb: Heartbeat, now: float, update: ClientUpdate) -> None:
        self._last_hb_t = now
        self.heartbeat = hb
        self.heartbeat_t = now
        update.heartbeats.append(hb)

    def _from_peer(self, msg: object, src_system: int, now: float, update: ClientUpdate) -> bool:
        """Dispatch one message of the learned peer; True if it was an autopilot heartbeat."""
        decoded = decode_message(msg, thrust_full_scale_n=self.thrust_full_scale_n)
        if decoded is None:
            return False
        if isinstance(decoded, DecodeError):
            self.stats.rejected_messages += 1
            update.errors.append(decoded)
            update.reject(Reject.INVALID, lambda: f"{decoded.msg_type}: {decoded.reason}")
            return False
        if isinstance(decoded, Heartbeat):
            if not _is_autopilot(decoded):
                return False
            self._accept_heartbeat(decoded, now, update)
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
            # PX4 addresses a COMMAND_ACK to the requester and may send it on every link: a ground
            # station's ACK for its own mode change must not answer our request.
            if decoded.target_system not in (0, self.system_id) or decoded.target_component not in (
                0,
                self.component_id,
            ):
                self.stats.acks_for_others += 1
                ack = decoded
                update.reject(
                    Reject.ACK_FOR_OTHER,
                    lambda: f"COMMAND_ACK {ack.command} for {ack.target_system}/{ack.target_component}",
                )
                return False
            self._acks[decoded.command] = AckRecord(now, decoded)
            update.acks.append(decoded)
        return False

    # --- sending ---------------------------------------------------------------------------------
    def _send(self, data: bytes) -> SendResult:
        if self._peer is None or self._closed:
            return SendResult.NO_LINK
        try:
            self._sock.sendto(data, self._peer.address)
        except OSError:
            self.stats.send_errors += 1
            return SendResult.SEND_ERROR
        return SendResult.SENT

    def send_setpoint(
        self,
        thrust_n: float,
        yaw_rate_radps: float,
        stamp_s: float,
        now: float | None = None,
        *,
        attitude: tuple[float, float, float] | None = None,
    ) -> SendResult:
        """Send one attitude + yaw-rate + thrust setpoint unless it is stale, invalid or there is no link.

        ``stamp_s`` is when the controller computed the command and ``now`` the current time, on the
        same clock (default: the client's clock). The MAVLink ``time_boot_ms`` always comes from the
        client's own clock. ``attitude`` = ``(roll, pitch, yaw)`` rad (FRD w.r.t. NED, see
        :mod:`spiral_avoid.mavlink.encoder`); None: level at the heading of the latest ATTITUDE (0 without one).
        """
        if now is None:
            now = self._clock()
        if attitude is None:
            attitude = (0.0, 0.0, 0.0 if self.attitude is None else float(self.attitude.yaw))
        if not all(math.isfinite(v) for v in (thrust_n, yaw_rate_radps, stamp_s, now, *attitude)):
            self.stats.dropped_invalid += 1
            return SendResult.INVALID
        age = now - stamp_s
        if age > self.max_command_age_s:
            self.stats.dropped_stale += 1
            return SendResult.STALE
        if age < -self.max_command_age_s:
            self.stats.dropped_future += 1
            return SendResult.FUTURE
        if self._peer is None or self._closed:  # closed: a signed encoder must not be asked for a frame
            self.stats.dropped_no_link += 1
            return SendResult.NO_LINK
        result = self._send(
            self._encoder.set_attitude_target(
                thrust_n,
                yaw_rate_radps,
                self.time_boot_ms(),
                self.target_system,
                self.target_component,
                roll_rad=attitude[0],
                pitch_rad=attitude[1],
                yaw_rad=attitude[2],
                thrust_full_scale_n=self.thrust_full_scale_n,
            )
        )
        if result is SendResult.SENT:
            self.stats.sent += 1
        return result

    def send_collision(self, *, threat_id: int, action: int, threat_level: int) -> SendResult:
        """COLLISION (247) to the autopilot (which routes it to the ground station); distances and
        times unknown (NaN): the camera gives a bearing only."""
        if self._peer is None or self._closed:
            return SendResult.NO_LINK
        return self._send(self._encoder.collision(threat_id=threat_id, action=action, threat_level=threat_level))

    def send_statustext(self, severity: int, text: str) -> SendResult:
        """STATUSTEXT (MAV_SEVERITY_*, chunked past 50 characters) to the autopilot and, routed, the GCS."""
        if self._peer is None or self._closed:
            return SendResult.NO_LINK
        self._text_id = self._text_id % 0xFFFF + 1
        result = SendResult.SENT
        for frame in self._encoder.statustext(severity, text, chunk_id=self._text_id):
            sent = self._send(frame)
            result = sent if sent is not SendResult.SENT else result
        return result

    def _next_confirmation(self, command: int, retry: bool) -> int:
        confirmation = self._confirmation.get(command, -1) + 1 if retry else 0
        self._confirmation[command] = min(confirmation, 255)
        return self._confirmation[command]

    def request_arm(self, arm: bool = True, *, force: bool = False, retry: bool = False) -> bool:
        """Send MAV_CMD_COMPONENT_ARM_DISARM; the answer arrives as a COMMAND_ACK (:meth:`last_ack`)."""
        if self._closed:
            return False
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
        if self._closed:
            return False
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
        """Close the socket and release the signing state (its timestamp file is written). Idempotent."""
        if not self._closed:
            self._closed = True
            self._sock.close()
            self._encoder.close()
            self._decoder.close()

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
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        """``stream_s`` counts on the ``now`` given to :meth:`step` (the autopilot's time base, where PX4
        counts it); ``ack_timeout_s``, after which a request is re-sent, on ``monotonic``."""
        self.client = client
        self.arm = arm
        self.stream_s = float(stream_s)
        self.ack_timeout_s = float(ack_timeout_s)
        self.max_attempts = int(max_attempts)
        self._monotonic = monotonic
        self._t0: float | None = None
        self._sent_t = 0.0
        self._sent_mono = 0.0
        self._ack_before: AckRecord | None = None
        self._attempts = 0
        self._status = HandshakeStatus(HandshakeState.ARMING if arm else HandshakeState.STREAMING)

    @property
    def status(self) -> HandshakeStatus:
        return self._status

    def _reason_since(self, t: float) -> str | None:
        texts = [r.status.text for r in self.client.statustexts if r.t >= t]
        return texts[-1] if texts else None

    def _fresh_ack(self, command: int) -> CommandAck | None:
        """An ACK for ``command`` received after the request went out (by identity: clock-independent)."""
        rec = self.client.last_ack(command)
        return rec.ack if rec is not None and rec is not self._ack_before else None

    def _issue(self, now: float, state: HandshakeState) -> None:
        retry = self._attempts > 0
        command = MAV_CMD_COMPONENT_ARM_DISARM if state is HandshakeState.ARMING else MAV_CMD_DO_SET_MODE
        self._ack_before = self.client.last_ack(command)
        if state is HandshakeState.ARMING:
            self.client.request_arm(True, retry=retry)
        else:
            self.client.request_offboard(retry=retry)
        self._attempts += 1
        self._sent_t = now
        self._sent_mono = self._monotonic()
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
        elif self._monotonic() - self._sent_mono > self.ack_timeout_s:
            if self._attempts >= self.max_attempts:
                self._status = HandshakeStatus(HandshakeState.TIMEOUT, None, None, self._attempts)
            else:
                self._issue(now, state)

    def step(
        self, now: float, thrust_n: float, yaw_rate_radps: float, attitude: tuple[float, float, float] | None = None
    ) -> HandshakeStatus:
        """Send the setpoint (stamped ``now``; ``attitude`` as :meth:`OffboardClient.send_setpoint`) and
        advance the handshake."""
        sent = self.client.send_setpoint(thrust_n, yaw_rate_radps, now, now, attitude=attitude)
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
