"""The recorder node: raw recording over DDS, clean stop on SIGINT, and what a SIGKILL leaves behind."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from bag_fixtures import INPUT_TOPICS, InputPublisher, child_env, flight_bag, python

from spiral_avoid.bags.reader import Bag, read_bag
from spiral_avoid.bags.replay import main as replay_main
from spiral_avoid.bags.schemas import type_hash

FLUSH_PERIOD_S = 0.5
ENCOUNTER_TOPIC = "/sim/encounter"


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Bag, Any]:
    path = tmp_path_factory.mktemp("rec") / "flight"
    log = flight_bag(path, duration_s=8.0)
    return read_bag(path), log


def start_recorder(out: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [python(), "-m", "spiral_avoid.bags.recorder", "--out", str(out), "--flush-period", str(FLUSH_PERIOD_S),
         *INPUT_TOPICS, ENCOUNTER_TOPIC],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=child_env(),
    )
    assert proc.stdout is not None
    end = time.monotonic() + 60.0
    while time.monotonic() < end:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready and "recording to" in proc.stdout.readline():
            return proc
        assert proc.poll() is None, "recorder exited early"
    proc.kill()
    raise TimeoutError("recorder did not start")


def publish(pub: InputPublisher, bag: Bag, *, speed: float, stop_after_s: float | None = None
            ) -> list[tuple[float, str, bytes]]:
    """Publish the bag's inputs (original bytes) paced at ``speed`` x sim time; returns (wall, topic, data)."""
    msgs = [m for m in bag.messages if m.topic in INPUT_TOPICS]
    sent: list[tuple[float, str, bytes]] = []
    t0 = time.monotonic()
    for m in msgs:
        target = t0 + m.log_time_ns * 1e-9 / speed
        if stop_after_s is not None and target - t0 > stop_after_s:
            break
        delay = target - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pub.pubs[m.topic].publish(m.data)
        sent.append((time.monotonic(), m.topic, m.data))
    return sent


