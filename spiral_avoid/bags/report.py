"""Replay report: what the replay decided, what the bag had recorded, and whether they agree.

Recorded outputs are read from the original bag when present: the decision from
``/avoidance/decision`` (its ``branch`` value and explanation), ``k_d = round(stamp / T_s)`` of
``/avoidance/reference``, ``k_s`` from the ``resolution_supervisor`` status on ``/diagnostics``
(its ``k_s`` value) or else from the log time of the ``resolved`` message on ``/supervisor/mode``,
and the setpoints of ``/setpoint/active`` keyed by ``k = round(stamp / T_s)``. The verdict is
``same`` when the decision branch, ``k_d`` and ``k_s`` are equal and every compared setpoint agrees
within the tolerance, ``differs`` otherwise, and ``no-reference`` when the bag recorded none of
these outputs (nothing to compare with).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from spiral_avoid.bags.offline import stamp_ns
from spiral_avoid.bags.reader import Bag, decode
from spiral_avoid.bags.schemas import SchemaError
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.naming import status_name

THRUST_TOL_N = 1e-6
YAW_RATE_TOL_RADPS = 1e-6
GRAPH_THRUST_TOL_N = 0.01
GRAPH_YAW_RATE_TOL_RADPS = 0.01
GRAPH_K_S_STEPS = 3


@dataclass(frozen=True)
class Tolerance:
    """What the verdict "same" allows: setpoint differences (N, rad/s), ``k_s`` steps, and why."""

    thrust_n: float = THRUST_TOL_N
    yaw_rate_radps: float = YAW_RATE_TOL_RADPS
    k_s_steps: int = 0
    why: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {"thrust_n": self.thrust_n, "yaw_rate_radps": self.yaw_rate_radps, "k_s_steps": self.k_s_steps,
                "why": self.why}


IN_PROCESS_TOLERANCE = Tolerance(why=(
    "recorded in process (no simulator status in the bag): offline replay repeats it bit for bit, so "
    "setpoints must agree to 1e-6 and k_s exactly"))
GRAPH_TOLERANCE = Tolerance(GRAPH_THRUST_TOL_N, GRAPH_YAW_RATE_TOL_RADPS, GRAPH_K_S_STEPS, why=(
    "flown by the node graph (the simulator's status is in the bag) or replayed into it: a step there can "
    "use an input that reached its node a step late (DDS orders messages per writer only), so setpoints "
    "agree to 0.01 N and 0.01 rad/s and k_s to 3 control steps (measured on the graph test's flights), "
    "the steps between the two k_s (one side already resolved) not compared; decision and k_d must match "
    "exactly"))


def tolerance_for(*, graph_bag: bool, graph_replay: bool) -> Tolerance:
    """The verdict's default tolerance for a bag (``graph_bag``: the node graph flew it) and a replay mode."""
    return GRAPH_TOLERANCE if graph_bag or graph_replay else IN_PROCESS_TOLERANCE


@dataclass
class Outputs:
    """Avoidance outputs of one run (recorded, offline or graph), in control steps ``k``."""

    decision_branch: str | None = None
    explanation: str | None = None
    decision_values: dict[str, str] = field(default_factory=dict)
    k_d: int | None = None
    k_s: int | None = None
    k_s_exact: bool = True
    mode_changes: list[tuple[int, str]] = field(default_factory=list)
    setpoints: dict[int, tuple[float, float]] = field(default_factory=dict)
    setpoint_sources: dict[int, str] = field(default_factory=dict)

    @property
    def empty(self) -> bool:
        """True when nothing was recorded."""
        return self.decision_branch is None and self.k_d is None and not self.setpoints and not self.mode_changes


def _decoded(bag: Bag, topic: str) -> list[tuple[Any, int]]:
    out: list[tuple[Any, int]] = []
    info = bag.topics.get(topic)
    if info is None:
        return out
    for m in bag.on(topic):
        try:
            out.append((decode(info.msgtype, m.data), m.log_time_ns))
        except SchemaError:
            continue
    return out


