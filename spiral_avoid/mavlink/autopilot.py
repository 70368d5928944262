"""PX4's offboard rules as a pure, time-injected state machine (no sockets, no clock).

Rules modelled (PX4 commander behaviour, reduced to the three modes this project flies):

* Modes: ``POSCTL`` (start-up; the vehicle's own position/hover hold), ``OFFBOARD`` (the external
  attitude + yaw-rate + thrust setpoint flies) and ``HOLD`` (PX4 AUTO_LOITER: hover at the current altitude,
  heading held). ``active_setpoint`` is ``None`` whenever the vehicle's own controller flies.
* Offboard "proof of life": a setpoint stream counts as present only when consecutive setpoints are
  less than ``1 / min_stream_rate_hz`` apart (> 2 Hz) and it has lasted ``min_stream_s`` (1 s).
  Switching to OFFBOARD without it is rejected with ``MAV_RESULT_TEMPORARILY_REJECTED`` (what PX4
  answers for a denied mode transition) and a STATUSTEXT giving the reason. Switching while disarmed
  is allowed (PX4 >= 1.14 lets the mode be selected first and armed later); arming in OFFBOARD
  needs the stream too.
* Offboard loss: in OFFBOARD, no valid setpoint for more than ``com_of_loss_t_s`` (COM_OF_LOSS_T)
  switches to HOLD and emits "Offboard signal lost, failsafe: Hold". Like PX4's failsafe
  (cleared on a mode change), it does not return to OFFBOARD by itself when setpoints resume: the
  client has to request OFFBOARD again.
* Non-finite setpoints (and negative thrust) are ignored: they neither fly nor refresh the stream.
  The yaw rate of a valid setpoint is limited to ``yaw_rate_max_radps`` (default PX4's
  ``MC_YAWRATE_MAX``, 200 deg/s, ``src/modules/mc_att_control/mc_att_control_params.c``), for
  every sender: a 1e6 rad/s command flies as the vehicle's limit, counted as ``yaw_rate_clamped``.
* Commands are acknowledged only when addressed to this system (target 0 = broadcast);
  arming is rejected without a valid state estimate. Disarming in flight needs the force magic
  number 21196 in ``param2``, as in PX4's ``Commander::disarm`` (``src/modules/commander/Commander.cpp``:
  not landed and not forced -> "Disarming denied: not landed", and ``handle_command`` answers a
  denied arming transition with ``MAV_RESULT_TEMPORARILY_REJECTED``). Whether the vehicle is landed
  is the simulator's to say (:meth:`OffboardAutopilot.set_landed`; it boots landed, as PX4's land
  detector does). Arming in the air is allowed: the simulated vehicle spawns airborne.
* Who may send commands and setpoints, and on which link, is the transport's business
  (:class:`~spiral_avoid.mavlink.sitl.SitlMavlinkServer`), not this state machine's.
* Parameters: :func:`autopilot_parameters` exposes the tunables above under their PX4 names
  (``COM_OF_LOSS_T`` [s], ``MC_YAWRATE_MAX`` [deg/s], settable) and the identity (``MAV_SYS_ID``,
  ``MAV_TYPE``, read-only: PX4 applies them only after a reboot) for the MAVLink parameter
  protocol; a :class:`ParameterTable` holds them in a fixed order (the protocol's ``param_index``).
* Refusals are counted in :attr:`OffboardAutopilot.counters` (``disarm_refused``, ``arm_refused``,
  ``mode_refused``, ``command_unsupported``, ``command_invalid``, ``bad_setpoint``, ``yaw_rate_clamped``);
  each event carries a ``key`` so that the transport can rate-limit its STATUSTEXT per reason.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Final, Literal

from spiral_avoid.mavlink.constants import (
    ARM_FORCE_MAGIC,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
    MAV_SEVERITY_WARNING,
    MAV_STATE_ACTIVE,
    MAV_STATE_CRITICAL,
    MAV_STATE_STANDBY,
    MAV_TYPE_QUADROTOR,
    PARAM_ID_LEN,
)
from spiral_avoid.mavlink.px4_modes import PX4_MODES, px4_mode_name, split_px4_custom_mode
from spiral_avoid.mavlink.records import CommandAck, CommandLong

ModeName = Literal["POSCTL", "OFFBOARD", "HOLD"]

OFFBOARD_LOST_TEXT: Final[str] = "Offboard signal lost, failsafe: Hold"
OFFBOARD_REJECTED_TEXT: Final[str] = "Offboard rejected: no setpoint stream >2Hz for 1s"
DISARM_REFUSED_TEXT: Final[str] = "Disarming denied: not landed"
"""PX4's text (``Commander::disarm``) for a disarm in flight without the force magic number."""
MC_YAWRATE_MAX_RADPS: Final[float] = math.radians(200.0)
"""PX4's ``MC_YAWRATE_MAX`` default (200 deg/s): the vehicle's yaw-rate limit, 20x the VPC's 10 deg/s."""


