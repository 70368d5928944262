"""Angle helpers. Radians throughout; differences always wrapped (the paper's circle-minus)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * math.pi


def wrap(angle: float) -> float:
    """Wrap an angle to [-pi, pi), rad; angles already in range are returned unchanged (exactly)."""
    if -math.pi <= angle < math.pi:
        return angle
    return (angle + math.pi) % TWO_PI - math.pi


def wrap_array(angles: ArrayLike) -> NDArray[np.float64]:
    """Vectorised :func:`wrap`, rad."""
    a = np.asarray(angles, dtype=float)
    return np.asarray((a + math.pi) % TWO_PI - math.pi, dtype=float)


def angle_diff(a: float, b: float) -> float:
    """Wrapped difference a (-) b in [-pi, pi), rad: the shortest rotation from b to a."""
    return wrap(a - b)
