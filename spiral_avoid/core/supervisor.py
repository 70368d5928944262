"""Resolution supervisor: J_psi* (eqs. 32-33) and the regular/avoidance/regular switch (34-36).

``J_psi* = J_s* + lambda * sum_{j=k}^{N_p} (psi_j (-) psi_kd) L (psi_j (-) psi_kd)`` with
``L = max Q_mn``, computed outside the controller from the VPC's predicted headings.

Regular control holds heading and altitude (the paper's PID loops regulating vertical rate and
yaw rate to zero): :class:`RegularController` commands ``F = m (g + kp z_dot + ki int z_dot dt)``
clamped to the thrust bounds (z_dot > 0 is descending, NED; the integral is the altitude change,
so a steady disturbance d leaves an altitude offset d/ki instead of a drift) and ``Omega = -k_psi (psi (-) psi_hold)``
clamped to the yaw-rate bound, holding the heading it had when regular control (re)started.

Guarded mode (open: beyond the paper, off by default; :mod:`spiral_avoid.core.guard`): with a
:class:`~spiral_avoid.core.guard.GuardConfig` that is enabled, a stop ``J_psi* <= epsilon`` is held
while the collision-course monitor suspects a collision course and ``|z_dot|`` is small, and a
confirmed collision course re-decides (:meth:`ResolutionSupervisor.redecision_due`,
:meth:`ResolutionSupervisor.redecide`, taken by the pipeline): after a stop, or while avoiding once
the decision in force is ``settle_s`` old, at most ``max_redecisions`` times; a declined re-decision
(:meth:`ResolutionSupervisor.decline_redecision`) or ``avoiding_action`` "regular" leaves the spiral
for regular control in mode REGULAR without setting ``k_s``. ``k_d`` and ``k_s`` stay the first
detection and the first stop (Table I); ``k_s_last``, ``stops``, ``redecisions``, ``break_offs`` and
``declined`` count the rest. Without a guard (or with it disabled) every step is exactly eqs. (34)-(36).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from spiral_avoid.core.angles import wrap, wrap_array
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.guard import GuardConfig, GuardState
from spiral_avoid.core.numeric import all_finite


class Mode(StrEnum):
    """Supervisor mode: before k_d, between k_d and k_s, after k_s."""

    REGULAR = "regular"
    AVOIDING = "avoiding"
    RESOLVED = "resolved"


@dataclass(frozen=True)
class SupervisorConfig:
    """lambda and epsilon of eqs. (32)-(35), L = max Q, and the regular-control law's constants."""

    lam: float = 0.1
    epsilon: float = 0.15
    heading_weight: float = 1.0
    mass_kg: float = 0.66
    gravity_mps2: float = 9.81
    vertical_rate_gain_per_s: float = 2.0
    vertical_rate_integral_gain_per_s2: float = 1.0
    heading_gain_per_s: float = 1.0
    thrust_min_n: float = 6.0
    thrust_max_n: float = 7.0
    yaw_rate_cmd_max_radps: float = math.radians(10.0)

    @classmethod
    def from_params(cls, sup: Mapping[str, Any], vpc: Mapping[str, Any]) -> SupervisorConfig:
        """From ``load_params()["resolution_supervisor"]`` and ``["vpc_controller"]`` (Q, bounds)."""
        return cls(
            lam=float(sup["lambda"]),
            epsilon=float(sup["epsilon"]),
            heading_weight=float(max(vpc["q_weights"])),
            mass_kg=float(sup["mass_kg"]),
            gravity_mps2=float(sup["gravity_mps2"]),
            vertical_rate_gain_per_s=float(sup["vertical_rate_gain_per_s"]),
            vertical_rate_integral_gain_per_s2=float(sup["vertical_rate_integral_gain_per_s2"]),
            heading_gain_per_s=float(sup["heading_gain_per_s"]),
            thrust_min_n=float(vpc["thrust_min_n"]),
            thrust_max_n=float(vpc["thrust_max_n"]),
            yaw_rate_cmd_max_radps=float(vpc["yaw_rate_cmd_max_radps"]),
        )


def j_psi(j_s: float, predicted_headings: ArrayLike, psi_kd: float, *, lam: float, heading_weight: float) -> float:
    """J_psi* of eq. (32): ``J_s*`` plus the heading term over the predicted headings (rad)."""
    psi = np.asarray(predicted_headings, dtype=float).reshape(-1)
    if not (math.isfinite(j_s) and math.isfinite(psi_kd)) or psi.size == 0 or not all_finite(psi):
        raise InvalidInputError("J_psi needs a finite J_s*, finite psi_kd and finite predicted headings")
    e = wrap_array(psi - psi_kd)
    return float(j_s + lam * heading_weight * float(np.dot(e, e)))


