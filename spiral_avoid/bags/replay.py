"""``spiral-avoid-replay BAG``: replay a recorded encounter through the avoidance stages.

``BAG`` is a rosbag2 bag directory (``metadata.yaml`` optional) or a bare ``.mcap`` file; bags
written by ``ros2 bag record`` on a Jazzy machine work as long as they carry the inputs
``/camera/bearing`` (``geometry_msgs/Vector3Stamped``), ``/vehicle/attitude`` (``sensor_msgs/Imu``)
and ``/vehicle/velocity`` (``geometry_msgs/TwistStamped``) under these names or remapped with
``--map /recorded:/expected``, and ``/camera/angular_size`` (``sensor_msgs/JointState``) when the bag
has it. Other topics are ignored (ground truth and the encounter record are copied to the output bag).

Overtaking: ``--overtaking auto`` (default) decides with the image cue, as the node graph does
(from the recorded apparent sizes; a bag without them gives ``no_size``, i.e. not overtaking);
``true`` or ``false`` is the manual override (``avoidance_decision.overtaking_override``).

Modes:

- ``--mode offline`` (default): the core pipeline in-process, as fast as possible, on the inputs'
  header-stamp time base (:mod:`spiral_avoid.bags.offline`). Deterministic: replaying the same bag
  twice gives byte-identical output bags and reports.
- ``--mode graph``: publishes ``/clock`` and the inputs into the running node graph at the recorded
  timing (``--rate`` times faster) and captures what the nodes publish
  (:mod:`spiral_avoid.bags.graph`); ``--start-nodes`` starts the four avoidance nodes itself.

Writes a new bag (``--out``, default ``<BAG>_replay_<mode>``; ``--no-bag`` skips it) with the inputs
and the replayed outputs, prints a summary (``--json``: the JSON report instead) and writes the JSON
report to ``--report FILE``. Exit status: 0 when the bag was read completely and the replay ran;
2 with a one-line error when the path is unreadable, the bag is empty, truncated or corrupted
(what could be read is still replayed and reported), or inputs are missing or of the wrong type, or an
input message is in a frame that is neither native nor convertible (the error names the topic, the
frame and the accepted frames).

Frames: every input message's ``header.frame_id`` is checked. Native frames (``base_link_frd``,
``odom_ned``, ``camera_frd``) are used as they are; ROS-convention ones (attitude in ``base_link``,
FLU w.r.t. ENU; velocity in ``odom``/``map``, ENU; bearing and size in ``*_optical(_frame)``) are
converted by the same functions the nodes' gates use (``spiral_avoid.nodes.native_frames.to_native``),
and the replay bag and graph replay carry the converted messages. Bags this package recorded before
the REP-103/105 names (``base_link`` meaning FRD, ``ned``, ``camera``) are recognised by their world
frame ``ned`` and read with those names mapped onto the native frames (a note in ``problems``). The
report's ``input_frames`` lists the frames each input carried.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from spiral_avoid.bags.contract import TRUTH, contract_qos
from spiral_avoid.bags.offline import (
    OPTIONAL,
    REQUIRED,
    Inputs,
    ReplayInputError,
    ReplayResult,
    load_inputs,
    parse_map,
    replay_offline,
    resolve_topics,
)
from spiral_avoid.bags.reader import Bag, BagReadError, decode, read_bag
from spiral_avoid.bags.report import (
    Outputs,
    Tolerance,
    compare,
    outputs_dict,
    recorded_outputs,
    summary_text,
    tolerance_for,
)
from spiral_avoid.bags.schemas import SchemaError, serialize
from spiral_avoid.bags.writer import BagWriteError, BagWriter
from spiral_avoid.core.errors import SpiralAvoidError
from spiral_avoid.core.local_params import file_local_specs, node_local_keys
from spiral_avoid.core.params import load_params, params_dir
from spiral_avoid.core.supervisor import Mode
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.naming import status_name

REPORT_TOPIC = "/replay/report"
REPLAY_OUTPUTS = (topics.FEATURES, topics.REFERENCE, topics.DECISION, topics.VPC_OUTPUT, topics.MODE, topics.J_PSI,
                  topics.SUPERVISOR_STATE, topics.SETPOINT)


def _ns(t: float) -> int:
    return max(0, round(t * 1e9))


def replayed_outputs(res: ReplayResult) -> Outputs:
    """Offline result -> :class:`Outputs` for comparison."""
    d = res.decision
    return Outputs(
        decision_branch=d.branch if d else None,
        explanation=d.explanation if d else None,
        k_d=res.k_d,
        k_s=res.k_s,
        mode_changes=[(k, m.value) for k, m in res.mode_changes],
        setpoints=res.setpoints(),
    )


def encounter_of(bag: Bag) -> dict[str, Any] | None:
    """The encounter record (``/sim/encounter`` JSON, else ``custom_data``), or None."""
    info = bag.topics.get(topics.ENCOUNTER.root_name)
    texts: list[str] = []
    if info is not None and info.msgtype == topics.ENCOUNTER.type_name:
        for m in bag.on(topics.ENCOUNTER.root_name)[:1]:
            with contextlib.suppress(SchemaError):
                texts.append(str(decode(info.msgtype, m.data).data))
    if "encounter.json" in bag.custom_data:
        texts.append(bag.custom_data["encounter.json"])
    for text in texts:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError:
            continue
        if isinstance(doc, dict):
            return doc
    return None


def min_recorded_range(bag: Bag) -> float | None:
    """Smallest ``/sim/range`` value in the bag (ground truth), m."""
    info = bag.topics.get(topics.TRUTH_RANGE.root_name)
    if info is None or info.msgtype != topics.TRUTH_RANGE.type_name:
        return None
    best: float | None = None
    for m in bag.on(topics.TRUTH_RANGE.root_name):
        try:
            v = float(decode(info.msgtype, m.data).data)
        except SchemaError:
            continue
        if math.isfinite(v):
            best = v if best is None else min(best, v)
    return best


def encounter_start_s(bag: Bag) -> float | None:
    """Sim time at which the encounter started (``quadrotor_sim`` status on ``/diagnostics``), or None."""
    info = bag.topics.get(topics.DIAGNOSTICS.root_name)
    if info is None or info.msgtype != topics.DIAGNOSTICS.type_name:
        return None
    for m in bag.on(topics.DIAGNOSTICS.root_name):
        try:
            msg = decode(info.msgtype, m.data)
        except SchemaError:
            continue
        for st in msg.status:
            if str(st.name).lstrip("/") == status_name(bag.namespace, "quadrotor_sim"):  # shared /diagnostics
                for kv in st.values:
                    if kv.key == "encounter_start_s" and kv.value:
                        try:
                            return float(kv.value)
                        except ValueError:
                            pass
    return None


def time_base(encounter_start: float | None, first_input_ns: int, dt: float) -> dict[str, Any]:
    """In which time the report's ``k`` and ``*_s`` values are.

    ``encounter``: the simulator's ``encounter_start_s`` is in the bag; times are seconds since it,
    steps ``k`` are the control steps of the stamp clock (``k * T_s`` = stamp), as the graph counts
    them. ``first_input``: a bag from elsewhere (no simulator status); times are seconds since the
    control step of the first input stamp and ``k`` counts from it, so an epoch-stamped bag reports
    k = 44, 2.2 s, not k = 7e10. ``*_stamp_s`` values are always the stamp clock."""
    if encounter_start is not None:
        return {"name": "encounter", "origin_stamp_s": encounter_start, "k_origin": 0,
                "meaning": "s since the simulator's encounter start; k = stamp / T_s"}
    k0 = round(first_input_ns * 1e-9 / dt)
    return {"name": "first_input", "origin_stamp_s": k0 * dt, "k_origin": k0,
            "meaning": "s and control steps since the first input stamp (no simulator status in the bag)"}


def overtaking_choice(choice: str) -> bool | None:
    """``--overtaking``: ``auto`` -> None (the image cue decides), ``true`` / ``false`` -> the manual override."""
    if choice == "auto":
        return None
    return choice == "true"


def build_report(*, bag: Bag, bag_arg: str, mode: str, inputs: Inputs, ignored: list[str], replayed: Outputs,
                 recorded: Outputs, dt: float, decision: dict[str, Any] | None, overtaking: bool | None,
                 frames: Mapping[str, int], problems: list[str], tol: Tolerance,
                 extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The report as one JSON-friendly dict (no wall-clock values)."""
    verdict, differences, sp = compare(recorded, replayed, tol)
    rng = min_recorded_range(bag)
    start = encounter_start_s(bag)
    base = time_base(start, inputs.first_ns, dt)
    origin, k0 = base["origin_stamp_s"], base["k_origin"]

    def rel(k: int | None) -> float | None:
        return None if k is None else k * dt - origin

    def step(k: int | None) -> int | None:
        return None if k is None else k - k0

    report: dict[str, Any] = {
        "bag": bag_arg,
        "mode": mode,
        "truncated": bag.truncated,
        "corrupted": bag.corrupted,
        "problems": problems,
        "inputs": {t.root_name: inputs.counts.get(t.root_name, 0) for t in REQUIRED},
        "input_topics": dict(inputs.source_topic),
        "input_frames": {name: dict(sorted(seen.items())) for name, seen in sorted(inputs.frames.items())},
        "ignored_topics": ignored,
        "encounter": encounter_of(bag),
        "encounter_start_s": start,
        "namespace": bag.namespace or None,  # the vehicle namespace the bag was recorded under (read as root)
        "overtaking": overtaking,
        "control_period_s": dt,
        "decision": decision,
        "time_base": base,
        "k_d": step(replayed.k_d),
        "k_d_s": rel(replayed.k_d),
        "k_d_stamp_s": None if replayed.k_d is None else replayed.k_d * dt,
        "k_s": step(replayed.k_s),
        "k_s_s": rel(replayed.k_s),
        "k_s_stamp_s": None if replayed.k_s is None else replayed.k_s * dt,
        "mode_changes": [{"k": k - k0, "t_s": k * dt - origin, "mode": m} for k, m in replayed.mode_changes],
        "frames": dict(frames),
        "recorded": None if recorded.empty else outputs_dict(recorded, dt, origin, k0),
        "setpoint_diff": None if sp is None else sp.as_dict(),
        "tolerance": tol.as_dict(),
        "verdict": verdict,
        "differences": differences,
        "ground_truth": None if rng is None else {"min_range_m": rng},
    }
    if extra:
        report.update(extra)
    return report


