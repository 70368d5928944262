"""The overtaking cue from the image (``spiral_avoid.core.image_cue``), on exact kinematics.

Every case flies an own vehicle and an intruder on straight lines (NED), renders what the camera
would see without noise (level-frame features, the apparent size of a 0.5 m sphere), runs it
through the same filters as the pipeline (FeatureRateFilter, SizeRateFilter, default parameters)
until the decision filter is ready (k_d), and compares the cue with the ground-truth rule
(``is_overtaking`` on the true states at k_d).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from numpy.typing import NDArray

from spiral_avoid.core.image_cue import (
    REASONS,
    ImageCue,
    ImageCueConfig,
    image_overtaking_cue,
    line_of_sight,
    range_rate_ratio,
)
from spiral_avoid.core.overtaking import is_overtaking, overtaking_geometry
from spiral_avoid.core.params import load_params
from spiral_avoid.core.rates import FeatureEstimate, FeatureRateFilter, RateFilterConfig
from spiral_avoid.core.size_rate import SizeEstimate, SizeFilterConfig, SizeRateFilter

SIZE_M = 0.5
FRAME_S = 0.1


def rz(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Geometry:
    """Straight-line own and intruder motion (NED, m, m/s); own heading psi0 + omega t (rad, rad/s)."""

    own_p0: tuple[float, float, float]
    own_v: tuple[float, float, float]
    int_p0: tuple[float, float, float]
    int_v: tuple[float, float, float]
    psi0: float = 0.0
    omega: float = 0.0

    def at(self, t: float) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        own = np.add(self.own_p0, np.multiply(self.own_v, t))
        intr = np.add(self.int_p0, np.multiply(self.int_v, t))
        return own, intr, self.psi0 + self.omega * t

    def truth(self, t: float) -> bool:
        own, intr, _ = self.at(t)
        return is_overtaking(own, self.own_v, intr, self.int_v)


@dataclass(frozen=True)
class AtKd:
    t: float
    features: FeatureEstimate
    size: SizeEstimate | None
    psi: float


def fly_to_kd(g: Geometry, *, sizes: bool = True) -> AtKd:
    """Frames at 10 Hz through the pipeline's filters until the decision filter is ready."""
    p = load_params()["feature_ingest"]
    ff = FeatureRateFilter(RateFilterConfig.from_params(p))
    sf = SizeRateFilter(SizeFilterConfig.from_params(p))
    size: SizeEstimate | None = None
    for k in range(200):
        t = k * FRAME_S
        own, intr, psi = g.at(t)
        rel = intr - own
        r = float(np.linalg.norm(rel))
        u = rz(psi).T @ (rel / r)  # level, yaw-aligned frame
        est = ff.update(t, math.acos(float(u[2])), math.atan2(float(u[1]), float(u[0])))
        if sizes:
            size = sf.update(t, 2.0 * math.asin(SIZE_M / (2.0 * r)))
        if est.ready:
            return AtKd(t, est, size, psi)
    raise AssertionError("the decision filter never became ready")


def cue(g: Geometry, *, nominal: float = SIZE_M, sizes: bool = True, velocity: bool = True) -> tuple[ImageCue, AtKd]:
    k = fly_to_kd(g, sizes=sizes)
    c = image_overtaking_cue(k.features, k.size, psi=k.psi, omega=g.omega,
                             own_velocity_ned=g.own_v if velocity else None,
                             cfg=ImageCueConfig(nominal_intruder_size_m=nominal))
    assert c.reason in REASONS
    return c, k


# Own vehicle northbound at 0.5 m/s (the geometries are clear cases of each kind).
FROM_BEHIND = Geometry((0, 0, -10), (0.5, 0, 0), (3.0, 0.4, -10.2), (0.1, 0.02, 0))
ABEAM = Geometry((0, 0, -10), (0, 0.5, 0), (0.0, 3.0, -10), (0.3, 0, 0), psi0=math.pi / 2)
HEAD_ON = Geometry((0, 0, -10), (0.5, 0, 0), (5.0, 0.3, -10), (-0.4, 0, 0))
OPENING = Geometry((0, 0, -10), (0.5, 0, 0), (3.0, 0.3, -10), (0.9, 0, 0))


