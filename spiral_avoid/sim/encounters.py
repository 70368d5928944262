"""Constant-velocity intruders and the encounter generator of Section V.A / Table II.

Every encounter is relative to the own vehicle's *unavoided* path (straight and level at ``v``
along its initial heading). Three kinds:

* ``collision``: the intruder coincides with the unavoided own vehicle at ``t_cpa`` (miss 0);
* ``non-collision``: at ``t_cpa`` the intruder passes a miss distance
  ``d ~ U[miss_distance_min, miss_distance_max]`` (default [0.5, 2.5] m) away, along a uniformly
  random direction perpendicular to the relative velocity, so ``d`` is exactly the unavoided
  minimum range. The lower bound is twice the 0.25 m collision radius; the upper bound is just
  beyond the VPC's reference range ``r* = 2 m``, so the intruder still passes close enough to be
  a conflict worth avoiding;
* ``random``: ``r0 ~ U[r0_min, r0_max]`` along a uniformly random direction, velocity drawn as the
  model says, resampled until the unavoided closest approach lies in ``[t_cpa_min, t_cpa_max]``.

How t_cpa, r0 and the intruder velocity are drawn jointly is the *encounter model*
(``EncounterConfig.model``, parameter ``encounter_model``). Section III.B moves the object frame
"with a constant velocity v_t and fixed heading Phi" (level flight, beta = 0), Table II gives
``t_cpa in [5, 55] s``, ``r0 in [0, 40] m``, ``v_t in [-0.5, 0.5] m/s``, and Section V.A says
"all encounters were bounded by the time to closest approach t_cpa, initial range r0 and object
velocity". The models:

* ``level`` (the default, the ``paper`` campaign mix): ``t_cpa ~ U[t_cpa_min, t_cpa_max]`` and
  ``r0 ~ U[r0_min, r0_max]`` are drawn, as the two encounter ranges of Table II; the heading of
  the relative velocity ``chi ~ U[0, 2 pi)`` (level); the relative velocity is then implied
  (``|v_rel| = sqrt(r0^2 - d^2) / t_cpa``) and the object velocity is the bound: a draw whose
  intruder speed ``|v_own + v_rel|`` exceeds ``intruder_speed_max`` is rejected. The intruder flies
  level (its velocity has no vertical component); a non-collision intruder may fly at another
  height (its miss direction is random around the relative velocity).
* ``level-speed``: the intruder's signed speed ``u ~ U[-v_max, v_max]`` along a heading
  ``Phi ~ U[0, 2 pi)`` and ``t_cpa`` are drawn, ``r0`` follows from them and a draw with ``r0``
  outside its range is rejected. This reading puts many collision encounters within 3 m
  (slow relative speeds): it is kept as the ``paper-speed`` campaign mix.
* ``per-axis-3d``: ``v_t ~ U[-v_max, v_max]^3`` (a vertical component too), ``t_cpa`` drawn, ``r0``
  derived and bounded: the project's first reading, kept as the ``stress-3d`` stress mix. Its draws
  are unchanged from that reading.

``r0_min`` is 0.3 m by default: Table II's lower bound 0 would start some encounters inside the
0.25 m collision radius, i.e. collided before anything is seen. The run lasts
``t_cpa + duration_margin_s`` (15 s by default) so the stopping criterion has time to fire after
the closest approach.

Seeds: one integer per encounter recreates it and its simulation noise. A campaign derives the
seed of encounter ``i`` from ``SeedSequence(campaign_seed, spawn_key=(i,))``, so results do not
depend on how encounters are shared among workers. Use :func:`plant_rng`, :func:`camera_rng` and
:func:`size_rng` for the simulation's generators.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from spiral_avoid.core.errors import InvalidInputError, ParameterError

Vec3 = NDArray[np.float64]
Triple = tuple[float, float, float]
EncounterKind = Literal["collision", "non-collision", "random"]
EncounterModel = Literal["level", "level-speed", "per-axis-3d"]

KINDS: tuple[str, ...] = ("collision", "non-collision", "random")
MODELS: tuple[str, ...] = ("level", "level-speed", "per-axis-3d")
MIX_MODELS: dict[str, str] = {"paper": "level", "paper-speed": "level-speed", "stress-3d": "per-axis-3d"}
"""Campaign mixes of half collision, half non-collision encounters, and the model each uses."""
MIXES: tuple[str, ...] = (*MIX_MODELS, "collision", "non-collision", "random")

# Stream keys under an encounter seed: geometry, plant noise, camera noise, apparent-size noise.
_GEOMETRY_STREAM = 0
_PLANT_STREAM = 1
_CAMERA_STREAM = 2
_SIZE_STREAM = 3
_MAX_ATTEMPTS = 100_000


@dataclass(frozen=True)
class EncounterConfig:
    """Encounter sampling bounds (SI units). Defaults mirror ``params/spiral_avoid.yaml``."""

    t_cpa_min_s: float = 5.0
    t_cpa_max_s: float = 55.0
    r0_min_m: float = 0.3
    r0_max_m: float = 40.0
    intruder_speed_max_mps: float = 0.5
    miss_distance_min_m: float = 0.5
    miss_distance_max_m: float = 2.5
    duration_margin_s: float = 15.0
    own_speed_mps: float = 0.1
    own_initial_position_ned_m: Triple = (0.0, 0.0, -10.0)
    own_initial_heading_rad: float = 0.0
    model: str = "level"

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> EncounterConfig:
        """Build from ``load_params()["quadrotor_sim"]`` (the common ``/**`` keys merged in)."""
        try:
            pos = [float(v) for v in p["own_initial_position_ned_m"]]
            cfg = cls(
                t_cpa_min_s=float(p["t_cpa_min_s"]),
                t_cpa_max_s=float(p["t_cpa_max_s"]),
                r0_min_m=float(p["r0_min_m"]),
                r0_max_m=float(p["r0_max_m"]),
                intruder_speed_max_mps=float(p["intruder_speed_max_mps"]),
                miss_distance_min_m=float(p["miss_distance_min_m"]),
                miss_distance_max_m=float(p["miss_distance_max_m"]),
                duration_margin_s=float(p["duration_margin_s"]),
                own_speed_mps=float(p["forward_speed_mps"]),
                own_initial_position_ned_m=(pos[0], pos[1], pos[2]),
                own_initial_heading_rad=float(p["own_initial_heading_rad"]),
                model=str(p.get("encounter_model", "level")),
            )
        except KeyError as exc:
            raise ParameterError(f"quadrotor_sim: missing encounter parameter {exc}") from exc
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Raise :class:`ParameterError` on empty or inverted ranges."""
        if not 0.0 <= self.t_cpa_min_s <= self.t_cpa_max_s:
            raise ParameterError("quadrotor_sim: need 0 <= t_cpa_min_s <= t_cpa_max_s")
        if not 0.0 <= self.r0_min_m < self.r0_max_m:
            raise ParameterError("quadrotor_sim: need 0 <= r0_min_m < r0_max_m")
        if not 0.0 <= self.miss_distance_min_m <= self.miss_distance_max_m:
            raise ParameterError("quadrotor_sim: need 0 <= miss_distance_min_m <= miss_distance_max_m")
        if self.model not in MODELS:
            known = ", ".join(MODELS)
            raise ParameterError(f"quadrotor_sim: encounter_model must be one of {known} (got {self.model!r})")


@dataclass(frozen=True)
class Intruder:
    """Constant-velocity point intruder (NED, m and m/s)."""

    position0_ned: Triple
    velocity_ned: Triple

    def position_at(self, t_s: float) -> Vec3:
        """Position at time ``t_s`` after the start, m."""
        return np.asarray(self.position0_ned, dtype=float) + t_s * np.asarray(self.velocity_ned)


@dataclass(frozen=True)
class Encounter:
    """One encounter; :meth:`to_json` / :meth:`from_json` round-trip it exactly.

    ``miss_distance_m`` and ``t_cpa_s`` describe the unavoided geometry (both vehicles straight);
    ``seed`` recreates the geometry and the simulation noise (:func:`plant_rng`, :func:`camera_rng`).
    """

    kind: str
    seed: int
    t_cpa_s: float
    r0_m: float
    miss_distance_m: float
    duration_s: float
    own_position_ned: Triple
    own_heading_rad: float
    own_speed_mps: float
    intruder_position_ned: Triple
    intruder_velocity_ned: Triple
    index: int = 0
    campaign_seed: int | None = None

    @property
    def intruder(self) -> Intruder:
        """The intruder's constant-velocity trajectory."""
        return Intruder(self.intruder_position_ned, self.intruder_velocity_ned)

    @property
    def own_velocity_ned(self) -> Vec3:
        """Unavoided own velocity (level, along the initial heading), m/s."""
        return self.own_speed_mps * np.array(
            [math.cos(self.own_heading_rad), math.sin(self.own_heading_rad), 0.0]
        )

    def intruder_position_at(self, t_s: float) -> Vec3:
        """Intruder position at ``t_s``, m (NED)."""
        return self.intruder.position_at(t_s)

    def own_unavoided_position_at(self, t_s: float) -> Vec3:
        """Own position at ``t_s`` if it never manoeuvres, m (NED)."""
        return np.asarray(self.own_position_ned, dtype=float) + t_s * self.own_velocity_ned

    def to_dict(self) -> dict[str, Any]:
        """Plain ``dict`` (vectors as lists) for JSON."""
        d = asdict(self)
        for key in ("own_position_ned", "intruder_position_ned", "intruder_velocity_ned"):
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Encounter:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise :class:`InvalidInputError`."""
        names = {f.name for f in fields(cls)}
        required = {f.name for f in fields(cls) if f.name not in ("index", "campaign_seed")}
        unknown, missing = set(d) - names, required - set(d)
        if unknown or missing:
            raise InvalidInputError(
                f"encounter: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}"
            )
        if d["kind"] not in KINDS:
            raise InvalidInputError(f"encounter: unknown kind {d['kind']!r}")

        def triple(key: str) -> Triple:
            v = [float(x) for x in d[key]]
            if len(v) != 3:
                raise InvalidInputError(f"encounter: '{key}' needs 3 components")
            return (v[0], v[1], v[2])

        cs = d.get("campaign_seed")
        return cls(
            kind=str(d["kind"]),
            seed=int(d["seed"]),
            t_cpa_s=float(d["t_cpa_s"]),
            r0_m=float(d["r0_m"]),
            miss_distance_m=float(d["miss_distance_m"]),
            duration_s=float(d["duration_s"]),
            own_position_ned=triple("own_position_ned"),
            own_heading_rad=float(d["own_heading_rad"]),
            own_speed_mps=float(d["own_speed_mps"]),
            intruder_position_ned=triple("intruder_position_ned"),
            intruder_velocity_ned=triple("intruder_velocity_ned"),
            index=int(d.get("index", 0)),
            campaign_seed=None if cs is None else int(cs),
        )

    def to_json(self) -> str:
        """JSON text (floats printed with ``repr``, so they parse back bit-identically)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Encounter:
        """Inverse of :meth:`to_json`."""
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"encounter: not valid JSON ({exc})") from exc
        if not isinstance(d, dict):
            raise InvalidInputError("encounter: JSON must be an object")
        return cls.from_dict(d)


def _stream(seed: int, key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(key,)))


def plant_rng(enc: Encounter) -> np.random.Generator:
    """The generator for the plant's disturbances of this encounter."""
    return _stream(enc.seed, _PLANT_STREAM)


def camera_rng(enc: Encounter) -> np.random.Generator:
    """The generator for the camera's feature noise of this encounter."""
    return _stream(enc.seed, _CAMERA_STREAM)


def size_rng(enc: Encounter) -> np.random.Generator:
    """The generator for the camera's apparent-size noise (its own stream: bearings are unchanged)."""
    return _stream(enc.seed, _SIZE_STREAM)


def campaign_encounter_seed(campaign_seed: int, index: int) -> int:
    """Seed of encounter ``index`` of a campaign: a 63-bit integer (fits a ROS int64 parameter)."""
    words = np.random.SeedSequence(campaign_seed, spawn_key=(index,)).generate_state(2, np.uint32)
    return (int(words[0]) << 31) ^ int(words[1])


def _triple(v: Vec3) -> Triple:
    return (float(v[0]), float(v[1]), float(v[2]))


def _unit_perpendicular(v: Vec3, angle: float) -> Vec3:
    """Unit vector perpendicular to ``v`` at ``angle`` around it."""
    vh = v / np.linalg.norm(v)
    axis = np.zeros(3)
    axis[int(np.argmin(np.abs(vh)))] = 1.0
    e1 = np.cross(vh, axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(vh, e1)
    return np.asarray(math.cos(angle) * e1 + math.sin(angle) * e2, dtype=float)


def _cpa(rel_pos: Vec3, rel_vel: Vec3) -> float:
    """Unconstrained time of closest approach of ``rel_pos + t rel_vel``, s (-inf .. inf)."""
    vv = float(rel_vel @ rel_vel)
    return 0.0 if vv == 0.0 else -float(rel_pos @ rel_vel) / vv


Draw = tuple[float, float, float, Vec3, Vec3]
"""(t_cpa s, r0 m, miss distance m, relative position at t = 0, intruder velocity), NED."""


def _draw_per_axis_3d(kind: str, rng: np.random.Generator, cfg: EncounterConfig, v_own: Vec3) -> Draw | None:
    """``per-axis-3d``: v_t per NED axis, t_cpa drawn, r0 derived (``random``: r0 drawn, t_cpa derived)."""
    vmax = cfg.intruder_speed_max_mps
    v_t = rng.uniform(-vmax, vmax, 3)
    v_rel = v_t - v_own
    if kind == "random":
        r0 = float(rng.uniform(cfg.r0_min_m, cfg.r0_max_m))
        u = rng.standard_normal(3)
        nu = float(np.linalg.norm(u))
        if nu < 1e-12 or r0 <= 0.0:
            return None
        rel0 = r0 * u / nu
        t_cpa = _cpa(rel0, v_rel)
        if not cfg.t_cpa_min_s <= t_cpa <= cfg.t_cpa_max_s:
            return None
        return t_cpa, r0, float(np.linalg.norm(rel0 + t_cpa * v_rel)), rel0, v_t
    t_cpa = float(rng.uniform(cfg.t_cpa_min_s, cfg.t_cpa_max_s))
    if kind == "collision":
        miss, offset = 0.0, np.zeros(3)
    else:
        miss = float(rng.uniform(cfg.miss_distance_min_m, cfg.miss_distance_max_m))
        angle = float(rng.uniform(0.0, 2.0 * math.pi))
        if float(np.linalg.norm(v_rel)) < 1e-9:
            return None
        offset = miss * _unit_perpendicular(v_rel, angle)
    rel0 = offset - t_cpa * v_rel  # relative position at t_cpa is ``offset``; back-propagate to t = 0
    return t_cpa, float(np.linalg.norm(rel0)), miss, rel0, v_t


def _level(angle: float) -> Vec3:
    return np.array([math.cos(angle), math.sin(angle), 0.0])


def _miss_offset(kind: str, rng: np.random.Generator, cfg: EncounterConfig, v_rel_dir: Vec3) -> tuple[float, Vec3]:
    """Miss distance and the relative position at t_cpa: 0 for a collision, else ``d`` at a random
    angle around the (level) relative velocity: horizontal at 0 and pi, vertical at +-pi/2."""
    if kind == "collision":
        return 0.0, np.zeros(3)
    miss = float(rng.uniform(cfg.miss_distance_min_m, cfg.miss_distance_max_m))
    angle = float(rng.uniform(0.0, 2.0 * math.pi))
    lateral = np.array([-v_rel_dir[1], v_rel_dir[0], 0.0])
    return miss, miss * (math.cos(angle) * lateral + math.sin(angle) * np.array([0.0, 0.0, 1.0]))


def _draw_level(kind: str, rng: np.random.Generator, cfg: EncounterConfig, v_own: Vec3) -> Draw | None:
    """``level``: t_cpa and r0 drawn, the level relative velocity implied, bounded by the speed."""
    if kind == "random":
        return _draw_level_random(rng, cfg, v_own)
    t_cpa = float(rng.uniform(cfg.t_cpa_min_s, cfg.t_cpa_max_s))
    r0 = float(rng.uniform(cfg.r0_min_m, cfg.r0_max_m))
    chi = float(rng.uniform(0.0, 2.0 * math.pi))
    direction = _level(chi)
    miss, offset = _miss_offset(kind, rng, cfg, direction)
    if r0 <= miss or t_cpa <= 0.0:
        return None
    v_rel = direction * (math.sqrt(r0 * r0 - miss * miss) / t_cpa)
    v_t = v_own + v_rel
    v_t[2] = 0.0
    if float(np.linalg.norm(v_t)) > cfg.intruder_speed_max_mps:
        return None
    return t_cpa, r0, miss, offset - t_cpa * v_rel, v_t


def _draw_level_speed(kind: str, rng: np.random.Generator, cfg: EncounterConfig, v_own: Vec3) -> Draw | None:
    """``level-speed``: signed speed along a heading and t_cpa drawn, r0 derived and bounded."""
    if kind == "random":
        return _draw_level_random(rng, cfg, v_own)
    v_t = float(rng.uniform(-cfg.intruder_speed_max_mps, cfg.intruder_speed_max_mps)) * _level(
        float(rng.uniform(0.0, 2.0 * math.pi))
    )
    t_cpa = float(rng.uniform(cfg.t_cpa_min_s, cfg.t_cpa_max_s))
    v_rel = v_t - v_own
    speed = float(np.linalg.norm(v_rel))
    if speed < 1e-9:
        return None
    miss, offset = _miss_offset(kind, rng, cfg, v_rel / speed)
    rel0 = offset - t_cpa * v_rel
    return t_cpa, float(np.linalg.norm(rel0)), miss, rel0, v_t


def _draw_level_random(rng: np.random.Generator, cfg: EncounterConfig, v_own: Vec3) -> Draw | None:
    """``random`` kind of the level models: r0 along a level bearing, level v_t, t_cpa bounded."""
    r0 = float(rng.uniform(cfg.r0_min_m, cfg.r0_max_m))
    rel0 = r0 * _level(float(rng.uniform(0.0, 2.0 * math.pi)))
    v_t = float(rng.uniform(-cfg.intruder_speed_max_mps, cfg.intruder_speed_max_mps)) * _level(
        float(rng.uniform(0.0, 2.0 * math.pi))
    )
    v_rel = v_t - v_own
    t_cpa = _cpa(rel0, v_rel)
    if r0 <= 0.0 or not cfg.t_cpa_min_s <= t_cpa <= cfg.t_cpa_max_s:
        return None
    return t_cpa, r0, float(np.linalg.norm(rel0 + t_cpa * v_rel)), rel0, v_t


_DRAWS = {"level": _draw_level, "level-speed": _draw_level_speed, "per-axis-3d": _draw_per_axis_3d}


def generate_encounter(
    kind: str,
    rng_or_seed: np.random.Generator | int,
    cfg: EncounterConfig | None = None,
    *,
    index: int = 0,
    campaign_seed: int | None = None,
) -> Encounter:
    """Sample one encounter of ``kind`` with ``cfg.model``. An integer seed is stored in the
    encounter as is; a generator contributes a fresh 63-bit seed drawn from it."""
    if kind not in KINDS:
        raise InvalidInputError(f"unknown encounter kind {kind!r} (known: {', '.join(KINDS)})")
    cfg = cfg or EncounterConfig()
    cfg.validate()
    if isinstance(rng_or_seed, np.random.Generator):
        seed = int(rng_or_seed.integers(0, 2**63 - 1))
    else:
        seed = int(rng_or_seed)
    rng = _stream(seed, _GEOMETRY_STREAM)
    p_own = np.asarray(cfg.own_initial_position_ned_m, dtype=float)
    psi = cfg.own_initial_heading_rad
    v_own = cfg.own_speed_mps * _level(psi)
    draw = _DRAWS[cfg.model]
    for _ in range(_MAX_ATTEMPTS):
        got = draw(kind, rng, cfg, v_own)
        if got is None:
            continue
        t_cpa, r0, miss, rel0, v_t = got
        if not cfg.r0_min_m <= r0 <= cfg.r0_max_m:
            continue
        return Encounter(
            kind=kind,
            seed=seed,
            t_cpa_s=t_cpa,
            r0_m=r0,
            miss_distance_m=miss,
            duration_s=t_cpa + cfg.duration_margin_s,
            own_position_ned=_triple(p_own),
            own_heading_rad=psi,
            own_speed_mps=cfg.own_speed_mps,
            intruder_position_ned=_triple(p_own + rel0),
            intruder_velocity_ned=_triple(v_t),
            index=index,
            campaign_seed=campaign_seed,
        )
    raise ParameterError(f"no {kind} encounter satisfies the bounds after {_MAX_ATTEMPTS} draws")


def campaign_kinds(mix: str, n: int) -> list[str]:
    """Kinds of a campaign's ``n`` encounters. ``paper``, ``paper-speed`` and ``stress-3d`` alternate
    collision (even indices) and non-collision (odd), i.e. ceil(n/2) and floor(n/2), so any prefix
    stays balanced."""
    if mix not in MIXES:
        raise InvalidInputError(f"unknown campaign mix {mix!r} (known: {', '.join(MIXES)})")
    if n < 0:
        raise InvalidInputError(f"campaign size must be >= 0, got {n}")
    if mix in MIX_MODELS:
        return ["collision" if i % 2 == 0 else "non-collision" for i in range(n)]
    return [mix] * n


def generate_campaign(
    mix: str, n: int, seed: int, cfg: EncounterConfig | None = None
) -> list[Encounter]:
    """``n`` encounters of ``mix``; encounter ``i`` depends only on (``seed``, ``i``, ``mix``).

    ``cfg`` defaults to the ``quadrotor_sim`` section of the project's parameter files. The mixes
    ``paper``, ``paper-speed`` and ``stress-3d`` set its model (:data:`MIX_MODELS`); the kind mixes
    (``collision``, ``non-collision``, ``random``) use ``cfg.model``.
    """
    if cfg is None:
        from spiral_avoid.core.params import load_params

        cfg = EncounterConfig.from_params(load_params()["quadrotor_sim"])
    if mix in MIX_MODELS:
        cfg = replace(cfg, model=MIX_MODELS[mix])
    return [
        generate_encounter(
            kind, campaign_encounter_seed(seed, i), cfg, index=i, campaign_seed=seed
        )
        for i, kind in enumerate(campaign_kinds(mix, n))
    ]


def unavoided_cpa(enc: Encounter) -> tuple[float, float]:
    """(time, range) of the closest approach with both flying straight, time clipped to
    ``[0, duration_s]``; analytic."""
    rel0 = np.asarray(enc.intruder_position_ned) - np.asarray(enc.own_position_ned)
    v_rel = np.asarray(enc.intruder_velocity_ned) - enc.own_velocity_ned
    t = min(max(_cpa(rel0, v_rel), 0.0), enc.duration_s)
    return t, float(np.linalg.norm(rel0 + t * v_rel))


def unavoided_min_range(enc: Encounter) -> float:
    """Minimum range over the encounter with both flying straight (no avoidance), m."""
    return unavoided_cpa(enc)[1]
