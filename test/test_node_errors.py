"""Every node executable refuses bad arguments and parameters before it starts: one line on stderr, exit
status 2, no traceback (``spiral_avoid.nodes.common.run_node``). Table-driven: each case runs the node
module as ``ros2 run`` would (``python -m spiral_avoid.nodes.<node> ...``), as a subprocess with a timeout;
the cases run a few at a time."""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import node_harness  # noqa: F401  (a ROS domain of this test process's own, inherited by the children)
import pytest

ROOT = Path(__file__).resolve().parents[1]
NODES = ("feature_ingest", "avoidance_decision", "vpc_controller", "resolution_supervisor", "mavlink_bridge",
         "quadrotor_sim")
TIMEOUT_S = 60.0
PARALLEL = 3


@dataclass(frozen=True)
class Case:
    """``python -m spiral_avoid.nodes.<node> <args>`` must exit 2 with one line containing ``expect``."""

    node: str
    args: tuple[str, ...]
    expect: str

    @property
    def id(self) -> str:
        return f"{self.node}:{' '.join(self.args)}"


FILES = {
    "syntax.yaml": b"vpc_controller:\n  ros__parameters:\n    horizon: [10\n    q_weights: 1\n",
    "latin1.yaml": "vpc_controller:\n  ros__parameters:\n    note: \"d\u00e9j\u00e0\"\n".encode("latin-1"),
    "list.yaml": b"- vpc_controller\n- ros__parameters\n",
    "empty.yaml": b"",
    "horizon_float.yaml": b"vpc_controller:\n  ros__parameters:\n    horizon: 10.0\n",
    "thrust_crossed.yaml": b"/**:\n  ros__parameters:\n    thrust_min_n: 7.5\n    thrust_max_n: 6.5\n",
    "typo.yaml": b"vpc_controller:\n  ros__parameters:\n    horizn: 10\n",
    "t_cpa_crossed.yaml": b"quadrotor_sim:\n  ros__parameters:\n    t_cpa_min_s: 60.0\n",
}
"""Bad parameter files, written into the test's temporary directory; ``@name`` in a case's args is its path."""


