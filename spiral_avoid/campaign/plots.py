"""Plots in the style of the paper's Fig. 13-20: planar and xz tracks, J_psi* and range over time."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from spiral_avoid.core.outcome import COLLISION_RADIUS_M
from spiral_avoid.sim.closed_loop import FlightLog


def plot_flight(log: FlightLog, path: Path, *, title: str = "", epsilon: float | None = None) -> Path:
    """One flight: xy (east right, north up) and xz tracks, J_psi* and range; k_s as a green square."""
    a = log.arrays()
    own, intr, t = a["own"], a["intruder"], a["t"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax_xy, ax_xz, ax_j, ax_r = axes[0, 0], axes[0, 1], axes[1, 0], axes[1, 1]
    ax_xy.plot(own[:, 1], own[:, 0], "k-", lw=1.6, label="own vehicle")
    ax_xy.plot(intr[:, 1], intr[:, 0], "r-", lw=1.0, label="intruder")
    ax_xy.plot(own[0, 1], own[0, 0], "ko", ms=4)
    ax_xy.plot(intr[0, 1], intr[0, 0], "ro", ms=4)
    ax_xz.plot(own[:, 0], -own[:, 2], "k-", lw=1.6)
    ax_xz.plot(intr[:, 0], -intr[:, 2], "r-", lw=1.0)
    ax_j.semilogy(t, np.where(np.isfinite(a["j_psi"]), a["j_psi"], np.nan), "b-", lw=1.0, label="J_psi*")
    if epsilon is not None:
        ax_j.axhline(epsilon, color="g", ls="--", lw=1.0, label=f"epsilon = {epsilon:g}")
    ax_r.plot(t, a["range"], "k-", lw=1.2)
    ax_r.axhline(COLLISION_RADIUS_M, color="r", ls="--", lw=1.0, label="collision radius")
    ks = log.k_s
    if ks is not None and ks < len(t):
        ax_xy.plot(own[ks, 1], own[ks, 0], "gs", ms=8, label="stop k_s")
        ax_xz.plot(own[ks, 0], -own[ks, 2], "gs", ms=8)
        ax_j.axvline(t[ks], color="g", lw=0.8)
        ax_r.axvline(t[ks], color="g", lw=0.8)
    if log.k_d is not None and log.k_d < len(t):
        for ax in (ax_j, ax_r):
            ax.axvline(t[log.k_d], color="0.5", ls=":", lw=0.8)
    if math.isfinite(log.t_min_range_s):
        ax_r.plot(log.t_min_range_s, log.min_range_m, "r*", ms=9, label=f"r_min = {log.min_range_m:.2f} m")
    ax_xy.set(xlabel="east (m)", ylabel="north (m)", title="planar track", aspect="equal")
    ax_xz.set(xlabel="north (m)", ylabel="altitude (m)", title="xz track")
    ax_j.set(xlabel="time (s)", ylabel="J_psi*", title="stopping cost")
    ax_r.set(xlabel="time (s)", ylabel="range (m)", title="range to intruder")
    for ax in (ax_xy, ax_j, ax_r):
        ax.legend(fontsize=8, loc="best")
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_tracks(logs: Sequence[FlightLog], path: Path, *, title: str) -> Path:
    """Several flights in one planar plot (Fig. 13/17 style), k_s marked."""
    fig, ax = plt.subplots(figsize=(7, 7))
    for log in logs:
        a = log.arrays()
        own, intr = a["own"], a["intruder"]
        ax.plot(own[:, 1] - own[0, 1], own[:, 0] - own[0, 0], "k-", lw=0.8)
        ax.plot(intr[:, 1] - own[0, 1], intr[:, 0] - own[0, 0], "r-", lw=0.5, alpha=0.6)
        if log.k_s is not None and log.k_s < len(own):
            ax.plot(own[log.k_s, 1] - own[0, 1], own[log.k_s, 0] - own[0, 0], "gs", ms=5)
    ax.set(xlabel="east (m)", ylabel="north (m)", title=title, aspect="equal")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_r0(r0_by_outcome: Mapping[str, Sequence[float]], path: Path, *, title: str) -> Path:
    """Histogram of the initial range r0 (m), stacked by outcome, with the 3 m line of Section V.B."""
    fig, ax = plt.subplots(figsize=(7, 4))
    bins = [float(b) for b in range(41)]
    colours = {"collision": "r", "successful": "g", "unsuccessful": "0.6"}
    labels = [k for k in ("collision", "successful", "unsuccessful") if r0_by_outcome.get(k)]
    ax.hist([np.asarray(r0_by_outcome[k]) for k in labels], bins=bins, stacked=True,
            color=[colours[k] for k in labels], label=labels)
    ax.axvline(3.0, color="k", ls=":", lw=1.0, label="3 m (the paper's close starts)")
    ax.set_xlabel("initial range r0 (m)")
    ax.set_ylabel("encounters")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
