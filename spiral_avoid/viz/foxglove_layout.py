"""The Foxglove layout of a flight, live or recorded: ``foxglove/spiral_avoid_layout.json``.

Panels are built with foxglove-sdk's typed layout models (``foxglove.layouts``: the field names
are the app's) and written in the layout file format that Foxglove's "Import from file" reads
(``configById`` + a ``layout`` mosaic + ``userNodes``). Every topic is one the launcher serves live
(:data:`~spiral_avoid.viz.foxglove_live.LIVE_TOPICS`) and records (``--record``), as ROS 2 messages:
the same message paths work on ``ws://localhost:8765`` and on a bag's ``.mcap``.

Regenerate with ``python -m spiral_avoid.viz.foxglove_layout`` (the test checks the file is current).
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from spiral_avoid.nodes import topics
from spiral_avoid.viz.foxglove_live import served_name

LAYOUT_PATH = Path(__file__).resolve().parents[2] / "foxglove" / "spiral_avoid_layout.json"
EPSILON_TOPIC = "/foxglove_script/j_psi_epsilon"
"""Output of the layout's user script: ``{j_psi, epsilon}`` per ``/supervisor/j_psi`` message."""
_CLASSIC_TYPE = {"ThreeDee": "3D"}
"""New-format panel type -> the type in a layout file's ``configById`` keys."""

OWN, INTRUDER = served_name(topics.TRUTH_OWN), served_name(topics.TRUTH_INTRUDER)
DECISION_BRANCH = f'{served_name(topics.DECISION)}.values[:]{{key=="branch"}}.value'
"""Message path of the decision's branch key (DiagnosticStatus key-values)."""


def epsilon_script(epsilon: float) -> str:
    """User script (TypeScript) that pairs each J_psi* with the stopping threshold ``epsilon``."""
    return f"""// J_psi* with the supervisor's stopping threshold epsilon (params/spiral_avoid.yaml,
// resolution_supervisor.epsilon): the avoidance resolves once J_psi* <= epsilon.
import {{ Input }} from "./types";

export const inputs = ["{served_name(topics.J_PSI)}"];
export const output = "{EPSILON_TOPIC}";

type Output = {{ j_psi: number; epsilon: number }};

export default function script(event: Input<"{served_name(topics.J_PSI)}">): Output {{
  return {{ j_psi: event.message.data, epsilon: {epsilon!r} }};
}}
"""


def _panels(epsilon: float) -> list[tuple[str, Any]]:
    """(id, panel) of the layout, in mosaic order."""
    import foxglove.layouts as fl

    def series(value: str, label: str, color: str, **kw: Any) -> Any:
        return fl.PlotSeries(value=value, label=label, color=color, enabled=True, timestamp_method="receiveTime",
                             **kw)

    def pose(color: str) -> Any:
        return fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color=color, arrow_scale=(2.0, 0.4, 0.4))

    world = topics.WORLD_FRAME  # odom_ned, what the sim's truth poses carry
    tracks_3d = fl.ThreeDeePanel(title=f"Tracks (frame {world}: x north, y east, z down)", config=fl.ThreeDeeConfig(
        fixed_frame=world, follow_tf=world,
        topics={OWN: pose("#1f77b4"), INTRUDER: pose("#d62728")},
    ))
    tracks = fl.PlotPanel(title="Tracks: north, east, down (m, NED)", config=fl.PlotConfig(
        paths=[series(f"{t}.pose.position.{axis}", f"{who} {name}", color, line_style=style)
               for t, who, style in ((OWN, "own", "solid"), (INTRUDER, "intruder", "dashed"))
               for axis, name, color in (("x", "N", "#1f77b4"), ("y", "E", "#2ca02c"), ("z", "D", "#9467bd"))],
        x_axis_val="timestamp", show_legend=True,
    ))
    north_east = fl.PlotPanel(title="Own track: north (m) over east (m)", config=fl.PlotConfig(
        paths=[series(f"{OWN}.pose.position.x", "own N over E", "#1f77b4")],
        x_axis_val="custom", x_axis_path=fl.PlotXAxisPath(value=f"{OWN}.pose.position.y", enabled=True),
        x_axis_label="east (m)", y_axis_label="north (m)",
    ))
    range_plot = fl.PlotPanel(title="Range own-intruder (m)", config=fl.PlotConfig(
        paths=[series(f"{served_name(topics.TRUTH_RANGE)}.data", "range", "#ff7f0e")],
        x_axis_val="timestamp", min_y_value=0.0,
    ))
    j_psi = fl.PlotPanel(title=f"J_psi* and epsilon = {epsilon:g}", config=fl.PlotConfig(
        paths=[series(f"{served_name(topics.J_PSI)}.data", "J_psi*", "#17becf"),
               series(f"{EPSILON_TOPIC}.epsilon", "epsilon", "#7f7f7f", line_style="dashed")],
        x_axis_val="timestamp", min_y_value=0.0, show_legend=True,
    ))
    states = fl.StateTransitionsPanel(title="Mode and decision", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=f"{served_name(topics.MODE)}.data", label="mode",
                                         timestamp_method="receiveTime"),
               fl.StateTransitionsSeries(value=DECISION_BRANCH, label="decision branch",
                                         timestamp_method="receiveTime"),
               fl.StateTransitionsSeries(value=f"{served_name(topics.SETPOINT)}.header.frame_id",
                                         label="setpoint source", timestamp_method="receiveTime")],
        show_points=True,
    ))
    decision = fl.RawMessagesPanel(
        title="Decision (explanation and key-values)",
        config=fl.RawMessagesConfig(topic_path=served_name(topics.DECISION), expansion="all"),
    )
    setpoint = fl.PlotPanel(title="Setpoint: thrust (N), yaw rate (rad/s)", config=fl.PlotConfig(
        paths=[series(f"{served_name(topics.SETPOINT)}.position[0]", "thrust", "#8c564b"),
               series(f"{served_name(topics.SETPOINT)}.position[1]", "yaw rate", "#e377c2")],
        x_axis_val="timestamp", show_legend=True,
    ))
    return [("3D!tracks3d", tracks_3d), ("Plot!tracks", tracks), ("Plot!northeast", north_east),
            ("Plot!range", range_plot), ("Plot!jpsi", j_psi), ("StateTransitions!mode", states),
            ("RawMessages!decision", decision), ("Plot!setpoint", setpoint)]


