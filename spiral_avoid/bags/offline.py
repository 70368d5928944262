"""Replay inputs: extraction from a bag, and offline replay through the core pipeline.

Inputs (after remapping) are ``/camera/bearing``, ``/vehicle/attitude`` and ``/vehicle/velocity``,
and ``/camera/angular_size`` when the bag has it (optional: bags from before it existed, or from a
camera without sizes, replay without it and the image overtaking cue says ``no_size``). Their
time base is the header stamp (the instant the value belongs to; sim time for bags of this
project); a topic whose stamps are all zero (never stamped) uses its MCAP log times instead.

Offline replay drives :class:`~spiral_avoid.core.pipeline.AvoidancePipeline` exactly as the
in-process simulator does: control steps at ``t_k = k T_s`` (absolute ``k = t / T_s`` on the stamp
clock, as the supervisor node counts them) from the first to the last input stamp; before each
step every camera frame stamped at or before ``t_k`` is fused, de-rotated with the attitude sample
nearest its stamp (within ``attitude_max_age_s``, as ``feature_ingest`` pairs them; offline, every
recorded sample is available, so a frame the live node rejected because its attitude had not
arrived yet is fused here); the step uses
the latest attitude (heading, yaw rate) and velocity (z_dot) stamped at or before ``t_k``. A frame
also takes the apparent size of its own stamp (as ``feature_ingest`` pairs them) and the latest
velocity (NED) stamped at or before it, for the image overtaking cue: bags carry no ground truth,
so the decision uses the image cue, or the manual value when overridden. Frame
stamps within 1 us of the control grid are snapped onto it, so a bag of an in-process flight
replays to the same numbers. No wall clock is involved: the result depends on the bag only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

from spiral_avoid.bags.reader import Bag, BagMessage, decode
from spiral_avoid.bags.schemas import SchemaError, normalize_type, schema_mismatch, serialize
from spiral_avoid.core.decision import Decision
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.history import StampedHistory
from spiral_avoid.core.image_cue import ImageCue
from spiral_avoid.core.pipeline import AvoidancePipeline, ControlRecord
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.size_rate import SizeEstimate
from spiral_avoid.core.stage_records import Attitude
from spiral_avoid.core.supervisor import Mode
from spiral_avoid.nodes import topics
from spiral_avoid.nodes.messages import parse_angular_size, parse_attitude, parse_velocity_ned
from spiral_avoid.nodes.native_frames import to_native

REQUIRED = (topics.CAMERA_BEARING, topics.ATTITUDE, topics.VELOCITY)
OPTIONAL = (topics.CAMERA_ANGULAR_SIZE,)
"""Inputs used when the bag has them."""
USED = frozenset(t.root_name for t in (
    *REQUIRED, *OPTIONAL, topics.DECISION, topics.REFERENCE, topics.SETPOINT, topics.MODE, topics.DIAGNOSTICS,
    topics.ENCOUNTER, topics.TRUTH_OWN, topics.TRUTH_INTRUDER, topics.TRUTH_RANGE,
))
"""Topics a replay reads: the inputs, the recorded outputs it compares with, ground truth; others are ignored."""
SNAP_S = 1e-6
ATTITUDE_MAX_AGE_S = 0.2
_T = TypeVar("_T")


class ReplayInputError(Exception):
    """The bag lacks, or has unusable, replay inputs; the message is one line."""


def stamp_ns(msg: Any, log_time_ns: int = 0) -> int:
    """Header stamp of ``msg`` in ns (``log_time_ns`` is accepted for symmetry and unused)."""
    _ = log_time_ns
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(st.nanosec)


def parse_map(specs: list[str]) -> dict[str, str]:
    """``["/old:/new", ...]`` -> ``{"/old": "/new"}``; raises :class:`ReplayInputError` on a bad spec."""
    out: dict[str, str] = {}
    for spec in specs:
        old, sep, new = spec.partition(":")
        if not sep or not old.startswith("/") or not new.startswith("/"):
            raise ReplayInputError(f"bad --map {spec!r}: expected /recorded/topic:/contract/topic")
        out[old] = new
    return out


@dataclass
class Inputs:
    """Decoded replay inputs, sorted by stamp."""

    bearings: list[tuple[int, tuple[float, float, float], BagMessage]]
    attitudes: list[tuple[int, Attitude, BagMessage]]
    velocities: list[tuple[int, float, BagMessage]]
    counts: dict[str, int]
    source_topic: dict[str, str]
    rejected: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    sizes: list[tuple[int, float, BagMessage]] = field(default_factory=list)
    """``/camera/angular_size``: (stamp ns, theta rad, message), sorted; empty when the bag has none."""
    own_velocities: list[tuple[int, tuple[float, float, float]]] = field(default_factory=list)
    """The velocities' full NED vectors (m/s), in the order of :attr:`velocities`."""
    frames: dict[str, dict[str, int]] = field(default_factory=dict)
    """Per contract input, the ``header.frame_id`` values the bag carried and how many messages had each
    (before conversion into the native frame)."""
    legacy_frames: bool = False
    """The bag carries this package's pre-REP-103 frame names (``base_link`` FRD, ``ned``, ``camera``)."""

    @property
    def first_ns(self) -> int:
        """Earliest input stamp, ns."""
        return min(seq[0][0] for seq in (self.bearings, self.attitudes, self.velocities) if seq)

    @property
    def last_ns(self) -> int:
        """Latest input stamp, ns."""
        return max(seq[-1][0] for seq in (self.bearings, self.attitudes, self.velocities) if seq)


