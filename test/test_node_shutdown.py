"""``run_node``'s stop: a signal's stop is a clean exit (0) at a clean point; a crash is not.

A stop signal only records the request (``StopSignals``); rclpy shuts the context down from its own
signal thread a moment later, so no ``KeyboardInterrupt`` lands half-way through a callback, an rclpy
``Task`` or a message conversion. A second signal still breaks a stuck stop. If rclpy raises out of
``spin`` shortly before its shutdown (the pybind11 ``RuntimeError`` of a conversion), that is the stop
too. Each case runs a real node in a child process.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading

import node_harness  # noqa: F401  (claims this process's ROS domain before any context exists)
import pytest
import rclpy
from node_harness import ROOT

from spiral_avoid.nodes.common import shutdown_follows

CHILD = textwrap.dedent("""
    import os, signal, sys, threading, time
    import rclpy
    from rclpy.node import Node
    from spiral_avoid.nodes.common import StopSignals, run_node

    MODE = sys.argv[1]
    PYBIND = "Unable to convert call argument '0' to Python object"

    class Faulty(Node):
        def __init__(self):
            super().__init__("faulty")
            self.create_timer(0.05, self.tick)

        def tick(self):
            if MODE == "crash":
                raise RuntimeError("a real fault")
            if MODE == "late_shutdown":  # rclpy's signal thread shuts down 0.3 s after the raise
                threading.Timer(0.3, rclpy.shutdown).start()
                raise RuntimeError(PYBIND)
            if MODE == "sigint":  # the callback runs to its end after the signal: nothing is cut short
                os.kill(os.getpid(), signal.SIGINT)
                end = time.monotonic() + 0.3
                while time.monotonic() < end:
                    [object() for _ in range(1000)]
                print("callback finished", flush=True)
                return
            if MODE == "stuck":  # a stop that hangs: the second signal breaks it
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.2)
                os.kill(os.getpid(), signal.SIGINT)
                while True:
                    time.sleep(0.05)
            if MODE in ("cleanup", "slow_cleanup"):  # the stop: rclpy shuts down, then destroy_node runs (below)
                os.kill(os.getpid(), signal.SIGINT)
                return
            raise AssertionError(MODE)

        def destroy_node(self):
            if MODE == "cleanup":  # signals during the clean-up (a launcher's SIGTERM) do not cut it short
                os.kill(os.getpid(), signal.SIGTERM)
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.2)
                print("destroyed", flush=True)
            if MODE == "slow_cleanup":  # a stop that takes longer than the report's limit
                self.slow_part_of_the_stop()
            super().destroy_node()

        def slow_part_of_the_stop(self):
            time.sleep(1.5)

    StopSignals.STUCK_STOP_REPORT_S = 0.5

    sys.exit(run_node(Faulty, argv=[]))
""")


def run_child(mode: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", CHILD, mode], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=30)


@pytest.mark.parametrize("mode", ["sigint", "stuck", "late_shutdown"])
def test_a_signal_is_a_clean_stop(mode: str) -> None:
    r = run_child(mode)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr, r.stderr


def test_signals_during_the_clean_up_are_recorded_not_raised() -> None:
    r = run_child("cleanup")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and r.stdout.count("destroyed") == 1, r.stdout + r.stderr


def test_a_stop_still_running_after_the_limit_reports_every_thread_and_goes_on() -> None:
    r = run_child("slow_cleanup")
    assert r.returncode == 0, r.stderr
    # faulthandler's dump names the function the stop is stuck in, and comes once
    assert "slow_part_of_the_stop" in r.stderr and r.stderr.count("most recent call first") >= 1, r.stderr
    assert r.stderr.count("Timeout (") == 1, r.stderr


def test_a_quick_stop_reports_nothing() -> None:
    r = run_child("cleanup")
    assert "most recent call first" not in r.stderr, r.stderr


def test_the_callback_the_signal_lands_in_runs_to_its_end() -> None:
    r = run_child("sigint")
    assert r.stdout.count("callback finished") == 1, r.stdout + r.stderr


def test_an_exception_without_a_shutdown_is_a_crash() -> None:
    r = run_child("crash")
    assert r.returncode == 1
    assert "RuntimeError: a real fault" in r.stderr


def test_shutdown_follows_waits_for_the_shutdown_and_no_longer() -> None:
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    try:
        assert not shutdown_follows(0.05, ctx)
        threading.Timer(0.2, ctx.shutdown).start()
        assert shutdown_follows(2.0, ctx)
    finally:
        ctx.try_shutdown()
