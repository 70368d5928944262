"""Node test of ``feature_ingest``: de-rotation, rate convergence, rejection of bad input."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from node_harness import Harness, counter, node_status, sim_time_overrides, stamp_s, start_and_interrupt, status_value
from numpy.typing import NDArray
from sensor_msgs.msg import JointState

from spiral_avoid.core.geometry import euler_from_quaternion, quaternion_from_euler
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.feature_ingest import FeatureIngestNode
from spiral_avoid.nodes.stamps import time_msg

NAME = "feature_ingest"
Rig = tuple[Harness, FeatureIngestNode, list[JointState], list[DiagnosticArray]]


def rx(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def ry(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rz(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def camera_bearing(sigma: float, gamma: float, roll: float, pitch: float, yaw: float) -> NDArray[np.float64]:
    """Bearing in the (body = camera) frame of an object at level-frame features (sigma, gamma).

    Written independently of the core: body -> NED is Rz(yaw) Ry(pitch) Rx(roll); the level frame
    is NED rotated by the yaw only.
    """
    p_level = np.array([math.sin(sigma) * math.cos(gamma), math.sin(sigma) * math.sin(gamma), math.cos(sigma)])
    p_ned = rz(yaw) @ p_level
    return np.asarray((rz(yaw) @ ry(pitch) @ rx(roll)).T @ p_ned, dtype=float)


def quat_rotate(q: tuple[float, float, float, float], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotate ``v`` by the unit quaternion ``q`` = (x, y, z, w) with Hamilton products."""
    x, y, z, w = q
    u = np.array([x, y, z])
    return np.asarray(v + 2.0 * np.cross(u, np.cross(u, v) + w * v), dtype=float)


def test_quaternion_convention_is_body_to_ned_zyx() -> None:
    roll, pitch, yaw = 0.3, -0.2, 2.5
    q = quaternion_from_euler(roll, pitch, yaw)
    R = rz(yaw) @ ry(pitch) @ rx(roll)
    for v in np.eye(3):
        assert np.allclose(quat_rotate(q, v), R @ v, atol=1e-12)
    assert np.allclose(euler_from_quaternion(*q), (roll, pitch, yaw), atol=1e-12)
    # any norm is accepted, the sign of q does not matter
    assert np.allclose(euler_from_quaternion(*(-2.0 * c for c in q)), (roll, pitch, yaw), atol=1e-12)


@pytest.fixture
def rig() -> Iterator[Rig]:
    with Harness() as h:
        node = FeatureIngestNode(context=h.context, parameter_overrides=sim_time_overrides(diagnostics_period_s=0.05))
        h.add(node)
        feats = h.collect(topics.FEATURES, JointState)
        diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
        yield h, node, feats, diags


def send_frame(
    h: Harness,
    node: FeatureIngestNode,
    t: float,
    bearing: NDArray[np.float64] | list[float],
    roll: float,
    pitch: float,
    yaw: float,
) -> None:
    """Advance sim time to ``t``, publish the attitude and (once the node has it) the bearing."""
    h.set_time(t, wait_for=[node])
    h.publish_attitude(t, roll, pitch, yaw)
    assert h.spin_until(lambda: node.attitudes.latest() is not None and node.attitudes.latest().t == pytest.approx(t))
    h.publish_bearing(t, bearing)


def test_bearing_from_rolled_and_pitched_body_is_derotated(rig: Rig) -> None:
    h, node, feats, _ = rig
    sigma0, gamma0 = 1.2, 0.8  # object 21 deg below the horizon, 46 deg to the right
    attitudes = [(0.35, -0.25, 0.7), (-0.3, 0.2, -2.0), (0.1, 0.4, 3.0), (0.0, 0.0, 0.0)]
    for i, (roll, pitch, yaw) in enumerate(attitudes):
        t = 20.0 + 0.1 * i
        send_frame(h, node, t, camera_bearing(sigma0, gamma0, roll, pitch, yaw), roll, pitch, yaw)
        assert h.spin_until(lambda n=i + 1: len(feats) >= n), f"frame {i} not published"
        msg = feats[-1]
        assert list(msg.name) == ["sigma", "gamma"]
        assert stamp_s(msg.header.stamp) == pytest.approx(t, abs=1e-9)
        # the raw camera-frame features differ a lot from the level ones ...
        raw_sigma = math.acos(camera_bearing(sigma0, gamma0, roll, pitch, yaw)[2])
        if i < 3:
            assert abs(raw_sigma - sigma0) > 0.05
        # ... the published ones do not
        assert msg.position[0] == pytest.approx(sigma0, abs=1e-6)
        assert msg.position[1] == pytest.approx(gamma0, abs=1e-6)
        assert msg.velocity[0] == pytest.approx(0.0, abs=1e-6)
        assert msg.velocity[1] == pytest.approx(0.0, abs=1e-6)
        assert msg.effort[1] == i + 1