def resolve_topics(bag: Bag, mapping: Mapping[str, str]) -> tuple[dict[str, str], list[str], list[str]]:
    """(contract topic -> bag topic, problems, bag topics the replay does not use) after ``mapping``."""
    problems: list[str] = []
    source: dict[str, str] = {}
    for old, new in mapping.items():
        if old not in bag.topics:
            problems.append(f"--map {old}:{new}: the bag has no topic {old}")
        else:
            source[new] = old
    for name in bag.topics:
        if name not in mapping and name not in source:
            source.setdefault(name, name)
    used = {source[name] for name in USED if name in source}
    ignored = sorted(t for t in bag.topics if t not in used)
    return source, problems, ignored


def check_topic(bag: Bag, bag_topic: str, topic: topics.Topic) -> None:
    """Raise :class:`ReplayInputError` when ``bag_topic`` has the wrong type or schema for ``topic``."""
    info = bag.topics[bag_topic]
    want = normalize_type(topic.type_name)
    name = bag_topic if bag_topic == topic.root_name else f"{bag_topic} (as {topic.root_name})"
    if info.msgtype != want:
        raise ReplayInputError(f"topic {name} has type {info.msgtype or 'unknown'}, expected {want}")
    if info.message_encoding and info.message_encoding != "cdr":
        raise ReplayInputError(f"topic {name} is encoded as {info.message_encoding!r}, expected 'cdr'")
    if info.schema_encoding not in ("", "ros2msg"):
        return  # ros2idl and others: checked by decoding only
    why = schema_mismatch(want, info.definition)
    if why is not None:
        raise ReplayInputError(f"topic {name}: wrong schema, {why}")


def _raise_if_reversed(bag: Bag, mapping: Mapping[str, str]) -> None:
    """A ``--map`` written contract-first (``/camera/bearing:/drone/cam0/bearing`` for a bag that has
    ``/drone/cam0/bearing``) gets its own error, with the spelling that works."""
    for old, new in mapping.items():
        if old not in bag.topics and new in bag.topics:
            raise ReplayInputError(
                f"--map {old}:{new} is reversed: the bag has {new}, not {old}; the form is "
                f"--map /recorded:/contract, here --map {new}:{old}"
            )


def legacy_frames(bag: Bag, source: Mapping[str, str]) -> str | None:
    """A note when ``bag`` was recorded by this package before it adopted REP-103/105 frame names, else None.

    Such bags carry ``base_link`` meaning FRD (not REP-103's FLU), ``ned`` and ``camera``. They are told
    apart from ROS-convention bags by the world frame of the same bag: the velocity (or pose) messages
    are in ``ned``, a name no ROS driver writes (MAVROS and REP-105 use ``map``/``odom``, ENU; PX4's ROS 2
    interface ``odom_ned``), and ``ned`` only ever went with the FRD ``base_link`` here. Those bags are
    read with the old names mapped onto the native frames, values unchanged (the note says so)."""
    for t in (topics.VELOCITY, topics.POSE, topics.TRUTH_OWN):
        name = source.get(t.root_name)
        info = bag.topics.get(name) if name is not None else None
        if name is None or info is None or info.msgtype != normalize_type(t.type_name):
            continue
        for m in bag.on(name)[:1]:
            try:
                frame = str(decode(info.msgtype, m.data).header.frame_id)
            except SchemaError:
                continue
            if frame == "ned":
                legacy = ", ".join(f"{old} -> {new}" for old, new in topics.LEGACY_FRAMES.items())
                return (f"{name} is in frame 'ned': a recording of spiral_avoid from before the REP-103/105 "
                        f"frame names, where base_link was FRD; its frames are read as {legacy} (values unchanged)")
            return None
    return None


