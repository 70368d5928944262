"""What ``ros2 run spiral_avoid <exe>`` relies on, after a real ``colcon build`` (ros2cli is not
installable here): colcon sees an ``ros.ament_python`` package, every ROS executable of setup.py is in
``install/spiral_avoid/lib/spiral_avoid/``, the sourced install's ament index finds the package and
its parameters, and each executable, run from the install (not the source tree), starts its node and
exits with status 0 on SIGINT.

The build goes to a cache directory under the system temp dir keyed by this checkout's path and
reused while the package's files are unchanged (content hash), so the source tree stays clean and a
re-run costs no build.
"""

from __future__ import annotations

import configparser
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from node_harness import Harness, node_status

from spiral_avoid.nodes import topics

ROOT = Path(__file__).resolve().parents[1]
PKG = "spiral_avoid"
SIX_NODES = (
    "feature_ingest",
    "avoidance_decision",
    "vpc_controller",
    "resolution_supervisor",
    "mavlink_bridge",
    "quadrotor_sim",
)
PACKAGE_FILES = ("setup.py", "setup.cfg", "package.xml", "resource", "params", "msg_defs", PKG)


def _digest() -> str:
    h = hashlib.sha256()
    for top in PACKAGE_FILES:
        base = ROOT / top
        files = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file())
        for f in files:
            if "__pycache__" in f.parts or f.suffix == ".pyc":
                continue
            h.update(str(f.relative_to(ROOT)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def _cache_dir() -> Path:
    key = hashlib.sha256(str(ROOT).encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"spiral_avoid_colcon_{key}"


@pytest.fixture(scope="module")
def install() -> Iterator[Path]:
    """``colcon build`` of the package into a cached temp dir; yields its install base."""
    cache = _cache_dir()
    stamp = cache / "source.sha256"
    digest = _digest()
    if not (stamp.is_file() and stamp.read_text() == digest and (cache / "install" / "setup.sh").is_file()):
        shutil.rmtree(cache, ignore_errors=True)
        cache.mkdir(parents=True)
        colcon = Path(sys.executable).with_name("colcon")
        env = dict(os.environ)
        env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
        r = subprocess.run(
            [
                str(colcon),
                "--log-base",
                str(cache / "log"),
                "build",
                "--base-paths",
                str(ROOT),
                "--build-base",
                str(cache / "build"),
                "--install-base",
                str(cache / "install"),
            ],
            cwd=cache,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, f"colcon build failed:\n{r.stdout}\n{r.stderr}"
        stamp.write_text(digest)
    yield cache / "install"


def ros_executables(install: Path) -> list[str]:
    """The console scripts of setup.py meant for ``ros2 run`` (underscore names; user tools are hyphenated)."""
    eps = list((install / PKG / "lib").glob(f"python3*/site-packages/{PKG}-*.egg-info/entry_points.txt"))
    assert len(eps) == 1, eps
    cp = configparser.ConfigParser()
    cp.read(eps[0])
    return sorted(name for name in cp["console_scripts"] if "-" not in name)


def sourced(install: Path, command: str) -> subprocess.CompletedProcess[str]:
    """Run ``command`` in bash with the install's setup script sourced, outside the source tree."""
    env = {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "PYTHONPATH", "COLCON_PREFIX_PATH")}
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    return subprocess.run(
        ["bash", "-c", f". '{install}/setup.sh' && {command}"],
        cwd=tempfile.gettempdir(),
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_colcon_builds_an_ament_python_package(install: Path) -> None:
    log = (install.parent / "log" / "latest_build" / "logger_all.log").read_text()
    assert f"with type 'ros.ament_python' and name '{PKG}'" in log
    assert (install / PKG / "share" / "ament_index" / "resource_index" / "packages" / PKG).is_file()
    assert (install / PKG / "share" / PKG / "package.xml").is_file()


def test_every_ros_executable_is_installed_where_ros2_run_looks(install: Path) -> None:
    exes = ros_executables(install)
    assert set(SIX_NODES) <= set(exes), exes
    lib = install / PKG / "lib" / PKG
    for name in exes:
        path = lib / name
        assert path.is_file() and os.access(path, os.X_OK), path


def test_the_sourced_install_finds_the_package_and_its_parameters(install: Path) -> None:
    code = (
        "from ament_index_python.packages import get_package_prefix, get_package_share_directory; "
        "import spiral_avoid; from spiral_avoid.core.params import params_dir, load_params; "
        f"print(get_package_prefix('{PKG}')); print(get_package_share_directory('{PKG}')); "
        "print(spiral_avoid.__file__); print(params_dir()); print(sorted(load_params()))"
    )
    r = sourced(install, f'python -c "{code}"')
    assert r.returncode == 0, r.stderr
    prefix, share, module, pdir, sections = r.stdout.strip().splitlines()
    assert Path(prefix) == install / PKG
    assert Path(share) == install / PKG / "share" / PKG
    assert Path(module).is_relative_to(install), "spiral_avoid must be imported from the install, not the source"
    assert Path(pdir) == install / PKG / "share" / PKG / "params"
    assert (Path(pdir) / "spiral_avoid.yaml").read_text() == (ROOT / "params" / "spiral_avoid.yaml").read_text()
    assert "quadrotor_sim" in sections


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_each_ros_executable_starts_its_node_and_exits_cleanly_on_sigint(install: Path, tmp_path: Path) -> None:
    exes = ros_executables(install)
    if "recorder" in exes and not (ROOT / PKG / "bags" / "recorder.py").is_file():
        exes.remove("recorder")
    extra = {
        "quadrotor_sim": f"-p offboard_local_port:=0 -p gcs_local_port:=0 -p gcs_remote_port:=0 "
        f"-p offboard_remote_port:={_free_port()}",
        "mavlink_bridge": "-p listen_port:=0",
    }
    # the container runs one node here, in a namespace of its own so its status does not mix with the
    # stand-alone avoidance_decision's
    pre = {"recorder": f"--out '{tmp_path / 'bag'}' --all", "container": "--nodes avoidance_decision"}
    extra["container"] = "-r __ns:=/container_check"
    status_of = {"container": "container_check/avoidance_decision"}
    lib = install / PKG / "lib" / PKG
    env = {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "PYTHONPATH")}
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        for name in exes:
            use_sim = "-p use_sim_time:=true " if name != "quadrotor_sim" else ""
            cmd = (
                f". '{install}/setup.sh' && exec '{lib / name}' {pre.get(name, '')} --ros-args {use_sim}"
                f"-p diagnostics_period_s:=0.2 {extra.get(name, '')}"
            )
            # output to a file: a pipe no one reads while the nodes come up fills (64 KiB) and blocks a
            # node's logging, and a node blocked in a write cannot stop
            with (tmp_path / f"{name}.out").open("wb") as out:
                procs[name] = subprocess.Popen(["bash", "-c", cmd], cwd=tmp_path, env=env, stdout=out,
                                               stderr=subprocess.STDOUT)
        with Harness() as h:
            diags = h.collect(topics.DIAGNOSTICS, DiagnosticArray)
            up = h.spin_until(
                lambda: all(node_status(diags, status_of.get(n, n)) is not None or procs[n].poll() is not None
                            for n in exes), 60.0
            )
            silent = [n for n in exes if node_status(diags, status_of.get(n, n)) is None]
        early = {n: p.poll() for n, p in procs.items() if p.poll() is not None}
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 20.0
        for n, p in procs.items():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:  # a stop stuck 10 s has dumped every thread's stack
                text = (tmp_path / f"{n}.out").read_text(errors="replace")
                pytest.fail(f"{n} did not stop within 20 s of SIGINT; its output ends:\n{text[-6000:]}")
        outputs = {n: (tmp_path / f"{n}.out").read_text(errors="replace") for n in procs}
        assert up and not silent and not early, (silent, early, {n: outputs[n][-2000:] for n in silent or early})
        bad = {n: (p.returncode, outputs[n][-1500:]) for n, p in procs.items() if p.returncode != 0}
        assert not bad, bad
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


def test_each_installed_node_executable_refuses_a_bad_params_file_in_one_line(install: Path, tmp_path: Path) -> None:
    """What ``ros2 run spiral_avoid <node> --ros-args --params-file <bad>`` prints: one line, exit status 2."""
    bad = tmp_path / "bad.yaml"
    bad.write_text("vpc_controller:\n  ros__parameters:\n    horizon: [10\n")
    lib = install / PKG / "lib" / PKG
    for name in SIX_NODES:
        r = sourced(install, f"'{lib / name}' --ros-args --params-file '{bad}'")
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2, (name, r.returncode, r.stderr[-1500:])
        assert len(lines) == 1 and lines[0].startswith(f"[ERROR] {name}: ") and "not valid YAML" in lines[0], r.stderr
        assert "Traceback" not in r.stderr
