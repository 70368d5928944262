"""PARAM_VALUE / PARAM_SET field encoding: PX4's byte-wise INT32-in-float and NUL-padded ``param_id``."""

from __future__ import annotations

import struct

from spiral_avoid.mavlink.constants import INT32_MAX, INT32_MIN, MAV_PARAM_TYPE_INT32, PARAM_ID_LEN


def param_to_wire(value: float, param_type: int) -> float:
    """The float that carries ``value`` in PARAM_VALUE / PARAM_SET ``param_value``.

    PX4's byte-wise encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    ``src/modules/mavlink/mavlink_parameters.cpp``, ``send_param``: ``memcpy`` of the int32 into the
    float): an INT32 parameter's bytes are reinterpreted as a float32; a REAL32 goes as itself.
    """
    if param_type == MAV_PARAM_TYPE_INT32:
        as_int = max(INT32_MIN, min(INT32_MAX, int(value)))
        return float(struct.unpack("<f", struct.pack("<i", as_int))[0])
    return float(value)


def param_from_wire(wire: float, param_type: int) -> float:
    """Inverse of :func:`param_to_wire`: an INT32's value (as a float) or a REAL32 as received."""
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def param_id_text(raw: object) -> str:
    """A ``param_id`` field (bytes or str, maybe NUL-padded) as text; at most 16 characters."""
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0][:PARAM_ID_LEN]