AckFields = CommandAck
"""The COMMAND_ACK to send back: the codec's decoded form, so sent and received acks are one type."""


@dataclass(frozen=True, slots=True)
class AutopilotEvent:
    """A STATUSTEXT to send (MAV_SEVERITY, text); ``key`` names its reason for rate limiting ("" = the text)."""

    severity: int
    text: str
    key: str = ""


class OffboardAutopilot:
    """PX4-like arming / mode / offboard-failsafe logic. All times ``t`` are seconds on one clock."""

    def __init__(
        self,
        com_of_loss_t_s: float = 1.0,
        min_stream_rate_hz: float = 2.0,
        min_stream_s: float = 1.0,
        *,
        system_id: int = 1,
        component_id: int = MAV_COMP_ID_AUTOPILOT1,
        initial_mode: ModeName = "POSCTL",
        armed: bool = False,
        landed: bool = True,
        yaw_rate_max_radps: float = MC_YAWRATE_MAX_RADPS,
    ) -> None:
        if not (com_of_loss_t_s > 0 and min_stream_rate_hz > 0 and min_stream_s >= 0):
            raise ValueError("com_of_loss_t_s and min_stream_rate_hz must be > 0, min_stream_s >= 0")
        if not (math.isfinite(yaw_rate_max_radps) and yaw_rate_max_radps > 0):
            raise ValueError(f"yaw_rate_max_radps must be finite and > 0, got {yaw_rate_max_radps}")
        self.yaw_rate_max_radps = float(yaw_rate_max_radps)
        self._landed = bool(landed)
        self.com_of_loss_t_s = float(com_of_loss_t_s)
        self.min_stream_rate_hz = float(min_stream_rate_hz)
        self.min_stream_s = float(min_stream_s)
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self._mode: ModeName = initial_mode
        self._armed = bool(armed)
        self._failsafe = False
        self._estimate_valid = True
        self._last_sp_t: float | None = None
        self._stream_start_t: float | None = None
        self._setpoint: tuple[float, float] | None = None
        self._attitude: tuple[float, float] | None = None
        self._events: list[AutopilotEvent] = []
        self.failsafe_t: float | None = None
        """Time of the last offboard-loss failsafe."""
        self.setpoints_accepted = 0
        self.setpoints_rejected = 0
        self.counters: dict[str, int] = {}
        """Refusals and limits by reason (see the module docstring)."""

    # --- state -------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> ModeName:
        return self._mode

    @property
    def failsafe(self) -> bool:
        """True while in HOLD because the offboard signal was lost."""
        return self._failsafe

    @property
    def last_setpoint_t(self) -> float | None:
        """Receive time of the last valid setpoint."""
        return self._last_sp_t

    @property
    def last_setpoint(self) -> tuple[float, float] | None:
        """The last valid ``(thrust_n, yaw_rate)`` received, whether or not it is flying."""
        return self._setpoint

    @property
    def last_attitude(self) -> tuple[float, float] | None:
        """``(roll, pitch)`` rad of the last valid setpoint (None: it left them to the vehicle)."""
        return self._attitude

    @property
    def landed(self) -> bool:
        return self._landed

    def set_estimate_valid(self, valid: bool) -> None:
        """The simulator reports whether attitude/position estimates are usable (arming check)."""
        self._estimate_valid = bool(valid)

    def set_landed(self, landed: bool) -> None:
        """The simulator's land detector: a disarm while not landed needs the force magic number."""
        self._landed = bool(landed)

    def stream_ok(self, t: float) -> bool:
        """Offboard proof of life: > ``min_stream_rate_hz`` for at least ``min_stream_s``."""
        if self._last_sp_t is None or self._stream_start_t is None:
            return False
        gap_limit = 1.0 / self.min_stream_rate_hz
        return (t - self._last_sp_t) < gap_limit and (t - self._stream_start_t) >= self.min_stream_s

    def active_setpoint(self, t: float) -> tuple[float, float] | None:
        """``(thrust_n, yaw_rate)`` to fly now, or ``None`` when the vehicle's own controller flies.

        Between the last setpoint and the failsafe the last setpoint keeps flying (as PX4 keeps its
        last offboard setpoint until COM_OF_LOSS_T).
        """
        if self._mode != "OFFBOARD" or not self._armed or self._setpoint is None or self._last_sp_t is None:
            return None
        if t - self._last_sp_t > self.com_of_loss_t_s:
            return None
        return self._setpoint

    def heartbeat_fields(self) -> tuple[int, int, int]:
        """``(base_mode, custom_mode, system_status)`` for this autopilot's HEARTBEAT."""
        px4 = PX4_MODES[self._mode]
        base_mode = px4.base_mode_flags | (MAV_MODE_FLAG_SAFETY_ARMED if self._armed else 0)
        if not self._armed:
            status = MAV_STATE_STANDBY
        elif self._failsafe:
            status = MAV_STATE_CRITICAL
        else:
            status = MAV_STATE_ACTIVE
        return base_mode, px4.custom_mode, status

    # --- inputs ------------------------------------------------------------------------------
    def on_setpoint(
        self, t: float, thrust_n: float, yaw_rate: float, *, attitude: tuple[float, float] | None = None
    ) -> bool:
        """A setpoint arrived at ``t``: thrust N, yaw rate rad/s and ``attitude`` = ``(roll, pitch)`` rad
        (None: the vehicle holds its velocity itself). Non-finite ones are ignored (return False); the
        yaw rate is limited."""
        values = (t, thrust_n, yaw_rate, *(attitude or ()))
        if not all(math.isfinite(v) for v in values) or thrust_n < 0.0:
            self.setpoints_rejected += 1
            self._count("bad_setpoint")
            return False
        limit = self.yaw_rate_max_radps
        if abs(yaw_rate) > limit:
            self._count("yaw_rate_clamped")
            self._emit(
                MAV_SEVERITY_WARNING,
                f"Yaw rate setpoint limited to {math.degrees(limit):.0f} deg/s",
                key="yaw_rate_clamped",
            )
            yaw_rate = math.copysign(limit, yaw_rate)
        gap_limit = 1.0 / self.min_stream_rate_hz
        if self._last_sp_t is None or (t - self._last_sp_t) >= gap_limit or t < self._last_sp_t:
            self._stream_start_t = t
        self._last_sp_t = t
        self._setpoint = (float(thrust_n), float(yaw_rate))
        self._attitude = None if attitude is None else (float(attitude[0]), float(attitude[1]))
        self.setpoints_accepted += 1
        return True

    def _addressed(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)

    def on_command_long(self, t: float, msg: CommandLong) -> AckFields | None:
        """Handle a COMMAND_LONG; ``None`` when it is addressed to another system (no ACK)."""
        if not self._addressed(msg.target_system, msg.target_component):
            return None

        def ack(result: int) -> AckFields:
            return AckFields(msg.command, result, target_system=msg.src_system, target_component=msg.src_component)

        if msg.command == MAV_CMD_COMPONENT_ARM_DISARM:
            return ack(self._arm_disarm(t, msg.params[0], msg.params[1]))
        if msg.command == MAV_CMD_DO_SET_MODE:
            base_mode = _as_int(msg.params[0])
            main_mode, sub_mode = _as_int(msg.params[1]), _as_int(msg.params[2])
            if base_mode is None or main_mode is None or sub_mode is None:
                self._count("command_invalid")
                self._emit(MAV_SEVERITY_WARNING, "DO_SET_MODE: invalid parameters", key="command_invalid")
                return ack(MAV_RESULT_DENIED)
            return ack(self._set_mode(t, base_mode, main_mode, sub_mode))
        self._count("command_unsupported")
        return ack(MAV_RESULT_UNSUPPORTED)

    def on_set_mode(
        self,
        t: float,
        base_mode: int,
        custom_mode: int,
        *,
        target_system: int | None = None,
        source: tuple[int, int] = (0, 0),
    ) -> AckFields | None:
        """Handle a SET_MODE message; PX4 answers it with a COMMAND_ACK for MAV_CMD_DO_SET_MODE."""
        if target_system is not None and target_system not in (0, self.system_id):
            return None
        main_mode, sub_mode = split_px4_custom_mode(custom_mode)
        result = self._set_mode(t, int(base_mode), main_mode, sub_mode)
        return AckFields(MAV_CMD_DO_SET_MODE, result, target_system=source[0], target_component=source[1])

    def tick(self, t: float) -> list[AutopilotEvent]:
        """Advance to ``t`` (failsafe checks); returns the STATUSTEXT events raised since the last tick."""
        if self._mode == "OFFBOARD" and (self._last_sp_t is None or t - self._last_sp_t > self.com_of_loss_t_s):
            self._mode = "HOLD"
            self._failsafe = True
            self.failsafe_t = t
            self._emit(MAV_SEVERITY_CRITICAL, OFFBOARD_LOST_TEXT)
        events, self._events = self._events, []
        return events

    # --- internals ---------------------------------------------------------------------------
    def _emit(self, severity: int, text: str, *, key: str = "") -> None:
        self._events.append(AutopilotEvent(severity, text, key))

    def _count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    def _arm_disarm(self, t: float, param1: float, param2: float) -> int:
        action = _as_int(param1)
        if action not in (0, 1):
            self._count("command_invalid")
            self._emit(MAV_SEVERITY_WARNING, f"Unsupported ARM_DISARM param: {param1:.3f}", key="arm_param")
            return MAV_RESULT_DENIED
        # PX4 Commander: forced = (static_cast<int>(lroundf(cmd.param2)) == 21196)
        force = math.isfinite(param2) and abs(param2) < 2**31 and round(param2) == ARM_FORCE_MAGIC
        if action == 0:
            if not self._armed:
                return MAV_RESULT_ACCEPTED
            if not force and not self._landed:
                self._count("disarm_refused")
                self._emit(MAV_SEVERITY_CRITICAL, DISARM_REFUSED_TEXT, key="disarm_refused")
                return MAV_RESULT_TEMPORARILY_REJECTED
            self._armed = False
            self._emit(MAV_SEVERITY_INFO, "Disarmed by external command" + (" (forced)" if force else ""))
            return MAV_RESULT_ACCEPTED
        if self._armed:
            return MAV_RESULT_ACCEPTED
        if not force:
            if not self._estimate_valid:
                self._count("arm_refused")
                self._emit(MAV_SEVERITY_CRITICAL, "Arming denied: no valid position estimate", key="arm_refused")
                return MAV_RESULT_TEMPORARILY_REJECTED
            if self._mode == "OFFBOARD" and not self.stream_ok(t):
                self._count("arm_refused")
                self._emit(MAV_SEVERITY_CRITICAL, "Arming denied: no offboard signal", key="arm_refused")
                return MAV_RESULT_TEMPORARILY_REJECTED
        self._armed = True
        self._emit(MAV_SEVERITY_INFO, "Armed by external command")
        return MAV_RESULT_ACCEPTED

    def _set_mode(self, t: float, base_mode: int, main_mode: int, sub_mode: int) -> int:
        if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._count("command_unsupported")
            self._emit(MAV_SEVERITY_WARNING, "Set mode: only PX4 custom modes are supported", key="mode_unsupported")
            return MAV_RESULT_UNSUPPORTED
        name = px4_mode_name(main_mode, sub_mode)
        if name is None:
            self._count("command_unsupported")
            self._emit(
                MAV_SEVERITY_WARNING, f"Mode {main_mode}/{sub_mode} not supported by this SITL", key="mode_unsupported"
            )
            return MAV_RESULT_UNSUPPORTED
        if name == "OFFBOARD":
            if self._mode == "OFFBOARD":
                return MAV_RESULT_ACCEPTED
            if not self.stream_ok(t):
                self._count("mode_refused")
                self._emit(MAV_SEVERITY_CRITICAL, OFFBOARD_REJECTED_TEXT, key="mode_refused")
                return MAV_RESULT_TEMPORARILY_REJECTED
            self._mode = "OFFBOARD"
        elif name == "HOLD":
            self._mode = "HOLD"
        else:
            self._mode = "POSCTL"
        self._failsafe = False
        return MAV_RESULT_ACCEPTED