def _split(first: Any, second: Any, direction: str, percent: float = 50.0) -> dict[str, Any]:
    return {"first": first, "second": second, "direction": direction, "splitPercentage": percent}


def build_layout(epsilon: float) -> dict[str, Any]:
    """The layout file's content (a JSON object) for the stopping threshold ``epsilon``."""
    config_by_id: dict[str, Any] = {}
    for pid, panel in _panels(epsilon):
        d = json.loads(panel.to_json())
        ptype = _CLASSIC_TYPE.get(d["panelType"], d["panelType"])
        assert pid.split("!")[0] == ptype, (pid, ptype)
        cfg = dict(d.get("config", {}))
        if "title" in d:
            cfg["foxglovePanelTitle"] = d["title"]
        config_by_id[pid] = cfg
    left = _split(_split("3D!tracks3d", "Plot!northeast", "column", 60.0), "Plot!tracks", "column", 67.0)
    middle = _split("Plot!range", _split("Plot!jpsi", "Plot!setpoint", "column", 60.0), "column", 35.0)
    right = _split("StateTransitions!mode", "RawMessages!decision", "column", 40.0)
    return {
        "configById": config_by_id,
        "globalVariables": {},
        "userNodes": {"jpsiEpsilon": {"name": "J_psi* with epsilon", "sourceCode": epsilon_script(epsilon)}},
        "playbackConfig": {"speed": 1},
        "layout": _split(left, _split(middle, right, "row", 55.0), "row", 40.0),
    }


def layout_topics(layout: dict[str, Any]) -> set[str]:
    """The data-source topics the panels read: the topic part of every message path and 3D topic
    (the user script's output, which Foxglove makes, excluded)."""
    names = {served_name(t) for t in topics.ALL_TOPICS}
    found: set[str] = set()
    for m in re.finditer(r'"(/[A-Za-z0-9_/]+)', json.dumps(layout["configById"])):
        path = m.group(1)
        while path and path not in names and not path.startswith(EPSILON_TOPIC):
            path = path.rsplit("/", 1)[0]
        found.add(path or m.group(1))
    return found - {EPSILON_TOPIC}


def default_epsilon() -> float:
    """``resolution_supervisor.epsilon`` of the package's parameter file."""
    from spiral_avoid.core.params import load_params

    return float(load_params()["resolution_supervisor"]["epsilon"])


def render(epsilon: float | None = None) -> str:
    """The layout file's text (stable: sorted keys, 2-space indent, final newline)."""
    eps = default_epsilon() if epsilon is None else epsilon
    return json.dumps(build_layout(eps), indent=2, sort_keys=True) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Write the layout to ``argv[0]`` (default :data:`LAYOUT_PATH`)."""
    args = list(sys.argv[1:] if argv is None else argv)
    path = Path(args[0]) if args else LAYOUT_PATH
    path.write_text(render(), encoding="utf-8")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
