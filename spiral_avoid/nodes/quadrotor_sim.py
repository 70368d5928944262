"""``quadrotor_sim``: a PX4-SITL-like simulator node; owns sim time, the vehicle, the intruder and the camera.

The plant (:class:`~spiral_avoid.sim.plant.QuadrotorPlant`), the camera
(:class:`~spiral_avoid.sim.camera.SphericalCamera`) and the encounter
(:mod:`spiral_avoid.sim.encounters`) are the ones the in-process campaign flies, seeded the same
way (:func:`~spiral_avoid.sim.encounters.plant_rng`, :func:`~spiral_avoid.sim.encounters.camera_rng`,
:func:`~spiral_avoid.sim.encounters.size_rng`), so one encounter seed gives the same disturbances,
camera noise and apparent sizes in the graph and in-process.

Sim time
    A wall-clock loop (its own thread; the node never paces itself on sim time) advances the plant
    by ``control_period_s`` per step, ``real_time_factor`` times faster than wall time (> 1 runs
    faster). Each step: the plant is stepped with the command in force, then the data of the new
    instant ``t_k`` goes out (MAVLink telemetry, camera frame, ground truth), and ``/clock = t_k``
    follows ``clock_delay_fraction`` of a wall step after the step's scheduled wall time (not
    after its work, so the time publishing took does not move the clock), and at least half that
    after the data went out (a step that started late holds its clock; counted as
    ``clock_held_for_data``). Data first, clock second: when the
    other nodes' sim-time timers fire at ``t_k`` the telemetry and the frame of ``t_k`` have
    already reached them, as in the in-process loop (a frame is fused before the control step of
    its instant, and the command computed from the state at ``t_k`` flies over ``[t_k, t_k+1]``
    if it comes back within the rest of the wall step). A step that starts more than one wall step
    late re-phases the schedule (counted as ``overruns``) instead of bursting.

MAVLink (like PX4 SITL, :class:`~spiral_avoid.mavlink.sitl.SitlMavlinkServer`)
    The server's clock is sim time, so COM_OF_LOSS_T, the offboard stream rule and the 1 Hz
    HEARTBEAT are sim-time rules, independent of the real-time factor; ``time_boot_ms`` of
    ATTITUDE / LOCAL_POSITION_NED is sim time in ms. It is polled every step and whenever a
    datagram arrives between steps. When the autopilot gives no active setpoint (POSCTL before
    OFFBOARD, HOLD after a failsafe, disarmed) the vehicle flies its own controller, the project's
    regular control (:class:`~spiral_avoid.core.supervisor.RegularController`, hold altitude and
    heading, same parameters as the supervisor's; the plant's velocity loop holds ``v``), i.e.
    straight and level exactly like the campaign's unavoided path.

    Like PX4, each link latches its first valid peer, and only ``setpoint_senders`` /
    ``command_senders`` (``sysid:compid``, ``*`` = any component; defaults ``1:191`` and
    ``1:191,255:*``: the project's bridge and a ground station) are obeyed; every setpoint's yaw rate
    is limited to ``yaw_rate_max_radps`` (default PX4's ``MC_YAWRATE_MAX``, 200 deg/s; it must be
    at least the VPC's ``yaw_rate_cmd_max_radps``). The vehicle has no ground and counts as in
    the air, so a disarm needs the force magic number. What was rejected is on ``/diagnostics``
    as ``rejected_<reason>`` counters (``rejected_foreign_sender``, ``rejected_foreign_peer_datagram``,
    ``rejected_malformed``, ``rejected_bad_setpoint``, ``rejected_disarm_refused``, ...), with
    ``limited_yaw_rate``, ``accepted_offboard`` / ``accepted_gcs`` (setpoints and commands that took
    effect, per link; ``accepted_commands_*`` the commands among them) and the latched peers; see
    :mod:`spiral_avoid.mavlink.sitl`.

    MAVLink 2 signing: ``offboard_signing_key_file`` / ``gcs_signing_key_file`` (32 raw bytes or 64
    hex digits; "" = unsigned link) make that link a signed one, with ``*_signing_link_id`` (default
    2 and 3) and a ``*_signing_timestamp_file`` each (required with a key: the timestamps survive a
    restart, so frames captured before it are refused as replays). A signed link takes only correctly
    signed, fresh frames; the others are counted (``rejected_unsigned``, ``rejected_bad_signature``,
    ``rejected_replayed``, ``rejected_too_old``) and logged at most once a second per reason, and
    ``/diagnostics`` carries per link ``<link>_signing`` (on/off) and ``<link>_signed``,
    ``<link>_unsigned_rejected``, ``<link>_bad_signature``, ``<link>_replayed``, ``<link>_too_old``.
    A bad key or timestamp file stops the node before it binds anything (one line, exit status 2).

Start-up sequencing (phases, reported on ``/diagnostics`` as ``phase``)
    1. ``waiting_for_nodes`` (only if ``wait_for_nodes`` is set): sim time is held at 0 (``/clock``
       = 0 is re-published every 50 ms of wall time) until every named node has published on
       ``/diagnostics``, i.e. is constructed and spinning (merely appearing in the graph happens
       before a node has built its subscriptions).
    2. ``preroll``: sim time runs, the MAVLink link works, but the vehicle is parked in the trimmed
       initial state of the encounter (the plant is not stepped, so no disturbance is drawn) and
       the camera and the intruder are off. It lasts until the autopilot is armed in OFFBOARD
       (``wait_for_offboard``) and then ``preroll_settle_s`` more, and until every node of
       ``wait_for_nodes`` reports ``inputs_ready`` (each required input received once: the DDS match
       of, e.g., the bridge's attitude with ``feature_ingest`` can take longer than the handshake on a
       busy machine, and a first frame without an attitude changes the decision).
    3. ``running``: the encounter clock starts at that step, ``encounter_start_s`` (a multiple of
       the control period); encounter time = sim time - ``encounter_start_s``. Camera frames are
       taken at encounter steps 0, 4, 8, ... exactly as in-process.
    4. ``finished`` after ``duration_s`` of encounter time (never if 0): the plant stops and sim
       time is held at the last instant; ``/diagnostics`` carries the final minimum range.
    ``startup_timeout_s`` (wall) bounds phases 1-2: when it expires the sim moves on anyway and
    logs a warning (``start_reason`` says why).

Published
    ``/clock`` (``rosgraph_msgs/Clock``) every step; ``/camera/bearing`` (``geometry_msgs/Vector3Stamped``,
    frame ``camera``, unit bearing with the camera's noise, stamp = sim time of the frame) every
    ``image_period_s``, each just after the frame's ``/camera/angular_size`` (``sensor_msgs/JointState``,
    ``name ["angular_size"]``, ``position [theta]`` rad: the intruder's noisy apparent size, same stamp
    and frame; counted as ``sizes``); ``/sim/own/pose`` and ``/sim/intruder/pose`` (``geometry_msgs/PoseStamped``,
    frame ``ned``) and ``/sim/range`` (``std_msgs/Float64``, m) every step while running;
    ``/sim/encounter`` (``std_msgs/String``, latched): the exact encounter record
    (:meth:`~spiral_avoid.sim.encounters.Encounter.to_json`); ``/diagnostics``: phase, sim and
    encounter time, autopilot mode, counters and the running minimum range (segment-exact, as
    :func:`~spiral_avoid.sim.closed_loop.fly` computes it).
Subscribed
    ``/diagnostics`` (only to see which nodes are up).
"""