def regular_control(z_dot: float, cfg: SupervisorConfig) -> tuple[float, float]:
    """Stateless proportional part of regular control (thrust N, yaw-rate command rad/s)."""
    zd = z_dot if math.isfinite(z_dot) else 0.0
    thrust = cfg.mass_kg * (cfg.gravity_mps2 + cfg.vertical_rate_gain_per_s * zd)
    return min(cfg.thrust_max_n, max(cfg.thrust_min_n, thrust)), 0.0


class RegularController:
    """Regular control: PI on the vertical rate (altitude hold) and P on the heading error.

    Call :meth:`command` once per control period ``dt`` (s) with the measured ``z_dot`` (m/s, NED)
    and heading ``psi`` (rad). Non-finite inputs are treated as zero error for that step, so the
    output is always finite and inside the bounds. The integrator stops while the thrust saturates.
    """

    def __init__(self, cfg: SupervisorConfig | None = None, *, psi_hold: float | None = None) -> None:
        self.cfg = cfg or SupervisorConfig()
        self.psi_hold = psi_hold
        self.integral = 0.0

    def reset(self, psi_hold: float | None) -> None:
        """Restart: hold ``psi_hold`` (rad; None = the heading of the next call) and the current altitude."""
        self.psi_hold = psi_hold
        self.integral = 0.0

    def command(self, z_dot: float, psi: float | None, dt: float) -> tuple[float, float]:
        """(thrust N, yaw-rate command rad/s) for this control period."""
        c = self.cfg
        zd = z_dot if math.isfinite(z_dot) else 0.0
        base = c.mass_kg * c.gravity_mps2
        accel = c.vertical_rate_gain_per_s * zd + c.vertical_rate_integral_gain_per_s2 * self.integral
        raw = base + c.mass_kg * accel
        thrust = min(c.thrust_max_n, max(c.thrust_min_n, raw))
        if thrust == raw and math.isfinite(dt) and dt > 0.0:
            self.integral += zd * dt
        omega = 0.0
        if psi is not None and math.isfinite(psi):
            if self.psi_hold is None:
                self.psi_hold = psi
            err = wrap(psi - self.psi_hold)
            omega = max(-c.yaw_rate_cmd_max_radps, min(c.yaw_rate_cmd_max_radps, -c.heading_gain_per_s * err))
        return thrust, omega


OUT_OF_BOUNDS_NOTE = "controller command outside its bounds"
"""How the note of a step whose VPC command lies outside the command bounds begins."""

SOURCE_VPC = "vpc"
SOURCE_REGULAR = "regular"


def setpoint_source(mode: Mode, note: str = "") -> str:
    """What a step that was given the VPC's command flies: :data:`SOURCE_VPC` while avoiding with no
    supervisor note, else :data:`SOURCE_REGULAR`; the ``frame_id`` of ``setpoint/active`` in the graph,
    in replays and in bags written in-process (decided by
    :class:`~spiral_avoid.core.supervisor_stage.SupervisorStage`)."""
    return SOURCE_VPC if mode is Mode.AVOIDING and not note else SOURCE_REGULAR


@dataclass(frozen=True)
class SupervisorOutput:
    """One supervisor step: mode, J_psi* (NaN before k_d or when unavailable) and the setpoint."""

    k: int
    mode: Mode
    j_psi: float
    thrust_n: float
    yaw_rate_cmd_radps: float
    switched: bool
    note: str = ""


