"""``vpc_controller``: the spherical visual predictive controller at the control rate.

Subscribes ``/avoidance/reference`` (latched ``JointState`` [sigma*, gamma*, psi_kd]),
``/avoidance/features`` (``JointState`` [sigma, gamma] + rates), ``/vehicle/attitude``
(``sensor_msgs/Imu``: ZYX yaw -> psi, ``angular_velocity.z`` (FRD) -> omega) and
``/vehicle/velocity`` (``geometry_msgs/TwistStamped``, NED: ``twist.linear.z`` -> z_dot, down
positive). A timer of period ``control_period_s`` on the node clock (sim time with
``use_sim_time``) runs in its own mutually exclusive callback group, the subscriptions in another,
so under a multi-threaded executor input callbacks never wait for a solve.

Executor: ``main`` spins a *single-threaded* executor unless ``--multithreaded`` is given. Measured
in the full graph on the 2-core development VM (same encounter, 25 s): rclpy's
MultiThreadedExecutor lost 28-48 % of the 40 Hz ticks with CPython's default 5 ms switch interval
(GIL hand-offs between its threads took up to that long, and a sim-time timer that falls a period
behind skips it), so the supervisor flew regular control on 25-40 % of the avoidance steps, at
3-6x the CPU; the single-threaded executor lost none (median solve 0.4 ms, so nothing waits long
for it). Every node now runs with a 0.5 ms switch interval (:func:`~.common.run_node`);
``--multithreaded`` shortens it further to 0.2 ms, which recovered the ticks at about twice the
single-threaded CPU.

Each tick first runs the callbacks of the input messages already queued, then takes, of each input,
the newest sample stamped at or before the tick (as the in-process pipeline does, also when the node
fell behind; see :mod:`.input_history`). Once a reference exists and the features (within
``features_max_age_s`` of now), the attitude and the velocity (within ``state_max_age_s``) are
fresh, the features are predicted to
now (``sigma + sigma_dot dt`` clamped to [0, pi], ``gamma + gamma_dot dt`` wrapped), the state
``x = [z_dot, psi, omega, sigma, gamma]`` is formed and the VPC stepped. Published, stamped with
the tick's time:

- ``/vpc/output`` (``sensor_msgs/JointState``): ``name`` ``["thrust", "yaw_rate", "j_s", "psi_0",
  ..., "psi_N"]``, ``position`` [F (N), Omega (rad/s), J_s*, predicted headings psi_0..psi_N (rad)].
  ``header.frame_id`` is ``"fallback"`` when the command is the controller's bounded fallback (no
  solution this step) or the features' rate filter is not warmed up; consumers must not use it as a
  VPC command then. J_s* of a fallback is the paper cost (27)-(28) of the fallback roll-out, so the
  message never carries NaN.
- ``/vpc/solve_time`` (``std_msgs/Float64``): wall time of the VPC step, s.

Without a reference (before k_d) or with stale inputs nothing is published; the tick is counted
(``ticks_without_reference``, ``dropped_stale_*``) and logged (throttled). A degenerate solve (see
:mod:`spiral_avoid.core.vpc`: a state outside the model's envelope, slacks or a cost no sane plan
has) is a fallback like a failed one, counted as ``vpc_degenerate`` too.

Every input passes its gate first (:class:`~spiral_avoid.nodes.input_gate.InputGate`): a message whose
``header.frame_id`` is not the contract's (empty for reference and features, ``base_link_frd``
for attitude, ``odom_ned`` for velocity; REP-103 ``base_link`` and ``odom``/``map`` are converted) is
rejected (``rejected_<input>_frame``); beyond the topic's rate limit (5 Hz reference, 30 Hz features,
150 Hz attitude and velocity) messages are dropped
(``dropped_<input>_flood``) and the input paused, so a flood costs the 40 Hz loop a few messages
per tick at most.
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from collections import deque
from typing import Any

from geometry_msgs.msg import TwistStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.local_params import LOCAL_SCHEMA
from spiral_avoid.core.stage_records import Reference
from spiral_avoid.core.vpc_model import VPCConfig
from spiral_avoid.core.vpc_stage import VPCSkip, VPCStage, VPCStep
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import declare_node_params, run_node
from spiral_avoid.nodes.health import InputSpec, NodeHealth, logger
from spiral_avoid.nodes.input_gate import GatedCallbackGroup, gated_subscription
from spiral_avoid.nodes.input_history import take_pending
from spiral_avoid.nodes.messages import (
    parse_attitude,
    parse_features,
    parse_reference,
    parse_velocity,
    vpc_output_msg,
    vpc_output_names,
)
from spiral_avoid.nodes.node_params import declare_local_params
from spiral_avoid.nodes.stamps import now_s

NODE_NAME = "vpc_controller"
LOCAL = LOCAL_SCHEMA[NODE_NAME]
SOLVE_TIME_WINDOW = 400  # solves kept for the min/median/max in /diagnostics (10 s at 40 Hz)


class VPCControllerNode(Node):
    """The VPC stage as a node; ``kwargs`` go to :class:`rclpy.node.Node` (context, overrides)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.params = declare_node_params(self, NODE_NAME)
        image_period = float(self.params["image_period_s"])
        self.period_s = float(self.params["control_period_s"])
        local = declare_local_params(
            self,
            LOCAL,
            {
                "features_max_age_s": 2.0 * image_period,
                "state_max_age_s": 0.1,
                "diagnostics_period_s": 1.0,
            },
        )
        self.features_max_age_s = float(local["features_max_age_s"])
        self.state_max_age_s = float(local["state_max_age_s"])
        self.cfg = VPCConfig.from_params(self.params)
        # The stage's histories are written by the input group (or by a tick taking what is queued) and
        # read by the control group; the reference is a whole-object swap.
        self.stage = VPCStage(
            self.cfg,
            features_max_age_s=self.features_max_age_s,
            state_max_age_s=self.state_max_age_s,
            max_ahead_s=self.period_s,
        )
        self.vpc = self.stage.vpc
        self.feature_history = self.stage.features
        self.attitude_history = self.stage.attitude
        self.velocity_history = self.stage.velocity
        self.names = vpc_output_names(self.cfg.horizon)
        self.solve_times: deque[float] = deque(maxlen=SOLVE_TIME_WINDOW)

        self.control_group = MutuallyExclusiveCallbackGroup()  # type: ignore[no-untyped-call]
        self.input_group = GatedCallbackGroup()  # mutually exclusive; its gates pause a flooded input
        self.health = NodeHealth(
            self,
            {
                "attitude": InputSpec(self.state_max_age_s, required=True),
                "velocity": InputSpec(self.state_max_age_s, required=True),
                "features": InputSpec(self.features_max_age_s, required=False),
                "reference": InputSpec(math.inf, required=False),
            },
            period_s=float(local["diagnostics_period_s"]),
            callback_group=self.input_group,
        )
        self.out_pub = self.create_publisher(JointState, topics.VPC_OUTPUT.name, topics.qos_for(topics.VPC_OUTPUT))
        self.time_pub = self.create_publisher(
            Float64, topics.VPC_SOLVE_TIME.name, topics.qos_for(topics.VPC_SOLVE_TIME)
        )
        g, h = self.input_group, self.health
        self.input_subscriptions = (
            gated_subscription(self, h, g, "reference", topics.REFERENCE, JointState, self.on_reference),
            gated_subscription(self, h, g, "features", topics.FEATURES, JointState, self.on_features),
            gated_subscription(self, h, g, "attitude", topics.ATTITUDE, Imu, self.on_attitude),
            gated_subscription(self, h, g, "velocity", topics.VELOCITY, TwistStamped, self.on_velocity),
        )
        self.timer = self.create_timer(self.period_s, self.on_tick, callback_group=self.control_group)
        self.loop_timing = self.health.time_loop(self.period_s)

    # --- inputs ----------------------------------------------------------------------------------

    @property
    def reference(self) -> Reference | None:
        """The reference s* in force (None before k_d)."""
        return self.stage.reference

    def on_reference(self, msg: JointState) -> None:
        """Store the reference s* (a new one resets the controller's warm start)."""
        try:
            ref = parse_reference(msg)
        except InvalidInputError as exc:
            self.health.reject("reference", str(exc))
            return
        had = self.stage.reference
        if self.stage.set_reference(ref):
            if had is not None:
                logger(self).warning("reference changed: resetting the controller")
            logger(self).info(
                f"reference at t={ref.t:.3f} s: sigma*={math.degrees(ref.sigma_ref):.1f} deg, "
                f"gamma*={math.degrees(ref.gamma_ref):.1f} deg"
            )
        self.health.seen("reference", ref.t)

    def on_features(self, msg: JointState) -> None:
        """Store the features by their frame's stamp."""
        self.health.store("features", parse_features, msg, self.feature_history)

    def on_attitude(self, msg: Imu) -> None:
        """Store the attitude (heading and yaw rate) by stamp."""
        if self.health.store("attitude", parse_attitude, msg, self.attitude_history) is not None:
            self.health.count("attitudes_received")

    def on_velocity(self, msg: TwistStamped) -> None:
        """Store the vertical speed by stamp."""
        self.health.store("velocity", parse_velocity, msg, self.velocity_history)

    # --- control ---------------------------------------------------------------------------------

    def on_tick(self) -> None:
        """One control period."""
        try:
            now = now_s(self)
            self.loop_timing.tick(now, time.monotonic())
            self._tick(now)
        except Exception as exc:  # the control loop must survive anything
            if not self.context.ok():  # shutting down: rclpy raised while taking a queued input
                return
            self.health.drop("internal_error", f"control tick failed: {type(exc).__name__}: {exc}")

    def _tick(self, now: float) -> None:
        take_pending(self.input_subscriptions)  # inputs before control, also when this node fell behind
        step = self.stage.step(now)
        if isinstance(step, VPCSkip):
            if step.expected:
                self.health.note(step.counter, step.message)
            else:
                self.health.drop(step.counter, step.message)
            return
        self._publish(step)

    def _publish(self, step: VPCStep) -> None:
        res, out = step.result, step.output
        if res.fallback:
            self.health.count("vpc_fallbacks")
            if step.degenerate:
                self.health.count("vpc_degenerate")
            self.health.info(last_fallback_reason=res.reason)
        elif out.fallback:
            self.health.count("features_not_ready")
        try:
            msg = vpc_output_msg(out)
        except InvalidInputError as exc:
            self.health.drop("nonfinite_output", f"VPC output not published: {exc}")
            return
        self.out_pub.publish(msg)
        self.time_pub.publish(Float64(data=float(res.stats.wall_time_s)))
        self.health.count("outputs_published")
        self.solve_times.append(res.stats.wall_time_s)
        st = self.solve_times
        self.health.info(
            solve_time_ms_min=f"{1e3 * min(st):.3f}",
            solve_time_ms_median=f"{1e3 * statistics.median(st):.3f}",
            solve_time_ms_max=f"{1e3 * max(st):.3f}",
        )


MULTITHREADED_FLAG = "--multithreaded"
MULTITHREADED_SWITCH_INTERVAL_S = 2e-4


def main(argv: list[str] | None = None) -> int:
    """``ros2 run spiral_avoid vpc_controller [--multithreaded] [--ros-args ...]``."""
    args = list(sys.argv if argv is None else argv)
    ros_at = args.index("--ros-args") if "--ros-args" in args else len(args)
    multithreaded = MULTITHREADED_FLAG in args[:ros_at]
    if multithreaded:
        args.remove(MULTITHREADED_FLAG)
        sys.setswitchinterval(MULTITHREADED_SWITCH_INTERVAL_S)
    return run_node(VPCControllerNode, multithreaded=multithreaded, argv=args)


if __name__ == "__main__":
    sys.exit(main())
