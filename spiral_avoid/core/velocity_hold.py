"""The velocity-holding outer loop: roll and pitch that hold the forward speed ``v`` and no side slip.

The paper's VPC commands only collective thrust ``F`` and yaw rate ``Omega``; roll and pitch come
from a loop that keeps the horizontal velocity (section V.A, an LQRI in the paper). In the
in-process simulator that loop runs inside the plant (:mod:`spiral_avoid.sim.plant`, at the
substep rate, on the true velocity). On a vehicle flown over MAVLink it has to run where the
setpoint is made: a stock autopilot's attitude setpoint (``SET_ATTITUDE_TARGET`` with the attitude
in use, see :mod:`spiral_avoid.mavlink.encoder`) needs a roll and a pitch. This class is that loop,
sampled at the setpoint rate on the autopilot's telemetry, with the plant's law and gains:

* errors in the heading frame (NED velocity rotated by the yaw): ``e_u = v - u``, ``e_w = -w``
  (``u`` forward, ``w`` to the right);
* PI with clamped integrators: ``a_u = kp e_u + ki I_u``, ``a_w = kp e_w + ki I_w``, each ``|I|`` at most
  ``g tan(max_tilt) / ki`` (the integral alone never asks for more than the tilt limit);
* ``pitch = -atan(a_u / g)`` and ``roll = atan(a_w cos(pitch) / g)`` (FRD, ZYX Euler: a nose-down
  pitch accelerates forward), each clamped to ``max_tilt``.

:meth:`VelocityHold.engage` starts it bumplessly: the integrators are set so that the first output
is the attitude the vehicle flies now, as a flight stack does when it hands over to an outer loop.
Units: m/s, rad, s; NED world frame, FRD body frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from spiral_avoid.core.errors import InvalidInputError, ParameterError


@dataclass(frozen=True)
class VelocityHoldConfig:
    """Gains and limits of the loop (defaults: ``params/spiral_avoid.yaml``, ``quadrotor_sim``)."""

    forward_speed_mps: float = 0.1
    velocity_kp_per_s: float = 2.8
    velocity_ki_per_s2: float = 2.4
    max_tilt_rad: float = 0.349065850
    gravity_mps2: float = 9.81

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> VelocityHoldConfig:
        """From a parameter mapping holding the plant's keys of the same names."""
        try:
            return cls(
                forward_speed_mps=float(p["forward_speed_mps"]),
                velocity_kp_per_s=float(p["velocity_kp_per_s"]),
                velocity_ki_per_s2=float(p["velocity_ki_per_s2"]),
                max_tilt_rad=float(p["max_tilt_rad"]),
                gravity_mps2=float(p["gravity_mps2"]),
            )
        except KeyError as exc:
            raise ParameterError(f"velocity hold: missing parameter {exc}") from exc


VELOCITY_HOLD_KEYS = ("velocity_kp_per_s", "velocity_ki_per_s2", "max_tilt_rad")
"""The loop's own parameters (``forward_speed_mps`` and ``gravity_mps2`` are common ``/**`` keys)."""


def _clamp(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


def heading_errors(v_ref: float, vn: float, ve: float, yaw: float) -> tuple[float, float]:
    """``(e_u, e_w)`` m/s: forward speed error ``v_ref - u`` and side slip ``-w`` of the NED velocity
    ``(vn, ve)`` in the heading frame of ``yaw`` (rad). The plant's substep loop inlines the same."""
    c, s = math.cos(yaw), math.sin(yaw)
    return v_ref - (c * vn + s * ve), s * vn - c * ve


def bumpless_integrators(
    errors: tuple[float, float], attitude: tuple[float, float], *, g: float, kp: float, ki: float, limit: float
) -> tuple[float, float]:
    """Integrator values ``(I_u, I_w)`` for which the PI law outputs ``attitude`` = ``(roll, pitch)``
    rad at the heading-frame speed ``errors`` = ``(e_u, e_w)`` m/s; each clamped to ``limit``."""
    (eu, ew), (roll, pitch) = errors, attitude
    ki = max(ki, 1e-9)
    au = -g * math.tan(pitch)
    aw = g * math.tan(roll) / math.cos(pitch)
    return _clamp((au - kp * eu) / ki, limit), _clamp((aw - kp * ew) / ki, limit)


class VelocityHold:
    """Discrete PI velocity hold -> ``(roll, pitch)`` rad; one :meth:`command` per setpoint."""

    def __init__(self, cfg: VelocityHoldConfig) -> None:
        if not (cfg.gravity_mps2 > 0.0 and cfg.max_tilt_rad > 0.0 and cfg.velocity_ki_per_s2 >= 0.0):
            raise ParameterError("velocity hold: gravity and max_tilt must be > 0, ki >= 0")
        self.cfg = cfg
        ki = max(cfg.velocity_ki_per_s2, 1e-9)
        self._int_limit = cfg.gravity_mps2 * math.tan(cfg.max_tilt_rad) / ki
        self._iu = 0.0
        self._iw = 0.0
        self.engaged = False

    def engage(self, vn: float, ve: float, yaw: float, roll: float, pitch: float) -> None:
        """Start from the attitude flown now (bumpless): the next output with the same state is it."""
        _check("engage", vn, ve, yaw, roll, pitch)
        cfg = self.cfg
        tilt = cfg.max_tilt_rad
        self._iu, self._iw = bumpless_integrators(
            heading_errors(self.cfg.forward_speed_mps, vn, ve, yaw), (_clamp(roll, tilt), _clamp(pitch, tilt)),
            g=cfg.gravity_mps2, kp=cfg.velocity_kp_per_s, ki=cfg.velocity_ki_per_s2, limit=self._int_limit,
        )
        self.engaged = True

    def command(self, vn: float, ve: float, yaw: float, dt: float) -> tuple[float, float]:
        """Advance ``dt`` s on the measured NED velocity and yaw; returns ``(roll, pitch)`` rad.

        Not engaged yet: starts from level flight (integrators at zero)."""
        _check("command", vn, ve, yaw, dt)
        if dt < 0.0:
            raise InvalidInputError(f"velocity hold: negative dt {dt!r}")
        cfg = self.cfg
        g, kp, ki, tilt = cfg.gravity_mps2, cfg.velocity_kp_per_s, cfg.velocity_ki_per_s2, cfg.max_tilt_rad
        eu, ew = heading_errors(self.cfg.forward_speed_mps, vn, ve, yaw)
        self._iu = _clamp(self._iu + dt * eu, self._int_limit)
        self._iw = _clamp(self._iw + dt * ew, self._int_limit)
        self.engaged = True
        pitch = _clamp(-math.atan((kp * eu + ki * self._iu) / g), tilt)
        roll = _clamp(math.atan((kp * ew + ki * self._iw) * math.cos(pitch) / g), tilt)
        return roll, pitch

    def reset(self) -> None:
        """Forget the integrators; the next :meth:`engage` (or command) starts afresh."""
        self._iu = self._iw = 0.0
        self.engaged = False


def _check(what: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise InvalidInputError(f"velocity hold {what}: non-finite input {values!r}")
