"""PX4 flight modes on the wire: ``custom_mode`` packing (``src/modules/commander/px4_custom_mode.h``) and names."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from pymavlink.dialects.v20 import common as mavlink2

from spiral_avoid.mavlink.constants import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

_FLAG_STABILIZE: Final[int] = int(mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED)
_FLAG_MANUAL_INPUT: Final[int] = int(mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
_FLAG_AUTO: Final[int] = int(mavlink2.MAV_MODE_FLAG_AUTO_ENABLED)
_FLAG_GUIDED: Final[int] = int(mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED)

PX4_MAIN_MODE_POSCTL: Final[int] = 3
PX4_MAIN_MODE_AUTO: Final[int] = 4
PX4_MAIN_MODE_OFFBOARD: Final[int] = 6
PX4_SUB_MODE_AUTO_LOITER: Final[int] = 3


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """Pack PX4's ``union px4_custom_mode``: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def split_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a HEARTBEAT / SET_MODE ``custom_mode``."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


@dataclass(frozen=True, slots=True)
class Px4Mode:
    """A PX4 flight mode as this link names it, with the base-mode flags PX4 reports for it."""

    name: str
    main_mode: int
    sub_mode: int
    base_mode_flags: int

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.main_mode, self.sub_mode)


PX4_MODES: Final[dict[str, Px4Mode]] = {
    "POSCTL": Px4Mode(
        "POSCTL", PX4_MAIN_MODE_POSCTL, 0, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _FLAG_STABILIZE | _FLAG_MANUAL_INPUT
    ),
    "OFFBOARD": Px4Mode(
        "OFFBOARD",
        PX4_MAIN_MODE_OFFBOARD,
        0,
        MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _FLAG_AUTO | _FLAG_GUIDED | _FLAG_STABILIZE,
    ),
    # PX4's "Hold" is AUTO_LOITER (pymavlink's mavutil calls it "LOITER").
    "HOLD": Px4Mode(
        "HOLD",
        PX4_MAIN_MODE_AUTO,
        PX4_SUB_MODE_AUTO_LOITER,
        MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _FLAG_AUTO | _FLAG_GUIDED | _FLAG_STABILIZE,
    ),
}


def px4_mode_name(main_mode: int, sub_mode: int) -> str | None:
    """Name of a known mode (``POSCTL``, ``OFFBOARD``, ``HOLD``) or ``None``.

    The OFFBOARD main mode has no sub modes, so its sub mode is ignored (as PX4 does).
    """
    if main_mode == PX4_MAIN_MODE_OFFBOARD:
        return "OFFBOARD"
    for mode in PX4_MODES.values():
        if mode.main_mode == main_mode and mode.sub_mode == sub_mode:
            return mode.name
    return None
