"""Algorithms 1 and 2: every branch, the threshold edges and the danger-area edges."""

from __future__ import annotations

import math

import pytest

from spiral_avoid.core.decision import (
    AzimuthBranch,
    ColatitudeBranch,
    DecisionConfig,
    decide,
    decide_azimuth,
    decide_colatitude,
    in_danger_area,
)
from spiral_avoid.core.errors import InvalidInputError

CFG = DecisionConfig()
ETA = CFG.eta
OFF = math.radians(35.0)
H = math.pi / 2


def rate_for_product(x: float, product: float) -> float:
    """A rate r with x * r == product exactly in floating point (nudged by ulps)."""
    r = product / x
    for _ in range(64):
        p = x * r
        if p == product:
            return r
        r = math.nextafter(r, math.inf if (p < product) == (x > 0) else -math.inf)
    return product / x  # not representable exactly: the tests then check the side of eta


def _assert_same_side(actual: float, intended: float) -> None:
    """The product the algorithm sees is on the intended side of +-eta (exact when at +-eta)."""
    for edge in (ETA, -ETA):
        if intended == edge:
            assert actual == edge
        else:
            assert (actual > edge) == (intended > edge)


def sigma_case(shift: float, product: float) -> tuple[float, float]:
    sigma = H + shift
    return sigma, rate_for_product(sigma - H, product)


def test_eta_is_product_of_bounds(params: dict[str, dict[str, object]]) -> None:
    cfg = DecisionConfig.from_params(params["avoidance_decision"])
    assert cfg.eta == pytest.approx(0.04 * 0.04)
    assert cfg.sigma_offset_rad == pytest.approx(OFF)


# (shift of sigma from the horizon, product sigma_check, overtaking, branch, sigma_ref or None = keep sigma, rule)
COLATITUDE_TABLE = [
    (0.3, 2 * ETA, False, ColatitudeBranch.ABOVE_DIVERGENT, H + OFF, "CAR 161(1)"),
    (0.3, 2 * ETA, True, ColatitudeBranch.ABOVE_DIVERGENT, H + OFF, "CAR 161(1)"),
    (0.3, -2 * ETA, False, ColatitudeBranch.ABOVE_CONVERGENT, H - OFF, "CAR 161(1)"),
    (0.3, -2 * ETA, True, ColatitudeBranch.ABOVE_CONVERGENT, H - OFF, "CAR 161(1)"),
    (0.3, 0.0, True, ColatitudeBranch.ABOVE_STATIC_OVERTAKING, None, "CAR 162(4)"),
    (0.3, 0.0, False, ColatitudeBranch.ABOVE_STATIC, H - OFF, "CAR 161(1)"),
    (0.3, ETA, False, ColatitudeBranch.ABOVE_STATIC, H - OFF, "CAR 161(1)"),  # exactly +eta: not divergent
    (0.3, -ETA, False, ColatitudeBranch.ABOVE_STATIC, H - OFF, "CAR 161(1)"),  # exactly -eta: not convergent
    (0.3, ETA, True, ColatitudeBranch.ABOVE_STATIC_OVERTAKING, None, "CAR 162(4)"),
    (0.3, ETA * (1 + 1e-9), False, ColatitudeBranch.ABOVE_DIVERGENT, H + OFF, "CAR 161(1)"),
    (0.3, -ETA * (1 + 1e-9), False, ColatitudeBranch.ABOVE_CONVERGENT, H - OFF, "CAR 161(1)"),
    (0.0, 0.0, False, ColatitudeBranch.ABOVE_STATIC, H - OFF, "CAR 161(1)"),  # on the horizon
    (-0.3, 2 * ETA, False, ColatitudeBranch.BELOW_DIVERGENT, H - OFF, "CAR 161(1)"),
    (-0.3, -2 * ETA, False, ColatitudeBranch.BELOW_CONVERGENT, H + OFF, "CAR 161(1)"),
    (-0.3, 0.0, True, ColatitudeBranch.BELOW_STATIC_OVERTAKING, None, "CAR 162(4)"),
    (-0.3, 0.0, False, ColatitudeBranch.BELOW_STATIC, H + OFF, "CAR 161(1)"),
    (-0.3, ETA, False, ColatitudeBranch.BELOW_STATIC, H + OFF, "CAR 161(1)"),
    (-0.3, -ETA, True, ColatitudeBranch.BELOW_STATIC_OVERTAKING, None, "CAR 162(4)"),
    (-0.3, ETA * (1 + 1e-9), True, ColatitudeBranch.BELOW_DIVERGENT, H - OFF, "CAR 161(1)"),
    (-0.3, -ETA * (1 + 1e-9), True, ColatitudeBranch.BELOW_CONVERGENT, H + OFF, "CAR 161(1)"),
]


@pytest.mark.parametrize(("shift", "product", "overtaking", "branch", "sigma_ref", "rule"), COLATITUDE_TABLE)
def test_algorithm1_table(
    shift: float, product: float, overtaking: bool, branch: ColatitudeBranch, sigma_ref: float | None, rule: str
) -> None:
    if shift == 0.0:
        sigma, rate = H, 0.0
    else:
        sigma, rate = sigma_case(shift, product)
        _assert_same_side((sigma - H) * rate, product)
    d = decide_colatitude(sigma, rate, overtaking=overtaking, cfg=CFG)
    assert d.branch is branch
    assert d.sigma_ref == pytest.approx(sigma if sigma_ref is None else sigma_ref)
    assert d.rule == rule