from __future__ import annotations

import enum
import math
import select
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Vector3Stamped
from numpy.typing import NDArray
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.geometry import quaternion_from_euler
from spiral_avoid.core.local_params import LOCAL_SCHEMA
from spiral_avoid.core.outcome import MinRange
from spiral_avoid.mavlink.autopilot import MC_YAWRATE_MAX_RADPS, OffboardAutopilot, Parameter, constant_parameter
from spiral_avoid.mavlink.constants import DEFAULT_THRUST_FULL_SCALE_N
from spiral_avoid.mavlink.signing import SigningConfig, config_from_params
from spiral_avoid.mavlink.sitl import (
    DEFAULT_COMMAND_SENDERS,
    DEFAULT_SETPOINT_SENDERS,
    Sender,
    SitlMavlinkServer,
    format_senders,
    parse_senders,
)
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import NodeConfigError, declare_node_params, run_node
from spiral_avoid.nodes.health import NodeHealth, logger
from spiral_avoid.nodes.mavlink_bridge import declare_regular_control
from spiral_avoid.nodes.messages import angular_size_msg
from spiral_avoid.nodes.naming import status_name
from spiral_avoid.nodes.node_params import declare_local_params
from spiral_avoid.nodes.stamps import time_msg
from spiral_avoid.sim.camera import CameraConfig, SphericalCamera
from spiral_avoid.sim.encounters import (
    KINDS,
    Encounter,
    EncounterConfig,
    camera_rng,
    generate_encounter,
    plant_rng,
    size_rng,
)
from spiral_avoid.sim.plant import PlantConfig, QuadrotorPlant
from spiral_avoid.sim.vehicle import SimVehicle, clock_due_after_data

