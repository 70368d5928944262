"""Spherical image features and de-rotation (paper eqs. 13-20).

Frames are FRD (x forward, y right, z down). A unit bearing ``p`` maps to the features
``sigma = acos(p_z)`` in [0, pi] (colatitude from +z, so an object above the horizon has
``sigma > pi/2``) and ``gamma = atan2(p_y, p_x)`` in [-pi, pi] (azimuth from +x towards +y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spiral_avoid.core.errors import InvalidInputError

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]

MIN_BEARING_NORM = 1e-9
MIN_QUATERNION_NORM = 1e-6
"""A quaternion shorter than this has no direction: refused, not normalised."""


@dataclass(frozen=True)
class Features:
    """Spherical image features: colatitude ``sigma`` [0, pi] and azimuth ``gamma`` [-pi, pi], rad."""

    sigma: float
    gamma: float


def _finite_vector(v: ArrayLike, name: str) -> Vec3:
    arr = np.asarray(v, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise InvalidInputError(f"{name} must have 3 components, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} has a non-finite component: {arr.tolist()}")
    return arr


def _finite_angle(value: float, name: str) -> float:
    if not math.isfinite(value):
        raise InvalidInputError(f"{name} must be finite, got {value!r}")
    return float(value)


def unit_to_features(p: ArrayLike) -> Features:
    """Features of a bearing vector (any non-zero length; FRD)."""
    v = _finite_vector(p, "bearing")
    with np.errstate(over="ignore"):
        n = float(np.linalg.norm(v))
    if not math.isfinite(n):  # finite entries whose norm overflows (|v| > 1e154): scale first
        v = v / float(np.max(np.abs(v)))
        n = float(np.linalg.norm(v))
    if n < MIN_BEARING_NORM:
        raise InvalidInputError(f"bearing has zero length ({n:.3g})")
    v = v / n
    sigma = math.acos(max(-1.0, min(1.0, float(v[2]))))
    gamma = math.atan2(float(v[1]), float(v[0]))
    return Features(sigma, gamma)


def features_to_unit(sigma: float, gamma: float) -> Vec3:
    """Unit bearing of features (eq. 13 with r = 1), FRD."""
    _finite_angle(sigma, "sigma")
    _finite_angle(gamma, "gamma")
    s = math.sin(sigma)
    return np.array([s * math.cos(gamma), s * math.sin(gamma), math.cos(sigma)])


def rot_roll(phi: float) -> Mat3:
    """R(phi): rotation about body x by roll ``phi`` (rad), body -> level-pitched frame."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_pitch(theta: float) -> Mat3:
    """R(theta): rotation about y by pitch ``theta`` (rad)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_yaw(psi: float) -> Mat3:
    """R(psi): rotation about z by yaw ``psi`` (rad)."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mount_matrix(roll: float, pitch: float, yaw: float) -> Mat3:
    """Camera -> body rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` of the camera mount angles, rad."""
    return np.asarray(rot_yaw(yaw) @ rot_pitch(pitch) @ rot_roll(roll), dtype=float)


def mount_from_rpy(rpy: ArrayLike) -> Mat3 | None:
    """The mount of the ``camera_mount_rpy_rad`` parameter (roll, pitch, yaw, rad); None for a camera
    aligned with the body (all zero), which de-rotation then skips exactly."""
    angles = _finite_vector(rpy, "camera_mount_rpy_rad")
    return None if not np.any(angles) else mount_matrix(*(float(a) for a in angles))


def derotation_matrix(roll: float, pitch: float) -> Mat3:
    """oR_c = R(theta) R(phi) of eq. (19): camera/body frame -> level, yaw-aligned frame.

    ZYX Euler angles as an autopilot reports them: roll in [-pi, pi], pitch in [-pi/2, pi/2]
    (rad); anything else is not an attitude and raises :class:`InvalidInputError`."""
    _finite_angle(roll, "roll")
    _finite_angle(pitch, "pitch")
    if abs(roll) > math.pi or abs(pitch) > 0.5 * math.pi:
        raise InvalidInputError(
            f"attitude out of range: roll {roll!r} rad (|roll| <= pi), pitch {pitch!r} rad (|pitch| <= pi/2)"
        )
    return rot_pitch(pitch) @ rot_roll(roll)


def derotate_bearing(
    bearing_cam: ArrayLike,
    roll: float,
    pitch: float,
    *,
    mount: Mat3 | None = None,
) -> Features:
    """De-rotated features of a camera-frame bearing (eqs. 16-19).

    ``mount`` is the camera mounting rotation (camera -> body, FRD); identity when omitted. The
    bearing is first expressed in the body frame, then levelled with the measured roll and pitch.
    Raises :class:`InvalidInputError` for NaN/inf or zero-length bearings and a NaN or
    out-of-range attitude.
    """
    v = _finite_vector(bearing_cam, "bearing")
    if mount is not None:
        m = np.asarray(mount, dtype=float)
        if m.shape != (3, 3) or not np.all(np.isfinite(m)):
            raise InvalidInputError("mount must be a finite 3x3 rotation matrix")
        v = m @ v
    return unit_to_features(derotation_matrix(roll, pitch) @ v)


def rotate_into_camera(p_level: ArrayLike, roll: float, pitch: float, *, mount: Mat3 | None = None) -> Vec3:
    """Inverse of :func:`derotate_bearing`: a level-frame vector expressed in the camera frame."""
    v = derotation_matrix(roll, pitch).T @ _finite_vector(p_level, "vector")
    if mount is not None:
        v = np.asarray(mount, dtype=float).T @ v
    return np.asarray(v, dtype=float)


# --- attitude quaternions (ZYX Euler, FRD body w.r.t. NED, ROS order x, y, z, w) -------------------
def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles (rad) -> unit quaternion ``(x, y, z, w)`` of ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def euler_from_quaternion(x: float, y: float, z: float, w: float) -> tuple[float, float, float]:
    """Quaternion (any non-zero norm) -> ZYX Euler angles ``(roll, pitch, yaw)``, rad; yaw in [-pi, pi]."""
    if not all(math.isfinite(v) for v in (x, y, z, w)):
        raise InvalidInputError(f"attitude quaternion has a non-finite component: {(x, y, z, w)!r}")
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n < MIN_QUATERNION_NORM:
        raise InvalidInputError(f"attitude quaternion has (near) zero norm {n:.3g}")
    x, y, z, w = x / n, y / n, z / n, w / n
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw
