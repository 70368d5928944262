"""Record an in-process flight (:func:`spiral_avoid.sim.closed_loop.fly`) as a rosbag2 MCAP bag.

The bag looks like one recorded from the node graph: the same topics, types, QoS and stamps. Time
base: sim time, the flight starts at t = 0; every message's MCAP log time equals its header stamp
(the instant the value belongs to), so ``ros2 bag play --clock`` replays it in sim time. Per
control step ``k`` (t = k T_s): ``/clock``, ``/vehicle/attitude`` (Imu, quaternion of the ZYX
Euler angles, body yaw rate), ``/vehicle/velocity`` (NED), ``/vehicle/pose``, the supervisor's
``/setpoint/active`` and ``/supervisor/j_psi`` (when defined), ground truth ``/sim/own/pose``,
``/sim/intruder/pose`` and ``/sim/range``. Per camera frame: ``/camera/angular_size`` (when the
camera reports sizes), ``/camera/bearing`` and ``/avoidance/features``. At ``k_d``:
``/avoidance/reference`` and ``/avoidance/decision``; at start and on every change:
``/supervisor/mode``; at t = 0: ``/sim/encounter`` (the encounter JSON, when given).
``/vpc/output`` is not written (the in-process pipeline does not expose the predicted headings).

Usage: ``python -m spiral_avoid.bags.flight --encounter collision --seed 3 --out DIR``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from spiral_avoid.bags.contract import BY_NAME, contract_qos
from spiral_avoid.bags.records import write_encounter_record
from spiral_avoid.bags.writer import BagWriteError, BagWriter
from spiral_avoid.core.pipeline import AvoidancePipeline, ControlRecord
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.supervisor import Mode
from spiral_avoid.nodes import topics
from spiral_avoid.sim.closed_loop import Camera, FlightLog, PlantLike, fly
from spiral_avoid.sim.encounters import Encounter

FLIGHT_CHUNK_SIZE = 64 * 1024
"""Chunk size of flight bags: small chunks lose little to a truncation."""
RECORDED_TOPICS = (
    topics.CLOCK, topics.ATTITUDE, topics.VELOCITY, topics.POSE, topics.CAMERA_ANGULAR_SIZE, topics.CAMERA_BEARING,
    topics.FEATURES,
    topics.REFERENCE, topics.DECISION, topics.MODE, topics.J_PSI, topics.SUPERVISOR_STATE, topics.SETPOINT,
    topics.TRUTH_OWN,
    topics.TRUTH_INTRUDER, topics.TRUTH_RANGE, topics.ENCOUNTER,
)


def _ns(t: float) -> int:
    return max(0, round(t * 1e9))


class _Messages:
    """Builds the graph's messages (rclpy classes imported lazily)."""

    def __init__(self) -> None:
        from builtin_interfaces.msg import Time
        from diagnostic_msgs.msg import DiagnosticStatus
        from geometry_msgs.msg import PoseStamped, TwistStamped, Vector3Stamped
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import Imu
        from std_msgs.msg import Float64, String

        self.Time, self.DiagnosticStatus = Time, DiagnosticStatus
        self.PoseStamped, self.TwistStamped, self.Vector3Stamped = PoseStamped, TwistStamped, Vector3Stamped
        self.Clock, self.Imu, self.Float64, self.String = Clock, Imu, Float64, String

    def stamp(self, t: float) -> Any:
        ns = _ns(t)
        return self.Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def pose(self, t: float, p: NDArray[np.float64], q: tuple[float, float, float, float], frame: str) -> Any:
        m = self.PoseStamped()
        m.header.stamp, m.header.frame_id = self.stamp(t), frame
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(v) for v in p)
        m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = q
        return m


