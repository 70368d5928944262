"""The launcher refuses, before anything starts, every argument and parameter a node would refuse: one
line on stderr, exit status 2, no process started (issue 11).

Each case passed the launcher's old checks and then failed in a node (or gave a traceback). In-process
cases call ``main`` with ``run_graph`` replaced by a tripwire, so a case the checks miss fails at once
instead of flying a graph; a few run the real command line as a subprocess and must return 2 in
seconds without creating the log directory (the launcher creates it before starting any node).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from spiral_avoid import launch
from spiral_avoid.core.params import params_dir

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_FILE = params_dir() / "spiral_avoid.yaml"


def with_value(node: str, key: str, value: Any) -> Callable[[Path], Path]:
    """A complete parameter file: the package's with ``node.key`` = ``value``."""

    def make(tmp: Path) -> Path:
        doc = yaml.safe_load(PACKAGE_FILE.read_text())
        doc.setdefault(node, {"ros__parameters": {}})["ros__parameters"][key] = value
        out = tmp / "params.yaml"
        out.write_text(yaml.safe_dump(doc))
        return out

    return make


def raw_file(data: bytes) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        out = tmp / "params.yaml"
        out.write_bytes(data)
        return out

    return make


MIN_MAX = "parameters must satisfy thrust_min_n < thrust_max_n"
FILE_CASES: dict[str, tuple[Callable[[Path], Path], str]] = {
    # ROS types: what PyYAML reads as a float/int, the node's declared INTEGER/DOUBLE refuses
    "horizon-10.0": (with_value("vpc_controller", "horizon", 10.0), "'horizon' must be an integer"),
    "epsilon-int": (with_value("resolution_supervisor", "epsilon", 1), "'epsilon' must be a floating-point"),
    "q-int-list": (with_value("vpc_controller", "q_weights", [1, 2]), "'q_weights' must be a list of floating"),
    # cross-checks the nodes make (the core's config constructors)
    "vpc-thrust-min>max": (with_value("vpc_controller", "thrust_min_n", 7.5), f"vpc_controller': {MIN_MAX}"),
    "supervisor-thrust-min>max": (with_value("resolution_supervisor", "thrust_min_n", 7.5),
                                  f"resolution_supervisor: {MIN_MAX}"),
    "bridge-thrust-min>max": (with_value("mavlink_bridge", "thrust_min_n", 8.0), f"mavlink_bridge: {MIN_MAX}"),
    "sim-thrust-max<min": (with_value("quadrotor_sim", "thrust_max_n", 5.0), f"quadrotor_sim: {MIN_MAX}"),
    "sigma-bounds": (with_value("vpc_controller", "sigma_min_rad", 3.0), "sigma_min_rad"),
    # the supervisor's copy of the VPC's bounds follows the package file unless set: a VPC section alone
    # widened would make the supervisor refuse every command beyond its own bounds
    "vpc-bounds-differ": (with_value("vpc_controller", "thrust_max_n", 7.5),
                          "resolution_supervisor: its copy of the VPC's parameters differs from vpc_controller's "
                          "(thrust_max_n 7.0 vs 7.5)"),
    "vs-sdot-per-node": (with_value("feature_ingest", "rate_bound_radps", 0.05),
                         "'rate_bound_radps' must be the same for every node"),
    "guard": (with_value("resolution_supervisor", "guard_enabled", True), "guard_enabled"),
    "overtaking-cue": (with_value("avoidance_decision", "overtaking_cue", "bogus"), "overtaking_cue"),
    "bridge-port": (with_value("mavlink_bridge", "listen_port", 70000), "listen_port"),
    "heartbeat-timeout": (with_value("resolution_supervisor", "heartbeat_timeout_s", -1.0), "heartbeat_timeout_s"),
    # the file itself
    "missing": (lambda tmp: tmp / "nope.yaml", "cannot read parameter file"),
    "directory": (lambda tmp: tmp, "cannot read parameter file"),
    "non-utf8": (raw_file(b"vpc_controller:\n  ros__parameters:\n    horizon: \xff\xfe\n"), "not UTF-8"),
    "yaml-syntax": (raw_file(b"vpc_controller:\n  ros__parameters:\n    horizon: [1, 2\n  x: y\n"), "not valid YAML"),
    "empty": (raw_file(b""), "missing parameter"),
    "unknown-key": (with_value("vpc_controller", "horizn", 10), "unknown parameter 'horizn'"),
}

