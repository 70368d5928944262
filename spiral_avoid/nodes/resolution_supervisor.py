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
``vpc_output_max_age_s`` of ``t_k``, default 2.5 control periods) and not marked ``"fallback"``,
otherwise without it, in which case the core falls back to regular control for that step (mode kept).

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
  start and on every change;
- ``/supervisor/state`` (``sensor_msgs/JointState``): the step's stamped state, ``frame_id`` the mode,
  ``position`` [k, J_psi*] (the J_psi* entry only while finite), so a consumer puts mode and J_psi* on
  their step without pairing unstamped messages by arrival.

Fail-operational (issue 11). A dead or hung avoidance node (``watched_nodes``: feature_ingest,
avoidance_decision, vpc_controller) is detected two ways:

- its output stops: a VPC output older than ``vpc_output_max_age_s`` (2.5 periods) is not flown, so
  with a killed or stopped ``vpc_controller`` the step 3 control periods after its last output at
  the latest (sim time) is regular control;
- its heartbeat stops: every node publishes ``/diagnostics`` on the wall clock (``diagnostics_period_s``),
  which this node watches. A watched node that has reported and then stays silent for more than
  ``heartbeat_timeout_s`` of wall time is *lost* (checked every :data:`LIVENESS_CHECK_S` and at each
  tick); a node that never reported is not (start-up). The launcher sets the watched nodes' period to
  0.1 s and this timeout to 0.4 s, so a loss is detected within 0.5 s of the node's last report; the
  default, 3.5 s, suits the nodes' own 1 s default period (``ros2 run``, graph replay). ``/diagnostics``
  is shared by every vehicle of the domain: a watched name is resolved in this node's namespace and
  matched against the status names (fully qualified, :func:`~spiral_avoid.nodes.naming.status_name`),
  so under ``/uav1`` only ``uav1/feature_ingest`` is ``feature_ingest``'s heartbeat.

