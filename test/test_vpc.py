"""Spherical VPC (paper eqs. 21-31): model signs, closed-loop tracking, bounds, wrap, robustness."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

from spiral_avoid.bench import vpc as bench
from spiral_avoid.core import vpc as vpc_module
from spiral_avoid.core.errors import ParameterError
from spiral_avoid.core.params import load_params
from spiral_avoid.core.vpc import DEGENERATE_STATUS, SphericalVPC, VPCResult
from spiral_avoid.core.vpc_model import CONTROL_NAMES, STATE_NAMES, VPCConfig, feature_error, vpc_step

DEG = math.pi / 180.0
X0 = np.array([0.0, 0.0, 0.0, math.pi / 2, 0.0])
SIGMA_REF = 70.0 * DEG

# Closed-loop tolerance: with |Omega| <= 10 deg/s a 120 deg turn takes ~10 s (measured settling to
# 2 deg: 6.4 s for gamma* = 70 deg .. 9.8 s for 120 deg), so from 12 s on both features must stay
# within 0.5 deg of the reference.
SETTLE_S = 12.0
RUN_S = 15.0
TRACK_TOL = 0.5 * DEG
BOUND_TOL = 1e-9


@pytest.fixture(scope="module")
def cfg() -> VPCConfig:
    return VPCConfig.from_params(load_params()["vpc_controller"])


@pytest.fixture(scope="module")
def vpc_shared(cfg: VPCConfig) -> SphericalVPC:
    return SphericalVPC(cfg)


@pytest.fixture
def vpc(vpc_shared: SphericalVPC) -> Iterator[SphericalVPC]:
    vpc_shared.reset()
    yield vpc_shared
    vpc_shared.reset()


def u_bounds(cfg: VPCConfig) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([cfg.thrust_min_n, -cfg.yaw_rate_cmd_max_radps])
    hi = np.array([cfg.thrust_max_n, cfg.yaw_rate_cmd_max_radps])
    return lo, hi


def assert_u_admissible(u: np.ndarray, cfg: VPCConfig) -> None:
    lo, hi = u_bounds(cfg)
    assert u.shape == (2,)
    assert np.all(np.isfinite(u))
    assert np.all(u >= lo) and np.all(u <= hi), u


def assert_state_in_bounds(x: np.ndarray, cfg: VPCConfig) -> None:
    z_dot, psi, omega, sigma, _ = x
    assert abs(z_dot) <= cfg.vertical_speed_max_mps + BOUND_TOL, x
    assert abs(psi) <= cfg.heading_max_rad + BOUND_TOL, x
    assert abs(omega) <= cfg.yaw_rate_max_radps + BOUND_TOL, x
    assert cfg.sigma_min_rad - BOUND_TOL <= sigma <= cfg.sigma_max_rad + BOUND_TOL, x


def wrapped(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def paper_cost_numpy(res: VPCResult, s_ref: tuple[float, float], cfg: VPCConfig) -> float:
    """Eqs. (27)-(28) written out independently of the controller."""
    q, r, p = cfg.q_weights, cfg.r_weights, cfg.p_weights
    total = 0.0
    for k in range(cfg.horizon + 1):
        e = [wrapped(res.predicted_states[k, 3] - s_ref[0]), wrapped(res.predicted_states[k, 4] - s_ref[1])]
        w = p if k == cfg.horizon else q
        total += w[0] * e[0] ** 2 + w[1] * e[1] ** 2
        if k < cfg.horizon:
            u = res.predicted_controls[k]
            total += r[0] * u[0] ** 2 + r[1] * u[1] ** 2
    return total


# -- model -----------------------------------------------------------------------------------------


def test_names_and_order() -> None:
    assert STATE_NAMES == ("z_dot", "psi", "omega", "sigma", "gamma")
    assert CONTROL_NAMES == ("F", "Omega")


def test_descending_increases_sigma(cfg: VPCConfig) -> None:
    hover = cfg.mass_kg * cfg.gravity_mps2
    for gamma in (-2.0, 0.0, 1.0, 3.0):  # sigma = 90 deg: the forward-speed term of eq. (24) vanishes
        down = vpc_step(np.array([0.5, 0.0, 0.0, math.pi / 2, gamma]), np.array([hover, 0.0]), cfg)
        up = vpc_step(np.array([-0.5, 0.0, 0.0, math.pi / 2, gamma]), np.array([hover, 0.0]), cfg)
        assert down[3] > math.pi / 2 > up[3]
    # thrust above hover accelerates upwards (z_dot decreases, NED)
    assert vpc_step(X0, np.array([hover + 0.5, 0.0]), cfg)[0] < 0.0 < vpc_step(X0, np.array([hover - 0.5, 0.0]), cfg)[0]


def test_positive_yaw_rate_decreases_gamma(cfg: VPCConfig) -> None:
    hover = cfg.mass_kg * cfg.gravity_mps2
    x = np.array([0.0, 0.3, 0.0, 1.2, 0.0])  # gamma = 0: the forward-speed term of eq. (25) vanishes
    right = vpc_step(x, np.array([hover, 0.1]), cfg)
    left = vpc_step(x, np.array([hover, -0.1]), cfg)
    assert right[4] < 0.0 < left[4]
    assert right[1] > 0.3 > left[1]  # heading follows Omega (eq. 21)
    assert 0.0 < right[2] < 0.1  # yaw rate lags towards Omega (eq. 23)


def test_vpc_step_same_numbers_for_casadi_and_numpy(cfg: VPCConfig) -> None:
    rng = np.random.default_rng(1)
    xs = np.column_stack(
        [rng.uniform(-1, 1, 20), rng.uniform(-3, 3, 20), rng.uniform(-0.2, 0.2, 20),
         rng.uniform(0.4, 2.7, 20), rng.uniform(-3.1, 3.1, 20)]
    )
    us = np.column_stack([rng.uniform(6, 7, 20), rng.uniform(-0.17, 0.17, 20)])
    batch = vpc_step(xs, us, cfg)
    assert isinstance(batch, np.ndarray) and batch.shape == (20, 5)
    x_sym, u_sym = ca.SX.sym("x", 5), ca.SX.sym("u", 2)
    f = ca.Function("f", [x_sym, u_sym], [vpc_step(x_sym, u_sym, cfg)])
    for i in range(20):
        np.testing.assert_allclose(np.array(f(xs[i], us[i])).ravel(), batch[i], rtol=1e-13, atol=1e-13)
    assert np.all(np.abs(batch[:, 4]) <= math.pi)


def test_feature_error_is_the_short_way() -> None:
    e = feature_error(np.array([170.0 * DEG, 10 * DEG]), np.array([-170.0 * DEG, 350 * DEG]))
    np.testing.assert_allclose(e, [-20.0 * DEG, 20.0 * DEG], atol=1e-12)
    e_dm = feature_error(ca.DM([170.0 * DEG]), ca.DM([-170.0 * DEG]))
    assert float(e_dm) == pytest.approx(-20.0 * DEG, abs=1e-12)


# -- configuration ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("thrust_min_n", 7.0),  # == thrust_max_n
        ("thrust_max_n", 5.0),
        ("sigma_min_rad", 2.8),  # > sigma_max_rad
        ("sigma_max_rad", math.pi),  # the pole
        ("horizon", 0),
        ("q_weights", [1.0, math.nan]),
        ("r_weights", [1.0]),
        ("mass_kg", -1.0),
        ("control_period_s", 0.0),
        ("max_sqp_iterations", 2.5),
    ],
)
def test_bad_config_raises_parameter_error_naming_the_key(key: str, value: Any) -> None:
    p = dict(load_params()["vpc_controller"])
    p[key] = value
    with pytest.raises(ParameterError, match=key):
        SphericalVPC(VPCConfig.from_params(p))


def test_missing_key_and_unknown_solver() -> None:
    p = dict(load_params()["vpc_controller"])
    del p["reference_range_m"]
    with pytest.raises(ParameterError, match="reference_range_m"):
        VPCConfig.from_params(p)
    cfg = VPCConfig.from_params(load_params()["vpc_controller"])
    with pytest.raises(ParameterError, match="solver"):
        SphericalVPC(cfg, solver="acado")


# -- closed loop -----------------------------------------------------------------------------------


@pytest.mark.parametrize("gamma_ref_deg", [70, 80, 90, 100, 110, 120])
def test_closed_loop_converges_within_bounds(vpc: SphericalVPC, cfg: VPCConfig, gamma_ref_deg: int) -> None:
    s_ref = (SIGMA_REF, gamma_ref_deg * DEG)
    x = X0.copy()
    steps = round(RUN_S / cfg.control_period_s)
    for k in range(steps):
        res = vpc.step(x, s_ref)
        assert not res.fallback, res.reason
        assert_u_admissible(res.u, cfg)
        np.testing.assert_array_equal(res.u, res.predicted_controls[0])
        x = vpc_step(x, res.u, cfg)
        assert_state_in_bounds(x, cfg)
        if (k + 1) * cfg.control_period_s >= SETTLE_S:
            assert abs(x[3] - s_ref[0]) < TRACK_TOL, (k, np.degrees(x[3:]))
            assert abs(wrapped(x[4] - s_ref[1])) < TRACK_TOL, (k, np.degrees(x[3:]))
    # at the end the optimal cost is only the R u'u floor (hover thrust), i.e. the features are on s*
    floor = cfg.horizon * cfg.r_weights[0] * (cfg.mass_kg * cfg.gravity_mps2) ** 2
    assert res.cost < 1.05 * floor + 1e-9


def test_takes_the_short_way_round_the_wrap(vpc: SphericalVPC, cfg: VPCConfig) -> None:
    s_ref = (SIGMA_REF, -170.0 * DEG)
    x = np.array([0.0, 0.0, 0.0, SIGMA_REF, 170.0 * DEG])
    res = vpc.step(x, s_ref)
    assert not res.fallback
    assert res.u[1] < 0.0  # Omega < 0 increases gamma (eq. 25): through +pi, 20 deg, not 340 deg
    gam = np.unwrap(res.predicted_states[:, 4])
    assert np.all(np.diff(gam) > 0.0)
    # the cost sees a 20 deg error, not 340 deg
    n_terms = cfg.horizon * cfg.q_weights[1] + cfg.p_weights[1]
    r_term = cfg.horizon * (cfg.r_weights[0] * cfg.thrust_max_n**2 + cfg.r_weights[1] * cfg.yaw_rate_cmd_max_radps**2)
    assert res.cost <= n_terms * (20.0 * DEG) ** 2 + r_term
    assert res.cost < 0.01 * n_terms * (340.0 * DEG) ** 2
    for _ in range(round(6.0 / cfg.control_period_s)):
        res = vpc.step(x, s_ref)
        x = vpc_step(x, res.u, cfg)
        assert abs(x[4]) > 160.0 * DEG  # never swings back through gamma = 0
    assert abs(wrapped(x[4] - s_ref[1])) < TRACK_TOL


def test_reported_cost_is_the_paper_cost_of_the_plan(vpc: SphericalVPC, cfg: VPCConfig) -> None:
    s_ref = (SIGMA_REF, 110.0 * DEG)
    x = X0.copy()
    checked = 0
    for k in range(120):
        res = vpc.step(x, s_ref)
        if k % 20 == 0:
            assert res.predicted_states.shape == (cfg.horizon + 1, 5)
            assert res.predicted_controls.shape == (cfg.horizon, 2)
            np.testing.assert_allclose(res.predicted_states[0], x, atol=1e-15)
            for j in range(cfg.horizon):  # the plan is a roll-out of the model
                np.testing.assert_allclose(
                    res.predicted_states[j + 1], vpc_step(res.predicted_states[j], res.predicted_controls[j], cfg),
                    rtol=1e-10, atol=1e-12,
                )
            assert res.cost == pytest.approx(paper_cost_numpy(res, s_ref, cfg), rel=1e-10, abs=1e-14)
            checked += 1
        x = vpc_step(x, res.u, cfg)
    assert checked == 6


def test_cost_matches_ipopt_reference(vpc: SphericalVPC, cfg: VPCConfig) -> None:
    ref = SphericalVPC(cfg, solver="ipopt")
    states = [X0, np.array([-0.3, -0.6, -0.17, 1.3, 0.7]), np.array([0.02, 0.1, 0.05, SIGMA_REF, 2.05])]
    for x in states:
        a = vpc.step(x, (SIGMA_REF, 120.0 * DEG))
        b = ref.step(x, (SIGMA_REF, 120.0 * DEG))
        assert a.stats.success and b.stats.success
        assert a.cost == pytest.approx(b.cost, rel=1e-3)
        np.testing.assert_allclose(a.u, b.u, atol=1e-3)


def test_compiled_and_interpreted_paths_agree(vpc: SphericalVPC, cfg: VPCConfig) -> None:
    plain = SphericalVPC(cfg, jit=False)
    assert not plain.jit
    x = X0.copy()
    for _ in range(40):
        a = vpc.step(x, (SIGMA_REF, 90.0 * DEG))
        b = plain.step(x, (SIGMA_REF, 90.0 * DEG))
        np.testing.assert_allclose(a.u, b.u, rtol=1e-9, atol=1e-9)
        assert a.cost == pytest.approx(b.cost, rel=1e-9)
        x = vpc_step(x, a.u, cfg)


def test_state_outside_bounds_stays_solvable_and_recovers(vpc: SphericalVPC, cfg: VPCConfig) -> None:
    # descending at 1.5 m/s (bound 1 m/s): the plan brakes at full thrust and the loop returns inside
    x = np.array([1.5, 0.0, 0.0, math.pi / 2, 0.3])
    s_ref = (SIGMA_REF, 0.3)
    res = vpc.step(x, s_ref)
    assert not res.fallback, res.reason
    assert res.u[0] == cfg.thrust_max_n
    assert res.cost == pytest.approx(paper_cost_numpy(res, s_ref, cfg), rel=1e-10)  # no slack penalty in J_s*
    inside = False
    for _ in range(200):
        res = vpc.step(x, s_ref)
        assert not res.fallback, res.reason
        assert_u_admissible(res.u, cfg)
        x_next = vpc_step(x, res.u, cfg)
        assert x_next[0] < x[0] or abs(x_next[0]) <= cfg.vertical_speed_max_mps + BOUND_TOL
        inside = inside or abs(x_next[0]) <= cfg.vertical_speed_max_mps
        if inside:
            assert abs(x_next[0]) <= cfg.vertical_speed_max_mps + BOUND_TOL
        x = x_next
    assert inside


def test_reset_repeats_a_run_bit_for_bit(cfg: VPCConfig) -> None:
    """A reset controller repeats a fresh controller's run exactly (what a reproducible Monte Carlo
    campaign needs): the warm start and qpOASES's hot-start working set are both forgotten. The run
    starts with the yaw rate above its bound (soft constraint active), where a stale working set
    does change the last bits of the solution."""

    def run(v: SphericalVPC, seed: int, steps: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        x = np.array([-0.5, 0.0, 0.2, 1.55, -0.05])
        us = []
        for _ in range(steps):
            res = v.step(x, (55.0 * DEG, -90.0 * DEG))
            us.append(res.u)
            x = vpc_step(x, res.u, cfg) + rng.normal(0.0, [0.01, 0.002, 0.02, 0.01, 0.01])
        return np.array(us)

    reference = run(SphericalVPC(cfg), seed=7, steps=100)
    used = SphericalVPC(cfg)
    run(used, seed=0, steps=300)
    used.reset()
    np.testing.assert_array_equal(run(used, seed=7, steps=100), reference)


# -- robustness ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x", "s_ref"),
    [
        ([math.nan, 0.0, 0.0, 1.5, 0.0], (1.2, 0.5)),
        ([0.0, 0.0, math.inf, 1.5, 0.0], (1.2, 0.5)),
        ([0.0, 0.0, 0.0, 1.5, 0.0], (math.nan, 0.5)),
        ([0.0, 0.0, 0.0, 1.5, 0.0], (1.2, -math.inf)),
        ([0.0, 0.0, 0.0], (1.2, 0.5)),
        ([0.0, 0.0, 0.0, 1.5, 0.0], "north"),
        ([0.0, 0.0, 0.0, 0.0, 0.0], (1.2, 0.5)),  # sigma at the pole: eq. (25) is singular
    ],
)
def test_bad_input_gives_bounded_fallback(vpc: SphericalVPC, cfg: VPCConfig, x: Any, s_ref: Any) -> None:
    res = vpc.step(x, s_ref)
    assert res.fallback
    assert res.reason
    assert not res.stats.success
    assert_u_admissible(res.u, cfg)
    assert math.isnan(res.cost)
    np.testing.assert_allclose(res.u, [cfg.mass_kg * cfg.gravity_mps2, 0.0])  # no plan yet: hover
    good = vpc.step(X0, (SIGMA_REF, 1.0))  # and it recovers at once
    assert not good.fallback and good.reason == ""


def test_fallback_replays_the_previous_plan(vpc: SphericalVPC, cfg: VPCConfig) -> None:
    good = vpc.step(X0, (SIGMA_REF, 100.0 * DEG))
    first = vpc.step([0.0, 0.0, 0.0, math.nan, 0.0], (SIGMA_REF, 100.0 * DEG))
    second = vpc.step([0.0, 0.0, 0.0, math.nan, 0.0], (SIGMA_REF, 100.0 * DEG))
    assert first.fallback and second.fallback
    np.testing.assert_array_equal(first.u, good.predicted_controls[1])
    np.testing.assert_array_equal(second.u, good.predicted_controls[2])
    for _ in range(cfg.horizon):  # the plan runs out: hover
        last = vpc.step([math.nan] * 5, (SIGMA_REF, 0.0))
        assert_u_admissible(last.u, cfg)
    np.testing.assert_allclose(last.u, [cfg.mass_kg * cfg.gravity_mps2, 0.0])


class _BrokenSolver:
    """Stands in for the bound solver to inject the run-time failures a real solver can produce."""

    def __init__(self, real: Any, mode: str) -> None:
        self.real, self.mode = real, mode
        self.inputs, self.outputs, self.buffer = real.inputs, real.outputs, real.buffer

    def __call__(self) -> int:
        if self.mode == "raises":
            raise RuntimeError("qpOASES exploded")
        ret = self.real()
        if self.mode == "nan":
            self.outputs["x"][3] = math.nan
        return 1 if self.mode == "error_code" else ret


@pytest.mark.parametrize("mode", ["raises", "error_code", "nan"])
def test_solver_failure_gives_bounded_fallback(vpc: SphericalVPC, cfg: VPCConfig, mode: str) -> None:
    good = vpc.step(X0, (SIGMA_REF, 100.0 * DEG))
    real = vpc._sol
    vpc._sol = _BrokenSolver(real, mode)
    try:
        res = vpc.step(X0, (SIGMA_REF, 100.0 * DEG))
    finally:
        vpc._sol = real
    assert res.fallback and res.reason and math.isnan(res.cost)
    assert_u_admissible(res.u, cfg)
    np.testing.assert_array_equal(res.u, good.predicted_controls[1])
    again = vpc.step(X0, (SIGMA_REF, 100.0 * DEG))
    assert not again.fallback
    assert again.cost == pytest.approx(good.cost, rel=1e-9)  # cold restart after the failure


def test_construction_and_steps_print_nothing(cfg: VPCConfig, capfd: pytest.CaptureFixture[str]) -> None:
    v = SphericalVPC(cfg)
    v.step(X0, (SIGMA_REF, 1.0))
    v.step([math.nan] * 5, (SIGMA_REF, 1.0))
    v.step([0.0, 0.0, 0.0, 0.0, 0.0], (SIGMA_REF, 1.0))  # failing evaluation (pole)
    SphericalVPC(cfg, solver="ipopt").step(X0, (SIGMA_REF, 1.0))
    out, _ = capfd.readouterr()
    assert out == ""  # qpOASES's banner would break the benchmark's --json and the nodes' stdout


def test_bench_json_is_one_object(capfd: pytest.CaptureFixture[str]) -> None:
    rc = bench.main(["--steps", "30", "--json"])
    out, _ = capfd.readouterr()
    data = json.loads(out)
    assert rc in (0, 1) and rc == (0 if data["pass"] else 1)
    assert data["steps"] == 30
    for solver in ("vpc", "ipopt"):
        assert data[solver]["median_ms"] > 0.0 and data[solver]["p99_ms"] >= data[solver]["median_ms"]
    assert 0.0 <= data["cost_rel_diff_max"] < 1e-3
    paced = data["vpc_paced"]  # the same loop at T_s: a reset controller solves the very same problems
    assert paced["same_commands"] is True
    assert paced["converged"] == data["vpc"]["converged"]
    assert paced["p99_ms"] >= paced["median_ms"] > 0.0 and paced["period_s"] == 0.025


def test_paced_loop_sleeps_to_each_period_and_tells_other_commands_apart(
    cfg: VPCConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    v = SphericalVPC(cfg)
    refs = [(SIGMA_REF, 1.0)] * 4
    expected = []
    x = X0.copy()
    for s_ref in refs:
        r = v.step(x, s_ref)
        expected.append(r.u)
        x = vpc_step(x, r.u, cfg)
    sleeps: list[float] = []
    real_sleep = bench.time.sleep
    monkeypatch.setattr(bench.time, "sleep", lambda s: (sleeps.append(s), real_sleep(s)))
    times, _, converged, same = bench.paced(v, cfg, refs, X0, expected)
    assert same and converged == 4 and len(times) == 4
    assert len(sleeps) == 4 and all(0.0 <= s <= cfg.control_period_s + 1e-3 for s in sleeps)
    assert sum(sleeps) > 2 * cfg.control_period_s  # it paced (each step takes far less than a period)
    _, _, _, same = bench.paced(v, cfg, refs, X0, [expected[0], expected[1] + 1e-3, *expected[2:]])
    assert same is False


# -- degenerate solves and solver output -----------------------------------------------------------


def fresh_step(cfg: VPCConfig, x: Any, s_ref: tuple[float, float]) -> VPCResult:
    return SphericalVPC(cfg).step(x, s_ref)


@pytest.mark.parametrize(
    ("x", "what"),
    [
        ([0.0, 0.0, 1e6, 1.5, 0.3], "|omega|"),  # the yaw rate a forged setpoint made the vehicle fly
        ([0.0, 0.0, 3.4e38, 1.5, 0.3], "|omega|"),
        ([0.0, 0.0, -100.0, 1.5, 0.3], "|omega|"),
        ([1e6, 0.0, 0.0, 1.5, 0.3], "|z_dot|"),
        ([-12.0, 0.0, 0.0, 1.5, 0.3], "|z_dot|"),
        ([0.0, 1e6, 0.0, 1.5, 0.3], "|psi|"),
    ],
)
def test_state_outside_the_envelope_is_a_degenerate_fallback(
    vpc: SphericalVPC, cfg: VPCConfig, x: list[float], what: str
) -> None:
    """Such states used to "solve" (status Solve_Succeeded, a 8.5e5 slack on the yaw-rate bound) and left
    qpOASES's working set broken for the steps after."""
    s_ref = (SIGMA_REF, 0.3)
    good = vpc.step(X0, s_ref)
    res = vpc.step(x, s_ref)
    assert res.fallback and res.stats.status == DEGENERATE_STATUS and not res.stats.success
    assert "envelope" in res.reason and what in res.reason
    assert math.isnan(res.cost)
    assert_u_admissible(res.u, cfg)
    np.testing.assert_array_equal(res.u, good.predicted_controls[1])  # the previous plan, as any fallback
    # the solver never saw it: the next step is exactly what it would have been without it
    vpc.reset()
    a = vpc.step(X0, s_ref)
    vpc.step(x, s_ref)
    b = vpc.step(X0, s_ref)
    fresh = SphericalVPC(cfg)
    fa, fb = fresh.step(X0, s_ref), fresh.step(X0, s_ref)
    np.testing.assert_array_equal(a.u, fa.u)
    np.testing.assert_array_equal(b.u, fb.u)
    assert b.cost == fb.cost


