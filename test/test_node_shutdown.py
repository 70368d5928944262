"""``run_node``'s stop: a signal's stop is a clean exit (0) even when rclpy raises on the way; a crash is not.

rclpy shuts the context down from its own signal thread, a moment after the signal. A SIGINT that lands
while the executor converts a message it takes comes out of ``spin`` as a pybind11 ``RuntimeError``
before that shutdown, which a loaded machine makes likely. Each case runs a real node in a child process.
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
    from spiral_avoid.nodes.common import run_node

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
            # "sigint": the signal lands inside the (here simulated) message conversion
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(2.0)
            except KeyboardInterrupt:
                raise RuntimeError(PYBIND) from None
            raise AssertionError("SIGINT never arrived")

    sys.exit(run_node(Faulty, argv=[]))
""")


def run_child(mode: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", CHILD, mode], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=30)


@pytest.mark.parametrize("mode", ["sigint", "late_shutdown"])
def test_a_signal_that_makes_rclpy_raise_is_still_a_clean_stop(mode: str) -> None:
    r = run_child(mode)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr, r.stderr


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
