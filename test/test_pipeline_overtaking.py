"""The pipeline's overtaking input at k_d: ground truth (default, unchanged), image cue, manual override."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from test_image_cue import FROM_BEHIND, HEAD_ON, SIZE_M, Geometry, rz

from spiral_avoid.core.decision import decide
from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.params import load_params
from spiral_avoid.core.pipeline import AvoidancePipeline, ControlRecord
from spiral_avoid.core.vpc import SphericalVPC
from spiral_avoid.core.vpc_model import VPCConfig

DT, FRAME_EVERY = 0.025, 4
DEAD_AHEAD = replace(FROM_BEHIND, int_p0=(3.0, 0.05, -10.1), int_v=(0.1, 0.0, 0.0))
"""Overtaken 3 m dead ahead, nearly static in the image: the branch that reads the overtaking input."""


@pytest.fixture(scope="module")
def vpc() -> Iterator[SphericalVPC]:
    yield SphericalVPC(VPCConfig.from_params(load_params()["vpc_controller"]))


def params(**decision: Any) -> dict[str, dict[str, Any]]:
    p = load_params()
    p["avoidance_decision"].update(decision)
    return p


def run_to_kd(pipe: AvoidancePipeline, g: Geometry, *, truth: bool | Callable[[], bool] | None, sizes: bool = True,
              velocity: bool = True, extra_steps: int = 3) -> list[ControlRecord]:
    """Level flight (roll = pitch = 0, so camera = level frame) at 40 Hz, frames at 10 Hz, until k_d + a few."""
    recs: list[ControlRecord] = []
    for k in range(400):
        t = k * DT
        own, intr, psi = g.at(t)
        rel = intr - own
        r = float(np.linalg.norm(rel))
        if k % FRAME_EVERY == 0:
            pipe.on_frame(t, rz(psi).T @ (rel / r), 0.0, 0.0, overtaking=truth,
                          angular_size_rad=2.0 * math.asin(SIZE_M / (2.0 * r)) if sizes else None,
                          own_velocity_ned=np.asarray(g.own_v, dtype=float) if velocity else None)
        recs.append(pipe.control_step(k, t, 0.0, psi, g.omega))
        if pipe.k_d is not None and k >= pipe.k_d + extra_steps:
            return recs
    raise AssertionError("no decision")


def same(a: list[ControlRecord], b: list[ControlRecord]) -> bool:
    return [replace(r, solve_time_s=0.0) for r in a] == [replace(r, solve_time_s=0.0) for r in b]


def test_cue_truth_decides_with_the_flag_passed_with_the_frames_unchanged_by_sizes(vpc: SphericalVPC) -> None:
    """Default cue "truth": the decision is Algorithms 1-2 with the ground-truth flag of the last frame;
    sizes and velocities (which the image cue reads) change nothing, to the bit."""
    for flag in (True, False):
        plain = AvoidancePipeline(params(), vpc=vpc)
        a = run_to_kd(plain, HEAD_ON, truth=flag, sizes=False, velocity=False)
        full = AvoidancePipeline(params(), vpc=vpc)
        b = run_to_kd(full, HEAD_ON, truth=flag)
        assert same(a, b)
        assert plain.decision == full.decision
        est = full.filter.estimate(full.k_d * DT)  # type: ignore[operator]
        want = decide(est.sigma, est.gamma, est.decision_sigma_dot, est.decision_gamma_dot, overtaking=flag,
                      cfg=full.decision_stage.cfg)
        assert full.decision == want
        assert (full.overtaking_used, full.overtaking_source, full.overtaking_truth) == (flag, "truth", flag)
        # the image cue is evaluated alongside and kept, it does not decide
        assert full.overtaking_image is False and full.image_cue is not None
        assert full.image_cue.reason == "not_behind"
        assert plain.image_cue is not None and plain.image_cue.reason == "no_size"


def test_cue_image_decides_with_the_image(vpc: SphericalVPC) -> None:
    pipe = AvoidancePipeline(params(), vpc=vpc, overtaking_cue="image")
    run_to_kd(pipe, DEAD_AHEAD, truth=False)  # a wrong ground truth must not matter
    assert pipe.overtaking_truth is False and pipe.overtaking_image is True
    assert (pipe.overtaking_used, pipe.overtaking_source) == (True, "image")
    d = pipe.decision
    assert d is not None and d.azimuth.rule == "CAR 162(3)" and "CAR 162(4)" in d.colatitude.rule
    assert d.sigma_ref == pytest.approx(pipe.filter.estimate(pipe.k_d * DT).sigma)  # type: ignore[operator]
    truth = AvoidancePipeline(params(), vpc=vpc)
    run_to_kd(truth, DEAD_AHEAD, truth=False)
    assert truth.decision is not None and truth.decision.azimuth.rule != "CAR 162(3)"
    assert truth.decision.sigma_ref != d.sigma_ref  # not overtaking: allowed to cross, it climbs
    # head-on: the image says no, with its reason; a bag has no ground truth at all (None)
    head = AvoidancePipeline(params(), vpc=vpc, overtaking_cue="image")
    run_to_kd(head, HEAD_ON, truth=None)
    assert head.overtaking_truth is None and head.overtaking_used is False
    assert head.image_cue is not None and head.image_cue.reason == "not_behind"


@pytest.mark.parametrize("cue", ["truth", "image"])
def test_the_manual_override_wins_over_either_cue(vpc: SphericalVPC, cue: str) -> None:
    pipe = AvoidancePipeline(params(overtaking_override=True, overtaking=True), vpc=vpc, overtaking_cue=cue)
    run_to_kd(pipe, HEAD_ON, truth=False)
    assert (pipe.overtaking_used, pipe.overtaking_source) == (True, "override")
    assert pipe.overtaking_truth is False and pipe.overtaking_image is False  # both still evaluated
    assert pipe.decision is not None and "CAR 162(3)" in pipe.decision.azimuth.rule
    # ... also when it says "not overtaking" and the image says it is
    no = AvoidancePipeline(params(overtaking_override=True, overtaking=False), vpc=vpc, overtaking_cue=cue)
    run_to_kd(no, DEAD_AHEAD, truth=True)
    assert (no.overtaking_used, no.overtaking_source, no.overtaking_image) == (False, "override", True)
    # the manual value alone, without overtaking_override, is ignored
    off = AvoidancePipeline(params(overtaking_override=False, overtaking=True), vpc=vpc, overtaking_cue=cue)
    run_to_kd(off, HEAD_ON, truth=False)
    assert (off.overtaking_used, off.overtaking_source) == (False, cue)


def test_bad_velocity_and_unknown_cue(vpc: SphericalVPC) -> None:
    pipe = AvoidancePipeline(params(), vpc=vpc, overtaking_cue="image")
    assert pipe.on_frame(0.0, (1.0, 0.0, 0.0), 0.0, 0.0, own_velocity_ned=(math.nan, 0.0, 0.0)) is not None
    assert pipe.counters.frames_rejected == 1 and "own velocity" in pipe.counters.last_rejection
    with pytest.raises(ParameterError, match="overtaking_cue"):
        AvoidancePipeline(params(), vpc=vpc, overtaking_cue="oracle")


def test_a_lazy_ground_truth_is_computed_only_for_the_decision_and_decides_alike(vpc: SphericalVPC) -> None:
    """The campaign passes the truth as a function of the frame's states: it is called only when a
    decision reads it (once here, at k_d), and the decision is the one the plain flag gives."""
    calls: list[int] = []

    def lazy() -> bool:
        calls.append(1)
        return True

    eager = AvoidancePipeline(params(), vpc=vpc)
    a = run_to_kd(eager, HEAD_ON, truth=True)
    deferred = AvoidancePipeline(params(), vpc=vpc)
    b = run_to_kd(deferred, HEAD_ON, truth=lazy)
    assert same(a, b) and deferred.decision == eager.decision
    assert deferred.overtaking_truth is True
    assert len(calls) == 1
