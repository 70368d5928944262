"""``resolution_supervisor``: J_psi* (eqs. 32-33) and the regular/avoidance/regular switch (34-36).

Subscribes ``/avoidance/reference`` (latched ``JointState``; its stamp is the time of k_d and
``psi_kd`` its third value: ``detect(k_d = round(stamp / T_s), psi_kd)`` at the first tick with
``k >= k_d``, so eq. (34) holds even if the reference arrives early), ``/vpc/output``
(``JointState`` [F, Omega, J_s*, psi_0..psi_N]) and ``/vehicle/velocity`` (``TwistStamped``,
NED, ``twist.linear.z`` = z_dot down positive, for regular control). A timer of period
``control_period_s`` on the node clock steps :class:`~spiral_avoid.core.supervisor.ResolutionSupervisor`
at ``k = round(now / T_s)`` (after running the callbacks of the input messages already queued,
with the velocity and heading stamped at or before ``t_k``, see :mod:`.input_history`): with the
newest VPC output stamped at or before ``t_k`` when it is fresh (stamp within
``vpc_output_max_age_s`` of ``t_k``) and not marked ``"fallback"``, otherwise without it, in which
case the core falls back to regular control for that step (mode kept).

Lock step with the VPC: the VPC node ticks on the same ``/clock`` update and needs a solve, so its
output for step ``k`` usually arrives after this node's timer of ``k`` fired. While avoiding, the
step therefore waits for the VPC output stamped ``t_k`` (velocity and heading are taken at the tick)
and runs the moment it arrives (or is found queued when a timer runs first), so the setpoint of step
``k`` uses the VPC output of step ``k``, as the in-process pipeline does, whatever order the two
timers fire in. If none arrives within ``vpc_output_wait_s`` of wall time (default half a control
period), or the next tick comes first, the step runs with the newest output stamped at or before
``t_k``, normally the previous step's (counted as ``vpc_output_waits_expired``);
``vpc_output_wait_s = 0`` never waits. Published for each step, stamped ``t_k``:

- ``/setpoint/active`` (``sensor_msgs/JointState``): ``name`` ``["thrust", "yaw_rate"]``,
  ``position`` [F (N), Omega (rad/s)], ``header.frame_id`` = ``"vpc"`` when the VPC command is
  active, ``"regular"`` when regular control (hold heading and altitude) is;
- ``/supervisor/j_psi`` (``std_msgs/Float64``): J_psi*, only while it is defined and finite
  (avoiding, with a fresh VPC output) since NaN never goes on the wire;
- ``/supervisor/mode`` (``std_msgs/String``, latched): ``regular`` | ``avoiding`` | ``resolved``, at
  start and on every change.

The VPC's Q (for L = max Q), thrust bounds and yaw-rate command bound are declared here too, with
the ``vpc_controller`` defaults, so one parameter file configures both; VPC commands are clamped to
those bounds (counted as ``clamped_vpc_commands``) before they become the active setpoint.

Guarded mode (``guard_*`` keys, beyond the paper, :mod:`spiral_avoid.core.guard`) runs in-process
only for now (campaign, demo, replay): the node declares its keys like every other of the section
but refuses ``guard_enabled: true`` at start-up (one line, exit status 2) instead of ignoring it.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Any

from geometry_msgs.msg import TwistStamped
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64, String

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.local_params import LOCAL_SCHEMA, SUPERVISOR_VPC_KEYS
from spiral_avoid.core.params import load_params
from spiral_avoid.core.supervisor import Mode, ResolutionSupervisor, SupervisorConfig, SupervisorOutput
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import NodeConfigError, declare_node_params, run_node
from spiral_avoid.nodes.conversions import (
    Attitude,
    InputSpec,
    NodeHealth,
    Reference,
    VPCOutput,
    age_ok,
    declare_local_params,
    joint_state,
    logger,
    now_s,
    parse_attitude,
    parse_reference,
    parse_velocity,
    parse_vpc_output,
)
from spiral_avoid.nodes.input_history import StampedHistory, take_pending

NODE_NAME = "resolution_supervisor"
LOCAL = LOCAL_SCHEMA[NODE_NAME]
SOURCE_VPC = "vpc"
SOURCE_REGULAR = "regular"


@dataclass(frozen=True)
class _Tick:
    """A control step: k, its time t_k (s) and the measurements taken at its tick (z_dot m/s, heading rad)."""

    k: int
    t: float
    z_dot: float
    psi: float | None


class ResolutionSupervisorNode(Node):
    """The resolution supervisor as a node; ``kwargs`` go to :class:`rclpy.node.Node`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.params = declare_node_params(self, NODE_NAME)
        if bool(self.params["guard_enabled"]):
            raise NodeConfigError(
                f"{NODE_NAME}: 'guard_enabled' true is not supported by the node graph yet (guarded mode runs "
                "in-process only: campaign, demo, replay); set it false"
            )
        self.period_s = float(self.params["control_period_s"])
        vpc_defaults = load_params()["vpc_controller"]
        local = declare_local_params(
            self,
            LOCAL,
            {
                **{key: vpc_defaults[key] for key in SUPERVISOR_VPC_KEYS},
                "vpc_output_max_age_s": 3.0 * self.period_s,
                "attitude_max_age_s": 0.1,
                "velocity_max_age_s": 0.1,
                "vpc_output_wait_s": 0.5 * self.period_s,
                "diagnostics_period_s": 1.0,
            },
        )
        self.vpc_params = {key: local[key] for key in SUPERVISOR_VPC_KEYS}
        if float(local["thrust_min_n"]) >= float(local["thrust_max_n"]):
            raise NodeConfigError(f"{NODE_NAME}: 'thrust_min_n' must be < 'thrust_max_n'")
        self.vpc_output_max_age_s = float(local["vpc_output_max_age_s"])
        self.velocity_max_age_s = float(local["velocity_max_age_s"])
        self.attitude_max_age_s = float(local["attitude_max_age_s"])
        self.vpc_output_wait_s = float(local["vpc_output_wait_s"])
        self.yaw_rate_cmd_max = float(local["yaw_rate_cmd_max_radps"])
        self.cfg = SupervisorConfig.from_params(self.params, self.vpc_params)
        self.supervisor = ResolutionSupervisor(self.cfg, dt=self.period_s)
        self.reference: Reference | None = None
        self.k_d: int | None = None  # from the reference; the supervisor is told at the first tick k >= k_d
        self.vpc_output_history: StampedHistory[VPCOutput] = StampedHistory()
        self.velocity_history: StampedHistory[tuple[float, float]] = StampedHistory()
        self.attitude_history: StampedHistory[Attitude] = StampedHistory()
        self.last_output: SupervisorOutput | None = None
        self.last_source = ""
        self._published_mode: Mode | None = None
        self._pending: _Tick | None = None
        """The step waiting for its VPC output (lock step), if any."""

        self.health = NodeHealth(
            self,
            {
                "velocity": InputSpec(self.velocity_max_age_s, required=True),
                "attitude": InputSpec(self.attitude_max_age_s, required=True),
                "vpc_output": InputSpec(self.vpc_output_max_age_s, required=False),
                "reference": InputSpec(math.inf, required=False),
            },
            period_s=float(local["diagnostics_period_s"]),
        )
        self.setpoint_pub = self.create_publisher(JointState, topics.SETPOINT.name, topics.qos_for(topics.SETPOINT))
        self.j_psi_pub = self.create_publisher(Float64, topics.J_PSI.name, topics.qos_for(topics.J_PSI))
        self.mode_pub = self.create_publisher(String, topics.MODE.name, topics.qos_for(topics.MODE))
        self.input_subscriptions = (
            self.create_subscription(
                JointState, topics.REFERENCE.name, self.on_reference, topics.qos_for(topics.REFERENCE)
            ),
            self.create_subscription(
                JointState, topics.VPC_OUTPUT.name, self.on_vpc_output, topics.qos_for(topics.VPC_OUTPUT)
            ),
            self.create_subscription(
                TwistStamped, topics.VELOCITY.name, self.on_velocity, topics.qos_for(topics.VELOCITY)
            ),
            self.create_subscription(Imu, topics.ATTITUDE.name, self.on_attitude, topics.qos_for(topics.ATTITUDE)),
        )
        self._publish_mode(self.supervisor.mode)
        self.timer = self.create_timer(self.period_s, self.on_tick)
        self.loop_timing = self.health.time_loop(self.period_s)
        # Re-armed by each waiting step and cancelled when it fires (wall clock): how long a step waits.
        self.wait_timer = self.create_timer(
            max(self.vpc_output_wait_s, 1e-3), self.on_wait_expired, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )
        self.wait_timer.cancel()

    # --- inputs ----------------------------------------------------------------------------------

    def on_reference(self, msg: JointState) -> None:
        """First detection: k_d from the reference stamp, psi_kd from its values."""
        try:
            ref = parse_reference(msg)
        except InvalidInputError as exc:
            self.health.reject("reference", str(exc))
            return
        self.health.seen("reference", ref.t)
        if self.reference is not None:
            if ref != self.reference:
                self.health.reject("second_reference", "a different reference after k_d is ignored")
            return
        self.reference = ref
        self.k_d = round(ref.t / self.period_s)
        self.health.info(k_d=str(self.k_d), psi_kd=repr(ref.psi_kd))
        logger(self).info(f"first detection: k_d={self.k_d} (t={ref.t:.3f} s), psi_kd={ref.psi_kd:.4f} rad")

    def on_vpc_output(self, msg: JointState) -> None:
        """Store the latest VPC output; run the step waiting for it, if this is its output."""
        out = self.health.accept("vpc_output", parse_vpc_output, msg, lambda v: v.t)
        if out is None:
            return
        self.vpc_output_history.add(out.t, out)
        pending = self._pending
        if pending is not None and round(out.t / self.period_s) == pending.k:
            self._run_pending()

    def on_attitude(self, msg: Imu) -> None:
        """Store the latest attitude (heading for regular control's heading hold)."""
        a = self.health.accept("attitude", parse_attitude, msg, lambda v: v.t)
        if a is not None:
            self.attitude_history.add(a.t, a)

    def on_velocity(self, msg: TwistStamped) -> None:
        """Store the latest vertical speed."""
        v = self.health.accept("velocity", parse_velocity, msg, lambda v: v[0])
        if v is not None:
            self.velocity_history.add(v[0], v)

    # --- supervision -----------------------------------------------------------------------------

    def on_tick(self) -> None:
        """One control period."""
        try:
            self._tick()
        except Exception as exc:  # the supervisor must survive anything
            if not self.context.ok():  # shutting down: rclpy raised while taking a queued input
                return
            self.health.drop("internal_error", f"supervisor tick failed: {type(exc).__name__}: {exc}")

    def on_wait_expired(self) -> None:
        """No VPC output for the waiting step in time: run it with what there is."""
        self.wait_timer.cancel()
        take_pending(self.input_subscriptions)  # its output may be queued behind this timer (runs it)
        if self._pending is not None:
            self.health.count("vpc_output_waits_expired")
            self._run_pending()

    def _run_pending(self) -> None:
        pending, self._pending = self._pending, None
        self.wait_timer.cancel()
        if pending is None:
            return
        try:
            self._step(pending)
        except Exception as exc:  # the supervisor must survive anything
            self.health.drop("internal_error", f"supervisor step failed: {type(exc).__name__}: {exc}")

    def _tick(self) -> None:
        now = now_s(self)
        k = round(now / self.period_s)
        # Inputs before control, also when this node fell behind; a queued VPC output of the waiting step
        # runs that step (on_vpc_output).
        take_pending(self.input_subscriptions)
        if self._pending is not None:  # the previous step is still waiting: it cannot wait any longer
            self.health.count("vpc_output_waits_expired")
            self._run_pending()
        sup = self.supervisor
        if sup.k_d is None and self.k_d is not None and self.reference is not None and k >= self.k_d:
            sup.detect(self.k_d, self.reference.psi_kd)  # eq. (34): regular control for k < k_d
        z_dot = math.nan
        vel = self.velocity_history.at(now)
        if vel is not None and age_ok(now, vel[0], self.velocity_max_age_s, max_ahead_s=self.period_s):
            z_dot = vel[1]
        else:
            self.health.drop("stale_velocity", f"velocity stale or missing at t={now:.3f} s: regular thrust = m g")
        psi: float | None = None
        att = self.attitude_history.at(now)
        if att is not None and age_ok(now, att.t, self.attitude_max_age_s, max_ahead_s=self.period_s):
            psi = wrap(att.yaw)
        else:
            self.health.drop("stale_attitude", f"attitude stale or missing at t={now:.3f} s: no heading hold")
        tick = _Tick(k, k * self.period_s, z_dot, psi)
        out = self.vpc_output_history.at(tick.t)
        has_own_output = out is not None and round(out.t / self.period_s) == k
        if sup.mode is Mode.AVOIDING and self.vpc_output_wait_s > 0.0 and not has_own_output:
            self._pending = tick
            self.wait_timer.reset()
            return
        self._step(tick)

    def _step(self, tick: _Tick) -> None:
        """Step the supervisor for ``tick`` with the newest VPC output stamped at or before ``t_k``; publish the
        setpoint of ``t_k``."""
        sup = self.supervisor
        k, now, z_dot, psi = tick.k, tick.t, tick.z_dot, tick.psi
        out = self.vpc_output_history.at(now)
        use_vpc = (
            sup.mode is Mode.AVOIDING
            and out is not None
            and not out.fallback
            and age_ok(now, out.t, self.vpc_output_max_age_s, max_ahead_s=self.period_s)
        )
        if use_vpc and out is not None:
            res = sup.step(
                k,
                z_dot,
                j_s=out.j_s,
                predicted_headings=out.headings,
                vpc_u=self._bounded(out.thrust, out.yaw_rate),
                vpc_ok=True,
                psi=psi,
            )
            source = SOURCE_VPC if res.mode is Mode.AVOIDING and not res.note else SOURCE_REGULAR
        else:
            if sup.mode is Mode.AVOIDING:
                why = "a fallback" if out is not None and out.fallback else "stale or missing"
                self.health.drop("stale_vpc_output", f"VPC output {why} at t={now:.3f} s: regular control")
            res = sup.step(k, z_dot, psi=psi)
            source = SOURCE_REGULAR
        if res.note:
            self.health.info(last_note=res.note)
        sp = joint_state(now, topics.SETPOINT_NAMES, (res.thrust_n, res.yaw_rate_cmd_radps), frame_id=source)
        self.setpoint_pub.publish(sp)
        self.loop_timing.tick(now, time.monotonic())
        self.health.count(f"setpoints_{source}")
        if math.isfinite(res.j_psi):
            self.j_psi_pub.publish(Float64(data=float(res.j_psi)))
        if res.switched:
            logger(self).info(
                f"resolved at k_s={sup.k_s} (t={now:.3f} s): J_psi*={res.j_psi:.4f} <= epsilon={self.cfg.epsilon}"
            )
            self.health.info(k_s=str(sup.k_s))
        if res.mode is not self._published_mode:
            self._publish_mode(res.mode)
        self.last_output, self.last_source = res, source

    def _bounded(self, thrust: float, yaw_rate: float) -> tuple[float, float]:
        f = min(self.cfg.thrust_max_n, max(self.cfg.thrust_min_n, thrust))
        w = min(self.yaw_rate_cmd_max, max(-self.yaw_rate_cmd_max, yaw_rate))
        if abs(f - thrust) > 1e-6 or abs(w - yaw_rate) > 1e-6:
            self.health.count("clamped_vpc_commands")
        return f, w

    def _publish_mode(self, mode: Mode) -> None:
        self.mode_pub.publish(String(data=mode.value))
        self._published_mode = mode
        self.health.info(mode=mode.value)
        logger(self).info(f"mode: {mode.value}")


def main(argv: list[str] | None = None) -> int:
    """``ros2 run spiral_avoid resolution_supervisor``."""
    return run_node(ResolutionSupervisorNode, argv=argv)


if __name__ == "__main__":
    sys.exit(main())
