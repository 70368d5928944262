"""The launcher's arguments and parameters, checked before anything starts: the parser (:func:`build_parser`),
the launcher's own arguments (:func:`check_args`), every parameter each node will get (:func:`check_graph_config`)
and the :class:`~spiral_avoid.launcher.config.GraphConfig` they ask for (:func:`config_from_args`)."""

from __future__ import annotations

import argparse
import fcntl
import functools
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import yaml

from spiral_avoid.core.errors import ParameterError, SpiralAvoidError
from spiral_avoid.core.local_params import (
    LOCAL_SCHEMA,
    REGULAR_VPC_KEYS,
    SIGNING_LINK_IDS,
    SUPERVISOR_VPC_KEYS,
    file_local_specs,
    local_spec,
)
from spiral_avoid.core.params import (
    SCHEMA,
    WILDCARD,
    check_ros_type,
    cross_check,
    load_params,
    params_dir,
    spec_for,
    validate_value,
)
from spiral_avoid.launcher.config import (
    BRIDGE,
    DEFAULT_COMPOSE,
    NODES,
    SIGNED_LINKS,
    SIM,
    SUPERVISOR,
    GraphConfig,
    default_domain_id,
    default_signing_state_dir,
    launch_overrides,
    parse_compose,
)
from spiral_avoid.launcher.errors import LaunchArgumentError
from spiral_avoid.mavlink.signing import config_from_params, load_secret_key
from spiral_avoid.nodes.naming import check_namespace
from spiral_avoid.sim.encounters import KINDS, Encounter, EncounterConfig, generate_encounter

__all__ = ["ARG_SPECS", "LaunchArgumentError", "build_parser", "check_args", "check_graph_config", "config_from_args"]


