"""The overtaking cue from the image alone, at the decision instant k_d (paper Section IV.A).

The paper assumes "a qualitative measure of the rate of change of object size" tells whether the
object is being overtaken. This module makes that cue from what the vehicle has: the de-rotated
features and the decision filter's rates (:class:`~spiral_avoid.core.rates.FeatureEstimate`), the
apparent-size estimate (:class:`~spiral_avoid.core.size_rate.SizeEstimate`), and what the
autopilot knows of the vehicle itself (heading ``psi``, yaw rate ``omega``, velocity NED). It
applies the same rule as the simulator's ground truth, :func:`spiral_avoid.core.overtaking.is_overtaking`,
to estimated states.

Geometry (NED world frame; level, yaw-aligned FRD image frame):

- line of sight ``u = [sin s cos g, sin s sin g, cos s]`` in the level frame (``s`` = sigma,
  colatitude from +z down; ``g`` = gamma, azimuth from +x towards +y), ``lam = Rz(psi) u`` in NED;
- its world-frame rate ``lam_dot = Rz(psi) (du/ds s_dot + du/dg g_dot + omega z x u)``: the level
  frame turns with the heading, so a line of sight fixed in NED has ``g_dot = -omega`` (``omega``
  is the heading rate; the body yaw rate stands in for it in near-level flight);
- the apparent size of a sphere of diameter ``L`` at range ``r`` is ``theta = 2 asin(L / 2r)``, so
  the expansion rate ``e = d ln(theta)/dt`` gives ``r_dot / r = -e theta / (2 tan(theta / 2))``
  (``-e`` for small ``theta``): **range-free**, no size needed;
- relative velocity ``v_int - v_own = r_dot lam + r lam_dot = r ((r_dot/r) lam + lam_dot)``: known
  up to the unknown range ``r``.

Closing (``r_dot < 0``) is ``e > 0`` and does not depend on any size or range: the cue requires a
*confident* expansion, ``e > k std(e)`` with ``k = overtaking_expansion_sigmas`` (2 by default,
:attr:`SizeEstimate.growing`). "From the rear, within 70 deg of the intruder's plane of symmetry"
needs the intruder's direction of flight ``v_int = v_own + r ((r_dot/r) lam + lam_dot)``, which
does depend on ``r``. The range is estimated from the apparent size with a *nominal* intruder size
(``nominal_intruder_size_m``): ``r_hat = L_nom / (2 sin(theta / 2))``. That nominal size is the
cue's only prior; it scales the range used for this cue and nothing else (never the control, which
uses the fixed ``r*``), and a wrong one (an intruder twice or half as big) leaves the closing part
unchanged. It moves the estimated heading less the more the intruder's own speed dominates the
own vehicle's (``v_hat_int = v_own + k (v_int - v_own)`` for a size off by ``k``).

A cue that cannot be computed (no size yet, size filter not ready, no own velocity, non-finite
input) is ``False`` with the reason. Pure Python, no rclpy.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.overtaking import overtaking_geometry
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.size_rate import SizeEstimate

CUES = ("truth", "image")
"""Values of ``avoidance_decision.overtaking_cue``: the simulator's ground truth, or this module."""

REASONS = (
    "overtaking", "no_features", "no_size", "size_not_ready", "no_velocity", "bad_input",
    "not_closing", "no_heading", "not_behind", "outside_cone",
)
"""Every ``ImageCue.reason``: ``overtaking`` when the cue is True, else why not."""


@dataclass(frozen=True)
class ImageCueConfig:
    """Nominal intruder size (m, only for the heading part) and the expansion confidence (std multiples)."""

    nominal_intruder_size_m: float = 0.5
    expansion_sigmas: float = 2.0

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> ImageCueConfig:
        """From ``load_params()["avoidance_decision"]``."""
        return cls(
            nominal_intruder_size_m=float(p["nominal_intruder_size_m"]),
            expansion_sigmas=float(p["overtaking_expansion_sigmas"]),
        )


