"""Parameter files: the paper's values and clear errors that name the bad key."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.params import load_params

DEFAULT = Path(__file__).resolve().parents[1] / "params" / "spiral_avoid.yaml"


def test_paper_values(params: dict[str, dict[str, Any]]) -> None:
    vpc = params["vpc_controller"]
    assert vpc["horizon"] == 10 and vpc["control_period_s"] == 0.025
    assert vpc["q_weights"] == [1.0, 1.0] and vpc["r_weights"] == [1e-8, 1e-8] and vpc["p_weights"] == [2.0, 2.0]
    assert (vpc["thrust_min_n"], vpc["thrust_max_n"]) == (6.0, 7.0)
    assert vpc["yaw_rate_cmd_max_radps"] == pytest.approx(math.radians(10))
    assert vpc["thrust_min_n"] < vpc["mass_kg"] * vpc["gravity_mps2"] < vpc["thrust_max_n"]
    sup = params["resolution_supervisor"]
    assert (sup["lambda"], sup["epsilon"]) == (0.1, 0.15)
    assert params["avoidance_decision"]["sigma_offset_rad"] == pytest.approx(math.radians(35))


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ("horizon: 10", "horizon: 0", "'horizon' must be >= 1"),
        ("horizon: 10", "horizon: 2.5", "'horizon' must be an integer"),
        ("epsilon: 0.15", "epsilon: .nan", "'epsilon' must be finite"),
        ("epsilon: 0.15", "epsilon: cheap", "'epsilon' must be a number"),
        ("q_weights: [1.0, 1.0]", "q_weights: [1.0]", "'q_weights' must have 2 elements"),
        ("mass_kg: 0.66", "mass_kg: -1", "'mass_kg' must be >= 0.01"),
        ("epsilon: 0.15", "epsilon: 0.15\n    epsilonn: 0.2", "unknown parameter 'epsilonn'"),
        ("epsilon: 0.15", "", "missing parameter(s) epsilon"),
    ],
)
def test_bad_values_name_the_key(tmp_path: Path, old: str, new: str, needle: str) -> None:
    text = DEFAULT.read_text()
    assert old in text
    with pytest.raises(ParameterError) as err:
        load_params([write(tmp_path, text.replace(old, new, 1))])
    assert needle in str(err.value)


def test_unknown_node_and_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="unknown node 'vpc_controler'"):
        load_params([write(tmp_path, DEFAULT.read_text().replace("vpc_controller:", "vpc_controler:"))])
    with pytest.raises(ParameterError, match="cannot read"):
        load_params([tmp_path / "nope.yaml"])
    with pytest.raises(ParameterError, match="not valid YAML"):
        load_params([write(tmp_path, "a: [1, 2")])


def test_overrides_are_validated(params: dict[str, dict[str, Any]]) -> None:
    p = load_params(overrides={"resolution_supervisor": {"epsilon": 0.3}})
    assert p["resolution_supervisor"]["epsilon"] == 0.3
    with pytest.raises(ParameterError, match="'epsilon' must be >= 0"):
        load_params(overrides={"resolution_supervisor": {"epsilon": -1.0}})
