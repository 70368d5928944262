"""Parameters each node declares itself, beyond the shared parameter files' schema.

:data:`~spiral_avoid.core.params.SCHEMA` holds the keys every ``params/*.yaml`` must give. A node
also declares keys of its own (input ages, ports, run-time settings) whose defaults it works out
itself, some from the shared values (e.g. two image periods). Their specs live here, in one place,
so that the nodes declare them from it and the tools that read parameter files (the launcher's
``--params-file``, replay's ``--params``) accept and check them too, instead of refusing a file
that ``ros2 run --params-file`` would take. A test checks this table against what every node
really declares. Pure Python: no rclpy.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import yaml

from spiral_avoid.core.params import COMMON, SCHEMA, ParamSpec
from spiral_avoid.core.velocity_hold import VELOCITY_HOLD_KEYS

DIAGNOSTICS_PERIOD = ParamSpec("float", 0.01, 60.0, "s", "period of /diagnostics (wall clock)")

REALTIME_PRIORITY = ParamSpec(
    "int", 0, 98, "", "SCHED_FIFO priority of every thread of the node (0 = normal scheduling)"
)
TIMING_TRACE_DIR = ParamSpec("str", doc="write the control loop's instants as <dir>/<node>.csv ('' = off)")
RUNTIME: dict[str, ParamSpec] = {"realtime_priority": REALTIME_PRIORITY, "timing_trace_dir": TIMING_TRACE_DIR}
"""Declared by every node executable's ``main`` (not by a node built in-process)."""

SUPERVISOR_VPC_KEYS = ("q_weights", "thrust_min_n", "thrust_max_n", "yaw_rate_cmd_max_radps")
"""``vpc_controller`` keys the supervisor declares too (L = max Q, the command bounds)."""
REGULAR_VPC_KEYS = ("thrust_min_n", "thrust_max_n", "yaw_rate_cmd_max_radps")
"""``vpc_controller`` bounds that regular control (bridge, simulator) uses too."""
REGULAR_SUPERVISOR_KEYS = tuple(
    k for k in SCHEMA["resolution_supervisor"] if k not in ("lambda", "epsilon") and not k.startswith("guard_")
)
"""``resolution_supervisor`` keys of regular control, declared by the bridge and the simulator too (not the
stopping criterion's lambda and epsilon, nor the in-process guard's ``guard_*`` keys)."""

REGULAR_CONTROL: dict[str, ParamSpec] = {
    **{k: SCHEMA["resolution_supervisor"][k] for k in REGULAR_SUPERVISOR_KEYS},
    **{k: SCHEMA["vpc_controller"][k] for k in REGULAR_VPC_KEYS},
}

VELOCITY_HOLD: dict[str, ParamSpec] = {k: SCHEMA["quadrotor_sim"][k] for k in VELOCITY_HOLD_KEYS}
"""The velocity-holding loop's gains (the plant's keys, same names and specs), declared by the bridge,
which flies that loop on the autopilot's telemetry (:mod:`spiral_avoid.core.velocity_hold`)."""


def _port(doc: str) -> ParamSpec:
    return ParamSpec("int", 0, 65535, "", doc)


def _signing(link: str, default_id: int) -> dict[str, ParamSpec]:
    """The MAVLink 2 signing parameters of one link (``spiral_avoid.mavlink.signing.config_from_params``)."""
    return {
        "signing_key_file": ParamSpec(
            "str", doc=f"MAVLink 2 signing key of the {link} (32 raw bytes or 64 hex digits; '' = unsigned link)"
        ),
        "signing_link_id": ParamSpec(
            "int", 0, 255, "", f"link id in the signature of the {link}'s frames (default {default_id})"
        ),
        "signing_timestamp_file": ParamSpec(
            "str", doc=f"where the {link}'s signing timestamps persist across restarts (required with a key)"
        ),
    }


SIGNING_LINK_IDS = {"mavlink_bridge": 1, "offboard": 2, "gcs": 3}
"""Default link ids of the signed links: the bridge's, the simulator's offboard and GCS links."""


