"""Frame conversions (spiral_avoid.core.frames): hand-computed cases, round trips, the defining property.

Hand computations: ENU (east, north, up) -> NED swaps the horizontal axes and negates up; FLU (forward,
left, up) -> FRD negates the lateral and vertical axes; an optical frame (z forward, x right, y down)
-> FRD is the permutation (z, x, y). A FLU body w.r.t. ENU at yaw 30 deg (nose 30 deg north of east)
and roll 10 deg (left side up, i.e. right wing down) is the FRD body w.r.t. NED at heading 60 deg (from
north towards east) and roll +10 deg (FRD: right wing down); REP-103's pitch (about y left) is minus
PX4's (about y right).
"""

from __future__ import annotations

import math
import random

import pytest

from spiral_avoid.core import frames
from spiral_avoid.core.geometry import euler_from_quaternion, quaternion_from_euler

D = math.radians


def close(a: tuple[float, ...], b: tuple[float, ...], tol: float = 1e-12) -> bool:
    return len(a) == len(b) and all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def same_rotation(a: frames.Quat, b: frames.Quat, tol: float = 1e-12) -> bool:
    """q and -q are the same rotation."""
    return close(a, b, tol) or close(a, tuple(-c for c in b), tol)


@pytest.mark.parametrize(("enu", "ned"), [
    ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # east
    ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),  # north
    ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),  # up
    ((1.0, 2.0, 3.0), (2.0, 1.0, -3.0)),
    ((-0.5, 4.0, -2.0), (4.0, -0.5, 2.0)),  # sinking 2 m/s: z_dot = +2 in NED
])
def test_enu_to_ned(enu: frames.Vec3, ned: frames.Vec3) -> None:
    assert frames.enu_to_ned(enu) == ned
    assert frames.ned_to_enu(ned) == enu


@pytest.mark.parametrize(("flu", "frd"), [
    ((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)),  # forward stays forward
    ((0.0, 1.0, 0.0), (0.0, -1.0, 0.0)),  # left is minus right
    ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),  # up is minus down
    ((0.1, -0.2, 0.3), (0.1, 0.2, -0.3)),  # a rate: +0.3 rad/s yaw left (REP-103) is -0.3 rad/s FRD yaw
])
def test_flu_to_frd(flu: frames.Vec3, frd: frames.Vec3) -> None:
    assert frames.flu_to_frd(flu) == frd
    assert frames.frd_to_flu(frd) == flu


@pytest.mark.parametrize(("optical", "frd"), [
    ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),  # along the optical axis: forward
    ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # image right: right
    ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),  # image down: down
    ((0.1, -0.2, 0.97), (0.97, 0.1, -0.2)),  # slightly right of and above the centre
])
def test_optical_to_frd(optical: frames.Vec3, frd: frames.Vec3) -> None:
    assert frames.optical_to_frd(optical) == frd
    assert frames.frd_to_optical(frd) == optical


# (roll, pitch, yaw) of FLU w.r.t. ENU (deg) -> (roll, pitch, yaw) of FRD w.r.t. NED (deg), by hand
EULER_CASES = [
    ((0.0, 0.0, 0.0), (0.0, 0.0, 90.0)),  # nose east: heading 90 deg
    ((0.0, 0.0, 90.0), (0.0, 0.0, 0.0)),  # nose north
    ((0.0, 0.0, 30.0), (0.0, 0.0, 60.0)),
    ((10.0, 0.0, 30.0), (10.0, 0.0, 60.0)),  # the brief's case: 30 deg yaw + 10 deg roll
    ((0.0, 15.0, 90.0), (0.0, -15.0, 0.0)),  # REP-103 pitch +15 (nose down) is PX4 pitch -15
    ((-20.0, -5.0, 180.0), (-20.0, 5.0, -90.0)),  # nose west
]


@pytest.mark.parametrize(("ros_deg", "px4_deg"), EULER_CASES)
def test_orientation_flu_enu_to_frd_ned_by_euler_angles(ros_deg: tuple[float, float, float],
                                                       px4_deg: tuple[float, float, float]) -> None:
    q = frames.flu_enu_to_frd_ned(quaternion_from_euler(*(D(a) for a in ros_deg)))
    assert same_rotation(q, quaternion_from_euler(*(D(a) for a in px4_deg)))
    roll, pitch, yaw = euler_from_quaternion(*q)
    assert (math.degrees(roll), math.degrees(pitch)) == pytest.approx(px4_deg[:2], abs=1e-9)
    assert math.degrees(yaw) == pytest.approx(px4_deg[2], abs=1e-9)


