"""Simulated spherical camera: the intruder's bearing in the camera frame with feature noise q_s.

The camera frame is FRD and, by default, coincides with the body frame (``mount`` is the
camera -> body rotation, identity when the mount angles are zero; the mount translation is neglected,
eq. 16). The true body-frame bearing uses the vehicle's full attitude, ZYX Euler (yaw, pitch, roll):
``b_body = (Rz(psi) Ry(theta) Rx(phi))^T (p_intruder - p_own)``. Noise ``q_s ~ N(0, std^2 I2)`` is
added to the camera-frame features ``[sigma, gamma]`` and the noisy features are returned as a unit
vector, which is what a detector on a spherical image reports. De-rotating a noise-free observation
with :func:`spiral_avoid.core.geometry.derotate_bearing` gives the level, yaw-aligned features.

The camera also renders the intruder's apparent angular size ``theta = 2 asin(L / 2r)`` (rad) of a
sphere of diameter ``L = intruder_size_m`` at range ``r`` (``pi`` once inside it), with relative
log-normal noise ``theta exp(n)``, ``n ~ N(0, camera_size_noise_std^2)`` drawn from its own
generator so the bearing noise sequence does not depend on it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.geometry import Features, mount_matrix, rot_pitch, rot_roll, rot_yaw, unit_to_features

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]


class AttitudePose(Protocol):
    """What the camera needs of the vehicle state (e.g. :class:`spiral_avoid.sim.plant.PlantState`)."""

    @property
    def position(self) -> Vec3: ...
    @property
    def roll(self) -> float: ...
    @property
    def pitch(self) -> float: ...
    @property
    def yaw(self) -> float: ...


@dataclass(frozen=True)
class CameraConfig:
    """Camera parameters. ``image_period_s`` must be a whole number of control periods."""

    feature_noise_std_rad: float = 0.04
    noise_enabled: bool = True
    mount_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    image_period_s: float = 0.1
    control_period_s: float = 0.025
    intruder_size_m: float = 0.5
    size_noise_std: float = 0.05

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> CameraConfig:
        """Build from ``load_params()["quadrotor_sim"]`` (the common ``/**`` keys merged in)."""
        try:
            rpy = [float(v) for v in p["camera_mount_rpy_rad"]]
            return cls(
                feature_noise_std_rad=float(p["camera_feature_noise_std_rad"]),
                noise_enabled=bool(p["feature_noise_enabled"]),
                mount_rpy_rad=(rpy[0], rpy[1], rpy[2]),
                image_period_s=float(p["image_period_s"]),
                control_period_s=float(p["control_period_s"]),
                intruder_size_m=float(p["intruder_size_m"]),
                size_noise_std=float(p["camera_size_noise_std"]),
            )
        except KeyError as exc:
            raise ParameterError(f"quadrotor_sim: missing camera parameter {exc}") from exc


def body_to_ned(roll: float, pitch: float, yaw: float) -> Mat3:
    """Body (FRD) -> NED rotation ``Rz(psi) Ry(theta) Rx(phi)`` (ZYX Euler), rad."""
    return rot_yaw(yaw) @ rot_pitch(pitch) @ rot_roll(roll)


def frame_decimation(image_period_s: float, control_period_s: float) -> int:
    """Control periods per camera frame (``T_i / T_s``, must be a whole number >= 1)."""
    ratio = image_period_s / control_period_s
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-6:
        raise ParameterError(
            f"image_period_s={image_period_s:g} s must be a whole multiple of "
            f"control_period_s={control_period_s:g} s"
        )
    return k


class SphericalCamera:
    """Bearing-only spherical camera with seeded feature noise."""

    def __init__(
        self, cfg: CameraConfig, rng: np.random.Generator, size_rng: np.random.Generator | None = None
    ) -> None:
        self.cfg = cfg
        self.rng = rng
        self.size_rng = size_rng if size_rng is not None else np.random.default_rng(0)
        self._size_std = cfg.size_noise_std if cfg.noise_enabled else 0.0
        self.mount: Mat3 = mount_matrix(*cfg.mount_rpy_rad)
        self.decimation = frame_decimation(cfg.image_period_s, cfg.control_period_s)
        self._std = cfg.feature_noise_std_rad if cfg.noise_enabled else 0.0

    def frame_due(self, step_index: int) -> bool:
        """True when control step ``step_index`` (0, 1, ...) also takes a camera frame (every T_i)."""
        return step_index % self.decimation == 0

    def true_bearing(self, own: AttitudePose, intruder_pos_ned: ArrayLike) -> Vec3:
        """Noise-free unit bearing of the intruder in the camera frame (FRD)."""
        rel = np.asarray(intruder_pos_ned, dtype=float).reshape(-1) - np.asarray(
            own.position, dtype=float
        ).reshape(-1)
        if rel.shape != (3,) or not np.all(np.isfinite(rel)):
            raise InvalidInputError(f"bad intruder or own position (relative {rel.tolist()})")
        n = float(np.linalg.norm(rel))
        if n < 1e-9:
            raise InvalidInputError("intruder coincides with the camera: bearing undefined")
        cam = self.mount.T @ (body_to_ned(own.roll, own.pitch, own.yaw).T @ rel)
        return np.asarray(cam / np.linalg.norm(cam), dtype=float)

    def observe(self, own_state: AttitudePose, intruder_pos_ned: ArrayLike) -> Vec3:
        """Noisy unit bearing in the camera frame: true features plus ``q_s`` in (sigma, gamma)."""
        b = self.true_bearing(own_state, intruder_pos_ned)
        if self._std == 0.0:
            return b
        f = unit_to_features(b)
        ds, dg = (self._std * self.rng.standard_normal(2)).tolist()
        sigma, gamma = f.sigma + ds, f.gamma + dg
        s = math.sin(sigma)
        return np.array([s * math.cos(gamma), s * math.sin(gamma), math.cos(sigma)])

    def observe_features(self, own_state: AttitudePose, intruder_pos_ned: ArrayLike) -> Features:
        """:meth:`observe` as camera-frame features (sigma wrapped into [0, pi])."""
        return unit_to_features(self.observe(own_state, intruder_pos_ned))

    def true_angular_size(self, own: AttitudePose, intruder_pos_ned: ArrayLike) -> float:
        """Noise-free apparent angular size of the intruder, rad (``pi`` within half its size)."""
        rel = np.asarray(intruder_pos_ned, dtype=float).reshape(-1) - np.asarray(own.position, dtype=float).reshape(-1)
        r = float(np.linalg.norm(rel))
        if not math.isfinite(r):
            raise InvalidInputError(f"bad intruder or own position (relative {rel.tolist()})")
        half = self.cfg.intruder_size_m / 2.0
        return math.pi if r <= half else 2.0 * math.asin(half / r)

    def observe_size(self, own_state: AttitudePose, intruder_pos_ned: ArrayLike) -> float:
        """Noisy apparent angular size, rad: ``theta exp(n)`` clipped to ``pi``."""
        theta = self.true_angular_size(own_state, intruder_pos_ned)
        if self._size_std == 0.0:
            return theta
        return min(math.pi, theta * math.exp(self._size_std * float(self.size_rng.standard_normal())))