def _cases() -> list[Case]:
    cases: list[Case] = []
    for node in NODES:  # what every executable must refuse, before rclpy starts or as rcl parses
        cases += [
            Case(node, ("--ros-args", "--params-file", "@missing.yaml"), "cannot read it (No such file"),
            Case(node, ("--ros-args", "--params-file", "@syntax.yaml"), "not valid YAML"),
            Case(node, ("--ros-args", "--params-file", "@latin1.yaml"), "not UTF-8 text (byte 0xe9 on line 3)"),
            Case(node, ("--ros-args", "--no-such-flag"), "unknown ROS arguments: --no-such-flag"),
            Case(node, ("--ros-args", "-p", "diagnostics_period_s:=fast"), "diagnostics_period_s"),
            Case(node, ("--ros-args", "-p", "no_such_parameter:=1.0"), "unknown parameter 'no_such_parameter'"),
        ]
    cases += [
        # vpc_controller: the whole table of its arguments' and parameters' checks
        Case("vpc_controller", ("--ros-args", "--params-file"), "No file path provided"),
        Case("vpc_controller", ("--ros-args", "-p"), "Couldn't parse trailing -p flag"),
        Case("vpc_controller", ("--ros-args", "--params-file", "@list.yaml"), "must be a mapping of node names"),
        Case("vpc_controller", ("--ros-args", "--params-file", "@empty.yaml"), "must be a mapping of node names"),
        Case("vpc_controller", ("--ros-args", "--params-file", "@horizon_float.yaml"), "'horizon'"),
        Case("vpc_controller", ("--ros-args", "-p", "horizon:=10.5"), "'horizon'"),
        Case("vpc_controller", ("--ros-args", "-p", "horizon:=0"), "'horizon'"),
        Case("vpc_controller", ("--ros-args", "--params-file", "@typo.yaml"), "unknown parameter 'horizn'"),
        Case("vpc_controller", ("--ros-args", "--params-file", "@thrust_crossed.yaml"), "thrust_min_n < thrust_max_n"),
        Case("vpc_controller", ("--ros-args", "-p", "sigma_min_rad:=2.0", "-p", "sigma_max_rad:=1.0"),
             "0 < sigma_min_rad < sigma_max_rad < pi"),
        Case("vpc_controller", ("--ros-args", "-p", "yaw_rate_lag_per_s:=60.0"),
             "yaw_rate_lag_per_s * control_period_s <= 1"),
        Case("vpc_controller", ("--multithreaded", "--ros-args", "-p", "thrust_min_n:=8.0"),
             "thrust_min_n < thrust_max_n"),
        Case("vpc_controller", ("--ros-args", "-r", "__node:=9lives"), "Couldn't parse remap rule"),
        Case("vpc_controller", ("--ros-args", "--log-level", "loud"), "Couldn't parse log level"),
        # the other nodes' own rules and ranges
        Case("resolution_supervisor", ("--ros-args", "--params-file", "@thrust_crossed.yaml"),
             "thrust_min_n < thrust_max_n"),
        Case("mavlink_bridge", ("--ros-args", "--params-file", "@thrust_crossed.yaml"), "thrust_min_n < thrust_max_n"),
        Case("mavlink_bridge", ("--ros-args", "-p", "listen_port:=70000"), "listen_port"),
        Case("quadrotor_sim", ("--ros-args", "--params-file", "@thrust_crossed.yaml"), "thrust_min_n < thrust_max_n"),
        Case("quadrotor_sim", ("--ros-args", "--params-file", "@t_cpa_crossed.yaml"), "t_cpa_min_s <= t_cpa_max_s"),
        Case("quadrotor_sim", ("--ros-args", "-p", "seed:=-5"), "'seed'"),
        Case("feature_ingest", ("--ros-args", "-p", "min_frames_for_rate:=2.5"), "'min_frames_for_rate'"),
        Case("avoidance_decision", ("--ros-args", "-p", "feature_bound_rad:=2.0"), "'feature_bound_rad'"),
        # a key of earlier versions, now one common key: the error says which
        Case("feature_ingest", ("--ros-args", "-p", "feature_noise_std_rad:=0.05"),
             "'feature_noise_std_rad' is now 'feature_bound_rad' under '/**'"),
    ]
    return cases


CASES = _cases()


@dataclass(frozen=True)
class Outcome:
    returncode: int | None
    stdout: str
    stderr: str


def _run(case: Case, folder: Path) -> Outcome:
    args = [str(folder / a[1:]) if a.startswith("@") else a for a in case.args]
    try:
        r = subprocess.run(
            [sys.executable, "-m", f"spiral_avoid.nodes.{case.node}", *args],
            cwd=ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as exc:  # it started instead of refusing: the worst outcome
        return Outcome(None, str(exc.stdout or ""), str(exc.stderr or ""))
    return Outcome(r.returncode, r.stdout, r.stderr)


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Outcome]:
    folder = tmp_path_factory.mktemp("bad_params")
    for name, data in FILES.items():
        (folder / name).write_bytes(data)
    with ThreadPoolExecutor(max_workers=PARALLEL) as pool:
        results = list(pool.map(lambda c: _run(c, folder), CASES))
    return {c.id: r for c, r in zip(CASES, results, strict=True)}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_refused_before_start_with_one_line_and_exit_2(case: Case, outcomes: dict[str, Outcome]) -> None:
    out = outcomes[case.id]
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith(f"[ERROR] {case.node}: "), lines[0]
    assert case.expect in lines[0], lines[0]
    assert "Traceback" not in out.stderr and out.stdout == ""


def test_the_table_covers_every_node_executable() -> None:
    scripts = (ROOT / "setup.py").read_text()
    for node in NODES:
        assert f"{node} = spiral_avoid.nodes.{node}:main" in scripts
        assert sum(c.node == node for c in CASES) >= 7, node