def native_message(topic: topics.Topic, bag_topic: str, msg: Any, m: BagMessage, *, legacy: bool,
                   seen: dict[str, int] | None = None) -> BagMessage:
    """Check the frame of ``msg`` (decoded from ``m`` on ``bag_topic``, as ``topic``) and bring ``msg`` into the
    native frame in place, as the nodes' gates do (:func:`~spiral_avoid.nodes.native_frames.to_native`).

    Returns ``m`` itself when ``msg`` was already native, else a copy holding the converted message's
    bytes (what graph replay publishes and the replay bag stores). Raises :class:`ReplayInputError`
    naming the topic, the frame and the accepted frames when the frame is neither native nor convertible.
    ``seen`` counts the frames met (frame -> messages)."""
    frame = str(msg.header.frame_id)
    if seen is not None:
        seen[frame] = seen.get(frame, 0) + 1
    try:
        kind = to_native(topic, msg, legacy=legacy)
    except InvalidInputError:
        name = bag_topic if bag_topic == topic.root_name else f"{bag_topic} (as {topic.root_name})"
        stamp = stamp_ns(msg) * 1e-9
        raise ReplayInputError(
            f"topic {name}: a message stamped {stamp:.3f} s has frame_id {frame!r}, which is not accepted; "
            f"accepted: {topics.accepted_frames(topic)} (see README, Frames)"
        ) from None
    return m if kind == "native" else replace(m, data=serialize(msg))


def load_inputs(bag: Bag, mapping: Mapping[str, str] | None = None) -> Inputs:  # noqa: C901 (over the size limits: to be split)
    """Decode the replay inputs of ``bag``; raises :class:`ReplayInputError` naming what is missing or wrong."""
    source, problems, _ = resolve_topics(bag, mapping or {})
    missing = [t for t in REQUIRED if t.root_name not in source or bag.topics[source[t.root_name]].count == 0]
    if missing:
        _raise_if_reversed(bag, mapping or {})
        listed = ", ".join(f"{t.root_name} ({t.type_name})" for t in missing)
        have = ", ".join(sorted(bag.topics)) or "none"
        raise ReplayInputError(
            f"missing replay input(s): {listed}; the bag has: {have} (remap with --map /recorded:/expected)"
        )
    for t in REQUIRED:
        check_topic(bag, source[t.root_name], t)
    inp = Inputs([], [], [], {}, {t.root_name: source[t.root_name] for t in REQUIRED}, problems=problems)
    legacy = legacy_frames(bag, source)
    if legacy is not None:
        inp.legacy_frames = True
        inp.problems.append(legacy)
    undecodable: dict[str, int] = {}
    for t in REQUIRED:
        msgs = bag.on(source[t.root_name])
        inp.counts[t.root_name] = len(msgs)
        decoded: list[tuple[Any, BagMessage]] = []
        for m in msgs:
            try:
                decoded.append((decode(bag.topics[m.topic].msgtype, m.data), m))
            except SchemaError:
                undecodable[t.root_name] = undecodable.get(t.root_name, 0) + 1
        unstamped = bool(decoded) and all(stamp_ns(msg) == 0 for msg, _ in decoded)
        if unstamped and any(m.log_time_ns for _, m in decoded):
            inp.problems.append(f"{source[t.root_name]} has no header stamps: its log times are used instead")
        for msg, m in decoded:
            ns = m.log_time_ns if unstamped else stamp_ns(msg)
            m = native_message(t, source[t.root_name], msg, m, legacy=inp.legacy_frames,
                               seen=inp.frames.setdefault(t.root_name, {}))
            try:
                if t is topics.CAMERA_BEARING:
                    v = (float(msg.vector.x), float(msg.vector.y), float(msg.vector.z))
                    inp.bearings.append((ns, v, m))
                elif t is topics.ATTITUDE:
                    inp.attitudes.append((ns, parse_attitude(msg), m))
                else:
                    v = parse_velocity_ned(msg)[1]
                    inp.velocities.append((ns, v[2], m))
                    inp.own_velocities.append((ns, v))
            except InvalidInputError:
                inp.rejected[t.root_name] = inp.rejected.get(t.root_name, 0) + 1
    for name, n in undecodable.items():
        total = inp.counts[name]
        if n == total:
            want = bag.topics[inp.source_topic[name]].msgtype
            raise ReplayInputError(f"topic {inp.source_topic[name]}: none of its {total} messages deserialize "
                                   f"as {want} (wrong schema or corrupted data)")
        inp.problems.append(f"{n} of {total} messages on {inp.source_topic[name]} do not deserialize; skipped")
    for name, n in inp.rejected.items():
        inp.problems.append(f"{n} messages on {inp.source_topic[name]} hold NaN/inf or a zero quaternion; skipped")
    for seq in (inp.bearings, inp.attitudes, inp.velocities):
        seq.sort(key=lambda e: e[0])
    inp.own_velocities.sort(key=lambda e: e[0])
    _load_sizes(bag, source, inp)
    if not inp.bearings or not inp.attitudes or not inp.velocities:
        empty = [t.root_name for t, seq in zip(REQUIRED, (inp.bearings, inp.attitudes, inp.velocities), strict=True)
                 if not seq]
        raise ReplayInputError(f"no usable messages on {', '.join(empty)}")
    return inp