LOCAL_SCHEMA: dict[str, dict[str, ParamSpec]] = {
    "feature_ingest": {
        "attitude_max_age_s": ParamSpec("float", 0.0, 10.0, "s", "max |attitude stamp - bearing stamp| for pairing"),
        "attitude_wait_s": ParamSpec(
            "float", 0.0, 1.0, "s",
            "wall time a bearing waits for the attitude of its own instant before the nearest older one is used",
        ),
        "bearing_max_age_s": ParamSpec("float", 0.0, 60.0, "s", "bearings older than this (node clock) are stale"),
        "camera_mount_rpy_rad": ParamSpec(
            "float_list", -math.pi, math.pi, "rad", "camera->body mount roll, pitch, yaw", True, 3
        ),
        "diagnostics_period_s": DIAGNOSTICS_PERIOD,
    },
    "avoidance_decision": {
        "attitude_max_age_s": ParamSpec("float", 0.0, 10.0, "s", "max |attitude stamp - features stamp| for psi_kd"),
        "velocity_max_age_s": ParamSpec(
            "float", 0.0, 10.0, "s", "max |velocity stamp - features stamp| for the image overtaking cue"
        ),
        "features_max_age_s": ParamSpec("float", 0.0, 60.0, "s", "features older than this (node clock) are stale"),
        "diagnostics_period_s": DIAGNOSTICS_PERIOD,
    },
    "vpc_controller": {
        "features_max_age_s": ParamSpec(
            "float", 0.0, 60.0, "s", "features older than this (node clock) stop the output"
        ),
        "state_max_age_s": ParamSpec("float", 0.0, 60.0, "s", "attitude/velocity older than this stop the output"),
        "diagnostics_period_s": DIAGNOSTICS_PERIOD,
    },
    "resolution_supervisor": {
        **{k: SCHEMA["vpc_controller"][k] for k in SUPERVISOR_VPC_KEYS},
        "vpc_output_max_age_s": ParamSpec(
            "float", 0.0, 10.0, "s", "VPC outputs older than this (node clock) are not used"
        ),
        "attitude_max_age_s": ParamSpec(
            "float", 0.0, 10.0, "s", "older attitude is not used by regular control's heading hold"
        ),
        "velocity_max_age_s": ParamSpec("float", 0.0, 10.0, "s", "older velocity is not used by regular control"),
        "vpc_output_wait_s": ParamSpec(
            "float", 0.0, 1.0, "s",
            "wall time a step while avoiding waits for the VPC output of the same step (0 = never)",
        ),
        "heartbeat_timeout_s": ParamSpec(
            "float", 0.0, 60.0, "s",
            "a watched node silent on /diagnostics this long (wall clock) is lost: regular control (0 = off)",
        ),
        "watched_nodes": ParamSpec(
            "str", doc="comma-separated avoidance nodes whose loss (heartbeat) makes the supervisor fly regular control"
        ),
        "diagnostics_period_s": DIAGNOSTICS_PERIOD,
    },
    "mavlink_bridge": {
        **COMMON,
        **REGULAR_CONTROL,
        **VELOCITY_HOLD,
        "telemetry_max_age_s": ParamSpec(
            "float", 0.0, 10.0, "s",
            "no setpoint is sent on ATTITUDE or LOCAL_POSITION_NED older than this: its attitude would be a guess",
        ),
        "listen_host": ParamSpec("str", doc="address the offboard client binds"),
        "listen_port": _port("UDP port the autopilot sends to (PX4 SITL: 14540; 0 = ephemeral)"),
        "target_system": ParamSpec("int", 1, 255, "", "MAVLink system id of the autopilot"),
        "thrust_full_scale_n": ParamSpec("float", 0.1, 1e3, "N", "thrust sent as normalised thrust 1.0"),
        "max_command_age_s": ParamSpec(
            "float", 1e-3, 10.0, "s", "setpoints older than this (stamp vs node clock) are never forwarded"
        ),
        "link_timeout_s": ParamSpec("float", 0.05, 60.0, "s", "heartbeat silence after which the link is LOST"),
        "arm": ParamSpec("bool", doc="arm the vehicle as part of the offboard handshake"),
        "reengage_offboard": ParamSpec(
            "bool", doc="request OFFBOARD again after the bridge's own failsafe (link loss, setpoint stall), once "
            "setpoints are fresh; never after a pilot/GCS mode change or a disarm"
        ),
        "handshake_retry_s": ParamSpec(
            "float", 0.0, 600.0, "s", "wait before retrying a rejected or timed-out offboard handshake"
        ),
        **_signing("bridge's offboard link", SIGNING_LINK_IDS["mavlink_bridge"]),
        "diagnostics_period_s": DIAGNOSTICS_PERIOD,
    },
    "quadrotor_sim": {
        **REGULAR_CONTROL,
        "encounter_kind": ParamSpec("str", doc="collision | non-collision | random (ignored with encounter_json)"),
        "seed": ParamSpec("int", 0, 2**63 - 1, "", "encounter seed: geometry, plant and camera noise"),
        "encounter_json": ParamSpec("str", doc="exact encounter record (Encounter.to_json); overrides kind/seed"),
        "real_time_factor": ParamSpec("float", 1e-3, 1e3, "", "sim seconds per wall second (> 1 runs faster)"),
        "duration_s": ParamSpec("float", 0.0, 1e6, "s", "encounter time to fly; 0 = run until stopped"),
        "offboard_local_port": _port("UDP port the offboard link binds (PX4 SITL: 14580; 0 = ephemeral)"),
        "offboard_remote_port": _port("UDP port the offboard API listens on (PX4 SITL: 14540)"),
        "gcs_local_port": _port("UDP port the GCS link binds (PX4 SITL: 18570; 0 = ephemeral)"),
        "gcs_remote_port": _port("UDP port a ground station listens on (QGC: 14550; 0 = no GCS link)"),
        "thrust_full_scale_n": ParamSpec("float", 0.1, 1e3, "N", "thrust of a normalised SET_ATTITUDE_TARGET thrust 1"),
        "com_of_loss_t_s": ParamSpec("float", 0.01, 60.0, "s", "PX4 COM_OF_LOSS_T: offboard loss -> HOLD (sim time)"),
        "telemetry_rate_hz": ParamSpec(
            "float", 0.1, 1e3, "Hz", "ATTITUDE / LOCAL_POSITION_NED rate (at most once per step, sim time)"
        ),
        "wait_for_offboard": ParamSpec("bool", doc="start the encounter only once the autopilot is armed in OFFBOARD"),
        "wait_for_nodes": ParamSpec(
            "str", doc="comma-separated node names that must report on /diagnostics before sim time starts"
        ),
        "startup_timeout_s": ParamSpec(
            "float", 0.0, 1e4, "s", "wall time after which the sim starts anyway (0 = wait forever)"
        ),
        "preroll_settle_s": ParamSpec(
            "float", 0.0, 60.0, "s", "sim time between OFFBOARD engaging and the encounter start"
        ),
        "clock_delay_fraction": ParamSpec(
            "float", 0.0, 0.9, "", "fraction of a wall step from an instant's scheduled start to its /clock"
        ),
        "setpoint_senders": ParamSpec(
            "str", doc="MAVLink sysid:compid (compid * = any) allowed to send SET_ATTITUDE_TARGET, comma-separated"
        ),
        "command_senders": ParamSpec(
            "str", doc="MAVLink sysid:compid (compid * = any) allowed to send COMMAND_LONG / SET_MODE, comma-separated"
        ),
        "yaw_rate_max_radps": ParamSpec(
            "float", 0.01, 100.0, "rad/s", "vehicle yaw-rate limit applied to every setpoint (PX4 MC_YAWRATE_MAX)"
        ),
        **{f"offboard_{k}": v for k, v in _signing("offboard link", SIGNING_LINK_IDS["offboard"]).items()},
        **{f"gcs_{k}": v for k, v in _signing("GCS link", SIGNING_LINK_IDS["gcs"]).items()},
        "diagnostics_period_s": DIAGNOSTICS_PERIOD,
    },
}
"""Node -> key -> spec of the keys the node declares beyond :data:`SCHEMA` (runtime keys aside)."""


