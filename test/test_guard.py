"""Guarded mode (beyond the paper): the collision-course monitor, held stops, re-decisions, paper profile."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from node_harness import run_to_exit

import spiral_avoid.campaign.encounter_run as encounter_run
from spiral_avoid.campaign.encounter_run import EncounterRunner
from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.guard import (
    CollisionCourseMonitor,
    Course,
    GuardConfig,
    GuardInput,
    SlopeWindow,
    closes_height_gap,
    miss_in_sizes,
)
from spiral_avoid.core.local_params import REGULAR_SUPERVISOR_KEYS
from spiral_avoid.core.params import load_params, params_dir
from spiral_avoid.core.pipeline import AvoidancePipeline
from spiral_avoid.core.supervisor import Mode, ResolutionSupervisor, SupervisorConfig, SupervisorOutput, j_psi
from spiral_avoid.sim.closed_loop import FlightLog
from spiral_avoid.sim.encounters import Encounter

DT = 0.025
FRAME = 0.1
GUARD = GuardConfig(enabled=True)
HEADINGS = [0.0] * 11
VPC_U = (6.8, 0.1)


def obs(
    t: float,
    *,
    los: float = 0.0,
    expansion: float = 0.2,
    size: float = 0.1,
    los_std: float = 0.008,
    expansion_std: float = 0.011,
    ready: bool = True,
) -> GuardInput:
    """One observation: by default a constant world bearing and a growing (0.2 1/s) apparent size of 0.1 rad."""
    return GuardInput(t, los, los_std, ready, size, expansion, expansion_std, True)


class Rig:
    """A guarded supervisor and its monitor; :meth:`step` runs one control step with J_s* = ``j_s``."""

    def __init__(self, guard: GuardConfig | None = GUARD) -> None:
        self.sup = ResolutionSupervisor(SupervisorConfig(), dt=DT, guard=guard)
        self.mon = CollisionCourseMonitor(guard or GUARD)
        self.k = 0

    def step(self, o: GuardInput, j_s: float = 0.01, heading: float = 0.0, z_dot: float = 0.0) -> Any:
        state = self.mon.update(o)
        out = self.sup.step(
            self.k, z_dot, j_s=j_s, predicted_headings=[heading] * 11, vpc_u=VPC_U, psi=0.0, guard_state=state
        )
        self.k += 1
        return out

    def run(self, seconds: float, z_dot: float = 0.0, **kw: Any) -> list[Any]:
        return [self.step(obs(self.k * DT, **kw), z_dot=z_dot) for _ in range(round(seconds / DT))]


# --- holding the stop --------------------------------------------------------------------------


def test_no_stop_on_constant_bearing_and_growing_size_even_with_j_psi_below_epsilon() -> None:
    rig = Rig()
    rig.sup.detect(0, 0.0)
    outs = rig.run(10.0)  # J_psi* = 0.01 <= epsilon at every step
    assert all(o.mode is Mode.AVOIDING for o in outs)
    assert rig.sup.k_s is None and rig.sup.stops == 0
    assert rig.sup.guard_held_steps == len(outs) - 1  # every step after k_d
    assert outs[1].note.startswith("guard: stop held: constant bearing")
    assert (outs[1].thrust_n, outs[1].yaw_rate_cmd_radps) == VPC_U  # the spiral goes on
    assert rig.mon.state.course is Course.CONFIRMED
    # the paper's supervisor (no guard) stops at the first step after k_d on the same sequence
    paper = Rig(guard=None)
    paper.sup.detect(0, 0.0)
    paper.run(1.0)
    assert paper.sup.k_s == 1


def test_stop_is_held_from_the_first_suspect_step() -> None:
    rig = Rig()
    rig.sup.detect(0, 0.0)
    rig.step(obs(0.0))
    out = rig.step(obs(DT))
    assert rig.mon.state.course is Course.SUSPECTED and out.mode is Mode.AVOIDING and rig.sup.k_s is None


@pytest.mark.parametrize(
    "drift",
    [
        {"los": 0.1},  # the world bearing drifts: predicted miss 4.5 sizes
        {"expansion": -0.1},  # the size shrinks
        {"expansion": 0.02},  # growth within 2 std (0.022 1/s) of its estimate is not growth
    ],
    ids=["bearing-drifts", "size-shrinks", "growth-not-significant"],
)
def test_stop_fires_when_the_bearing_drifts_or_the_size_does_not_grow(drift: dict[str, float]) -> None:
    rig = Rig()
    rig.sup.detect(0, 0.0)
    outs = rig.run(1.0, **drift)
    assert rig.sup.k_s == 1 and outs[1].switched and outs[1].mode is Mode.RESOLVED
    assert rig.mon.state.course is Course.CLEAR
    assert rig.sup.guard_held_steps == 0


@pytest.mark.parametrize(("size", "held"), [(0.1, True), (0.02, False)])
def test_how_constant_the_bearing_must_be_scales_with_the_apparent_size(size: float, held: bool) -> None:
    # the same LOS rate (0.02 rad/s) and expansion (0.2 1/s): a 1-size miss for a near (0.1 rad) intruder,
    # a 5-size miss for a far (0.02 rad) one
    rig = Rig()
    rig.sup.detect(0, 0.0)
    rig.run(0.5, los=0.02, size=size)
    assert (rig.sup.k_s is None) is held
    expected = (0.02 / math.hypot(0.02, 0.2)) / (2.0 * math.sin(size / 2.0))
    assert rig.mon.state.miss_sizes == pytest.approx(expected)


@pytest.mark.parametrize(("z_dot", "held"), [(0.1, True), (-0.1, True), (0.5, False), (-0.5, False)])
def test_stop_is_held_only_while_the_spiral_is_not_climbing_or_descending(z_dot: float, held: bool) -> None:
    rig = Rig()
    rig.sup.detect(0, 0.0)
    rig.run(0.5, z_dot=z_dot)
    assert rig.mon.state.condition
    assert (rig.sup.k_s is None) is held


def test_unknown_course_does_not_hold_the_stop() -> None:
    rig = Rig()
    rig.sup.detect(0, 0.0)
    rig.run(0.5, ready=False)
    assert rig.mon.state.course is Course.UNKNOWN and rig.sup.k_s == 1


def test_predicted_miss_in_sizes_is_the_true_miss_of_constant_velocities() -> None:
    """From exact LOS rate, expansion rate and apparent size (no range) the true miss distance follows."""
    size_m = 0.5
    rng = np.random.default_rng(5)
    for _ in range(20):
        p = rng.uniform(-20.0, 20.0, 3)  # intruder relative to the own vehicle, m
        v = rng.uniform(-0.5, 0.5, 3)  # relative velocity, m/s
        r = float(np.linalg.norm(p))
        r_dot = float(p @ v) / r
        if r_dot >= 0.0:
            v, r_dot = -v, -r_dot  # closing
        w = float(np.linalg.norm(np.cross(p, v))) / r**2  # LOS angular rate
        theta = 2.0 * math.asin(size_m / (2.0 * r))
        miss = float(np.linalg.norm(np.cross(p, v))) / float(np.linalg.norm(v))
        assert miss_in_sizes(w, -r_dot / r, theta) * size_m == pytest.approx(miss, rel=1e-9)
    assert miss_in_sizes(0.01, -0.1, 0.1) == math.inf  # receding


# --- confirming and re-deciding ----------------------------------------------------------------


def mode_of(rig: Rig) -> Mode:
    return rig.sup.mode


def regular_steps(rig: Rig, seconds: float, **kw: Any) -> list[bool]:
    """Regular-control steps for ``seconds`` with the same observation at each (a frame's estimate lasts
    4 control steps); returns redecision_due at each control step."""
    due = []
    for _ in range(round(seconds / DT)):
        state = rig.mon.update(obs(rig.k * DT, **kw))
        due.append(rig.sup.redecision_due(rig.k, state))
        rig.sup.step(rig.k, 0.0, psi=0.0, guard_state=state)
        rig.k += 1
    return due


def stopped_rig(guard: GuardConfig = GUARD) -> Rig:
    rig = Rig(guard)
    rig.sup.detect(0, 0.0)
    rig.run(0.5, los=0.1)  # bearing drifts: the stop fires at k = 1
    assert rig.sup.mode is Mode.RESOLVED and rig.sup.k_s == 1
    return rig


def test_redecides_after_the_stop_when_a_collision_course_reappears_but_not_on_one_noisy_frame() -> None:
    rig = stopped_rig()
    # one noisy frame looks like a collision course (4 control steps), then the bearing drifts again
    assert not any(regular_steps(rig, FRAME))
    assert not any(regular_steps(rig, 1.0, los=0.1))
    assert rig.sup.redecisions == 0 and rig.sup.mode is Mode.RESOLVED
    # the course persists: due once it has held confirm_s (0.3 s = 12 control steps), not before
    due = regular_steps(rig, 0.5)
    assert due.index(True) == round(GUARD.confirm_s / DT)
    k_new, k_d, k_s = rig.k, rig.sup.k_d, rig.sup.k_s
    rig.sup.redecide(k_new, 0.5)
    assert mode_of(rig) is Mode.AVOIDING and rig.sup.psi_kd == 0.5 and rig.sup.k_decision == k_new
    assert (rig.sup.k_d, rig.sup.k_s, rig.sup.redecisions) == (k_d, k_s, 1)
    # J_psi* now refers to the new psi_kd: headings at 0.5 give J_psi* = J_s*, and the stop fires again
    out = rig.step(obs(rig.k * DT, los=0.1), heading=0.5)
    assert out.mode is Mode.AVOIDING  # k == k_decision: not a stop yet (k_s > k_d)
    out = rig.step(obs(rig.k * DT, los=0.1), heading=0.5)
    assert out.switched and rig.sup.k_s == k_s and rig.sup.k_s_last == rig.k - 1 and rig.sup.stops == 2


def test_a_likely_but_not_established_course_holds_the_stop_and_never_redecides() -> None:
    # point estimates: miss 1.4 sizes (suspected); 1 std pessimistic: 2.8 sizes (not confirmed)
    kw = {"los": 0.015, "expansion": 0.05, "expansion_std": 0.015, "size": 0.2}
    rig = Rig()
    rig.sup.detect(0, 0.0)
    rig.run(1.0, **kw)
    assert rig.mon.state.course is Course.SUSPECTED and rig.sup.k_s is None
    assert rig.mon.state.miss_sizes < 2.0 < rig.mon.state.miss_upper_sizes
    rig = stopped_rig()
    assert not any(regular_steps(rig, 2.0, **kw))


def test_redecisions_are_bounded() -> None:
    rig = stopped_rig(GuardConfig(enabled=True, max_redecisions=2))
    for _ in range(5):
        due = regular_steps(rig, 1.0)  # a confirmed course after each stop
        if rig.sup.redecisions < 2:
            assert any(due)
            rig.sup.redecide(rig.k, 0.0)
            rig.run(0.5, los=0.1)  # drifts: stops again
            assert rig.sup.mode is Mode.RESOLVED
        else:
            assert not any(due)
    assert rig.sup.redecisions == 2 and rig.sup.stops == 3


def avoid_with_course(guard: GuardConfig, seconds: float) -> tuple[Rig, list[bool], list[Any]]:
    rig = Rig(guard)
    rig.sup.detect(0, 0.0)
    due, outs = [], []
    for _ in range(round(seconds / DT)):
        state = rig.mon.update(obs(rig.k * DT))
        due.append(rig.sup.redecision_due(rig.k, state))
        outs.append(rig.sup.step(rig.k, 0.0, j_s=0.5, predicted_headings=HEADINGS, vpc_u=VPC_U, psi=0.0,
                                 guard_state=state))
        rig.k += 1
    return rig, due, outs


def test_while_avoiding_a_persisting_course_redecides_only_after_settle_s() -> None:
    _, due, _ = avoid_with_course(GuardConfig(enabled=True, settle_s=3.0), 4.0)
    assert due.index(True) == round(3.0 / DT)


def test_avoiding_action_regular_leaves_the_spiral_and_none_does_nothing() -> None:
    rig, due, outs = avoid_with_course(GuardConfig(enabled=True, settle_s=3.0, avoiding_action="regular"), 4.0)
    k = round(3.0 / DT)
    assert not any(due[: k + 1])  # no re-decision while avoiding
    assert outs[k - 1].mode is Mode.AVOIDING and outs[k].mode is Mode.REGULAR and outs[k].switched
    assert outs[k].note.startswith("guard: spiral left for regular control")
    assert rig.sup.k_s is None and rig.sup.break_offs == 1  # not a stop by the criterion
    assert any(due[k + 1 :])  # regular control: a confirmed course may re-decide
    rig, due, outs = avoid_with_course(GuardConfig(enabled=True, settle_s=3.0, avoiding_action="none"), 4.0)
    assert not any(due) and all(o.mode is Mode.AVOIDING for o in outs)
    with pytest.raises(ParameterError, match="guard_avoiding_action"):
        GuardConfig(enabled=True, avoiding_action="sideways")


def test_a_redecision_that_would_close_the_height_gap_is_declined() -> None:
    above_far, above_ref, below_ref = math.radians(150.0), math.radians(125.0), math.radians(55.0)
    assert closes_height_gap(above_far, above_ref)  # 60 deg above -> 35 deg above: toward its height
    assert not closes_height_gap(above_far, below_ref)  # crossing to the other side
    assert not closes_height_gap(math.radians(100.0), above_ref)  # 10 deg above -> 35 deg: away
    assert not closes_height_gap(above_far, above_far)  # no movement
    assert closes_height_gap(math.radians(30.0), below_ref)  # below: the reciprocal
    rig, _, _ = avoid_with_course(GUARD, 0.5)
    rig.sup.decline_redecision(rig.k)
    assert rig.sup.mode is Mode.REGULAR and rig.sup.break_offs == 1 and rig.sup.declined == 1
    out = rig.sup.step(rig.k, 0.0, j_s=0.01, predicted_headings=HEADINGS, vpc_u=VPC_U, psi=0.0)
    assert out.mode is Mode.REGULAR and (out.thrust_n, out.yaw_rate_cmd_radps) != VPC_U and rig.sup.k_s is None
    rig = stopped_rig()
    rig.sup.decline_redecision(rig.k)
    assert rig.sup.mode is Mode.RESOLVED and rig.sup.break_offs == 0 and rig.sup.declined == 1


def test_no_redecisions_without_a_guard() -> None:
    sup = ResolutionSupervisor(SupervisorConfig(), dt=DT)
    mon = CollisionCourseMonitor(GUARD)
    sup.detect(0, 0.0)
    sup.step(1, 0.0, j_s=0.01, predicted_headings=HEADINGS, vpc_u=VPC_U)
    state = None
    for k in range(2, 100):
        state = mon.update(obs(k * DT))
    assert state is not None and state.confirmed and not sup.redecision_due(100, state)
    with pytest.raises(ValueError, match="guard"):
        sup.redecide(100, 0.0)


# --- world-frame LOS rate ----------------------------------------------------------------------


def test_slope_window_fits_rates_with_the_least_squares_std_and_restarts_on_gaps() -> None:
    win = SlopeWindow(3.0, 1.0, 0.04, wrapped=True)
    for i in range(50):  # 5 s at 10 Hz, through the +-pi wrap
        win.add(i * FRAME, wrap(3.0 + 0.05 * i * FRAME))
    fit = win.fit()
    assert fit is not None and fit.slope == pytest.approx(0.05, abs=1e-12)
    assert fit.frames == 31 and fit.span_s == pytest.approx(3.0)
    ts = [i * FRAME for i in range(31)]
    mean = sum(ts) / 31
    assert fit.std == pytest.approx(0.04 / math.sqrt(sum((t - mean) ** 2 for t in ts)))
    assert fit.std == pytest.approx(0.0081, abs=2e-4)
    win.add(7.0, 0.0)  # 2 s gap
    assert win.fit() is None


def guard_on(params: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {**params, "resolution_supervisor": {**params["resolution_supervisor"], "guard_enabled": True}}


def pipeline_flight(params: dict[str, dict[str, Any]], azimuth_rate: float) -> AvoidancePipeline:
    """Own vehicle yawing at 0.1 rad/s, intruder level ahead-left at a fixed (or drifting) world azimuth,
    apparent size growing at 0.15 1/s; frames at 10 Hz with the camera noise of Table II."""
    pipe = AvoidancePipeline(params)
    rng = np.random.default_rng(11)
    for k in range(round(5.0 / DT)):
        t = k * DT
        psi = wrap(0.3 + 0.1 * t)
        if k % 4 == 0:
            alpha = -0.4 + azimuth_rate * t  # world azimuth of the intruder
            g = alpha - psi + rng.normal(0.0, 0.04)
            s = math.pi / 2 + rng.normal(0.0, 0.04)
            bearing = [math.sin(s) * math.cos(g), math.sin(s) * math.sin(g), math.cos(s)]
            pipe.on_frame(t, bearing, 0.0, 0.0, angular_size_rad=0.08 * math.exp(0.15 * t + rng.normal(0.0, 0.05)))
        pipe.control_step(k, t, 0.0, psi, 0.1)
    return pipe


def test_pipeline_monitor_sees_the_world_bearing_not_the_body_bearing() -> None:
    params = load_params()
    guarded = guard_on(params)
    still = pipeline_flight(guarded, 0.0)
    est = still.filter.estimate(5.0)
    assert est.decision_gamma_dot == pytest.approx(-0.1, abs=0.04)  # the body-frame azimuth moves with the turn
    st = still.guard_state
    assert st is not None and st.los_rate_radps < 0.03 and st.condition  # the world bearing does not
    drifting = pipeline_flight(guarded, 0.1).guard_state
    assert drifting is not None and drifting.course is Course.CLEAR and drifting.los_rate_radps > 0.07
    assert pipeline_flight(params, 0.0).guard is None  # guard off: no monitor at all


# --- parameters and the node -------------------------------------------------------------------


def test_guard_parameters_default_off_with_ranges(tmp_path: Any) -> None:
    p = load_params()["resolution_supervisor"]
    assert p["guard_enabled"] is False
    assert GuardConfig.from_params(load_params()) == GuardConfig()
    on = tmp_path / "on.yaml"
    on.write_text("resolution_supervisor:\n  ros__parameters:\n    guard_enabled: true\n    guard_max_redecisions: 3\n")
    cfg = GuardConfig.from_params(load_params([params_dir() / "spiral_avoid.yaml", on]))
    assert cfg.enabled and cfg.max_redecisions == 3 and cfg.miss_sizes == 2.0 and cfg.size_noise_std == 0.05
    bad = tmp_path / "bad.yaml"
    bad.write_text("resolution_supervisor:\n  ros__parameters:\n    guard_confirm_s: -1.0\n")
    with pytest.raises(ParameterError, match="guard_confirm_s"):
        load_params([params_dir() / "spiral_avoid.yaml", bad])
    assert not [k for k in REGULAR_SUPERVISOR_KEYS if k.startswith("guard_")]  # bridge and sim do not declare them


def test_supervisor_node_refuses_guard_enabled() -> None:
    rc, out = run_to_exit("spiral_avoid.nodes.resolution_supervisor", args=["--ros-args", "-p", "guard_enabled:=true"])
    assert rc == 2, out
    assert "Traceback" not in out
    assert "guard_enabled" in out and "in-process" in out


# --- a full in-process flight ------------------------------------------------------------------

CROSSER = Encounter.from_dict({
    "campaign_seed": 7, "duration_s": 31.267248208403647, "index": 142, "kind": "collision",
    "intruder_position_ned": [3.3002917630707866, -5.495973429772997, -10.0],
    "intruder_velocity_ned": [-0.10287953566515684, 0.33785514054760546, 0.0], "miss_distance_m": 0.0,
    "own_heading_rad": 0.0, "own_position_ned": [0.0, 0.0, -10.0], "own_speed_mps": 0.1,
    "r0_m": 6.410744860167471, "seed": 2504149652119161130, "t_cpa_s": 16.267248208403647,
})
"""Seed-7 campaign encounter 142: a 0.35 m/s crosser from the left. The paper stops at 14.5 s; in guarded
mode its spiral keeps a constant bearing on the closing intruder and the guard re-decides."""


class PaperSupervisor(ResolutionSupervisor):
    """Eqs. (34)-(36) exactly as the supervisor stepped them before guarded mode existed (stored copy)."""

    def step(self, k: int, z_dot: float, *, j_s: float | None = None, predicted_headings: Any = None,
             vpc_u: tuple[float, float] | None = None, vpc_ok: bool = True, psi: float | None = None,
             guard_state: Any = None) -> SupervisorOutput:
        assert guard_state is None
        if self.mode is Mode.AVOIDING:
            self.regular.reset(None)
        reg = self.regular.command(z_dot, psi, self.dt)
        if self.mode is not Mode.AVOIDING or self.psi_kd is None:
            return SupervisorOutput(k, self.mode, math.nan, reg[0], reg[1], False)
        if j_s is None or predicted_headings is None or vpc_u is None or not vpc_ok:
            return SupervisorOutput(
                k, self.mode, math.nan, reg[0], reg[1], False, "controller output missing or stale: regular control"
            )
        try:
            jp = j_psi(j_s, predicted_headings, self.psi_kd, lam=self.cfg.lam, heading_weight=self.cfg.heading_weight)
        except InvalidInputError as exc:
            return SupervisorOutput(k, self.mode, math.nan, reg[0], reg[1], False, str(exc))
        if not all(math.isfinite(v) for v in vpc_u):
            return SupervisorOutput(
                k, self.mode, jp, reg[0], reg[1], False, "non-finite controller command: regular control"
            )
        self.min_j_psi = min(self.min_j_psi, jp)
        assert self.k_d is not None
        if k > self.k_d and jp <= self.cfg.epsilon:
            self.k_s = k
            self.mode = Mode.RESOLVED
            self.regular.reset(psi)
            reg = self.regular.command(z_dot, psi, self.dt)
            return SupervisorOutput(k, self.mode, jp, reg[0], reg[1], True)
        return SupervisorOutput(k, self.mode, jp, float(vpc_u[0]), float(vpc_u[1]), False)


class PaperPipeline(AvoidancePipeline):
    """The pipeline with the paper's supervisor (the stored copy, no guard object) and no monitor."""

    def __init__(self, params: Any, **kw: Any) -> None:
        super().__init__(params, **kw)
        self.supervisor = PaperSupervisor(
            SupervisorConfig.from_params(params["resolution_supervisor"], params["vpc_controller"]), dt=self.dt
        )
        self.supervisor_stage.supervisor = self.supervisor  # type: ignore[assignment]
        self.guard = None


