"""The velocity-holding loop the bridge flies (core/velocity_hold) against the plant's own loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.params import load_params
from spiral_avoid.core.velocity_hold import VelocityHold, VelocityHoldConfig
from spiral_avoid.sim.plant import PlantConfig, QuadrotorPlant

P = load_params()["quadrotor_sim"]
CFG = VelocityHoldConfig.from_params(P)
T_S = 0.025


def plant(*, wind: bool = False, speed: float | None = None, yaw: float = 0.3) -> QuadrotorPlant:
    cfg = PlantConfig.from_params(P).without_disturbances()
    if wind:
        cfg = PlantConfig(**{**cfg.__dict__, "wind_enabled": True, "wind_std_mps": 0.25})
    return QuadrotorPlant(cfg, np.random.default_rng(3), yaw_rad=yaw, speed_mps=speed)


def fly_with_hold(p: QuadrotorPlant, hold: VelocityHold, seconds: float, yaw_rate: float = 0.0) -> list[float]:
    """The graph's arrangement: the loop at the setpoint rate on the plant's velocity, attitude flown."""
    speeds = []
    for _ in range(round(seconds / T_S)):
        s = p.state
        cmd = hold.command(float(s.velocity[0]), float(s.velocity[1]), s.yaw, T_S)
        p.step(p.hover_thrust(), yaw_rate, T_S, attitude_cmd=cmd)
        speeds.append(p.horizontal_speeds()[0])
    return speeds


def test_engage_is_bumpless_at_any_state() -> None:
    hold = VelocityHold(CFG)
    states = [(0.1, 0.0, 0.0, 0.0, 0.0), (0.3, -0.2, 1.0, 0.05, -0.1), (0.0, 0.0, -2.0, -0.2, 0.2)]
    for vn, ve, yaw, roll, pitch in states:
        hold.engage(vn, ve, yaw, roll, pitch)
        assert hold.command(vn, ve, yaw, 0.0) == pytest.approx((roll, pitch), abs=1e-12)


def test_trimmed_start_holds_speed_like_the_plants_own_loop() -> None:
    """Taking over a trimmed plant (engaged on its attitude), the 40 Hz loop holds v within 1 mm/s."""
    p = plant(wind=True)
    s = p.state
    hold = VelocityHold(CFG)
    hold.engage(float(s.velocity[0]), float(s.velocity[1]), s.yaw, s.roll, s.pitch)
    speeds = fly_with_hold(p, hold, 5.0)
    assert max(abs(v - CFG.forward_speed_mps) for v in speeds) < 1e-3
    assert abs(p.horizontal_speeds()[1]) < 1e-3


@pytest.mark.parametrize("start_speed", [0.0, 0.5])
def test_it_brings_the_speed_to_v_and_keeps_the_tilt_limit(start_speed: float) -> None:
    p = plant(speed=start_speed)
    hold = VelocityHold(CFG)
    speeds = fly_with_hold(p, hold, 8.0, yaw_rate=0.1)  # while turning, as in a spiral
    assert abs(speeds[-1] - CFG.forward_speed_mps) < 5e-3
    assert abs(p.horizontal_speeds()[1]) < 5e-3
    assert max(abs(p.state.roll), abs(p.state.pitch)) <= CFG.max_tilt_rad + 1e-9


def test_plant_attitude_command_replaces_its_loop_and_hands_back_without_a_bump() -> None:
    p = plant()
    p.step(p.hover_thrust(), 0.0, 1.0, attitude_cmd=(0.03, -0.05))  # nose down: speeds up, rolled: drifts right
    assert p.horizontal_speeds()[0] > CFG.forward_speed_mps + 0.1
    before = p.state
    p.resume_velocity_loop()
    p.step(p.hover_thrust(), 0.0, T_S)  # the plant's own loop again, starting from the attitude flown
    assert abs(p.state.pitch - before.pitch) < 2e-3 and abs(p.state.roll - before.roll) < 2e-3
    p.step(p.hover_thrust(), 0.0, 10.0)
    assert p.horizontal_speeds()[0] == pytest.approx(CFG.forward_speed_mps, abs=5e-3)


def test_bad_input_is_refused() -> None:
    hold = VelocityHold(CFG)
    with pytest.raises(InvalidInputError):
        hold.command(math.nan, 0.0, 0.0, T_S)
    with pytest.raises(InvalidInputError):
        hold.engage(0.0, 0.0, 0.0, math.inf, 0.0)
    with pytest.raises(InvalidInputError):
        plant().step(6.47, 0.0, T_S, attitude_cmd=(math.nan, 0.0))
