"""Threshold sweeps: one encounter set flown under a grid of parameter settings (``--sweep``).

``--sweep KEY=V1,V2,...`` is repeatable; the grid is the cartesian product of every axis, flown on
the same encounters (same ``--mix``, ``--encounters``, ``--seed``, so the same per-encounter
seeds). ``KEY`` is

- ``eta``: the decision threshold ``eta = feature_bound_rad * rate_bound_radps`` (rad^2/s); a value
  ``v`` sets ``rate_bound_radps = v / feature_bound_rad`` and keeps ``feature_bound_rad``. Both are the
  paper's uncertainty bounds vs_s and vs_sdot, one value for every node (``/**``): a swept vs_sdot is
  also the decision-rate std at which ``feature_ingest``'s filter is ready, so k_d moves with it, as one
  assumption of the paper should (any common key swept as ``section.key`` is set for every node);
- ``epsilon``: the stopping threshold, ``resolution_supervisor.epsilon``;
- any ``section.key`` of the loaded parameters (int, float, bool or string), e.g.
  ``resolution_supervisor.lambda=0.05,0.1``. A string's allowed values are checked by the code that
  reads it, when flown.

Every setting is checked as a parameter file would be (range, type, cross-field checks). The
paper's setting (eta = 0.04 * 0.04 = 0.0016, epsilon = 0.15, every other swept key at its loaded
value) is always reported as the reference; it is flown as an extra setting when the grid lacks it.
The no-avoidance baseline cannot depend on the thresholds, so it is flown once (once per distinct
value of any swept key that can affect regular control).

Outputs: ``sweep.csv``, ``sweep.json``, ``operating_curve.png`` (x = P(unsuccessful resolution),
y = P(collision), one point per setting) and ``encounters.jsonl``. Probabilities are over all
encounters of a group (collision, non-collision, random, all pooled) with Wilson 95 % intervals.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from spiral_avoid.campaign.encounter_run import EncounterResult
from spiral_avoid.campaign.engines import Job, Overrides, iter_local, iter_ray, override_key
from spiral_avoid.campaign.operating_curve import CurvePoint, plot_operating_curve
from spiral_avoid.campaign.report import TYPE_KEYS, write_summary
from spiral_avoid.campaign.stats import wilson
from spiral_avoid.core.decision import DecisionConfig
from spiral_avoid.core.errors import SpiralAvoidError
from spiral_avoid.core.params import (
    COMMON,
    ONE_VALUE_KEYS,
    ParamSpec,
    ParamValue,
    load_params,
    spec_for,
    validate_value,
)
from spiral_avoid.core.rates import RateFilterConfig
from spiral_avoid.core.supervisor import SupervisorConfig
from spiral_avoid.core.vpc_model import VPCConfig
from spiral_avoid.sim.camera import CameraConfig
from spiral_avoid.sim.encounters import Encounter, generate_campaign
from spiral_avoid.sim.plant import PlantConfig

Params = dict[str, dict[str, Any]]

ETA = "eta"
EPSILON = "epsilon"
DECISION = "avoidance_decision"
FEATURE_BOUND = (DECISION, "feature_bound_rad")
RATE_BOUND = (DECISION, "rate_bound_radps")
EPSILON_KEY = ("resolution_supervisor", "epsilon")
ALIASES: dict[str, tuple[str, str]] = {EPSILON: EPSILON_KEY}
ALIAS_NAMES = {v: k for k, v in ALIASES.items()}
PAPER_ETA = 0.04 * 0.04  # vs_s * vs_sdot of Table II, rad^2/s
PAPER_EPSILON = 0.15
ETA_MAPPING = "eta = feature_bound_rad * rate_bound_radps; a swept eta sets rate_bound_radps = eta / feature_bound_rad"
# Keys that cannot change a flight without avoidance (the decision and the stop never run).
BASELINE_FREE_SECTIONS = frozenset({DECISION})
BASELINE_FREE_KEYS = frozenset({EPSILON_KEY, ("resolution_supervisor", "lambda")})
"""With :data:`~spiral_avoid.core.params.ONE_VALUE_KEYS` (vs_s, vs_sdot: the filter's and the decision's,
in every section), the keys a flight without avoidance never reads."""
# quadrotor_sim keys read only when generating encounters: the sweep flies one fixed encounter set.
ENCOUNTER_KEYS = frozenset({
    "t_cpa_min_s", "t_cpa_max_s", "r0_min_m", "r0_max_m", "intruder_speed_max_mps", "miss_distance_min_m",
    "miss_distance_max_m", "duration_margin_s", "own_initial_position_ned_m", "own_initial_heading_rad",
    "encounter_model",
})
GROUP_NAMES = {"collision": "collision", "non_collision": "non-collision", "random": "random", "all": "all"}
REL_TOL = 1e-9

SWEEP_HELP = (
    "threshold sweep axis KEY=V1,V2,... (repeat the option for more axes; the grid is their "
    "cartesian product, flown on the same encounters). KEY: eta (decision threshold "
    "feature_bound_rad * rate_bound_radps, rad^2/s: eta=v sets avoidance_decision.rate_bound_radps = "
    "v / feature_bound_rad, feature_bound_rad kept), epsilon (resolution_supervisor.epsilon) or any "
    "section.key of the parameters, e.g. resolution_supervisor.lambda=0.05,0.1. The paper setting "
    "(eta=0.0016, epsilon=0.15) is always reported, flown as an extra setting if the grid lacks it; "
    "the no-avoidance baseline is flown once. Writes sweep.csv, sweep.json and operating_curve.png "
    "(--plots 0: no plot) to --out. Example: --sweep eta=0.0016,0.0032,0.0064 --sweep epsilon=0.05,0.15,0.3"
)


@dataclass(frozen=True)
class Axis:
    """One swept parameter: its name as reported (``eta``, ``epsilon`` or ``section.key``) and values."""

    name: str
    target: tuple[str, str]  # the parameter it sets (eta: rate_bound_radps)
    values: tuple[ParamValue, ...]


@dataclass(frozen=True)
class Setting:
    """One grid point: swept values, resolved and validated params, minimal overrides, flags."""

    index: int
    values: dict[str, ParamValue]
    params: Params
    overrides: Overrides
    paper: bool
    in_grid: bool

    @property
    def label(self) -> str:
        """``eta=0.0016 epsilon=0.15`` (the swept values)."""
        return " ".join(f"{k}={fmt(v)}" for k, v in self.values.items())

    @property
    def eta(self) -> float:
        """Effective eta = feature_bound_rad * rate_bound_radps, rad^2/s."""
        return DecisionConfig.from_params(self.params[DECISION]).eta

    @property
    def epsilon(self) -> float:
        """Effective stopping threshold."""
        return float(self.params[EPSILON_KEY[0]][EPSILON_KEY[1]])


def fmt(v: Any) -> str:
    """Short text of a parameter value (12 significant digits for floats)."""
    return f"{v:.12g}" if isinstance(v, float) else str(v)


# ---------------------------------------------------------------------------------------- grid


def _target(name: str, params: Params) -> tuple[str, str]:
    if name == ETA:
        return RATE_BOUND
    if name in ALIASES:
        return ALIASES[name]
    section, dot, key = name.partition(".")
    if not dot or section not in params or key not in params[section]:
        known = ", ".join(sorted(params))
        raise SpiralAvoidError(
            f"--sweep: unknown parameter '{name}' (use eta, epsilon or section.key; sections: {known})"
        )
    if section == "quadrotor_sim" and key in ENCOUNTER_KEYS:
        raise SpiralAvoidError(f"--sweep: '{name}' only shapes the generated encounters, which a sweep keeps fixed")
    if key in COMMON:  # one value for every node: whichever section names it, it is the same parameter
        return DECISION, key
    return section, key


def _spec(name: str, target: tuple[str, str]) -> ParamSpec:
    if name == ETA:
        return ParamSpec("float", 0.0, None, "rad^2/s", "eta")
    spec = spec_for(*target)
    if spec is None or spec.kind not in ("float", "int", "bool", "str"):
        raise SpiralAvoidError(f"--sweep: '{name}' is a list parameter and cannot be swept")
    return spec


def _parse_value(name: str, text: str, spec: ParamSpec) -> ParamValue:
    t = text.strip()
    if spec.kind == "str":
        if not t:
            raise SpiralAvoidError(f"--sweep {name}: empty value")
        return t
    if spec.kind == "bool":
        if t.lower() not in ("true", "false"):
            raise SpiralAvoidError(f"--sweep {name}: '{text}' is not true or false")
        return t.lower() == "true"
    try:
        v = float(t)
    except ValueError:
        raise SpiralAvoidError(f"--sweep {name}: cannot parse '{text}' as a number") from None
    if not math.isfinite(v):
        raise SpiralAvoidError(f"--sweep {name}: value '{text}' is not finite")
    return validate_value(f"--sweep {name}", name.rpartition(".")[2], v, spec)


def parse_axis(text: str, params: Params) -> Axis:
    """``KEY=V1,V2,...`` -> :class:`Axis`; raises :class:`SpiralAvoidError` (one line) when invalid."""
    name, eq, raw = text.partition("=")
    name = name.strip()
    if not eq or not name or not raw.strip():
        raise SpiralAvoidError(f"--sweep: expected KEY=V1,V2,... (got '{text}')")
    target = _target(name, params)
    spec = _spec(name, target)
    values = tuple(_parse_value(name, part, spec) for part in raw.split(","))
    dup = sorted({fmt(v) for v in values if values.count(v) > 1})
    if dup:
        raise SpiralAvoidError(f"--sweep {name}: duplicate value(s) {', '.join(dup)}")
    return Axis(ETA if name == ETA else ALIAS_NAMES.get(target, name), target, values)


def parse_grid(texts: Sequence[str], params: Params) -> list[Axis]:
    """All ``--sweep`` axes; the same parameter twice (also via an alias, or eta with rate_bound_radps)
    is an error."""
    axes = [parse_axis(t, params) for t in texts]
    for a in axes:
        same = [b.name for b in axes if b.target == a.target]
        if len(same) > 1:
            hint = "; eta sets rate_bound_radps" if ETA in same and len(set(same)) > 1 else ""
            raise SpiralAvoidError(f"--sweep: '{a.target[0]}.{a.target[1]}' is swept more than once "
                                   f"({', '.join(same)}{hint})")
    return axes


# ------------------------------------------------------------------------------------ settings


def _overrides(values: Mapping[str, ParamValue], axes: Sequence[Axis], base: Params) -> Overrides:
    ov: Overrides = {}
    by_name = {a.name: a for a in axes}
    for name, v in values.items():
        if name != ETA:
            s, k = by_name[name].target if name in by_name else ALIASES[name]
            ov.setdefault(s, {})[k] = v
    if ETA in values:
        swept_fb = ov.get(DECISION, {})
        fb = float(swept_fb[FEATURE_BOUND[1]] if FEATURE_BOUND[1] in swept_fb else base[DECISION][FEATURE_BOUND[1]])
        if fb <= 0.0:
            raise SpiralAvoidError("--sweep eta needs avoidance_decision.feature_bound_rad > 0 "
                                   "(rate_bound_radps = eta / feature_bound_rad)")
        eta = values[ETA]
        assert isinstance(eta, float)
        ov.setdefault(DECISION, {})[RATE_BOUND[1]] = eta / fb
    return _common_everywhere(ov, base)


def _common_everywhere(ov: Overrides, base: Params) -> Overrides:
    """``ov`` with each common key (``/**``: the same for every node, e.g. vs_s and vs_sdot, which the feature
    filter and the decision share) set in every node section, whichever section the axis named."""
    out: Overrides = {s: dict(kv) for s, kv in ov.items()}
    for kv in ov.values():
        for k, v in kv.items():
            if k in COMMON:
                for section in base:
                    out.setdefault(section, {})[k] = v
    return out


def check_params(params: Params) -> None:
    """Build every configuration a flight builds (cheap ones; not the VPC itself): cross-field checks."""
    VPCConfig.from_params(params["vpc_controller"])
    DecisionConfig.from_params(params[DECISION])
    SupervisorConfig.from_params(params["resolution_supervisor"], params["vpc_controller"])
    RateFilterConfig.from_params(params["feature_ingest"])
    PlantConfig.from_params(params["quadrotor_sim"])
    CameraConfig.from_params(params["quadrotor_sim"])


def resolve(
    values: Mapping[str, ParamValue],
    axes: Sequence[Axis],
    base: Params,
    paths: Sequence[Path] | None,
    switches: Overrides | None = None,
) -> tuple[Params, Overrides]:
    """Validated parameters of one setting and its overrides (only the keys that differ from ``base``)."""
    label = " ".join(f"{k}={fmt(v)}" for k, v in values.items())
    ov = _overrides(values, axes, base)
    merged: Overrides = {s: dict(kv) for s, kv in (switches or {}).items()}
    for s, kv in ov.items():
        merged.setdefault(s, {}).update(kv)
    try:
        params = load_params(paths, overrides=merged)
        check_params(params)
    except (SpiralAvoidError, ValueError, KeyError) as exc:
        suffix = f" ({ETA_MAPPING})" if ETA in values else ""
        raise SpiralAvoidError(f"--sweep setting {label}: {exc}{suffix}".replace("\n", " ")) from None
    minimal: Overrides = {}
    for s, kv in ov.items():
        for k in kv:
            if params[s][k] != base[s][k]:
                minimal.setdefault(s, {})[k] = params[s][k]
    return params, minimal


def paper_values(axes: Sequence[Axis], base: Params) -> dict[str, ParamValue]:
    """The reference setting: eta 0.0016, epsilon 0.15, every other swept key at its loaded value."""
    paper: dict[str, ParamValue] = {ETA: PAPER_ETA, EPSILON: PAPER_EPSILON}
    vals: dict[str, ParamValue] = {}
    for a in axes:
        if a.name in paper:
            vals[a.name] = paper[a.name]
        elif a.target != RATE_BOUND:  # a swept rate_bound_radps is set by eta
            vals[a.name] = base[a.target[0]][a.target[1]]
    return {**vals, **paper}


def same_params(a: Params, b: Params) -> bool:
    """Equal parameters, floats within a relative 1e-9 (0.04 * 0.04 is 0.0016 to the last bits)."""
    for s, kv in a.items():
        for k, v in kv.items():
            w = b[s][k]
            if isinstance(v, float) and isinstance(w, float):
                if not math.isclose(v, w, rel_tol=REL_TOL, abs_tol=1e-15):
                    return False
            elif v != w:
                return False
    return True


def build_settings(
    axes: Sequence[Axis], base: Params, paths: Sequence[Path] | None, switches: Overrides | None = None
) -> list[Setting]:
    """The grid (cartesian product, first axis slowest) plus the paper setting when it is missing.
    ``switches`` (the campaign's named switches, already in ``base``) apply to every setting."""
    settings: list[Setting] = []
    ref_values = paper_values(axes, base)
    ref_params, ref_ov = resolve(ref_values, axes, base, paths, switches)
    for combo in itertools.product(*(a.values for a in axes)):
        values = {a.name: v for a, v in zip(axes, combo, strict=True)}
        params, ov = resolve(values, axes, base, paths, switches)
        settings.append(Setting(len(settings), values, params, ov, same_params(params, ref_params), True))
    if not any(s.paper for s in settings):
        settings.append(Setting(len(settings), ref_values, ref_params, ref_ov, True, False))
    return settings


def baseline_overrides(ov: Overrides) -> Overrides:
    """The part of ``ov`` that can change a flight without avoidance."""
    out: Overrides = {}
    for s, kv in ov.items():
        for k, v in kv.items():
            if s not in BASELINE_FREE_SECTIONS and (s, k) not in BASELINE_FREE_KEYS and k not in ONE_VALUE_KEYS:
                out.setdefault(s, {})[k] = v
    return out


# ----------------------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class Plan:
    """Jobs and, per job, what it belongs to: ``("setting", i)`` or ``("baseline", group)``."""

    jobs: list[Job]
    owners: list[tuple[str, int]]
    baselines: list[Overrides]  # one override set per baseline group
    baseline_of: list[int]  # per setting, its baseline group (-1: no baseline)


def plan_jobs(encounters: Sequence[Encounter], settings: Sequence[Setting], *, baseline: bool) -> Plan:
    """Every setting's avoidance flights, then each baseline group's flights once."""
    jobs: list[Job] = []
    owners: list[tuple[str, int]] = []
    dicts = [e.to_dict() for e in encounters]
    for s in settings:
        jobs += [(d, True, s.overrides) for d in dicts]
        owners += [("setting", s.index)] * len(dicts)
    groups: list[Overrides] = []
    keys: list[Any] = []
    baseline_of: list[int] = []
    for s in settings:
        if not baseline:
            baseline_of.append(-1)
            continue
        b = baseline_overrides(s.overrides)
        k = override_key(b)
        if k not in keys:
            keys.append(k)
            groups.append(b)
            jobs += [(d, False, b) for d in dicts]
            owners += [("baseline", len(groups) - 1)] * len(dicts)
        baseline_of.append(keys.index(k))
    return Plan(jobs, owners, groups, baseline_of)


def stream(
    plan: Plan, base: Params, *, engine: str, workers: int, address: str | None
) -> Iterator[tuple[int, EncounterResult]]:
    """Results tagged with their job position, from the chosen engine."""
    if engine == "ray":
        return iter_ray(plan.jobs, base, workers=workers, address=address)
    return iter_local(plan.jobs, base, workers=workers)


def collect(
    plan: Plan, results: Iterator[tuple[int, EncounterResult]], n_settings: int, *, progress: bool, sim_total: float
) -> tuple[list[list[EncounterResult]], list[list[EncounterResult]]]:
    """Results per setting and per baseline group, each sorted by encounter index."""
    per_setting: list[list[EncounterResult]] = [[] for _ in range(n_settings)]
    per_base: list[list[EncounterResult]] = [[] for _ in plan.baselines]
    t0 = time.perf_counter()
    sim_done = 0.0
    with tqdm(total=len(plan.jobs), unit="enc", disable=not progress, file=sys.stderr, dynamic_ncols=True) as bar:
        for j, r in results:
            kind, i = plan.owners[j]
            (per_setting if kind == "setting" else per_base)[i].append(r)
            sim_done += r.sim_s
            el = time.perf_counter() - t0
            bar.set_postfix_str(f"{sim_done / max(el, 1e-9):.0f} sim-s/s, {sim_done:.0f}/{sim_total:.0f} sim-s")
            bar.update(1)
    return [_by_index(rs) for rs in per_setting], [_by_index(rs) for rs in per_base]


def _by_index(rs: list[EncounterResult]) -> list[EncounterResult]:
    return sorted(rs, key=lambda r: r.index)


# ---------------------------------------------------------------------------------------- stats


def _p(k: int, n: int) -> tuple[float, float, float]:
    if n == 0:
        return math.nan, math.nan, math.nan
    lo, hi = wilson(k, n)
    return k / n, lo, hi


def group_stats(rs: Sequence[EncounterResult]) -> dict[str, Any]:
    """n, outcome counts, P(collision) and P(unsuccessful resolution) (over n) with Wilson 95 % CIs."""
    n = len(rs)
    c = sum(r.outcome == "collision" for r in rs)
    s = sum(r.outcome == "successful" for r in rs)
    u = sum(r.outcome == "unsuccessful" for r in rs)
    pc, pc_lo, pc_hi = _p(c, n)
    pu, pu_lo, pu_hi = _p(u, n)
    return {
        "n": n, "collisions": c, "successful": s, "unsuccessful": u,
        "p_collision": pc, "p_collision_ci95": [pc_lo, pc_hi],
        "p_unsuccessful": pu, "p_unsuccessful_ci95": [pu_lo, pu_hi],
    }


def groups_of(encounters: Sequence[Encounter]) -> list[str]:
    """Reported groups: collision, non_collision (always), random (if present) and all."""
    kinds = {e.kind for e in encounters}
    return ["collision", "non_collision", *(["random"] if "random" in kinds else []), "all"]


def by_group(rs: Sequence[EncounterResult], groups: Sequence[str]) -> dict[str, dict[str, Any]]:
    """:func:`group_stats` per group."""
    kind_of = {v: k for k, v in TYPE_KEYS.items()}
    return {g: group_stats(rs if g == "all" else [r for r in rs if r.kind == kind_of[g]]) for g in groups}


# --------------------------------------------------------------------------------------- output


def setting_record(
    s: Setting, axes: Sequence[Axis], stats: dict[str, dict[str, Any]], baseline_group: int
) -> dict[str, Any]:
    """One setting as a JSON object: swept values, effective parameters, outcome statistics."""
    keys = [FEATURE_BOUND, RATE_BOUND, EPSILON_KEY, *(a.target for a in axes)]
    return {
        "index": s.index, "label": s.label, "paper_setting": s.paper, "in_grid": s.in_grid,
        "values": s.values, "eta": s.eta, "epsilon": s.epsilon,
        "parameters": {f"{sec}.{k}": s.params[sec][k] for sec, k in keys},
        "overrides": s.overrides, "baseline_group": baseline_group, "groups": stats,
    }


def csv_rows(records: Sequence[dict[str, Any]], axes: Sequence[Axis], groups: Sequence[str]) -> list[dict[str, Any]]:
    """Flat sweep.csv rows (parameter floats with 12 significant digits, empty for NaN)."""
    names = [f"{sec}.{k}" for sec, k in (FEATURE_BOUND, RATE_BOUND)]
    names += [a.name for a in axes if a.name not in (ETA, EPSILON) and a.name not in names]
    rows = []
    for rec in records:
        row: dict[str, Any] = {"setting": rec["index"], "paper_setting": rec["paper_setting"],
                               "in_grid": rec["in_grid"], "eta": fmt(rec["eta"]), "epsilon": fmt(rec["epsilon"])}
        for name in names:
            row[name] = fmt(rec["parameters"][name])
        for g in groups:
            st = rec["groups"][g]
            for field in ("n", "collisions", "successful", "unsuccessful"):
                row[f"{g}_{field}"] = st[field]
            for p in ("p_collision", "p_unsuccessful"):
                lo, hi = st[f"{p}_ci95"]
                row[f"{g}_{p}"], row[f"{g}_{p}_lo"], row[f"{g}_{p}_hi"] = (_num(st[p]), _num(lo), _num(hi))
        row["eta_definition"] = ETA_MAPPING
        rows.append(row)
    return rows


def _num(x: float) -> str:
    return "" if not math.isfinite(x) else repr(x)


def write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """sweep.csv, one row per setting."""
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def table_text(records: Sequence[dict[str, Any]], groups: Sequence[str], baseline: dict[str, Any] | None) -> str:
    """Short stdout table: per setting and encounter group, P(collision) and P(unsuccessful resolution)."""
    width = max(len("setting"), *(len(r["label"]) for r in records))
    first = records[0]["groups"]
    names = [f"{GROUP_NAMES[g]} (n={first[g]['n']})" for g in groups]
    cols = [max(17, len(name)) for name in names]
    top = f"{'':>3} {'':<{width}}" + "".join(f" | {name:<{w}}" for name, w in zip(names, cols, strict=True))
    head = f"{'#':>3} {'setting':<{width}}" + "".join(f" | {'P(coll) P(unsucc)':>{w}}" for w in cols)
    lines = [top, head, "-" * len(head)]
    for rec in records:
        mark = "*" if rec["paper_setting"] else " "
        line = f"{rec['index']:>2}{mark} {rec['label']:<{width}}"
        for g, w in zip(groups, cols, strict=True):
            st = rec["groups"][g]
            line += f" | {_cell(st['p_collision']) + ' ' + _cell(st['p_unsuccessful']).rjust(9):>{w}}"
        lines.append(line)
    lines.append("* paper setting (eta = 0.04 * 0.04 = 0.0016 rad^2/s, epsilon = 0.15)"
                 + ("" if all(r["in_grid"] for r in records) else "; not in the grid, flown as an extra setting"))
    if baseline:
        lines.append("no-avoidance baseline P(collision): " + ", ".join(
            f"{GROUP_NAMES[g]} {_cell(st['p_collision']).strip()} ({st['collisions']}/{st['n']})"
            for g, st in baseline.items() if st["n"]))
    return "\n".join(lines) + "\n"


def _cell(p: float) -> str:
    return f"{p:7.3f}" if math.isfinite(p) else f"{'-':>7}"


def plot_label(values: Mapping[str, ParamValue]) -> str:
    """Compact point label: ``η=0.0016 ε=0.15``, other keys without their section."""
    short = {ETA: "η", EPSILON: "ε"}
    return " ".join(f"{short.get(k, k.rpartition('.')[2])}={fmt(v)}" for k, v in values.items())


def curve_series(records: Sequence[dict[str, Any]], groups: Sequence[str]) -> dict[str, list[CurvePoint]]:
    """Operating-curve points per group with at least one encounter."""
    out: dict[str, list[CurvePoint]] = {}
    for g in groups:
        pts = []
        for rec in records:
            st = rec["groups"][g]
            if st["n"]:
                (xl, xh), (yl, yh) = st["p_unsuccessful_ci95"], st["p_collision_ci95"]
                pts.append(CurvePoint(plot_label(rec["values"]), st["p_unsuccessful"], xl, xh, st["p_collision"],
                                      yl, yh, paper=rec["paper_setting"]))
        if pts:
            out[GROUP_NAMES[g]] = pts
    return out


# ------------------------------------------------------------------------------------------ run


def run_sweep(args: argparse.Namespace, *, quick_encounters: int) -> dict[str, Any]:
    """Parse the grid, fly it, write sweep.csv / sweep.json / operating_curve.png; returns the JSON object."""
    paths = list(args.params) if args.params else None
    switches: Overrides = getattr(args, "switch_overrides", {}) or {}
    base = load_params(paths, overrides=switches)
    axes = parse_grid(args.sweep, base)
    n = quick_encounters if args.quick else args.encounters
    if n < 1:
        raise SpiralAvoidError("--encounters must be >= 1")
    if args.workers < 1:
        raise SpiralAvoidError("--workers must be >= 1")
    settings = build_settings(axes, base, paths, switches)
    encounters = generate_campaign(args.mix, n, args.seed)
    groups = groups_of(encounters)
    plan = plan_jobs(encounters, settings, baseline=not args.no_baseline)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "encounters.jsonl").write_text("".join(e.to_json() + "\n" for e in encounters))
    t0 = time.perf_counter()
    results = stream(plan, base, engine=args.engine, workers=args.workers, address=args.address)
    sim_total = sum(float(j[0]["duration_s"]) for j in plan.jobs)
    avoid, base_rs = collect(plan, results, len(settings), progress=not args.no_progress, sim_total=sim_total)
    wall = time.perf_counter() - t0
    records = [setting_record(s, axes, by_group(avoid[s.index], groups), plan.baseline_of[s.index])
               for s in settings]
    baselines = [{"overrides": ov, "groups": by_group(rs, groups)}
                 for ov, rs in zip(plan.baselines, base_rs, strict=True)]
    doc = {
        "command": "spiral-avoid-campaign " + " ".join(getattr(args, "argv", None) or sys.argv[1:]),
        "meta": {"encounters": n, "mix": args.mix, "seed": args.seed, "workers": args.workers, "engine": args.engine},
        "axes": [{"name": a.name, "parameter": f"{a.target[0]}.{a.target[1]}", "values": list(a.values)} for a in axes],
        "eta_definition": ETA_MAPPING,
        "probabilities": "over all encounters of a group; Wilson 95 % intervals",
        "paper_setting": {"eta": PAPER_ETA, "epsilon": PAPER_EPSILON,
                          "settings": [s.index for s in settings if s.paper],
                          "in_grid": any(s.paper and s.in_grid for s in settings)},
        "baseline_no_avoidance": baselines,
        "baseline_p_collision": ({g: st["p_collision"] for g, st in baselines[0]["groups"].items()}
                                 if len(baselines) == 1 else None),
        "settings": records,
        "wall_s": wall,
        "sim_s": sum(r.sim_s for rs in (*avoid, *base_rs) for r in rs),
    }
    write_summary(out / "sweep.json", doc)
    write_csv(out / "sweep.csv", csv_rows(records, axes, groups))
    if args.plots > 0:
        plot_operating_curve(
            curve_series(records, groups), out / "operating_curve.png",
            baseline=_baseline_levels(baselines),
            title=f"system operating curve: {len(settings)} settings x {n} encounters ({args.mix}, seed {args.seed})",
        )
    doc["table"] = table_text(records, groups, baselines[0]["groups"] if len(baselines) == 1 else None)
    return doc


def _baseline_levels(baselines: Sequence[dict[str, Any]]) -> dict[str, float] | None:
    """Baseline P(collision) per plotted series, when there is a single baseline."""
    if len(baselines) != 1:
        return None
    return {GROUP_NAMES[g]: st["p_collision"] for g, st in baselines[0]["groups"].items() if st["n"]}


def sweep_main(args: argparse.Namespace, *, quick_encounters: int) -> int:
    """``--sweep`` entry point: exit 0, or 2 with a one-line error on bad arguments or parameters."""
    try:
        doc = run_sweep(args, quick_encounters=quick_encounters)
    except SpiralAvoidError as exc:
        print(f"spiral-avoid-campaign: error: {exc}", file=sys.stderr)
        return 2
    print(doc["table"], end="")
    print(f"wall {doc['wall_s']:.1f} s, simulated {doc['sim_s']:.0f} s; outputs in {args.out} "
          "(sweep.csv, sweep.json" + (", operating_curve.png)" if args.plots > 0 else ")"))
    return 0