NODE_NAME = "quadrotor_sim"
_HOLD_REPUBLISH_S = 0.05
"""Wall period of re-publishing a held ``/clock`` (waiting and finished phases)."""


class Phase(enum.StrEnum):
    """Simulator phase (see the module docstring)."""

    WAITING_FOR_NODES = "waiting_for_nodes"
    PREROLL = "preroll"
    RUNNING = "running"
    FINISHED = "finished"


LOCAL_DEFAULTS: dict[str, Any] = {
    "encounter_kind": "collision",
    "seed": 0,
    "encounter_json": "",
    "real_time_factor": 1.0,
    "duration_s": 0.0,
    "offboard_local_port": 14580,
    "offboard_remote_port": 14540,
    "gcs_local_port": 18570,
    "gcs_remote_port": 14550,
    "thrust_full_scale_n": DEFAULT_THRUST_FULL_SCALE_N,
    "com_of_loss_t_s": 1.0,
    "telemetry_rate_hz": 50.0,
    "wait_for_offboard": True,
    "wait_for_nodes": "",
    "startup_timeout_s": 30.0,
    "preroll_settle_s": 0.5,
    "clock_delay_fraction": 0.4,
    "setpoint_senders": format_senders(DEFAULT_SETPOINT_SENDERS),
    "command_senders": format_senders(DEFAULT_COMMAND_SENDERS),
    "yaw_rate_max_radps": MC_YAWRATE_MAX_RADPS,
    "offboard_signing_key_file": "",
    "offboard_signing_link_id": 2,
    "offboard_signing_timestamp_file": "",
    "gcs_signing_key_file": "",
    "gcs_signing_link_id": 3,
    "gcs_signing_timestamp_file": "",
    "diagnostics_period_s": 1.0,
}
"""Defaults of the simulator's own parameters (specs in :mod:`spiral_avoid.core.local_params`)."""


def mavlink_senders(local: dict[str, Any]) -> tuple[tuple[Sender, ...], tuple[Sender, ...]]:
    """``(setpoint_senders, command_senders)`` of the parameters; NodeConfigError naming the bad one."""
    out: list[tuple[Sender, ...]] = []
    for key in ("setpoint_senders", "command_senders"):
        try:
            out.append(parse_senders(str(local[key])))
        except ValueError as exc:
            raise NodeConfigError(f"{NODE_NAME}: parameter '{key}': {exc}") from exc
    return out[0], out[1]


def mavlink_signing(local: dict[str, Any]) -> dict[str, SigningConfig | None]:
    """``{"offboard": ..., "gcs": ...}``: each link's signing config (None = unsigned); NodeConfigError naming
    the bad parameter. Only checks the files: the timestamp file is opened when the server starts."""
    out: dict[str, SigningConfig | None] = {}
    for link in ("offboard", "gcs"):
        key = f"{link}_signing_"
        try:
            out[link] = config_from_params(
                str(local[key + "key_file"]),
                int(local[key + "link_id"]),
                str(local[key + "timestamp_file"]),
                node=NODE_NAME,
                prefix=f"{link}_",
            )
        except ParameterError as exc:
            raise NodeConfigError(str(exc)) from exc
    return out


def sim_parameters(cfg: PlantConfig, thrust_full_scale_n: float) -> list[Parameter]:
    """The plant's physical constants for the ground station's parameter list (read-only)."""
    return [
        constant_parameter("SIM_MASS_KG", cfg.mass_kg, description="vehicle mass [kg]"),
        constant_parameter("SIM_THRUST_MAX", cfg.max_thrust_n, description="maximum collective thrust [N]"),
        constant_parameter("SIM_CTRL_PERIOD", cfg.control_period_s, description="control period [s]"),
        constant_parameter(
            "MPC_THR_HOVER",
            cfg.mass_kg * cfg.gravity_mps2 / thrust_full_scale_n,
            description="hover thrust, normalised as SET_ATTITUDE_TARGET's thrust",
        ),
    ]


def make_encounter(kind: str, seed: int, encounter_json: str, params: dict[str, Any]) -> Encounter:
    """The encounter of the parameters: the exact record if given, else a generated one."""
    if encounter_json.strip():
        return Encounter.from_json(encounter_json)
    if kind not in KINDS:
        raise NodeConfigError(
            f"{NODE_NAME}: parameter 'encounter_kind' must be one of {', '.join(KINDS)} (got {kind!r})"
        )
    return generate_encounter(kind, seed, EncounterConfig.from_params(params))