def _as_int(value: float) -> int | None:
    """A float command parameter that encodes an integer, or None (NaN, inf, out of range)."""
    if not math.isfinite(value) or abs(value) > 2**31:
        return None
    return round(value)


# --- parameters (MAVLink parameter protocol) ------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Parameter:
    """One parameter as the MAVLink parameter protocol shows it.

    ``get`` returns the current value (an INT32's as an integral float); ``set`` applies a new one
    already checked against ``[minimum, maximum]`` (``None`` = read-only).
    """

    name: str
    param_type: int
    get: Callable[[], float]
    set: Callable[[float], None] | None = None
    minimum: float = -math.inf
    maximum: float = math.inf
    description: str = ""

    @property
    def settable(self) -> bool:
        return self.set is not None


def constant_parameter(
    name: str, value: float, param_type: int = MAV_PARAM_TYPE_REAL32, description: str = ""
) -> Parameter:
    """A read-only parameter with a fixed value (e.g. a physical constant of the simulation)."""
    fixed = float(value)
    return Parameter(name, param_type, lambda: fixed, None, description=description)


class SetOutcome(enum.StrEnum):
    """What became of a PARAM_SET (the rejection reasons are counter keys, see the server)."""

    SET = "set"
    READ_ONLY = "param_read_only"
    INVALID = "param_invalid"
    """Non-finite, out of range, or not an integer for an INT32."""
    TYPE_MISMATCH = "param_type_mismatch"
    UNKNOWN = "param_unknown"