def check_cue(cue: str) -> str:
    """``cue`` if it is one of :data:`CUES`; raises :class:`ParameterError` otherwise."""
    if cue not in CUES:
        raise ParameterError(f"overtaking_cue must be one of {', '.join(CUES)}, got {cue!r}")
    return cue


@dataclass(frozen=True)
class ImageCue:
    """The image cue at k_d and how it came about (NaN / None where not computed).

    ``reason`` is one of :data:`REASONS`, ``detail`` the same in words. ``expansion_rate_per_s``
    and ``expansion_std_per_s``: ``d ln(theta)/dt`` and its std (1/s); ``range_rate_per_s``:
    ``r_dot / r`` (1/s); ``nominal_range_m``: the range from the nominal size (m);
    ``intruder_velocity_ned``: the estimated intruder velocity (m/s, NED), ``intruder_heading_rad``
    its direction of flight (rad from north towards east) and ``intruder_speed_mps`` its
    horizontal speed; ``closing`` (a confident expansion, ``e > k std(e)``), ``behind``, ``in_cone``:
    the rule's conditions on the estimated states.
    """

    overtaking: bool
    reason: str
    detail: str
    expansion_rate_per_s: float = math.nan
    expansion_std_per_s: float = math.nan
    range_rate_per_s: float = math.nan
    nominal_range_m: float = math.nan
    intruder_velocity_ned: tuple[float, float, float] | None = None
    intruder_heading_rad: float = math.nan
    intruder_speed_mps: float = math.nan
    closing: bool | None = None
    behind: bool | None = None
    in_cone: bool | None = None

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (NaN as None)."""
        out: dict[str, Any] = {}
        for key, v in self.__dict__.items():
            out[key] = None if isinstance(v, float) and not math.isfinite(v) else v
        if self.intruder_velocity_ned is not None:
            out["intruder_velocity_ned"] = list(self.intruder_velocity_ned)
        return out


def _rz(psi: float) -> NDArray[np.float64]:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def line_of_sight(sigma: float, gamma: float, sigma_dot: float, gamma_dot: float, psi: float,
                  omega: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unit line of sight to the intruder in NED and its rate (1/s), from level-frame features (rad),
    their rates (rad/s), the heading ``psi`` (rad) and the yaw rate ``omega`` (rad/s)."""
    ss, cs, sg, cg = math.sin(sigma), math.cos(sigma), math.sin(gamma), math.cos(gamma)
    u = np.array([ss * cg, ss * sg, cs])
    du = np.array([cs * cg, cs * sg, -ss]) * sigma_dot + np.array([-ss * sg, ss * cg, 0.0]) * gamma_dot
    turn = omega * np.array([-u[1], u[0], 0.0])  # omega z x u: the level frame turns with the heading
    r = _rz(psi)
    return r @ u, r @ (du + turn)


def range_rate_ratio(angular_size_rad: float, expansion_rate_per_s: float) -> float:
    """``r_dot / r`` (1/s) of a sphere seen under ``theta`` (rad) growing at ``e = d ln(theta)/dt`` (1/s)."""
    half = 0.5 * angular_size_rad
    factor = angular_size_rad / (2.0 * math.tan(half)) if half < 0.5 * math.pi - 1e-9 else 0.0
    return -expansion_rate_per_s * factor


def nominal_range(angular_size_rad: float, nominal_size_m: float) -> float:
    """Range (m) at which a sphere of ``nominal_size_m`` looks ``theta`` (rad) wide: ``L / (2 sin(theta/2))``."""
    return nominal_size_m / (2.0 * math.sin(0.5 * angular_size_rad))


def _finite(*values: float) -> bool:
    return all(isinstance(v, float | int) and math.isfinite(v) for v in values)