def test_sigint_closes_a_complete_bag(flight: tuple[Bag, Any], tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    bag, log = flight
    from std_msgs.msg import String

    pub = InputPublisher()
    try:
        pub.pubs[ENCOUNTER_TOPIC].publish(String(data='{"latched": true}'))  # before the recorder exists
        rec = start_recorder(tmp_path / "rec")
        pub.wait_for_subscribers([*INPUT_TOPICS, ENCOUNTER_TOPIC])
        sent = publish(pub, bag, speed=8.0)
        hashes = {t: pub.type_hash(t) for t in INPUT_TOPICS}
        time.sleep(1.0)
        rec.send_signal(signal.SIGINT)
        assert rec.wait(timeout=20) == 0
    finally:
        pub.close()
    got = read_bag(tmp_path / "rec")
    assert not got.damaged and got.problems == []
    for t in INPUT_TOPICS:
        assert [m.data for m in got.on(t)] == [d for _, topic, d in sent if topic == t]  # raw bytes, all of them
        assert got.topics[t].type_hash == hashes[t] == type_hash(got.topics[t].msgtype)
    assert got.counts()[ENCOUNTER_TOPIC] == 1  # latched: transient-local subscription
    assert "transient_local" in got.topics[ENCOUNTER_TOPIC].offered_qos
    meta = yaml.safe_load((tmp_path / "rec" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == len(got.messages)
    # log time: the recorder's clock (wall time here, no --use-sim-time), in arrival order
    times = [m.log_time_ns for m in got.messages]
    assert times == sorted(times) and times[0] > 1_600_000_000 * 10**9
    code = replay_main([str(tmp_path / "rec"), "--no-bag", "--report", str(tmp_path / "r.json")])
    capsys.readouterr()
    assert code == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["decision"]["branch"] == log.decision.branch
    assert (rep["k_d"], rep["k_s"]) == (log.k_d, log.k_s)
    assert rep["verdict"] == "no-reference"


def test_sigkill_loses_at_most_the_last_flush_period(flight: tuple[Bag, Any], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    bag, log = flight
    pub = InputPublisher()
    try:
        rec = start_recorder(tmp_path / "rec")
        pub.wait_for_subscribers(INPUT_TOPICS)
        sent = publish(pub, bag, speed=2.0, stop_after_s=2.6)
        t_kill = time.monotonic()
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(timeout=10)
    finally:
        pub.close()
    got = read_bag(tmp_path / "rec")
    assert got.truncated and not got.corrupted
    assert any("no footer" in p for p in got.problems)
    meta = yaml.safe_load((tmp_path / "rec" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert 0 < meta["message_count"] <= len(got.messages)  # metadata.yaml as of the last flush
    lost = []
    for t in INPUT_TOPICS:
        recorded = [m.data for m in got.on(t)]
        published = [(w, d) for w, topic, d in sent if topic == t]
        # what survived is exactly the first messages published, in order (reliable QoS, nothing skipped)
        assert 0 < len(recorded) <= len(published)
        assert recorded == [d for _, d in published[: len(recorded)]]
        lost.append(t_kill - published[len(recorded) - 1][0])
    lost_s = max(lost)
    with capsys.disabled():
        print(f"\nSIGKILL: {len(sent)} published, {len(got.messages)} recorded; data of the last {lost_s:.3f} s lost")
    assert lost_s <= FLUSH_PERIOD_S + 0.25 + 0.5, f"lost {lost_s:.3f} s of data"
    code = replay_main([str(tmp_path / "rec"), "--no-bag", "--report", str(tmp_path / "r.json")])
    _, err = capsys.readouterr()
    assert code == 2 and "is truncated" in err and err.count("\n") == 1
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["truncated"] is True
    assert rep["decision"]["branch"] == log.decision.branch and rep["k_d"] == log.k_d


def test_status_is_held_back_until_every_awaited_topic_has_a_publisher(tmp_path: Path) -> None:
    """``--wait-for-publishers``: no /diagnostics report (which ``spiral-avoid-launch --record`` waits for)
    before each listed topic, in the contract or discovered, has a publisher matched to the recorder."""
    from diagnostic_msgs.msg import DiagnosticArray
    from node_harness import Harness
    from std_msgs.msg import String

    from spiral_avoid.bags.recorder import make_recorder_node
    from spiral_avoid.bags.writer import BagWriter
    from spiral_avoid.nodes import topics

    writer = BagWriter(tmp_path / "bag")
    try:
        with Harness() as h:
            diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)

            def reports() -> int:
                return sum(1 for arr in diags for st in arr.status if st.name == "recorder")

            h.add(make_recorder_node(writer, topics=None, wait_for_publishers=[ENCOUNTER_TOPIC, "/extra/status"],
                                     discovery_period_s=0.1, context=h.context))
            h.spin_for(1.2)  # longer than the 1 s report period
            assert reports() == 0
            h.probe.create_publisher(String, ENCOUNTER_TOPIC, topics.qos_for(topics.ENCOUNTER))
            h.spin_for(1.2)
            assert reports() == 0  # one of two
            h.probe.create_publisher(String, "/extra/status", 10)
            assert h.spin_until(lambda: reports() > 0, timeout_s=5.0)
    finally:
        writer.close()


def test_status_counts_each_topic_written_at_the_report_period(tmp_path: Path) -> None:
    """The per-topic counts (``count:<topic>``) the launcher waits on before it stops the graph, reported
    every ``report_period_s``."""
    from diagnostic_msgs.msg import DiagnosticArray
    from node_harness import Harness
    from std_msgs.msg import String

    from spiral_avoid.bags.recorder import COUNT_KEY, make_recorder_node
    from spiral_avoid.bags.writer import BagWriter
    from spiral_avoid.nodes import topics

    writer = BagWriter(tmp_path / "bag")
    try:
        with Harness() as h:
            diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
            h.add(make_recorder_node(writer, topics=["/counted"], discovery_period_s=0.05, report_period_s=0.1,
                                     context=h.context))
            pub = h.probe.create_publisher(String, "/counted", 10)
            assert h.spin_until(lambda: pub.get_subscription_count() > 0)
            for i in range(7):
                pub.publish(String(data=str(i)))

            def counted() -> str | None:
                for arr in reversed(diags):
                    for st in arr.status:
                        if st.name == "recorder":
                            return next((kv.value for kv in st.values if kv.key == COUNT_KEY + "/counted"), None)
                return None

            assert h.spin_until(lambda: counted() == "7", timeout_s=5.0)
            n = sum(1 for arr in diags for st in arr.status if st.name == "recorder")
            h.spin_for(1.0)
            assert sum(1 for arr in diags for st in arr.status if st.name == "recorder") - n >= 5  # ~10 per s
    finally:
        writer.close()
    assert writer.topics["/counted"].count == 7


@pytest.mark.parametrize("period", ["0", "nan", "-1", "1e9"])
def test_a_report_period_out_of_range_is_one_line_and_status_2(tmp_path: Path, period: str) -> None:
    proc = subprocess.run([python(), "-m", "spiral_avoid.bags.recorder", "--out", str(tmp_path / "b"), "--all",
                           "--report-period", period], capture_output=True, text=True, env=child_env(), timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "--report-period" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "b").exists()  # refused before anything was created