@pytest.mark.parametrize(
    ("sigma", "start"),
    [(1.5, 1.5), (-0.5, -0.5), (3.5, 3.5),  # off a pole: the roll-out is the model's, from the state itself
     (0.0, vpc_module.POLE_TOLERANCE), (math.pi, math.pi - vpc_module.POLE_TOLERANCE)],  # at one: just off it
)
def test_fallback_prediction_is_the_model_roll_out_of_its_controls(
    vpc: SphericalVPC, cfg: VPCConfig, sigma: float, start: float
) -> None:
    x = np.array([1e3, 0.0, 0.0, sigma, 0.3])  # |z_dot| outside the envelope (or sigma at a pole): a fallback
    res = vpc.step(x, (SIGMA_REF, 0.3))
    assert res.fallback
    states, controls = res.predicted_states, res.predicted_controls
    np.testing.assert_array_equal(states[0], x)  # row 0: the state as given
    first = x.copy()
    first[3] = start
    np.testing.assert_array_equal(states[1], vpc_step(first, controls[0], cfg))
    for k in range(1, cfg.horizon):
        np.testing.assert_array_equal(states[k + 1], vpc_step(states[k], controls[k], cfg))
    assert np.all(np.isfinite(states))


def test_edge_of_the_envelope_is_solved(vpc: SphericalVPC, cfg: VPCConfig) -> None:
    x = [9.9 * cfg.vertical_speed_max_mps, 0.0, -9.9 * cfg.yaw_rate_max_radps, 1.5, 0.3]
    res = vpc.step(x, (SIGMA_REF, 0.3))
    assert not res.fallback, res.reason
    assert res.u[0] == cfg.thrust_max_n  # descending fast: full thrust