def decision_dict(res: ReplayResult) -> dict[str, Any] | None:
    """JSON form of the offline decision (with psi_kd)."""
    if res.decision is None:
        return None
    d = res.decision.as_dict()
    d["psi_kd"] = res.psi_kd
    return d


def write_replay_bag(out: Path, *, bag: Bag, inputs: Inputs, outputs: list[tuple[int, str, Any]],
                     report: Mapping[str, Any], mode: str) -> None:
    """Write the replay bag: inputs (contract names, stamp-time log times), truth, outputs, report."""
    from std_msgs.msg import String

    custom = {k: v for k, v in bag.custom_data.items() if k.startswith("encounter.")}
    custom["spiral_avoid.source"] = f"spiral-avoid-replay --mode {mode} of {bag.path.name}"
    entries: list[tuple[int, int, str, bytes]] = []
    seq = 0
    w = BagWriter(out, custom_data=custom, flush_period_s=math.inf)
    try:
        for t in REQUIRED:
            info = bag.topics[inputs.source_topic[t.root_name]]
            w.add_topic(t.root_name, t.type_name, offered_qos=contract_qos(t), definition=info.definition or None)
        for t in OPTIONAL:
            if t.root_name in inputs.source_topic:
                info = bag.topics[inputs.source_topic[t.root_name]]
                w.add_topic(t.root_name, t.type_name, offered_qos=contract_qos(t), definition=info.definition or None)
        seq_inputs = ((topics.CAMERA_BEARING, inputs.bearings), (topics.ATTITUDE, inputs.attitudes),
                      (topics.VELOCITY, inputs.velocities), (topics.CAMERA_ANGULAR_SIZE, inputs.sizes))
        for t, items in seq_inputs:
            for ns, _, m in items:
                entries.append((ns, seq, t.root_name, m.data))
                seq += 1
        for t in TRUTH:
            truth = bag.topics.get(t.root_name)
            if truth is None or truth.msgtype != t.type_name:
                continue
            w.add_topic(t.root_name, t.type_name, offered_qos=contract_qos(t), definition=truth.definition or None)
            for m in bag.on(t.root_name):
                entries.append((m.log_time_ns, seq, t.root_name, m.data))
                seq += 1
        produced = {topic for _, topic, _ in outputs}
        for t in REPLAY_OUTPUTS:
            if t.root_name in produced:
                w.add_topic(t.root_name, t.type_name, offered_qos=contract_qos(t))
        for ns, topic, msg in outputs:
            entries.append((ns, seq, topic, serialize(msg)))
            seq += 1
        entries.sort(key=lambda e: (e[0], e[1]))
        for ns, _, topic, data in entries:
            w.write(topic, data, ns)
        w.add_topic(REPORT_TOPIC, "std_msgs/msg/String", offered_qos=contract_qos(topics.ENCOUNTER))
        last = entries[-1][0] if entries else 0
        w.write_msg(REPORT_TOPIC, String(data=json.dumps(report, sort_keys=True)), last)
    finally:
        w.close()


