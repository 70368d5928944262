"""An encounter's outcome, one definition for every runtime (campaign, demo, launcher, simulator node).

* :data:`COLLISION_RADIUS_M`: a flight collides when the own vehicle comes within 0.25 m of the
  intruder (the collision sphere of section V; the intruder's 0.5 m size is its diameter).
* :class:`MinRange`: the minimum range over a flight, taken on the straight segment between
  consecutive control instants (:func:`segment_min`), so a fast pass between two samples counts.
* :func:`classify`: Table I's outcome: ``collision``, else ``successful`` when the stopping
  criterion fired (k_s exists), else ``unsuccessful``.

Metres and seconds; relative positions in any one frame (NED in the simulator).
"""

from __future__ import annotations

import math
from typing import Final, Literal

COLLISION_RADIUS_M: Final[float] = 0.25
"""Minimum range below which an encounter is a collision, m."""

Outcome = Literal["collision", "successful", "unsuccessful"]
OUTCOMES: Final[tuple[Outcome, ...]] = ("collision", "successful", "unsuccessful")


def is_collision(min_range_m: float | None) -> bool:
    """A minimum range below :data:`COLLISION_RADIUS_M`; an unknown (None) range is not a collision,
    a non-finite one is (a NaN range means the flight's state was lost)."""
    if min_range_m is None:
        return False
    return not math.isfinite(min_range_m) or min_range_m < COLLISION_RADIUS_M


def classify(min_range_m: float | None, resolved: bool) -> Outcome:
    """Table I outcome of a flight with this minimum range (m) whose stopping criterion fired or not."""
    if is_collision(min_range_m):
        return "collision"
    return "successful" if resolved else "unsuccessful"


def segment_min(a0: float, a1: float, a2: float, c0: float, c1: float, c2: float) -> tuple[float, float]:
    """Minimum of ``|a + s (c - a)|`` over ``s`` in [0, 1] for the relative positions ``a`` (previous
    instant) and ``c`` (this one): ``(distance, s)``. Scalar arithmetic: this runs every control period
    of every campaign flight, where numpy's per-call cost would dominate."""
    b0, b1, b2 = c0 - a0, c1 - a1, c2 - a2
    den = b0 * b0 + b1 * b1 + b2 * b2
    s = 0.0 if den < 1e-18 else min(1.0, max(0.0, -(a0 * b0 + a1 * b1 + a2 * b2) / den))
    return math.sqrt((a0 + s * b0) ** 2 + (a1 + s * b1) ** 2 + (a2 + s * b2) ** 2), s


class MinRange:
    """Minimum range of a flight and when it happened (s), fed one relative position per instant."""

    def __init__(self) -> None:
        self.min_range_m = math.inf
        self.t_min_range_s = math.nan
        self._prev: tuple[float, float, float] | None = None
        self._prev_t = 0.0

    def add(self, t: float, q0: float, q1: float, q2: float) -> None:
        """The relative position ``(q0, q1, q2)`` (m) at ``t`` (s); the segment since the last one counts."""
        prev = self._prev
        if prev is None:
            d = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
            if d < self.min_range_m:
                self.min_range_m, self.t_min_range_s = d, t
        else:
            d, frac = segment_min(*prev, q0, q1, q2)
            if d < self.min_range_m:
                self.min_range_m, self.t_min_range_s = d, self._prev_t + frac * (t - self._prev_t)
        self._prev, self._prev_t = (q0, q1, q2), t

    @property
    def collided(self) -> bool:
        return is_collision(self.min_range_m) if self._prev is not None else False