class ParameterTable:
    """Parameters in a fixed order: ``param_index`` is the position, ``param_count`` the length."""

    def __init__(self, params: Iterable[Parameter]) -> None:
        self._params = list(params)
        self._by_name: dict[str, int] = {}
        for i, p in enumerate(self._params):
            if not 0 < len(p.name) <= PARAM_ID_LEN or not p.name.isascii():
                raise ValueError(f"parameter name {p.name!r}: 1..{PARAM_ID_LEN} ASCII characters")
            if p.param_type not in (MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32):
                raise ValueError(f"parameter {p.name}: only REAL32 and INT32 are supported")
            if p.name in self._by_name:
                raise ValueError(f"parameter {p.name} given twice")
            self._by_name[p.name] = i

    def __len__(self) -> int:
        return len(self._params)

    def __getitem__(self, index: int) -> Parameter:
        return self._params[index]

    @property
    def names(self) -> list[str]:
        return [p.name for p in self._params]

    def index_of(self, name: str) -> int | None:
        return self._by_name.get(name)

    def set(self, name: str, value: float, param_type: int) -> tuple[SetOutcome, int | None]:
        """Set ``name`` to the decoded ``value`` sent as ``param_type``; returns the outcome and the index."""
        index = self._by_name.get(name)
        if index is None:
            return SetOutcome.UNKNOWN, None
        p = self._params[index]
        if param_type != p.param_type:
            return SetOutcome.TYPE_MISMATCH, index
        if p.set is None:
            return SetOutcome.READ_ONLY, index
        ok = math.isfinite(value) and p.minimum <= value <= p.maximum
        if ok and p.param_type == MAV_PARAM_TYPE_INT32:
            ok = value == round(value)
        if not ok:
            return SetOutcome.INVALID, index
        p.set(float(value))
        return SetOutcome.SET, index