def offline_outputs(res: ReplayResult) -> list[tuple[int, str, Any]]:
    """The messages the four nodes would have published for ``res``: (log ns, topic, msg)."""
    from std_msgs.msg import Float64, String

    from spiral_avoid.nodes.avoidance_decision import decision_status
    from spiral_avoid.nodes.messages import features_msg_from_estimate, joint_state, supervisor_state_msg

    out: list[tuple[int, str, Any]] = []
    for f in res.frames:
        e = f.estimate
        if e is not None:  # as feature_ingest publishes them: decision rates, rate std and size included
            out.append((_ns(f.t), topics.FEATURES.root_name, features_msg_from_estimate(e, f.size)))
    prev: Mode | None = None
    for r in res.records:
        ns = _ns(r.t)
        if res.k_d is not None and r.k == res.k_d and res.decision is not None:
            psi_kd = float(res.psi_kd or 0.0)
            d = res.decision
            out.append((ns, topics.REFERENCE.root_name,
                        joint_state(r.t, topics.REFERENCE_NAMES, (d.sigma_ref, d.gamma_ref, psi_kd))))
            out.append((ns, topics.DECISION.root_name,
                        decision_status(d, psi_kd=psi_kd, k_d_s=r.t, overtaking=bool(res.overtaking),
                                        source=res.overtaking_source, cue=res.image_cue)))
        if r.mode is not prev:
            out.append((ns, topics.MODE.root_name, String(data=r.mode.value)))
            prev = r.mode
        out.append((ns, topics.SETPOINT.root_name,
                    joint_state(r.t, topics.SETPOINT_NAMES, (r.thrust_n, r.yaw_rate_cmd_radps), frame_id=r.source)))
        if math.isfinite(r.j_psi):
            out.append((ns, topics.J_PSI.root_name, Float64(data=float(r.j_psi))))
        out.append((ns, topics.SUPERVISOR_STATE.root_name, supervisor_state_msg(r.t, r.k, r.mode, r.j_psi)))
    return out


