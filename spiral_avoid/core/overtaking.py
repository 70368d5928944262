"""Overtaking in the rules-of-the-air sense (CASA CAR 162(3), ICAO Annex 2, 3.2.2.4).

"An aircraft is overtaking when it approaches another from the rear on a line forming an angle of
less than 70 degrees with the plane of symmetry of the latter" (so that it could see neither of the
other's wingtip navigation lights), and it is closing. This module holds that rule as geometry, for
whoever knows the relative state: the simulator's ground truth, and the image cue
(:mod:`spiral_avoid.core.image_cue`) once it has estimated the intruder's motion.

Frames: NED, metres and m/s. The intruder's plane of symmetry is the vertical plane through its
velocity vector (the paper's intruders fly level at a fixed heading Phi with a signed speed, so
the direction of flight is the direction of the velocity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

OVERTAKING_HALF_ANGLE_RAD = math.radians(70.0)
"""CAR 162(3) / ICAO Annex 2: within 70 deg of the overtaken aircraft's plane of symmetry."""

MIN_HEADING_SPEED_MPS = 1e-3
"""Below this horizontal speed the intruder has no direction of flight, so nothing overtakes it."""


def _vec3(name: str, v: ArrayLike) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class OvertakingGeometry:
    """The three conditions of :func:`is_overtaking`, each on its own (for explanations and logs).

    ``has_heading`` is False when the intruder has no horizontal direction of flight (or the two
    positions coincide); then none of the others is meaningful and they are all False.
    """

    has_heading: bool
    behind: bool
    in_cone: bool
    closing: bool

    @property
    def overtaking(self) -> bool:
        """All conditions hold."""
        return self.has_heading and self.behind and self.in_cone and self.closing


def overtaking_geometry(own_position: ArrayLike, own_velocity: ArrayLike,
                        intruder_position: ArrayLike, intruder_velocity: ArrayLike) -> OvertakingGeometry:
    """The conditions of :func:`is_overtaking` evaluated one by one (NED, m, m/s); raises ValueError
    on anything but 3 finite numbers per vector."""
    p_o, v_o = _vec3("own_position", own_position), _vec3("own_velocity", own_velocity)
    p_i, v_i = _vec3("intruder_position", intruder_position), _vec3("intruder_velocity", intruder_velocity)
    horizontal = math.hypot(float(v_i[0]), float(v_i[1]))
    rel = p_o - p_i
    r = float(np.linalg.norm(rel))
    if horizontal < MIN_HEADING_SPEED_MPS or r == 0.0:
        return OvertakingGeometry(False, False, False, False)
    x_int = np.array([v_i[0] / horizontal, v_i[1] / horizontal, 0.0])
    y_int = np.array([-x_int[1], x_int[0], 0.0])
    behind = float(rel @ x_int) < 0.0
    in_cone = abs(float(rel @ y_int)) < math.sin(OVERTAKING_HALF_ANGLE_RAD) * r
    closing = float(rel @ (v_o - v_i)) < 0.0
    return OvertakingGeometry(True, behind, in_cone, closing)


def is_overtaking(own_position: ArrayLike, own_velocity: ArrayLike,
                  intruder_position: ArrayLike, intruder_velocity: ArrayLike) -> bool:
    """True when the own vehicle overtakes the intruder in the CAR 162(3) sense (NED, m, m/s).

    Three conditions, all needed (:func:`overtaking_geometry` gives them one by one):

    * **from the rear**: the own vehicle is behind the intruder's lateral axis
      (``(p_own - p_int) . x_int < 0``, ``x_int`` the intruder's horizontal direction of flight);
    * **within 70 deg of its plane of symmetry**: the line from the intruder to the own vehicle
      makes less than 70 deg with the vertical plane through ``x_int``, i.e. its lateral
      component satisfies ``|rel . y_int| < sin(70 deg) |rel|``;
    * **closing**: the range decreases, ``rel . (v_own - v_int) < 0`` with ``rel = p_own - p_int``.
    """
    return overtaking_geometry(own_position, own_velocity, intruder_position, intruder_velocity).overtaking
