"""The four avoidance stages (features, decision, VPC, supervisor) exercised directly with records (no
rclpy): what each step samples, refuses, labels and flies. The nodes and the in-process pipeline are
built from these same classes."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.decision import DecisionConfig, decide
from spiral_avoid.core.decision_stage import DecisionInput, DecisionStage
from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.feature_stage import FeatureStage
from spiral_avoid.core.geometry import derotate_bearing, mount_from_rpy
from spiral_avoid.core.image_cue import ImageCueConfig
from spiral_avoid.core.rates import FeatureEstimate
from spiral_avoid.core.stage_records import Attitude, Reference, SupervisorState, Velocity, VPCOutput
from spiral_avoid.core.supervisor import OUT_OF_BOUNDS_NOTE, Mode, SupervisorConfig
from spiral_avoid.core.supervisor_stage import WHY_FALLBACK, WHY_STALE, SupervisorStage
from spiral_avoid.core.vpc import SphericalVPC
from spiral_avoid.core.vpc_model import VPCConfig
from spiral_avoid.core.vpc_stage import VPCInput, VPCSkip, VPCStage, VPCStep

T_S = 0.025
REF = Reference(1.0, math.radians(60.0), math.radians(30.0), 0.2)
FEATURES = FeatureEstimate(1.0, math.radians(80.0), math.radians(10.0), 0.01, -0.02, True, 12)


@pytest.fixture(scope="module")
def vpc_cfg(params: dict[str, dict[str, Any]]) -> VPCConfig:
    return VPCConfig.from_params(params["vpc_controller"])


@pytest.fixture(scope="module")
def shared_vpc(vpc_cfg: VPCConfig) -> SphericalVPC:
    return SphericalVPC(vpc_cfg)


def fed_stage(cfg: VPCConfig, vpc: SphericalVPC, *, ref: Reference | None = REF, features: FeatureEstimate = FEATURES,
              att_t: float = 1.0, vel_t: float = 1.0) -> VPCStage:
    vpc.reset()
    stage = VPCStage(cfg, vpc=vpc, features_max_age_s=0.2, state_max_age_s=0.1, max_ahead_s=T_S)
    if ref is not None:
        stage.set_reference(ref)
    stage.features.add(features.t, features)
    stage.attitude.add(att_t, Attitude(att_t, 0.0, 0.0, 0.2, 0.01))
    stage.velocity.add(vel_t, Velocity(vel_t, 0.3))
    return stage


# (case, stage arguments, step time, expected skip counter or None)
SAMPLING = [
    ("all fresh", {}, 1.05, None),
    ("no reference", {"ref": None}, 1.05, "ticks_without_reference"),
    ("features too old", {}, 1.25, "stale_features"),
    ("features ahead of the tick by more than a period", {}, 0.95, "stale_features"),
    ("attitude too old", {"att_t": 0.9}, 1.05, "stale_attitude"),
    ("velocity too old", {"vel_t": 0.9}, 1.05, "stale_velocity"),
]


@pytest.mark.parametrize(("case", "kwargs", "t", "counter"), SAMPLING, ids=[c[0] for c in SAMPLING])
def test_vpc_stage_samples_fresh_inputs_or_says_which_is_missing(
    vpc_cfg: VPCConfig, shared_vpc: SphericalVPC, case: str, kwargs: dict[str, Any], t: float, counter: str | None
) -> None:
    inp = fed_stage(vpc_cfg, shared_vpc, **kwargs).sample(t)
    if counter is None:
        assert isinstance(inp, VPCInput), case
        assert (inp.sigma, inp.gamma) == FEATURES.at(t)  # predicted to the step's own instant
        assert (inp.z_dot, inp.psi, inp.omega) == (0.3, 0.2, 0.01)
    else:
        assert isinstance(inp, VPCSkip) and inp.counter == counter, (case, inp)
        assert inp.expected is (counter == "ticks_without_reference")


def test_vpc_stage_output_is_the_controller_step_on_the_sampled_state(vpc_cfg: VPCConfig,
                                                                         shared_vpc: SphericalVPC) -> None:
    step = fed_stage(vpc_cfg, shared_vpc).step(1.05)
    assert isinstance(step, VPCStep)
    out, res = step.output, step.result
    assert not res.fallback and not out.fallback
    assert (out.t, out.thrust, out.yaw_rate, out.j_s) == (1.05, float(res.u[0]), float(res.u[1]), res.cost)
    assert out.headings == tuple(float(v) for v in res.predicted_states[:, 1])
    assert len(out.headings) == vpc_cfg.horizon + 1


@pytest.mark.parametrize(
    ("case", "ready", "state_ok", "fallback"),
    [("warmed up", True, True, False), ("rate filter not warmed up", False, True, True),
     ("controller fallback (non-finite state)", True, False, True)],
)
def test_vpc_stage_labels_every_output_it_must_not_fly(
    vpc_cfg: VPCConfig, shared_vpc: SphericalVPC, case: str, ready: bool, state_ok: bool, fallback: bool
) -> None:
    shared_vpc.reset()
    stage = VPCStage(vpc_cfg, vpc=shared_vpc)
    inp = VPCInput(1.0, REF, 0.3 if state_ok else math.nan, 0.2, 0.0, FEATURES.sigma, FEATURES.gamma, ready)
    out = stage.solve(inp).output
    assert out.fallback is fallback, case
    if state_ok:
        assert math.isfinite(out.j_s)  # a fallback of a usable state still carries a finite J_s (its roll-out's)


@pytest.mark.parametrize(
    ("case", "sigma"),
    [("at the pole sigma = 0 (the prediction's clamp)", 0.0), ("at the pole sigma = pi", math.pi),
     ("just inside the pole tolerance", 1e-9)],
)
def test_vpc_stage_fallback_at_a_pole_is_publishable(
    vpc_cfg: VPCConfig, shared_vpc: SphericalVPC, case: str, sigma: float
) -> None:
    """eq. (25) divides by sin(sigma): the fallback's roll-out, headings and J_s* must stay finite there,
    or the node refuses the message (a lost output, not a labelled fallback)."""
    shared_vpc.reset()
    stage = VPCStage(vpc_cfg, vpc=shared_vpc)
    step = stage.solve(VPCInput(1.0, REF, 0.3, 0.2, 0.01, sigma, 0.4, True))
    out, res = step.output, step.result
    assert res.fallback and "pole" in res.reason, case
    assert out.fallback, case
    assert math.isfinite(out.j_s) and all(map(math.isfinite, out.headings)), (case, out)
    assert res.predicted_states[0].tolist() == [0.3, 0.2, 0.01, sigma, 0.4]  # the state as measured
    assert all(math.isfinite(v) for v in res.predicted_states.ravel()), case


def test_a_new_reference_restarts_the_controller_cold(vpc_cfg: VPCConfig, shared_vpc: SphericalVPC) -> None:
    stage = fed_stage(vpc_cfg, shared_vpc)
    first = stage.step(1.05)
    warm = stage.step(1.075)
    assert stage.set_reference(replace(REF, t=2.0, gamma_ref=-REF.gamma_ref))
    assert not stage.set_reference(replace(REF, t=2.0, gamma_ref=-REF.gamma_ref))  # the same again: no change
    cold = stage.step(1.075)
    shared_vpc.reset()
    fresh = VPCStage(vpc_cfg, vpc=shared_vpc)
    fresh.set_reference(replace(REF, t=2.0, gamma_ref=-REF.gamma_ref))
    assert isinstance(first, VPCStep) and isinstance(warm, VPCStep) and isinstance(cold, VPCStep)
    inp = stage.sample(1.075)
    assert isinstance(inp, VPCInput)
    expected = fresh.solve(inp)
    assert (cold.output.thrust, cold.output.yaw_rate) == (expected.output.thrust, expected.output.yaw_rate)


# --- supervisor stage ----------------------------------------------------------------------------

SUP_CFG = SupervisorConfig()
GOOD = VPCOutput(0.0, 6.0, 0.1, 5.0, (0.0,) * 11, False)


def avoiding_stage(max_age_s: float = 2.5 * T_S) -> SupervisorStage:
    stage = SupervisorStage(SUP_CFG, dt=T_S, output_max_age_s=max_age_s, max_ahead_s=T_S)
    stage.supervisor.detect(10, 0.0)
    return stage


# (case, output given (stamp offset from t_k in periods) or None, expected source, expected why, note begins)
SUPERVISOR = [
    ("own output", (GOOD, 0), "vpc", "", ""),
    ("previous step's output", (GOOD, -1), "vpc", "", ""),
    ("output older than the limit", (GOOD, -3), "regular", WHY_STALE, "controller output missing"),
    ("no output", None, "regular", WHY_STALE, "controller output missing"),
    ("a fallback", (replace(GOOD, fallback=True), 0), "regular", WHY_FALLBACK, "controller output missing"),
    ("thrust above its bound", (replace(GOOD, thrust=SUP_CFG.thrust_max_n + 1.0), 0), "regular", "",
     OUT_OF_BOUNDS_NOTE),
    ("yaw rate beyond its bound", (replace(GOOD, yaw_rate=-2.0 * SUP_CFG.yaw_rate_cmd_max_radps), 0), "regular", "",
     OUT_OF_BOUNDS_NOTE),
]


@pytest.mark.parametrize(("case", "given", "source", "why", "note"), SUPERVISOR, ids=[c[0] for c in SUPERVISOR])
def test_supervisor_stage_flies_only_a_fresh_usable_vpc_output(
    case: str, given: tuple[VPCOutput, int] | None, source: str, why: str, note: str
) -> None:
    stage = avoiding_stage()
    k = 12
    t = k * T_S
    if given is not None:
        out, periods = given
        stage.add_output(replace(out, t=t + periods * T_S))
    st = stage.step(k, t, 0.0, 0.0)
    assert isinstance(st, SupervisorState)
    assert (st.t, st.k, st.mode) == (t, k, Mode.AVOIDING), case
    assert (st.source, st.why) == (source, why), case
    assert st.note.startswith(note), (case, st.note)
    if source == "vpc":
        assert (st.thrust_n, st.yaw_rate_cmd_radps) == (GOOD.thrust, GOOD.yaw_rate)
        assert st.regular_while_avoiding is None
    else:
        assert st.regular_while_avoiding, case
        assert SUP_CFG.thrust_min_n <= st.thrust_n <= SUP_CFG.thrust_max_n
        assert abs(st.yaw_rate_cmd_radps) <= SUP_CFG.yaw_rate_cmd_max_radps


def test_supervisor_stage_before_k_d_flies_regular_control_without_a_reason() -> None:
    stage = SupervisorStage(SUP_CFG, dt=T_S)
    stage.add_output(GOOD)
    st = stage.step(0, 0.0, 0.0, 0.0)
    assert (st.mode, st.source, st.why, st.note) == (Mode.REGULAR, "regular", "", "")
    assert math.isnan(st.j_psi) and st.regular_while_avoiding is None


def test_supervisor_stage_stops_at_k_s_and_says_so() -> None:
    stage = avoiding_stage()
    low = replace(GOOD, j_s=0.01)
    states = []
    for k in (11, 12):
        stage.add_output(replace(low, t=k * T_S))
        states.append(stage.step(k, k * T_S, 0.0, 0.0))
    assert [s.mode for s in states] == [Mode.RESOLVED, Mode.RESOLVED]
    assert [s.switched for s in states] == [True, False]
    assert stage.supervisor.k_s == 11 and states[0].j_psi == pytest.approx(0.01)


# --- decision stage ------------------------------------------------------------------------------

# (case, cue, override, ground truth, expected value used, expected source)
OVERTAKING = [
    ("override true beats everything", "truth", True, False, True, "override"),
    ("override false beats truth", "truth", False, True, False, "override"),
    ("truth true", "truth", None, True, True, "truth"),
    ("truth false", "truth", None, False, False, "truth"),
    ("no ground truth reads as false", "truth", None, None, False, "truth"),
    ("image ignores ground truth (no size: not overtaking)", "image", None, True, False, "image"),
    ("override beats the image cue", "image", True, None, True, "override"),
]


@pytest.mark.parametrize(("case", "cue", "override", "truth", "used", "source"), OVERTAKING,
                         ids=[c[0] for c in OVERTAKING])
def test_decision_stage_takes_its_overtaking_input_in_order_of_precedence(
    params: dict[str, dict[str, Any]], case: str, cue: str, override: bool | None, truth: bool | None, used: bool,
    source: str,
) -> None:
    p = params["avoidance_decision"]
    stage = DecisionStage(DecisionConfig.from_params(p), ImageCueConfig.from_params(p), cue=cue, override=override)
    rec = stage.decide(DecisionInput(2.5, FEATURES, None, 4.0, 0.0, (0.1, 0.0, 0.0), truth))
    assert (rec.overtaking.used, rec.overtaking.source, rec.overtaking.truth) == (used, source, truth), case
    assert rec.overtaking.cue.reason == "no_size"  # the image cue is computed and reported whatever decides
    expected = decide(FEATURES.sigma, FEATURES.gamma, FEATURES.decision_sigma_dot, FEATURES.decision_gamma_dot,
                      overtaking=used, cfg=stage.cfg)
    assert rec.decision == expected
    assert rec.reference == Reference(2.5, expected.sigma_ref, expected.gamma_ref, wrap(4.0))


def test_decision_stage_refuses_an_unknown_cue(params: dict[str, dict[str, Any]]) -> None:
    p = params["avoidance_decision"]
    with pytest.raises(ParameterError, match="overtaking_cue"):
        DecisionStage(DecisionConfig.from_params(p), ImageCueConfig.from_params(p), cue="radar")


# --- feature stage -------------------------------------------------------------------------------


def test_feature_stage_derotates_through_the_mount_then_filters(params: dict[str, dict[str, Any]]) -> None:
    rpy = (0.0, math.radians(-20.0), 0.0)
    stage = FeatureStage.from_mount_rpy(params["feature_ingest"], rpy)
    bearing = (1.0, 0.2, -0.1)
    est = stage.frame(0.1, bearing, 0.05, -0.02)
    f = derotate_bearing(bearing, 0.05, -0.02, mount=mount_from_rpy(rpy))
    assert (est.t, est.sigma, est.gamma, est.frames) == (0.1, f.sigma, f.gamma, 1)  # a first frame: its own value
    with pytest.raises(InvalidInputError):
        stage.frame(0.2, (0.0, 0.0, 0.0), 0.0, 0.0)


def test_feature_stage_counts_a_size_once_and_reports_sizes_only_while_they_arrive(
    params: dict[str, dict[str, Any]]
) -> None:
    stage = FeatureStage.from_params(params["feature_ingest"], None)
    assert stage.size_estimate(0.0) is None  # before the first size
    assert stage.size(0.1, 0.02) and not stage.size(0.1, 0.03)  # the same stamp again: not fused twice
    assert stage.size(0.2, 0.021)
    gap = stage.size_filter.cfg.max_gap_s
    held = stage.size_estimate(0.2 + gap)
    assert held is not None and held.frames == 2
    assert stage.size_estimate(0.2 + gap + 0.01) is None  # sizes stopped: no size for the cue any more
    with pytest.raises(InvalidInputError):
        stage.size(0.3, math.nan)
