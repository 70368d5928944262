"""The avoidance chain as one in-process object: ingest -> decision -> VPC -> supervisor.

This is what the in-process demo, the Monte Carlo campaign and offline bag replay step; the ROS
nodes run the same stages in separate processes. Camera frames arrive at the image rate through
:meth:`AvoidancePipeline.on_frame`; :meth:`AvoidancePipeline.control_step` runs at the control
rate. First detection ``k_d`` is the first control step at which the feature-rate filter is
ready: its decision rates are as certain as the paper's vs_sdot assumes (see
:mod:`spiral_avoid.core.rates`), because Algorithms 1-2 need the feature rates.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.decision import Decision, DecisionConfig, decide
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.geometry import Mat3, derotate_bearing
from spiral_avoid.core.rates import FeatureEstimate, FeatureRateFilter, RateFilterConfig
from spiral_avoid.core.size_rate import SizeEstimate, SizeFilterConfig, SizeRateFilter
from spiral_avoid.core.supervisor import Mode, ResolutionSupervisor, SupervisorConfig
from spiral_avoid.core.vpc import SphericalVPC, VPCResult
from spiral_avoid.core.vpc_model import VPCConfig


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
    ) -> None:
        self.avoidance = avoidance
        self.mount = mount
        self.dt = float(params["vpc_controller"]["control_period_s"])
        self.filter = FeatureRateFilter(RateFilterConfig.from_params(params["feature_ingest"]))
        self.size_filter = SizeRateFilter(SizeFilterConfig.from_params(params["feature_ingest"]))
        self._last_size_t: float | None = None
        self.decision_cfg = DecisionConfig.from_params(params["avoidance_decision"])
        self.vpc = vpc if vpc is not None else SphericalVPC(VPCConfig.from_params(params["vpc_controller"]))
        self.vpc.reset()
        self.supervisor = ResolutionSupervisor(
            SupervisorConfig.from_params(params["resolution_supervisor"], params["vpc_controller"]), dt=self.dt
        )
        self.decision: Decision | None = None
        self.overtaking = False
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
        overtaking: bool = False,
        angular_size_rad: float | None = None,
    ) -> FeatureEstimate | None:
        """Fuse one camera frame taken at ``t`` (s); returns None (and counts why) if rejected.

        ``angular_size_rad`` is the intruder's apparent size in the same frame, when the camera
        reports one; a bad size is counted as a rejection but does not reject the bearing."""
        try:
            f = derotate_bearing(bearing_cam, roll, pitch, mount=self.mount)
            est = self.filter.update(t, f.sigma, f.gamma)
        except InvalidInputError as exc:
            self._reject(t, exc)
            return None
        self.counters.frames_accepted += 1
        self.overtaking = overtaking
        self._last_frame_t = t
        if angular_size_rad is not None:
            try:
                self.size_filter.update(t, angular_size_rad)
                self._last_size_t = t
            except InvalidInputError as exc:
                self._reject(t, exc)
        return est

    def _reject(self, t: float, exc: InvalidInputError) -> None:
        self.counters.frames_rejected += 1
        self.counters.last_rejection = str(exc)
        if len(self.counters.rejections) < 100:
            self.counters.rejections.append(f"t={t:.3f}: {exc}")

    def size_estimate(self, t: float) -> SizeEstimate | None:
        """The apparent-size estimate predicted to ``t`` (s), or None before the first size."""
        return None if self._last_size_t is None else self.size_filter.estimate(t)

    def control_step(self, k: int, t: float, z_dot: float, psi: float, omega: float) -> ControlRecord:
        """Run decision (once), VPC and supervisor at control step ``k``, time ``t`` (s).

        ``z_dot`` (m/s, down positive), ``psi`` heading (rad), ``omega`` yaw rate (rad/s) are the
        vehicle's measured states.
        """
        est: FeatureEstimate | None = None
        if self._last_frame_t is not None:
            est = self.filter.estimate(t)
        sup = self.supervisor
        psi_w = wrap(psi) if math.isfinite(psi) else None
        if self.avoidance and sup.k_d is None and est is not None and est.ready and math.isfinite(psi):
            self.decision = decide(
                est.sigma,
                est.gamma,
                est.decision_sigma_dot,
                est.decision_gamma_dot,
                overtaking=self.overtaking,
                cfg=self.decision_cfg,
            )
            sup.detect(k, wrap(psi))
        res: VPCResult | None = None
        if sup.mode is Mode.AVOIDING and self.decision is not None and est is not None:
            x = np.array([z_dot, wrap(psi) if math.isfinite(psi) else psi, omega, est.sigma, est.gamma])
            res = self.vpc.step(x, (self.decision.sigma_ref, self.decision.gamma_ref))
            if res.fallback:
                self.counters.vpc_fallbacks += 1
        if res is not None:
            out = sup.step(
                k,
                z_dot,
                j_s=res.cost,
                predicted_headings=res.predicted_states[:, 1],
                vpc_u=(float(res.u[0]), float(res.u[1])),
                vpc_ok=est is not None and est.ready and not res.fallback,
                psi=psi_w,
            )
        else:
            out = sup.step(k, z_dot, psi=psi_w)
        return ControlRecord(
            k=k,
            t=t,
            mode=out.mode,
            thrust_n=out.thrust_n,
            yaw_rate_cmd_radps=out.yaw_rate_cmd_radps,
            j_s=res.cost if res is not None else math.nan,
            j_psi=out.j_psi,
            sigma=est.sigma if est is not None else math.nan,
            gamma=est.gamma if est is not None else math.nan,
            solve_time_s=res.stats.wall_time_s if res is not None else 0.0,
            fallback=res.fallback if res is not None else False,
            note=out.note or (res.reason if res is not None else ""),
        )