COM_OF_LOSS_T_MAX_S: Final[float] = 60.0
"""PX4's range of COM_OF_LOSS_T is 0..60 s (``src/modules/commander/commander_params.c``); 0 is refused here
(the failsafe would fire between two setpoints)."""
MC_YAWRATE_MAX_LIMIT_DEG: Final[float] = 1800.0
"""PX4's upper bound of MC_YAWRATE_MAX (``mc_att_control_params.c``)."""


def autopilot_parameters(ap: OffboardAutopilot) -> list[Parameter]:
    """The autopilot's own parameters, PX4 names and units (see the module docstring)."""

    def set_loss(v: float) -> None:
        ap.com_of_loss_t_s = v

    def set_yawrate(v: float) -> None:
        ap.yaw_rate_max_radps = math.radians(v)

    return [
        Parameter("COM_OF_LOSS_T", MAV_PARAM_TYPE_REAL32, lambda: ap.com_of_loss_t_s, set_loss,
                  1e-3, COM_OF_LOSS_T_MAX_S, "offboard loss timeout [s]"),
        Parameter("MC_YAWRATE_MAX", MAV_PARAM_TYPE_REAL32, lambda: math.degrees(ap.yaw_rate_max_radps), set_yawrate,
                  1e-3, MC_YAWRATE_MAX_LIMIT_DEG, "yaw-rate limit [deg/s]"),
        Parameter("MAV_SYS_ID", MAV_PARAM_TYPE_INT32, lambda: float(ap.system_id), None,
                  description="MAVLink system id (read-only)"),
        Parameter("MAV_TYPE", MAV_PARAM_TYPE_INT32, lambda: float(MAV_TYPE_QUADROTOR), None,
                  description="MAV_TYPE (read-only)"),
    ]
