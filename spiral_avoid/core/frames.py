"""Frame conventions and the pure conversions between them (no rclpy).

The project works in PX4's convention (PX4 ROS 2 user guide, "ROS 2 and PX4 frame conventions"):
body FRD (x forward, y right, z down) w.r.t. a local NED world (x north, y east, z down). ROS
(REP-103 "Standard Units of Measure and Coordinate Conventions", REP-105 "Coordinate Frames for
Mobile Platforms") uses body FLU (x forward, y left, z up, ``base_link``) w.r.t. ENU (x east,
y north, z up, ``odom`` / ``map``), and optical camera frames (``*_optical_frame``: z forward,
x right, y down).

Every map here is a proper rotation (determinant +1), so it applies unchanged to vectors and to
angular rates (pseudo-vectors), and it is its own inverse except :func:`optical_to_frd`.
Quaternions are ``(x, y, z, w)``, as :mod:`spiral_avoid.nodes.messages` and ROS messages order
them; an orientation quaternion maps body vectors into the world frame. Non-finite inputs pass
through unchanged in kind (NaN in, NaN out): the parsers that follow reject them.
"""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
"""Quaternion ``(x, y, z, w)``."""

_H = math.sqrt(0.5)
Q_NED_ENU: Quat = (_H, _H, 0.0, 0.0)
"""Rotation taking ENU coordinates to NED: pi about the axis (1, 1, 0)/sqrt(2) (PX4's and MAVROS'
``NED_ENU_Q``, there built as ``quaternion_from_euler(pi, 0, pi/2)``)."""
Q_FLU_FRD: Quat = (1.0, 0.0, 0.0, 0.0)
"""Rotation taking FRD coordinates to FLU (and back): pi about x (MAVROS' ``AIRCRAFT_BASELINK_Q``)."""


def quat_multiply(a: Quat, b: Quat) -> Quat:
    """Hamilton product ``a * b`` of ``(x, y, z, w)`` quaternions (rotation ``b`` first, then ``a``)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def quat_rotate(q: Quat, v: Vec3) -> Vec3:
    """Rotate vector ``v`` by the unit quaternion ``q`` (``q v q*``)."""
    x, y, z, w = q
    # v' = v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z)
    cx, cy, cz = y * v[2] - z * v[1], z * v[0] - x * v[2], x * v[1] - y * v[0]
    return (
        v[0] + 2.0 * (w * cx + y * cz - z * cy),
        v[1] + 2.0 * (w * cy + z * cx - x * cz),
        v[2] + 2.0 * (w * cz + x * cy - y * cx),
    )


def enu_to_ned(v: Vec3) -> Vec3:
    """World vector or rate ENU (east, north, up) -> NED (north, east, down); same units."""
    return (v[1], v[0], -v[2])


def ned_to_enu(v: Vec3) -> Vec3:
    """World vector or rate NED -> ENU; same units (the map is its own inverse)."""
    return (v[1], v[0], -v[2])


def flu_to_frd(v: Vec3) -> Vec3:
    """Body vector or angular rate FLU (forward, left, up) -> FRD (forward, right, down); same units."""
    return (v[0], -v[1], -v[2])


def frd_to_flu(v: Vec3) -> Vec3:
    """Body vector or angular rate FRD -> FLU; same units (the map is its own inverse)."""
    return (v[0], -v[1], -v[2])


def optical_to_frd(v: Vec3) -> Vec3:
    """Camera vector in an optical frame (z forward, x right, y down) -> the same camera's FRD frame."""
    return (v[2], v[0], v[1])


def frd_to_optical(v: Vec3) -> Vec3:
    """Camera vector FRD -> optical (z forward, x right, y down); inverse of :func:`optical_to_frd`."""
    return (v[1], v[2], v[0])


def flu_enu_to_frd_ned(q: Quat) -> Quat:
    """Orientation of body FLU w.r.t. ENU (REP-103, ``sensor_msgs/Imu`` in ``base_link``) -> orientation of
    body FRD w.r.t. NED (the project's, PX4's): ``q_NED_ENU * q * q_FLU_FRD``. Norm is preserved."""
    return quat_multiply(quat_multiply(Q_NED_ENU, q), Q_FLU_FRD)


def frd_ned_to_flu_enu(q: Quat) -> Quat:
    """Orientation of body FRD w.r.t. NED -> body FLU w.r.t. ENU; inverse of :func:`flu_enu_to_frd_ned`."""
    # Both fixed rotations are their own inverses up to sign (pi rotations), so the same product inverts.
    return quat_multiply(quat_multiply(Q_NED_ENU, q), Q_FLU_FRD)


def covariance_flu_to_frd(cov: tuple[float, ...] | list[float]) -> tuple[float, ...]:
    """Row-major 3x3 covariance of a body FLU vector (or of roll, pitch, yaw) -> FRD: ``F C F``,
    ``F = diag(1, -1, -1)``. Element 0 is unchanged, so ROS' "-1: not provided" marker survives."""
    sign = (1.0, -1.0, -1.0)
    return tuple(float(c) * sign[i // 3] * sign[i % 3] for i, c in enumerate(cov))
