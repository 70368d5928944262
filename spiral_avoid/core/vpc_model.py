"""Prediction model of the spherical visual predictive controller (paper eqs. 21-25).

State ``x = [z_dot, psi, omega, sigma, gamma]``: vertical speed (m/s, NED so positive is
descending), heading (rad), yaw rate (rad/s), colatitude (rad, from +z down) and azimuth (rad,
from +x towards +y) of the tracked object. Control ``u = [F, Omega]``: collective thrust (N) and
yaw-rate command (rad/s).

Signs (FRD body, NED world; checked by the tests): ``z_dot > 0`` (descending) increases ``sigma``
(eq. 24) and ``Omega > 0`` (yaw to the right) decreases ``gamma`` (eq. 25).

:func:`vpc_step` and :func:`feature_error` are written once and work on CasADi symbols (``SX``,
``MX``, ``DM``) and on numpy arrays alike, so the controller, the tests and the simulator share
exactly the same equations.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import casadi as ca
import numpy as np

from spiral_avoid.core.errors import ParameterError

STATE_NAMES = ("z_dot", "psi", "omega", "sigma", "gamma")
"""Order of the state vector x; units m/s (down positive), rad, rad/s, rad, rad."""

CONTROL_NAMES = ("F", "Omega")
"""Order of the control vector u; units N, rad/s."""

NX = len(STATE_NAMES)
NU = len(CONTROL_NAMES)

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


@dataclass(frozen=True)
class VPCConfig:
    """Everything the VPC needs, SI units and radians (``vpc_controller`` node parameters)."""

    control_period_s: float
    """T_s, discretisation step of the model and controller period, s."""
    mass_kg: float
    """m, vehicle mass, kg."""
    gravity_mps2: float
    """g, m/s^2."""
    yaw_rate_lag_per_s: float
    """First-order yaw-rate lag of eq. (23) (5.89 in the paper), 1/s."""
    forward_speed_mps: float
    """v_x, forward speed assumed by the image kinematics, m/s."""
    horizon: int
    """N, prediction horizon, steps."""
    q_weights: tuple[float, float]
    """diag(Q) on the feature error [sigma, gamma] of steps 0..N-1."""
    r_weights: tuple[float, float]
    """diag(R) on u = [F, Omega]."""
    p_weights: tuple[float, float]
    """diag(P) on the terminal feature error."""
    reference_range_m: float
    """r*, fixed range used in eqs. (24)-(25), m."""
    thrust_min_n: float
    """F lower bound, N."""
    thrust_max_n: float
    """F upper bound, N."""
    yaw_rate_cmd_max_radps: float
    """|Omega| bound, rad/s."""
    sigma_min_rad: float
    """sigma lower bound (visibility, eq. 29), rad."""
    sigma_max_rad: float
    """sigma upper bound, rad."""
    vertical_speed_max_mps: float
    """|z_dot| bound, m/s."""
    heading_max_rad: float
    """|psi| bound, rad (applies to the unwrapped predicted heading)."""
    yaw_rate_max_radps: float
    """|omega| bound, rad/s."""
    max_sqp_iterations: int
    """Cap on SQP iterations per control period."""

    def __post_init__(self) -> None:  # noqa: C901 (over the size limits: to be split)
        for f in fields(self):
            value = getattr(self, f.name)
            items = value if isinstance(value, tuple) else (value,)
            for v in items:
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise ParameterError(f"vpc_controller: '{f.name}' must be finite numbers (got {value!r})")
        positive = (
            "control_period_s",
            "mass_kg",
            "reference_range_m",
            "yaw_rate_lag_per_s",
            "yaw_rate_cmd_max_radps",
            "vertical_speed_max_mps",
            "heading_max_rad",
            "yaw_rate_max_radps",
        )
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ParameterError(f"vpc_controller: '{name}' must be > 0 (got {getattr(self, name)!r})")
        for name in ("gravity_mps2", "forward_speed_mps", "thrust_min_n"):
            if getattr(self, name) < 0.0:
                raise ParameterError(f"vpc_controller: '{name}' must be >= 0 (got {getattr(self, name)!r})")
        for name in ("horizon", "max_sqp_iterations"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ParameterError(f"vpc_controller: '{name}' must be an integer >= 1 (got {v!r})")
        for name in ("q_weights", "r_weights", "p_weights"):
            w = getattr(self, name)
            if len(w) != 2 or any(v < 0.0 for v in w):
                raise ParameterError(f"vpc_controller: '{name}' must be 2 weights >= 0 (got {w!r})")
        if min(self.q_weights) <= 0.0:
            raise ParameterError(
                f"vpc_controller: 'q_weights' must be > 0 (Q positive definite), got {self.q_weights!r}"
            )
        if self.thrust_min_n >= self.thrust_max_n:
            raise ParameterError(
                f"vpc_controller: 'thrust_min_n' ({self.thrust_min_n}) must be < 'thrust_max_n' ({self.thrust_max_n})"
            )
        if not 0.0 < self.sigma_min_rad < self.sigma_max_rad < math.pi:
            raise ParameterError(
                "vpc_controller: need 0 < 'sigma_min_rad' < 'sigma_max_rad' < pi (eq. 25 is singular at the poles), "
                f"got sigma_min_rad={self.sigma_min_rad}, sigma_max_rad={self.sigma_max_rad}"
            )
        if self.yaw_rate_lag_per_s * self.control_period_s > 1.0:
            raise ParameterError(
                "vpc_controller: 'yaw_rate_lag_per_s' * 'control_period_s' must be <= 1 "
                "(the explicit Euler step of eq. 23 would overshoot)"
            )

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> VPCConfig:
        """Build from the ``vpc_controller`` parameter mapping (extra keys are ignored)."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name not in p:
                raise ParameterError(f"vpc_controller: missing parameter '{f.name}'")
            value = p[f.name]
            try:
                if f.name.endswith("_weights"):
                    if isinstance(value, str | bytes) or len(value) != 2:
                        raise ParameterError(f"vpc_controller: '{f.name}' must have 2 elements (got {value!r})")
                    kwargs[f.name] = (float(value[0]), float(value[1]))
                elif f.name in ("horizon", "max_sqp_iterations"):
                    if isinstance(value, bool) or float(value) != int(value):
                        raise ParameterError(f"vpc_controller: '{f.name}' must be an integer (got {value!r})")
                    kwargs[f.name] = int(value)
                else:
                    if isinstance(value, bool):
                        raise ParameterError(f"vpc_controller: '{f.name}' must be a number (got {value!r})")
                    kwargs[f.name] = float(value)
            except (TypeError, ValueError, OverflowError) as exc:
                raise ParameterError(f"vpc_controller: '{f.name}' has a bad value {value!r}") from exc
        return cls(**kwargs)

    @property
    def hover_thrust_n(self) -> float:
        """m g clamped to the thrust bounds, N."""
        return min(max(self.mass_kg * self.gravity_mps2, self.thrust_min_n), self.thrust_max_n)