def records(log: FlightLog) -> dict[str, Any]:
    return {
        "own": np.asarray(log.own), "thrust": np.asarray(log.thrust_n), "yaw_rate": np.asarray(log.yaw_rate_cmd),
        "j_psi": np.asarray(log.j_psi), "sigma": np.asarray(log.sigma), "gamma": np.asarray(log.gamma),
        "mode": [m.value for m in log.mode],
        "summary": (log.min_range_m, log.t_min_range_s, log.k_d, log.k_s, log.min_j_psi, log.decision),
    }


def same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    arrays = all(np.array_equal(a[k], b[k], equal_nan=True) for k in ("own", "thrust", "yaw_rate", "j_psi", "sigma",
                                                                      "gamma"))
    return arrays and a["mode"] == b["mode"] and a["summary"] == b["summary"]


@pytest.fixture(scope="module")
def paper_params() -> dict[str, dict[str, Any]]:
    return load_params()


def _never(*_: Any, **__: Any) -> None:
    raise AssertionError("guarded-mode code ran with guard_enabled false")


def test_guard_off_flight_is_bit_for_bit_the_paper_profile(
    paper_params: dict[str, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    runner = EncounterRunner(paper_params)
    with monkeypatch.context() as m:  # guard off: no monitor is built and the pipeline's guard step never runs
        m.setattr(CollisionCourseMonitor, "__init__", _never)
        m.setattr(AvoidancePipeline, "_guard_step", _never)
        off = runner.fly(CROSSER, record=True)
    assert off.k_s is not None and off.final_mode == "resolved"  # the paper's stop fires on this one
    assert off.redecisions == 0 and off.guard_held_stop_s == 0.0 and off.k_s_last == off.k_s
    assert off.guard_break_offs == 0
    with monkeypatch.context() as m:  # and the supervisor steps exactly as the stored copy of (34)-(36)
        m.setattr(encounter_run, "AvoidancePipeline", PaperPipeline)
        paper = runner.fly(CROSSER, record=True)
    assert same(records(off), records(paper))
    # the comparison can see a difference: the guarded flight re-decides and flies another path
    on = EncounterRunner(guard_on(paper_params), vpc=runner.vpc).fly(CROSSER, record=True)
    assert on.redecisions >= 1
    assert not same(records(off), records(on))


# --- stopping once the intruder recedes --------------------------------------------------------


def run_receding(guard: GuardConfig, seconds: float, expansion: float) -> tuple[Rig, list[Any]]:
    """Avoid with J_psi* above epsilon throughout (the paper would never stop) and a given expansion."""
    rig = Rig(guard)
    rig.sup.detect(0, 0.0)
    outs = [rig.step(obs(rig.k * DT, los=0.2, expansion=expansion), j_s=0.5) for _ in range(round(seconds / DT))]
    return rig, outs


def test_a_receding_intruder_stops_avoidance_once_the_decision_has_settled() -> None:
    rig, outs = run_receding(GuardConfig(enabled=True, settle_s=3.0, receding_stop_s=1.0), 6.0, -0.1)
    assert rig.sup.k_s == round(3.0 / DT)  # shrinking for 1 s long before; settle_s decides
    assert rig.sup.stop_reason == "receding" and rig.sup.receding_stops == 1
    assert outs[rig.sup.k_s].note.startswith("guard: stop, the intruder recedes")
    assert all(o.mode is Mode.RESOLVED for o in outs[rig.sup.k_s :])
    late, _ = run_receding(GuardConfig(enabled=True, settle_s=0.5, receding_stop_s=2.0), 6.0, -0.1)
    assert late.sup.k_s == round(2.0 / DT)  # now the 2 s of confident shrinking decide


@pytest.mark.parametrize(
    ("guard", "expansion"),
    [
        (GuardConfig(enabled=True, receding_stop_s=0.0), -0.1),  # switched off
        (GuardConfig(enabled=True), -0.02),  # shrinking within 3 std (0.033 1/s) is not confident
        (GuardConfig(enabled=True), 0.0),
    ],
    ids=["off", "not-confident", "constant-size"],
)
def test_no_receding_stop_without_confident_shrinking(guard: GuardConfig, expansion: float) -> None:
    rig, outs = run_receding(guard, 8.0, expansion)
    assert rig.sup.k_s is None and rig.sup.stop_reason == "" and outs[-1].mode is Mode.AVOIDING
    paper, _ = run_receding(GuardConfig(), 8.0, -0.1)  # the paper's supervisor never stops on it either
    assert paper.sup.k_s is None