While a watched node is lost and the mode is ``avoiding``, steps do not wait for VPC outputs and fly
regular control holding the altitude and heading of the moment of the loss (the core's per-step
fallback for a late output holds neither), until the node reports again. ``/diagnostics`` says what
died and what took over: ``lost_nodes`` (comma list, '' = none), ``lost_<node>_at_s`` /
``recovered_<node>_at_s`` (node-clock time of detection / of its first report again),
``heartbeat_age_<node>_s`` (wall s), counters ``node_losses`` and ``node_recoveries``, ``dropped_lost_<node>``
(losses of that node) and ``dropped_node_lost`` (ticks with a node lost: WARN while it lasts), and for the
latest stretch of regular control in ``avoiding`` mode ``regular_fallback_since_s`` (t_k of its first
regular setpoint), ``regular_fallback_until_s`` ('' while it lasts), ``regular_fallback_reason`` (and the
counter ``regular_fallbacks`` of such stretches); ``last_vpc_output_s``: the stamp of the newest VPC
output. A loss is reported at once (an extra ``/diagnostics`` report), not only at the next period.
If this node itself dies, ``mavlink_bridge`` stops streaming its (then stale) setpoint and the
autopilot fails safe (PX4's offboard-loss failsafe).

The VPC's Q (for L = max Q), thrust bounds and yaw-rate command bound are declared here too, with
the ``vpc_controller`` defaults, so one parameter file configures both. A VPC command outside those
bounds is never flown: that step is regular control (``dropped_vpc_command_out_of_bounds``, a throttled
warning), the rule of the in-process runs too (the launcher refuses a file whose supervisor and VPC sections
disagree on them); the step itself is :class:`~spiral_avoid.core.supervisor_stage.SupervisorStage`'s.

Guarded mode (``guard_*`` keys, beyond the paper, :mod:`spiral_avoid.core.guard`) runs in-process
only for now (campaign, demo, replay): the node declares its keys like every other of the section
but refuses ``guard_enabled: true`` at start-up (one line, exit status 2) instead of ignoring it.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64, String

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.history import StampedHistory
from spiral_avoid.core.local_params import LOCAL_SCHEMA, SUPERVISOR_VPC_KEYS
from spiral_avoid.core.params import load_params
from spiral_avoid.core.stage_records import Attitude, Reference, SupervisorState, Velocity
from spiral_avoid.core.supervisor import (
    OUT_OF_BOUNDS_NOTE,
    SOURCE_REGULAR,
    Mode,
    RegularController,
    SupervisorConfig,
)
from spiral_avoid.core.supervisor_stage import SupervisorStage
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.common import NodeConfigError, declare_node_params, run_node
from spiral_avoid.nodes.health import InputSpec, NodeHealth, logger
from spiral_avoid.nodes.input_gate import GatedCallbackGroup, gated_subscription
from spiral_avoid.nodes.input_history import take_pending
from spiral_avoid.nodes.messages import (
    joint_state,
    parse_attitude,
    parse_reference,
    parse_velocity,
    parse_vpc_output,
    supervisor_state_msg,
)
from spiral_avoid.nodes.naming import status_name
from spiral_avoid.nodes.node_params import declare_local_params
from spiral_avoid.nodes.stamps import age_ok, now_s

NODE_NAME = "resolution_supervisor"
LOCAL = LOCAL_SCHEMA[NODE_NAME]
WATCHED_NODES = ("feature_ingest", "avoidance_decision", "vpc_controller")
"""The avoidance nodes whose loss makes this node fly regular control (default ``watched_nodes``)."""
DEFAULT_HEARTBEAT_TIMEOUT_S = 3.5
"""Default ``heartbeat_timeout_s`` (wall s): 3.5 of the nodes' default 1 s ``/diagnostics`` periods."""
DIAGNOSTICS_DEPTH = 100
"""Queue depth of the ``/diagnostics`` subscription (shared by every graph of the domain)."""
LIVENESS_CHECK_S = 0.05
"""Wall period (s) of the heartbeat check between ticks (so a loss is seen while sim time is slow too)."""


class NodeLiveness:
    """Which watched nodes stopped reporting; each report is a heartbeat at a wall time (s, monotonic).

    A node is lost once it has reported and then stayed silent for more than ``timeout_s``
    (``timeout_s`` <= 0: never); it is back at its next report. A node that never reported is not lost.
    """

    def __init__(self, names: Iterable[str], timeout_s: float) -> None:
        self.names = tuple(names)
        self.timeout_s = float(timeout_s)
        self._last: dict[str, float] = {}
        self._lost: set[str] = set()

    @property
    def enabled(self) -> bool:
        return bool(self.names) and self.timeout_s > 0.0

    def beat(self, name: str, wall_s: float) -> bool:
        """Record a report of ``name`` at ``wall_s``; True when it was lost until now (a recovery)."""
        if name not in self.names:
            return False
        self._last[name] = wall_s
        if name in self._lost:
            self._lost.discard(name)
            return True
        return False

    def check(self, wall_s: float) -> list[str]:
        """The nodes that became lost at ``wall_s`` (each once per loss)."""
        if not self.enabled:
            return []
        new = [n for n, t in self._last.items() if n not in self._lost and wall_s - t > self.timeout_s]
        self._lost.update(new)
        return new

    def lost(self) -> list[str]:
        """The nodes lost now, in ``names`` order."""
        return [n for n in self.names if n in self._lost]

    def age(self, name: str, wall_s: float) -> float | None:
        """Wall seconds since the last report of ``name`` (None if it never reported)."""
        t = self._last.get(name)
        return None if t is None else wall_s - t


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
                "vpc_output_max_age_s": 2.5 * self.period_s,
                "attitude_max_age_s": 0.1,
                "velocity_max_age_s": 0.1,
                "vpc_output_wait_s": 0.5 * self.period_s,
                "diagnostics_period_s": 1.0,
                "heartbeat_timeout_s": DEFAULT_HEARTBEAT_TIMEOUT_S,
                "watched_nodes": ",".join(WATCHED_NODES),
            },
        )
        self.vpc_params = {key: local[key] for key in SUPERVISOR_VPC_KEYS}
        if float(local["thrust_min_n"]) >= float(local["thrust_max_n"]):
            raise NodeConfigError(f"{NODE_NAME}: 'thrust_min_n' must be < 'thrust_max_n'")
        self.vpc_output_max_age_s = float(local["vpc_output_max_age_s"])
        self.velocity_max_age_s = float(local["velocity_max_age_s"])
        self.attitude_max_age_s = float(local["attitude_max_age_s"])
        self.vpc_output_wait_s = float(local["vpc_output_wait_s"])
        given = [n.strip() for n in str(local["watched_nodes"]).split(",") if n.strip()]
        watched = [n.lstrip("/") for n in given]
        self.liveness = NodeLiveness(watched, float(local["heartbeat_timeout_s"]))
        self._watched_by_status = {status_name(self.get_namespace(), g): w for g, w in zip(given, watched, strict=True)}
        """Watched node per ``/diagnostics`` status name: resolved in this node's namespace, since the topic
        is shared by every vehicle of the domain (``uav1/feature_ingest`` is not ``uav2/feature_ingest``)."""
        self._lost_regular: RegularController | None = None
        """Regular control while a watched node is lost in ``avoiding`` mode (altitude and heading of the loss)."""
        self._fallback_since: float | None = None
        """t_k of the first regular setpoint of the current stretch of regular control in ``avoiding`` mode."""
        self.cfg = SupervisorConfig.from_params(self.params, self.vpc_params)
        self.stage = SupervisorStage(
            self.cfg, dt=self.period_s, output_max_age_s=self.vpc_output_max_age_s, max_ahead_s=self.period_s
        )
        self.supervisor = self.stage.supervisor
        self.reference: Reference | None = None
        self.k_d: int | None = None  # from the reference; the supervisor is told at the first tick k >= k_d
        self.vpc_output_history = self.stage.outputs
        self.velocity_history: StampedHistory[Velocity] = StampedHistory()
        self.attitude_history: StampedHistory[Attitude] = StampedHistory()
        self.last_output: SupervisorState | None = None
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
        self.state_pub = self.create_publisher(
            JointState, topics.SUPERVISOR_STATE.name, topics.qos_for(topics.SUPERVISOR_STATE)
        )
        # Every input behind a gate (frame_id, rate limit; nodes/input_gate.py): a flood of any of them
        # is cut to its bucket and paused, so it cannot starve the 40 Hz tick.
        h, g = self.health, GatedCallbackGroup()
        self.input_group = g
        self.input_subscriptions = (
            gated_subscription(self, h, g, "reference", topics.REFERENCE, JointState, self.on_reference),
            gated_subscription(self, h, g, "vpc_output", topics.VPC_OUTPUT, JointState, self.on_vpc_output),
            gated_subscription(self, h, g, "velocity", topics.VELOCITY, TwistStamped, self.on_velocity),
            gated_subscription(self, h, g, "attitude", topics.ATTITUDE, Imu, self.on_attitude),
        )
        self.health.info(lost_nodes="", regular_fallback_since_s="", regular_fallback_until_s="",
                         regular_fallback_reason="", heartbeat_timeout_s=f"{self.liveness.timeout_s:g}",
                         watched_nodes=",".join(self.liveness.names))
        # Deep: /diagnostics carries every vehicle's reports (10 Hz heartbeats each), so a shallow queue
        # would let another graph's statuses push out a watched node's between two callbacks.
        self.diagnostics_sub = self.create_subscription(
            DiagnosticArray, topics.DIAGNOSTICS.name, self.on_diagnostics,
            topics.subscription_qos(topics.DIAGNOSTICS, depth=DIAGNOSTICS_DEPTH),
        )
        # the watched nodes' heartbeats: one the middleware won't connect would look like a lost node
        self.health.watch_publishers("diagnostics", self.diagnostics_sub, topics.DIAGNOSTICS.type_name)
        self.liveness_timer = self.create_timer(
            LIVENESS_CHECK_S, self.on_liveness_check, clock=Clock(clock_type=ClockType.STEADY_TIME)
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
        self.stage.add_output(out)
        self.health.info(last_vpc_output_s=f"{out.t:.3f}")
        pending = self._pending
        if pending is not None and round(out.t / self.period_s) == pending.k:
            self._run_pending()

    def on_attitude(self, msg: Imu) -> None:
        """Store the latest attitude (heading for regular control's heading hold)."""
        self.health.store("attitude", parse_attitude, msg, self.attitude_history)

    def on_velocity(self, msg: TwistStamped) -> None:
        """Store the latest vertical speed."""
        self.health.store("velocity", parse_velocity, msg, self.velocity_history)

    def on_diagnostics(self, msg: DiagnosticArray) -> None:
        """A watched node's report: its heartbeat (wall clock)."""
        wall = time.monotonic()
        for st in msg.status:
            name = self._watched_by_status.get(str(st.name).lstrip("/"))
            if name is not None and self.liveness.beat(name, wall):
                self.health.count("node_recoveries")
                self.health.info(lost_nodes=",".join(self.liveness.lost()),
                                 **{f"recovered_{name}_at_s": f"{now_s(self):.3f}"})
                logger(self).info(f"{name} reports again: its outputs are used again once fresh")

    # --- liveness ----------------------------------------------------------------------------------

    def on_liveness_check(self) -> None:
        """Between ticks: detect lost nodes (wall clock)."""
        try:
            self._check_liveness()
        except Exception as exc:  # the supervisor must survive anything
            if self.context.ok():
                self.health.drop("internal_error", f"liveness check failed: {type(exc).__name__}: {exc}")

    def _check_liveness(self) -> list[str]:
        """Take the queued reports, then mark nodes silent for longer than the timeout as lost; returns
        the nodes lost now. A new loss is logged, counted and reported on ``/diagnostics`` at once."""
        if not self.liveness.enabled:
            return []
        # Reports already queued count: a supervisor that was itself held up must not call others dead.
        take_pending((self.diagnostics_sub,))
        wall = time.monotonic()
        new = self.liveness.check(wall)
        ages = {n: self.liveness.age(n, wall) for n in self.liveness.names}
        self.health.info(**{f"heartbeat_age_{n}_s": "never" if a is None else f"{a:.3f}" for n, a in ages.items()})
        lost = self.liveness.lost()
        if new:
            t = now_s(self)
            self.health.info(lost_nodes=",".join(lost), **{f"lost_{n}_at_s": f"{t:.3f}" for n in new})
            for n in new:
                self.health.count("node_losses")
                self.health.drop(
                    f"lost_{n}",
                    f"{n} lost: no /diagnostics for {ages[n] or 0.0:.2f} s (limit {self.liveness.timeout_s:g} s) "
                    f"at t={t:.3f} s: regular control while avoiding, until it reports again",
                )
            self.health.publish()  # what died, now (not at the next report)
        return lost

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
        lost = self._check_liveness()
        if lost:
            self.health.drop("node_lost", f"{', '.join(lost)} lost at t={now:.3f} s: regular control while avoiding")
        if self._pending is not None:  # the previous step is still waiting: it cannot wait any longer
            self.health.count("vpc_output_waits_expired")
            self._run_pending()
        sup = self.supervisor
        if sup.k_d is None and self.k_d is not None and self.reference is not None and k >= self.k_d:
            sup.detect(self.k_d, self.reference.psi_kd)  # eq. (34): regular control for k < k_d
        z_dot = math.nan
        vel = self.velocity_history.at(now)
        if vel is not None and age_ok(now, vel.t, self.velocity_max_age_s, max_ahead_s=self.period_s):
            z_dot = vel.z_dot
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
        if sup.mode is Mode.AVOIDING and self.vpc_output_wait_s > 0.0 and not has_own_output and not lost:
            self._pending = tick
            self.wait_timer.reset()
            return
        self._step(tick)

    def _step(self, tick: _Tick) -> None:
        """Step the supervisor for ``tick`` with the newest VPC output stamped at or before ``t_k``; publish the
        setpoint of ``t_k``."""
        sup = self.supervisor
        k, now, z_dot, psi = tick.k, tick.t, tick.z_dot, tick.psi
        lost = self.liveness.lost()
        if lost and sup.mode is Mode.AVOIDING:
            self._step_lost(tick, lost)
            return
        self._lost_regular = None
        st = self.stage.step(k, now, z_dot, psi)
        if st.why:
            self.health.drop("stale_vpc_output", f"{st.why} at t={now:.3f} s: regular control")
        if st.note:
            self.health.info(last_note=st.note)
            if st.note.startswith(OUT_OF_BOUNDS_NOTE):
                self.health.drop("vpc_command_out_of_bounds", f"t={now:.3f} s: {st.note}")
        self._publish_setpoint(now, st.thrust_n, st.yaw_rate_cmd_radps, st.source,
                               fallback_reason=st.regular_while_avoiding)
        if math.isfinite(st.j_psi):
            self.j_psi_pub.publish(Float64(data=float(st.j_psi)))
        self.state_pub.publish(supervisor_state_msg(now, k, st.mode, st.j_psi))
        if st.switched:
            logger(self).info(
                f"resolved at k_s={sup.k_s} (t={now:.3f} s): J_psi*={st.j_psi:.4f} <= epsilon={self.cfg.epsilon}"
            )
            self.health.info(k_s=str(sup.k_s))
        if st.mode is not self._published_mode:
            self._publish_mode(st.mode)
        self.last_output, self.last_source = st, st.source

    def _step_lost(self, tick: _Tick, lost: list[str]) -> None:
        """A step while watched nodes are lost in ``avoiding`` mode: regular control (mode kept), holding the
        altitude and heading of the loss; no J_psi* (the VPC's output is not trusted)."""
        if self._lost_regular is None:
            self._lost_regular = RegularController(self.cfg)  # psi_hold: the heading of this step
        thrust, yaw_rate = self._lost_regular.command(tick.z_dot, tick.psi, self.period_s)
        self._publish_setpoint(tick.t, thrust, yaw_rate, SOURCE_REGULAR, fallback_reason=f"{', '.join(lost)} lost")
        self.state_pub.publish(supervisor_state_msg(tick.t, tick.k, self.supervisor.mode, math.nan))

    def _publish_setpoint(self, t: float, thrust: float, yaw_rate: float, source: str, *,
                          fallback_reason: str | None) -> None:
        """Publish the setpoint of ``t`` (s); ``fallback_reason``: why it is regular control in ``avoiding`` mode
        (None: it is not), which opens or continues the reported stretch of regular control."""
        sp = joint_state(t, topics.SETPOINT_NAMES, (thrust, yaw_rate), frame_id=source)
        self.setpoint_pub.publish(sp)
        self.loop_timing.tick(t, time.monotonic())
        self.health.count(f"setpoints_{source}")
        if fallback_reason is not None and self._fallback_since is None:
            self._fallback_since = t
            self.health.info(regular_fallback_since_s=f"{t:.3f}", regular_fallback_until_s="",
                             regular_fallback_reason=fallback_reason)
            self.health.note("regular_fallbacks", f"regular control while avoiding from t={t:.3f} s: {fallback_reason}")
        elif fallback_reason is None and self._fallback_since is not None:
            self._fallback_since = None
            self.health.info(regular_fallback_until_s=f"{t:.3f}")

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