def local_spec(node: str, key: str) -> ParamSpec | None:
    """The spec of a key ``node`` declares itself (:data:`LOCAL_SCHEMA` or :data:`RUNTIME`), if any."""
    return LOCAL_SCHEMA.get(node, {}).get(key) or RUNTIME.get(key)


USE_SIM_TIME = ParamSpec("bool", doc="follow /clock (rclpy's own parameter)")


def file_local_specs() -> dict[str, dict[str, ParamSpec]]:
    """What a parameter file may give besides :data:`SCHEMA`, per node: the node's own keys, the run-time
    keys and ``use_sim_time`` (for :func:`~spiral_avoid.core.params.load_params`'s ``local``)."""
    return {node: {"use_sim_time": USE_SIM_TIME, **RUNTIME, **specs} for node, specs in LOCAL_SCHEMA.items()}


def node_local_keys(paths: Iterable[Path | str]) -> list[str]:
    """``node.key`` (``/**.key``) of each key the parameter files give that is a node's own, not one of
    the shared schema's; the files must have passed :func:`~spiral_avoid.core.params.load_params`."""
    found: list[str] = []
    for path in paths:
        doc = yaml.safe_load(Path(path).read_text()) or {}
        for node, body in doc.items():
            for key in (body or {}).get("ros__parameters") or {}:
                if key not in COMMON and key not in SCHEMA.get(node, {}):
                    found.append(f"{node}.{key}")
    return found
