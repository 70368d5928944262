"""The decision stage (no rclpy): Algorithms 1-2 at first detection k_d, with the overtaking input.

One definition for every runtime: the ``avoidance_decision`` node and the in-process pipeline (also for
guarded mode's re-decisions) both call :meth:`DecisionStage.decide` on the ready features of k_d, the
heading and yaw rate of that instant, the apparent-size estimate and the own velocity. The overtaking
input (CAR 162(3), :mod:`spiral_avoid.core.image_cue`) is, in this order of precedence:

- ``override``: the manual value (``avoidance_decision.overtaking`` when ``overtaking_override``);
- ``image``: the image cue, computed always (and reported also when another source decides);
- ``truth``: the simulator's ground truth of that instant (in-process runs only; None, e.g. a replayed
  bag, reads as False). The graph has no ground truth: its node uses ``image`` for ``truth``.

The result is a :class:`DecisionRecord`: the decision, the reference s* it publishes (stamped k_d, with
psi_kd) and where its overtaking input came from.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.decision import Decision, DecisionConfig, decide
from spiral_avoid.core.image_cue import ImageCue, ImageCueConfig, check_cue, image_overtaking_cue
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.size_rate import SizeEstimate
from spiral_avoid.core.stage_records import Reference


@dataclass(frozen=True)
class DecisionInput:
    """What a decision at ``t`` (s) uses: the ready features ``est`` of that instant, the apparent-size
    estimate (None: the camera reports none), heading ``psi`` (rad) and yaw rate ``omega`` (rad/s), the own
    velocity (m/s, NED; None: unknown) and the ground truth of overtaking (None: none)."""

    t: float
    est: FeatureEstimate
    size: SizeEstimate | None
    psi: float
    omega: float
    own_velocity_ned: Sequence[float] | None
    truth: bool | None = None


@dataclass(frozen=True)
class Overtaking:
    """The overtaking input of one decision: the value used, its source (``truth`` | ``image`` |
    ``override``), the image cue, and the ground truth given (None without)."""

    used: bool
    source: str
    cue: ImageCue
    truth: bool | None


@dataclass(frozen=True)
class DecisionRecord:
    """One decision at ``t`` (s): Algorithms 1-2's output, the reference s* with psi_kd, the overtaking input."""

    t: float
    decision: Decision
    reference: Reference
    overtaking: Overtaking


class DecisionStage:
    """Algorithms 1-2 with their overtaking input; ``cue`` is ``truth`` or ``image``, ``override`` the
    manual value (None: none). Both may be changed between decisions (a node's parameters)."""

    def __init__(
        self, cfg: DecisionConfig, cue_cfg: ImageCueConfig, *, cue: str = "image", override: bool | None = None
    ) -> None:
        self.cfg = cfg
        self.cue_cfg = cue_cfg
        self.cue = check_cue(cue)
        self.override = override

    def overtaking(self, inp: DecisionInput) -> Overtaking:
        """The overtaking input at the instant of ``inp`` (see the module doc for the precedence)."""
        cue = image_overtaking_cue(inp.est, inp.size, psi=inp.psi, omega=inp.omega,
                                   own_velocity_ned=inp.own_velocity_ned, cfg=self.cue_cfg)
        if self.override is not None:
            return Overtaking(self.override, "override", cue, inp.truth)
        if self.cue == "image":
            return Overtaking(cue.overtaking, "image", cue, inp.truth)
        return Overtaking(bool(inp.truth), "truth", cue, inp.truth)

    def decide(self, inp: DecisionInput) -> DecisionRecord:
        """Algorithms 1-2 on the features and decision rates of ``inp.est`` with the overtaking input of
        :meth:`overtaking`; the reference is stamped ``inp.t`` with psi_kd = ``inp.psi`` wrapped. Raises
        :class:`~spiral_avoid.core.errors.InvalidInputError` on unusable features."""
        ov = self.overtaking(inp)
        est = inp.est
        d = decide(est.sigma, est.gamma, est.decision_sigma_dot, est.decision_gamma_dot, overtaking=ov.used,
                   cfg=self.cfg)
        return DecisionRecord(inp.t, d, Reference(inp.t, d.sigma_ref, d.gamma_ref, wrap(inp.psi)), ov)