class RecordingPipeline:
    """Wraps an :class:`AvoidancePipeline`: passes every call through and writes the bag."""

    def __init__(self, inner: AvoidancePipeline, plant: PlantLike, writer: BagWriter, *,
                 intruder_p0: NDArray[np.float64], intruder_v: NDArray[np.float64],
                 encounter: Encounter | None) -> None:
        from spiral_avoid.core.geometry import quaternion_from_euler

        self.inner = inner
        self.plant = plant
        self.w = writer
        self.m = _Messages()
        self.q_from_euler = quaternion_from_euler
        self.p0 = np.asarray(intruder_p0, dtype=float)
        self.vt = np.asarray(intruder_v, dtype=float)
        self.mode: Mode | None = None
        self._state_ns: int | None = None
        self.decided = False
        self.encounter = encounter
        for topic in RECORDED_TOPICS:
            writer.add_topic(topic.root_name, topic.type_name, offered_qos=contract_qos(topic))
        if encounter is not None:
            writer.write_msg(topics.ENCOUNTER.root_name, self.m.String(data=encounter.to_json()), 0)
            write_encounter_record(writer, encounter, 0, offered_qos=contract_qos(topics.ENCOUNTER))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _emit_state(self, t: float) -> None:
        """Clock, telemetry and ground truth of instant ``t`` (once per instant, before its camera frame)."""
        ns = _ns(t)
        if self._state_ns == ns:
            return
        self._state_ns = ns
        s = self.plant.state
        w, m = self.w, self.m
        w.write_msg(topics.CLOCK.root_name, m.Clock(clock=m.stamp(t)), ns)
        q = self.q_from_euler(float(s.roll), float(s.pitch), float(s.yaw))
        imu = m.Imu()
        imu.header.stamp, imu.header.frame_id = m.stamp(t), topics.BODY_FRAME
        imu.orientation.x, imu.orientation.y, imu.orientation.z, imu.orientation.w = q
        imu.angular_velocity.z = float(s.yaw_rate)
        w.write_msg(topics.ATTITUDE.root_name, imu, ns)
        vel = m.TwistStamped()
        vel.header.stamp, vel.header.frame_id = m.stamp(t), topics.WORLD_FRAME
        vel.twist.linear.x, vel.twist.linear.y, vel.twist.linear.z = (float(v) for v in s.velocity)
        vel.twist.angular.z = float(s.yaw_rate)
        w.write_msg(topics.VELOCITY.root_name, vel, ns)
        w.write_msg(topics.POSE.root_name, m.pose(t, s.position, q, topics.WORLD_FRAME), ns)
        intr = self.p0 + self.vt * t
        w.write_msg(topics.TRUTH_OWN.root_name, m.pose(t, s.position, q, topics.WORLD_FRAME), ns)
        w.write_msg(topics.TRUTH_INTRUDER.root_name, m.pose(t, intr, (0.0, 0.0, 0.0, 1.0), topics.WORLD_FRAME), ns)
        w.write_msg(topics.TRUTH_RANGE.root_name, m.Float64(data=float(np.linalg.norm(intr - s.position))), ns)

    def on_frame(self, t: float, bearing_cam: Any, roll: float, pitch: float, *,
                 overtaking: bool | None = False, angular_size_rad: float | None = None,
                 own_velocity_ned: Any = None) -> FeatureEstimate | None:
        from spiral_avoid.nodes.messages import angular_size_msg, features_msg_from_estimate

        self._emit_state(t)
        if angular_size_rad is not None and math.isfinite(angular_size_rad):  # before its bearing, as the sim
            self.w.write_msg(topics.CAMERA_ANGULAR_SIZE.root_name, angular_size_msg(t, float(angular_size_rad)), _ns(t))
        b = np.asarray(bearing_cam, dtype=float).reshape(-1)
        msg = self.m.Vector3Stamped()
        msg.header.stamp, msg.header.frame_id = self.m.stamp(t), topics.CAMERA_FRAME
        msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in b)
        self.w.write_msg(topics.CAMERA_BEARING.root_name, msg, _ns(t))
        est = self.inner.on_frame(t, bearing_cam, roll, pitch, overtaking=overtaking,
                                  angular_size_rad=angular_size_rad, own_velocity_ned=own_velocity_ned)
        if est is not None:  # exactly what feature_ingest publishes (decision rates, rate std, size included)
            msg = features_msg_from_estimate(est, self.inner.size_estimate(t))
            self.w.write_msg(topics.FEATURES.root_name, msg, _ns(t))
        return est

    def control_step(self, k: int, t: float, z_dot: float, psi: float, omega: float) -> ControlRecord:
        from spiral_avoid.nodes.avoidance_decision import decision_status
        from spiral_avoid.nodes.messages import joint_state, supervisor_state_msg

        self._emit_state(t)
        ns = _ns(t)
        w, m = self.w, self.m
        rec = self.inner.control_step(k, t, z_dot, psi, omega)

        d = self.inner.decision
        if d is not None and not self.decided:
            self.decided = True
            psi_kd = float(self.inner.supervisor.psi_kd or 0.0)
            ref = joint_state(t, topics.REFERENCE_NAMES, (d.sigma_ref, d.gamma_ref, psi_kd))
            w.write_msg(topics.REFERENCE.root_name, ref, ns)
            st = decision_status(d, psi_kd=psi_kd, k_d_s=t, overtaking=bool(self.inner.overtaking_used),
                                 source=self.inner.overtaking_source, cue=self.inner.image_cue)
            w.write_msg(topics.DECISION.root_name, st, ns)
        if rec.mode is not self.mode:
            self.mode = rec.mode
            w.write_msg(topics.MODE.root_name, m.String(data=rec.mode.value), ns)
        w.write_msg(topics.SETPOINT.root_name,
                    joint_state(t, topics.SETPOINT_NAMES, (rec.thrust_n, rec.yaw_rate_cmd_radps), frame_id=rec.source),
                    ns)
        if math.isfinite(rec.j_psi):
            w.write_msg(topics.J_PSI.root_name, m.Float64(data=float(rec.j_psi)), ns)
        w.write_msg(topics.SUPERVISOR_STATE.root_name, supervisor_state_msg(t, rec.k, rec.mode, rec.j_psi), ns)
        return rec


