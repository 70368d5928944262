"""Parameter files: the paper's values and clear errors that name the bad key."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from spiral_avoid.core.decision import DecisionConfig
from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.params import CROSS_CHECKS, cross_check, load_params
from spiral_avoid.core.rates import RateFilterConfig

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


@pytest.mark.parametrize(
    ("overrides", "rule"),
    [
        ({"vpc_controller": {"thrust_min_n": 7.5}}, "thrust_min_n < thrust_max_n"),
        ({"vpc_controller": {"thrust_min_n": 7.0}}, "thrust_min_n < thrust_max_n"),  # equal: no control range
        ({"vpc_controller": {"sigma_min_rad": 2.0, "sigma_max_rad": 1.0}}, "0 < sigma_min_rad < sigma_max_rad < pi"),
        ({"vpc_controller": {"sigma_min_rad": 0.0}}, "0 < sigma_min_rad"),
        ({"vpc_controller": {"yaw_rate_lag_per_s": 50.0}}, "yaw_rate_lag_per_s * control_period_s <= 1"),
        ({"vpc_controller": {"q_weights": [1.0, 0.0]}}, "q_weights > 0"),
        ({"quadrotor_sim": {"t_cpa_min_s": 60.0}}, "t_cpa_min_s <= t_cpa_max_s"),
        ({"quadrotor_sim": {"r0_min_m": 40.0}}, "r0_min_m < r0_max_m"),
        ({"quadrotor_sim": {"miss_distance_min_m": 9.0}}, "miss_distance_min_m <= miss_distance_max_m"),
        ({"feature_ingest": {"rate_bound_radps": 0.02}}, "rate_bound_radps > the decision-rate std the feature filter"),
    ],
)
def test_rules_between_parameters_are_checked_on_load(overrides: dict[str, dict[str, Any]], rule: str) -> None:
    """Each value in its own range, the pair inconsistent: refused by the loader the launcher and the
    campaign use, in one line naming the node, the rule and the values (the nodes check the same rules)."""
    with pytest.raises(ParameterError) as err:
        load_params(overrides=overrides)
    msg = str(err.value)
    node = next(iter(overrides))
    assert msg.startswith(f"node '{node}': ") and rule in msg and "\n" not in msg
    for key, value in overrides[node].items():
        assert f"{key}={value!r}" in msg


def test_cross_check_ignores_rules_whose_keys_are_absent() -> None:
    cross_check("n", {"thrust_min_n": 9.0})  # no thrust_max_n: nothing to compare
    cross_check("n", {"thrust_min_n": 6.0, "thrust_max_n": 7.0, "t_cpa_min_s": 5.0, "t_cpa_max_s": 5.0})
    with pytest.raises(ParameterError, match=r"^n: parameters must satisfy thrust_min_n < thrust_max_n"):
        cross_check("n", {"thrust_min_n": 8.0, "thrust_max_n": 7.0})
    assert all(rule.keys and rule.rule for rule in CROSS_CHECKS)


def test_a_non_utf8_file_is_refused_in_one_line(tmp_path: Path) -> None:
    p = tmp_path / "latin1.yaml"
    p.write_bytes(DEFAULT.read_bytes() + "# r\u00e9glages\n".encode("latin-1"))
    with pytest.raises(ParameterError, match="not UTF-8") as err:
        load_params([p])
    assert "\n" not in str(err.value)


def test_vs_s_and_vs_sdot_are_one_value_for_the_filter_and_the_decision(tmp_path: Path) -> None:
    """eta = vs_s * vs_sdot assumes the feature filter's noise and readiness: one key each, under /**."""
    p = load_params()
    for key in ("feature_bound_rad", "rate_bound_radps"):
        assert {section[key] for section in p.values()} == {0.04}
    fi, dec = p["feature_ingest"], p["avoidance_decision"]
    rate_cfg = RateFilterConfig.from_params(fi)
    assert (rate_cfg.measurement_std_rad, rate_cfg.ready_rate_std_radps) == (fi["feature_bound_rad"],
                                                                              fi["rate_bound_radps"])
    assert DecisionConfig.from_params(dec).eta == rate_cfg.measurement_std_rad * rate_cfg.ready_rate_std_radps
    # one node given another value: refused, naming the key and both values
    text = DEFAULT.read_text().replace("feature_ingest:\n  ros__parameters:\n",
                                       "feature_ingest:\n  ros__parameters:\n    rate_bound_radps: 0.05\n", 1)
    with pytest.raises(ParameterError, match="'rate_bound_radps' must be the same for every node") as err:
        load_params([write(tmp_path, text)])
    assert "feature_ingest 0.05" in str(err.value) and "avoidance_decision 0.04" in str(err.value)


@pytest.mark.parametrize(("old", "new"), [("feature_noise_std_rad", "feature_bound_rad"),
                                          ("ready_rate_std_radps", "rate_bound_radps")])
def test_a_key_merged_into_a_common_one_says_what_replaced_it(tmp_path: Path, old: str, new: str) -> None:
    text = DEFAULT.read_text().replace("feature_ingest:\n  ros__parameters:\n",
                                       f"feature_ingest:\n  ros__parameters:\n    {old}: 0.04\n", 1)
    with pytest.raises(ParameterError, match=f"unknown parameter '{old}'.*is now '{new}' under '/\\*\\*'"):
        load_params([write(tmp_path, text)])