class QuadrotorSimNode(Node):
    """The simulator as a node; ``kwargs`` go to :class:`rclpy.node.Node` (context, overrides)."""

    def __init__(self, **kwargs: Any) -> None:  # noqa: PLR0915 (over the size limits: to be split)
        super().__init__(NODE_NAME, **kwargs)
        self.params = declare_node_params(self, NODE_NAME)
        local = declare_local_params(self, LOCAL_SCHEMA[NODE_NAME], LOCAL_DEFAULTS)
        hold = declare_regular_control(self, self.params)
        self.local = local
        self.period_s = float(self.params["control_period_s"])
        self._period_ns = round(self.period_s * 1e9)
        self.rtf = float(local["real_time_factor"])
        self.duration_s = float(local["duration_s"])
        try:
            self.encounter = make_encounter(
                str(local["encounter_kind"]), int(local["seed"]), str(local["encounter_json"]), self.params
            )
        except InvalidInputError as exc:
            raise NodeConfigError(f"{NODE_NAME}: parameter 'encounter_json': {exc}") from exc
        enc = self.encounter
        self.steps = round(self.duration_s / self.period_s) if self.duration_s > 0.0 else 0
        plant = QuadrotorPlant(
            PlantConfig.from_params(self.params),
            plant_rng(enc),
            position_ned=enc.own_position_ned,
            yaw_rad=enc.own_heading_rad,
            speed_mps=enc.own_speed_mps,
        )
        self.vehicle = SimVehicle(plant, hold)
        self.camera = SphericalCamera(CameraConfig.from_params(self.params), camera_rng(enc), size_rng(enc))
        self._intruder_p0: NDArray[np.float64] = np.asarray(enc.intruder_position_ned, dtype=float)
        self._intruder_v: NDArray[np.float64] = np.asarray(enc.intruder_velocity_ned, dtype=float)

        gcs_remote_port = int(local["gcs_remote_port"])
        setpoint_senders, command_senders = mavlink_senders(local)
        signing = mavlink_signing(local)
        yaw_rate_max = float(local["yaw_rate_max_radps"])
        if yaw_rate_max < hold.yaw_rate_cmd_max_radps:
            raise NodeConfigError(
                f"{NODE_NAME}: parameter 'yaw_rate_max_radps' ({yaw_rate_max:g} rad/s) must be >= "
                f"'yaw_rate_cmd_max_radps' ({hold.yaw_rate_cmd_max_radps:g} rad/s): the vehicle could not fly the VPC"
            )
        try:
            self.server = SitlMavlinkServer(
                self.vehicle,
                offboard_local_port=int(local["offboard_local_port"]),
                offboard_remote=("127.0.0.1", int(local["offboard_remote_port"])),
                gcs_remote=("127.0.0.1", gcs_remote_port) if gcs_remote_port > 0 else None,
                gcs_local_port=int(local["gcs_local_port"]),
                clock=lambda: 0.0,  # boot at sim time 0; every poll passes sim time explicitly
                autopilot=OffboardAutopilot(
                    com_of_loss_t_s=float(local["com_of_loss_t_s"]), landed=False, yaw_rate_max_radps=yaw_rate_max
                ),
                telemetry_rate_hz=float(local["telemetry_rate_hz"]),
                thrust_full_scale_n=float(local["thrust_full_scale_n"]),
                setpoint_senders=setpoint_senders,
                command_senders=command_senders,
                on_warning=logger(self).warning,
                offboard_signing=signing["offboard"],
                gcs_signing=signing["gcs"],
                parameters=sim_parameters(plant.cfg, float(local["thrust_full_scale_n"])),
            )
        except OSError as exc:
            raise NodeConfigError(f"{NODE_NAME}: cannot bind the MAVLink ports: {exc}") from exc
        except ParameterError as exc:  # a timestamp file that cannot be written or is in use
            raise NodeConfigError(f"{NODE_NAME}: {exc}") from exc

        # status names on the shared /diagnostics are fully qualified: resolve the names in this node's namespace
        self.wait_for_nodes = tuple(status_name(self.get_namespace(), n.strip())
                                    for n in str(local["wait_for_nodes"]).split(",") if n.strip())
        self._seen_nodes: set[str] = set()
        self._inputs_ready: dict[str, bool] = {}
        self._lock = threading.Lock()
        self.phase = Phase.WAITING_FOR_NODES if self.wait_for_nodes else Phase.PREROLL
        self.start_reason = ""
        self._unready_logged = False
        self.k = 0  # sim steps since sim time 0
        self.k_enc = 0  # encounter steps since the encounter start
        self.encounter_start_s: float | None = None
        self.frames = 0
        self.sizes = 0
        """Apparent sizes published on /camera/angular_size (one per frame)."""
        self.instants = 0
        """Instants published on /sim/own/pose, /sim/intruder/pose and /sim/range (one message each)."""
        self.overruns = 0
        self.max_lateness_s = 0.0
        self.range_track = MinRange()
        """Minimum range and its time over the encounter (core/outcome: the campaign's definition)."""
        self.range_m = math.nan
        self._offboard_since: float | None = None
        self._t_wall0 = time.monotonic()
        self._run_wall0: float | None = None
        self._run_sim0 = 0.0
        self._achieved_rtf = math.nan
        self._reported_rejections: dict[str, int] = {}

        self.clock_pub = self.create_publisher(Clock, topics.CLOCK.name, topics.qos_for(topics.CLOCK))
        self.bearing_pub = self.create_publisher(
            Vector3Stamped, topics.CAMERA_BEARING.name, topics.qos_for(topics.CAMERA_BEARING)
        )
        self.size_pub = self.create_publisher(
            JointState, topics.CAMERA_ANGULAR_SIZE.name, topics.qos_for(topics.CAMERA_ANGULAR_SIZE)
        )
        self.own_pub = self.create_publisher(PoseStamped, topics.TRUTH_OWN.name, topics.qos_for(topics.TRUTH_OWN))
        self.intruder_pub = self.create_publisher(
            PoseStamped, topics.TRUTH_INTRUDER.name, topics.qos_for(topics.TRUTH_INTRUDER)
        )
        self.range_pub = self.create_publisher(Float64, topics.TRUTH_RANGE.name, topics.qos_for(topics.TRUTH_RANGE))
        self.encounter_pub = self.create_publisher(String, topics.ENCOUNTER.name, topics.qos_for(topics.ENCOUNTER))
        self.create_subscription(
            DiagnosticArray, topics.DIAGNOSTICS.name, self._on_diagnostics, topics.qos_for(topics.DIAGNOSTICS)
        )
        self.health = NodeHealth(self, {}, period_s=float(local["diagnostics_period_s"]))
        self.loop_timing = self.health.time_loop(self.period_s)
        """Jitter of the paced ``/clock`` (wall time of each publish), the beat of every sim-time timer."""
        self.encounter_pub.publish(String(data=enc.to_json()))
        self.health.info(
            encounter_kind=enc.kind,
            encounter_seed=str(enc.seed),
            encounter_duration_s=repr(enc.duration_s),
            offboard_port=str(self.server.offboard_port),
            gcs_port=str(self.server.gcs_port or 0),
            offboard_signing="on" if signing["offboard"] is not None else "off",
            gcs_signing="on" if signing["gcs"] is not None and gcs_remote_port > 0 else "off",
            real_time_factor=repr(self.rtf),
            duration_s=repr(self.duration_s),
        )
        self._update_health()
        logger(self).info(
            f"encounter {enc.kind} seed {enc.seed}: t_cpa {enc.t_cpa_s:.2f} s, r0 {enc.r0_m:.2f} m, "
            f"duration {self.duration_s:g} s (0 = until stopped); real-time factor {self.rtf:g}; MAVLink offboard "
            f"127.0.0.1:{self.server.offboard_port} -> :{int(local['offboard_remote_port'])}, GCS "
            + (f"127.0.0.1:{self.server.gcs_port} -> :{gcs_remote_port}" if gcs_remote_port else "off")
        )
        for link, cfg in signing.items():
            if cfg is not None and (link == "offboard" or gcs_remote_port > 0):
                logger(self).info(
                    f"MAVLink 2 signing on the {link} link (link id {cfg.link_id}, timestamps in {cfg.timestamp_file}):"
                    " unsigned, badly signed and replayed frames are refused"
                )
        if self.wait_for_nodes:
            logger(self).info(f"holding sim time at 0 until these nodes report: {', '.join(self.wait_for_nodes)}")
        self.failed: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="quadrotor_sim-loop", daemon=True)
        self._thread.start()

    # --- time --------------------------------------------------------------------------------------

    @property
    def sim_time_s(self) -> float:
        """Current sim time, s."""
        return self.k * self._period_ns * 1e-9

    @property
    def encounter_time_s(self) -> float:
        """Encounter time (sim time since the encounter start), s; 0 before it starts."""
        return self.k_enc * self._period_ns * 1e-9

    def _server_now(self) -> float:
        """The MAVLink server's clock: sim time (its ``time_boot_ms`` rounds, so each instant is its exact ms)."""
        return self.sim_time_s

    # --- inputs ------------------------------------------------------------------------------------

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        with self._lock:
            for st in msg.status:
                name = str(st.name).lstrip("/")
                self._seen_nodes.add(name)
                ready = next((kv.value for kv in st.values if kv.key == "inputs_ready"), None)
                if ready is not None:
                    self._inputs_ready[name] = ready == "true"

    def unready_nodes(self) -> list[str]:
        """Nodes of ``wait_for_nodes`` whose last report says a required input never arrived (``inputs_ready``)."""
        with self._lock:
            return [n for n in self.wait_for_nodes if not self._inputs_ready.get(n, True)]

    def missing_nodes(self) -> list[str]:
        """Nodes of ``wait_for_nodes`` that have not reported on /diagnostics yet."""
        with self._lock:
            return [n for n in self.wait_for_nodes if n not in self._seen_nodes]

    # --- the loop ----------------------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as exc:  # report, unless this is just the context going away at shutdown
            if self._stop.is_set() or not self.context.ok():
                return
            self.failed = exc
            logger(self).error(f"simulation loop failed: {type(exc).__name__}: {exc}")
            self.health.info(phase="failed", error=f"{type(exc).__name__}: {exc}")
            self.health.publish()

    def _wait_sockets(self, timeout_s: float) -> bool:
        if timeout_s <= 0.0:
            return False
        readable, _, _ = select.select(self.server.sockets, [], [], timeout_s)
        return bool(readable)

    def _publish_clock(self, *, timed: bool = False) -> None:
        """Publish ``/clock`` = now; ``timed``: a paced step's clock, whose wall time the loop timing records."""
        msg = Clock()
        msg.clock = time_msg(self.sim_time_s)
        self.clock_pub.publish(msg)
        if timed:
            self.loop_timing.tick(self.sim_time_s, time.monotonic())

    def _hold(self, keep_holding: Callable[[], bool]) -> None:
        """Hold sim time: service the MAVLink link and re-publish /clock until ``keep_holding()`` is False."""
        next_clock = 0.0
        next_health = 0.0
        while not self._stop.is_set() and keep_holding():
            now_w = time.monotonic()
            if now_w >= next_clock:
                self._publish_clock()
                next_clock = now_w + _HOLD_REPUBLISH_S
            if now_w >= next_health:
                self._update_health()
                next_health = now_w + 0.25
            self._wait_sockets(min(_HOLD_REPUBLISH_S, max(0.0, next_clock - time.monotonic())))
            self.server.poll(self._server_now())

    def _loop(self) -> None:  # noqa: C901, PLR0915 (over the size limits: to be split)
        wall_step = self.period_s / self.rtf
        clock_delay = self.clock_delay_fraction * wall_step
        timeout = float(self.local["startup_timeout_s"])
        self.server.poll(self._server_now())
        if self.phase is Phase.WAITING_FOR_NODES:

            def waiting() -> bool:
                missing = self.missing_nodes()
                if not missing:
                    logger(self).info("all nodes reported: sim time starts")
                    return False
                if timeout > 0.0 and time.monotonic() - self._t_wall0 > timeout:
                    logger(self).warning(
                        f"start-up timeout ({timeout:g} s): still missing {', '.join(missing)}; "
                        "starting sim time anyway"
                    )
                    self.start_reason = f"timeout waiting for nodes ({', '.join(missing)})"
                    return False
                return True

            self._hold(waiting)
            self._set_phase(Phase.PREROLL)
        if self.phase is Phase.PREROLL and self._ready_to_start(timeout):
            self._start_encounter()
            self._publish_instant()
        next_step = time.monotonic()
        clock_due: float | None = time.monotonic() + clock_delay
        while not self._stop.is_set():
            if self.phase is Phase.FINISHED:
                if clock_due is not None:
                    self._publish_clock()
                self._hold(lambda: True)
                return
            # Between steps: take setpoints as they come, publish the pending /clock when due.
            while True:
                now_w = time.monotonic()
                if clock_due is not None and now_w >= clock_due:
                    self._publish_clock(timed=True)
                    clock_due = None
                left = next_step - now_w
                if left <= 0.0:
                    break
                wait = left if clock_due is None else min(left, clock_due - now_w)
                if self._wait_sockets(wait):
                    self.server.poll(self._server_now())
            if clock_due is not None:
                self._publish_clock(timed=True)
                clock_due = None
            self.server.poll(self._server_now())  # the last setpoints before the step
            self.max_lateness_s = max(self.max_lateness_s, time.monotonic() - next_step)
            if self.phase is Phase.RUNNING:
                self.vehicle.step(self.period_s)
                self.k_enc += 1
            self.k += 1
            step_at = next_step
            next_step += wall_step
            if time.monotonic() > next_step:  # already late for the next step: re-phase, do not burst
                self.overruns += 1
                next_step = step_at = time.monotonic()
            # The new instant: telemetry first (the server's streams), then the sim's own topics.
            self.server.poll(self._server_now())
            if self.phase is Phase.PREROLL and self._ready_to_start(timeout):
                self._start_encounter()
            if self.phase is Phase.RUNNING:
                self._publish_instant()
                if self.steps and self.k_enc >= self.steps:
                    self._finish()
            clock_due, held = clock_due_after_data(step_at, time.monotonic(), clock_delay)
            if held:
                self.health.count("clock_held_for_data")
            if self.k % max(1, round(0.25 / self.period_s)) == 0:
                self._update_health()

    @property
    def clock_delay_fraction(self) -> float:
        return float(self.local["clock_delay_fraction"])

    # --- phases ------------------------------------------------------------------------------------

    def _ready_to_start(self, timeout: float) -> bool:
        ap = self.server.autopilot
        t = self.sim_time_s
        if not bool(self.local["wait_for_offboard"]):
            self.start_reason = self.start_reason or "not waiting for offboard"
            return True
        if ap.mode == "OFFBOARD" and ap.armed:
            if self._offboard_since is None:
                self._offboard_since = t
                logger(self).info(f"autopilot armed in OFFBOARD at sim t={t:.3f} s")
            if t - self._offboard_since >= float(self.local["preroll_settle_s"]) - 1e-9:
                unready = self.unready_nodes()
                if unready and not (timeout > 0.0 and time.monotonic() - self._t_wall0 > timeout):
                    if not self._unready_logged:
                        self._unready_logged = True
                        logger(self).info(f"waiting for the inputs of {', '.join(unready)} (inputs_ready false)")
                    return False
                self.start_reason = self.start_reason or (
                    "armed in OFFBOARD" if not unready else f"timeout waiting for the inputs of {', '.join(unready)}"
                )
                return True
            return False
        self._offboard_since = None
        if timeout > 0.0 and time.monotonic() - self._t_wall0 > timeout:
            logger(self).warning(
                f"start-up timeout ({timeout:g} s): autopilot is {ap.mode}, "
                f"{'armed' if ap.armed else 'disarmed'}; starting the encounter anyway "
                "(the vehicle flies its own controller)"
            )
            self.start_reason = f"timeout waiting for offboard (mode {ap.mode}, armed {ap.armed})"
            return True
        return False

    def _start_encounter(self) -> None:
        self.encounter_start_s = self.sim_time_s
        self.k_enc = 0
        self._run_wall0 = time.monotonic()
        self._run_sim0 = self.sim_time_s
        self._set_phase(Phase.RUNNING)
        logger(self).info(f"encounter starts at sim t={self.encounter_start_s:.3f} s ({self.start_reason})")

    def _finish(self) -> None:
        self._update_health()  # freezes the achieved real-time factor of the run
        self._set_phase(Phase.FINISHED)
        logger(self).info(
            f"encounter finished at t={self.encounter_time_s:.3f} s: minimum range {self.min_range_m:.3f} m "
            f"at t={self.t_min_range_s:.3f} s"
            + (" (COLLISION)" if self.range_track.collided else " (no collision)")
        )

    def _set_phase(self, phase: Phase) -> None:
        self.phase = phase
        self._update_health()
        self.health.publish()

    # --- outputs -----------------------------------------------------------------------------------

    @property
    def min_range_m(self) -> float:
        """Minimum range of the encounter so far, m (inf before its first instant)."""
        return self.range_track.min_range_m

    @property
    def t_min_range_s(self) -> float:
        """Encounter time of :attr:`min_range_m`, s."""
        return self.range_track.t_min_range_s

    def _publish_instant(self) -> None:
        """Ground truth, range and (every T_i) the camera frame of the current instant."""
        t_enc = self.encounter_time_s
        stamp = time_msg(self.sim_time_s)
        s = self.vehicle.plant.state
        intr = self._intruder_p0 + self._intruder_v * t_enc
        rel = intr - s.position
        rng = float(np.linalg.norm(rel))
        self.range_track.add(t_enc, float(rel[0]), float(rel[1]), float(rel[2]))
        self.range_m = rng
        final = bool(self.steps) and self.k_enc >= self.steps
        if self.k_enc % self.camera.decimation == 0 and not final:
            b = self.camera.observe(s, intr)
            # the size first: feature_ingest pairs it with the bearing of the same stamp when that arrives
            self.size_pub.publish(angular_size_msg(self.sim_time_s, self.camera.observe_size(s, intr)))
            self.sizes += 1
            bm = Vector3Stamped()
            bm.header.stamp = stamp
            bm.header.frame_id = topics.CAMERA_FRAME
            bm.vector.x, bm.vector.y, bm.vector.z = float(b[0]), float(b[1]), float(b[2])
            self.bearing_pub.publish(bm)
            self.frames += 1
        own = PoseStamped()
        own.header.stamp = stamp
        own.header.frame_id = topics.WORLD_FRAME
        own.pose.position.x, own.pose.position.y, own.pose.position.z = (float(v) for v in s.position)
        q = quaternion_from_euler(s.roll, s.pitch, s.yaw)
        o = own.pose.orientation
        o.x, o.y, o.z, o.w = q
        self.own_pub.publish(own)
        im = PoseStamped()
        im.header.stamp = stamp
        im.header.frame_id = topics.WORLD_FRAME
        im.pose.position.x, im.pose.position.y, im.pose.position.z = (float(v) for v in intr)
        im.pose.orientation.w = 1.0
        self.intruder_pub.publish(im)
        self.range_pub.publish(Float64(data=rng))
        self.instants += 1

    def _update_link_health(self) -> None:
        """The server's rejection counters as ``rejected_<reason>`` (WARN when they grow), limits, peers."""
        counts = self.server.rejection_counts()
        clamped = counts.pop("yaw_rate_clamped", 0)
        for reason, n in counts.items():
            delta = n - self._reported_rejections.get(reason, 0)
            if delta > 0:
                self.health.count(f"rejected_{reason}", delta)
                self._reported_rejections[reason] = n
        st = self.server.stats

        def peer(addr: tuple[str, int] | None) -> str:
            return "" if addr is None else f"{addr[0]}:{addr[1]}"

        self.health.info(
            limited_yaw_rate=str(clamped),
            accepted_offboard=str(st.accepted.get("offboard", 0)),
            accepted_gcs=str(st.accepted.get("gcs", 0)),
            accepted_commands_offboard=str(st.accepted_commands.get("offboard", 0)),
            accepted_commands_gcs=str(st.accepted_commands.get("gcs", 0)),
            commands_accepted=str(st.commands_accepted),
            ignored_not_for_us=str(st.not_for_us),
            statustext_suppressed=str(st.statustext_suppressed),
            gcs_peer=peer(self.server.gcs_peer),
        )
        for link, counts in self.server.signing_counts().items():
            self.health.info(**{f"{link}_{key}": str(n) for key, n in counts.items()})

    def _update_health(self) -> None:
        ap = self.server.autopilot
        st = self.server.stats
        self._update_link_health()
        achieved = self._achieved_rtf
        if self._run_wall0 is not None and self.phase is Phase.RUNNING:
            wall = time.monotonic() - self._run_wall0
            if wall > 0.0:
                achieved = self._achieved_rtf = (self.sim_time_s - self._run_sim0) / wall
        start = self.encounter_start_s
        self.health.info(
            phase=self.phase.value,
            start_reason=self.start_reason,
            sim_time_s=f"{self.sim_time_s:.3f}",
            encounter_time_s=f"{self.encounter_time_s:.3f}",
            encounter_start_s="" if start is None else repr(start),
            mode=ap.mode,
            armed=str(ap.armed).lower(),
            failsafe=str(ap.failsafe).lower(),
            failsafe_at_s="" if ap.failsafe_t is None else repr(ap.failsafe_t),
            last_setpoint_s="" if ap.last_setpoint_t is None else repr(ap.last_setpoint_t),
            frames=str(self.frames),
            sizes=str(self.sizes),
            instants=str(self.instants),
            steps_offboard=str(self.vehicle.offboard_steps),
            steps_own_controller=str(self.vehicle.own_steps),
            setpoints_received=str(st.setpoints),
            setpoints_rejected=str(st.setpoints_rejected),
            overruns=str(self.overruns),
            max_step_lateness_ms=f"{1e3 * self.max_lateness_s:.2f}",
            achieved_real_time_factor=f"{achieved:.3f}",
            offboard_peer=""
            if self.server.offboard_peer is None
            else f"{self.server.offboard_peer[0]}:{self.server.offboard_peer[1]}",
            range_m=f"{self.range_m:.4f}",
            min_range_m=repr(self.min_range_m),
            t_min_range_s=repr(self.t_min_range_s),
            collision=str(self.range_track.collided).lower(),
            waiting_for=",".join(self.missing_nodes()) if self.phase is Phase.WAITING_FOR_NODES else "",
        )

    # --- lifetime ----------------------------------------------------------------------------------

    def destroy_node(self) -> None:
        """Stop the loop, close the MAVLink sockets, destroy the node."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        self.server.close()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    """``ros2 run spiral_avoid quadrotor_sim``."""
    return run_node(QuadrotorSimNode, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