def test_imu_30_deg_yaw_10_deg_roll_flu_enu_gives_the_frd_ned_attitude() -> None:
    q_ros = quaternion_from_euler(D(10.0), 0.0, D(30.0))
    q = frames.flu_enu_to_frd_ned(q_ros)
    assert same_rotation(q, quaternion_from_euler(D(10.0), 0.0, D(60.0)))  # q and -q: one rotation
    # the body axes land where they should: the nose 60 deg from north towards east, level; the right
    # wing (FRD +y) 10 deg below the horizon
    nose = frames.quat_rotate(q, (1.0, 0.0, 0.0))
    assert close(nose, (math.cos(D(60.0)), math.sin(D(60.0)), 0.0))
    right = frames.quat_rotate(q, (0.0, 1.0, 0.0))
    assert right[2] == pytest.approx(math.sin(D(10.0)))  # NED z down: positive = below the horizon


def test_fixed_rotations_are_proper_and_their_own_inverse() -> None:
    for q in (frames.Q_NED_ENU, frames.Q_FLU_FRD):
        assert math.fsum(c * c for c in q) == pytest.approx(1.0)
        assert same_rotation(frames.quat_multiply(q, q), (0.0, 0.0, 0.0, 1.0))  # pi rotations
    for v in ((1.0, 2.0, 3.0), (-0.3, 0.0, 7.0)):
        assert close(frames.quat_rotate(frames.Q_NED_ENU, v), frames.enu_to_ned(v))
        assert close(frames.quat_rotate(frames.Q_FLU_FRD, v), frames.flu_to_frd(v))


def _random_quat(rng: random.Random) -> frames.Quat:
    return quaternion_from_euler(rng.uniform(-3.1, 3.1), rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1))


def test_converted_orientation_maps_converted_vectors() -> None:
    """The definition: for every body vector b, R' flu_to_frd(b) = enu_to_ned(R b)."""
    rng = random.Random(12)
    for _ in range(200):
        q = _random_quat(rng)
        b = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-2, 2))
        q2 = frames.flu_enu_to_frd_ned(q)
        assert close(frames.quat_rotate(q2, frames.flu_to_frd(b)), frames.enu_to_ned(frames.quat_rotate(q, b)),
                     1e-12)


def test_round_trips() -> None:
    rng = random.Random(3)
    for _ in range(200):
        v = (rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-5, 5))
        assert frames.ned_to_enu(frames.enu_to_ned(v)) == v
        assert frames.frd_to_flu(frames.flu_to_frd(v)) == v
        assert frames.frd_to_optical(frames.optical_to_frd(v)) == v
        q = _random_quat(rng)
        assert close(frames.frd_ned_to_flu_enu(frames.flu_enu_to_frd_ned(q)), q, 1e-15)
        assert math.fsum(c * c for c in frames.flu_enu_to_frd_ned(q)) == pytest.approx(1.0, abs=1e-14)


def test_quaternion_product_against_hand_values() -> None:
    i, j, k, one = (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0)
    assert frames.quat_multiply(i, j) == k
    assert frames.quat_multiply(j, i) == (0.0, 0.0, -1.0, 0.0)
    assert frames.quat_multiply(i, i) == (0.0, 0.0, 0.0, -1.0)
    assert frames.quat_multiply(one, k) == k
    # rotation 90 deg about z (yaw): x -> y
    qz = quaternion_from_euler(0.0, 0.0, math.pi / 2)
    assert close(frames.quat_rotate(qz, (1.0, 0.0, 0.0)), (0.0, 1.0, 0.0))


def test_covariance_flu_to_frd_flips_the_cross_terms_of_one_flipped_axis() -> None:
    cov = (1.0, 2.0, 3.0, 2.0, 5.0, 6.0, 3.0, 6.0, 9.0)
    assert frames.covariance_flu_to_frd(cov) == (1.0, -2.0, -3.0, -2.0, 5.0, 6.0, -3.0, 6.0, 9.0)
    unknown = (-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert frames.covariance_flu_to_frd(unknown) == unknown  # ROS' "not provided" survives


def test_non_finite_values_stay_non_finite() -> None:
    """The parsers after the conversion reject NaN; the conversion must not launder it into a number."""
    v = frames.enu_to_ned((math.nan, 1.0, 2.0))
    assert math.isnan(v[1]) and v[0] == 1.0
    q = frames.flu_enu_to_frd_ned((math.nan, 0.0, 0.0, 1.0))
    assert any(math.isnan(c) for c in q)
    assert frames.flu_enu_to_frd_ned((0.0, 0.0, 0.0, 0.0)) == (0.0, 0.0, 0.0, 0.0)  # zero stays zero: rejected