def default_out(bag_path: Path, mode: str) -> Path:
    """``<bag>_replay_<mode>`` next to the bag (``_2``, ``_3`` ... when taken)."""
    base = bag_path.with_suffix("") if bag_path.is_file() else bag_path
    cand = base.parent / f"{base.name}_replay_{mode}"
    i = 2
    while cand.exists():
        cand = base.parent / f"{base.name}_replay_{mode}_{i}"
        i += 1
    return cand


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spiral-avoid-replay", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag", help="bag directory or .mcap file")
    ap.add_argument("--mode", choices=("offline", "graph"), default="offline")
    ap.add_argument("--rate", type=float, default=1.0, help="graph mode: playback speed factor (default 1)")
    ap.add_argument("--map", action="append", default=[], metavar="/OLD:/NEW",
                    help="treat the bag's topic /OLD as /NEW (repeatable)")
    ap.add_argument("--out", help="output bag directory (default <BAG>_replay_<mode>)")
    ap.add_argument("--no-bag", action="store_true", help="do not write an output bag")
    ap.add_argument("--report", metavar="FILE.json", help="write the JSON report here")
    ap.add_argument("--json", action="store_true", help="print the JSON report instead of the summary")
    ap.add_argument("--params", action="append", default=[], metavar="FILE.yaml",
                    help="parameter file layered over the package defaults (repeatable)")
    ap.add_argument("--overtaking", choices=("auto", "true", "false"), default="auto",
                    help="overtaking input of the decision (auto: the image cue, from the recorded apparent sizes; "
                         "true/false: manual override)")
    ap.add_argument("--thrust-tol", type=float, default=None,
                    help="N, for the verdict (default: 1e-6 for an in-process bag, 0.01 for a graph bag or replay)")
    ap.add_argument("--yaw-rate-tol", type=float, default=None,
                    help="rad/s, for the verdict (default: 1e-6 in process, 0.01 graph)")
    ap.add_argument("--start-nodes", action="store_true",
                    help="graph mode: start the four avoidance nodes (use_sim_time) for the replay")
    ap.add_argument("--settle", type=float, default=2.0, help="graph mode: wall s to wait for outputs at the end")
    ap.add_argument("--discovery-timeout", type=float, default=30.0,
                    help="graph mode: wall s to wait for the nodes' subscriptions")
    return ap


