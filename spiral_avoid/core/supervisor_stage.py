"""The supervisor stage (no rclpy): which VPC output a step may fly, the supervisor step, its stamped state.

One definition for every runtime: the ``resolution_supervisor`` node and the in-process pipeline both
add each VPC output to :attr:`SupervisorStage.outputs` and call :meth:`SupervisorStage.step`. A step
``k`` at ``t_k`` uses the newest VPC output stamped at or before ``t_k`` only while avoiding, and only
when it is no fallback and no older than ``output_max_age_s``; otherwise the core supervisor flies
regular control for that step (mode kept) and :attr:`~spiral_avoid.core.stage_records.SupervisorState.why`
says which of the two it was. A VPC command outside the command bounds is never flown (the core's rule,
:meth:`~spiral_avoid.core.supervisor.ResolutionSupervisor.step`), in the graph as in-process.
The result is a :class:`~spiral_avoid.core.stage_records.SupervisorState` stamped ``t_k``: mode,
J_psi*, the setpoint and its source label (:func:`~spiral_avoid.core.supervisor.setpoint_source`).
"""

from __future__ import annotations

import math

from spiral_avoid.core.guard import GuardConfig, GuardState
from spiral_avoid.core.history import StampedHistory, age_ok
from spiral_avoid.core.stage_records import SupervisorState, VPCOutput
from spiral_avoid.core.supervisor import (
    SOURCE_REGULAR,
    Mode,
    ResolutionSupervisor,
    SupervisorConfig,
    setpoint_source,
)

WHY_FALLBACK = "VPC output a fallback"
WHY_STALE = "VPC output stale or missing"


class SupervisorStage:
    """The resolution supervisor with its VPC-output input; ``max_ahead_s`` as in
    :class:`~spiral_avoid.core.vpc_stage.VPCStage`."""

    def __init__(
        self,
        cfg: SupervisorConfig,
        *,
        dt: float,
        guard: GuardConfig | None = None,
        output_max_age_s: float = math.inf,
        max_ahead_s: float = 0.0,
    ) -> None:
        self.supervisor = ResolutionSupervisor(cfg, dt=dt, guard=guard)
        self.output_max_age_s = output_max_age_s
        self.max_ahead_s = max_ahead_s
        self.outputs: StampedHistory[VPCOutput] = StampedHistory(what="VPC output")

    def add_output(self, out: VPCOutput) -> None:
        """Take one VPC output (by its stamp)."""
        self.outputs.add(out.t, out)

    def usable_output(self, t: float) -> tuple[VPCOutput | None, str]:
        """The VPC output a step at ``t`` (s) flies, or None and why ('' when not avoiding)."""
        if self.supervisor.mode is not Mode.AVOIDING:
            return None, ""
        out = self.outputs.at(t)
        if out is not None and out.fallback:
            return None, WHY_FALLBACK
        if out is None or not age_ok(t, out.t, self.output_max_age_s, max_ahead_s=self.max_ahead_s):
            return None, WHY_STALE
        return out, ""

    def step(
        self, k: int, t: float, z_dot: float, psi: float | None, *, guard_state: GuardState | None = None
    ) -> SupervisorState:
        """Step ``k`` at ``t`` = t_k (s) with the measured ``z_dot`` (m/s, NED) and heading ``psi`` (rad,
        None: no heading hold); ``guard_state`` in guarded mode only."""
        sup = self.supervisor
        out, why = self.usable_output(t)
        if out is not None:
            res = sup.step(
                k, z_dot, j_s=out.j_s, predicted_headings=out.headings, vpc_u=(out.thrust, out.yaw_rate),
                vpc_ok=True, psi=psi, guard_state=guard_state,
            )
            source = setpoint_source(res.mode, res.note)
        else:
            res = sup.step(k, z_dot, psi=psi, guard_state=guard_state)
            source = SOURCE_REGULAR
        return SupervisorState(
            t, k, res.mode, res.j_psi, res.thrust_n, res.yaw_rate_cmd_radps, source, res.note, res.switched, why
        )
