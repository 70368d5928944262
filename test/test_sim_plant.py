"""Simulated quadrotor: velocity loop, vertical dynamics, delays, yaw-rate lag, disturbances."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.sim.plant import PlantConfig, QuadrotorPlant

TS = 0.025
CLEAN = PlantConfig().without_disturbances()


def run(plant: QuadrotorPlant, seconds: float, thrust: float | None = None, omega: float = 0.0) -> None:
    f = plant.hover_thrust() if thrust is None else thrust
    for _ in range(round(seconds / TS)):
        plant.step(f, omega, TS)


def trajectory(cfg: PlantConfig, seed: int, steps: int = 400) -> np.ndarray:
    p = QuadrotorPlant(cfg, np.random.default_rng(seed))
    rows = []
    for k in range(steps):
        p.step(6.5 + 0.2 * math.sin(0.1 * k), 0.05 * math.cos(0.05 * k), TS)
        s = p.state
        rows.append([*s.position, *s.velocity, s.roll, s.pitch, s.yaw, s.yaw_rate])
    return np.array(rows)


def test_from_params_and_hover_thrust(params: dict[str, dict[str, Any]]) -> None:
    cfg = PlantConfig.from_params(params["quadrotor_sim"])
    assert cfg.mass_kg == params["quadrotor_sim"]["mass_kg"]
    assert cfg.yaw_rate_lag_per_s == pytest.approx(5.89)
    plant = QuadrotorPlant(cfg, np.random.default_rng(0))
    assert 6.0 < plant.hover_thrust() < 7.0  # inside the VPC's thrust bounds
    assert plant.hover_thrust() == pytest.approx(cfg.mass_kg * cfg.gravity_mps2)


def test_velocity_loop_reaches_forward_speed_from_rest() -> None:
    plant = QuadrotorPlant(CLEAN, np.random.default_rng(0), yaw_rad=0.7, speed_mps=0.0)
    run(plant, 1.0)
    fwd, _ = plant.horizontal_speeds()
    assert fwd > 0.05  # accelerating along the heading
    run(plant, 14.0)
    fwd, lat = plant.horizontal_speeds()
    assert fwd == pytest.approx(CLEAN.forward_speed_mps, abs=1e-4)
    assert abs(lat) < 1e-6
    v = plant.state.velocity
    assert math.atan2(v[1], v[0]) == pytest.approx(0.7, abs=1e-4)  # flying along the heading


def test_velocity_loop_follows_a_heading_change() -> None:
    plant = QuadrotorPlant(CLEAN, np.random.default_rng(0))
    run(plant, 5.0, omega=0.1)  # turn ~0.5 rad
    run(plant, 15.0)
    fwd, lat = plant.horizontal_speeds()
    assert fwd == pytest.approx(0.1, abs=1e-3)
    assert abs(lat) < 1e-3
    v = plant.state.velocity
    assert math.atan2(v[1], v[0]) == pytest.approx(plant.state.yaw, abs=1e-2)


def test_integral_action_rejects_wind() -> None:
    windy = replace(CLEAN, wind_enabled=True, wind_std_mps=0.5)
    plant = QuadrotorPlant(windy, np.random.default_rng(5), speed_mps=0.0)
    assert min(abs(w) for w in plant.wind_ned[:2]) > 0.1  # a real crosswind for this seed
    run(plant, 20.0)
    fwd, lat = plant.horizontal_speeds()
    assert fwd == pytest.approx(0.1, abs=1e-4)
    assert abs(lat) < 1e-4
    assert abs(plant.state.roll) > 1e-3  # leaning into the wind
    # Without the integrator the same wind leaves a steady drag-induced speed error.
    no_i = QuadrotorPlant(replace(windy, velocity_ki_per_s2=0.0), np.random.default_rng(5))
    run(no_i, 20.0)
    fwd, lat = no_i.horizontal_speeds()
    assert abs(fwd - 0.1) + abs(lat) > 0.01


def test_hover_thrust_holds_altitude() -> None:
    plant = QuadrotorPlant(CLEAN, np.random.default_rng(0), position_ned=(0.0, 0.0, -10.0))
    run(plant, 20.0)
    assert abs(plant.vertical_speed) < 1e-3
    assert plant.state.position[2] == pytest.approx(-10.0, abs=0.02)


def test_thrust_above_hover_climbs_and_below_descends() -> None:
    m, g = CLEAN.mass_kg, CLEAN.gravity_mps2
    up = QuadrotorPlant(CLEAN, np.random.default_rng(0))
    run(up, 1.0, thrust=7.0)
    accel = 7.0 / m - g  # eq. (22): z_ddot = g - F/m
    # slower than the drag-, delay- and lag-free model, but not by much
    assert -accel < up.vertical_speed < -0.8 * accel
    down = QuadrotorPlant(CLEAN, np.random.default_rng(0))
    run(down, 1.0, thrust=6.0)
    assert 0.8 * (g - 6.0 / m) < down.vertical_speed < g - 6.0 / m


def test_thrust_transport_delay() -> None:
    plant = QuadrotorPlant(CLEAN, np.random.default_rng(0))
    hover = QuadrotorPlant(CLEAN, np.random.default_rng(0))
    plant.step(7.0, 0.0, TS)  # 25 ms < 40 ms delay: nothing yet
    hover.step(hover.hover_thrust(), 0.0, TS)
    assert plant.vertical_speed == hover.vertical_speed
    plant.step(7.0, 0.0, TS)
    plant.step(7.0, 0.0, TS)
    assert plant.vertical_speed < -1e-3
    no_delay = QuadrotorPlant(replace(CLEAN, thrust_delay_s=0.0), np.random.default_rng(0))
    no_delay.step(7.0, 0.0, TS)
    assert no_delay.vertical_speed < -1e-3


def test_yaw_rate_lag_is_eq_23_after_the_delay() -> None:
    lag, delay, cmd = CLEAN.yaw_rate_lag_per_s, CLEAN.yaw_rate_cmd_delay_s, 0.1
    plant = QuadrotorPlant(CLEAN, np.random.default_rng(0))
    for k in range(1, 81):
        plant.step(plant.hover_thrust(), cmd, TS)
        t = k * TS
        expected = 0.0 if t <= delay else cmd * (1.0 - math.exp(-lag * (t - delay)))
        assert plant.yaw_rate == pytest.approx(expected, abs=1e-9)
    # 63 % of the command one time constant (1/5.89 s) after the delay
    t = 80 * TS
    psi_expected = cmd * (t - delay) - cmd / lag * (1.0 - math.exp(-lag * (t - delay)))
    assert plant.yaw_unwrapped == pytest.approx(psi_expected, abs=1e-3)
    assert plant.state.yaw > 0.0  # positive yaw rate turns right (north -> east)


def test_same_seed_is_bit_identical_different_seed_differs() -> None:
    cfg = PlantConfig()
    a, b, c = trajectory(cfg, 11), trajectory(cfg, 11), trajectory(cfg, 12)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    # with everything off, the seed is irrelevant
    assert np.array_equal(trajectory(CLEAN, 1), trajectory(CLEAN, 2))


def test_disturbed_vehicle_stays_controllable() -> None:
    plant = QuadrotorPlant(PlantConfig(), np.random.default_rng(3))
    fwd, lat, omega, tilt = [], [], [], []
    for _ in range(round(60.0 / TS)):
        plant.step(plant.hover_thrust(), 0.0, TS)
        u, w = plant.horizontal_speeds()
        fwd.append(u)
        lat.append(w)
        omega.append(plant.yaw_rate)
        tilt.append(max(abs(plant.state.roll), abs(plant.state.pitch)))
    assert np.mean(fwd) == pytest.approx(0.1, abs=0.005)
    assert abs(np.mean(lat)) < 0.005
    assert 0.003 < np.std(fwd) < 0.03  # turbulence is felt ...
    assert max(tilt) < 0.1  # ... but the attitude stays small
    assert 0.01 < np.std(omega) < 0.05  # well inside the 0.175 rad/s yaw-rate bound


def test_actuation_noise_std_and_wind_per_reset() -> None:
    cfg = replace(CLEAN, actuation_noise_enabled=True)
    plant = QuadrotorPlant(cfg, np.random.default_rng(9))
    err = []
    for _ in range(4000):
        plant.step(6.5, 0.05, TS)
        f, w = plant.last_command
        err.append((f - 6.5, w - 0.05))
    std = np.std(np.array(err), axis=0)
    assert std == pytest.approx([0.02, 0.02], rel=0.06)
    windy = replace(CLEAN, wind_enabled=True)
    plant = QuadrotorPlant(windy, np.random.default_rng(4))
    w0 = plant.wind_ned
    run(plant, 1.0)
    assert plant.wind_ned == w0  # constant during an encounter
    winds = []
    for _ in range(3000):
        plant.reset()
        winds.append(plant.wind_ned)
    assert np.std(np.array(winds), axis=0) == pytest.approx([0.25] * 3, rel=0.06)


def test_bad_inputs_raise() -> None:
    plant = QuadrotorPlant(CLEAN, np.random.default_rng(0))
    with pytest.raises(InvalidInputError):
        plant.step(6.5, 0.0, 0.0251)
    with pytest.raises(InvalidInputError):
        plant.step(float("nan"), 0.0, TS)
    with pytest.raises(InvalidInputError):
        plant.reset(position_ned=(0.0, float("inf"), 0.0))
    plant.step(6.5, 0.0, 2 * TS)  # any whole number of substeps is fine
    assert plant.time_s == pytest.approx(2 * TS)