def _load_sizes(bag: Bag, source: Mapping[str, str], inp: Inputs) -> None:
    """Decode the optional ``/camera/angular_size`` into ``inp.sizes``; problems are noted, never raised."""
    t = topics.CAMERA_ANGULAR_SIZE
    name = source.get(t.root_name)
    if name is None or bag.topics[name].count == 0:
        return
    try:
        check_topic(bag, name, t)
    except ReplayInputError as exc:
        inp.problems.append(f"{exc}; replayed without apparent sizes")
        return
    inp.source_topic[t.root_name] = name
    inp.counts[t.root_name] = bag.topics[name].count
    bad = 0
    for m in bag.on(name):
        try:
            msg = decode(bag.topics[m.topic].msgtype, m.data)
        except SchemaError:
            bad += 1
            continue
        m = native_message(t, name, msg, m, legacy=inp.legacy_frames, seen=inp.frames.setdefault(t.root_name, {}))
        try:
            stamp, theta = parse_angular_size(msg)
        except InvalidInputError:
            bad += 1
            continue
        inp.sizes.append((stamp_ns(msg) if stamp > 0.0 else m.log_time_ns, theta, m))
    if bad:
        inp.problems.append(f"{bad} of {inp.counts[t.root_name]} messages on {name} are not valid sizes; skipped")
    inp.sizes.sort(key=lambda e: e[0])


# --- offline replay ----------------------------------------------------------------------------


@dataclass
class FrameOut:
    """One fused camera frame: time (s) and the filter's estimate (None when rejected)."""

    t: float
    estimate: FeatureEstimate | None
    size: SizeEstimate | None = None


@dataclass
class ReplayResult:
    """What a replay produced: control records, frames, decision, k_d, k_s and counters."""

    dt: float
    records: list[ControlRecord]
    frames: list[FrameOut]
    decision: Decision | None
    k_d: int | None
    k_s: int | None
    psi_kd: float | None
    overtaking: bool | None
    """The overtaking value the decision used (None without a decision)."""
    overtaking_source: str
    """image, or override ('' without a decision)."""
    image_cue: ImageCue | None
    frames_accepted: int
    frames_rejected: int
    rejections: list[str]

    @property
    def mode_changes(self) -> list[tuple[int, Mode]]:
        """(k, new mode) at the first step and at every change."""
        out: list[tuple[int, Mode]] = []
        for r in self.records:
            if not out or out[-1][1] is not r.mode:
                out.append((r.k, r.mode))
        return out

    def setpoints(self) -> dict[int, tuple[float, float]]:
        """k -> (thrust N, yaw-rate command rad/s)."""
        return {r.k: (r.thrust_n, r.yaw_rate_cmd_radps) for r in self.records}


