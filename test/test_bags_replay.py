"""Offline replay: reproduces the in-process flight, is deterministic, remaps topics, works on foreign bags."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from bag_fixtures import EPOCH_NS, INPUT_TOPICS, file_compressed_bag, flight_bag, jazzy_style_bag, mcap_file
from rosbags.highlevel import AnyReader

from spiral_avoid.bags.reader import read_bag
from spiral_avoid.bags.replay import main

DT = 0.025


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    path = tmp_path_factory.mktemp("replay") / "flight"
    return path, flight_bag(path)


@pytest.fixture(scope="module")
def jazzy(flight: tuple[Path, Any], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The flight as ``ros2 bag record`` on a robot would have written it (wall-clock stamps)."""
    return jazzy_style_bag(read_bag(flight[0]), tmp_path_factory.mktemp("jazzy") / "rosbag2_2025_10_09-08_53_20")


def replay(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_offline_replay_reproduces_the_flight(flight: tuple[Path, Any], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    bag, log = flight
    report_path = tmp_path / "report.json"
    code, out, err = replay([str(bag), "--out", str(tmp_path / "out"), "--report", str(report_path)], capsys)
    assert code == 0, err
    assert err == ""
    rep = json.loads(report_path.read_text())
    assert rep["truncated"] is False and rep["mode"] == "offline"
    assert rep["time_base"] == {"name": "first_input", "origin_stamp_s": 0.0, "k_origin": 0,
                                "meaning": rep["time_base"]["meaning"]}
    assert rep["inputs"] == {t: read_bag(bag).topics[t].count for t in INPUT_TOPICS}
    assert rep["decision"]["branch"] == log.decision.branch
    assert rep["decision"]["explanation"] == log.decision.explanation
    assert rep["k_d"] == log.k_d and rep["k_s"] == log.k_s
    assert rep["k_d_s"] == pytest.approx(log.k_d_s) and rep["k_s_s"] == pytest.approx(log.k_s_s)
    assert [m["mode"] for m in rep["mode_changes"]] == ["regular", "avoiding", "resolved"]
    assert rep["recorded"]["decision"] == log.decision.branch
    sp = rep["setpoint_diff"]
    assert sp["compared"] == len(log.thrust_n)
    assert sp["thrust_max_n"] < 1e-9 and sp["yaw_rate_max_radps"] < 1e-9
    assert rep["verdict"] == "same" and rep["differences"] == []
    assert rep["tolerance"]["thrust_n"] == 1e-6 and rep["tolerance"]["k_s_steps"] == 0  # in process: bit for bit
    assert "verdict: same" in out and log.decision.branch in out
    # the output bag holds the inputs and the replayed outputs, readable by rosbags
    with AnyReader([tmp_path / "out"]) as reader:
        topics = {c.topic for c in reader.connections}
        n = sum(1 for _ in reader.messages())
    assert set(INPUT_TOPICS) <= topics
    assert {"/avoidance/decision", "/avoidance/reference", "/setpoint/active", "/supervisor/mode",
            "/replay/report"} <= topics
    assert n > sum(rep["inputs"].values())


def test_offline_replay_is_bit_for_bit_identical(flight: tuple[Path, Any], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    bag, _ = flight
    for run in ("a", "b"):
        code, _, err = replay([str(bag), "--out", str(tmp_path / run / "replayed"),
                               "--report", str(tmp_path / f"{run}.json")], capsys)
        assert code == 0, err
    a, b = tmp_path / "a" / "replayed", tmp_path / "b" / "replayed"
    assert mcap_file(a).read_bytes() == mcap_file(b).read_bytes()
    assert (a / "metadata.yaml").read_bytes() == (b / "metadata.yaml").read_bytes()
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()


def test_replay_of_a_jazzy_ros2_bag_record_bag(flight: tuple[Path, Any], jazzy: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    _, log = flight
    code, _, err = replay([str(jazzy), "--no-bag", "--report", str(tmp_path / "r.json")], capsys)
    assert code == 0, err
    rep = json.loads((tmp_path / "r.json").read_text())
    shift = EPOCH_NS // round(DT * 1e9)
    assert rep["decision"]["branch"] == log.decision.branch
    # epoch stamps and no simulator status: steps and times count from the first input, and say so
    assert rep["time_base"]["name"] == "first_input" and rep["time_base"]["k_origin"] == shift
    assert rep["k_d"] == log.k_d and rep["k_s"] == log.k_s
    assert rep["k_d_s"] == pytest.approx(log.k_d_s) and rep["k_s_s"] == pytest.approx(log.k_s_s)
    assert rep["k_d_stamp_s"] == pytest.approx(EPOCH_NS * 1e-9 + log.k_d_s)
    assert {"/imu/raw", "/rosout", "/clock", "/avoidance/features"} <= set(rep["ignored_topics"])
    assert not set(rep["ignored_topics"]) & {*INPUT_TOPICS, "/setpoint/active", "/avoidance/decision"}
    assert rep["recorded"]["k_d"] == rep["k_d"]
    # wall-clock stamps (1.76e9 s) cost float resolution, not behaviour
    assert rep["setpoint_diff"]["yaw_rate_rms_radps"] < 1e-3


def test_replay_of_a_file_compressed_bag(flight: tuple[Path, Any], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """``ros2 bag record --compression-mode file`` (``*.mcap.zstd``) replays exactly as the plain bag;
    rosbags, which reads rosbag2's compressed layout, sees the same messages in the copy."""
    bag, log = flight
    packed = file_compressed_bag(bag, tmp_path / "packed")
    assert not list(packed.glob("*.mcap")) and len(list(packed.glob("*.mcap.zstd"))) == 1
    with AnyReader([packed]) as reader:
        assert sum(1 for _ in reader.messages()) == len(read_bag(bag).messages)
    assert [(m.topic, m.log_time_ns, m.data) for m in read_bag(packed).messages] == [
        (m.topic, m.log_time_ns, m.data) for m in read_bag(bag).messages]
    reports = []
    for src in (bag, packed):
        code, out, err = replay([str(src), "--no-bag", "--json"], capsys)
        assert code == 0, err
        reports.append(json.loads(out))
    plain, compressed = reports
    assert (compressed["k_d"], compressed["k_s"]) == (log.k_d, log.k_s)
    assert compressed["verdict"] == "same"
    assert compressed["decision"] == plain["decision"] and compressed["setpoint_diff"] == plain["setpoint_diff"]


def test_replay_of_a_bare_mcap_file(flight: tuple[Path, Any], tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    bag, log = flight
    bare = jazzy_style_bag(read_bag(bag), tmp_path / "bare" / "recording.mcap", with_metadata=False, epoch_ns=0)
    assert not (bare.parent / "metadata.yaml").exists()
    code, out, err = replay([str(bare), "--json", "--out", str(tmp_path / "out")], capsys)
    assert code == 0, err
    rep = json.loads(out)
    assert rep["decision"]["branch"] == log.decision.branch
    assert (rep["k_d"], rep["k_s"]) == (log.k_d, log.k_s)
    assert rep["verdict"] == "same"


def test_remapped_topics(flight: tuple[Path, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag, log = flight
    renamed = jazzy_style_bag(read_bag(bag), tmp_path / "renamed", epoch_ns=0,
                              rename={"/camera/bearing": "/drone/cam0/bearing", "/vehicle/attitude": "/fmu/attitude"})
    code, _, err = replay([str(renamed), "--no-bag"], capsys)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("error: missing replay input(s): /camera/bearing")
    assert "/vehicle/attitude" in err and "--map" in err
    code, out, err = replay([str(renamed), "--no-bag", "--json", "--map", "/drone/cam0/bearing:/camera/bearing",
                             "--map", "/fmu/attitude:/vehicle/attitude"], capsys)
    assert code == 0, err
    rep = json.loads(out)
    assert rep["input_topics"]["/camera/bearing"] == "/drone/cam0/bearing"
    assert rep["decision"]["branch"] == log.decision.branch and rep["k_d"] == log.k_d
    # written the other way round: its own error, with the spelling that works
    code, _, err = replay([str(renamed), "--no-bag", "--map", "/camera/bearing:/drone/cam0/bearing",
                           "--map", "/fmu/attitude:/vehicle/attitude"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "--map /camera/bearing:/drone/cam0/bearing is reversed" in err
    assert "--map /drone/cam0/bearing:/camera/bearing" in err


def test_missing_input_is_named(flight: tuple[Path, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag, _ = flight
    partial = jazzy_style_bag(read_bag(bag), tmp_path / "partial", drop=["/vehicle/velocity"], epoch_ns=0)
    code, out, err = replay([str(partial)], capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1
    assert "missing replay input(s): /vehicle/velocity (geometry_msgs/msg/TwistStamped)" in err
    assert "Traceback" not in err


def test_features_in_flight_and_replay_bags_carry_the_decision_rates(flight: tuple[Path, Any], tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """FEATURES are written exactly as feature_ingest publishes them (effort = [ready, frames, decision
    sigma_dot, decision gamma_dot, rate std, size ready, size frames, expansion std] with the
    angular_size entry), so avoidance_decision fed from a bag (``ros2 bag play``) decides on the slow
    decision rates, as in-process, and not on the controller's fast rates, and sees the same sizes."""
    from spiral_avoid.core.decision import DecisionConfig, decide
    from spiral_avoid.core.params import load_params
    from spiral_avoid.nodes.messages import parse_features, parse_features_size

    bag_path, log = flight
    code, _, err = replay([str(bag_path), "--out", str(tmp_path / "out")], capsys)
    assert code == 0, err
    cfg = DecisionConfig.from_params(load_params()["avoidance_decision"])
    per_bag = []
    for path in (bag_path, tmp_path / "out"):
        bag = read_bag(path)
        msgs = [bag.decode(m) for m in bag.on("/avoidance/features")]
        assert msgs and all(len(m.effort) == 8 and list(m.name) == ["sigma", "gamma", "angular_size"]
                            for m in msgs), path
        feats = [parse_features(m) for m in msgs]
        sizes = [parse_features_size(m) for m in msgs]
        first = next(f for f in feats if f.ready)
        # The decision node takes the first ready features: k_d and the decision of the in-process flight.
        assert round(first.t / DT) == log.k_d, path
        d = decide(first.sigma, first.gamma, first.decision_sigma_dot, first.decision_gamma_dot,
                   overtaking=False, cfg=cfg)
        assert (d.branch, d.sigma_ref, d.gamma_ref) == (log.decision.branch, log.decision.sigma_ref,
                                                        log.decision.gamma_ref), path
        assert 0.0 < first.rate_std <= 0.04
        assert max(abs(f.decision_sigma_dot - f.sigma_dot) + abs(f.decision_gamma_dot - f.gamma_dot)
                   for f in feats) > 1e-4  # two filters: the fallback to the fast rates would differ
        per_bag.append([(f.t, f.decision_sigma_dot, f.decision_gamma_dot, f.rate_std, z.angular_size_rad,
                         z.expansion_rate_per_s, z.expansion_std_per_s)
                        for f, z in zip(feats, sizes, strict=True) if z is not None])
        assert len(per_bag[-1]) == len(feats)
    # Offline replay writes the same FEATURES as the flight (to rounding: it de-rotates with the recorded
    # attitude quaternion, the flight with the plant's Euler angles).
    assert len(per_bag[0]) == len(per_bag[1])
    for a, b in zip(per_bag[0], per_bag[1], strict=True):
        assert a == pytest.approx(b, rel=0, abs=1e-12)