def test_rates_converge_for_a_moving_target(rig: Rig) -> None:
    h, node, feats, _ = rig
    sigma_dot, gamma_dot = 0.03, -0.05  # rad/s in the level frame
    n = 40
    for i in range(n):
        t = 5.0 + 0.1 * i
        roll, pitch = 0.2 * math.sin(0.7 * i), 0.1 * math.cos(0.5 * i)  # the body wobbles
        b = camera_bearing(1.3 + sigma_dot * (t - 5.0), 0.4 + gamma_dot * (t - 5.0), roll, pitch, 0.3)
        send_frame(h, node, t, b, roll, pitch, 0.3)
        assert h.spin_until(lambda k=i + 1: len(feats) >= k)
    ready = [m.effort[0] for m in feats]
    min_frames = int(node.params["min_frames_for_rate"])
    first = ready.index(1.0)  # ready once warmed up and the decision rates are certain enough ...
    assert first >= min_frames - 1
    assert ready == [0.0] * first + [1.0] * (n - first)  # ... and it stays ready
    assert all(len(m.effort) == 5 for m in feats)
    assert feats[first].effort[4] <= float(node.params["rate_bound_radps"]) < feats[first - 1].effort[4]
    last = feats[-1]
    t_end = 0.1 * (n - 1)
    assert last.position[0] == pytest.approx(1.3 + sigma_dot * t_end, abs=1e-3)
    assert last.position[1] == pytest.approx(0.4 + gamma_dot * t_end, abs=1e-3)
    assert last.velocity[0] == pytest.approx(sigma_dot, abs=2e-3)
    assert last.velocity[1] == pytest.approx(gamma_dot, abs=2e-3)
    assert last.effort[2] == pytest.approx(sigma_dot, abs=2e-3)  # the decision filter's rates too
    assert last.effort[3] == pytest.approx(gamma_dot, abs=2e-3)
    # the error shrinks: late estimates are better than the early ones
    early = abs(feats[2].velocity[1] - gamma_dot)
    assert abs(last.velocity[1] - gamma_dot) < early


def test_nan_bearing_and_missing_attitude_are_rejected_then_node_recovers(rig: Rig) -> None:
    h, node, feats, diags = rig
    good = camera_bearing(1.4, -0.3, 0.0, 0.0, 0.0)
    h.set_time(10.0, wait_for=[node])
    # 1. a bearing before any attitude
    h.publish_bearing(10.0, good)
    assert h.spin_until(lambda: counter(diags, NAME, "rejected_no_attitude") == 1)
    # 2. a NaN bearing (with a valid attitude present)
    h.publish_attitude(10.0)
    assert h.spin_until(lambda: node.attitudes.latest() is not None)
    h.publish_bearing(10.0, [math.nan, 0.0, 1.0])
    assert h.spin_until(lambda: counter(diags, NAME, "rejected_nonfinite_bearing") == 1)
    # 3. an attitude too old for the bearing (0.5 s > attitude_max_age_s)
    h.set_time(10.5, wait_for=[node])
    h.publish_bearing(10.5, good)
    assert h.spin_until(lambda: counter(diags, NAME, "rejected_no_attitude") == 2)
    assert feats == []
    # 4. the node keeps working
    send_frame(h, node, 10.6, good, 0.0, 0.0, 0.0)
    assert h.spin_until(lambda: len(feats) == 1)
    assert feats[0].position[0] == pytest.approx(1.4, abs=1e-6)
    assert feats[0].position[1] == pytest.approx(-0.3, abs=1e-6)
    assert all(math.isfinite(v) for v in (*feats[0].position, *feats[0].velocity))
    assert h.spin_until(lambda: counter(diags, NAME, "features_published") == 1)
    assert counter(diags, NAME, "rejected_nonfinite_bearing") == 1


def test_executable_starts_and_stops_on_sigint() -> None:
    rc, out = start_and_interrupt("spiral_avoid.nodes.feature_ingest", NAME)
    assert rc == 0, out
    assert "Traceback" not in out


