"""The README's parameter-override recipe: with the project's params file, `-p node:key:=value`
overrides a value of the node's own section; a bare `-p key:=value` lands in `/**` and loses to that
section (rcl's precedence), which is why the README spells the node out."""

from __future__ import annotations

from pathlib import Path

import node_harness  # noqa: F401  (a ROS domain of this test process)
import pytest
import rclpy

from spiral_avoid.nodes.feature_ingest import FeatureIngestNode

PARAMS = Path(__file__).resolve().parents[1] / "params" / "spiral_avoid.yaml"


@pytest.mark.parametrize(("override", "expected"), [
    ("feature_ingest:rate_process_noise:=0.08", 0.08),  # the recipe
    ("rate_process_noise:=0.08", 0.05),  # the file's node section wins over /**
])
def test_node_qualified_override_beats_the_params_file(override: str, expected: float) -> None:
    ctx = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(PARAMS), "-p", override], context=ctx)
    try:
        node = FeatureIngestNode(context=ctx)
        assert node.get_parameter("rate_process_noise").value == pytest.approx(expected)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
