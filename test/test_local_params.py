"""Node-local parameters (``spiral_avoid.core.local_params``): the table is what every node really declares,
and the tools that read parameter files accept and check those keys as ``ros2 run --params-file`` does."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from node_harness import Harness, sim_time_overrides
from rclpy.node import Node
from rclpy.parameter import Parameter

from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.local_params import LOCAL_SCHEMA, file_local_specs
from spiral_avoid.core.params import COMMON, SCHEMA, load_params, params_dir
from spiral_avoid.nodes.avoidance_decision import AvoidanceDecisionNode
from spiral_avoid.nodes.common import descriptor
from spiral_avoid.nodes.feature_ingest import FeatureIngestNode
from spiral_avoid.nodes.mavlink_bridge import MavlinkBridgeNode
from spiral_avoid.nodes.quadrotor_sim import QuadrotorSimNode
from spiral_avoid.nodes.resolution_supervisor import ResolutionSupervisorNode
from spiral_avoid.nodes.vpc_controller import VPCControllerNode

ROS_OWN = {"use_sim_time", "start_type_description_service"}

NODES: dict[str, Callable[..., Node]] = {
    "feature_ingest": FeatureIngestNode,
    "avoidance_decision": AvoidanceDecisionNode,
    "vpc_controller": VPCControllerNode,
    "resolution_supervisor": ResolutionSupervisorNode,
    "mavlink_bridge": MavlinkBridgeNode,
    "quadrotor_sim": QuadrotorSimNode,
}
PORTS = {"mavlink_bridge": {"listen_port": 0},
         "quadrotor_sim": {"offboard_local_port": 0, "gcs_local_port": 0, "gcs_remote_port": 0}}


@pytest.mark.parametrize("name", list(NODES))
def test_the_table_is_what_the_node_declares_beyond_the_shared_schema(name: str) -> None:
    with Harness() as h:
        node = NODES[name](context=h.context, parameter_overrides=sim_time_overrides(**PORTS.get(name, {})))
        try:
            shared = set(SCHEMA.get(name, {})) | (set(COMMON) if name in SCHEMA else set())
            declared = {p: node.describe_parameter(p) for p in node._parameters if p not in ROS_OWN | shared}
            assert set(declared) == set(LOCAL_SCHEMA[name])
            for key, d in declared.items():
                want = descriptor(key, LOCAL_SCHEMA[name][key])
                assert (d.type, d.description, d.read_only, list(d.floating_point_range), list(d.integer_range),
                        d.additional_constraints) == (want.type, want.description, want.read_only,
                                                      list(want.floating_point_range), list(want.integer_range),
                                                      want.additional_constraints), key
        finally:
            node.destroy_node()


def _file(tmp_path: Path, doc: dict[str, Any]) -> list[Path]:
    extra = tmp_path / "extra.yaml"
    extra.write_text(yaml.safe_dump({n: {"ros__parameters": v} for n, v in doc.items()}))
    return [*sorted(params_dir().glob("*.yaml")), extra]


@pytest.mark.parametrize(
    ("doc", "error"),
    [
        ({"resolution_supervisor": {"vpc_output_wait_s": 0.1}}, None),
        ({"mavlink_bridge": {"listen_port": 14541, "arm": False}}, None),  # a node outside the shared schema
        ({"/**": {"use_sim_time": True, "diagnostics_period_s": 0.5, "realtime_priority": 10}}, None),
        ({"quadrotor_sim": {"thrust_min_n": 6.1}}, None),  # regular control's key, declared by the sim too
        ({"resolution_supervisor": {"vpc_output_wait_s": 2.0}}, "vpc_output_wait_s"),  # out of range
        ({"mavlink_bridge": {"listen_port": "x"}}, "listen_port"),  # wrong type
        ({"vpc_controller": {"vpc_output_wait_s": 0.1}}, "unknown parameter 'vpc_output_wait_s'"),  # wrong node
        ({"/**": {"attitude_max_age_s": 0.1}}, "'attitude_max_age_s' is not one every node has"),  # per node
        ({"/**": {"thrust_min_n": 5.0}}, "'thrust_min_n' is not one every node has"),  # a shared key of one node
        ({"no_such_node": {"x": 1}}, "unknown node 'no_such_node'"),
    ],
    ids=["supervisor-wait", "bridge", "wildcard", "sim-regular", "out-of-range", "wrong-type", "wrong-node",
         "wildcard-per-node", "wildcard-shared-key", "unknown-node"],
)
def test_a_parameter_file_may_give_node_local_keys_and_they_are_checked(
        tmp_path: Path, doc: dict[str, Any], error: str | None) -> None:
    files = _file(tmp_path, doc)
    if error is None:
        assert load_params(files, local=file_local_specs()) == load_params()  # checked, left to the node
    else:
        with pytest.raises(ParameterError, match=error):
            load_params(files, local=file_local_specs())
    if doc != {"no_such_node": {"x": 1}}:  # without the table, the shared schema alone refuses the file
        with pytest.raises(ParameterError):
            load_params(files)


def test_the_launcher_takes_a_params_file_with_node_local_keys_and_refuses_a_bad_one_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from spiral_avoid.launch import main

    good = tmp_path / "good.yaml"
    doc = yaml.safe_load((params_dir() / "spiral_avoid.yaml").read_text())
    doc["resolution_supervisor"]["ros__parameters"]["vpc_output_wait_s"] = 0.02
    doc["mavlink_bridge"] = {"ros__parameters": {"link_timeout_s": 2.0}}
    good.write_text(yaml.safe_dump(doc))
    taken = tmp_path / "taken"
    taken.mkdir()
    # accepted: the launcher gets as far as the next check (the bag directory must be new)
    assert main(["--params-file", str(good), "--record", str(taken)]) == 2
    assert "already exists" in capsys.readouterr().err
    doc["mavlink_bridge"]["ros__parameters"]["link_timeout_s"] = 0.0  # below 0.05 s
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    assert main(["--params-file", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "link_timeout_s" in err and "Traceback" not in err


def test_the_nodes_take_the_table_defaults_from_a_file_too() -> None:
    """A value from a file (here as a parameter override) reaches the node's own declaration."""
    with Harness() as h:
        node = ResolutionSupervisorNode(
            context=h.context,
            parameter_overrides=[*sim_time_overrides(), Parameter("vpc_output_wait_s", value=0.07)],
        )
        try:
            assert node.vpc_output_wait_s == 0.07
        finally:
            node.destroy_node()


