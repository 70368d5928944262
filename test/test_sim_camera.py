"""Simulated spherical camera: geometry, de-rotation exactness, noise statistics, frame schedule."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest

from spiral_avoid.core.angles import angle_diff
from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.geometry import derotate_bearing, rot_yaw, unit_to_features
from spiral_avoid.sim.camera import CameraConfig, SphericalCamera

CLEAN = CameraConfig(noise_enabled=False)


@dataclass(frozen=True)
class Pose:
    position: np.ndarray
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0


ORIGIN = np.zeros(3)


@pytest.mark.parametrize(
    ("pose", "target", "expected"),
    [
        (Pose(ORIGIN), (5.0, 0.0, 0.0), (1.0, 0.0, 0.0)),  # ahead
        (Pose(ORIGIN), (0.0, 3.0, 0.0), (0.0, 1.0, 0.0)),  # east = right when heading north
        (Pose(ORIGIN), (0.0, 0.0, 2.0), (0.0, 0.0, 1.0)),  # below
        (Pose(ORIGIN, yaw=math.pi / 2), (0.0, 4.0, 0.0), (1.0, 0.0, 0.0)),  # heading east
        # nose up: a target on the horizon ahead appears below the camera's x axis
        (Pose(ORIGIN, pitch=0.3), (1.0, 0.0, 0.0), (math.cos(0.3), 0.0, math.sin(0.3))),
        # right wing down: a target on the right horizon appears above
        (Pose(ORIGIN, roll=0.3), (0.0, 1.0, 0.0), (0.0, math.cos(0.3), -math.sin(0.3))),
    ],
)
def test_true_bearing_frames(pose: Pose, target: tuple[float, ...], expected: tuple[float, ...]) -> None:
    cam = SphericalCamera(CLEAN, np.random.default_rng(0))
    assert cam.observe(pose, target) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("mount", [(0.0, 0.0, 0.0), (0.05, -0.1, 0.2)])
def test_derotation_of_noise_free_observation_is_exact(mount: tuple[float, float, float]) -> None:
    cam = SphericalCamera(replace(CLEAN, mount_rpy_rad=mount), np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(500):
        pose = Pose(
            rng.uniform(-20, 20, 3),
            roll=float(rng.uniform(-0.6, 0.6)),
            pitch=float(rng.uniform(-0.6, 0.6)),
            yaw=float(rng.uniform(-math.pi, math.pi)),
        )
        target = rng.uniform(-20, 20, 3)
        b = cam.observe(pose, target)
        assert np.linalg.norm(b) == pytest.approx(1.0, abs=1e-12)
        f = derotate_bearing(b, pose.roll, pose.pitch, mount=cam.mount)
        truth = unit_to_features(rot_yaw(pose.yaw).T @ (target - pose.position))
        assert f.sigma == pytest.approx(truth.sigma, abs=1e-9)
        assert angle_diff(f.gamma, truth.gamma) == pytest.approx(0.0, abs=1e-9)


def test_feature_noise_statistics() -> None:
    cfg = CameraConfig(feature_noise_std_rad=0.04)
    cam = SphericalCamera(cfg, np.random.default_rng(2))
    pose = Pose(np.array([1.0, 2.0, -10.0]), roll=0.1, pitch=-0.05, yaw=0.4)
    target = np.array([15.0, 9.0, -11.0])
    truth = unit_to_features(cam.true_bearing(pose, target))
    errs = []
    for _ in range(20000):
        f = cam.observe_features(pose, target)
        errs.append((f.sigma - truth.sigma, angle_diff(f.gamma, truth.gamma)))
    e = np.array(errs)
    assert np.abs(e.mean(axis=0)).max() < 0.002
    assert e.std(axis=0) == pytest.approx([0.04, 0.04], rel=0.03)
    assert abs(np.corrcoef(e.T)[0, 1]) < 0.03  # independent axes


def test_noise_is_seeded() -> None:
    pose = Pose(ORIGIN)
    target = (3.0, 1.0, -0.5)
    a = [SphericalCamera(CameraConfig(), np.random.default_rng(5)).observe(pose, target) for _ in range(2)]
    c = SphericalCamera(CameraConfig(), np.random.default_rng(6)).observe(pose, target)
    assert np.array_equal(a[0], a[1])
    assert not np.allclose(a[0], c)


def test_frame_schedule() -> None:
    cam = SphericalCamera(CameraConfig(image_period_s=0.1, control_period_s=0.025), np.random.default_rng(0))
    due = [k for k in range(40) if cam.frame_due(k)]
    assert due == [0, 4, 8, 12, 16, 20, 24, 28, 32, 36]  # 10 Hz frames in a 40 Hz loop
    with pytest.raises(ParameterError):
        SphericalCamera(CameraConfig(image_period_s=0.03, control_period_s=0.025), np.random.default_rng(0))


def test_from_params_and_bad_geometry(params: dict[str, dict[str, Any]]) -> None:
    cfg = CameraConfig.from_params(params["quadrotor_sim"])
    assert cfg.feature_noise_std_rad == pytest.approx(0.04)
    cam = SphericalCamera(cfg, np.random.default_rng(0))
    assert cam.decimation == 4
    with pytest.raises(InvalidInputError):
        cam.observe(Pose(ORIGIN), ORIGIN)
    with pytest.raises(InvalidInputError):
        cam.observe(Pose(ORIGIN), (1.0, float("nan"), 0.0))
