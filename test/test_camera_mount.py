"""A non-zero camera mount gives the same features in the node, the in-process pipeline (campaign) and
offline replay: each de-rotates through ``camera_mount_rpy_rad`` (issue: the mount was once applied by
the node only)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
from node_harness import Harness, sim_time_overrides
from sensor_msgs.msg import JointState

from spiral_avoid.campaign.encounter_run import EncounterRunner
from spiral_avoid.core.geometry import mount_matrix
from spiral_avoid.core.params import load_params
from spiral_avoid.core.pipeline import AvoidancePipeline
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.feature_ingest import FeatureIngestNode
from spiral_avoid.sim.encounters import EncounterConfig, generate_encounter

MOUNT = (0.05, -0.3, 0.4)  # roll, pitch, yaw of the camera on the body, rad
SIGMA, GAMMA = 1.25, 0.6  # level-frame features of the object
ATTITUDE = (0.2, -0.1, 1.1)


def rot(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def camera_bearing() -> np.ndarray:
    """The object's bearing in the mounted camera's frame (written independently of the core)."""
    level = np.array([math.sin(SIGMA) * math.cos(GAMMA), math.sin(SIGMA) * math.sin(GAMMA), math.cos(SIGMA)])
    roll, pitch, yaw = ATTITUDE
    body = rot(roll, pitch, yaw).T @ (rot(0.0, 0.0, yaw) @ level)
    return np.asarray(rot(*MOUNT).T @ body, dtype=float)


def params_with_mount(mount: tuple[float, float, float]) -> dict[str, dict]:
    p = {k: dict(v) for k, v in load_params().items()}
    p["quadrotor_sim"]["camera_mount_rpy_rad"] = list(mount)
    return p


def test_mount_matrix_is_the_independent_rotation() -> None:
    assert np.allclose(mount_matrix(*MOUNT), rot(*MOUNT), atol=1e-15)


def test_the_pipeline_derotates_through_the_parameters_mount() -> None:
    """What the campaign and offline replay run: a pipeline built from the parameters."""
    pipe = AvoidancePipeline(params_with_mount(MOUNT))
    est = pipe.on_frame(0.0, camera_bearing(), ATTITUDE[0], ATTITUDE[1])
    assert est is not None
    assert (est.sigma, est.gamma) == (pytest.approx(SIGMA, abs=1e-9), pytest.approx(GAMMA, abs=1e-9))
    unmounted = AvoidancePipeline(params_with_mount((0.0, 0.0, 0.0))).on_frame(
        0.0, camera_bearing(), ATTITUDE[0], ATTITUDE[1]
    )
    assert unmounted is not None and abs(unmounted.sigma - SIGMA) > 0.05  # the mount matters here


def test_a_campaign_flight_with_a_mounted_camera_sees_what_an_aligned_one_sees() -> None:
    """Noise-free camera: the mount changes only the camera frame, so the pipeline's features, the
    decision and k_d are those of the aligned camera."""
    enc = generate_encounter("collision", 150, EncounterConfig.from_params(load_params()["quadrotor_sim"]))
    logs = []
    for mount in ((0.0, 0.0, 0.0), MOUNT):
        p = params_with_mount(mount)
        p["quadrotor_sim"]["feature_noise_enabled"] = False
        logs.append(EncounterRunner(p).fly(enc, record=True))
    aligned, mounted = logs
    assert mounted.k_d == aligned.k_d and mounted.decision is not None and aligned.decision is not None
    assert mounted.decision.branch == aligned.decision.branch
    n = min(len(aligned.sigma), 40)
    assert np.allclose(mounted.sigma[:n], aligned.sigma[:n], atol=1e-6, equal_nan=True)
    assert np.allclose(mounted.gamma[:n], aligned.gamma[:n], atol=1e-6, equal_nan=True)


@pytest.fixture
def node_rig() -> Iterator[tuple[Harness, FeatureIngestNode, list[JointState]]]:
    with Harness() as h:
        node = FeatureIngestNode(
            context=h.context, parameter_overrides=sim_time_overrides(camera_mount_rpy_rad=list(MOUNT))
        )
        h.add(node)
        yield h, node, h.collect(topics.FEATURES, JointState)


def test_the_node_derotates_through_the_same_mount(
    node_rig: tuple[Harness, FeatureIngestNode, list[JointState]],
) -> None:
    h, node, feats = node_rig
    t = 3.0
    h.set_time(t, wait_for=[node])
    h.publish_attitude(t, *ATTITUDE)
    assert h.spin_until(lambda: node.attitudes.latest() is not None)
    h.publish_bearing(t, camera_bearing())
    assert h.spin_until(lambda: len(feats) >= 1)
    pipe = AvoidancePipeline(params_with_mount(MOUNT)).on_frame(t, camera_bearing(), ATTITUDE[0], ATTITUDE[1])
    assert pipe is not None
    assert feats[-1].position[0] == pytest.approx(pipe.sigma, abs=1e-6) == pytest.approx(SIGMA, abs=1e-6)
    assert feats[-1].position[1] == pytest.approx(pipe.gamma, abs=1e-6)
