"""Fly one encounter in-process with the full plant and classify its outcome (Table I).

Outcomes: ``collision`` (minimum range < 0.25 m), ``successful`` (no collision and the stopping
criterion fired, i.e. J_psi* <= epsilon at some k > k_d) and ``unsuccessful`` (no collision, the
criterion never fired). The same function runs the no-avoidance baseline (regular control only).

Guarded mode (``resolution_supervisor.guard_enabled``, beyond the paper): ``k_d`` and ``k_s`` stay
the first decision and the first stop, so "successful" means the criterion fired (and the guard let
it stop) at least once, for the first decision or a re-decision. ``final_mode`` tells whether the
last decision was stopped too (``resolved``) or the run ended avoiding; ``redecisions``,
``k_s_last_s`` (the latest stop), ``guard_held_stop_s`` and ``guard_break_offs`` (spirals left for
regular control without the criterion) say what the guard did.

Failure injection (:mod:`spiral_avoid.campaign.faults`): :meth:`EncounterRunner.run_faulted` flies
an encounter with one input faulted and returns a :class:`FaultRun`; an exception in that flight
is caught and reported in the run, never raised. Without a fault it flies the same flight as
:meth:`EncounterRunner.run` (the same result, bit for bit, but ``wall_s``) and checks its commands.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from spiral_avoid.campaign.faults import FaultCounters, FaultSpec, FaultyPipeline
from spiral_avoid.core.image_cue import check_cue
from spiral_avoid.core.outcome import classify
from spiral_avoid.core.overtaking import is_overtaking
from spiral_avoid.core.params import load_params
from spiral_avoid.core.pipeline import AvoidancePipeline
from spiral_avoid.core.vpc import SphericalVPC
from spiral_avoid.core.vpc_model import VPCConfig
from spiral_avoid.sim.camera import CameraConfig, SphericalCamera
from spiral_avoid.sim.closed_loop import FlightLog, fly
from spiral_avoid.sim.encounters import Encounter, camera_rng, plant_rng, size_rng
from spiral_avoid.sim.plant import PlantConfig, QuadrotorPlant

OUTCOMES = ("collision", "successful", "unsuccessful")


@dataclass(frozen=True)
class EncounterResult:
    """Outcome of one flight, JSON/CSV friendly (times in s of sim time, None when absent)."""

    index: int
    kind: str
    seed: int
    avoidance: bool
    outcome: str
    min_range_m: float
    t_min_range_s: float
    k_d: int | None
    k_s: int | None
    k_d_s: float | None
    k_s_s: float | None
    min_j_psi: float
    decision_branch: str
    colatitude_branch: str
    azimuth_branch: str
    rule: str
    overtaking_cue: str
    """The cue the decision used: truth or image (override when avoidance_decision.overtaking_override)."""
    overtaking_truth: bool | None
    """Ground-truth overtaking (CAR 162(3)) at k_d; None without a decision."""
    overtaking_image: bool | None
    """The image cue at k_d (:mod:`spiral_avoid.core.image_cue`); None without a decision."""
    overtaking_image_reason: str
    """Why the image cue said what it said (:data:`spiral_avoid.core.image_cue.REASONS`; '' without a decision)."""
    t_cpa_s: float
    r0_m: float
    miss_distance_m: float
    intruder_speed_mps: float
    vpc_fallbacks: int
    frames_rejected: int
    sim_s: float
    wall_s: float
    stop_reason: str = ""
    """Why k_s fired: ``j_psi`` (J_psi* <= epsilon, the paper) or ``receding`` (guarded mode); '' never."""
    redecisions: int = 0
    """Guarded mode (beyond the paper): decisions after the first; 0 with the guard off."""
    k_s_last_s: float | None = None
    """Guarded mode: time of the latest stop, s (= k_s_s without re-decisions; None: never stopped)."""
    guard_held_stop_s: float = 0.0
    """Guarded mode: time during which J_psi* <= epsilon but the guard held the stop (collision course), s."""
    guard_break_offs: int = 0
    """Guarded mode: spirals left for regular control on a confirmed course, without the stopping criterion."""
    final_mode: str = ""
    """Supervisor mode at the end of the run: regular, avoiding or resolved."""
    k_r_s: float | None = None
    """Guarded mode: time of the first re-decision, s (k_s_s before it: the first decision's own stop)."""

    def as_row(self) -> dict[str, Any]:
        """Flat dict for CSV."""
        return asdict(self)


@dataclass(frozen=True)
class FaultRun:
    """One flight of the failure-injection campaign: the fault's ``label`` (``input:type``, or
    ``fault-free``), the Table I ``result`` (None when the flight raised), the fault counters and
    ``error`` ('' or the exception, with where it was raised)."""

    label: str
    index: int
    kind: str
    result: EncounterResult | None
    counters: FaultCounters
    error: str = ""

    def as_row(self) -> dict[str, Any]:
        """Flat dict for CSV: fault, error, the result's fields (blank when it raised), the counters."""
        row: dict[str, Any] = {"fault": self.label, "error": self.error}
        if self.result is not None:
            row.update(self.result.as_row())
        else:
            row.update({k: "" for k in EncounterResult.__dataclass_fields__})
            row.update(index=self.index, kind=self.kind, avoidance=True)
        row.update({f"fault_{k}": v for k, v in self.counters.as_row().items()})
        return row


FAULT_FREE = "fault-free"


def _where(exc: BaseException) -> str:
    """``ExcType: message (file:line in function)`` of the innermost frame."""
    tb = traceback.extract_tb(exc.__traceback__)
    at = f" ({tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno} in {tb[-1].name})" if tb else ""
    return "".join(traceback.format_exception_only(type(exc), exc)).strip() + at


def overtaking_flag(own_state: Any, intruder_pos: NDArray[np.float64], intruder_v: NDArray[np.float64]) -> bool:
    """Ground-truth overtaking cue: the own vehicle overtakes the intruder in the CAR 162(3) /
    ICAO Annex 2 sense (:func:`spiral_avoid.core.overtaking.is_overtaking`), from the true states."""
    return is_overtaking(own_state.position, own_state.velocity, intruder_pos, intruder_v)


class EncounterRunner:
    """Reusable per-process context: parameters and one VPC built once (CasADi set-up is costly).

    ``vpc`` reuses an existing controller; it must have been built from the same ``vpc_controller``
    section (a threshold sweep shares one VPC between settings that differ only elsewhere).
    ``overtaking_cue`` ("truth" or "image") chooses the overtaking cue the decision uses; None takes
    ``avoidance_decision.overtaking_cue`` of the parameters (so sweeps can set it as a parameter).
    Both cues are evaluated and reported either way.
    """

    def __init__(
        self,
        params: Mapping[str, Mapping[str, Any]] | None = None,
        *,
        vpc: SphericalVPC | None = None,
        overtaking_cue: str | None = None,
    ) -> None:
        self.params = {k: dict(v) for k, v in (params or load_params()).items()}
        cue = self.params["avoidance_decision"]["overtaking_cue"] if overtaking_cue is None else overtaking_cue
        self.overtaking_cue = check_cue(str(cue))
        self.vpc = vpc if vpc is not None else SphericalVPC(VPCConfig.from_params(self.params["vpc_controller"]))
        sim = self.params["quadrotor_sim"]
        self.plant_cfg = PlantConfig.from_params(sim)
        self.camera_cfg = CameraConfig.from_params(sim)

    def fly(self, enc: Encounter, *, avoidance: bool = True, record: bool = False) -> FlightLog:
        """Fly ``enc`` and return the full log."""
        pipeline = AvoidancePipeline(self.params, avoidance=avoidance, vpc=self.vpc, overtaking_cue=self.overtaking_cue)
        return self._fly(enc, pipeline, record=record)

    def _fly(self, enc: Encounter, pipeline: AvoidancePipeline, *, record: bool) -> FlightLog:
        """Fly ``enc`` with ``pipeline`` (built for this flight)."""
        plant = QuadrotorPlant(
            self.plant_cfg,
            plant_rng(enc),
            position_ned=enc.own_position_ned,
            yaw_rad=enc.own_heading_rad,
            speed_mps=enc.own_speed_mps,
        )
        camera = SphericalCamera(self.camera_cfg, camera_rng(enc), size_rng(enc))
        vt = np.asarray(enc.intruder_velocity_ned, dtype=float)
        return fly(
            plant,
            camera.observe,
            pipeline,
            intruder_p0=np.asarray(enc.intruder_position_ned, dtype=float),
            intruder_v=vt,
            duration_s=enc.duration_s,
            image_period_s=self.camera_cfg.image_period_s,
            overtaking=lambda s, p: overtaking_flag(s, p, vt),
            size_camera=camera.observe_size,
            record=record,
            skip_idle_frames=True,
        )

    def run(self, enc: Encounter, *, avoidance: bool = True) -> EncounterResult:
        """Fly ``enc`` and classify it."""
        t0 = time.perf_counter()
        log = self.fly(enc, avoidance=avoidance)
        return self.result(enc, log, avoidance=avoidance, wall_s=time.perf_counter() - t0)

    def result(self, enc: Encounter, log: FlightLog, *, avoidance: bool, wall_s: float) -> EncounterResult:
        """Classify the flight ``log`` of ``enc`` (``wall_s``: its wall time, s)."""
        wall = wall_s
        d = log.decision
        min_j = log.min_j_psi
        return EncounterResult(
            index=enc.index,
            kind=enc.kind,
            seed=enc.seed,
            avoidance=avoidance,
            outcome=classify(log.min_range_m, log.k_s is not None),
            min_range_m=log.min_range_m,
            t_min_range_s=log.t_min_range_s,
            k_d=log.k_d,
            k_s=log.k_s,
            k_d_s=log.k_d_s,
            k_s_s=log.k_s_s,
            min_j_psi=min_j,
            decision_branch=d.branch if d else "",
            colatitude_branch=d.colatitude.branch.value if d else "",
            azimuth_branch=d.azimuth.branch.value if d else "",
            rule=f"{d.colatitude.rule}; {d.azimuth.rule}" if d else "",
            overtaking_cue=log.overtaking_source or self.overtaking_cue,
            overtaking_truth=log.overtaking_truth,
            overtaking_image=log.overtaking_image,
            overtaking_image_reason=log.image_cue.reason if log.image_cue is not None else "",
            t_cpa_s=enc.t_cpa_s,
            r0_m=enc.r0_m,
            miss_distance_m=enc.miss_distance_m,
            intruder_speed_mps=float(np.linalg.norm(enc.intruder_velocity_ned)),
            vpc_fallbacks=log.counters.vpc_fallbacks if log.counters else 0,
            frames_rejected=log.counters.frames_rejected if log.counters else 0,
            sim_s=enc.duration_s,
            wall_s=wall,
            stop_reason=log.stop_reason,
            redecisions=log.redecisions,
            k_s_last_s=None if log.k_s_last is None else round(log.k_s_last * log.dt, 6),
            guard_held_stop_s=round(log.guard_held_stop_s, 6),
            guard_break_offs=log.guard_break_offs,
            final_mode=log.final_mode,
            k_r_s=None if log.k_r is None else round(log.k_r * log.dt, 6),
        )

    def run_faulted(self, enc: Encounter, fault: FaultSpec | None) -> FaultRun:
        """Fly ``enc`` with avoidance and ``fault`` (None: none) and classify it; never raises.

        The garbage picks are seeded by the encounter's seed. Floating-point warnings of the
        garbage values themselves (overflowing norms) are silenced in faulted flights only."""
        label = FAULT_FREE if fault is None else fault.label
        t0 = time.perf_counter()
        pipeline: FaultyPipeline | None = None
        try:
            pipeline = FaultyPipeline(self.params, fault=fault, seed=enc.seed, avoidance=True, vpc=self.vpc,
                                      overtaking_cue=self.overtaking_cue)
            if fault is None:
                log = self._fly(enc, pipeline, record=False)
            else:
                with np.errstate(all="ignore"):
                    log = self._fly(enc, pipeline, record=False)
            result = self.result(enc, log, avoidance=True, wall_s=time.perf_counter() - t0)
            return FaultRun(label, enc.index, enc.kind, result, pipeline.fault_counters)
        except Exception as exc:  # a failed flight is the campaign's finding, not its end
            counters = pipeline.fault_counters if pipeline is not None else FaultCounters()
            return FaultRun(label, enc.index, enc.kind, None, counters, _where(exc))