def test_a_bearing_is_paired_with_the_attitude_of_its_instant_still_queued_behind_it(rig: Rig) -> None:
    """A node that fell behind may run a frame's callback before the attitude of the same stamp, sent
    first, was taken: the frame takes the queued attitudes before it pairs (otherwise it would use the
    sample 20 ms older, within ``attitude_max_age_s``, and de-rotate with the wrong roll)."""
    h, node, feats, _ = rig
    sigma0, gamma0, t = 1.2, 0.8, 30.0
    # the object still at (sigma0, gamma0), the body level 20 ms before the frame
    send_frame(h, node, t - 0.02, camera_bearing(sigma0, gamma0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0)
    assert h.spin_until(lambda: len(feats) >= 1)
    h.set_time(t, wait_for=[node])
    roll, pitch = 0.35, -0.25
    h.publish_attitude(t, roll, pitch, 0.0)  # queued: the executor is not spun until the frame is in
    p = camera_bearing(sigma0, gamma0, roll, pitch, 0.0)
    msg = Vector3Stamped()
    msg.header.stamp = time_msg(t)
    msg.vector.x, msg.vector.y, msg.vector.z = (float(v) for v in p)
    time.sleep(0.2)  # the attitude reaches the node's reader queue
    node.on_bearing(msg)  # the frame's callback runs first
    assert h.spin_until(lambda: len(feats) >= 2)
    assert stamp_s(feats[-1].header.stamp) == pytest.approx(t, abs=1e-9)
    assert feats[-1].position[0] == pytest.approx(sigma0, abs=1e-6)
    assert feats[-1].position[1] == pytest.approx(gamma0, abs=1e-6)


def size_msg(t: float, theta: float) -> JointState:
    """CAMERA_ANGULAR_SIZE as quadrotor_sim publishes it (built by hand, so NaN can be sent)."""
    msg = JointState()
    msg.header.stamp = time_msg(t)
    msg.header.frame_id = topics.CAMERA_FRAME
    msg.name = [topics.SIZE_NAME]
    msg.position = [theta]
    return msg


def test_sizes_are_paired_with_their_bearing_by_stamp_and_filtered(rig: Rig) -> None:
    """An intruder closing at 0.3 m/s from 4 m, dead ahead: each frame's size is fused with the bearing of
    its stamp, also when it arrives after that bearing; bad and unpaired sizes are not fused."""
    h, node, feats, diags = rig
    size_m, r0, closing = 0.5, 4.0, 0.3
    sizes = h.collect(topics.CAMERA_ANGULAR_SIZE, JointState)  # probe-side check that the topic works
    pub = h.publisher(topics.CAMERA_ANGULAR_SIZE, JointState)

    def theta(t: float) -> float:
        return 2.0 * math.asin(size_m / (2.0 * (r0 - closing * (t - 3.0))))

    def received() -> int:
        return counter(diags, NAME, "sizes_received")

    n = 15
    late = 6  # this frame's size comes after its bearing
    for i in range(n):
        t = 3.0 + 0.1 * i
        h.set_time(t, wait_for=[node])
        h.publish_attitude(t)
        assert h.spin_until(lambda t=t: node.attitudes.latest() is not None
                            and node.attitudes.latest().t == pytest.approx(t))
        if i == 3:  # bad sizes first: rejected alone, the frame goes on with its good size
            for bad in (math.nan, -0.1, 4.0):
                pub.publish(size_msg(t, bad))
            pub.publish(size_msg(t - 5.0, theta(t)))  # stale (bearing_max_age_s = 0.5 s)
            pub.publish(size_msg(t + 0.05, 0.2))  # no bearing has this stamp: never fused
            assert h.spin_until(lambda: counter(diags, NAME, "rejected_bad_size") == 3
                                and counter(diags, NAME, "rejected_stale_size") == 1)
        if i != late:
            before = received()
            pub.publish(size_msg(t, theta(t)))
            assert h.spin_until(lambda b=before: received() > b)
        h.publish_bearing(t, [1.0, 0.0, 0.0])
        assert h.spin_until(lambda k=i + 1: len(feats) >= k)
        if i == late:
            pub.publish(size_msg(t, theta(t)))
            assert h.spin_until(lambda: counter(diags, NAME, "sizes_late") == 1)
    assert len(sizes) == n + 5
    for i, msg in enumerate(feats):
        t = 3.0 + 0.1 * i
        assert stamp_s(msg.header.stamp) == pytest.approx(t, abs=1e-9)
        assert list(msg.name) == ["sigma", "gamma", "angular_size"]
        assert len(msg.position) == len(msg.velocity) == 3 and len(msg.effort) == 8
        fused = i + 1 - (1 if i >= late else 0) + (1 if i > late else 0)  # the late one counts from the next frame
        assert msg.effort[6] == fused, i
    last = feats[-1]
    t_end = 3.0 + 0.1 * (n - 1)
    assert last.position[0] == pytest.approx(math.pi / 2, abs=1e-6)  # sigma, gamma unchanged by the size entry
    assert last.position[1] == pytest.approx(0.0, abs=1e-6)
    assert last.position[2] == pytest.approx(theta(t_end), rel=0.01)
    e_true = closing / (r0 - closing * (t_end - 3.0))  # d ln(theta)/dt = -r_dot / r (small theta)
    assert last.velocity[2] == pytest.approx(e_true, rel=0.1)
    assert last.effort[5] == 1.0 and 0.0 < last.effort[7] < e_true / 2  # size filter ready, rate std
    from spiral_avoid.nodes.messages import parse_features, parse_features_size

    size = parse_features_size(last)
    assert size is not None and size.ready and size.expansion_rate_per_s == last.velocity[2]
    assert parse_features(last).sigma == last.position[0]  # the sigma/gamma consumers still parse it


def test_a_camera_without_sizes_keeps_the_two_entry_features(rig: Rig) -> None:
    h, node, feats, _ = rig
    for i in range(3):
        send_frame(h, node, 40.0 + 0.1 * i, [1.0, 0.2, 0.1], 0.0, 0.0, 0.0)
        assert h.spin_until(lambda k=i + 1: len(feats) >= k)
    assert all(list(m.name) == ["sigma", "gamma"] and len(m.effort) == 5 for m in feats)
    from spiral_avoid.nodes.messages import parse_features_size

    assert parse_features_size(feats[-1]) is None


def test_a_bearing_waits_for_its_own_instants_attitude(rig: Rig) -> None:
    """The attitude of a frame's instant may arrive after the frame (it comes through the bridge): the
    frame waits for it and is de-rotated with it, not with the older sample already there."""
    h, node, feats, diags = rig
    sigma0, gamma0 = 1.1, -0.4
    h.set_time(30.0, wait_for=[node])
    h.publish_attitude(29.975, 0.3, -0.2, 0.5)  # the previous instant: a very different attitude
    assert h.spin_until(lambda: node.attitudes.latest() is not None)
    roll, pitch, yaw = 0.05, 0.1, 0.5
    h.publish_bearing(30.0, camera_bearing(sigma0, gamma0, roll, pitch, yaw))
    h.spin_for(0.01)
    assert not feats  # waiting: not de-rotated with the 29.975 s attitude
    h.publish_attitude(30.0, roll, pitch, yaw)
    assert h.spin_until(lambda: len(feats) == 1)
    assert feats[0].position[0] == pytest.approx(sigma0, abs=1e-6)
    assert feats[0].position[1] == pytest.approx(gamma0, abs=1e-6)
    # Its attitude never comes: after attitude_wait_s the frame goes with the nearest sample, counted.
    h.set_time(30.1, wait_for=[node])
    h.publish_bearing(30.1, camera_bearing(sigma0, gamma0, roll, pitch, yaw))
    assert h.spin_until(lambda: len(feats) == 2, 2.0)
    assert feats[1].position[0] == pytest.approx(sigma0, abs=1e-6)  # same attitude as at 30.0 s: exact
    assert h.spin_until(lambda: counter(diags, NAME, "bearings_attitude_late") == 1, 2.0)


def test_inputs_ready_says_when_every_required_input_has_arrived(rig: Rig) -> None:
    """What the simulator's pre-roll waits for before it starts the encounter."""
    h, node, _, diags = rig
    assert h.spin_until(lambda: status_value(node_status(diags, NAME), "inputs_ready") == "false", 2.0)
    h.set_time(1.0, wait_for=[node])
    h.publish_attitude(1.0)  # the attitude is required; the bearing is not (it comes with the encounter)
    assert h.spin_until(lambda: status_value(node_status(diags, NAME), "inputs_ready") == "true", 2.0)