class _DegenerateSolver(_BrokenSolver):
    """A solver that reports success with a huge slack on the yaw-rate bound."""

    def __call__(self) -> int:
        ret = self.real()
        self.outputs["x"][-2] = 5e5
        return ret


class _BrokenPrediction:
    """Stands in for the bound prediction to give a cost no admissible plan has."""

    def __init__(self, real: Any, cost: float) -> None:
        self.real, self.cost = real, cost
        self.inputs, self.outputs = real.inputs, real.outputs

    def __call__(self) -> int:
        ret = self.real()
        self.outputs["J"][0] = self.cost
        return ret


@pytest.mark.parametrize("how", ["slack", "cost_above_worst_plan", "cost_below_current_error"])
def test_degenerate_solution_is_a_fallback_and_the_solver_is_rebuilt(
    vpc: SphericalVPC, cfg: VPCConfig, how: str
) -> None:
    s_ref = (SIGMA_REF, 100.0 * DEG)
    good = vpc.step(X0, s_ref)
    real_sol, real_pred = vpc._sol, vpc._pred
    if how == "slack":
        vpc._sol = _DegenerateSolver(real_sol, "slack")
    else:
        vpc._pred = _BrokenPrediction(real_pred, 1e9 if how == "cost_above_worst_plan" else 1e-9)
    try:
        res = vpc.step(X0, s_ref)
    finally:
        vpc._pred = real_pred
        if vpc._sol.__class__ is _DegenerateSolver:
            vpc._sol = real_sol
    assert res.fallback and res.stats.status == DEGENERATE_STATUS, res.reason
    assert res.reason.startswith("degenerate: ") and ("slack" in res.reason or "J_s*" in res.reason)
    assert math.isnan(res.cost)
    np.testing.assert_array_equal(res.u, good.predicted_controls[1])
    # a fresh solver instance and a cold start: the next step is a fresh controller's first one, bit for bit
    again = vpc.step(X0, s_ref)
    first = fresh_step(cfg, X0, s_ref)
    assert not again.fallback
    np.testing.assert_array_equal(again.u, first.u)
    assert again.cost == first.cost