def recorded_outputs(bag: Bag, dt: float, source: Mapping[str, str] | None = None) -> Outputs:  # noqa: C901 (over the size limits: to be split)
    """The avoidance outputs recorded in ``bag`` (topics looked up through ``source``: contract -> bag name)."""
    src = dict(source or {})

    def name(t: topics.Topic) -> str:
        return src.get(t.root_name, t.root_name)

    def typed(t: topics.Topic) -> bool:
        info = bag.topics.get(name(t))
        return info is not None and info.msgtype == t.type_name

    out = Outputs()
    dt_ns = dt * 1e9
    if typed(topics.DECISION):
        for msg, _ in _decoded(bag, name(topics.DECISION))[:1]:
            values = {kv.key: kv.value for kv in msg.values}
            out.decision_values = values
            out.decision_branch = values.get("branch")
            out.explanation = msg.message
    if typed(topics.REFERENCE):
        for msg, log in _decoded(bag, name(topics.REFERENCE))[:1]:
            out.k_d = round(stamp_ns(msg, log) / dt_ns)
    if out.k_d is None and "k_d_s" in out.decision_values:
        with contextlib.suppress(ValueError):
            out.k_d = round(float(out.decision_values["k_d_s"]) / dt)
    stamp_base = True
    if typed(topics.SETPOINT):
        gaps: list[float] = []
        for msg, log in _decoded(bag, name(topics.SETPOINT)):
            if len(msg.position) < 2:
                continue
            ns = stamp_ns(msg, log)
            k = round(ns / dt_ns)
            out.setpoints[k] = (float(msg.position[0]), float(msg.position[1]))
            out.setpoint_sources[k] = msg.header.frame_id
            gaps.append(abs(log - ns) * 1e-9)
        if gaps:
            gaps.sort()
            stamp_base = gaps[len(gaps) // 2] < 1.0
    if typed(topics.MODE):
        for msg, log in _decoded(bag, name(topics.MODE)):
            k = round(log / dt_ns)
            if not out.mode_changes or out.mode_changes[-1][1] != msg.data:
                out.mode_changes.append((k, msg.data))
    if typed(topics.DIAGNOSTICS):
        for msg, _ in _decoded(bag, name(topics.DIAGNOSTICS)):
            for st in msg.status:
                if str(st.name).lstrip("/") == status_name(bag.namespace, "resolution_supervisor"):
                    for kv in st.values:
                        if kv.key == "k_s":
                            with contextlib.suppress(ValueError):
                                out.k_s = int(kv.value)
    if out.k_s is None:
        for k, mode in out.mode_changes:
            if mode == "resolved":
                out.k_s, out.k_s_exact = k, stamp_base
                break
    return out


@dataclass(frozen=True)
class SetpointDiff:
    """Setpoint differences at the control steps both runs have: counts, RMS and max (N, rad/s)."""

    compared: int
    only_recorded: int
    only_replayed: int
    thrust_rms_n: float
    thrust_max_n: float
    yaw_rate_rms_radps: float
    yaw_rate_max_radps: float

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "compared": self.compared,
            "only_recorded": self.only_recorded,
            "only_replayed": self.only_replayed,
            "thrust_rms_n": self.thrust_rms_n,
            "thrust_max_n": self.thrust_max_n,
            "yaw_rate_rms_radps": self.yaw_rate_rms_radps,
            "yaw_rate_max_radps": self.yaw_rate_max_radps,
        }


def setpoint_diff(a: Mapping[int, tuple[float, float]], b: Mapping[int, tuple[float, float]]) -> SetpointDiff | None:
    """Compare setpoints keyed by ``k``; None when no step is common."""
    common = sorted(set(a) & set(b))
    if not common:
        return None
    dth = [a[k][0] - b[k][0] for k in common]
    dyr = [a[k][1] - b[k][1] for k in common]
    n = len(common)
    return SetpointDiff(
        compared=n,
        only_recorded=len(set(a) - set(b)),
        only_replayed=len(set(b) - set(a)),
        thrust_rms_n=math.sqrt(sum(d * d for d in dth) / n),
        thrust_max_n=max(abs(d) for d in dth),
        yaw_rate_rms_radps=math.sqrt(sum(d * d for d in dyr) / n),
        yaw_rate_max_radps=max(abs(d) for d in dyr),
    )