def test_from_behind_within_70_deg_and_closing_is_overtaking() -> None:
    c, k = cue(FROM_BEHIND)
    assert FROM_BEHIND.truth(k.t)
    assert c.overtaking and c.reason == "overtaking", c.detail
    assert c.closing and c.behind and c.in_cone
    # with the true size as nominal size the image recovers the intruder's velocity
    assert c.intruder_velocity_ned is not None
    assert np.allclose(c.intruder_velocity_ned, FROM_BEHIND.int_v, atol=0.03)


def test_yaw_rate_is_accounted_for() -> None:
    """The level frame turns with the heading: the same encounter flown while yawing at 0.1 rad/s."""
    yawing = replace(FROM_BEHIND, omega=0.1)
    c, k = cue(yawing)
    assert c.overtaking, c.detail
    assert c.intruder_velocity_ned is not None
    assert np.allclose(c.intruder_velocity_ned, yawing.int_v, atol=0.03)
    # ignoring the turn would see the intruder 0.1 rad/s x 2.6 m = 0.26 m/s off sideways
    wrong = image_overtaking_cue(k.features, k.size, psi=k.psi, omega=0.0, own_velocity_ned=yawing.own_v)
    assert wrong.intruder_velocity_ned is not None
    assert abs(wrong.intruder_velocity_ned[1] - yawing.int_v[1]) > 0.2


def test_abeam_is_not_overtaking() -> None:
    c, k = cue(ABEAM)
    assert not ABEAM.truth(k.t)
    assert c.closing  # approaching, but from the intruder's side
    assert not c.overtaking and c.reason == "outside_cone", c.detail


def test_head_on_is_not_overtaking() -> None:
    c, k = cue(HEAD_ON)
    assert not HEAD_ON.truth(k.t)
    assert c.closing
    assert not c.overtaking and c.reason == "not_behind", c.detail


def test_from_behind_but_opening_is_not_overtaking() -> None:
    c, k = cue(OPENING)
    assert not OPENING.truth(k.t)
    own, intr, _ = OPENING.at(k.t)
    assert overtaking_geometry(own, OPENING.own_v, intr, OPENING.int_v).behind  # behind it, yet it pulls away
    assert c.expansion_rate_per_s < 0.0
    assert not c.overtaking and c.reason == "not_closing" and c.closing is False, c.detail


def test_no_size_or_no_velocity_or_not_ready_is_false_with_a_reason() -> None:
    c, k = cue(FROM_BEHIND, sizes=False)
    assert not c.overtaking and c.reason == "no_size"
    c, _ = cue(FROM_BEHIND, velocity=False)
    assert not c.overtaking and c.reason == "no_velocity"
    assert k.size is None
    young = SizeEstimate(k.t, 0.1, 0.5, 0.01, frames=2, ready=False)
    c = image_overtaking_cue(k.features, young, psi=k.psi, omega=0.0, own_velocity_ned=FROM_BEHIND.own_v)
    assert not c.overtaking and c.reason == "size_not_ready"
    assert not image_overtaking_cue(None, young, psi=0.0, omega=0.0, own_velocity_ned=(0, 0, 0)).overtaking


@pytest.mark.parametrize("bad", [
    {"psi": math.nan}, {"omega": math.inf}, {"own_velocity_ned": (0.5, math.nan, 0.0)}, {"own_velocity_ned": (1.0,)},
])
def test_non_finite_input_is_false_never_a_traceback(bad: dict[str, object]) -> None:
    _, k = cue(FROM_BEHIND)
    args: dict[str, object] = {"psi": k.psi, "omega": 0.0, "own_velocity_ned": FROM_BEHIND.own_v, **bad}
    c = image_overtaking_cue(k.features, k.size, **args)  # type: ignore[arg-type]
    assert not c.overtaking and c.reason == "bad_input"
    nan_size = replace(k.size, expansion_rate_per_s=math.nan) if k.size is not None else None
    c = image_overtaking_cue(k.features, nan_size, psi=k.psi, omega=0.0, own_velocity_ned=FROM_BEHIND.own_v)
    assert not c.overtaking and c.reason == "bad_input"