def test_a_normal_closed_loop_is_never_called_degenerate(vpc: SphericalVPC, cfg: VPCConfig) -> None:
    rng = np.random.default_rng(11)
    x = np.array([0.8, 0.0, 0.15, 1.2, -2.5])
    for k in range(300):
        res = vpc.step(x, (SIGMA_REF, -1.0 if k < 150 else 2.5))
        assert res.stats.status != DEGENERATE_STATUS, res.reason
        x = vpc_step(x, res.u, cfg) + rng.normal(0.0, [0.02, 0.002, 0.02, 0.01, 0.01])


def test_solver_output_of_a_failing_solve_never_reaches_stdout(
    cfg: VPCConfig, capfd: pytest.CaptureFixture[str]
) -> None:
    """With the envelope test out of the way, a 3.4e38 rad/s yaw rate reaches qpOASES, which prints its
    error traces (through CasADi and sys.stdout): they are counted, kept away from file descriptor 1."""
    v = SphericalVPC(cfg)
    v._envelope = (math.inf, math.inf, math.inf)
    for x in ([0.0, 0.0, 3.4e38, 1.0, 0.0], [1e6, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0]):
        v.step(x, (1.2, 0.5))
    out, _ = capfd.readouterr()
    assert out == ""
    assert v.solver_messages >= 3 and "ERROR" in v.last_solver_message


