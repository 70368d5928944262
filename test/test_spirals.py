"""Conical-spiral properties of section III (Fig. 2 and 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spiral_avoid.core.spirals import simulate_spiral

DT = 0.025


def test_static_apex_quarter_turn_keeps_range() -> None:
    traj = simulate_spiral((0.0, 0.0), (1.0, 1.0), v=0.1, dt=DT, steps=4000, alpha_ref=math.pi / 2)
    r0 = math.sqrt(2.0)
    assert np.allclose(traj.r, r0, atol=1e-12)  # eq. (4) with cos(pi/2) = 0
    assert np.max(np.abs(traj.geometric_range - r0)) < 5e-3  # discretisation accuracy
    assert np.allclose(traj.alpha, math.pi / 2)


@pytest.mark.parametrize(
    ("alpha", "opens"),
    [
        (17 * math.pi / 32, True),
        (15 * math.pi / 32, False),
        (-17 * math.pi / 32, True),
        (-15 * math.pi / 32, False),
        (31 * math.pi / 32, True),
    ],
)
def test_static_apex_opens_or_closes(alpha: float, opens: bool) -> None:
    traj = simulate_spiral((0.0, 0.0), (1.0, 1.0), v=0.1, dt=DT, steps=800, alpha_ref=alpha)
    r = traj.geometric_range
    diffs = np.diff(r)
    if opens:  # |alpha| > pi/2: range increases
        assert r[-1] > r[0] and np.all(diffs > -1e-9)
    else:  # |alpha| < pi/2: range decreases
        assert r[-1] < r[0] and np.all(diffs < 1e-9)


@pytest.mark.parametrize("k", range(8))
def test_dynamic_apex_faster_vehicle_never_collides(k: int) -> None:
    """Fig. 4: |v| = 1 > |v_t|, alpha = pi/2, eight apex headings: the frames never meet."""
    phi = k * math.pi / 4
    traj = simulate_spiral((1.0, 1.0), (0.0, 0.0), v=1.0, dt=0.01, steps=3000, alpha_ref=math.pi / 2, v_t=0.5, phi=phi)
    assert traj.geometric_range.min() > 0.25
    assert traj.r.min() > 0.25
    # eq. (10)'s range converges to the geometric range at first order in T_s
    fine = simulate_spiral(
        (1.0, 1.0), (0.0, 0.0), v=1.0, dt=0.001, steps=30000, alpha_ref=math.pi / 2, v_t=0.5, phi=phi
    )
    err_coarse = np.max(np.abs(traj.r - traj.geometric_range))
    err_fine = np.max(np.abs(fine.r - fine.geometric_range))
    assert err_fine < 0.02 and err_coarse / err_fine > 5.0


def test_dynamic_apex_slower_vehicle_cannot_hold_spiral() -> None:
    """Fig. 5: |v| <= |v_t|: the apex escapes, no complete rotation around it."""
    traj = simulate_spiral(
        (0.0, 0.0),
        (1.0, 1.0),
        v=0.5,
        dt=0.01,
        steps=3000,
        alpha_ref=math.pi / 2,
        v_t=1.0,
        phi=5 * math.pi / 4 + math.pi / 8,
    )
    assert traj.geometric_range[-1] > 3 * traj.geometric_range[0]
    assert abs(traj.psi[-1] - traj.psi[0]) < 2 * math.pi
