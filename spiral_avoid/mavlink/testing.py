"""Test support for the MAVLink link: a trivial vehicle, a deadline-bounded polling loop and a frame fuzzer."""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.constants import (
    ARM_FORCE_MAGIC,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    SETPOINT_TYPE_MASK,
)
from spiral_avoid.mavlink.px4_modes import PX4_MODES


class StubVehicle:
    """A vehicle hovering in place whose heading turns slowly, recording the setpoints it is given.

    Implements :class:`spiral_avoid.mavlink.sitl.VehicleLike`; safe to drive from a server thread.
    """

    def __init__(self, *, z: float = -10.0, yaw_rate: float = 0.2, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._t0 = clock()
        self.z = z
        self.yaw_rate = yaw_rate
        self.valid = True
        self.landed = False
        """The server's land detector input: hovering, so a disarm needs the force magic number."""
        self.last: tuple[float | None, float | None] = (None, None)
        self.last_attitude: tuple[float, float] | None = None
        """``(roll, pitch)`` rad of the last setpoint applied (None: the vehicle's own velocity hold)."""
        self.applied = 0
        self.flown = 0
        """How many times an offboard (non-None) setpoint was applied."""
        self.flown_values: set[tuple[float, float]] = set()
        """Every distinct offboard ``(thrust N, yaw rate rad/s)`` applied."""

    def telemetry(self) -> tuple[float, ...]:
        t = self._clock() - self._t0
        yaw = math.remainder(self.yaw_rate * t, 2.0 * math.pi)
        values = (0.01, -0.02, yaw, 0.001, -0.002, self.yaw_rate, 1.0, 2.0, self.z, 0.1, 0.0, 0.0)
        return values if self.valid else (math.nan,) * 12

    def apply_setpoint(
        self, thrust_n: float | None, yaw_rate: float | None, attitude: tuple[float, float] | None = None
    ) -> None:
        with self._lock:
            self.last = (thrust_n, yaw_rate)
            self.last_attitude = attitude
            self.applied += 1
            if thrust_n is not None and yaw_rate is not None:
                self.flown += 1
                self.flown_values.add((thrust_n, yaw_rate))


def wait_readable(socks: Iterable[socket.socket], timeout_s: float) -> None:
    """Sleep until one of ``socks`` is readable or ``timeout_s`` passes."""
    live = [s for s in socks if s.fileno() >= 0]
    if live:
        select.select(live, [], [], max(0.0, timeout_s))
    else:
        time.sleep(max(0.0, timeout_s))


def run_until(
    predicate: Callable[[], bool],
    timeout_s: float,
    *,
    tick: Callable[[float], object] | None = None,
    socks: Iterable[socket.socket] = (),
    period_s: float = 0.002,
    clock: Callable[[], float] = time.monotonic,
) -> bool:
    """Call ``tick(now)`` and test ``predicate`` until it holds or ``timeout_s`` passes (no blind sleeps)."""
    sock_list = list(socks)
    deadline = clock() + timeout_s
    while True:
        now = clock()
        if tick is not None:
            tick(now)
        if predicate():
            return True
        if now >= deadline:
            return False
        wait_readable(sock_list, min(period_s, deadline - now))


# --- fuzzing --------------------------------------------------------------------------------------

FUZZ_KINDS: Final[tuple[str, ...]] = (
    "garbage",
    "oversize",
    "empty",
    "truncated",
    "bad_crc",
    "bad_header",
    "mavlink1",
    "foreign_command",
    "foreign_setpoint",
    "extreme",
    "multi",
    "spoofed_allowed",
)
"""What :class:`MavlinkFuzzer` makes."""

_EXTREMES: Final[tuple[float, ...]] = (
    math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e6, -1e6, 1e-45, -0.0, 2.0, -1.0, 1e9,
)
"""float32-representable values that no valid setpoint or command parameter has."""


@dataclass(frozen=True, slots=True)
class FuzzDatagram:
    """One fuzz datagram: its bytes, what it is, how many (whole or broken) frames it holds."""

    data: bytes
    kind: str
    frames: int


class MavlinkFuzzer:
    """Seeded generator of malformed, truncated, wrong-CRC, foreign-id and extreme-value MAVLink datagrams.

    ``allowed`` are the sender ids the autopilot accepts (``(sysid, compid)``, compid ``None`` =
    any). Every valid frame comes from an id outside them, so an autopilot that acts on one obeys a
    foreign sender, unless ``spoof_allowed``: then the ``spoofed_allowed`` kind (valid frames with an
    allowed id) and corrupted or truncated frames with allowed ids are made too. Send those only from
    an address that is not a latched peer: they must be dropped for their address. The frames target
    the autopilot ``target`` (or broadcast 0/0) and carry what a foreign sender must not get obeyed:
    disarm (also forced), arm, mode changes (COMMAND_LONG and SET_MODE) and setpoints with thrust
    0 or 1 and yaw rates up to 3.4e38.
    """

    def __init__(
        self,
        seed: int | np.random.Generator,
        *,
        allowed: Iterable[tuple[int, int | None]] = ((1, 191), (255, None)),
        target: tuple[int, int] = (1, 1),
        kinds: Iterable[str] = FUZZ_KINDS,
        spoof_allowed: bool = False,
    ) -> None:
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.allowed = tuple(allowed)
        self.target = target
        self.spoof_allowed = bool(spoof_allowed)
        self.kinds = tuple(k for k in kinds if spoof_allowed or k != "spoofed_allowed")
        unknown = set(self.kinds) - set(FUZZ_KINDS)
        if unknown or not self.kinds:
            raise ValueError(f"unknown fuzz kinds {sorted(unknown)}" if unknown else "no fuzz kind left")
        self._mavs: dict[tuple[int, int], Any] = {}

    # --- ids ---------------------------------------------------------------------------------
    def _is_allowed(self, sysid: int, compid: int) -> bool:
        return any(sysid == s and (c is None or compid == c) for s, c in self.allowed)

    def foreign_id(self) -> tuple[int, int]:
        """A random ``(sysid, compid)`` the autopilot must not obey (biased to near-misses of the allowed ones)."""
        while True:
            if self.rng.random() < 0.5 and self.allowed:
                sysid, compid = self.allowed[int(self.rng.integers(len(self.allowed)))]
                # the right system with another component, or the right component of another system
                if compid is None or self.rng.random() < 0.5:
                    sysid = int(self.rng.integers(0, 256))
                    compid = compid if compid is not None else int(self.rng.integers(0, 256))
                else:
                    compid = int(self.rng.integers(0, 256))
            else:
                sysid, compid = int(self.rng.integers(0, 256)), int(self.rng.integers(0, 256))
            if not self._is_allowed(sysid, compid):
                return sysid, compid

    def allowed_id(self) -> tuple[int, int]:
        sysid, compid = self.allowed[int(self.rng.integers(len(self.allowed)))]
        return sysid, compid if compid is not None else int(self.rng.integers(0, 256))

    def _any_id(self) -> tuple[int, int]:
        """A foreign id, or (when spoofing) an allowed one half of the time."""
        return self.allowed_id() if self.spoof_allowed and self.rng.random() < 0.5 else self.foreign_id()

    def _mav(self, src: tuple[int, int]) -> Any:
        mav = self._mavs.get(src)
        if mav is None:
            mav = self._mavs[src] = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
        return mav

    # --- frames ------------------------------------------------------------------------------
    def _target(self) -> tuple[int, int]:
        return self.target if self.rng.random() < 0.8 else (0, 0)

    def _pick(self, values: tuple[float, ...]) -> float:
        return float(values[int(self.rng.integers(len(values)))])

    def control_message(self, *, extreme: bool = False) -> Any:
        """A pymavlink message an attacker would send: a command or a setpoint (extreme values if asked)."""
        ts, tc = self._target()
        choice = int(self.rng.integers(6))
        if choice == 0:  # disarm, forced half of the time
            p2 = ARM_FORCE_MAGIC if self.rng.random() < 0.5 else 0.0
            params = [0.0, p2, 0.0, 0.0, 0.0, 0.0, 0.0]
            cmd = MAV_CMD_COMPONENT_ARM_DISARM
        elif choice == 1:  # arm
            params = [1.0, ARM_FORCE_MAGIC if self.rng.random() < 0.5 else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            cmd = MAV_CMD_COMPONENT_ARM_DISARM
        elif choice == 2:  # mode change
            mode = PX4_MODES[("HOLD", "POSCTL", "OFFBOARD")[int(self.rng.integers(3))]]
            params = [float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(mode.main_mode), float(mode.sub_mode), 0, 0, 0, 0]
            cmd = MAV_CMD_DO_SET_MODE
        elif choice == 3:
            mode = PX4_MODES[("HOLD", "POSCTL")[int(self.rng.integers(2))]]
            return mavlink2.MAVLink_set_mode_message(ts, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode.custom_mode)
        else:  # a setpoint: fall out of the sky, or spin
            thrust = self._pick((0.0, 1.0, 0.0, 0.25)) if not extreme else self._pick(_EXTREMES)
            yaw = self._pick((0.0, 3.0, -3.0, 1e6, 3.4e38)) if not extreme else self._pick(_EXTREMES)
            mask = SETPOINT_TYPE_MASK if self.rng.random() < 0.8 else int(self.rng.integers(0, 256))
            return mavlink2.MAVLink_set_attitude_target_message(
                int(self.rng.integers(0, 2**32)), ts, tc, mask, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, yaw, thrust
            )
        if extreme:
            params = [self._pick(_EXTREMES) if self.rng.random() < 0.5 else v for v in params]
        confirmation = int(self.rng.integers(0, 256))
        return mavlink2.MAVLink_command_long_message(ts, tc, cmd, confirmation, *params)

    def frame(self, src: tuple[int, int], *, extreme: bool = False, mavlink1: bool = False) -> bytes:
        """A valid (right CRC) frame of :meth:`control_message` from ``src``."""
        mav = self._mav(src)
        msg = self.control_message(extreme=extreme)
        data = bytes(msg.pack(mav, force_mavlink1=mavlink1))
        mav.seq = (mav.seq + 1) % 256
        return data

    def datagram(self, kind: str | None = None) -> FuzzDatagram:  # noqa: C901 (over the size limits: to be split)
        """One datagram of ``kind`` (a random one of :attr:`kinds` if None)."""
        if kind is None:
            kind = self.kinds[int(self.rng.integers(len(self.kinds)))]
        rng = self.rng
        if kind == "garbage":
            n = int(rng.integers(1, 300))
            data = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
            if rng.random() < 0.5:
                data[0] = 0xFD  # a MAVLink 2 start byte followed by nonsense
            return FuzzDatagram(bytes(data), kind, 0)
        if kind == "oversize":
            return FuzzDatagram(rng.integers(0, 256, int(rng.integers(2000, 9000)), dtype=np.uint8).tobytes(), kind, 0)
        if kind == "empty":
            return FuzzDatagram(b"", kind, 0)
        if kind == "truncated":
            good = self.frame(self._any_id())
            return FuzzDatagram(good[: int(rng.integers(1, len(good)))], kind, 1)
        if kind == "bad_crc":
            # with spoofing, allowed ids too: a frame that fails its CRC must never count, whoever it claims to be
            bad = bytearray(self.frame(self._any_id()))
            i = int(rng.integers(1, len(bad)))
            bad[i] ^= int(rng.integers(1, 256))
            return FuzzDatagram(bytes(bad), kind, 1)
        if kind == "bad_header":
            frame = bytearray(self.frame(self.foreign_id()))
            field_ = int(rng.integers(4))
            if field_ == 0:
                frame[1] = int(rng.integers(0, 256))  # payload length
            elif field_ == 1:
                frame[2] |= 0x01 | int(rng.integers(0, 256))  # incompat flags: "signed" without a signature
            elif field_ == 2:
                frame[7:10] = rng.integers(0, 256, 3, dtype=np.uint8).tobytes()  # msgid
            else:
                frame = frame[:10]  # a header alone
            return FuzzDatagram(bytes(frame), kind, 1)
        if kind == "mavlink1":
            return FuzzDatagram(self.frame(self.foreign_id(), mavlink1=True), kind, 1)
        if kind == "foreign_command" or kind == "foreign_setpoint":
            while True:  # keep drawing until the message type fits the kind
                mav = self._mav(self.foreign_id())
                msg = self.control_message()
                if (msg.get_type() == "SET_ATTITUDE_TARGET") == (kind == "foreign_setpoint"):
                    raw = bytes(msg.pack(mav))
                    mav.seq = (mav.seq + 1) % 256
                    return FuzzDatagram(raw, kind, 1)
        if kind == "extreme":
            return FuzzDatagram(self.frame(self.foreign_id(), extreme=True), kind, 1)
        if kind == "multi":
            parts = [self.datagram(k) for k in rng.choice(
                ["garbage", "truncated", "bad_crc", "foreign_command", "foreign_setpoint", "extreme"],
                int(rng.integers(2, 6)),
            )]
            return FuzzDatagram(b"".join(p.data for p in parts), kind, sum(p.frames for p in parts))
        if kind == "spoofed_allowed":
            if not self.spoof_allowed:
                raise ValueError("spoofed_allowed needs MavlinkFuzzer(spoof_allowed=True)")
            return FuzzDatagram(self.frame(self.allowed_id(), extreme=rng.random() < 0.3), kind, 1)
        raise ValueError(f"unknown fuzz kind {kind!r}")
