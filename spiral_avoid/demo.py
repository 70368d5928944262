"""``make demo``: one head-on encounter flown in-process on the VPC's own model.

Prints the avoidance decision (branch and rule of the air), the instants of detection and of the
stop, and the minimum range, and writes a PNG of the flight. Usage::

    python -m spiral_avoid.demo [--out DIR] [--seed N] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from spiral_avoid.campaign.plots import plot_flight
from spiral_avoid.core.outcome import is_collision
from spiral_avoid.core.params import load_params
from spiral_avoid.core.pipeline import AvoidancePipeline
from spiral_avoid.core.vpc_model import VPCConfig
from spiral_avoid.sim.camera import CameraConfig, SphericalCamera
from spiral_avoid.sim.closed_loop import FlightLog, fly
from spiral_avoid.sim.model_plant import ModelPlant

HEAD_ON_RANGE_M = 8.0
HEAD_ON_SPEED_MPS = 0.2
DURATION_S = 90.0


def fly_head_on(seed: int = 1) -> FlightLog:
    """Own vehicle north at v from the origin; intruder 8 m ahead flying south at 0.2 m/s."""
    params = load_params()
    common = params["vpc_controller"]
    plant = ModelPlant(VPCConfig.from_params(common))
    cam_cfg = CameraConfig(
        feature_noise_std_rad=float(params["quadrotor_sim"]["camera_feature_noise_std_rad"]),
        image_period_s=float(common["image_period_s"]),
        control_period_s=float(common["control_period_s"]),
    )
    camera = SphericalCamera(cam_cfg, np.random.default_rng(seed))
    pipeline = AvoidancePipeline(params)
    return fly(
        plant,
        camera.observe,
        pipeline,
        intruder_p0=np.array([HEAD_ON_RANGE_M, 0.0, 0.0]),
        intruder_v=np.array([-HEAD_ON_SPEED_MPS, 0.0, 0.0]),
        duration_s=DURATION_S,
        image_period_s=float(common["image_period_s"]),
    )


def summary(log: FlightLog) -> dict[str, object]:
    """The demo's outcome as a JSON-friendly dict."""
    d = log.decision
    return {
        "min_range_m": round(log.min_range_m, 4),
        "collision": is_collision(log.min_range_m),
        "k_d_s": log.k_d_s,
        "k_s_s": log.k_s_s,
        "decision": d.as_dict() if d is not None else None,
        "min_j_psi": log.min_j_psi,
    }


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``make demo``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory (default out/demo)")
    ap.add_argument("--seed", type=int, default=1, help="feature-noise seed (default 1)")
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = ap.parse_args(argv)
    log = fly_head_on(args.seed)
    res = summary(log)
    eps = float(load_params()["resolution_supervisor"]["epsilon"])
    png = plot_flight(log, args.out / "head_on.png", title="head-on encounter, VPC model plant", epsilon=eps)
    d = log.decision
    print("spiral_avoid demo: head-on encounter, in-process, VPC model as plant")
    print(f"  intruder: {HEAD_ON_RANGE_M:.0f} m ahead, closing at {HEAD_ON_SPEED_MPS} m/s; own speed 0.1 m/s")
    if d is not None:
        print(f"  decision at k_d = {log.k_d_s:.3f} s: {d.branch}")
        print(f"    {d.explanation}")
    else:
        print("  no decision was taken (intruder never detected)")
    if log.k_s_s is not None:
        print(f"  avoidance stopped at k_s = {log.k_s_s:.3f} s (J_psi* <= epsilon = {eps:g})")
    else:
        print(f"  avoidance never stopped (min J_psi* = {log.min_j_psi:.3f} > epsilon = {eps:g})")
    verdict = "COLLISION" if res["collision"] else "no collision"
    print(f"  minimum range {log.min_range_m:.3f} m at t = {log.t_min_range_s:.2f} s: {verdict}")
    print(f"  plot: {png}")
    (args.out / "summary.json").write_text(json.dumps(res, indent=2, default=str))
    if args.json:
        print(json.dumps(res, default=str))
    return 0 if not res["collision"] and math.isfinite(log.min_range_m) else 1


if __name__ == "__main__":
    sys.exit(main())