class _Parser(argparse.ArgumentParser):
    """argparse with its errors on one line (``prog: error: ...``), exit status 2."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")


ARG_SPECS: dict[str, tuple[str, str]] = {
    "--seed": (SIM, "seed"),
    "--rate": (SIM, "real_time_factor"),
    "--duration": (SIM, "duration_s"),
    "--gcs-port": (SIM, "gcs_remote_port"),
    "--startup-timeout": (SIM, "startup_timeout_s"),
}
"""Launcher arguments that become a node parameter: the (node, key) whose spec checks them."""


def _node_spec(node: str, key: str) -> Any:
    """The spec of ``key`` as ``node`` declares it (its own keys, the shared schema, the run-time keys)."""
    spec = local_spec(node, key)
    if spec is None and node in SCHEMA:
        spec = spec_for(node, key)
    return spec


def check_args(args: argparse.Namespace) -> None:
    """The launcher's own arguments, with the specs of the node parameters they become; raises
    :class:`LaunchArgumentError` (or :class:`~spiral_avoid.core.errors.ParameterError`) in one line."""
    for flag, (node, key) in ARG_SPECS.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is not None:
            validate_value(flag, key, value, _node_spec(node, key))
    if args.duration is not None and not args.duration > 0.0:
        raise LaunchArgumentError("--duration must be > 0")
    if not args.startup_timeout > 0.0:
        raise LaunchArgumentError("--startup-timeout must be > 0 (the launcher's start-up deadline)")
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0.0):
        raise LaunchArgumentError(f"--timeout must be a finite number of seconds > 0 (got {args.timeout!r})")
    if args.domain_id is not None and not 0 <= args.domain_id <= 101:
        raise LaunchArgumentError("--domain-id must lie in 0..101 (DDS port range)")
    try:
        check_namespace(args.namespace)
    except ValueError as exc:
        raise LaunchArgumentError(f"--namespace {exc}") from exc
    parse_compose(getattr(args, "compose", DEFAULT_COMPOSE))
    if args.record is not None and args.record.exists():
        raise LaunchArgumentError(f"--record {args.record}: already exists (the bag directory must be new)")
    if getattr(args, "foxglove", None) is not None:
        from spiral_avoid.viz.foxglove_live import check_port

        check_port(args.foxglove)
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        raise LaunchArgumentError(f"--plot {args.plot}: expected a .png file name")
    for flag, path in (("--log-dir", args.log_dir), ("--record", args.record), ("--plot", args.plot)):
        if path is not None:
            _check_creatable(flag, path, directory=flag != "--plot")
    if args.signing_state_dir is not None and args.signing_key is None:
        raise LaunchArgumentError("--signing-state-dir is only used with --signing-key")
    if args.signing_key is not None:
        load_secret_key(args.signing_key, param="--signing-key")
        _check_creatable("--signing-state-dir", args.signing_state_dir or default_signing_state_dir(), directory=True)


def _check_signing(cfg: GraphConfig, eff: Mapping[str, Mapping[str, Any]]) -> None:
    """Every signed link's key and timestamp file as its node will check them (``config_from_params``), each
    link with a timestamp file of its own that no running process holds. Files in the launcher's state
    directory are checked without it: the launcher creates it at start."""
    used: dict[Path, str] = {}
    for node, prefix in SIGNED_LINKS:
        values = eff[node]
        key = str(values.get(f"{prefix}signing_key_file", ""))
        ts = str(values.get(f"{prefix}signing_timestamp_file", ""))
        if not key or (prefix == "gcs_" and not int(values.get("gcs_remote_port", 0))):
            continue  # an unsigned link, or no GCS link at all
        link_id = int(values.get(f"{prefix}signing_link_id", SIGNING_LINK_IDS[prefix.rstrip("_") or node]))
        where = f"{node}.{prefix}signing_timestamp_file"
        if ts and Path(ts).parent == cfg.signing_dir and not cfg.signing_dir.is_dir():
            load_secret_key(key, param=f"{node}.{prefix}signing_key_file")
        else:
            config_from_params(key, link_id, ts, node=node, prefix=prefix)
        path = Path(ts).absolute()
        if path in used:
            raise ParameterError(f"{where}={ts!r}: also the timestamp file of {used[path]}; give each link its own")
        used[path] = where
        if _locked(path.with_name(path.name + ".lock")):
            raise ParameterError(f"{where}={ts!r}: in use by another process (another launch with the same "
                                 "--signing-state-dir?)")


def _locked(lock_path: Path) -> bool:
    """True if another process holds the ``flock`` a signing state takes on ``lock_path``."""
    try:
        fh = open(lock_path, "rb")  # noqa: SIM115 (closed below)
    except OSError:
        return False  # no lock file: nobody ever held it
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        fh.close()  # closing drops a lock we took
    return False


def _check_creatable(flag: str, path: Path, *, directory: bool) -> None:
    """``path`` can be created (or, a directory, is one): its nearest existing ancestor is a writable directory."""
    if path.exists():
        if directory and not path.is_dir():
            raise LaunchArgumentError(f"{flag} {path}: exists and is not a directory")
        return
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise LaunchArgumentError(f"{flag} {path}: cannot be created ({parent} is not a writable directory)")


def _file_local_values(path: Path) -> dict[str, dict[str, Any]]:
    """The node-local keys (beyond :data:`~spiral_avoid.core.params.SCHEMA`) a parameter file gives, per node
    of :data:`NODES` (``/**`` ones for every node); the file must have passed ``load_params``."""
    doc = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    out: dict[str, dict[str, Any]] = {n: {} for n in NODES}
    for section in (WILDCARD, *NODES):  # the node's own section after /**, as ROS merges them
        values = (doc.get(section) or {}).get("ros__parameters") or {}
        for node in NODES if section == WILDCARD else (section,):
            out[node].update({k: v for k, v in values.items() if k in LOCAL_SCHEMA.get(node, {})})
    return out


def _rule(node: str, build: Callable[[], Any]) -> None:
    """Run one of a node's own config checks (a core constructor); its error names the node."""
    try:
        build()
    except SpiralAvoidError as exc:
        msg = str(exc).removeprefix("vpc_controller: ")  # the VPC's own bounds check, run for another node
        raise ParameterError(msg if msg.startswith(f"{node}:") else f"{node}: {msg}") from exc
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{node}: {exc}") from exc


def check_graph_config(cfg: GraphConfig) -> None:
    """Every parameter each node of the graph will get, checked as the node checks it, before anything starts.

    The parameter file (``cfg.params_file`` or the package's) as the nodes read it (ROS types
    included), the launcher's overrides against each node's specs, then the nodes' cross-checks with
    :func:`~spiral_avoid.core.params.cross_check` and the core's own config constructors (the ones the nodes
    call). Raises :class:`ParameterError` in one line.
    """
    from spiral_avoid.core.decision import DecisionConfig
    from spiral_avoid.core.image_cue import ImageCueConfig, check_cue
    from spiral_avoid.core.rates import RateFilterConfig
    from spiral_avoid.core.size_rate import SizeFilterConfig
    from spiral_avoid.core.supervisor import SupervisorConfig
    from spiral_avoid.core.vpc_model import VPCConfig
    from spiral_avoid.sim.camera import CameraConfig
    from spiral_avoid.sim.plant import PlantConfig

    path = cfg.params_file or params_dir() / "spiral_avoid.yaml"
    params = load_params([path], local=file_local_specs(), ros_types=True)
    given = _file_local_values(path)
    overrides = launch_overrides(cfg, offboard_port=cfg.offboard_port or 1, waited_for=list(NODES))
    for node, body in overrides.items():
        for key, value in body["ros__parameters"].items():
            spec = _node_spec(node, key) if node in NODES else None
            if spec is None:
                raise ParameterError(f"launcher override: node '{node}' has no parameter '{key}'")
            check_ros_type(f"launcher override: {node}", key, value, spec)
            validate_value(f"launcher override: {node}", key, value, spec)
            given[node][key] = value
    eff = {n: {**params.get(n, {}), **given[n]} for n in NODES}
    for node in NODES:  # schema keys the overrides set replace the file's
        if node in SCHEMA:
            eff[node].update({k: v for k, v in overrides.get(node, {}).get("ros__parameters", {}).items()
                              if k in SCHEMA[node]})
    defaults = load_params()
    sup, vpc = eff[SUPERVISOR], eff["vpc_controller"]
    _rule("feature_ingest", lambda: (RateFilterConfig.from_params(eff["feature_ingest"]),
                                     SizeFilterConfig.from_params(eff["feature_ingest"])))
    dec = eff["avoidance_decision"]
    _rule("avoidance_decision", lambda: (DecisionConfig.from_params(dec), ImageCueConfig.from_params(dec),
                                         check_cue(str(dec["overtaking_cue"]))))
    _rule("vpc_controller", lambda: VPCConfig.from_params(vpc))
    if sup["guard_enabled"]:  # the supervisor node's refusal (resolution_supervisor.py)
        raise ParameterError(f"{SUPERVISOR}: 'guard_enabled' true is not supported by the node graph yet (guarded "
                             "mode runs in-process only: campaign, demo, replay); set it false")
    # The nodes that declare the VPC's command bounds themselves (defaults: the package's vpc_controller
    # values, not the file's) check them as the VPC does; every node's values pass the shared cross-checks.
    bounds: dict[str, dict[str, Any]] = {}
    for node, keys in ((SUPERVISOR, SUPERVISOR_VPC_KEYS), (BRIDGE, REGULAR_VPC_KEYS), (SIM, REGULAR_VPC_KEYS)):
        bounds[node] = {**defaults["vpc_controller"], **{k: eff[node][k] for k in keys if k in eff[node]}}
    for node in NODES:
        view = {**eff[node], **{k: v for k, v in bounds.get(node, {}).items() if k in REGULAR_VPC_KEYS}}
        cross_check(node, view)
    for node in bounds:
        _rule(node, functools.partial(VPCConfig.from_params, bounds[node]))
    _check_same_vpc_bounds(vpc, bounds[SUPERVISOR])
    _rule(SUPERVISOR, lambda: SupervisorConfig.from_params(sup, bounds[SUPERVISOR]))
    _check_signing(cfg, eff)
    simp = eff[SIM]
    _rule(SIM, lambda: (PlantConfig.from_params(simp), CameraConfig.from_params(simp),
                        EncounterConfig.from_params(simp), Encounter.from_json(str(simp["encounter_json"]))))


def _check_same_vpc_bounds(vpc: Mapping[str, Any], sup: Mapping[str, Any]) -> None:
    """The supervisor's copy of the VPC's Q and command bounds is the VPC's: it never flies a command
    outside its own bounds and takes L = max Q for J_psi*, so a difference would silently turn VPC
    commands into regular control (the in-process runs read one section)."""
    differ = [f"{k} {sup[k]!r} vs {vpc[k]!r}" for k in SUPERVISOR_VPC_KEYS if sup[k] != vpc[k]]
    if differ:
        raise ParameterError(
            f"{SUPERVISOR}: its copy of the VPC's parameters differs from vpc_controller's ({', '.join(differ)}): "
            f"set {', '.join(SUPERVISOR_VPC_KEYS)} the same in both sections"
        )


def build_parser(description: str) -> argparse.ArgumentParser:
    """The ``spiral-avoid-launch`` argument parser (``description``: the first paragraph of its ``--help``)."""
    ap = _Parser(prog="spiral-avoid-launch", description=description)
    ap.add_argument("--encounter", choices=KINDS, default="collision", help="encounter kind (default collision)")
    ap.add_argument("--seed", type=int, default=0, help="encounter seed (geometry and noise; default 0)")
    ap.add_argument("--rate", type=float, default=1.0, help="real-time factor of the sim (> 1 runs faster; default 1)")
    ap.add_argument(
        "--duration",
        type=float,
        default=None,
        help="encounter time to fly, s (default: the encounter's duration, t_cpa + margin)",
    )
    ap.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="record every topic of the run into the rosbag2 (MCAP) bag directory DIR (must not exist)",
    )
    ap.add_argument(
        "--plot", type=Path, default=None, metavar="FILE.png", help="draw the flight (tracks, J_psi*, range) into FILE"
    )
    ap.add_argument("--json", action="store_true", help="print the outcome as one JSON object on the last line")
    ap.add_argument(
        "--domain-id", type=int, default=None,
        help="ROS_DOMAIN_ID of the graph (0..101; default: a free one, locked for the run)",
    )
    ap.add_argument(
        "--namespace", default="", metavar="NS",
        help="ROS namespace of the whole graph (e.g. /uav1: topics /uav1/..., sim clock /uav1/clock), so that "
        "several launchers fly in one domain without cross-talk (default: none, the root namespace)",
    )
    ap.add_argument("--params-file", type=Path, default=None, help="ROS parameter file (default: the package's)")
    ap.add_argument("--log-dir", type=Path, default=None, help="where the node logs go (default: a new temp dir)")
    ap.add_argument("--startup-timeout", type=float, default=90.0, help="wall s for the graph to come up (default 90)")
    ap.add_argument("--timeout", type=float, default=None, help="overall wall-time limit, s")
    ap.add_argument("--gcs-port", type=int, default=0, help="also stream to a ground station on this UDP port")
    ap.add_argument("--quiet", action="store_true", help="no live status line (the start-up lines still go to stderr)")
    ap.add_argument(
        "--overtaking",
        choices=("auto", "true", "false"),
        default="auto",
        help="overtaking input of the decision: auto = avoidance_decision's cue from the image (default); "
        "true/false = manual override",
    )
    ap.add_argument(
        "--realtime",
        action="store_true",
        help="run the nodes under SCHED_FIFO (needs CAP_SYS_NICE or an rtprio limit; refused = normal scheduling, "
        "with a warning); lowers the 40 Hz period's jitter on a loaded machine",
    )
    ap.add_argument(
        "--compose",
        default=DEFAULT_COMPOSE,
        metavar="SPEC",
        help="run nodes together in one process and executor (spiral_avoid.nodes.container), still over topics: "
        "none (one process per node), all, avoidance (the four avoidance nodes; sim and bridge separate) or "
        "groups like feature_ingest+avoidance_decision,vpc_controller+resolution_supervisor "
        f"(default {DEFAULT_COMPOSE})",
    )
    ap.add_argument(
        "--stop-on-node-failure",
        action="store_true",
        help="stop every node when one dies or hangs (default: report it and keep the flight going to its end, "
        "the supervisor flying regular control)",
    )
    ap.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="sign the MAVLink links (simulator offboard and GCS, bridge) with the MAVLink 2 key in FILE "
        "(32 raw bytes or 64 hex digits, e.g. from 'openssl rand -hex 32'); unsigned and forged frames are refused",
    )
    ap.add_argument(
        "--signing-state-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where each signed link keeps its timestamps across runs (default $XDG_STATE_HOME/spiral_avoid/signing, "
        "i.e. ~/.local/state/spiral_avoid/signing)",
    )
    ap.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=8765,
        default=None,
        metavar="PORT",
        help="serve the flight live to Foxglove over its WebSocket protocol on ws://127.0.0.1:PORT "
        "(default 8765; 0 = any free port, printed); layout in foxglove/spiral_avoid_layout.json",
    )
    return ap


def config_from_args(args: argparse.Namespace) -> GraphConfig:
    """The graph the arguments ask for, every argument and parameter checked (:func:`check_args`,
    :func:`check_graph_config`); raises :class:`~spiral_avoid.core.errors.SpiralAvoidError` in one line."""
    check_args(args)
    files = [args.params_file] if args.params_file is not None else None
    try:
        params = load_params(files, local=file_local_specs(), ros_types=True)
    except ParameterError as exc:
        raise ParameterError(f"{'--params-file: ' if files else ''}{exc}") from exc
    enc = generate_encounter(args.encounter, args.seed, EncounterConfig.from_params(params["quadrotor_sim"]))
    cfg = GraphConfig(
        encounter=enc,
        rate=float(args.rate),
        duration_s=args.duration,
        domain_id=default_domain_id() if args.domain_id is None else int(args.domain_id),
        params_file=args.params_file,
        log_dir=args.log_dir,
        startup_timeout_s=float(args.startup_timeout),
        gcs_port=int(args.gcs_port),
        record_dir=args.record,
        plot_path=args.plot,
        realtime=bool(args.realtime),
        overtaking=None if args.overtaking == "auto" else args.overtaking == "true",
        stop_on_node_failure=bool(args.stop_on_node_failure),
        signing_key=args.signing_key,
        signing_state_dir=args.signing_state_dir,
        namespace=check_namespace(args.namespace),
        compose=parse_compose(args.compose),
    )
    check_graph_config(cfg)
    return cfg
