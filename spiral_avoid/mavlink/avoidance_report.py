"""What the companion tells the autopilot and the ground station about an avoidance (pure, time-injected).

While the supervisor's mode is ``avoiding`` the bridge sends a MAVLink COLLISION (247) at once and
then every :data:`COLLISION_PERIOD_S`: threat HIGH, action ASCEND_OR_DESCEND (a conical spiral
climbs or descends around the intruder), threat id = the avoidance's number (1 for the first of the
flight), times and distances NaN (a bearing-only camera knows none of them), ``src`` ADSB (the
MAV_COLLISION_SRC enum has no value for an onboard sensor; ADSB is the one ground stations show as
traffic). When the mode leaves ``avoiding`` one last COLLISION with threat NONE and action NONE
closes the report. Each transition is also a STATUSTEXT: WARNING "Avoiding: <colatitude branch> |
<azimuth branch>" (the decision's branch label, e.g. "Avoiding: above/convergent |
danger/convergent", sent in MAVLink 2 chunks past 50 characters) once the decision is known
("Avoiding traffic" after :data:`DECISION_WAIT_S` without it), INFO "Traffic avoided, regular
flight" at resolution.

Mode changes closer than :data:`MIN_TRANSITION_S` to the last one reported are held until that time
has passed, then the mode of that moment is reported (a flapping or hostile publisher cannot flood
the link, and the final state always goes out); ``ignored_transitions`` counts the changes held.
Reports that find no link are kept and sent first once there is one (:meth:`AvoidanceReporter.retry`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

from spiral_avoid.mavlink.constants import (
    MAV_COLLISION_ACTION_ASCEND_OR_DESCEND,
    MAV_COLLISION_ACTION_NONE,
    MAV_COLLISION_THREAT_LEVEL_HIGH,
    MAV_COLLISION_THREAT_LEVEL_NONE,
    MAV_SEVERITY_INFO,
    MAV_SEVERITY_WARNING,
)

COLLISION_PERIOD_S: Final[float] = 1.0
"""COLLISION repeat period while avoiding (s)."""
DECISION_WAIT_S: Final[float] = 0.5
"""How long the avoidance STATUSTEXT waits for the decision's branches (s)."""
MIN_TRANSITION_S: Final[float] = 0.5
"""Mode transitions closer than this (s) are not reported."""
AVOIDING: Final[str] = "avoiding"


@dataclass(frozen=True)
class CollisionReport:
    threat_id: int
    action: int
    threat_level: int


@dataclass(frozen=True)
class TextReport:
    severity: int
    text: str


Report = CollisionReport | TextReport


@dataclass
class AvoidanceReporter:
    """Turns mode and decision updates into COLLISION and STATUSTEXT reports; times in s (any one clock)."""

    avoidances: int = 0
    """Avoidances reported so far (the threat id of the current one)."""
    ignored_transitions: int = 0
    avoiding: bool = False
    branches: str | None = None
    _since: float = -1e300
    _next_collision: float = 1e300
    _announced: bool = True
    _pending: list[Report] = field(default_factory=list)
    _wanted: bool | None = None
    _held: bool = False

    def on_decision(self, colatitude_branch: str, azimuth_branch: str) -> None:
        """The decision's branches (e.g. ``above/convergent``, ``danger/convergent``), as
        ``/avoidance/decision`` gives them."""
        self.branches = f"{colatitude_branch} | {azimuth_branch}"

    def on_mode(self, mode: str, now: float) -> None:
        """The supervisor's mode (published on change only, latched). A change within
        :data:`MIN_TRANSITION_S` of the last one reported is held, not dropped: :meth:`due` reports it
        once that time has passed, so the last state always goes out (a held change that is undone
        before then is never reported)."""
        self._wanted = mode == AVOIDING
        self._apply(now)

    def _apply(self, now: float) -> None:
        avoiding = self._wanted
        if avoiding is None or avoiding == self.avoiding:
            return
        if now - self._since < MIN_TRANSITION_S:
            if not self._held:
                self._held = True
                self.ignored_transitions += 1
            return
        self._held = False
        self.avoiding, self._since = avoiding, now
        if avoiding:
            self.avoidances += 1
            self._announced = False
            self._next_collision = now
        else:
            self._next_collision = 1e300
            self._announced = True
            self.branches = None  # a later avoidance comes with its own decision
            self._pending.append(CollisionReport(self.avoidances, MAV_COLLISION_ACTION_NONE,
                                                 MAV_COLLISION_THREAT_LEVEL_NONE))
            self._pending.append(TextReport(MAV_SEVERITY_INFO, "Traffic avoided, regular flight"))

    def retry(self, reports: list[Report]) -> None:
        """Reports that could not be sent (no link): they go out first with the next :meth:`due`."""
        self._pending[:0] = reports

    def due(self, now: float) -> list[Report]:
        """The reports to send now (call at the control rate)."""
        self._apply(now)
        out, self._pending = self._pending, []
        if self.avoiding:
            if not self._announced and (self.branches is not None or now - self._since >= DECISION_WAIT_S):
                self._announced = True
                text = f"Avoiding: {self.branches}" if self.branches else "Avoiding traffic"
                out.append(TextReport(MAV_SEVERITY_WARNING, text))
            if now >= self._next_collision:
                nxt = self._next_collision + COLLISION_PERIOD_S
                self._next_collision = nxt if nxt > now else now + COLLISION_PERIOD_S
                out.append(CollisionReport(self.avoidances, MAV_COLLISION_ACTION_ASCEND_OR_DESCEND,
                                           MAV_COLLISION_THREAT_LEVEL_HIGH))
        return out