def compare(recorded: Outputs, replayed: Outputs, tol: Tolerance = IN_PROCESS_TOLERANCE,
            ) -> tuple[str, list[str], SetpointDiff | None]:
    """(verdict, differences, setpoint diff) of ``replayed`` against ``recorded`` within ``tol``."""
    thrust_tol, yaw_rate_tol = tol.thrust_n, tol.yaw_rate_radps
    if recorded.empty:
        return "no-reference", [], None
    diffs: list[str] = []
    if recorded.decision_branch is not None and recorded.decision_branch != replayed.decision_branch:
        diffs.append(f"decision: recorded {recorded.decision_branch!r}, replayed {replayed.decision_branch!r}")
    if (recorded.k_d is not None or recorded.decision_branch is not None) and recorded.k_d != replayed.k_d:
        diffs.append(f"k_d: recorded {recorded.k_d}, replayed {replayed.k_d}")
    has_modes = bool(recorded.mode_changes)
    if (has_modes or recorded.k_s is not None) and not _k_s_agree(recorded.k_s, replayed.k_s, tol.k_s_steps):
        slack = f" (tolerance {tol.k_s_steps} steps)" if tol.k_s_steps else ""
        diffs.append(f"k_s: recorded {recorded.k_s}, replayed {replayed.k_s}{slack}")
    rec_sp, rep_sp = recorded.setpoints, replayed.setpoints
    if tol.k_s_steps and recorded.k_s is not None and replayed.k_s is not None and recorded.k_s != replayed.k_s:
        # between the two stops one side flies the VPC and the other regular control: not comparable
        lo, hi = sorted((recorded.k_s, replayed.k_s))
        rec_sp = {k: v for k, v in rec_sp.items() if not lo <= k < hi}
        rep_sp = {k: v for k, v in rep_sp.items() if not lo <= k < hi}
    sp = setpoint_diff(rec_sp, rep_sp)
    if sp is not None:
        if sp.thrust_max_n > thrust_tol:
            diffs.append(f"thrust setpoints differ by up to {sp.thrust_max_n:.3g} N (tolerance {thrust_tol:g})")
        if sp.yaw_rate_max_radps > yaw_rate_tol:
            diffs.append(f"yaw-rate setpoints differ by up to {sp.yaw_rate_max_radps:.3g} rad/s "
                         f"(tolerance {yaw_rate_tol:g})")
    elif recorded.setpoints:
        diffs.append("no control step in common with the recorded setpoints")
    return ("differs" if diffs else "same"), diffs, sp


def outputs_dict(o: Outputs, dt: float, origin_s: float = 0.0, k_origin: int = 0) -> dict[str, Any]:
    """JSON form of recorded or replayed outputs; times (s) relative to ``origin_s`` and steps to
    ``k_origin`` (the report's time base, :func:`spiral_avoid.bags.replay.time_base`)."""
    return {
        "decision": o.decision_branch,
        "explanation": o.explanation,
        "k_d": None if o.k_d is None else o.k_d - k_origin,
        "k_d_s": None if o.k_d is None else o.k_d * dt - origin_s,
        "k_s": None if o.k_s is None else o.k_s - k_origin,
        "k_s_s": None if o.k_s is None else o.k_s * dt - origin_s,
        "mode_changes": [{"k": k - k_origin, "t_s": k * dt - origin_s, "mode": m} for k, m in o.mode_changes],
        "setpoints": len(o.setpoints),
    }


def _fmt_s(v: Any) -> str:
    return "-" if v is None else f"{float(v):.3f} s"


def summary_text(report: Mapping[str, Any]) -> str:
    """The printed summary of a report (a few lines)."""
    lines = [f"replay ({report['mode']}) of {report['bag']}"
             + (" [TRUNCATED]" if report.get("truncated") else "")
             + (" [CORRUPTED]" if report.get("corrupted") else "")]
    ins = ", ".join(f"{k} {v}" for k, v in report["inputs"].items())
    lines.append(f"  inputs: {ins}")
    if report.get("ignored_topics"):
        lines.append(f"  ignored topics: {', '.join(report['ignored_topics'])}")
    d = report.get("decision")
    if d:
        lines.append(f"  decision: {d['branch']}")
        lines.append(f"    {d['explanation']}")
    else:
        lines.append("  decision: none (no first detection)")
    base = report.get("time_base") or {}
    origin = " since the encounter start" if base.get("name") == "encounter" else " since the first input"
    lines.append(f"  k_d: {report['k_d']} ({_fmt_s(report['k_d_s'])}{origin})   "
                 f"k_s: {report['k_s']} ({_fmt_s(report['k_s_s'])}{origin})")
    modes = " -> ".join(f"{m['mode']}@{m['t_s']:.3f}s" for m in report.get("mode_changes", []))
    lines.append(f"  modes: {modes or '-'}")
    sp = report.get("setpoint_diff")
    if sp:
        lines.append(
            f"  setpoints vs recorded ({sp['compared']} steps): thrust RMS {sp['thrust_rms_n']:.3g} N, "
            f"max {sp['thrust_max_n']:.3g} N; yaw rate RMS {sp['yaw_rate_rms_radps']:.3g} rad/s, "
            f"max {sp['yaw_rate_max_radps']:.3g} rad/s"
        )
    lines.append(f"  verdict: {report['verdict']}")
    for diff in report.get("differences", []):
        lines.append(f"    - {diff}")
    for p in report.get("problems", []):
        lines.append(f"  note: {p}")
    return "\n".join(lines)


def _k_s_agree(a: int | None, b: int | None, steps: int) -> bool:
    if a is None or b is None:
        return a == b
    return abs(a - b) <= steps
