"""The SITL vehicle without ROS: offboard setpoints with attitude, hand-back to its own controller."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spiral_avoid.core.params import load_params
from spiral_avoid.core.supervisor import SupervisorConfig
from spiral_avoid.sim.plant import PlantConfig, QuadrotorPlant
from spiral_avoid.sim.vehicle import SimVehicle, clock_due_after_data

P = load_params()
T_S = 0.025


def vehicle() -> SimVehicle:
    plant = QuadrotorPlant(PlantConfig.from_params(P["quadrotor_sim"]).without_disturbances(), np.random.default_rng(1))
    return SimVehicle(plant, SupervisorConfig.from_params(P["resolution_supervisor"], P["vpc_controller"]))


def test_an_offboard_attitude_setpoint_is_flown_then_the_vehicle_takes_back_without_a_bump() -> None:
    v = vehicle()
    hover = v.plant.hover_thrust()
    for _ in range(40):  # 1 s of a rolled, pitched setpoint
        v.apply_setpoint(hover, 0.0, (0.1, -0.05))
        assert v.step(T_S) == (hover, 0.0)
    s = v.plant.state
    assert s.roll == pytest.approx(0.1, abs=0.01) and s.pitch == pytest.approx(-0.05, abs=0.01)  # tau 0.1 s
    assert v.offboard_steps == 40 and v.own_steps == 0
    before = v.plant.state
    v.apply_setpoint(None, None)  # the autopilot's own controller (HOLD, POSCTL)
    v.step(T_S)
    after = v.plant.state
    assert v.own_steps == 1 and v.attitude is None
    assert abs(after.roll - before.roll) < 5e-3 and abs(after.pitch - before.pitch) < 5e-3


def test_a_setpoint_without_attitude_leaves_roll_and_pitch_to_the_plants_loop() -> None:
    v = vehicle()
    v.apply_setpoint(v.plant.hover_thrust(), 0.0)
    for _ in range(40):
        v.step(T_S)
    s, cfg = v.plant.state, v.plant.cfg
    trim = -math.atan(cfg.horizontal_drag_per_s * cfg.forward_speed_mps / cfg.gravity_mps2)  # against the drag
    assert abs(s.roll) < 1e-6 and s.pitch == pytest.approx(trim, abs=1e-6)
    assert v.plant.horizontal_speeds()[0] == pytest.approx(cfg.forward_speed_mps, abs=1e-6)


@pytest.mark.parametrize(
    ("step_at", "data_out_at", "want", "held"),
    [(10.0, 10.001, 10.010, False), (10.0, 10.008, 10.013, True)],
)
def test_clock_pacing(step_at: float, data_out_at: float, want: float, held: bool) -> None:
    got, was_held = clock_due_after_data(step_at, data_out_at, 0.010)
    assert got == pytest.approx(want) and was_held is held