def _is_casadi(*values: Any) -> bool:
    return any(isinstance(v, _CASADI_TYPES) for v in values)


def vpc_step(x: Any, u: Any, cfg: VPCConfig, *, wrap_gamma: bool = True) -> Any:
    """One explicit step of T_s of eqs. (21)-(25): ``x_{k+1} = f(x_k, u_k)``.

    ``x`` (5) and ``u`` (2) are CasADi ``SX``/``MX``/``DM`` column vectors (the result is a
    CasADi 5-vector) or numpy arrays whose last axis holds the components (the result is a numpy
    array of broadcast shape ``(..., 5)``). ``gamma`` of the result is wrapped to (-pi, pi] with
    ``atan2(sin, cos)`` unless ``wrap_gamma`` is False (the controller's prediction, whose cost and
    dynamics are 2 pi periodic in gamma, skips it); ``psi`` is never wrapped.
    """
    Ts = cfg.control_period_s
    m = cfg.mass_kg
    g = cfg.gravity_mps2
    lag = cfg.yaw_rate_lag_per_s
    vx = cfg.forward_speed_mps
    r = cfg.reference_range_m
    sin: Any
    cos: Any
    atan2: Any
    if _is_casadi(x, u):
        sin, cos, atan2 = ca.sin, ca.cos, ca.atan2
        xs = [x[i] for i in range(NX)]
        us = [u[i] for i in range(NU)]
    else:
        sin, cos, atan2 = np.sin, np.cos, np.arctan2
        xa = np.asarray(x, dtype=float)
        ua = np.asarray(u, dtype=float)
        xs = [xa[..., i] for i in range(NX)]
        us = [ua[..., i] for i in range(NU)]
    z_dot, psi, omega, sigma, gamma = xs
    F, Omega = us
    psi_n = psi + Ts * Omega  # (21)
    z_dot_n = z_dot + Ts * (g - F / m)  # (22)
    omega_n = omega + lag * Ts * (Omega - omega)  # (23)
    sigma_n = sigma + Ts * (z_dot * sin(sigma) / r - vx * cos(sigma) * cos(gamma) / r)  # (24)
    gamma_n = gamma + Ts * (vx * sin(gamma) / (r * sin(sigma)) - Omega)  # (25)
    if wrap_gamma:
        gamma_n = atan2(sin(gamma_n), cos(gamma_n))
    if _is_casadi(x, u):
        return ca.vertcat(z_dot_n, psi_n, omega_n, sigma_n, gamma_n)
    return np.stack(np.broadcast_arrays(z_dot_n, psi_n, omega_n, sigma_n, gamma_n), axis=-1)


def feature_error(s: Any, s_ref: Any) -> Any:
    """Modulo-2 pi feature error ``s (-) s_ref`` = ``atan2(sin(s - s_ref), cos(s - s_ref))``, rad.

    Element-wise; CasADi in, CasADi out; numpy (or sequences) in, numpy out. In (-pi, pi].
    """
    if _is_casadi(s, s_ref):
        d = s - s_ref
        return ca.atan2(ca.sin(d), ca.cos(d))
    d = np.asarray(s, dtype=float) - np.asarray(s_ref, dtype=float)
    return np.arctan2(np.sin(d), np.cos(d))


def paper_cost(
    states: Any,
    controls: Any,
    s_ref: Any,
    cfg: VPCConfig,
) -> float:
    """J_s of eqs. (27)-(28) in numpy for a predicted trajectory.

    ``states`` is (N+1, 5) (row 0 the current state), ``controls`` (N, 2), ``s_ref`` the reference
    features [sigma*, gamma*]. ``sum_{k<N} e_k' Q e_k + u_k' R u_k + e_N' P e_N``.
    """
    xs = np.asarray(states, dtype=float)
    us = np.asarray(controls, dtype=float)
    e = feature_error(xs[:, 3:5], np.asarray(s_ref, dtype=float).reshape(1, 2))
    q = np.asarray(cfg.q_weights)
    r = np.asarray(cfg.r_weights)
    p = np.asarray(cfg.p_weights)
    return float(np.sum(e[:-1] ** 2 * q) + np.sum(us**2 * r) + np.sum(e[-1] ** 2 * p))