def run(args: argparse.Namespace) -> tuple[dict[str, Any], int, str | None]:
    """Replay per ``args``; returns (report, exit status, one-line error or None)."""
    mapping = parse_map(args.map)
    param_files = sorted(params_dir().glob("*.yaml")) + [Path(p) for p in args.params]
    params = load_params(param_files, local=file_local_specs())
    dt = float(params["vpc_controller"]["control_period_s"])
    bag = read_bag(args.bag)
    if not bag.messages:
        raise ReplayInputError(f"{args.bag}: the bag holds no messages"
                               + (f" ({'; '.join(bag.problems)})" if bag.problems else ""))
    source, _, ignored = resolve_topics(bag, mapping)
    inputs = load_inputs(bag, mapping)
    recorded = recorded_outputs(bag, dt, source)
    override = overtaking_choice(args.overtaking)
    problems = list(bag.problems) + inputs.problems
    if args.mode == "offline":
        unused = node_local_keys(args.params)
        if unused:
            problems.append(f"offline replay runs the core stages with the shared parameters only; "
                            f"not used (they configure the nodes, --mode graph): {', '.join(unused)}")
        res = replay_offline(inputs, params, overtaking=override)
        replayed = replayed_outputs(res)
        outputs = offline_outputs(res)
        decision = decision_dict(res)
        frames = {"accepted": res.frames_accepted, "rejected": res.frames_rejected}
        overtaking = res.overtaking
        extra: dict[str, Any] = {"overtaking_override": override, "overtaking_source": res.overtaking_source,
                                 "overtaking_image": None if res.image_cue is None else res.image_cue.as_dict()}
    else:
        from spiral_avoid.bags.graph import replay_graph

        g = replay_graph(inputs, bag, dt=dt, rate=args.rate, start_nodes=args.start_nodes, settle_s=args.settle,
                         discovery_timeout_s=args.discovery_timeout, overtaking=override, params_files=args.params)
        replayed, outputs, decision = g.outputs, g.messages, g.decision
        frames = {"features": g.features}
        problems += g.problems
        ov = None if decision is None else decision.get("overtaking")
        overtaking = None if ov is None else ov == "true"
        extra = {"rate": args.rate, "supervisor_waits_expired": g.supervisor_waits_expired,
                 "overtaking_override": override,
                 "overtaking_source": None if decision is None else decision.get("overtaking_source")}
    tol = tolerance_for(graph_bag=encounter_start_s(bag) is not None, graph_replay=args.mode == "graph")
    if args.thrust_tol is not None or args.yaw_rate_tol is not None:
        tol = replace(tol, thrust_n=tol.thrust_n if args.thrust_tol is None else args.thrust_tol,
                      yaw_rate_radps=tol.yaw_rate_radps if args.yaw_rate_tol is None else args.yaw_rate_tol,
                      why=tol.why + "; setpoint tolerance given on the command line")
    report = build_report(bag=bag, bag_arg=args.bag, mode=args.mode, inputs=inputs, ignored=ignored,
                          replayed=replayed, recorded=recorded, dt=dt, decision=decision, overtaking=overtaking,
                          frames=frames, problems=problems, tol=tol, extra=extra)
    if not args.no_bag:
        out = Path(args.out) if args.out else default_out(Path(args.bag), args.mode)
        write_replay_bag(out, bag=bag, inputs=inputs, outputs=outputs, report=report, mode=args.mode)
        report_out = str(out)
    else:
        report_out = None
    error = None
    if bag.damaged:
        what = "truncated" if bag.truncated else "corrupted"
        error = (f"{args.bag}: bag is {what} ({bag.problems[0] if bag.problems else 'damaged'}); "
                 f"replayed the {sum(report['inputs'].values())} input messages that could be read")
    report_path = {"output_bag": report_out}
    return {**report, "_paths": report_path}, (2 if error else 0), error


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point (see the module docstring)."""
    args = _parser().parse_args(list(argv) if argv is not None else None)
    try:
        report, status, error = run(args)
    except (BagReadError, ReplayInputError, BagWriteError, SpiralAvoidError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc.filename or args.bag}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # never a traceback for a bad bag
        print(f"error: {args.bag}: cannot replay ({type(exc).__name__}: {exc})".splitlines()[0], file=sys.stderr)
        return 2
    paths = report.pop("_paths")
    if args.report:
        try:
            Path(args.report).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        except OSError as exc:
            print(f"error: cannot write {args.report}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        print(summary_text(report))
        if paths["output_bag"]:
            print(f"  output bag: {paths['output_bag']}")
    if error:
        print(f"error: {error}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
