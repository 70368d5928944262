"""The ground-truth overtaking rule (CAR 162(3), ICAO Annex 2) on a table of geometries.

The intruder flies north (+x) at 0.2 m/s from the origin unless a row says otherwise; the own
vehicle's position and velocity are NED (m, m/s). Overtaking needs all three: behind the intruder,
within 70 deg of its plane of symmetry, and closing.
"""

from __future__ import annotations

import math

import pytest

from spiral_avoid.core.overtaking import is_overtaking, overtaking_geometry

NORTH = (0.2, 0.0, 0.0)


def at(bearing_from_tail_deg: float, r: float = 5.0) -> tuple[float, float, float]:
    """A position ``r`` m from the intruder, ``bearing_from_tail_deg`` off its tail (0 = dead astern)."""
    a = math.radians(180.0 - bearing_from_tail_deg)
    return (r * math.cos(a), r * math.sin(a), 0.0)


TABLE = [
    # (own position, own velocity, intruder velocity, overtaking, why)
    (at(0.0), (0.5, 0.0, 0.0), NORTH, True, "dead astern, faster: closing from the rear"),
    (at(60.0), (0.5, -0.3, 0.0), NORTH, True, "60 deg off the tail, closing"),
    (at(69.0), (0.5, -0.4, 0.0), NORTH, True, "just inside 70 deg, closing"),
    (at(75.0), (0.5, -0.4, 0.0), NORTH, False, "75 deg off the tail, closing: a wingtip light is visible"),
    (at(90.0), (0.1, -0.5, 0.0), NORTH, False, "abeam, converging: crossing, not overtaking"),
    (at(180.0), (-0.5, 0.0, 0.0), NORTH, False, "head-on: ahead of the intruder"),
    (at(0.0), (0.1, 0.0, 0.0), NORTH, False, "from behind but slower: opening"),
    (at(0.0), (0.2, 0.0, 0.0), NORTH, False, "from behind at the same speed: not closing"),
    ((-5.0, 0.0, -3.0), (0.5, 0.0, 0.0), NORTH, True, "from behind and above, closing (any height)"),
    (at(0.0), (0.5, 0.0, 0.0), (0.0, 0.0, 0.0), False, "a stationary intruder has no direction of flight"),
    (at(0.0, r=5.0), (0.0, 0.5, 0.0), (0.0, -0.2, 0.0), False, "intruder flies west: we are off its right side"),
]


@pytest.mark.parametrize(("own_p", "own_v", "int_v", "expected", "why"), TABLE, ids=[row[-1] for row in TABLE])
def test_car_162_3_overtaking_table(
    own_p: tuple[float, float, float], own_v: tuple[float, float, float], int_v: tuple[float, float, float],
    expected: bool, why: str,
) -> None:
    assert is_overtaking(own_p, own_v, (0.0, 0.0, 0.0), int_v) is expected, why


def test_the_three_conditions_are_reported_separately() -> None:
    g = overtaking_geometry(at(0.0), (0.1, 0.0, 0.0), (0.0, 0.0, 0.0), NORTH)
    assert g.behind and g.in_cone and not g.closing


def test_non_finite_input_is_an_error_not_a_verdict() -> None:
    with pytest.raises(ValueError):
        is_overtaking((math.nan, 0.0, 0.0), (0.5, 0.0, 0.0), (0.0, 0.0, 0.0), NORTH)