def _history(samples: Iterable[tuple[int, _T]]) -> StampedHistory[_T]:
    """Every sample of one input, keyed by its stamp (ns): offline, the whole recording is at hand."""
    history: StampedHistory[_T] = StampedHistory(depth=None)
    for ns, value in samples:
        history.add(ns, value)
    return history


def _with_override(params: Mapping[str, Mapping[str, Any]], overtaking: bool | None) -> Mapping[str, Mapping[str, Any]]:
    """``params`` with ``avoidance_decision``'s manual overtaking override set when ``overtaking`` is not None."""
    if overtaking is None:
        return params
    section = {**params["avoidance_decision"], "overtaking_override": True, "overtaking": bool(overtaking)}
    return {**params, "avoidance_decision": section}


def replay_offline(inputs: Inputs, params: Mapping[str, Mapping[str, Any]], *, overtaking: bool | None = None,
                   vpc: Any = None) -> ReplayResult:
    """Run the inputs through a fresh :class:`AvoidancePipeline` (see the module docstring).

    ``overtaking``: None decides with the image cue (or the parameters' manual override); True or
    False overrides it.
    """
    pipe = AvoidancePipeline(_with_override(params, overtaking), vpc=vpc, overtaking_cue="image")
    dt = pipe.dt
    dt_ns = round(dt * 1e9)
    k0 = -(-inputs.first_ns // dt_ns)
    k_end = inputs.last_ns // dt_ns
    atts = _history((ns, a) for ns, a, _ in inputs.attitudes)
    vels = _history((ns, z_dot) for ns, z_dot, _ in inputs.velocities)
    own_vels = _history(inputs.own_velocities)
    sizes = {ns: theta for ns, theta, _ in inputs.sizes}
    records: list[ControlRecord] = []
    frames: list[FrameOut] = []
    fi = 0
    nb = len(inputs.bearings)
    for k in range(k0, k_end + 1):
        t = k * dt
        t_ns = k * dt_ns
        while fi < nb and inputs.bearings[fi][0] <= t_ns:
            f_ns, vec, _ = inputs.bearings[fi]
            fi += 1
            kf = round(f_ns / dt_ns)
            tf = kf * dt if abs(f_ns - kf * dt_ns) <= SNAP_S * 1e9 else f_ns * 1e-9
            nearest = atts.nearest_entry(f_ns)
            if nearest is None or abs(nearest[0] - f_ns) * 1e-9 > ATTITUDE_MAX_AGE_S:
                pipe.counters.frames_rejected += 1
                if len(pipe.counters.rejections) < 100:
                    pipe.counters.rejections.append(f"t={tf:.3f}: no attitude within {ATTITUDE_MAX_AGE_S} s")
                frames.append(FrameOut(tf, None))
                continue
            att = nearest[1]
            est = pipe.on_frame(tf, vec, att.roll, att.pitch, overtaking=None, angular_size_rad=sizes.get(f_ns),
                                own_velocity_ned=own_vels.at(f_ns, snap_s=0, or_earliest=False))
            frames.append(FrameOut(tf, est, pipe.size_estimate(tf) if inputs.sizes else None))
        a = atts.at(t_ns, snap_s=0, or_earliest=False)
        v = vels.at(t_ns, snap_s=0, or_earliest=False)
        psi, omega = (a.yaw, a.yaw_rate) if a is not None else (math.nan, math.nan)
        z_dot = v if v is not None else math.nan
        records.append(pipe.control_step(k, t, z_dot, psi, omega if math.isfinite(omega) else 0.0))
    return ReplayResult(
        dt=dt,
        records=records,
        frames=frames,
        decision=pipe.decision,
        k_d=pipe.k_d,
        k_s=pipe.k_s,
        psi_kd=pipe.supervisor.psi_kd,
        overtaking=pipe.overtaking_used,
        overtaking_source=pipe.overtaking_source,
        image_cue=pipe.image_cue,
        frames_accepted=pipe.counters.frames_accepted,
        frames_rejected=pipe.counters.frames_rejected,
        rejections=list(pipe.counters.rejections),
    )
