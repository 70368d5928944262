"""Avoidance decision at first detection k_d: Algorithms 1 (colatitude) and 2 (azimuth).

Inputs are de-rotated features ``s = [sigma, gamma]`` (rad) and rates ``s_dot`` (rad/s). The
decision threshold is ``eta = vs_s * vs_sdot``. Algorithm 1 works on the colatitude shifted to the
horizon, ``sigma - pi/2``, which is positive for an object above the horizon (FRD: colatitude from
+z down, so "above" means ``sigma > pi/2``). Its "below horizon" branch is the reciprocal of the
"above" branch: divergent keeps the object on its side, convergent lets it cross.

Boundary conventions (stated once, tested): products exactly at ``+eta`` or ``-eta`` count as
static/centreline in Algorithm 1 (the paper's ``>`` and ``<`` are strict); in Algorithm 2 a product
exactly ``eta`` counts as divergent (the paper's ``< eta`` is strict). ``gamma = +-pi/2`` is outside
the danger area ``D = (-pi/2, pi/2)``. An object exactly on the horizon (``sigma = pi/2``) uses the
"above" branch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError

HALF_PI = math.pi / 2


class ColatitudeBranch(StrEnum):
    """Which line of Algorithm 1 fired."""

    ABOVE_DIVERGENT = "above/divergent"
    ABOVE_CONVERGENT = "above/convergent"
    ABOVE_STATIC_OVERTAKING = "above/static/overtaking"
    ABOVE_STATIC = "above/static"
    BELOW_DIVERGENT = "below/divergent"
    BELOW_CONVERGENT = "below/convergent"
    BELOW_STATIC_OVERTAKING = "below/static/overtaking"
    BELOW_STATIC = "below/static"


class AzimuthBranch(StrEnum):
    """Which line of Algorithm 2 fired."""

    DANGER_CONVERGENT = "danger/convergent"
    DANGER_DIVERGENT_LEFT = "danger/divergent/left"
    DANGER_DIVERGENT_RIGHT = "danger/divergent/right"
    OUTSIDE = "outside"


@dataclass(frozen=True)
class DecisionConfig:
    """Thresholds of the decision: vs_s (rad), vs_sdot (rad/s), sigma_o* (rad), head-on cone (rad)."""

    feature_bound_rad: float = 0.04
    rate_bound_radps: float = 0.04
    sigma_offset_rad: float = math.radians(35.0)
    head_on_half_angle_rad: float = math.radians(10.0)

    @property
    def eta(self) -> float:
        """eta = vs_s * vs_sdot, rad^2/s."""
        return self.feature_bound_rad * self.rate_bound_radps

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> DecisionConfig:
        """From ``load_params()["avoidance_decision"]``."""
        return cls(
            feature_bound_rad=float(p["feature_bound_rad"]),
            rate_bound_radps=float(p["rate_bound_radps"]),
            sigma_offset_rad=float(p["sigma_offset_rad"]),
            head_on_half_angle_rad=float(p["head_on_half_angle_rad"]),
        )


@dataclass(frozen=True)
class ColatitudeDecision:
    """Algorithm 1 result: reference colatitude (rad), branch, aircraft action and rule."""

    sigma_ref: float
    branch: ColatitudeBranch
    action: str
    rule: str


@dataclass(frozen=True)
class AzimuthDecision:
    """Algorithm 2 result: reference azimuth (rad), branch, aircraft action and rule."""

    gamma_ref: float
    branch: AzimuthBranch
    action: str
    rule: str


@dataclass(frozen=True)
class Decision:
    """Both algorithms' result: ``s* = [sigma_ref, gamma_ref]`` and a human-readable explanation."""

    sigma_ref: float
    gamma_ref: float
    colatitude: ColatitudeDecision
    azimuth: AzimuthDecision
    eta: float

    @property
    def branch(self) -> str:
        """Compact branch label, e.g. ``"above/convergent | danger/convergent"``."""
        return f"{self.colatitude.branch.value} | {self.azimuth.branch.value}"

    @property
    def explanation(self) -> str:
        """One line naming both branches, the aircraft actions, the rules and s* in degrees."""
        return (
            f"colatitude {self.colatitude.branch.value}: {self.colatitude.action} ({self.colatitude.rule}), "
            f"sigma*={math.degrees(self.sigma_ref):.1f} deg; "
            f"azimuth {self.azimuth.branch.value}: {self.azimuth.action} ({self.azimuth.rule}), "
            f"gamma*={math.degrees(self.gamma_ref):.1f} deg"
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form."""
        return {
            "sigma_ref": self.sigma_ref,
            "gamma_ref": self.gamma_ref,
            "colatitude_branch": self.colatitude.branch.value,
            "azimuth_branch": self.azimuth.branch.value,
            "colatitude_rule": self.colatitude.rule,
            "azimuth_rule": self.azimuth.rule,
            "branch": self.branch,
            "explanation": self.explanation,
        }


def _check(name: str, v: float) -> float:
    if not math.isfinite(v):
        raise InvalidInputError(f"decision input {name} must be finite, got {v!r}")
    return float(v)


def decide_colatitude(sigma: float, sigma_dot: float, *, overtaking: bool, cfg: DecisionConfig) -> ColatitudeDecision:
    """Algorithm 1. ``sigma`` in [0, pi] (rad), ``sigma_dot`` (rad/s)."""
    _check("sigma", sigma)
    _check("sigma_dot", sigma_dot)
    if not 0.0 <= sigma <= math.pi:
        raise InvalidInputError(f"sigma must lie in [0, pi], got {sigma!r}")
    eta, off = cfg.eta, cfg.sigma_offset_rad
    shifted = sigma - HALF_PI
    product = shifted * sigma_dot
    if shifted >= 0.0:  # above the horizon (or on it)
        if product > eta:
            return ColatitudeDecision(
                HALF_PI + off,
                ColatitudeBranch.ABOVE_DIVERGENT,
                "no crossing: keep the object above, pass below",
                "CAR 161(1)",
            )
        if product < -eta:
            return ColatitudeDecision(
                HALF_PI - off,
                ColatitudeBranch.ABOVE_CONVERGENT,
                "allow crossing: climb, the object passes below",
                "CAR 161(1)",
            )
        if overtaking:
            return ColatitudeDecision(
                sigma,
                ColatitudeBranch.ABOVE_STATIC_OVERTAKING,
                "no movement: overtaking, do not climb or dive",
                "CAR 162(4)",
            )
        return ColatitudeDecision(
            HALF_PI - off, ColatitudeBranch.ABOVE_STATIC, "allow crossing: climb, the object passes below", "CAR 161(1)"
        )
    # below the horizon: reciprocal logic
    if product > eta:
        return ColatitudeDecision(
            HALF_PI - off,
            ColatitudeBranch.BELOW_DIVERGENT,
            "no crossing: keep the object below, pass above",
            "CAR 161(1)",
        )
    if product < -eta:
        return ColatitudeDecision(
            HALF_PI + off,
            ColatitudeBranch.BELOW_CONVERGENT,
            "allow crossing: descend, the object passes above",
            "CAR 161(1)",
        )
    if overtaking:
        return ColatitudeDecision(
            sigma,
            ColatitudeBranch.BELOW_STATIC_OVERTAKING,
            "no movement: overtaking, do not climb or dive",
            "CAR 162(4)",
        )
    return ColatitudeDecision(
        HALF_PI + off, ColatitudeBranch.BELOW_STATIC, "allow crossing: descend, the object passes above", "CAR 161(1)"
    )


def in_danger_area(gamma: float) -> bool:
    """True for ``-pi/2 < gamma < pi/2`` (rad, wrapped)."""
    g = wrap(gamma)
    return -HALF_PI < g < HALF_PI


def decide_azimuth(gamma: float, gamma_dot: float, *, overtaking: bool, cfg: DecisionConfig) -> AzimuthDecision:
    """Algorithm 2. ``gamma`` (rad, wrapped to [-pi, pi)), ``gamma_dot`` (rad/s)."""
    _check("gamma", gamma)
    _check("gamma_dot", gamma_dot)
    g = wrap(gamma)
    if not in_danger_area(g):
        return AzimuthDecision(g, AzimuthBranch.OUTSIDE, "no movement: outside the danger area", "CAR 161(2)")
    product = g * gamma_dot
    if product < cfg.eta:
        if overtaking:
            rule = "CAR 162(3)"
            why = "overtaking: alter heading to the right"
        elif abs(g) <= cfg.head_on_half_angle_rad:
            rule = "CAR 162(2)"
            why = "head-on: alter heading to the right"
        elif g > 0.0:
            rule = "CAR 162(1)"
            why = "converging with the other on the right: give way, pass behind it"
        else:
            rule = "CAR 162(1)"
            why = "converging from the left: turn right to avert collision"
        return AzimuthDecision(-HALF_PI, AzimuthBranch.DANGER_CONVERGENT, f"allow crossing: {why}", rule)
    if g < 0.0:
        return AzimuthDecision(
            -HALF_PI,
            AzimuthBranch.DANGER_DIVERGENT_LEFT,
            "no crossing: diverging on the left, keep it on the left",
            "CAR 161(1)",
        )
    return AzimuthDecision(
        HALF_PI,
        AzimuthBranch.DANGER_DIVERGENT_RIGHT,
        "no crossing: diverging on the right, keep it on the right",
        "CAR 161(1)",
    )


def decide(
    sigma: float,
    gamma: float,
    sigma_dot: float,
    gamma_dot: float,
    *,
    overtaking: bool = False,
    cfg: DecisionConfig | None = None,
) -> Decision:
    """Run both algorithms at k_d; returns the reference features and the explanation."""
    c = cfg or DecisionConfig()
    col = decide_colatitude(sigma, sigma_dot, overtaking=overtaking, cfg=c)
    azi = decide_azimuth(gamma, gamma_dot, overtaking=overtaking, cfg=c)
    return Decision(col.sigma_ref, azi.gamma_ref, col, azi, c.eta)