def test_node_local_keys_names_the_keys_of_a_file_outside_the_shared_schema(tmp_path: Path) -> None:
    from spiral_avoid.core.local_params import node_local_keys

    files = _file(tmp_path, {"resolution_supervisor": {"vpc_output_wait_s": 0.1, "epsilon": 0.2},
                             "/**": {"use_sim_time": True, "mass_kg": 0.66}, "mavlink_bridge": {"arm": False}})
    assert sorted(node_local_keys(files)) == ["/**.use_sim_time", "mavlink_bridge.arm",
                                              "resolution_supervisor.vpc_output_wait_s"]


def test_offline_replay_reports_the_node_local_keys_it_did_not_use(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from bag_fixtures import flight_bag

    from spiral_avoid.bags.replay import main as replay_main

    flight_bag(tmp_path / "bag", duration_s=2.0)
    extra = tmp_path / "p.yaml"
    extra.write_text("resolution_supervisor:\n  ros__parameters:\n    vpc_output_wait_s: 0.05\n")
    code = replay_main([str(tmp_path / "bag"), "--no-bag", "--params", str(extra),
                        "--report", str(tmp_path / "r.json")])
    capsys.readouterr()
    assert code == 0
    problems = json.loads((tmp_path / "r.json").read_text())["problems"]
    assert any("not used" in p and "resolution_supervisor.vpc_output_wait_s" in p for p in problems), problems
