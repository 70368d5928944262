"""VPC solve-time benchmark: the project's solver against CasADi + IPOPT on the identical problem.

``python -m spiral_avoid.bench.vpc [--quick | --steps N] [--json] [--no-jit] [--no-paced]``

Runs a closed loop on the VPC's own model (:func:`~spiral_avoid.core.vpc_model.vpc_step`) from
``x0 = [0, 0, 0, pi/2, 0]`` (features s0 = [90 deg, 0]) with sigma* = 70 deg and gamma* cycling
through 70, 80, ..., 120 deg (a new reference every ``--segment`` steps, so the run mixes transients
and steady tracking). At every step both controllers solve at the same state, each warm-started from
its own previous solution; only the project's VPC drives the loop. The VPC flies the whole loop first,
alone (as on the flight computer), then IPOPT solves at the recorded states in order: interleaved, each
11 ms IPOPT solve evicted the VPC's caches and raised its p99 by about 0.1 ms. Wall time is measured
around the Python ``step()`` call of each; the statistics are over the warm-started steps 1..N-1 (step 0, the
cold start, is reported separately). Targets (issue 10): VPC p99 <= 0.3 ms, VPC median >= 10x faster than
IPOPT's, and J_s* within 1e-3 relative of IPOPT's wherever both converged. Exit status 0 when all targets pass,
1 otherwise.

Then, unless ``--no-paced``, the VPC flies the same loop again, reset, one step per control period
(sleeping to each deadline on the monotonic clock, as the node's timer paces it): the same problems
(a reset controller repeats its run bit for bit, checked), timed as the flight computer meets them.
Reported beside the back-to-back numbers, not a target: on the project's 2-CPU VM a step that comes
every 25 ms costs several times a back-to-back one (median 0.72 against 0.08 ms). The solver's code
has left the CPU's caches: a solve of another controller instance just before the timed one brings
it back to about 0.26 ms, spinning the CPU for 0.7 ms instead does not (0.66 ms).
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import sys
import time
from typing import Any

import numpy as np

from spiral_avoid.core.params import load_params
from spiral_avoid.core.vpc import SphericalVPC
from spiral_avoid.core.vpc_model import VPCConfig, vpc_step

P99_TARGET_MS = 0.3
SPEEDUP_TARGET = 10.0
COST_REL_TARGET = 1e-3
GAMMA_REFS_DEG = (70.0, 80.0, 90.0, 100.0, 110.0, 120.0)
SIGMA_REF_DEG = 70.0
DEFAULT_STEPS = 1000
QUICK_STEPS = 200


def _loadavg() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def _summary(times_s: list[float], iterations: list[int], converged: int) -> dict[str, Any]:
    t = np.asarray(times_s) * 1e3
    return {
        "median_ms": float(np.median(t)),
        "p99_ms": float(np.percentile(t, 99)),
        "min_ms": float(np.min(t)),
        "max_ms": float(np.max(t)),
        "mean_iterations": float(np.mean(iterations)),
        "converged": converged,
    }


def paced(
    vpc: SphericalVPC, cfg: VPCConfig, refs: list[tuple[float, float]], x0: np.ndarray, expected: list[np.ndarray]
) -> tuple[list[float], list[int], int, bool]:
    """The loop of ``refs`` from ``x0`` again, reset, one step per ``cfg.control_period_s``: (wall time
    of each step (s), SQP iterations, steps converged, whether every command equals ``expected``'s).
    A step that comes late does not bring the next ones closer (as an rcl timer skips missed periods)."""
    vpc.reset()
    period = cfg.control_period_s
    x = x0.copy()
    times: list[float] = []
    iters: list[int] = []
    converged = 0
    same = True
    due = time.monotonic()
    for s_ref, u_expected in zip(refs, expected, strict=True):
        due += period
        time.sleep(max(0.0, due - time.monotonic()))
        due = max(due, time.monotonic())  # late (a stall): the schedule restarts from now, no catch-up burst
        ts = time.perf_counter()
        r = vpc.step(x, s_ref)
        times.append(time.perf_counter() - ts)
        iters.append(r.stats.iterations)
        converged += r.stats.success
        same = same and bool(np.array_equal(r.u, u_expected))
        x = np.asarray(vpc_step(x, r.u, cfg), dtype=float)
    return times, iters, converged, same


def run(steps: int, *, segment: int = 120, jit: bool = True, pace: bool = True) -> dict[str, Any]:
    """Run the benchmark; returns the result dictionary printed by :func:`main`."""
    cfg = VPCConfig.from_params(load_params()["vpc_controller"])
    load_before = _loadavg()
    t0 = time.perf_counter()
    vpc = SphericalVPC(cfg, jit=jit)
    build_vpc = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = SphericalVPC(cfg, solver="ipopt")
    build_ipopt = time.perf_counter() - t0
    x = np.array([0.0, 0.0, 0.0, math.pi / 2, 0.0])
    t_vpc: list[float] = []
    t_ipopt: list[float] = []
    it_vpc: list[int] = []
    it_ipopt: list[int] = []
    ok_vpc = ok_ipopt = fallbacks = compared = 0
    rel_max = 0.0
    abs_max = 0.0
    gc.collect()
    # The VPC flies the whole loop first, alone, as on the flight computer: an 11 ms IPOPT solve between
    # two of its steps would evict its caches and time that, not the VPC. IPOPT then solves at the very
    # states and references the loop visited, in order, each step warm-started from its own previous
    # solution: the same problems as when the two alternated (only the VPC ever drove the loop).
    visited: list[tuple[np.ndarray, tuple[float, float]]] = []
    results = []
    for k in range(steps):
        gamma_ref = math.radians(GAMMA_REFS_DEG[(k // segment) % len(GAMMA_REFS_DEG)])
        s_ref = (math.radians(SIGMA_REF_DEG), gamma_ref)
        visited.append((x.copy(), s_ref))
        ts = time.perf_counter()
        r = vpc.step(x, s_ref)
        t_vpc.append(time.perf_counter() - ts)
        results.append(r)
        x = np.asarray(vpc_step(x, r.u, cfg), dtype=float)
    paced_s: dict[str, Any] | None = None
    if pace:
        gc.collect()
        pt, pit, p_ok, same = paced(vpc, cfg, [v[1] for v in visited], visited[0][0], [r.u for r in results])
        paced_s = {**_summary(pt[1:] if steps > 1 else pt, pit[1:] if steps > 1 else pit, p_ok),
                   "period_s": cfg.control_period_s, "same_commands": same}
    gc.collect()
    for (xk, s_ref), r in zip(visited, results, strict=True):
        ts = time.perf_counter()
        ri = ref.step(xk, s_ref)
        t_ipopt.append(time.perf_counter() - ts)
        it_vpc.append(r.stats.iterations)
        it_ipopt.append(ri.stats.iterations)
        ok_vpc += r.stats.success
        ok_ipopt += ri.stats.success
        fallbacks += r.fallback
        if r.stats.success and ri.stats.success and not (r.fallback or ri.fallback):
            compared += 1
            diff = abs(r.cost - ri.cost)
            abs_max = max(abs_max, diff)
            rel_max = max(rel_max, diff / max(abs(ri.cost), 1e-300))
    # Step 0 is the cold start (no previous plan): the timing targets are about warm-started steps.
    warm = slice(1, None) if steps > 1 else slice(None)
    vpc_s = _summary(t_vpc[warm], it_vpc[warm], ok_vpc)
    ipopt_s = _summary(t_ipopt[warm], it_ipopt[warm], ok_ipopt)
    vpc_s["cold_start_ms"] = t_vpc[0] * 1e3
    ipopt_s["cold_start_ms"] = t_ipopt[0] * 1e3
    speedup = ipopt_s["median_ms"] / vpc_s["median_ms"]
    targets = {
        "vpc_p99_le_0.3ms": vpc_s["p99_ms"] <= P99_TARGET_MS,
        "speedup_ge_10x": speedup >= SPEEDUP_TARGET,
        "cost_rel_diff_le_1e-3": compared > 0 and rel_max <= COST_REL_TARGET,
        "no_fallback": fallbacks == 0,
    }
    return {
        "vpc": vpc_s,
        "ipopt": ipopt_s,
        "vpc_paced": paced_s,
        "cost_rel_diff_max": rel_max,
        "cost_abs_diff_max": abs_max,
        "compared_steps": compared,
        "steps": steps,
        "segment_steps": segment,
        "speedup_median": speedup,
        "vpc_fallbacks": fallbacks,
        "jit": vpc.jit,
        "jit_error": vpc.jit_error,
        "build_s": {"vpc": build_vpc, "ipopt": build_ipopt},
        "final_state": x.tolist(),
        "targets": targets,
        "pass": all(targets.values()),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpus": os.cpu_count(),
        "loadavg_1min": {"before": load_before, "after": _loadavg()},
        "python": platform.python_version(),
    }


def _fmt_load(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}"


def _busy(res: dict[str, Any]) -> bool:
    loads = [v for v in res["loadavg_1min"].values() if v is not None]
    return bool(loads) and max(loads) > (res["cpus"] or 1)


def _report(res: dict[str, Any]) -> str:
    v, i = res["vpc"], res["ipopt"]
    n = res["steps"]
    lines = [
        f"spiral_avoid VPC benchmark: {n} closed-loop steps on the VPC model, "
        f"sigma* = {SIGMA_REF_DEG:g} deg, gamma* cycling {GAMMA_REFS_DEG[0]:g}..{GAMMA_REFS_DEG[-1]:g} deg "
        f"every {res['segment_steps']} steps",
        f"build time: VPC {res['build_s']['vpc'] * 1e3:.0f} ms (compiled oracles "
        f"{'on' if res['jit'] else 'off: ' + res['jit_error']}), "
        f"IPOPT {res['build_s']['ipopt'] * 1e3:.0f} ms",
        f"machine: {res['cpus']} CPUs, 1-min load average {_fmt_load(res['loadavg_1min']['before'])} before, "
        f"{_fmt_load(res['loadavg_1min']['after'])} after"
        + ("  (WARNING: busy machine, timings are pessimistic)" if _busy(res) else ""),
        "",
        f"{'solver':34s} {'median ms':>10s} {'p99 ms':>8s} {'min ms':>8s} {'max ms':>8s} {'iters':>6s} "
        f"{'converged':>10s}",
    ]
    for name, s in (("VPC (GN-SQP + qpOASES, sqpmethod)", v), ("CasADi + IPOPT (same NLP)", i)):
        lines.append(
            f"{name:34s} {s['median_ms']:10.3f} {s['p99_ms']:8.3f} {s['min_ms']:8.3f} {s['max_ms']:8.3f} "
            f"{s['mean_iterations']:6.2f} {s['converged']:>5d}/{n:<4d}"
        )
    p = res.get("vpc_paced")
    if p is not None:
        lines.append(
            f"{'VPC again, paced at T_s':34s} {p['median_ms']:10.3f} {p['p99_ms']:8.3f} {p['min_ms']:8.3f} "
            f"{p['max_ms']:8.3f} {p['mean_iterations']:6.2f}  one step per {p['period_s'] * 1e3:g} ms, commands "
            + ("identical" if p["same_commands"] else "DIFFERENT (not the same problems)")
        )
    lines.append(
        f"(timings over the {max(n - 1, 1)} warm-started steps; cold first step: VPC {v['cold_start_ms']:.3f} ms, "
        f"IPOPT {i['cold_start_ms']:.3f} ms; converged counts all {n} steps; the paced row is no target)"
    )
    t = res["targets"]

    def mark(ok: bool) -> str:
        return "PASS" if ok else "FAIL"

    lines += [
        "",
        f"speedup (IPOPT median / VPC median): {res['speedup_median']:.1f}x",
        f"max |J_s* - J_s*_ipopt| / J_s*_ipopt where both converged ({res['compared_steps']} steps): "
        f"{res['cost_rel_diff_max']:.2e} (max abs {res['cost_abs_diff_max']:.2e})",
        f"VPC fallbacks: {res['vpc_fallbacks']}",
        "",
        f"target VPC p99 <= {P99_TARGET_MS:g} ms:       {mark(t['vpc_p99_le_0.3ms'])} ({v['p99_ms']:.3f} ms)",
        f"target speedup >= {SPEEDUP_TARGET:g}x:         {mark(t['speedup_ge_10x'])} ({res['speedup_median']:.1f}x)",
        f"target cost rel. diff <= {COST_REL_TARGET:g}: "
        f"{mark(t['cost_rel_diff_le_1e-3'])} ({res['cost_rel_diff_max']:.2e})",
        f"target no VPC fallback:        {mark(t['no_fallback'])}",
        f"overall: {mark(res['pass'])}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns 0 when every target passes, 1 otherwise."""
    ap = argparse.ArgumentParser(prog="spiral-avoid-bench-vpc", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"CI size: {QUICK_STEPS} steps")
    ap.add_argument("--steps", type=int, default=None, help=f"closed-loop steps (default {DEFAULT_STEPS})")
    ap.add_argument("--segment", type=int, default=120, help="steps per reference (default 120 = 3 s)")
    ap.add_argument("--no-jit", action="store_true", help="interpreted oracles (no compiled C) for the VPC")
    ap.add_argument("--no-paced", action="store_true", help="skip the loop paced at T_s (steps x T_s of wall time)")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON object")
    args = ap.parse_args(argv)
    steps = args.steps if args.steps is not None else (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    if steps < 1 or args.segment < 1:
        ap.error("--steps and --segment must be >= 1")
    res = run(steps, segment=args.segment, jit=not args.no_jit, pace=not args.no_paced)
    if args.json:
        print(json.dumps(res, sort_keys=True))
    else:
        print(_report(res))
    sys.stdout.flush()
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
