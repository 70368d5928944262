"""Closed-loop flight of one encounter in-process: plant + camera + the core avoidance pipeline.

The loop runs at the control period T_s; a camera frame is taken every T_i (the first at t = 0)
and fused before the control step of the same instant. The minimum range is the exact minimum of
the piecewise-linear relative motion between control samples, so a fast pass between two samples
is not missed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np
from numpy.typing import NDArray

from spiral_avoid.core.decision import Decision
from spiral_avoid.core.image_cue import ImageCue
from spiral_avoid.core.outcome import segment_min
from spiral_avoid.core.pipeline import AvoidancePipeline, PipelineCounters
from spiral_avoid.core.supervisor import Mode


class VehicleStateLike(Protocol):
    """What the loop reads of a plant's state (NED, rad)."""

    position: NDArray[np.float64]
    velocity: NDArray[np.float64]
    roll: float
    pitch: float
    yaw: float
    yaw_rate: float


class PlantLike(Protocol):
    """A vehicle the loop can fly."""

    @property
    def state(self) -> Any: ...

    def step(self, thrust_n: float, yaw_rate_cmd_radps: float, dt: float) -> None: ...


Camera = Callable[[Any, NDArray[np.float64]], NDArray[np.float64]]
"""(own state, intruder position NED) -> unit bearing in the camera frame."""


@dataclass
class FlightLog:
    """Time series of one flight (control rate) and its summary."""

    t: list[float] = field(default_factory=list)
    own: list[NDArray[np.float64]] = field(default_factory=list)
    intruder: list[NDArray[np.float64]] = field(default_factory=list)
    range_m: list[float] = field(default_factory=list)
    mode: list[Mode] = field(default_factory=list)
    j_psi: list[float] = field(default_factory=list)
    thrust_n: list[float] = field(default_factory=list)
    yaw_rate_cmd: list[float] = field(default_factory=list)
    solve_time_s: list[float] = field(default_factory=list)
    sigma: list[float] = field(default_factory=list)
    gamma: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    min_range_m: float = math.inf
    t_min_range_s: float = math.nan
    decision: Decision | None = None
    """The decision at k_d (guarded mode: the first; re-decisions are in the pipeline's guard_events)."""
    k_d: int | None = None
    k_s: int | None = None
    dt: float = 0.025
    counters: PipelineCounters | None = None
    stop_reason: str = ""
    """Why the first stop fired: ``j_psi`` (the paper's criterion) or ``receding`` (guarded mode)."""
    min_j_psi: float = math.inf
    """Smallest J_psi* seen while avoiding (inf when never computed)."""
    redecisions: int = 0
    """Guarded mode: decisions taken after the first (0 with the guard off)."""
    k_s_last: int | None = None
    """Guarded mode: step of the latest stop (= k_s without re-decisions)."""
    guard_held_stop_s: float = 0.0
    """Guarded mode: time (s) during which J_psi* <= epsilon but the guard held the stop."""
    guard_break_offs: int = 0
    """Guarded mode: spirals left for regular control without the stopping criterion."""
    final_mode: str = ""
    """The supervisor's mode at the end: regular, avoiding or resolved."""
    k_r: int | None = None
    """Guarded mode: step of the first re-decision (None: none)."""
    overtaking_truth: bool | None = None
    """Ground-truth overtaking cue at k_d (None: no decision, or no ground truth)."""
    overtaking_image: bool | None = None
    """The image overtaking cue at k_d (None: no decision); :attr:`image_cue` says why."""
    overtaking_source: str = ""
    """Which value the decision used: truth, image or override ('' without a decision)."""
    image_cue: ImageCue | None = None

    @property
    def k_d_s(self) -> float | None:
        """Time of first detection, s."""
        return None if self.k_d is None else round(self.k_d * self.dt, 6)

    @property
    def k_s_s(self) -> float | None:
        """Time at which avoidance stopped, s."""
        return None if self.k_s is None else round(self.k_s * self.dt, 6)


    def arrays(self) -> dict[str, NDArray[np.float64]]:
        """Numpy views for plotting."""
        return {
            "t": np.asarray(self.t),
            "own": np.asarray(self.own),
            "intruder": np.asarray(self.intruder),
            "range": np.asarray(self.range_m),
            "j_psi": np.asarray(self.j_psi),
        }


class _Navigation(Protocol):
    def navigation(self) -> tuple[float, float, float, float, float, float]: ...


def _navigation_of(plant: PlantLike) -> Callable[[], tuple[float, float, float, float, float, float]]:
    """The plant's scalar ``navigation()`` accessor, else one derived from its ``state``."""
    if callable(getattr(plant, "navigation", None)):
        return cast(_Navigation, plant).navigation

    def from_state() -> tuple[float, float, float, float, float, float]:
        s = plant.state
        p, v = s.position, s.velocity
        return float(p[0]), float(p[1]), float(p[2]), float(v[2]), s.yaw, s.yaw_rate

    return from_state


