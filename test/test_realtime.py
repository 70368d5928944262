"""Real-time scheduling of node processes: every thread moves (and later ones inherit), a refusal is
reported and harmless, a bad priority is refused with one line, the launcher's ``--realtime``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from node_harness import ROOT, Harness, node_status, run_to_exit, status_value

from spiral_avoid.launch import NODES, Graph, GraphConfig
from spiral_avoid.nodes import realtime, topics
from spiral_avoid.nodes.realtime import GRAPH_PRIORITIES, apply_realtime_priority, process_thread_ids
from spiral_avoid.sim.encounters import generate_encounter


def _can_use_fifo() -> bool:
    """Whether this process may use SCHED_FIFO (tried in a throw-away child, so nothing here changes)."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


FIFO = pytest.mark.skipif(not _can_use_fifo(), reason="SCHED_FIFO is not permitted here")

CHILD = textwrap.dedent(
    """
    import json, os, sys, threading
    from spiral_avoid.nodes.realtime import apply_realtime_priority
    if sys.argv[2] == "drop":
        import resource
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        if os.geteuid() == 0:
            os.setuid(65534)  # nobody: no CAP_SYS_NICE, rtprio limit 0
    stop = threading.Event()
    before = threading.Thread(target=stop.wait, daemon=True)
    before.start()
    res = apply_realtime_priority(int(sys.argv[1]))
    after = threading.Thread(target=stop.wait, daemon=True)
    after.start()
    tids = sorted(int(t) for t in os.listdir("/proc/self/task"))
    policies = {t: [os.sched_getscheduler(t), os.sched_getparam(t).sched_priority] for t in tids}
    print(json.dumps({"ok": res.ok, "applied": res.applied, "error": res.error, "describe": res.describe(),
                      "policies": list(policies.values()), "threads": len(tids)}))
    stop.set()
    """
)


def run_child(priority: int, mode: str = "keep") -> dict[str, Any]:
    r = subprocess.run([sys.executable, "-c", CHILD, str(priority), mode], cwd=ROOT, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def test_priority_zero_leaves_scheduling_alone() -> None:
    res = apply_realtime_priority(0)
    assert res.ok and res.applied == 0 and res.describe() == "normal scheduling"
    out = run_child(0)
    assert all(policy == [os.SCHED_OTHER, 0] for policy in out["policies"])


@pytest.mark.parametrize("priority", [-1, 99, 1000])
def test_a_priority_out_of_range_is_a_value_error(priority: int) -> None:
    with pytest.raises(ValueError, match="realtime_priority"):
        apply_realtime_priority(priority)


@FIFO
def test_every_thread_moves_and_threads_started_later_inherit() -> None:
    out = run_child(7)
    assert out["ok"] is True and out["error"] == ""
    assert int(out["applied"]) >= 2  # the main thread and the one started before
    assert out["policies"] == [[os.SCHED_FIFO, 7]] * int(out["threads"])
    assert out["describe"] == f"SCHED_FIFO priority 7 ({out['applied']} threads)"


def test_a_refusal_is_reported_not_raised() -> None:
    if os.geteuid() != 0 and _can_use_fifo():
        pytest.skip("cannot drop the permission to use SCHED_FIFO as this user")
    out = run_child(7, "drop")
    assert out["ok"] is False and out["applied"] == 0
    assert "CAP_SYS_NICE" in str(out["error"]) and "ulimit -r is 0" in str(out["error"])
    assert str(out["describe"]).startswith("normal scheduling (SCHED_FIFO priority 7 refused")
    assert all(policy == [os.SCHED_OTHER, 0] for policy in out["policies"])


def test_a_refusal_part_way_puts_the_threads_already_moved_back(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[int, int, int]] = []

    def fake(tid: int, policy: int, param: os.sched_param) -> None:
        calls.append((tid, policy, param.sched_priority))
        if policy == os.SCHED_FIFO and tid == 102:
            raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime, "_thread_ids", lambda: [101, 102, 103])
    monkeypatch.setattr(realtime.os, "sched_setscheduler", fake)
    res = realtime.apply_realtime_priority(9)
    assert not res.ok and res.applied == 0 and "no permission" in res.error
    assert calls == [(101, os.SCHED_FIFO, 9), (102, os.SCHED_FIFO, 9), (101, os.SCHED_OTHER, 0)]


def test_a_thread_that_ended_meanwhile_is_skipped(monkeypatch: pytest.MonkeyPatch) -> None:
    def fake(tid: int, policy: int, param: os.sched_param) -> None:
        if tid == 102:
            raise ProcessLookupError(3, "No such process")

    monkeypatch.setattr(realtime, "_thread_ids", lambda: [101, 102, 103])
    monkeypatch.setattr(realtime.os, "sched_setscheduler", fake)
    res = realtime.apply_realtime_priority(9)
    assert res.ok and res.applied == 2


def test_a_node_refuses_a_priority_out_of_range_in_one_line() -> None:
    code, out = run_to_exit("spiral_avoid.nodes.feature_ingest", args=["--ros-args", "-p", "realtime_priority:=200"])
    assert code == 2, out
    errors = [ln for ln in out.splitlines() if "realtime_priority" in ln]
    assert errors and "Traceback" not in out


@FIFO
def test_a_node_runs_every_thread_under_fifo_and_reports_it() -> None:
    cmd = [sys.executable, "-m", "spiral_avoid.nodes.feature_ingest", "--ros-args", "-p", "realtime_priority:=5",
           "-p", "diagnostics_period_s:=0.2"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        with Harness() as h:
            diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
            assert h.spin_until(lambda: bool(status_value(node_status(diags, "feature_ingest"), "scheduling")), 30.0)
            scheduling = status_value(node_status(diags, "feature_ingest"), "scheduling")
        assert scheduling.startswith("SCHED_FIFO priority 5 ("), scheduling
        tids = process_thread_ids(proc.pid)
        assert tids
        assert {(os.sched_getscheduler(t), os.sched_getparam(t).sched_priority) for t in tids} == {(os.SCHED_FIFO, 5)}
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15.0)
        assert proc.returncode == 0, out
        assert "scheduling: SCHED_FIFO priority 5" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_an_unwritable_trace_dir_stops_the_node_with_one_line(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code, out = run_to_exit("spiral_avoid.nodes.vpc_controller",
                            args=["--ros-args", "-p", f"timing_trace_dir:={blocker}/traces"])
    assert code == 2, out
    assert "timing_trace_dir" in out and "Traceback" not in out


def test_the_launchers_realtime_flag_gives_each_node_its_priority() -> None:
    enc = generate_encounter("collision", 1)
    plain = Graph(GraphConfig(encounter=enc, log_dir=None)).overrides()
    assert all("realtime_priority" not in v["ros__parameters"] for v in plain.values())
    rt = Graph(GraphConfig(encounter=enc, realtime=True)).overrides()
    got = {n: v["ros__parameters"].get("realtime_priority") for n, v in rt.items()}
    assert got == GRAPH_PRIORITIES
    assert set(GRAPH_PRIORITIES) == set(NODES)  # every node the launcher starts, no other name
    # the clock source first, then the 40 Hz chain in the order it runs each period
    order = sorted(GRAPH_PRIORITIES, key=lambda n: -GRAPH_PRIORITIES[n])
    assert order[:4] == ["quadrotor_sim", "vpc_controller", "resolution_supervisor", "mavlink_bridge"]