def test_a_process_full_of_degenerate_solves_prints_nothing() -> None:
    """The same at the process level (C stdio buffers included, flushed at exit)."""
    code = (
        "import math\n"
        "from spiral_avoid.core.params import load_params\n"
        "from spiral_avoid.core.vpc import SphericalVPC\n"
        "from spiral_avoid.core.vpc_model import VPCConfig\n"
        "cfg = VPCConfig.from_params(load_params()['vpc_controller'])\n"
        "v = SphericalVPC(cfg)\n"
        "for x in ([0, 0, 1e6, 1.0, 0], [0, 0, 3.4e38, 1.0, 0], [1e6, 0, 0, 1.0, 0], [0, 1e6, 0, 1.0, 0]):\n"
        "    assert v.step(x, (1.2, 0.5)).fallback\n"
        "v._envelope = (math.inf,) * 3\n"
        "for x in ([0, 0, 3.4e38, 1.0, 0], [1e6, 0, 0, 1.0, 0], [0, 0, 0, 1.0, 0]):\n"
        "    v.step(x, (1.2, 0.5))\n"
        "v.reset()\n"
        "SphericalVPC(cfg, solver='ipopt').step([0, 0, 1e6, 1.0, 0], (1.2, 0.5))\n"
        "assert v.solver_messages > 0\n"
    )
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, timeout=120)
    assert r.returncode == 0, r.stderr.decode(errors="replace")[-2000:]
    assert r.stdout == b""


def test_other_threads_print_while_a_solver_runs(capsys: pytest.CaptureFixture[str]) -> None:
    with vpc_module._quiet_stdout() as dropped:
        print("from the solver's thread")
        t = threading.Thread(target=print, args=("from another thread",))
        t.start()
        t.join()
        with vpc_module._quiet_stdout():  # nested, as construction builds a solver inside its own guard
            print("nested")
        print("after the nested one")
    print("after")
    out, _ = capsys.readouterr()
    assert out == "from another thread\nafter\n"
    assert "".join(dropped) == "from the solver's thread\nnested\nafter the nested one\n"
