"""The VPC stage (no rclpy): the inputs of one control instant, the controller step, the command's label.

One definition for every runtime. The ``vpc_controller`` node feeds the stage's stamped histories from
its messages and calls :meth:`VPCStage.step` at each tick; the in-process pipeline, which holds the
features of the instant already, calls :meth:`VPCStage.solve`. Either way:

- the state is ``x = [z_dot, psi (wrapped), omega, sigma, gamma]`` and the reference ``s* =
  (sigma*, gamma*)`` (eqs. 11-26); a new reference drops the warm start of the old one;
- the output is a :class:`~spiral_avoid.core.stage_records.VPCOutput` that is ``fallback`` when the
  controller's step is (no solution, a degenerate one) *or* the features' rate filter is not warmed
  up, so no consumer flies it; its J_s* is the paper cost (27)-(28) of the fallback roll-out then, so
  it is finite whenever the roll-out is.

:meth:`VPCStage.sample` takes, of each input, the newest sample stamped at or before ``t``
(:class:`~spiral_avoid.core.history.StampedHistory`), the features predicted to ``t`` with their rates
(:meth:`~spiral_avoid.core.rates.FeatureEstimate.at`), and refuses a stale or missing one with a
:class:`VPCSkip` naming the counter a node reports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.history import StampedHistory, age_ok
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.stage_records import Attitude, Reference, Velocity, VPCOutput
from spiral_avoid.core.vpc import DEGENERATE_STATUS, SphericalVPC, VPCResult
from spiral_avoid.core.vpc_model import VPCConfig, paper_cost


@dataclass(frozen=True)
class VPCInput:
    """What one VPC step uses, all of instant ``t`` (s): the reference, the state and the features."""

    t: float
    reference: Reference
    z_dot: float
    psi: float
    omega: float
    sigma: float
    gamma: float
    features_ready: bool

    def state(self) -> np.ndarray:
        """``x = [z_dot (m/s, down +), psi (rad, wrapped when finite), omega (rad/s), sigma, gamma (rad)]``."""
        psi = wrap(self.psi) if math.isfinite(self.psi) else self.psi
        return np.array([self.z_dot, psi, self.omega, self.sigma, self.gamma])


@dataclass(frozen=True)
class VPCSkip:
    """No step at ``t``: ``counter`` names why (a node's health key), ``message`` says it in words;
    ``expected`` marks the normal case of no reference yet (noted, not a drop)."""

    t: float
    counter: str
    message: str
    expected: bool = False


@dataclass(frozen=True)
class VPCStep:
    """A step taken: the output to publish and the controller's own result (stats, reason)."""

    output: VPCOutput
    result: VPCResult

    @property
    def degenerate(self) -> bool:
        return self.result.fallback and self.result.stats.status == DEGENERATE_STATUS


class VPCStage:
    """The spherical VPC with its inputs; ``max_ahead_s`` is how far ahead of ``t`` a stamp may lie
    (one control period in the nodes: clocks of two processes)."""

    def __init__(
        self,
        cfg: VPCConfig,
        *,
        vpc: SphericalVPC | None = None,
        features_max_age_s: float = math.inf,
        state_max_age_s: float = math.inf,
        max_ahead_s: float = 0.0,
    ) -> None:
        self.cfg = cfg
        self.vpc = vpc if vpc is not None else SphericalVPC(cfg)
        self.features_max_age_s = features_max_age_s
        self.state_max_age_s = state_max_age_s
        self.max_ahead_s = max_ahead_s
        self.reference: Reference | None = None
        self.features: StampedHistory[FeatureEstimate] = StampedHistory(what="features")
        self.attitude: StampedHistory[Attitude] = StampedHistory(what="attitude")
        self.velocity: StampedHistory[Velocity] = StampedHistory(what="velocity")
        self._used_reference: Reference | None = None  # the reference the warm start belongs to

    def set_reference(self, ref: Reference) -> bool:
        """Take ``ref``; True when it differs from the one held (the next step then starts cold)."""
        changed = ref != self.reference
        if changed:
            self.reference = ref
        return changed

    def sample(self, t: float) -> VPCInput | VPCSkip:
        """The inputs of instant ``t`` (s) from the histories, or why there are none."""
        ref = self.reference
        if ref is None:
            return VPCSkip(t, "ticks_without_reference", "no reference yet: no VPC output", expected=True)
        f, att, vel = self.features.at(t), self.attitude.at(t), self.velocity.at(t)
        ahead = self.max_ahead_s
        if f is None or not age_ok(t, f.t, self.features_max_age_s, max_ahead_s=ahead):
            return VPCSkip(t, "stale_features", f"features stale or missing at t={t:.3f} s: no VPC output")
        if att is None or not age_ok(t, att.t, self.state_max_age_s, max_ahead_s=ahead):
            return VPCSkip(t, "stale_attitude", f"attitude stale or missing at t={t:.3f} s: no VPC output")
        if vel is None or not age_ok(t, vel.t, self.state_max_age_s, max_ahead_s=ahead):
            return VPCSkip(t, "stale_velocity", f"velocity stale or missing at t={t:.3f} s: no VPC output")
        sigma, gamma = f.at(t)
        return VPCInput(t, ref, vel.z_dot, att.yaw, att.yaw_rate, sigma, gamma, f.ready)

    def step(self, t: float) -> VPCStep | VPCSkip:
        """Sample the inputs of ``t`` and, when there are, solve."""
        inp = self.sample(t)
        return inp if isinstance(inp, VPCSkip) else self.solve(inp)

    def solve(self, inp: VPCInput) -> VPCStep:
        """One controller step on ``inp``; see the module doc for the output's label and cost."""
        if self._used_reference is not inp.reference:  # a new reference: no warm start from the old one
            if self._used_reference is not None:
                self.vpc.reset()
            self._used_reference = inp.reference
        s_ref = (inp.reference.sigma_ref, inp.reference.gamma_ref)
        res = self.vpc.step(inp.state(), s_ref)
        cost = res.cost
        if not math.isfinite(cost):
            cost = paper_cost(res.predicted_states, res.predicted_controls, s_ref, self.cfg)
        out = VPCOutput(
            inp.t,
            float(res.u[0]),
            float(res.u[1]),
            float(cost),
            tuple(float(v) for v in res.predicted_states[:, 1]),
            res.fallback or not inp.features_ready,
        )
        return VPCStep(out, res)