def record_flight(
    out: str | Path,
    plant: PlantLike,
    camera: Camera,
    pipeline: AvoidancePipeline,
    *,
    intruder_p0: NDArray[np.float64],
    intruder_v: NDArray[np.float64],
    duration_s: float,
    image_period_s: float,
    overtaking: Callable[[Any, NDArray[np.float64]], bool] | None = None,
    size_camera: Callable[[Any, NDArray[np.float64]], float] | None = None,
    encounter: Encounter | None = None,
    record: bool = True,
) -> FlightLog:
    """:func:`~spiral_avoid.sim.closed_loop.fly` that also writes the bag directory ``out`` (must not exist)."""
    custom: dict[str, str] = {"spiral_avoid.source": "in-process flight (spiral_avoid.bags.flight)"}
    meta: dict[str, dict[str, str]] = {}
    if encounter is not None:
        custom.update({"encounter.kind": encounter.kind, "encounter.seed": str(encounter.seed),
                       "encounter.json": encounter.to_json()})
        meta["spiral_avoid.encounter"] = {"json": encounter.to_json()}
    writer = BagWriter(out, custom_data=custom, metadata=meta, flush_period_s=math.inf, chunk_size=FLIGHT_CHUNK_SIZE)
    try:
        rp = RecordingPipeline(pipeline, plant, writer, intruder_p0=intruder_p0, intruder_v=intruder_v,
                               encounter=encounter)
        log = fly(plant, camera, cast(AvoidancePipeline, rp), intruder_p0=intruder_p0, intruder_v=intruder_v,
                  duration_s=duration_s, image_period_s=image_period_s, overtaking=overtaking,
                  size_camera=size_camera, record=record)
    except BaseException:
        writer.close()
        raise
    writer.close()
    return log


def record_encounter(enc: Encounter, out: str | Path, *, runner: Any = None, avoidance: bool = True,
                     duration_s: float | None = None) -> FlightLog:
    """Fly ``enc`` exactly as :meth:`EncounterRunner.fly` does and record it to ``out``.

    ``duration_s`` cuts the flight short (default: the encounter's own duration).
    """
    from spiral_avoid.campaign.encounter_run import EncounterRunner, overtaking_flag
    from spiral_avoid.sim.camera import SphericalCamera
    from spiral_avoid.sim.encounters import camera_rng, plant_rng, size_rng
    from spiral_avoid.sim.plant import QuadrotorPlant

    r = runner if runner is not None else EncounterRunner()
    plant = QuadrotorPlant(r.plant_cfg, plant_rng(enc), position_ned=enc.own_position_ned,
                           yaw_rad=enc.own_heading_rad, speed_mps=enc.own_speed_mps)
    camera = SphericalCamera(r.camera_cfg, camera_rng(enc), size_rng(enc))
    pipeline = AvoidancePipeline(r.params, avoidance=avoidance, vpc=r.vpc, overtaking_cue=r.overtaking_cue)
    vt = np.asarray(enc.intruder_velocity_ned, dtype=float)
    return record_flight(
        out, plant, camera.observe, pipeline,
        intruder_p0=np.asarray(enc.intruder_position_ned, dtype=float), intruder_v=vt,
        duration_s=enc.duration_s if duration_s is None else float(duration_s),
        image_period_s=r.camera_cfg.image_period_s,
        overtaking=lambda s, p: overtaking_flag(s, p, vt), size_camera=camera.observe_size, encounter=enc,
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m spiral_avoid.bags.flight``: record one seeded encounter flown in-process."""
    from spiral_avoid.core.errors import SpiralAvoidError
    from spiral_avoid.core.params import load_params
    from spiral_avoid.sim.encounters import KINDS, EncounterConfig, generate_encounter

    ap = argparse.ArgumentParser(prog="python -m spiral_avoid.bags.flight", description=__doc__.splitlines()[0])
    ap.add_argument("--encounter", choices=KINDS, default="collision")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", required=True, help="bag directory to create")
    ap.add_argument("--duration", type=float, default=None, help="s of encounter time to fly (default: all)")
    ap.add_argument("--json", action="store_true", help="print the outcome as one JSON object")
    args = ap.parse_args(argv)
    try:
        cfg = EncounterConfig.from_params(load_params()["quadrotor_sim"])
        enc = generate_encounter(args.encounter, args.seed, cfg)
        log = record_encounter(enc, args.out, duration_s=args.duration)
    except (SpiralAvoidError, OSError, BagWriteError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    d = log.decision
    summary = {"bag": str(args.out), "k_d": log.k_d, "k_s": log.k_s, "k_d_s": log.k_d_s, "k_s_s": log.k_s_s,
               "decision": d.branch if d else None, "min_range_m": log.min_range_m}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"recorded encounter {enc.kind} seed {enc.seed} to {args.out}: decision "
              f"{summary['decision'] or 'none'}, k_d={log.k_d}, k_s={log.k_s}, min range {log.min_range_m:.3f} m")
        print(f"replay it with: spiral-avoid-replay {args.out}   (python -m spiral_avoid.bags.replay {args.out})")
    return 0


assert all(t.root_name in BY_NAME for t in RECORDED_TOPICS)

if __name__ == "__main__":
    sys.exit(main())