class ResolutionSupervisor:
    """Implements (34)-(36): regular for k < k_d, avoidance while J_psi* > eps, regular from k_s.

    ``k_d`` is set by :meth:`detect` (first detection, with the heading ``psi_kd``); ``k_s`` is the
    first step after ``k_d`` with ``J_psi* <= epsilon``. Once resolved it never switches back,
    except in guarded mode (``guard``, beyond the paper; see the module docstring).
    """

    def __init__(
        self, cfg: SupervisorConfig | None = None, *, dt: float = 0.025, guard: GuardConfig | None = None
    ) -> None:
        self.cfg = cfg or SupervisorConfig()
        self.dt = dt
        self.regular = RegularController(self.cfg)
        self.mode = Mode.REGULAR
        self.k_d: int | None = None
        self.k_s: int | None = None
        self.psi_kd: float | None = None
        self.min_j_psi = math.inf
        self.guard = guard if guard is not None and guard.enabled else None
        """Guarded mode's config when enabled (beyond the paper); None: eqs. (34)-(36) exactly."""
        self.k_decision: int | None = None
        """Step of the decision in force: ``k_d``, or the latest re-decision (guarded mode)."""
        self.redecisions = 0
        self.k_r: int | None = None
        """Step of the first re-decision (guarded mode), or None."""
        self.stops = 0
        self.k_s_last: int | None = None
        """Step of the latest stop (equals ``k_s`` without re-decisions)."""
        self.guard_held_steps = 0
        """Control steps at which ``J_psi* <= epsilon`` but the guard held the stop."""
        self.break_offs = 0
        """Guarded mode: spirals left for regular control on a confirmed course (``avoiding_action`` regular,
        or a declined re-decision)."""
        self.declined = 0
        """Guarded mode: re-decisions declined (their reference would close the height gap)."""
        self.stop_reason = ""
        """Why the first stop fired: ``j_psi`` (eqs. 34-36) or ``receding`` (guarded mode); '' before."""
        self.receding_stops = 0
        """Guarded mode: stops because the intruder receded."""

    def detect(self, k: int, psi_kd: float) -> None:
        """First detection at step ``k`` with heading ``psi_kd`` (rad); later calls are ignored."""
        if not math.isfinite(psi_kd):
            raise InvalidInputError(f"psi_kd must be finite, got {psi_kd!r}")
        if self.k_d is None:
            self.k_d = k
            self.k_decision = k
            self.psi_kd = float(psi_kd)
            self.mode = Mode.AVOIDING

    # --- guarded mode (open: beyond the paper) ---------------------------------------------------

    def redecision_due(self, k: int, state: GuardState | None) -> bool:
        """Guarded mode: whether step ``k`` takes a new decision, given the monitor's ``state``.

        Yes when the collision course is confirmed and re-decisions are left, and either avoidance
        has stopped (regular control after a stop) or the decision in force is at least ``settle_s``
        old (its spiral had time to act and the course persists). Always False without a guard.
        """
        g = self.guard
        if g is None or state is None or not state.confirmed or self.k_decision is None:
            return False
        if self.redecisions >= g.max_redecisions:
            return False
        if self.mode is not Mode.AVOIDING:  # regular control after a stop or a break-off
            return True
        return g.avoiding_action == "redecide" and self._settled(k)

    def _settled(self, k: int) -> bool:
        assert self.guard is not None and self.k_decision is not None
        return (k - self.k_decision) * self.dt >= self.guard.settle_s - 1e-9

    def redecide(self, k: int, psi_kd: float) -> None:
        """Guarded mode: a new decision was taken at step ``k`` with heading ``psi_kd`` (rad); avoid again.

        ``k_d`` and ``k_s`` keep the first detection and the first stop; J_psi* now refers to ``psi_kd``."""
        if self.guard is None:
            raise InvalidInputError("re-decisions need an enabled guard (guard_enabled)")
        if not math.isfinite(psi_kd):
            raise InvalidInputError(f"psi_kd must be finite, got {psi_kd!r}")
        self.redecisions += 1
        if self.k_r is None:
            self.k_r = k
        self.k_decision = k
        self.psi_kd = float(psi_kd)
        self.mode = Mode.AVOIDING

    def decline_redecision(self, k: int) -> None:
        """Guarded mode: the re-decision due at step ``k`` was declined; regular control from now on
        (leaving the spiral if avoiding: counted in ``break_offs``). ``k_s`` is not set."""
        if self.guard is None:
            raise InvalidInputError("re-decisions need an enabled guard (guard_enabled)")
        self.declined += 1
        if self.mode is Mode.AVOIDING:
            self.break_offs += 1
            self.mode = Mode.REGULAR

    def _break_off_due(self, k: int, state: GuardState | None) -> bool:
        g = self.guard
        if g is None or g.avoiding_action != "regular" or state is None or not state.confirmed:
            return False
        return self.break_offs < g.max_redecisions and self._settled(k)

    def _guard_holds(self, state: GuardState | None, z_dot: float) -> bool:
        """Hold the stop: a collision course is suspected and the spiral is not moving the vehicle
        vertically (``|z_dot|`` at most ``hold_vertical_speed_mps``), so the course measured now is
        the one regular control (level flight) would keep. While the spiral climbs or descends, the
        measured course is partly its own doing and regular control, which stops the vertical motion
        and keeps the height gap built so far, is let in."""
        g = self.guard
        if g is None or state is None or not state.condition:
            return False
        return not math.isfinite(z_dot) or abs(z_dot) <= g.hold_vertical_speed_mps

    def step(
        self,
        k: int,
        z_dot: float,
        *,
        j_s: float | None = None,
        predicted_headings: Sequence[float] | ArrayLike | None = None,
        vpc_u: tuple[float, float] | None = None,
        vpc_ok: bool = True,
        psi: float | None = None,
        guard_state: GuardState | None = None,
    ) -> SupervisorOutput:
        """Advance to step ``k``; returns the active setpoint.

        While avoiding, ``j_s``, ``predicted_headings`` and ``vpc_u`` come from the VPC. If they are
        missing, non-finite or ``vpc_ok`` is false (stale or failed controller), the setpoint
        falls back to regular control for this step and the note says why; the mode is kept.
        ``psi`` (rad) is the measured heading for the regular controller's heading hold (None:
        yaw-rate command zero). ``guard_state`` is the collision-course monitor's state at ``k``
        (guarded mode only; ignored without a guard): a stop is held while it reports the condition.
        """
        if self.mode is Mode.AVOIDING:
            self.regular.reset(None)  # regular control resumes from where avoidance leaves it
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
        if not self._within_bounds(vpc_u):
            return SupervisorOutput(
                k, self.mode, jp, reg[0], reg[1], False,
                f"{OUT_OF_BOUNDS_NOTE} ({vpc_u[0]:.6g} N, {vpc_u[1]:.6g} rad/s): regular control",
            )
        self.min_j_psi = min(self.min_j_psi, jp)
        assert self.k_decision is not None
        if self._break_off_due(k, guard_state):
            assert guard_state is not None
            self.break_offs += 1
            self.mode = Mode.REGULAR
            self.regular.reset(psi)
            reg = self.regular.command(z_dot, psi, self.dt)
            note = f"guard: spiral left for regular control: {guard_state.reason}"
            return SupervisorOutput(k, self.mode, jp, reg[0], reg[1], True, note)
        if self._receding_stop_due(k, guard_state):
            assert guard_state is not None
            self.receding_stops += 1
            return self._stop(k, z_dot, psi, jp, "receding", f"guard: stop, the intruder recedes "
                              f"(expansion {guard_state.expansion_per_s:+.3f} 1/s for {guard_state.receding_s:.1f} s)")
        if k > self.k_decision and jp <= self.cfg.epsilon:
            if self._guard_holds(guard_state, z_dot):
                assert guard_state is not None
                self.guard_held_steps += 1
                return SupervisorOutput(
                    k, self.mode, jp, float(vpc_u[0]), float(vpc_u[1]), False, f"guard: stop held: {guard_state.reason}"
                )
            return self._stop(k, z_dot, psi, jp, "j_psi", "")
        return SupervisorOutput(k, self.mode, jp, float(vpc_u[0]), float(vpc_u[1]), False)

    def _within_bounds(self, u: tuple[float, float]) -> bool:
        """Whether ``[F, Omega]`` lies in the VPC's command bounds (which the VPC clips to): a command
        outside them comes from a broken controller and is never flown."""
        c, tol = self.cfg, 1e-9
        return (c.thrust_min_n - tol <= u[0] <= c.thrust_max_n + tol
                and abs(u[1]) <= c.yaw_rate_cmd_max_radps + tol)

    def _stop(self, k: int, z_dot: float, psi: float | None, jp: float, reason: str, note: str) -> SupervisorOutput:
        """Avoidance stops at ``k`` (k_s if first): regular control holds the heading of now."""
        if self.k_s is None:
            self.k_s = k
            self.stop_reason = reason
        self.k_s_last = k
        self.stops += 1
        self.mode = Mode.RESOLVED
        self.regular.reset(psi)
        reg = self.regular.command(z_dot, psi, self.dt)
        return SupervisorOutput(k, self.mode, jp, reg[0], reg[1], True, note)

    def _receding_stop_due(self, k: int, state: GuardState | None) -> bool:
        """Guarded mode: the apparent size has shrunk with confidence for ``receding_stop_s`` and the
        decision in force has settled (``settle_s``): the range opens, the conflict is past."""
        g = self.guard
        if g is None or g.receding_stop_s <= 0.0 or state is None or self.k_decision is None:
            return False
        return k > self.k_decision and self._settled(k) and state.receding_s >= g.receding_stop_s - 1e-9
