"""Conversion of ROS-convention inputs (REP-103/105 frames) into the nodes' native frames, in place.

Native frames: ``base_link_frd`` (FRD body w.r.t. NED), NED velocities and positions, the camera's FRD
frame. Inputs in the ROS convention (``base_link`` FLU w.r.t. ENU, ``odom``/``map`` ENU,
``*_optical_frame`` cameras) are converted by :func:`to_native` (the gate of every subscription and
replay run it); every other frame is refused.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sensor_msgs.msg import Imu

from spiral_avoid.core import frames
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.nodes import topics


def _vec(v: Any) -> frames.Vec3:
    return (float(v.x), float(v.y), float(v.z))


def _set_vec(v: Any, xyz: frames.Vec3) -> None:
    v.x, v.y, v.z = xyz


def _quat(q: Any) -> frames.Quat:
    return (float(q.x), float(q.y), float(q.z), float(q.w))


def _set_quat(q: Any, xyzw: frames.Quat) -> None:
    q.x, q.y, q.z, q.w = xyzw


def _imu_from_ros(msg: Imu) -> None:
    """Imu in ``base_link``: orientation FLU w.r.t. ENU, rates and accelerations FLU -> FRD w.r.t. NED, FRD."""
    _set_quat(msg.orientation, frames.flu_enu_to_frd_ned(_quat(msg.orientation)))
    _set_vec(msg.angular_velocity, frames.flu_to_frd(_vec(msg.angular_velocity)))
    _set_vec(msg.linear_acceleration, frames.flu_to_frd(_vec(msg.linear_acceleration)))
    for name in ("orientation_covariance", "angular_velocity_covariance", "linear_acceleration_covariance"):
        setattr(msg, name, list(frames.covariance_flu_to_frd(list(getattr(msg, name)))))


def _twist_from_ros(msg: Any) -> None:
    """TwistStamped in ``odom``/``map``: linear (m/s) and angular (rad/s) ENU -> NED."""
    _set_vec(msg.twist.linear, frames.enu_to_ned(_vec(msg.twist.linear)))
    _set_vec(msg.twist.angular, frames.enu_to_ned(_vec(msg.twist.angular)))


def _pose_from_ros(msg: Any) -> None:
    """PoseStamped in ``odom``/``map``: position ENU -> NED (m), orientation FLU w.r.t. ENU -> FRD w.r.t. NED."""
    p = msg.pose.position
    p.x, p.y, p.z = frames.enu_to_ned(_vec(p))
    _set_quat(msg.pose.orientation, frames.flu_enu_to_frd_ned(_quat(msg.pose.orientation)))


def _vector_from_optical(msg: Any) -> None:
    """Vector3Stamped bearing in an optical frame (z forward, x right, y down) -> the camera's FRD frame."""
    _set_vec(msg.vector, frames.optical_to_frd(_vec(msg.vector)))


def _frame_only(msg: Any) -> None:
    """An apparent size (rad) is the same in every frame of the camera: only the name changes."""


_FROM_ROS: dict[str, Callable[[Any], None]] = {
    "sensor_msgs/msg/Imu": _imu_from_ros,
    "geometry_msgs/msg/TwistStamped": _twist_from_ros,
    "geometry_msgs/msg/PoseStamped": _pose_from_ros,
    "geometry_msgs/msg/Vector3Stamped": _vector_from_optical,
    "sensor_msgs/msg/JointState": _frame_only,
}
"""The conversion of each input type from its topic's ROS-convention frames (see :mod:`.topics`)."""


def frame_refusal(topic: topics.Topic, frame_id: str) -> str:
    """The one-line reason a message of ``topic`` in ``frame_id`` is refused: the frame and the accepted ones."""
    return f"{topic.name}: frame_id {frame_id!r} is not accepted; accepted: {topics.accepted_frames(topic)}"


def to_native(topic: topics.Topic, msg: Any, *, legacy: bool = False) -> str:
    """Bring ``msg`` of ``topic``, in place, into the topic's native frame (``frame_ids[0]``).

    Returns ``"native"`` (nothing to do), ``"ros"`` (converted from a REP-103/105 frame by
    :mod:`spiral_avoid.core.frames`, ``header.frame_id`` set to the native one) or ``"legacy"`` (with
    ``legacy``: a frame name of this package's earlier bags, :data:`~.topics.LEGACY_FRAMES`, in which
    ``base_link`` was FRD; renamed, values unchanged). Raises :class:`InvalidInputError` with
    :func:`frame_refusal` for any other frame. Non-finite values are converted as they are: the parser
    that follows rejects them.
    """
    frame = str(msg.header.frame_id)
    kind = topics.frame_kind(topic, frame)
    if kind == "native":
        return kind
    native = topic.frame_ids[0] if topic.frame_ids else ""
    if legacy and topics.LEGACY_FRAMES.get(frame) == native:
        msg.header.frame_id = native
        return "legacy"
    convert = _FROM_ROS.get(topic.type_name)
    if kind is None or convert is None:
        raise InvalidInputError(frame_refusal(topic, frame))
    convert(msg)
    msg.header.frame_id = native
    return kind
