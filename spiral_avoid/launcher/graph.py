"""The graph's processes: :class:`Graph` writes the nodes' parameter files, starts every child with the
process launcher (:mod:`spiral_avoid.launcher.processes`) and stops them (the recorder last)."""

from __future__ import annotations

import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from spiral_avoid.core.local_params import file_local_specs
from spiral_avoid.core.params import load_params, params_dir
from spiral_avoid.launcher.config import (
    CONTAINER_MODULE,
    MONITOR,
    NODES,
    RECORDER,
    RECORDER_REPORT_PERIOD_S,
    SIM,
    GraphConfig,
    graph_topics,
    launch_overrides,
    namespaced_sections,
)
from spiral_avoid.launcher.processes import (
    Child,
    continue_children,
    escalate,
    free_udp_port,
    graph_env,
    reap_children,
    start_child,
    unique_children,
)
from spiral_avoid.nodes.naming import ros_args


class Graph:
    """The six node processes of one run (and the recorder, when recording): start, watch, stop (no orphans)."""

    def __init__(self, cfg: GraphConfig) -> None:
        self.cfg = cfg
        self.params_file = cfg.params_file or params_dir() / "spiral_avoid.yaml"
        self.params = load_params([self.params_file], local=file_local_specs())
        """The parameters the nodes run with (the user's ``--params-file``, else the package's), loaded
        once: the outcome's k_s and the plot use its T_s, never the package default."""
        self.log_dir = cfg.log_dir or Path(tempfile.mkdtemp(prefix="spiral_avoid_launch_"))
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.env = graph_env(cfg.domain_id)
        self.offboard_port = cfg.offboard_port or free_udp_port()
        self.children: dict[str, Child] = {}
        self.overrides_file = self.log_dir / "launch_overrides.yaml"
        self.recording_behind: list[str] | None = None
        """Sim topics the recorder had not written every message of when the graph was stopped (None:
        not checked, because not recording or the run did not finish)."""

    @property
    def names(self) -> tuple[str, ...]:
        """Every child, in start order: the recorder (when recording) first, then the nodes."""
        return ((RECORDER,) if self.cfg.record_dir is not None else ()) + NODES

    def processes(self) -> list[tuple[str, tuple[str, ...]]]:
        """Every child process in start order: (label, the nodes it runs). A ``--compose`` group starts
        where its first node would have (labelled ``a+b``), every other child alone."""
        group_of = {n: g for g in self.cfg.compose for n in g}
        out: list[tuple[str, tuple[str, ...]]] = []
        seen: set[str] = set()
        for name in self.names:
            if name not in seen:
                group = group_of.get(name, (name,))
                seen.update(group)
                out.append(("+".join(group), group))
        return out

    def waited_for(self) -> list[str]:
        """What the simulator waits for before sim time starts: every other child (and the monitor when plotting)."""
        names = [n for n in self.names if n != SIM]
        return [*names, MONITOR] if self.cfg.plot_path is not None else names

    def overrides(self) -> dict[str, Any]:
        """The launcher's per-node parameters (written as a ROS params file, node sections fully
        qualified under a namespace: rcl matches a bare ``feature_ingest:`` section to ``/feature_ingest`` only)."""
        out = launch_overrides(self.cfg, offboard_port=self.offboard_port, waited_for=self.waited_for())
        return namespaced_sections(out, self.cfg.namespace)

    def command(self, name: str) -> list[str]:
        """The command line of child ``name``: a node, the recorder, or a ``--compose`` group ``a+b``."""
        if "+" in name:
            return self.container_command(tuple(name.split("+")))
        if name == RECORDER:
            assert self.cfg.record_dir is not None
            return [sys.executable, "-m", "spiral_avoid.bags.recorder", "--out", str(self.cfg.record_dir), "--all",
                    "--use-sim-time", "--wait-for-publishers", ",".join(graph_topics(self.cfg.namespace)),
                    "--report-period", str(RECORDER_REPORT_PERIOD_S),
                    *(["--ros-args", *ros_args(self.cfg.namespace)] if self.cfg.namespace else [])]
        cmd = [sys.executable, "-m", f"spiral_avoid.nodes.{name}", "--ros-args", *ros_args(self.cfg.namespace),
               "--params-file", str(self.node_params_file)]
        if name != SIM:
            cmd += ["-p", "use_sim_time:=true"]
        return [*cmd, "--params-file", str(self.overrides_file)]

    def container_command(self, group: tuple[str, ...]) -> list[str]:
        """One process for ``group``: the same ROS arguments as each node's own, since rcl applies the
        parameter files' sections by node name. Sim time: every node but the simulator; with the simulator in
        the group, as per-node sections of a file of its own (:meth:`sim_time_file`), ``-p`` rules cannot
        name a node in a namespace."""
        cmd = [sys.executable, "-m", CONTAINER_MODULE, "--nodes", ",".join(group),
               "--executor", self.cfg.compose_executor, "--ros-args",
               *ros_args(self.cfg.namespace), "--params-file", str(self.node_params_file)]
        if SIM not in group:
            cmd += ["-p", "use_sim_time:=true"]
        else:
            cmd += ["--params-file", str(self.sim_time_file(group))]
        return [*cmd, "--params-file", str(self.overrides_file)]

    def sim_time_file(self, group: tuple[str, ...]) -> Path:
        """The ``use_sim_time: true`` sections of a group holding the simulator (written by :meth:`start`)."""
        return self.log_dir / f"sim_time.{'+'.join(group)}.yaml"

    @property
    def node_params_file(self) -> Path:
        """The parameter file the nodes get: the given one, or under a namespace its copy with the node
        sections fully qualified (written by :meth:`start`)."""
        return self.log_dir / "params_namespaced.yaml" if self.cfg.namespace else self.params_file

    def start(self) -> None:
        """Write the overrides and start every child (before any rclpy thread exists in this process)."""
        if self.cfg.signing_key is not None:
            self.cfg.signing_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.overrides_file.write_text(yaml.safe_dump(self.overrides(), width=1_000_000, sort_keys=True))
        if self.cfg.namespace:
            doc = yaml.safe_load(self.params_file.read_text(encoding="utf-8")) or {}
            self.node_params_file.write_text(yaml.safe_dump(namespaced_sections(doc, self.cfg.namespace),
                                                            width=1_000_000, sort_keys=False))
        for label, group in self.processes():
            if len(group) > 1 and SIM in group:
                doc = {n: {"ros__parameters": {"use_sim_time": True}} for n in group if n != SIM}
                self.sim_time_file(group).write_text(yaml.safe_dump(namespaced_sections(doc, self.cfg.namespace)))
            child = start_child(label, self.command(label), env=self.env, log_path=self.log_dir / f"{label}.log")
            for name in group:  # a composed group: each of its nodes is this child (its failures, exit status)
                self.children[name] = child

    def dead(self) -> list[Child]:
        """Children that have exited."""
        return [c for c in self.children.values() if c.poll() is not None]

    def pids(self) -> dict[str, int]:
        """Per node (and recorder) its process id; the nodes of a ``--compose`` group share one."""
        return {n: c.pid for n, c in self.children.items()}

    def process_pids(self) -> dict[str, int]:
        """Per child process (a ``--compose`` group labelled ``a+b``) its process id, each process once."""
        return {c.name: c.pid for c in self._unique(self.children.values())}

    @staticmethod
    def _unique(children: Iterable[Child]) -> list[Child]:
        """Each child process once (the nodes of a ``--compose`` group share theirs), in order."""
        return unique_children(children)

    def stop(self, *, grace_s: float = 10.0, term_s: float = 3.0) -> dict[str, int | None]:
        """Stop the nodes, then the recorder (so it records to the end); returns every child's exit code.

        Each group: SIGINT to every live child's process group, wait up to ``grace_s``, then SIGTERM,
        then SIGKILL (:mod:`spiral_avoid.launcher.processes`).
        """
        continue_children(self._unique(self.children.values()))
        nodes = self._unique(c for n, c in self.children.items() if n != RECORDER)
        escalate(nodes, grace_s=grace_s, term_s=term_s)
        escalate([c for n, c in self.children.items() if n == RECORDER], grace_s=grace_s, term_s=term_s)
        reap_children(self._unique(self.children.values()))
        return {n: c.exit_code for n, c in self.children.items()}

    def recorder_summary(self) -> str | None:
        """The recorder's last line (``recorded N messages on M topics to DIR``), if it printed one."""
        c = self.children.get(RECORDER)
        if c is None:
            return None
        lines = [ln for ln in c.tail(40).splitlines() if ln.startswith("recorded ")]
        return lines[-1] if lines else None
