"""Frames in replay: every input message's frame_id is checked; ENU/FLU inputs are converted exactly as the
nodes convert them; this package's old bags (``base_link`` meaning FRD, ``ned``, ``camera``) are recognised
and read as they were meant; any other frame is a one-line error (exit 2), never silently used."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from bag_fixtures import flight_bag

from spiral_avoid.bags.reader import Bag, decode, read_bag
from spiral_avoid.bags.replay import main
from spiral_avoid.bags.schemas import serialize
from spiral_avoid.bags.writer import BagWriter
from spiral_avoid.core import frames

ATT, VEL, CAM, SIZE = "/vehicle/attitude", "/vehicle/velocity", "/camera/bearing", "/camera/angular_size"


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    path = tmp_path_factory.mktemp("frames") / "flight"
    return path, flight_bag(path)


def rewritten(src: Bag, out: Path, edit: Callable[[str, Any], None]) -> Path:
    """Copy ``src`` with every message of the four inputs decoded, passed to ``edit(topic, msg)`` and re-encoded."""
    with BagWriter(out, custom_data=src.custom_data) as w:
        for name, info in src.topics.items():
            w.add_topic(name, info.msgtype, definition=info.definition or None)
        for m in src.messages:
            data = m.data
            if m.topic in (ATT, VEL, CAM, SIZE):
                msg = decode(src.topics[m.topic].msgtype, m.data)
                edit(m.topic, msg)
                data = serialize(msg)
            w.write(m.topic, data, m.log_time_ns, publish_time_ns=m.publish_time_ns)
    return out


def as_ros(topic: str, msg: Any) -> None:
    """Write a native input the way a ROS driver would: FLU w.r.t. ENU, ENU ``map``, an optical camera."""
    if topic == ATT:
        o, w = msg.orientation, msg.angular_velocity
        o.x, o.y, o.z, o.w = frames.frd_ned_to_flu_enu((o.x, o.y, o.z, o.w))
        w.x, w.y, w.z = frames.frd_to_flu((w.x, w.y, w.z))
        msg.header.frame_id = "base_link"
    elif topic == VEL:
        for v in (msg.twist.linear, msg.twist.angular):
            v.x, v.y, v.z = frames.ned_to_enu((v.x, v.y, v.z))
        msg.header.frame_id = "map"
    elif topic == CAM:
        v = msg.vector
        v.x, v.y, v.z = frames.frd_to_optical((v.x, v.y, v.z))
        msg.header.frame_id = "cam0_optical_frame"
    else:
        msg.header.frame_id = "cam0_optical_frame"


def as_legacy(topic: str, msg: Any) -> None:
    """The frame names this package wrote before REP-103/105 names (values unchanged: FRD, NED)."""
    msg.header.frame_id = {ATT: "base_link", VEL: "ned", CAM: "camera", SIZE: "camera"}[topic]


def replay(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, dict[str, Any] | None, str]:
    code = main([*argv, "--json"])
    out, err = capsys.readouterr()
    return code, (json.loads(out) if code == 0 else None), err


def test_ros_convention_inputs_replay_like_the_native_bag(flight: tuple[Path, Any], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    bag, log = flight
    code, native, err = replay([str(bag), "--no-bag"], capsys)
    assert code == 0 and native is not None, err
    ros_bag = rewritten(read_bag(bag), tmp_path / "mavros_like", as_ros)
    code, rep, err = replay([str(ros_bag), "--out", str(tmp_path / "out")], capsys)
    assert code == 0 and rep is not None, err
    assert rep["input_frames"][ATT] == {"base_link": native["inputs"][ATT]}
    assert rep["input_frames"][VEL] == {"map": native["inputs"][VEL]}
    assert set(rep["input_frames"][CAM]) == {"cam0_optical_frame"}
    assert rep["decision"]["branch"] == native["decision"]["branch"] == log.decision.branch
    assert (rep["k_d"], rep["k_s"]) == (native["k_d"], native["k_s"]) == (log.k_d, log.k_s)
    assert rep["verdict"] == "same", rep["differences"]  # against the setpoints the flight recorded
    assert rep["setpoint_diff"]["thrust_max_n"] < 1e-9 and rep["setpoint_diff"]["yaw_rate_max_radps"] < 1e-9
    assert not any("frame" in p for p in rep["problems"])
    # the replay bag (and graph replay, which publishes the same messages) carries the converted, native inputs
    out = read_bag(tmp_path / "out")
    first = {t: decode(out.topics[t].msgtype, out.on(t)[0].data) for t in (ATT, VEL, CAM)}
    assert first[ATT].header.frame_id == "base_link_frd" and first[VEL].header.frame_id == "odom_ned"
    assert first[CAM].header.frame_id == "camera_frd"
    src = read_bag(bag)
    native_att = decode(src.topics[ATT].msgtype, src.on(ATT)[0].data)
    assert first[ATT].orientation.z == pytest.approx(native_att.orientation.z, abs=1e-12)


def test_unconverted_rep103_reading_would_differ(flight: tuple[Path, Any], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The guard of the test above: NED values merely labelled ``map``/``base_link`` (the issue's MAVROS bag the
    other way round) are converted as ENU/FLU, so the replay must not come out the same."""
    bag, _ = flight

    def mislabel(topic: str, msg: Any) -> None:
        msg.header.frame_id = {ATT: "base_link", VEL: "map", CAM: "camera_frd", SIZE: "camera_frd"}[topic]

    code, rep, err = replay([str(rewritten(read_bag(bag), tmp_path / "mislabelled", mislabel)), "--no-bag"], capsys)
    assert code == 0 and rep is not None, err
    assert rep["verdict"] == "differs"


def test_old_bags_of_this_package_are_read_as_frd_ned_with_a_note(flight: tuple[Path, Any], tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    bag, log = flight
    old = rewritten(read_bag(bag), tmp_path / "old", as_legacy)
    code, rep, err = replay([str(old), "--no-bag"], capsys)
    assert code == 0 and rep is not None, err
    assert rep["input_frames"][ATT] == {"base_link": rep["inputs"][ATT]}
    assert rep["verdict"] == "same", rep["differences"]  # base_link read as FRD, not as REP-103's FLU
    assert (rep["k_d"], rep["k_s"]) == (log.k_d, log.k_s)
    notes = [p for p in rep["problems"] if "before the REP-103/105 frame names" in p]
    assert len(notes) == 1 and "base_link -> base_link_frd" in notes[0] and "ned -> odom_ned" in notes[0]


@pytest.mark.parametrize(("topic", "frame"), [(ATT, "imu_link"), (VEL, "base_link"), (CAM, "camera_link"),
                                              (SIZE, "")])
def test_a_wrong_frame_is_a_one_line_error(flight: tuple[Path, Any], tmp_path: Path, topic: str, frame: str,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    bag, _ = flight
    src = read_bag(bag)
    late = src.on(topic)[len(src.on(topic)) // 2].log_time_ns  # half way: the first messages were fine

    def wrong(t: str, msg: Any) -> None:
        st = msg.header.stamp
        if t == topic and st.sec * 1_000_000_000 + st.nanosec >= late:
            msg.header.frame_id = frame

    code, _, err = replay([str(rewritten(src, tmp_path / "wrong", wrong)), "--no-bag"], capsys)
    assert code == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"topic {topic}:" in err and f"frame_id {frame!r}, which is not accepted" in err
    assert "accepted: " in err and "(native)" in err