def fly(
    plant: PlantLike,
    camera: Camera,
    pipeline: AvoidancePipeline,
    *,
    intruder_p0: NDArray[np.float64],
    intruder_v: NDArray[np.float64],
    duration_s: float,
    image_period_s: float,
    overtaking: Callable[[Any, NDArray[np.float64]], bool] | None = None,
    size_camera: Callable[[Any, NDArray[np.float64]], float] | None = None,
    record: bool = True,
    skip_idle_frames: bool = False,
) -> FlightLog:
    """Fly ``duration_s`` of sim time; returns the log with k_d, k_s and the minimum range.

    ``size_camera`` (own state, intruder position) -> apparent angular size (rad), taken with each
    frame when given. Each frame also hands the pipeline the vehicle's velocity (NED, m/s), what an
    autopilot reports, for the image overtaking cue. ``skip_idle_frames`` takes no frame the
    pipeline cannot use any more (:attr:`AvoidancePipeline.needs_frames`: without avoidance, or
    once the paper's supervisor has resolved); the outcome is the same, the campaign runs faster,
    and a recorder that wants every frame leaves it off."""
    dt = pipeline.dt
    steps = round(duration_s / dt)
    frame_every = max(1, round(image_period_s / dt))
    log = FlightLog(dt=dt)
    p0 = np.asarray(intruder_p0, dtype=float)
    vt = np.asarray(intruder_v, dtype=float)
    navigation = _navigation_of(plant)
    p00, p01, p02 = (float(x) for x in p0)
    v0, v1, v2 = (float(x) for x in vt)
    r0 = r1 = r2 = 0.0
    for k in range(steps + 1):
        t = k * dt
        # The intruder and the relative position in scalars (the same IEEE operations as p0 + vt t
        # and intr - position on arrays); arrays only where a camera, a cue or the log needs them.
        pn, pe, pd, z_dot, yaw, yaw_rate = navigation()
        i0, i1, i2 = p00 + v0 * t, p01 + v1 * t, p02 + v2 * t
        q0, q1, q2 = i0 - pn, i1 - pe, i2 - pd
        if k > 0:
            d, frac = segment_min(r0, r1, r2, q0, q1, q2)
            if d < log.min_range_m:
                log.min_range_m, log.t_min_range_s = d, t - dt + frac * dt
        else:
            d0 = float(np.linalg.norm(np.array([q0, q1, q2])))
            if d0 < log.min_range_m:
                log.min_range_m, log.t_min_range_s = d0, t
        r0, r1, r2 = q0, q1, q2
        if k == steps:
            break
        frame = k % frame_every == 0 and (pipeline.needs_frames or not skip_idle_frames)
        if frame or record:
            s = plant.state
            intr = np.array([i0, i1, i2])
        if frame:
            ov = (lambda s=s, intr=intr: overtaking(s, intr)) if overtaking is not None else False
            size = size_camera(s, intr) if size_camera is not None else None
            pipeline.on_frame(t, camera(s, intr), s.roll, s.pitch, overtaking=ov, angular_size_rad=size,
                              own_velocity_ned=s.velocity)
        rec = pipeline.control_step(k, t, z_dot, yaw, yaw_rate)
        if record:
            log.t.append(t)
            log.own.append(s.position.copy())
            log.intruder.append(intr)
            log.range_m.append(float(np.linalg.norm(intr - s.position)))
            log.mode.append(rec.mode)
            log.j_psi.append(rec.j_psi)
            log.thrust_n.append(rec.thrust_n)
            log.yaw_rate_cmd.append(rec.yaw_rate_cmd_radps)
            log.solve_time_s.append(rec.solve_time_s)
            log.sigma.append(rec.sigma)
            log.gamma.append(rec.gamma)
            log.yaw.append(s.yaw)
        plant.step(rec.thrust_n, rec.yaw_rate_cmd_radps, dt)
    log.decision = pipeline.first_decision
    log.k_d, log.k_s = pipeline.k_d, pipeline.k_s
    log.counters = pipeline.counters
    log.min_j_psi = pipeline.supervisor.min_j_psi
    sup = pipeline.supervisor
    log.redecisions, log.k_s_last, log.guard_held_stop_s = sup.redecisions, sup.k_s_last, sup.guard_held_steps * dt
    log.guard_break_offs, log.final_mode, log.k_r = sup.break_offs, sup.mode.value, sup.k_r
    log.stop_reason = sup.stop_reason
    log.overtaking_truth, log.overtaking_image = pipeline.overtaking_truth, pipeline.overtaking_image
    log.overtaking_source, log.image_cue = pipeline.overtaking_source, pipeline.image_cue
    return log