@pytest.mark.parametrize("g", [FROM_BEHIND, ABEAM, HEAD_ON, OPENING], ids=["behind", "abeam", "head-on", "opening"])
@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_a_nominal_size_off_by_2x_still_gets_closing_right(g: Geometry, factor: float) -> None:
    right, k = cue(g)
    off, _ = cue(g, nominal=factor * SIZE_M)
    own, intr, _ = g.at(k.t)
    truly_closing = float((own - intr) @ np.subtract(g.own_v, g.int_v)) < 0.0
    assert off.closing is right.closing is truly_closing
    assert off.range_rate_per_s == right.range_rate_per_s  # r_dot / r: no size in it
    assert off.nominal_range_m == pytest.approx(factor * right.nominal_range_m)
    assert right.nominal_range_m == pytest.approx(float(np.linalg.norm(intr - own)), rel=0.01)


def test_a_size_error_moves_only_the_heading_part_of_the_verdict() -> None:
    """v_hat_int = v_own + k (v_int - v_own) for a nominal size k times the true one: an intruder taken
    for half its size is still seen flying ahead (overtaking); one taken for twice its size is seen
    flying towards us (0.1 - 2 x 0.4 = -0.3 m/s north), which flips "from the rear", never "closing"."""
    half, _ = cue(FROM_BEHIND, nominal=0.5 * SIZE_M)
    assert half.overtaking and half.intruder_velocity_ned is not None
    assert half.intruder_velocity_ned[0] == pytest.approx(0.5 + 0.5 * (0.1 - 0.5), abs=0.02)
    double, _ = cue(FROM_BEHIND, nominal=2.0 * SIZE_M)
    assert double.closing and not double.overtaking and double.reason == "not_behind"
    assert double.intruder_velocity_ned is not None
    assert double.intruder_velocity_ned[0] == pytest.approx(0.5 + 2.0 * (0.1 - 0.5), abs=0.08)  # 2x the filter lag


def test_line_of_sight_rate_and_range_rate_match_finite_differences() -> None:
    g = replace(FROM_BEHIND, omega=0.2, psi0=0.7)
    t, h = 1.0, 1e-6

    def features(tt: float) -> tuple[float, float, NDArray[np.float64], float]:
        own, intr, psi = g.at(tt)
        rel = intr - own
        u = rz(psi).T @ (rel / np.linalg.norm(rel))
        return math.acos(float(u[2])), math.atan2(float(u[1]), float(u[0])), rel, psi

    s0, g0, rel, psi = features(t)
    s1, g1, rel1, _ = features(t + h)
    lam, lam_dot = line_of_sight(s0, g0, (s1 - s0) / h, (g1 - g0) / h, psi, g.omega)
    lam1 = rel1 / np.linalg.norm(rel1)
    assert np.allclose(lam, rel / np.linalg.norm(rel), atol=1e-12)
    assert np.allclose(lam_dot, (lam1 - lam) / h, atol=1e-5)
    # theta = 2 asin(L / 2r): r_dot / r from d ln(theta)/dt, exactly (not only for small theta)
    r0, r1 = float(np.linalg.norm(rel)), float(np.linalg.norm(rel1))
    for size in (0.5, 2.0):
        th0, th1 = 2 * math.asin(size / (2 * r0)), 2 * math.asin(size / (2 * r1))
        e = (math.log(th1) - math.log(th0)) / h
        assert range_rate_ratio(th0, e) == pytest.approx((r1 - r0) / h / r0, rel=1e-4)
