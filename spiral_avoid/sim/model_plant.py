"""The VPC's own model (eqs. 21-23) as a plant, for the demo and for controller property tests.

Vertical speed, heading and yaw rate follow :func:`spiral_avoid.core.vpc_model.vpc_step` exactly;
the vehicle moves at the forward speed ``v`` along its heading (NED, level, no roll or pitch).
The image features are *not* taken from eqs. (24)-(25): the camera computes them from the true
geometry, so the controller still meets a moving intruder it cannot model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from spiral_avoid.core.vpc_model import VPCConfig, vpc_step


@dataclass
class ModelVehicleState:
    """Position and velocity NED (m, m/s), attitude (rad), yaw rate (rad/s)."""

    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    yaw_rate: float = 0.0


class ModelPlant:
    """Integrates eqs. (21)-(23) at the control period and the position at forward speed v."""

    def __init__(self, cfg: VPCConfig, *, position: np.ndarray | None = None, yaw: float = 0.0) -> None:
        self.cfg = cfg
        self.state = ModelVehicleState(position=np.zeros(3) if position is None else np.array(position, float), yaw=yaw)
        self._set_velocity(0.0)

    def hover_thrust(self) -> float:
        """m g, N."""
        return self.cfg.mass_kg * self.cfg.gravity_mps2

    def _set_velocity(self, z_dot: float) -> None:
        v = self.cfg.forward_speed_mps
        s = self.state
        s.velocity = np.array([v * math.cos(s.yaw), v * math.sin(s.yaw), z_dot])

    def step(self, thrust_n: float, yaw_rate_cmd_radps: float, dt: float) -> None:
        """Advance ``dt`` (a multiple of T_s; one step of eqs. 21-23 per T_s)."""
        s = self.state
        n = max(1, round(dt / self.cfg.control_period_s))
        for _ in range(n):
            x = np.array([s.velocity[2], s.yaw, s.yaw_rate, math.pi / 2, 0.0])
            nxt = np.asarray(vpc_step(x, np.array([thrust_n, yaw_rate_cmd_radps]), self.cfg), dtype=float).reshape(-1)
            s.position = s.position + self.cfg.control_period_s * s.velocity
            s.yaw, s.yaw_rate = float(nxt[1]), float(nxt[2])
            self._set_velocity(float(nxt[0]))