ARG_CASES: dict[str, tuple[list[str], str]] = {
    "seed-negative": (["--seed", "-5"], "--seed: parameter 'seed' must be >= 0"),
    "seed-not-int": (["--seed", "abc"], "invalid int value"),
    "duration-inf": (["--duration", "inf"], "--duration: parameter 'duration_s' must be finite"),
    "duration-nan": (["--duration", "nan"], "--duration"),
    "duration-0": (["--duration", "0"], "--duration must be > 0"),
    "duration-huge": (["--duration", "1e7"], "--duration: parameter 'duration_s' must be <="),
    "gcs-port-70000": (["--gcs-port", "70000"], "--gcs-port: parameter 'gcs_remote_port' must be <= 65535"),
    "gcs-port-negative": (["--gcs-port", "-1"], "--gcs-port"),
    "rate-0": (["--rate", "0"], "--rate"),
    "rate-inf": (["--rate", "inf"], "--rate: parameter 'real_time_factor' must be finite"),
    "startup-timeout-nan": (["--startup-timeout", "nan"], "--startup-timeout"),
    "startup-timeout-0": (["--startup-timeout", "0"], "--startup-timeout must be > 0"),
    "timeout-0": (["--timeout", "0"], "--timeout"),
    "domain-id": (["--domain-id", "200"], "--domain-id"),
    "namespace-relative": (["--namespace", "uav1"], "--namespace 'uav1' must be absolute"),
    "namespace-bad-token": (["--namespace", "/uav-1"], "--namespace '/uav-1': token 'uav-1' is not a ROS name token"),
    "namespace-digit-token": (["--namespace", "/1uav"], "--namespace '/1uav': token '1uav'"),
    "namespace-trailing-slash": (["--namespace", "/uav1/"], "--namespace '/uav1/' must not end with '/'"),
    "namespace-empty-token": (["--namespace", "/a//b"], "--namespace '/a//b' has an empty token"),
    "compose-unknown-name": (["--compose", "most"], "--compose: unknown node 'most'"),
    "compose-unknown-node": (["--compose", "vpc_controller+vpc"], "--compose: unknown node 'vpc'"),
    "compose-repeated-in-group": (["--compose", "vpc_controller+vpc_controller"],
                                  "--compose: node 'vpc_controller' is in more than one place"),
    "compose-repeated-across": (["--compose", "feature_ingest+vpc_controller,vpc_controller+mavlink_bridge"],
                                "--compose: node 'vpc_controller' is in more than one place"),
    "compose-empty-member": (["--compose", "feature_ingest+"], "--compose 'feature_ingest+': expected a name"),
    "compose-empty": (["--compose", ""], "--compose '': expected a name"),
    "encounter-kind": (["--encounter", "nope"], "invalid choice"),
    "unknown-flag": (["--no-such-flag"], "unrecognized arguments"),
    "record-under-a-file": (["--record", str(PACKAGE_FILE / "bag")], "--record"),
    "plot-under-a-file": (["--plot", str(PACKAGE_FILE / "f.png")], "--plot"),
}


@pytest.fixture
def no_graph(monkeypatch: pytest.MonkeyPatch) -> None:
    def tripwire(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the launcher started the graph")

    monkeypatch.setattr(launch, "run_graph", tripwire)


def one_line_refusal(code: int, err: str, expected: str, log_dir: Path) -> None:
    assert code == 2, err
    assert err.count("\n") == 1 and err.endswith("\n"), err  # exactly one line
    assert err.startswith("spiral-avoid-launch: ") and expected in err, err
    assert "Traceback" not in err
    assert not log_dir.exists()  # created before any node starts: nothing started


@pytest.mark.usefixtures("no_graph")
@pytest.mark.parametrize("case", list(FILE_CASES))
def test_a_parameter_file_a_node_would_refuse_is_refused_in_one_line(
        case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make, expected = FILE_CASES[case]
    path = make(tmp_path)
    log_dir = tmp_path / "logs"
    code = launch.main(["--params-file", str(path), "--log-dir", str(log_dir)])
    one_line_refusal(code, capsys.readouterr().err, expected, log_dir)


@pytest.mark.usefixtures("no_graph")
@pytest.mark.parametrize("case", list(ARG_CASES))
def test_an_argument_a_node_would_refuse_is_refused_in_one_line(
        case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args, expected = ARG_CASES[case]
    log_dir = tmp_path / "logs"
    try:
        code = launch.main([*args, "--log-dir", str(log_dir)])
    except SystemExit as exc:  # argparse's own refusals
        code = int(exc.code or 0)
    one_line_refusal(code, capsys.readouterr().err, expected, log_dir)


def test_the_package_file_and_a_good_variant_pass_the_checks(tmp_path: Path) -> None:
    """The checks refuse only what a node would: the package's own file and a file with node-local keys
    and correctly typed values pass (up to the graph, which this test does not start)."""
    for extra in ([], ["--params-file", str(with_value("resolution_supervisor", "vpc_output_wait_s", 0.02)(tmp_path))]):
        args = launch.build_parser().parse_args(
            [*extra, "--seed", "7", "--duration", "3.5", "--gcs-port", "14550", "--rate", "0.5"])
        cfg = launch.config_from_args(args)
        assert (cfg.encounter.seed, cfg.fly_s, cfg.gcs_port, cfg.rate) == (7, 3.5, 14550, 0.5)


@pytest.mark.parametrize(
    "args",
    [["--seed", "-5"], ["--gcs-port", "70000"], ["--duration", "inf"], ["--params-file", "NONUTF8"],
     ["--params-file", "HORIZON"]],
    ids=["seed", "gcs-port", "duration", "non-utf8", "horizon"],
)
def test_the_command_line_exits_2_at_once_with_one_line(args: list[str], tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    files = {"NONUTF8": raw_file(b"\xff\xfe: 1\n")(tmp_path / "a"),
             "HORIZON": with_value("vpc_controller", "horizon", 10.0)(tmp_path / "b")}
    argv = [str(files.get(a, a)) for a in args]
    log_dir = tmp_path / "logs"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "spiral_avoid.launch", *argv, "--log-dir", str(log_dir)],
                          capture_output=True, text=True, timeout=30, env=env, cwd=ROOT)
    assert time.monotonic() - t0 < 15.0
    one_line_refusal(proc.returncode, proc.stderr, "spiral-avoid-launch: ", log_dir)
    assert proc.stdout == ""
