"""MAVLink link of spiral_avoid: encoder, decoders, records, PX4-like autopilot rules, SITL endpoint, offboard client.

Pure Python (pymavlink, no rclpy). Port conventions follow PX4 SITL instance 0:

=====================  ===========================  ==========================================
link                   autopilot (SITL) binds       autopilot sends to / peer listens on
=====================  ===========================  ==========================================
offboard (API)         127.0.0.1:14580              127.0.0.1:14540 (``OffboardClient`` udpin)
GCS                    127.0.0.1:18570              127.0.0.1:14550 (QGC / ``mavutil`` udpin)
=====================  ===========================  ==========================================

Every port may be 0 (ephemeral) for tests; the bound ports are exposed.
"""

from spiral_avoid.mavlink.autopilot import AckFields, AutopilotEvent, OffboardAutopilot
from spiral_avoid.mavlink.client import (
    HandshakeState,
    HandshakeStatus,
    LinkEvent,
    LinkState,
    LinkStatus,
    OffboardClient,
    OffboardHandshake,
    SendResult,
    run_offboard_handshake,
)
from spiral_avoid.mavlink.constants import DEFAULT_THRUST_FULL_SCALE_N, LEGACY_TYPE_MASK, SETPOINT_TYPE_MASK
from spiral_avoid.mavlink.datagram import DatagramDecoder, DecodeStats, decode_datagram
from spiral_avoid.mavlink.decoders import decode_message, decode_set_attitude_target
from spiral_avoid.mavlink.encoder import MavlinkEncoder
from spiral_avoid.mavlink.px4_modes import PX4_MODES
from spiral_avoid.mavlink.records import Collision, DecodeError, setpoint_kind
from spiral_avoid.mavlink.sitl import SitlMavlinkServer, VehicleLike

__all__ = [
    "DEFAULT_THRUST_FULL_SCALE_N",
    "LEGACY_TYPE_MASK",
    "PX4_MODES",
    "SETPOINT_TYPE_MASK",
    "AckFields",
    "AutopilotEvent",
    "Collision",
    "DatagramDecoder",
    "DecodeError",
    "DecodeStats",
    "HandshakeState",
    "HandshakeStatus",
    "LinkEvent",
    "LinkState",
    "LinkStatus",
    "MavlinkEncoder",
    "OffboardAutopilot",
    "OffboardClient",
    "OffboardHandshake",
    "SendResult",
    "SitlMavlinkServer",
    "VehicleLike",
    "decode_datagram",
    "decode_message",
    "decode_set_attitude_target",
    "run_offboard_handshake",
    "setpoint_kind",
]
