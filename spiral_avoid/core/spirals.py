"""Conical-spiral kinematics in the apex frame F_S (paper eqs. 4-6 static, 10-12 dynamic apex).

Planar (beta = 0) discrete kinematics as printed, with angles counter-clockwise in F_S as in the
paper's figures: ``alpha`` is the bearing of the apex from the velocity vector, ``psi`` the heading,
``Phi`` the apex's heading, speeds in m/s, ``dt`` the sampling time T_s in s. The static apex is the
dynamic one with ``v_t = 0``. Positions are integrated alongside so trajectories can be drawn
(Fig. 2, 4, 5) and the range recomputed from geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from spiral_avoid.core.angles import wrap


def spiral_step(
    r: float, alpha: float, psi: float, omega: float, *, v: float, dt: float, v_t: float = 0.0, phi: float = 0.0
) -> tuple[float, float, float]:
    """One step of eqs. (10)-(12) (eqs. (4)-(6) when ``v_t = 0``): returns (r, alpha, psi)."""
    rel = psi + alpha - phi
    r_next = r + dt * (v_t * math.cos(rel) - v * math.cos(alpha))
    alpha_next = alpha + dt * ((v * math.sin(alpha) - v_t * math.sin(rel)) / r - omega)
    return r_next, alpha_next, psi + dt * omega


def holding_yaw_rate(
    r: float, alpha: float, psi: float, alpha_ref: float, *, v: float, dt: float, v_t: float = 0.0, phi: float = 0.0
) -> float:
    """Yaw rate Omega (rad/s) that puts alpha on ``alpha_ref`` at the next step of eq. (11)."""
    rel = psi + alpha - phi
    return (v * math.sin(alpha) - v_t * math.sin(rel)) / r + wrap(alpha - alpha_ref) / dt


@dataclass(frozen=True)
class SpiralTrajectory:
    """Sampled trajectory: ``r`` (eq. 4/10), ``alpha``, ``psi``, own and apex positions (m) in F_S."""

    r: NDArray[np.float64]
    alpha: NDArray[np.float64]
    psi: NDArray[np.float64]
    own_xy: NDArray[np.float64]
    apex_xy: NDArray[np.float64]

    @property
    def geometric_range(self) -> NDArray[np.float64]:
        """Range recomputed from the integrated positions, m."""
        return np.asarray(np.linalg.norm(self.apex_xy - self.own_xy, axis=1), dtype=float)


def simulate_spiral(
    own_xy: tuple[float, float],
    apex_xy: tuple[float, float],
    psi0: float | None = None,
    *,
    v: float,
    dt: float,
    steps: int,
    alpha_ref: float | None = None,
    omega: float = 0.0,
    v_t: float = 0.0,
    phi: float = 0.0,
) -> SpiralTrajectory:
    """Fly ``steps`` steps from ``own_xy`` with heading ``psi0`` around an apex at ``apex_xy``.

    With ``alpha_ref`` the yaw rate holds the bearing at ``alpha_ref`` from the first step on
    (the "alpha constant for all k" case of section III); otherwise ``omega`` is applied. Without
    ``psi0`` the initial heading puts the apex at ``alpha_ref`` (0 when no reference is given).
    """
    ox, oy = own_xy
    ax, ay = apex_xy
    r = math.hypot(ax - ox, ay - oy)
    bearing = math.atan2(ay - oy, ax - ox)
    psi = psi0 if psi0 is not None else bearing - (alpha_ref or 0.0)
    alpha = wrap(bearing - psi)
    rs, als, ps, own, apex = [r], [alpha], [psi], [(ox, oy)], [(ax, ay)]
    for _ in range(steps):
        w = omega if alpha_ref is None else holding_yaw_rate(r, alpha, psi, alpha_ref, v=v, dt=dt, v_t=v_t, phi=phi)
        ox += dt * v * math.cos(psi)
        oy += dt * v * math.sin(psi)
        ax += dt * v_t * math.cos(phi)
        ay += dt * v_t * math.sin(phi)
        r, alpha, psi = spiral_step(r, alpha, psi, w, v=v, dt=dt, v_t=v_t, phi=phi)
        rs.append(r)
        als.append(alpha)
        ps.append(psi)
        own.append((ox, oy))
        apex.append((ax, ay))
    return SpiralTrajectory(np.array(rs), np.array(als), np.array(ps), np.array(own), np.array(apex))