def test_algorithm1_reaches_every_branch() -> None:
    assert {row[3] for row in COLATITUDE_TABLE} == set(ColatitudeBranch)


# (gamma, product gamma_check, overtaking, branch, gamma_ref or None = keep gamma, rule)
AZIMUTH_TABLE = [
    (0.0, 0.0, False, AzimuthBranch.DANGER_CONVERGENT, -H, "CAR 162(2)"),  # dead ahead, static: head-on
    (0.05, -2 * ETA, False, AzimuthBranch.DANGER_CONVERGENT, -H, "CAR 162(2)"),  # almost head-on, convergent
    (0.8, -2 * ETA, False, AzimuthBranch.DANGER_CONVERGENT, -H, "CAR 162(1)"),  # converging from the right
    (-0.8, -2 * ETA, False, AzimuthBranch.DANGER_CONVERGENT, -H, "CAR 162(1)"),  # converging from the left
    (0.8, -2 * ETA, True, AzimuthBranch.DANGER_CONVERGENT, -H, "CAR 162(3)"),  # overtaking
    (0.8, ETA * (1 - 1e-9), False, AzimuthBranch.DANGER_CONVERGENT, -H, "CAR 162(1)"),  # just below eta
    (0.8, ETA, False, AzimuthBranch.DANGER_DIVERGENT_RIGHT, H, "CAR 161(1)"),  # exactly eta: divergent
    (-0.8, ETA, False, AzimuthBranch.DANGER_DIVERGENT_LEFT, -H, "CAR 161(1)"),
    (0.8, 2 * ETA, True, AzimuthBranch.DANGER_DIVERGENT_RIGHT, H, "CAR 161(1)"),
    (-0.8, 2 * ETA, False, AzimuthBranch.DANGER_DIVERGENT_LEFT, -H, "CAR 161(1)"),
    (math.nextafter(H, 0.0), 2 * ETA, False, AzimuthBranch.DANGER_DIVERGENT_RIGHT, H, "CAR 161(1)"),  # inner edge of D
    (math.nextafter(-H, 0.0), -2 * ETA, False, AzimuthBranch.DANGER_CONVERGENT, -H, "CAR 162(1)"),
    (H, -2 * ETA, False, AzimuthBranch.OUTSIDE, None, "CAR 161(2)"),  # edge of D is outside
    (-H, -2 * ETA, False, AzimuthBranch.OUTSIDE, None, "CAR 161(2)"),
    (2.5, -2 * ETA, False, AzimuthBranch.OUTSIDE, None, "CAR 161(2)"),
    (-3.0, 2 * ETA, True, AzimuthBranch.OUTSIDE, None, "CAR 161(2)"),
]


@pytest.mark.parametrize(("gamma", "product", "overtaking", "branch", "gamma_ref", "rule"), AZIMUTH_TABLE)
def test_algorithm2_table(
    gamma: float, product: float, overtaking: bool, branch: AzimuthBranch, gamma_ref: float | None, rule: str
) -> None:
    rate = 0.0 if gamma == 0.0 else rate_for_product(gamma, product)
    _assert_same_side(gamma * rate, product)
    d = decide_azimuth(gamma, rate, overtaking=overtaking, cfg=CFG)
    assert d.branch is branch
    assert d.gamma_ref == pytest.approx(gamma if gamma_ref is None else gamma_ref)
    assert d.rule == rule


def test_algorithm2_reaches_every_branch() -> None:
    assert {row[3] for row in AZIMUTH_TABLE} == set(AzimuthBranch)


def test_danger_area_edges() -> None:
    assert in_danger_area(0.0)
    assert in_danger_area(math.nextafter(H, 0.0)) and in_danger_area(math.nextafter(-H, 0.0))
    assert not in_danger_area(H) and not in_danger_area(-H) and not in_danger_area(math.pi)
    assert in_danger_area(2 * math.pi + 0.1)  # wrapped


def test_head_on_explanation_names_the_rule() -> None:
    d = decide(H, 0.0, 0.0, -0.01)
    assert d.gamma_ref == pytest.approx(-H)
    assert "CAR 162(2)" in d.explanation and "head-on" in d.explanation
    assert d.as_dict()["azimuth_branch"] == "danger/convergent"


def test_outside_danger_area_means_no_movement() -> None:
    d = decide(1.2, 2.0, 0.0, 0.01)
    assert d.gamma_ref == 2.0


@pytest.mark.parametrize(
    "args",
    [
        (math.nan, 0.0, 0.0, 0.0),
        (H, math.inf, 0.0, 0.0),
        (H, 0.0, math.nan, 0.0),
        (H, 0.0, 0.0, -math.inf),
        (-0.1, 0.0, 0.0, 0.0),
        (3.5, 0.0, 0.0, 0.0),
    ],
)
def test_bad_inputs_raise(args: tuple[float, float, float, float]) -> None:
    with pytest.raises(InvalidInputError):
        decide(*args)
