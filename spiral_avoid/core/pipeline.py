"""The avoidance chain as one in-process object: ingest -> decision -> VPC -> supervisor.

This is what the in-process demo, the Monte Carlo campaign and offline bag replay step; the ROS
nodes run the same stages in separate processes: the VPC step is
:class:`~spiral_avoid.core.vpc_stage.VPCStage`'s and the supervisor step
:class:`~spiral_avoid.core.supervisor_stage.SupervisorStage`'s in both. Camera frames arrive at the image rate through
:meth:`AvoidancePipeline.on_frame`; :meth:`AvoidancePipeline.control_step` runs at the control
rate. First detection ``k_d`` is the first control step at which the feature-rate filter is
ready: its decision rates are as certain as the paper's vs_sdot assumes (see
:mod:`spiral_avoid.core.rates`), because Algorithms 1-2 need the feature rates.

Guarded mode (``resolution_supervisor.guard_enabled``, beyond the paper, off by default; in-process
only for now: demo, campaign, replay) adds a collision-course monitor (:mod:`spiral_avoid.core.guard`)
stepped in its own block of :meth:`AvoidancePipeline.control_step`: it can hold the supervisor's
stop and take new decisions. Off, no guard code runs and every step is the paper's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.decision import Decision, DecisionConfig
from spiral_avoid.core.decision_stage import DecisionInput, DecisionRecord, DecisionStage
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.feature_stage import FeatureStage, camera_mount
from spiral_avoid.core.geometry import Mat3
from spiral_avoid.core.guard import CollisionCourseMonitor, GuardConfig, GuardState, closes_height_gap
from spiral_avoid.core.image_cue import ImageCue, ImageCueConfig
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.size_rate import SizeEstimate
from spiral_avoid.core.stage_records import Reference
from spiral_avoid.core.supervisor import SOURCE_REGULAR, Mode, SupervisorConfig
from spiral_avoid.core.supervisor_stage import SupervisorStage
from spiral_avoid.core.vpc import SphericalVPC
from spiral_avoid.core.vpc_model import VPCConfig
from spiral_avoid.core.vpc_stage import VPCInput, VPCStage, VPCStep


@dataclass(frozen=True)
class ControlRecord:
    """One control step: time (s), mode, active setpoint (N, rad/s), costs, features (rad)."""

    k: int
    t: float
    mode: Mode
    thrust_n: float
    yaw_rate_cmd_radps: float
    j_s: float
    j_psi: float
    sigma: float
    gamma: float
    solve_time_s: float
    fallback: bool
    note: str
    source: str = SOURCE_REGULAR
    """What flew: ``"vpc"`` | ``"regular"`` (:func:`~spiral_avoid.core.supervisor.setpoint_source`)."""


@dataclass
class PipelineCounters:
    """What was rejected on the way, so bad input is reported and never silently dropped."""

    frames_accepted: int = 0
    frames_rejected: int = 0
    vpc_fallbacks: int = 0
    last_rejection: str = ""
    rejections: list[str] = field(default_factory=list)


class AvoidancePipeline:
    """Stateful chain for one encounter; ``avoidance=False`` flies regular control only."""

    def __init__(
        self,
        params: Mapping[str, Mapping[str, Any]],
        *,
        avoidance: bool = True,
        mount: Mat3 | None = None,
        vpc: SphericalVPC | None = None,
        overtaking_cue: str = "truth",
    ) -> None:
        self.avoidance = avoidance
        self.mount = mount if mount is not None else camera_mount(params)
        self.dt = float(params["vpc_controller"]["control_period_s"])
        self.features = FeatureStage.from_params(params["feature_ingest"], self.mount)
        self.filter = self.features.filter
        self.size_filter = self.features.size_filter
        vpc_cfg = VPCConfig.from_params(params["vpc_controller"])
        self.vpc_stage = VPCStage(vpc_cfg, vpc=vpc)
        self.vpc = self.vpc_stage.vpc
        self.vpc.reset()
        # In-process the VPC output of a step is stamped with the step's own time: no older one is flown.
        self.supervisor_stage = SupervisorStage(
            SupervisorConfig.from_params(params["resolution_supervisor"], params["vpc_controller"]),
            dt=self.dt,
            guard=GuardConfig.from_params(params),
            output_max_age_s=0.0,
        )
        self.supervisor = self.supervisor_stage.supervisor
        self.reference: Reference | None = None
        """The reference of the decision in force (s*, stamped at its step, with psi at k_d)."""
        self._init_guard()
        self.decision: Decision | None = None
        self.overtaking: bool | Callable[[], bool] | None = False
        self._init_overtaking(params["avoidance_decision"], overtaking_cue)
        self.counters = PipelineCounters()
        self._last_frame_t: float | None = None

    @property
    def k_d(self) -> int | None:
        """Control step of first detection, or None."""
        return self.supervisor.k_d

    @property
    def k_s(self) -> int | None:
        """Control step at which the stopping criterion fired, or None."""
        return self.supervisor.k_s

    def on_frame(
        self,
        t: float,
        bearing_cam: ArrayLike,
        roll: float,
        pitch: float,
        *,
        overtaking: bool | Callable[[], bool] | None = False,
        angular_size_rad: float | None = None,
        own_velocity_ned: ArrayLike | None = None,
    ) -> FeatureEstimate | None:
        """Fuse one camera frame taken at ``t`` (s); returns None (and counts why) if rejected.

        ``overtaking`` is the ground-truth cue of this instant (cue "truth"; None: no ground truth,
        e.g. a replayed bag, which cue "truth" reads as False), or a function of no arguments that
        computes it: it is called only if a decision is taken before the next frame. ``angular_size_rad`` is
        the intruder's apparent size in the same frame, when the camera reports one; a bad size is
        counted as a rejection but does not reject the bearing. ``own_velocity_ned`` (m/s), the
        autopilot's velocity at ``t``, is kept for the image overtaking cue (a bad one likewise)."""
        try:
            est = self.features.frame(t, bearing_cam, roll, pitch)
        except InvalidInputError as exc:
            self._reject(t, exc)
            return None
        self.counters.frames_accepted += 1
        self.overtaking = overtaking
        self._last_frame_t = t
        if own_velocity_ned is not None:
            self._take_velocity(t, own_velocity_ned)
        if angular_size_rad is not None:
            try:
                self.features.size(t, angular_size_rad)
            except InvalidInputError as exc:
                self._reject(t, exc)
        return est

    def _reject(self, t: float, exc: InvalidInputError) -> None:
        self.counters.frames_rejected += 1
        self.counters.last_rejection = str(exc)
        if len(self.counters.rejections) < 100:
            self.counters.rejections.append(f"t={t:.3f}: {exc}")

    @property
    def needs_frames(self) -> bool:
        """Whether camera frames can still change what this pipeline commands: not without
        avoidance (regular control alone), nor once the paper's supervisor has resolved (it never
        switches back); always in guarded mode, whose monitor may re-decide after a stop."""
        return self.avoidance and (self.guard is not None or self.supervisor.mode is not Mode.RESOLVED)

    def size_estimate(self, t: float) -> SizeEstimate | None:
        """The apparent-size estimate predicted to ``t`` (s) while sizes arrive (:class:`FeatureStage`), else None."""
        return self.features.size_estimate(t)

    # --- overtaking cue at k_d ---------------------------------------------------------------------

    def _init_overtaking(self, p: Mapping[str, Any], cue: str) -> None:
        override = bool(p["overtaking"]) if bool(p["overtaking_override"]) else None
        self.decision_stage = DecisionStage(
            DecisionConfig.from_params(p), ImageCueConfig.from_params(p), cue=cue, override=override
        )
        self.overtaking_cue = self.decision_stage.cue
        self.overtaking_truth: bool | None = None
        """Ground truth at k_d: the flag passed with the latest frame (None before k_d or without truth)."""
        self.overtaking_image: bool | None = None
        """The image cue at k_d (None before k_d); :attr:`image_cue` says how it came about."""
        self.image_cue: ImageCue | None = None
        self.overtaking_used: bool | None = None
        """The value Algorithms 1-2 got at k_d; :attr:`overtaking_source` names it: truth, image or override."""
        self.overtaking_source = ""
        self._own_velocity: tuple[float, float, float] | None = None

    def _take_velocity(self, t: float, v: ArrayLike) -> None:
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            self._own_velocity = None
            self._reject(t, InvalidInputError(f"own velocity must be 3 finite numbers, got {a.tolist()}"))
            return
        self._own_velocity = (float(a[0]), float(a[1]), float(a[2]))

    def _decide(self, t: float, psi: float, omega: float, est: FeatureEstimate) -> DecisionRecord:
        """The decision stage on the features of ``t`` with this instant's ground truth (if any)."""
        ov = self.overtaking() if callable(self.overtaking) else self.overtaking
        return self.decision_stage.decide(DecisionInput(
            t, est, self.size_estimate(t), psi, omega, self._own_velocity, None if ov is None else bool(ov)
        ))

    def _decide_at_kd(self, t: float, psi: float, omega: float, est: FeatureEstimate) -> None:
        """The decision at k_d; both overtaking cues are kept on the pipeline."""
        rec = self._decide(t, psi, omega, est)
        ov = rec.overtaking
        self.overtaking_truth, self.image_cue, self.overtaking_image = ov.truth, ov.cue, ov.cue.overtaking
        self.overtaking_used, self.overtaking_source = ov.used, ov.source
        self._adopt(rec)

    # --- guarded mode (open: beyond the paper; spiral_avoid.core.guard) ----------------------------

    def _init_guard(self) -> None:
        g = self.supervisor.guard
        self.guard = CollisionCourseMonitor(g) if g is not None and self.avoidance else None
        """The collision-course monitor in guarded mode (``guard_enabled``), else None (the paper)."""
        self.guard_state: GuardState | None = None
        self.guard_events: list[str] = []
        """One line per re-decision: time, why, the new branches."""
        self._guard_frame_t: float | None = None
        self._first_decision: Decision | None = None
        self._guard_mode = self.supervisor.mode

    @property
    def first_decision(self) -> Decision | None:
        """The decision taken at k_d (a re-decision, guarded mode only, replaces :attr:`decision`)."""
        return self._first_decision if self._first_decision is not None else self.decision

    def _guard_step(
        self, k: int, t: float, psi: float, omega: float, est: FeatureEstimate | None
    ) -> GuardState | None:
        """Feed the monitor at new frames, step it, re-decide when the supervisor says so.

        At each frame the feature filter fused, the monitor gets its colatitude, its azimuth plus the
        heading of the step (the world azimuth) and the size filter's apparent size."""
        mon, sup = self.guard, self.supervisor
        if mon is None or est is None or not math.isfinite(psi):
            return None
        if self._guard_mode is Mode.AVOIDING and sup.mode is not Mode.AVOIDING:
            mon.restart()  # the spiral stopped: a collision course must show in regular flight itself
        ft = self._last_frame_t
        if ft is not None and ft != self._guard_frame_t:  # a frame was fused: its LOS in the world frame
            if self.filter.frames == 1:
                mon.restart()  # the feature filter restarted (first frame or a gap)
            size = self.size_estimate(t)
            mon.add_frame(ft, est.sigma, wrap(est.gamma + wrap(psi)), size.angular_size_rad if size else None)
            self._guard_frame_t = ft
        state = mon.step(t)
        self.guard_state = state
        if est.ready and sup.redecision_due(k, state):
            rec = self._decide(t, psi, omega, est)
            new = rec.decision
            if closes_height_gap(est.sigma, new.sigma_ref):
                was = sup.mode
                sup.decline_redecision(k)
                mon.restart()  # a re-decision needs a new confirmation from here on
                self.guard_events.append(
                    f"t={t:.3f} s: re-decision declined ({was.value} -> {sup.mode.value}): {new.branch} would move "
                    f"the intruder from {math.degrees(est.sigma):.0f} to {math.degrees(new.sigma_ref):.0f} deg"
                )
            else:
                if self._first_decision is None:
                    self._first_decision = self.decision
                self._adopt(rec)  # the VPC stage starts the new spiral cold
                sup.redecide(k, wrap(psi))
                self.guard_events.append(
                    f"t={t:.3f} s: re-decision {sup.redecisions}: {state.reason}; {new.branch}"
                )
        self._guard_mode = sup.mode
        return state

    def control_step(self, k: int, t: float, z_dot: float, psi: float, omega: float) -> ControlRecord:
        """Run decision (once; guarded mode may re-decide), VPC and supervisor at step ``k``, time ``t`` (s).

        ``z_dot`` (m/s, down positive), ``psi`` heading (rad), ``omega`` yaw rate (rad/s) are the
        vehicle's measured states.
        """
        est: FeatureEstimate | None = None
        if self._last_frame_t is not None:
            est = self.filter.estimate(t)
        sup = self.supervisor
        psi_w = wrap(psi) if math.isfinite(psi) else None
        if self.avoidance and sup.k_d is None and est is not None and est.ready and math.isfinite(psi):
            self._decide_at_kd(t, psi, omega, est)
            sup.detect(k, wrap(psi))
        # --- guarded mode (open: beyond the paper): collision-course monitor, re-decisions -------
        gs = self._guard_step(k, t, psi, omega, est) if self.guard is not None else None
        # ------------------------------------------------------------------------------------------
        step: VPCStep | None = None
        if sup.mode is Mode.AVOIDING and self.reference is not None and est is not None:
            inp = VPCInput(t, self.reference, z_dot, psi, omega, est.sigma, est.gamma, est.ready)
            step = self.vpc_stage.solve(inp)
            self.supervisor_stage.add_output(step.output)
            if step.result.fallback:
                self.counters.vpc_fallbacks += 1
        out = self.supervisor_stage.step(k, t, z_dot, psi_w, guard_state=gs)
        res = step.result if step is not None else None
        return ControlRecord(
            k=k,
            t=t,
            mode=out.mode,
            thrust_n=out.thrust_n,
            yaw_rate_cmd_radps=out.yaw_rate_cmd_radps,
            j_s=step.output.j_s if step is not None else math.nan,
            j_psi=out.j_psi,
            sigma=est.sigma if est is not None else math.nan,
            gamma=est.gamma if est is not None else math.nan,
            solve_time_s=res.stats.wall_time_s if res is not None else 0.0,
            fallback=res.fallback if res is not None else False,
            note=out.note or (res.reason if res is not None else ""),
            source=out.source,
        )

    def _adopt(self, rec: DecisionRecord) -> None:
        """The decision in force and its reference s* (a new reference restarts the VPC cold)."""
        self.decision = rec.decision
        self.reference = rec.reference
        self.vpc_stage.set_reference(rec.reference)
