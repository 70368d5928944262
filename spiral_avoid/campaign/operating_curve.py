"""System operating curve of a threshold sweep (ROC-style, as McFadyen and Mejias evaluated
decision strategies): x = P(unsuccessful resolution), y = P(collision), one point per setting."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.axes import Axes

STYLES = {"all": ("k", "o"), "collision": ("tab:red", "s"), "non-collision": ("tab:blue", "^"),
          "random": ("tab:green", "D")}
# label offset (points) and alignment per series, so coincident points of different series stay legible
OFFSETS = {"all": (5, 4, "left", "bottom"), "collision": (5, -4, "left", "top"),
           "non-collision": (-5, 4, "right", "bottom"), "random": (-5, -4, "right", "top")}


@dataclass(frozen=True)
class CurvePoint:
    """One setting on the curve: probabilities (0-1) with their 95 % interval bounds."""

    label: str
    x: float  # P(unsuccessful resolution)
    x_lo: float
    x_hi: float
    y: float  # P(collision)
    y_lo: float
    y_hi: float
    paper: bool = False


def pareto_front(points: Sequence[CurvePoint]) -> list[CurvePoint]:
    """The settings no other setting beats on both axes, by increasing x (the achievable frontier)."""
    front: list[CurvePoint] = []
    for p in sorted(points, key=lambda q: (q.x, q.y)):
        if not front or p.y < front[-1].y:
            front.append(p)
    return front


def _series(ax: Axes, name: str, pts: Sequence[CurvePoint]) -> None:
    colour, marker = STYLES.get(name, ("tab:purple", "v"))
    xs, ys = [p.x for p in pts], [p.y for p in pts]
    xerr = [[max(0.0, p.x - p.x_lo) for p in pts], [max(0.0, p.x_hi - p.x) for p in pts]]
    yerr = [[max(0.0, p.y - p.y_lo) for p in pts], [max(0.0, p.y_hi - p.y) for p in pts]]
    bars = ax.errorbar(xs, ys, xerr=xerr, yerr=yerr, fmt=marker, color=colour, ms=5, elinewidth=0.6, capsize=0,
                       label=f"{name} encounters (95 % CI bars)")
    for line in bars.lines[2]:
        line.set_alpha(0.25)
    front = pareto_front(pts)
    ax.plot([p.x for p in front], [p.y for p in front], "-", color=colour, lw=1.0, alpha=0.6)
    dx, dy, ha, va = OFFSETS.get(name, (5, 4, "left", "bottom"))
    for (x, y), labels in _coincident(pts).items():
        ax.annotate("\n".join(labels), (x, y), textcoords="offset points", xytext=(dx, dy), ha=ha, va=va,
                    fontsize=6, color=colour)


def _coincident(pts: Sequence[CurvePoint]) -> dict[tuple[float, float], list[str]]:
    """Labels of the settings at each distinct point (settings often tie on small campaigns)."""
    out: dict[tuple[float, float], list[str]] = {}
    for p in pts:
        out.setdefault((p.x, p.y), []).append(p.label)
    return out


def _baselines(ax: Axes, baseline: Mapping[str, float]) -> None:
    """Horizontal no-avoidance references that fit the axes; the others as a note."""
    lo, hi = ax.get_ylim()
    off = []
    for name, level in baseline.items():
        if lo <= level <= hi:
            ax.axhline(level, color=STYLES.get(name, ("0.5", ""))[0], ls="--", lw=0.8,
                       label=f"{name}: no avoidance, P(collision) {level:.3f}")
        else:
            off.append(f"{name} {level:.3f}")
    ax.set_ylim(lo, hi)
    if off:
        ax.text(0.99, 0.99, "no-avoidance P(collision), off scale: " + ", ".join(off), transform=ax.transAxes,
                ha="right", va="top", fontsize=8)


def plot_operating_curve(
    series: Mapping[str, Sequence[CurvePoint]],
    path: Path,
    *,
    baseline: Mapping[str, float] | None = None,
    title: str = "",
) -> Path:
    """One series per encounter group, the paper setting as a gold star, Pareto front as a line."""
    fig, ax = plt.subplots(figsize=(9, 7))
    starred = False
    for name, pts in series.items():
        _series(ax, name, pts)
        for p in (q for q in pts if q.paper):
            ax.plot(p.x, p.y, marker="*", ms=16, mfc="gold", mec="k", ls="none", zorder=5,
                    label=None if starred else "paper setting (eta 0.0016, epsilon 0.15)")
            starred = True
    ax.set_xlim(left=min(ax.get_xlim()[0], -0.01))
    ax.set_ylim(bottom=min(ax.get_ylim()[0], -0.01))
    if baseline:
        _baselines(ax, baseline)
    ax.set(xlabel="P(unsuccessful resolution)", ylabel="P(collision)", title=title)
    ax.title.set_fontsize(10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