def image_overtaking_cue(
    features: FeatureEstimate | None,
    size: SizeEstimate | None,
    *,
    psi: float,
    omega: float,
    own_velocity_ned: Sequence[float] | NDArray[np.float64] | None,
    cfg: ImageCueConfig | None = None,
) -> ImageCue:
    """The overtaking cue from the image at k_d (see the module docstring); never raises.

    ``features``: de-rotated features and decision rates; ``size``: the apparent-size estimate at
    the same instant; ``psi`` heading (rad), ``omega`` yaw rate (rad/s), ``own_velocity_ned`` (m/s).
    """
    c = cfg or ImageCueConfig()
    if features is None:
        return ImageCue(False, "no_features", "no features yet")
    if size is None:
        return ImageCue(False, "no_size", "no apparent size of the intruder received")
    e, e_std = size.expansion_rate_per_s, size.expansion_std_per_s
    known = ImageCue(False, "", "", expansion_rate_per_s=e, expansion_std_per_s=e_std)
    if not size.ready:
        return replace(known, reason="size_not_ready", detail=f"size filter not ready ({size.frames} frames)")
    if own_velocity_ned is None:
        return replace(known, reason="no_velocity", detail="no own velocity from the autopilot")
    v_own = np.asarray(own_velocity_ned, dtype=float).reshape(-1)
    f = features
    inputs = (f.sigma, f.gamma, f.decision_sigma_dot, f.decision_gamma_dot, psi, omega, e, e_std,
              size.angular_size_rad, c.nominal_intruder_size_m)
    if v_own.shape != (3,) or not np.all(np.isfinite(v_own)) or not _finite(*inputs) or size.angular_size_rad <= 0.0:
        return replace(known, reason="bad_input", detail="a non-finite or out-of-range input")
    rho = range_rate_ratio(size.angular_size_rad, e)
    r_hat = nominal_range(size.angular_size_rad, c.nominal_intruder_size_m)
    lam, lam_dot = line_of_sight(f.sigma, f.gamma, f.decision_sigma_dot, f.decision_gamma_dot, psi, omega)
    v_int = v_own + r_hat * (rho * lam + lam_dot)
    try:
        geo = overtaking_geometry(np.zeros(3), v_own, r_hat * lam, v_int)
    except ValueError as exc:  # cannot happen with the finite inputs above; never raise
        return replace(known, reason="bad_input", detail=str(exc))
    speed = math.hypot(float(v_int[0]), float(v_int[1]))
    confident = e > c.expansion_sigmas * e_std
    est = replace(
        known,
        range_rate_per_s=rho,
        nominal_range_m=r_hat,
        intruder_velocity_ned=(float(v_int[0]), float(v_int[1]), float(v_int[2])),
        intruder_heading_rad=math.atan2(float(v_int[1]), float(v_int[0])),
        intruder_speed_mps=speed,
        closing=confident,
        behind=geo.behind,
        in_cone=geo.in_cone,
    )
    if not confident:
        why = f"not closing confidently: expansion {e:.4f} 1/s <= {c.expansion_sigmas:g} x std {e_std:.4f} 1/s"
        return replace(est, reason="not_closing", detail=why)
    if not geo.has_heading:
        return replace(est, reason="no_heading", detail=f"intruder has no direction of flight ({speed:.3f} m/s)")
    if not geo.behind:
        return replace(est, reason="not_behind", detail="own vehicle is not behind the intruder")
    if not geo.in_cone:
        return replace(est, reason="outside_cone", detail="more than 70 deg off the intruder's plane of symmetry")
    if not geo.overtaking:  # e > 0 makes the rule's closing condition hold too; only theta = pi (inside) does not
        return replace(est, reason="not_closing", detail="no range rate at this apparent size")
    detail = f"overtaking: closing at {e:.4f} 1/s, from the rear of an intruder flying {speed:.2f} m/s"
    return replace(est, overtaking=True, reason="overtaking", detail=detail)
