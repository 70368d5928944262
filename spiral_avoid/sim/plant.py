"""Simulated quadrotor: the vehicle of section V.A, not the VPC's model (eqs. 21-23).

A point-mass quadrotor in NED with FRD body axes and ZYX Euler angles (yaw ``psi`` from north
towards east, then pitch, then roll). What it adds to the controller's model:

* a transport delay on the thrust and yaw-rate commands (``thrust_delay_s``,
  ``yaw_rate_cmd_delay_s``), a first-order motor (thrust) lag and a first-order roll/pitch response;
* the yaw-rate lag of eq. (23), ``omega_dot = lag * (Omega - omega)``;
* a forward/lateral velocity loop (PI, the LQRI of section V.A) that holds the forward speed ``v``
  and zero lateral speed in the heading frame by commanding pitch and roll. The VPC's thrust is
  applied as is: ``z_ddot = g - F cos(roll) cos(pitch) / m - drag``, so the thrust really drives
  ``z_dot``;
* the disturbances of Table II from one seeded :class:`numpy.random.Generator`: turbulence ``w_g``
  on the attitude rates, ambient wind ``w_a`` acting through linear drag, actuation noise ``q_c`` on
  ``[F, Omega]``. Each can be switched off.

Turbulence ``turbulence_scale * w_g``, ``w_g ~ N(0, I3)`` rad/s, is a body-rate disturbance at the
input of the rate responses: it adds to the roll and pitch rates directly and to the yaw-rate
command inside the eq. (23) lag (so the reported ``omega`` stays a physical, lag-filtered rate).
The paper leaves the scaling open; 0.1 keeps the 1-sigma yaw disturbance (0.1 rad/s) below the
VPC's 10 deg/s yaw authority, giving a yaw-rate std of about 0.03 rad/s. The velocity loop uses
the true velocity (the paper's Kalman filters are taken as perfect).

Integration: ``substep_rate_hz`` fixed substeps per call of :meth:`QuadrotorPlant.step`;
first-order lags use their exact exponential discretisation, translation uses semi-implicit Euler.
Everything is plain floats: one control period costs a few tens of microseconds.

Noise sampling: ``q_c`` and ``w_g`` are drawn once per :meth:`~QuadrotorPlant.step` (one control
period) and held over it, like a Simulink *Random Number* block with sample time ``T_s``; ``w_a`` is
drawn once per :meth:`~QuadrotorPlant.reset` (once per encounter). Table II's scalars are read as
standard deviations (its units are those of the quantity, not squared; the same reading the project
uses for ``q_s``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError, ParameterError
from spiral_avoid.core.velocity_hold import bumpless_integrators, heading_errors

Vec3 = NDArray[np.float64]


@dataclass(frozen=True)
class PlantConfig:
    """Plant parameters (SI units). Defaults mirror ``params/spiral_avoid.yaml`` (``quadrotor_sim``)."""

    mass_kg: float = 0.66
    gravity_mps2: float = 9.81
    forward_speed_mps: float = 0.1
    control_period_s: float = 0.025
    yaw_rate_lag_per_s: float = 5.89
    substep_rate_hz: float = 400.0
    thrust_delay_s: float = 0.04
    yaw_rate_cmd_delay_s: float = 0.04
    motor_time_constant_s: float = 0.02
    attitude_time_constant_s: float = 0.1
    velocity_kp_per_s: float = 2.8
    velocity_ki_per_s2: float = 2.4
    max_tilt_rad: float = 0.349065850
    horizontal_drag_per_s: float = 0.3
    vertical_drag_per_s: float = 0.15
    max_thrust_n: float = 13.0
    turbulence_enabled: bool = True
    turbulence_scale: float = 0.1
    wind_enabled: bool = True
    wind_std_mps: float = 0.25
    actuation_noise_enabled: bool = True
    actuation_noise_std: tuple[float, float] = (0.02, 0.02)

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> PlantConfig:
        """Build from ``load_params()["quadrotor_sim"]`` (the common ``/**`` keys merged in)."""
        try:
            noise = [float(v) for v in p["actuation_noise_std"]]
            return cls(
                mass_kg=float(p["mass_kg"]),
                gravity_mps2=float(p["gravity_mps2"]),
                forward_speed_mps=float(p["forward_speed_mps"]),
                control_period_s=float(p["control_period_s"]),
                yaw_rate_lag_per_s=float(p["yaw_rate_lag_per_s"]),
                substep_rate_hz=float(p["substep_rate_hz"]),
                thrust_delay_s=float(p["thrust_delay_s"]),
                yaw_rate_cmd_delay_s=float(p["yaw_rate_cmd_delay_s"]),
                motor_time_constant_s=float(p["motor_time_constant_s"]),
                attitude_time_constant_s=float(p["attitude_time_constant_s"]),
                velocity_kp_per_s=float(p["velocity_kp_per_s"]),
                velocity_ki_per_s2=float(p["velocity_ki_per_s2"]),
                max_tilt_rad=float(p["max_tilt_rad"]),
                horizontal_drag_per_s=float(p["horizontal_drag_per_s"]),
                vertical_drag_per_s=float(p["vertical_drag_per_s"]),
                max_thrust_n=float(p["max_thrust_n"]),
                turbulence_enabled=bool(p["turbulence_enabled"]),
                turbulence_scale=float(p["turbulence_scale"]),
                wind_enabled=bool(p["wind_enabled"]),
                wind_std_mps=float(p["wind_std_mps"]),
                actuation_noise_enabled=bool(p["actuation_noise_enabled"]),
                actuation_noise_std=(noise[0], noise[1]),
            )
        except KeyError as exc:
            raise ParameterError(f"quadrotor_sim: missing plant parameter {exc}") from exc

    def without_disturbances(self) -> PlantConfig:
        """The same vehicle with turbulence, wind and actuation noise switched off."""
        return replace(
            self, turbulence_enabled=False, wind_enabled=False, actuation_noise_enabled=False
        )

    @property
    def hover_thrust_n(self) -> float:
        """Level hover thrust ``m g``, N."""
        return self.mass_kg * self.gravity_mps2


@dataclass(frozen=True)
class PlantState:
    """Observable vehicle state: NED position (m) and velocity (m/s), ZYX Euler angles (rad).

    ``yaw`` is wrapped to [-pi, pi) like an autopilot's ATTITUDE message; ``yaw_rate`` is the
    heading rate ``psi_dot`` (rad/s), the ``omega`` of eq. (23).
    """

    position: Vec3
    velocity: Vec3
    roll: float
    pitch: float
    yaw: float
    yaw_rate: float

    @property
    def vertical_speed(self) -> float:
        """``z_dot`` (NED, positive down), m/s."""
        return float(self.velocity[2])


def _lag_factor(time_constant_s: float, h: float) -> float:
    """Exact discrete factor ``1 - exp(-h / tau)`` of a first-order lag (1 when ``tau <= 0``)."""
    return 1.0 if time_constant_s <= 0.0 else 1.0 - math.exp(-h / time_constant_s)


class QuadrotorPlant:
    """The simulated vehicle; call :meth:`step` once per control period with ``[F, Omega]``."""

    def __init__(
        self,
        cfg: PlantConfig,
        rng: np.random.Generator,
        *,
        position_ned: ArrayLike = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        speed_mps: float | None = None,
    ) -> None:
        if cfg.substep_rate_hz * cfg.control_period_s < 1.0 - 1e-9:
            raise ParameterError("quadrotor_sim: substep_rate_hz must be at least 1 / control_period_s")
        self.cfg = cfg
        self.rng = rng
        self._h = 1.0 / cfg.substep_rate_hz
        h = self._h
        self._a_motor = _lag_factor(cfg.motor_time_constant_s, h)
        self._a_att = _lag_factor(cfg.attitude_time_constant_s, h)
        self._a_yaw = _lag_factor(1.0 / cfg.yaw_rate_lag_per_s, h)
        self._n_thrust_delay = round(cfg.thrust_delay_s / h)
        self._n_yaw_delay = round(cfg.yaw_rate_cmd_delay_s / h)
        self._turb = cfg.turbulence_scale if cfg.turbulence_enabled else 0.0
        self._q_f, self._q_w = cfg.actuation_noise_std if cfg.actuation_noise_enabled else (0.0, 0.0)
        self._int_limit = cfg.gravity_mps2 * math.tan(cfg.max_tilt_rad) / max(cfg.velocity_ki_per_s2, 1e-9)
        self.reset(position_ned=position_ned, yaw_rad=yaw_rad, speed_mps=speed_mps)

    def reset(
        self,
        *,
        position_ned: ArrayLike = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        speed_mps: float | None = None,
    ) -> None:
        """Start trimmed in level flight: at ``speed_mps`` (default ``forward_speed_mps``) along
        ``yaw_rad``, ``z_dot = 0``, hover thrust, velocity loop and delay lines in steady state.

        Draws a new ambient wind ``w_a`` from the generator (once per encounter).
        """
        cfg = self.cfg
        p = np.asarray(position_ned, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not math.isfinite(yaw_rad):
            raise InvalidInputError(f"bad initial position {p.tolist()} or yaw {yaw_rad!r}")
        v0 = cfg.forward_speed_mps if speed_mps is None else float(speed_mps)
        if cfg.wind_enabled:
            wn, we, wd = (cfg.wind_std_mps * self.rng.standard_normal(3)).tolist()
        else:
            wn = we = wd = 0.0
        self.wind_ned: tuple[float, float, float] = (wn, we, wd)
        self.time_s = 0.0
        self._pn, self._pe, self._pd = (float(x) for x in p)
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        self._vn, self._ve, self._vd = v0 * c, v0 * s, 0.0
        self._psi = float(yaw_rad)
        self._omega = 0.0
        # Velocity-loop trim: the integrators hold the acceleration that cancels the drag of the
        # air-relative velocity, so a disturbance-free start is an equilibrium.
        kd, ki, g = cfg.horizontal_drag_per_s, cfg.velocity_ki_per_s2, cfg.gravity_mps2
        wu, ww = c * wn + s * we, -s * wn + c * we
        ki_safe = max(ki, 1e-9)
        self._iu = _clamp(kd * (v0 - wu) / ki_safe, self._int_limit)
        self._iw = _clamp(kd * (0.0 - ww) / ki_safe, self._int_limit)
        ax, ay = ki * self._iu, ki * self._iw
        self._theta = _clamp(-math.atan(ax / g), cfg.max_tilt_rad)
        self._phi = _clamp(math.atan(ay * math.cos(self._theta) / g), cfg.max_tilt_rad)
        f0 = self.hover_thrust()
        self._thrust = f0
        self._thrust_line: deque[float] = deque([f0] * self._n_thrust_delay)
        self._yaw_line: deque[float] = deque([0.0] * self._n_yaw_delay)
        self._last_cmd = (f0, 0.0)

    def hover_thrust(self) -> float:
        """Level hover thrust ``m g``, N (``z_ddot = 0`` with no tilt and no vertical drag)."""
        return self.cfg.mass_kg * self.cfg.gravity_mps2

    def step(  # noqa: PLR0915 (the inlined integration loop: speed (sim/plant.py docstring))
        self,
        thrust_n: float,
        yaw_rate_cmd_radps: float,
        dt: float,
        attitude_cmd: tuple[float, float] | None = None,
    ) -> None:
        """Advance ``dt`` (one control period, a whole number of substeps) holding the commands.

        ``thrust_n`` (N) and ``yaw_rate_cmd_radps`` (rad/s) are the VPC's ``[F, Omega]``; actuation
        noise is added, the sum is delayed, the thrust is clamped to ``[0, max_thrust_n]``.
        ``attitude_cmd`` = ``(roll, pitch)`` rad replaces the plant's own velocity loop for this
        step (an autopilot flying an external attitude setpoint: the loop then runs where the
        setpoint is made, :class:`~spiral_avoid.core.velocity_hold.VelocityHold`); each is clamped
        to ``max_tilt_rad`` and the integrators hold. ``None`` (the default): the plant's loop.
        """
        h = self._h
        n = round(dt / h)
        if n < 1 or abs(n * h - dt) > 1e-9 * max(1.0, dt):
            raise InvalidInputError(f"dt={dt!r} s is not a positive multiple of the substep {h:g} s")
        if not (math.isfinite(thrust_n) and math.isfinite(yaw_rate_cmd_radps)):
            raise InvalidInputError(f"non-finite command F={thrust_n!r}, Omega={yaw_rate_cmd_radps!r}")
        external = attitude_cmd is not None
        ph_x = th_x = 0.0
        if attitude_cmd is not None:
            ph_x, th_x = (float(a) for a in attitude_cmd)
            if not (math.isfinite(ph_x) and math.isfinite(th_x)):
                raise InvalidInputError(f"non-finite attitude command {attitude_cmd!r}")
            ph_x, th_x = _clamp(ph_x, self.cfg.max_tilt_rad), _clamp(th_x, self.cfg.max_tilt_rad)
        cfg = self.cfg
        turb = self._turb
        qf, qw = self._q_f, self._q_w
        if turb != 0.0 or qf != 0.0 or qw != 0.0:
            nf, nw, tx, ty, tz = self.rng.standard_normal(5).tolist()
            f_cmd = thrust_n + qf * nf
            w_cmd = yaw_rate_cmd_radps + qw * nw
            tx, ty, tz = turb * tx, turb * ty, turb * tz
        else:
            f_cmd, w_cmd, tx, ty, tz = thrust_n, yaw_rate_cmd_radps, 0.0, 0.0, 0.0
        f_cmd = min(max(f_cmd, 0.0), cfg.max_thrust_n)
        self._last_cmd = (f_cmd, w_cmd)

        cos, sin, atan = math.cos, math.sin, math.atan
        g = cfg.gravity_mps2
        inv_m = 1.0 / cfg.mass_kg
        v_ref = cfg.forward_speed_mps
        kp, ki = cfg.velocity_kp_per_s, cfg.velocity_ki_per_s2
        kd, kdz = cfg.horizontal_drag_per_s, cfg.vertical_drag_per_s
        tilt = cfg.max_tilt_rad
        ilim = self._int_limit
        a_m, a_att, a_yaw = self._a_motor, self._a_att, self._a_yaw
        wn, we, wd = self.wind_ned
        fline, yline = self._thrust_line, self._yaw_line
        thrust_delayed = bool(fline)
        yaw_delayed = bool(yline)
        # Turbulence: a body-rate disturbance at the input of the attitude and yaw-rate responses.
        rate_x, rate_y = h * tx, h * ty
        pn, pe, pd = self._pn, self._pe, self._pd
        vn, ve, vd = self._vn, self._ve, self._vd
        phi, theta, psi, omega = self._phi, self._theta, self._psi, self._omega
        thrust, iu, iw = self._thrust, self._iu, self._iw
        for _ in range(n):
            if thrust_delayed:
                fline.append(f_cmd)
                f_in = fline.popleft()
            else:
                f_in = f_cmd
            if yaw_delayed:
                yline.append(w_cmd)
                w_in = yline.popleft()
            else:
                w_in = w_cmd
            thrust += a_m * (f_in - thrust)
            omega += a_yaw * (w_in + tz - omega)
            psi += h * omega
            c, s = cos(psi), sin(psi)
            if external:
                th_c, ph_c = th_x, ph_x
            else:
                # Velocity loop (PI) in the heading frame -> pitch/roll commands.
                eu = v_ref - (c * vn + s * ve)
                ew = s * vn - c * ve
                # clamps as comparisons: the same values as min(max(x, -l), l), at a third of the cost
                iu += h * eu
                iu = ilim if iu > ilim else (-ilim if iu < -ilim else iu)
                iw += h * ew
                iw = ilim if iw > ilim else (-ilim if iw < -ilim else iw)
                th_c = -atan((kp * eu + ki * iu) / g)
                th_c = tilt if th_c > tilt else (-tilt if th_c < -tilt else th_c)
                ph_c = atan((kp * ew + ki * iw) * cos(th_c) / g)
                ph_c = tilt if ph_c > tilt else (-tilt if ph_c < -tilt else ph_c)
            theta += a_att * (th_c - theta) + rate_y
            phi += a_att * (ph_c - phi) + rate_x
            cph, sph, cth, sth = cos(phi), sin(phi), cos(theta), sin(theta)
            # Body z axis in NED: Rz(psi) [sth cph, -sph, cth cph]; thrust acts along -z_body.
            tm = thrust * inv_m
            bx, by = sth * cph, -sph
            an = -tm * (c * bx - s * by) - kd * (vn - wn)
            ae = -tm * (s * bx + c * by) - kd * (ve - we)
            ad = g - tm * cth * cph - kdz * (vd - wd)
            vn += h * an
            ve += h * ae
            vd += h * ad
            pn += h * vn
            pe += h * ve
            pd += h * vd
        self._pn, self._pe, self._pd = pn, pe, pd
        self._vn, self._ve, self._vd = vn, ve, vd
        self._phi, self._theta, self._psi, self._omega = phi, theta, psi, omega
        self._thrust, self._iu, self._iw = thrust, iu, iw
        self.time_s += n * h

    def resume_velocity_loop(self) -> None:
        """Hand the attitude back to the plant's own velocity loop without a bump: its integrators
        are set so that its next command is the attitude flown now (after external attitude steps)."""
        cfg = self.cfg
        errors = heading_errors(cfg.forward_speed_mps, self._vn, self._ve, self._psi)
        self._iu, self._iw = bumpless_integrators(
            errors, (self._phi, self._theta), g=cfg.gravity_mps2, kp=cfg.velocity_kp_per_s,
            ki=cfg.velocity_ki_per_s2, limit=self._int_limit,
        )

    # Cheap scalar accessors for a 40 Hz loop (``state`` builds arrays).
    @property
    def state(self) -> PlantState:
        """The observable state (fresh arrays)."""
        return PlantState(
            position=np.array([self._pn, self._pe, self._pd]),
            velocity=np.array([self._vn, self._ve, self._vd]),
            roll=self._phi,
            pitch=self._theta,
            yaw=wrap(self._psi),
            yaw_rate=self._omega,
        )

    def navigation(self) -> tuple[float, float, float, float, float, float]:
        """``(north, east, down, z_dot, yaw, yaw_rate)`` (m, m/s, rad wrapped as in :attr:`state`,
        rad/s) as floats: what the closed loop reads every control period, without arrays."""
        return self._pn, self._pe, self._pd, self._vd, wrap(self._psi), self._omega

    @property
    def vertical_speed(self) -> float:
        """``z_dot`` (NED, positive down), m/s."""
        return self._vd

    @property
    def yaw_unwrapped(self) -> float:
        """Heading integrated without wrapping, rad."""
        return self._psi

    @property
    def yaw_rate(self) -> float:
        """``omega``, rad/s."""
        return self._omega

    @property
    def thrust_n(self) -> float:
        """Thrust currently produced by the motors (after delay and lag), N."""
        return self._thrust

    @property
    def last_command(self) -> tuple[float, float]:
        """``(F, Omega)`` of the last step after actuation noise and clamping, before the delay."""
        return self._last_cmd

    def horizontal_speeds(self) -> tuple[float, float]:
        """(forward, lateral) ground speed in the heading frame, m/s."""
        c, s = math.cos(self._psi), math.sin(self._psi)
        return c * self._vn + s * self._ve, -s * self._vn + c * self._ve


def _clamp(x: float, lim: float) -> float:
    return min(max(x, -lim), lim)
