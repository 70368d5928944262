"""The stage records <-> their topic messages: each builder's message parses back to the same record, and
a malformed message is refused with a reason (never a traceback, never NaN on the wire)."""

from __future__ import annotations

import math

import pytest
from sensor_msgs.msg import JointState

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.stage_records import VPCOutput
from spiral_avoid.core.supervisor import Mode
from spiral_avoid.nodes.messages import (
    parse_supervisor_state,
    parse_vpc_output,
    supervisor_state_msg,
    vpc_output_msg,
)

OUT = VPCOutput(12.325, 6.5, -0.12, 3.25, tuple(0.1 * i for i in range(11)), False)


@pytest.mark.parametrize("fallback", [False, True])
def test_a_vpc_output_round_trips(fallback: bool) -> None:
    out = VPCOutput(OUT.t, OUT.thrust, OUT.yaw_rate, OUT.j_s, OUT.headings, fallback)
    msg = vpc_output_msg(out)
    assert msg.header.frame_id == ("fallback" if fallback else "")
    assert parse_vpc_output(msg) == out


def test_a_vpc_output_with_nan_is_never_built() -> None:
    with pytest.raises(InvalidInputError, match="non-finite"):
        vpc_output_msg(VPCOutput(1.0, math.nan, 0.0, 1.0, (0.0,) * 11, True))


@pytest.mark.parametrize(
    ("k", "mode", "j_psi"), [(40, Mode.REGULAR, math.nan), (44, Mode.AVOIDING, 0.75), (180, Mode.RESOLVED, 0.149)]
)
def test_a_supervisor_state_round_trips(k: int, mode: Mode, j_psi: float) -> None:
    msg = supervisor_state_msg(k * 0.025, k, mode, j_psi)
    assert msg.header.frame_id == mode.value
    assert all(math.isfinite(v) for v in msg.position)  # an undefined J_psi* is left out, not sent as NaN
    t, k2, mode2, j2 = parse_supervisor_state(msg)
    assert (t, k2, mode2) == (pytest.approx(k * 0.025), k, mode)
    assert (math.isnan(j2) and math.isnan(j_psi)) or j2 == j_psi


def _state(names: list[str], position: list[float], mode: str = "avoiding") -> JointState:
    msg = JointState()
    msg.header.frame_id = mode
    msg.name = names
    msg.position = position
    return msg


@pytest.mark.parametrize(
    ("case", "msg", "reason"),
    [
        ("unknown mode", _state(["step"], [3.0], "hovering"), "unknown mode"),
        ("wrong names", _state(["k", "j_psi"], [3.0, 1.0]), "expected names"),
        ("fractional step", _state(["step"], [3.5]), "bad values"),
        ("missing value", _state(["step", "j_psi"], [3.0]), "bad values"),
        ("NaN J_psi", _state(["step", "j_psi"], [3.0, math.nan]), "non-finite"),
    ],
)
def test_a_malformed_supervisor_state_is_refused_with_its_reason(case: str, msg: JointState, reason: str) -> None:
    with pytest.raises(InvalidInputError, match=reason):
        parse_supervisor_state(msg)
