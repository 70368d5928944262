"""Bag-only typed records (``msg_defs/*.msg``, registered with the rosbags typestore).

The graph publishes only standard messages; the encounter travels as JSON in a ``std_msgs/String``
on ``/sim/encounter``. Bags also carry it typed, as ``spiral_avoid/msg/EncounterRecord`` on
``/sim/encounter_record``: the in-process flight recorder writes it with the JSON, and the graph
recorder derives it from the JSON it receives. Serialized with rosbags (no generated rclpy class
is needed), CDR little-endian like every other message of the bag.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from spiral_avoid.bags.reader import decode
from spiral_avoid.bags.schemas import SchemaError, typestore
from spiral_avoid.bags.writer import BagWriter, QosDict
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.sim.encounters import Encounter

ENCOUNTER_RECORD_TYPE = "spiral_avoid/msg/EncounterRecord"
ENCOUNTER_RECORD_TOPIC = "/sim/encounter_record"


def _cls() -> Any:
    return typestore().types[ENCOUNTER_RECORD_TYPE]


def encounter_record(enc: Encounter) -> Any:
    """The rosbags message of ``enc``."""
    return _cls()(
        kind=enc.kind,
        seed=int(enc.seed),
        index=int(enc.index),
        has_campaign_seed=enc.campaign_seed is not None,
        campaign_seed=int(enc.campaign_seed or 0),
        t_cpa_s=float(enc.t_cpa_s),
        r0_m=float(enc.r0_m),
        miss_distance_m=float(enc.miss_distance_m),
        duration_s=float(enc.duration_s),
        own_position_ned=np.array(enc.own_position_ned, dtype=np.float64),
        own_heading_rad=float(enc.own_heading_rad),
        own_speed_mps=float(enc.own_speed_mps),
        intruder_position_ned=np.array(enc.intruder_position_ned, dtype=np.float64),
        intruder_velocity_ned=np.array(enc.intruder_velocity_ned, dtype=np.float64),
    )


def encounter_record_cdr(enc: Encounter) -> bytes:
    """CDR bytes (little-endian, with the 4-byte encapsulation header) of ``enc``'s record."""
    return bytes(typestore().serialize_cdr(encounter_record(enc), ENCOUNTER_RECORD_TYPE))


def encounter_from_record(data: bytes) -> Encounter:
    """Inverse of :func:`encounter_record_cdr`; raises :class:`InvalidInputError` on bad bytes."""
    try:
        m: Any = decode(ENCOUNTER_RECORD_TYPE, data)
    except SchemaError as exc:
        raise InvalidInputError(f"not a {ENCOUNTER_RECORD_TYPE} ({exc})") from exc
    return Encounter.from_dict({
        "kind": str(m.kind), "seed": int(m.seed), "index": int(m.index),
        "campaign_seed": int(m.campaign_seed) if m.has_campaign_seed else None,
        "t_cpa_s": float(m.t_cpa_s), "r0_m": float(m.r0_m), "miss_distance_m": float(m.miss_distance_m),
        "duration_s": float(m.duration_s), "own_position_ned": [float(x) for x in m.own_position_ned],
        "own_heading_rad": float(m.own_heading_rad), "own_speed_mps": float(m.own_speed_mps),
        "intruder_position_ned": [float(x) for x in m.intruder_position_ned],
        "intruder_velocity_ned": [float(x) for x in m.intruder_velocity_ned],
    })


def write_encounter_record(writer: BagWriter, enc: Encounter, log_time_ns: int, *,
                           offered_qos: Sequence[QosDict] | None = None, topic: str = ENCOUNTER_RECORD_TOPIC) -> None:
    """Add ``topic`` (``/sim/encounter_record``; under a namespace the recorder passes the namespaced name,
    ``/uav1/sim/encounter_record``) to ``writer`` (once) and write ``enc`` on it at ``log_time_ns``."""
    writer.add_topic(topic, ENCOUNTER_RECORD_TYPE, offered_qos=offered_qos)
    writer.write(topic, encounter_record_cdr(enc), log_time_ns)


def encounter_from_json_cdr(data: bytes) -> Encounter | None:
    """The encounter in a serialized ``std_msgs/String`` of ``/sim/encounter``, or None if it is not one."""
    try:
        text = getattr(typestore().deserialize_cdr(data, "std_msgs/msg/String"), "data", None)
        return Encounter.from_json(str(text))
    except Exception:  # garbled CDR or JSON: the raw message is recorded anyway
        return None
