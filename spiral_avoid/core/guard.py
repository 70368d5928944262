"""Guarded mode (open: beyond the paper): a range-free collision-course monitor.

The paper stops avoidance at the first ``J_psi* <= epsilon`` after ``k_d`` (eqs. 34-36) and never
decides again. The guard adds the seaman's rule *constant bearing, decreasing range* (CBDR), built
only from what the camera and the attitude give (never range, never ground truth):

* **world-frame LOS rate** ``w`` (rad/s): a constant-velocity intruder on a collision course keeps
  its line of sight (LOS) fixed in the *world*. The de-rotated features are level but yaw-aligned,
  so the world azimuth is ``alpha = psi + gamma``: a collision course keeps ``sigma_dot`` and
  ``alpha_dot = gamma_dot + psi_dot`` near zero (``gamma_dot`` alone is not: a turn moves it).
  :class:`CollisionCourseMonitor` fits straight lines (:class:`SlopeWindow`) to ``sigma`` and
  ``alpha`` over the last ``window_s`` seconds of frames; ``w = hypot(sigma_dot, sin(sigma)
  alpha_dot)``. The slope's standard deviation is the least-squares one for the camera's frame
  noise vs_s (``feature_bound_rad``), about 0.008 rad/s over 3 s at 10 Hz; the decision
  filter's rates (0.029 rad/s) were too noisy for the test below.
* **decreasing range**: the apparent size ``theta`` grows: its expansion rate ``E = d ln(theta)/dt
  = -r_dot/r`` (1/s, see :mod:`spiral_avoid.core.size_rate`), the slope of ``ln(theta)`` over the
  same window (std 0.011 1/s for the 5 % size noise), exceeds ``n_e`` standard deviations.
* **constant enough**: how small ``w`` must be is set by the geometry, not by a fixed rate. With
  ``tan(phi) = w / E`` the angle between the relative velocity and the LOS, the relative motion
  passes at ``d = r sin(phi)``; the intruder's size is ``L = 2 r sin(theta/2)``, so the predicted
  miss in intruder sizes ``d / L = sin(phi) / (2 sin(theta/2))`` needs neither ``r`` nor ``L`` (for
  small angles: the LOS turns by less than ``d/L`` apparent sizes during the time to contact ``1/E``).
  A fixed bound such as vs_sdot = 0.04 rad/s was tried first: where the growth becomes significant (a
  few metres) it admits misses of metres (``d ~ r w / E``) and the re-decisions it triggered caused
  collisions.

The monitor's :class:`Course`: ``SUSPECTED`` while the size grows and the predicted miss is at most
``miss_sizes`` (point estimates: a collision course is likely), ``CONFIRMED`` once the miss computed
with the pessimistic ends of both estimates (``w + n_c std``, ``E - n_c std``) has also been within
``miss_sizes`` for ``confirm_s`` (a few frames, so one noisy frame never confirms), ``CLEAR``
otherwise, ``UNKNOWN`` before the estimates exist.

What the supervisor and the pipeline do with it (:mod:`spiral_avoid.core.supervisor`,
:mod:`spiral_avoid.core.pipeline`):

* **hold the stop**: ``J_psi* <= epsilon`` stops avoidance only if no collision course is suspected
  or confirmed, or the spiral is climbing or descending faster than ``hold_vertical_speed_mps`` (then
  the measured course is partly the spiral's own vertical motion, which regular control stops; the
  campaign showed that holding such stops let the spiral close the height gap it had built).
* **re-decide**: a confirmed course re-runs Algorithms 1-2 (current features, decision rates, the
  pipeline's overtaking cue) and avoids again with a new ``psi_kd``: after a stop (regular control),
  and while avoiding once the decision in force is ``settle_s`` old (its spiral keeps a constant
  bearing on a closing intruder: the spiral itself is the collision course); at most
  ``max_redecisions``. ``avoiding_action`` chooses what happens while avoiding (re-decide, leave the
  spiral for regular control, nothing).
* **decline** a re-decision whose reference colatitude would keep the intruder on its side of the
  horizon but nearer it (:func:`closes_height_gap`): regular control instead, which keeps the gap.
* after any switch from the spiral to regular control the monitor restarts, so a re-decision needs a
  collision course measured in regular flight.
* **stop once the intruder recedes** (``receding_stop_s``, 0 = off): the paper's criterion needs the
  heading back at ``psi_kd`` with the features on ``s*``; a spiral around an intruder that has
  already passed may never get there before the encounter ends (an "unsuccessful resolution": the
  controller "continually attempts to track a spiral about the object"). When the apparent size has
  shrunk with confidence (``E < -expansion_sigmas std``) for ``receding_stop_s`` after the decision
  has settled, the range is opening: avoidance stops and regular control (heading and altitude
  hold) resumes. In guarded mode a *successful resolution* is therefore a stop by either criterion
  (the campaign counts which: ``stop_reason``); a collision course that reappears is re-decided.

Pure Python, plain floats in, a typed state with a reason out. Units: rad, rad/s, 1/s, s.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from spiral_avoid.core.angles import angle_diff
from spiral_avoid.core.errors import InvalidInputError, ParameterError

AVOIDING_ACTIONS = ("redecide", "regular", "none")
"""What a confirmed collision course does while avoiding (after ``settle_s``): take a new decision,
leave the spiral for regular control (altitude and heading hold), or nothing."""


@dataclass(frozen=True)
class GuardConfig:
    """Guard thresholds (``resolution_supervisor`` ``guard_*`` keys) and the frame noise (``feature_ingest``).

    ``miss_sizes`` (intruder sizes), ``expansion_sigmas`` and ``confirm_sigmas`` (std), ``window_s``,
    ``confirm_s`` and ``settle_s`` (s), ``max_redecisions``, ``avoiding_action``
    (:data:`AVOIDING_ACTIONS`), ``hold_vertical_speed_mps`` (m/s), ``receding_stop_s`` (s, 0 = off:
    how long the apparent size must shrink with confidence before avoidance stops); the frame noise
    ``measurement_std_rad`` (rad), ``size_noise_std`` (of ln size) and ``max_gap_s`` (s) as the
    feature and size filters'.
    """

    enabled: bool = False
    miss_sizes: float = 2.0
    expansion_sigmas: float = 3.0
    confirm_sigmas: float = 1.0
    window_s: float = 3.0
    confirm_s: float = 0.3
    settle_s: float = 3.0
    max_redecisions: int = 2
    avoiding_action: str = "redecide"
    hold_vertical_speed_mps: float = 0.2
    receding_stop_s: float = 1.0
    measurement_std_rad: float = 0.04
    size_noise_std: float = 0.05
    max_gap_s: float = 1.0

    def __post_init__(self) -> None:
        if self.avoiding_action not in AVOIDING_ACTIONS:
            raise ParameterError(
                f"resolution_supervisor: guard_avoiding_action must be one of {', '.join(AVOIDING_ACTIONS)}"
                f" (got {self.avoiding_action!r})"
            )

    @classmethod
    def from_params(cls, params: Mapping[str, Mapping[str, Any]]) -> GuardConfig:
        """From the full ``load_params()`` (sections resolution_supervisor and feature_ingest).

        Without ``guard_enabled`` (or with it false) the guard is off and nothing else is read."""
        sup, ing = params["resolution_supervisor"], params["feature_ingest"]
        if not bool(sup.get("guard_enabled", False)):
            return cls()
        return cls(
            enabled=True,
            miss_sizes=float(sup["guard_miss_sizes"]),
            expansion_sigmas=float(sup["guard_expansion_sigmas"]),
            confirm_sigmas=float(sup["guard_confirm_sigmas"]),
            window_s=float(sup["guard_window_s"]),
            confirm_s=float(sup["guard_confirm_s"]),
            settle_s=float(sup["guard_settle_s"]),
            max_redecisions=int(sup["guard_max_redecisions"]),
            avoiding_action=str(sup["guard_avoiding_action"]),
            hold_vertical_speed_mps=float(sup["guard_hold_vertical_speed_mps"]),
            receding_stop_s=float(sup["guard_receding_stop_s"]),
            measurement_std_rad=float(ing["feature_bound_rad"]),
            size_noise_std=float(ing["size_noise_std"]),
            max_gap_s=float(ing["max_frame_gap_s"]),
        )


@dataclass(frozen=True)
class Slope:
    """A least-squares line over a window: the newest fitted value, its slope (per s) and the slope's std."""

    value: float
    slope: float
    std: float
    span_s: float
    frames: int


class SlopeWindow:
    """Least-squares slope of one quantity over the last ``window_s`` seconds of frames.

    ``wrapped`` angles are unwrapped about the newest sample. The slope's std is
    ``noise_std / sqrt(sum (t_i - mean t)^2)`` for a per-frame noise ``noise_std``. A gap longer
    than ``max_gap_s``, time going back, or :meth:`restart` starts again.
    """

    def __init__(self, window_s: float, max_gap_s: float, noise_std: float, *, wrapped: bool = False) -> None:
        self.window_s, self.max_gap_s, self.noise_std, self.wrapped = window_s, max_gap_s, noise_std, wrapped
        self._frames: deque[tuple[float, float]] = deque()
        self._fit: Slope | None = None
        self._fitted = True

    def restart(self) -> None:
        """Forget every frame."""
        self._frames.clear()
        self._fit, self._fitted = None, True

    def add(self, t: float, y: float) -> None:
        """One frame: value ``y`` at ``t`` (s)."""
        if not (math.isfinite(t) and math.isfinite(y)):
            raise InvalidInputError(f"guard frame must be finite, got t={t!r}, value={y!r}")
        if self._frames and (t < self._frames[-1][0] or t - self._frames[-1][0] > self.max_gap_s):
            self._frames.clear()
        self._frames.append((t, y))
        while t - self._frames[0][0] > self.window_s + 1e-9:
            self._frames.popleft()
        self._fitted = False

    def fit(self) -> Slope | None:
        """The line through the window's frames, or None with fewer than 3 frames (kept until the next frame)."""
        if not self._fitted:
            self._fit, self._fitted = self._least_squares(), True
        return self._fit

    def _least_squares(self) -> Slope | None:
        n = len(self._frames)
        if n < 3:
            return None
        t_last, y_last = self._frames[-1]
        ts = [f[0] - t_last for f in self._frames]
        ys = [angle_diff(f[1], y_last) if self.wrapped else f[1] - y_last for f in self._frames]
        t_mean, y_mean = sum(ts) / n, sum(ys) / n
        sxx = sum((t - t_mean) ** 2 for t in ts)
        if sxx <= 0.0:
            return None
        slope = sum((t - t_mean) * (y - y_mean) for t, y in zip(ts, ys, strict=True)) / sxx
        value = y_last + y_mean - slope * t_mean  # the fitted line at the newest frame
        return Slope(value, slope, self.noise_std / math.sqrt(sxx), -ts[0], n)


class Course(StrEnum):
    """What the monitor concludes at one step."""

    UNKNOWN = "unknown"
    """LOS rates or size not estimated yet (or stale): no conclusion, nothing is held or re-decided."""
    CLEAR = "clear"
    """The size does not grow, or the predicted miss exceeds ``miss_sizes``: no collision course."""
    SUSPECTED = "suspected"
    """Growing size and a predicted miss within ``miss_sizes`` (point estimates): the stop is held."""
    CONFIRMED = "confirmed"
    """Also the pessimistic miss within ``miss_sizes``, for ``confirm_s``: a collision course."""


@dataclass(frozen=True)
class GuardInput:
    """What the monitor reads at one step (plain floats).

    ``los_rate`` and ``los_rate_std`` (rad/s), ``los_ready``; ``angular_size`` (rad),
    ``expansion_rate`` and ``expansion_std`` (1/s), ``size_ready`` (:meth:`CollisionCourseMonitor.observe`).
    """

    t: float
    los_rate: float
    los_rate_std: float
    los_ready: bool
    angular_size: float
    expansion_rate: float
    expansion_std: float
    size_ready: bool


@dataclass(frozen=True)
class GuardState:
    """The monitor's output at time ``t`` (s): the course, the numbers behind it and why."""

    t: float
    course: Course
    los_rate_radps: float
    miss_sizes: float
    """Predicted miss distance in intruder sizes from the point estimates (inf when not closing)."""
    miss_upper_sizes: float
    """The same from the pessimistic ends ``w + n_c std``, ``E - n_c std`` (inf when not closing)."""
    expansion_per_s: float
    held_s: float
    reason: str
    receding_s: float = 0.0
    """How long the apparent size has shrunk with confidence (``E < -expansion_sigmas std``), s."""

    @property
    def condition(self) -> bool:
        """A collision course is suspected or confirmed at this step (the stop is held)."""
        return self.course in (Course.SUSPECTED, Course.CONFIRMED)

    @property
    def confirmed(self) -> bool:
        """The pessimistic miss has been within the bound for at least ``confirm_s``."""
        return self.course is Course.CONFIRMED


UNKNOWN_STATE = GuardState(math.nan, Course.UNKNOWN, math.nan, math.nan, math.nan, math.nan, 0.0, "no estimate yet")


def closes_height_gap(sigma: float, sigma_ref: float) -> bool:
    """Whether a reference colatitude keeps the intruder on its side of the horizon but nearer it (rad).

    Algorithm 1's references are fixed, ``pi/2 +- sigma_o*``: right for the first decision, when the
    intruder is near the horizon. Re-applied when the intruder is already farther from the horizon
    on that side, its "no crossing" reference would steer the vehicle toward the intruder's height,
    against its own intent; the guard declines such a re-decision and keeps regular control, which
    holds the height gap. A reference on the other side (crossing) or equal to ``sigma`` is not."""
    now, ref = sigma - 0.5 * math.pi, sigma_ref - 0.5 * math.pi
    return now * ref > 0.0 and abs(ref) < abs(now)


def miss_in_sizes(los_rate_radps: float, expansion_per_s: float, angular_size_rad: float) -> float:
    """Predicted miss distance in intruder sizes: ``sin(phi) / (2 sin(theta/2))``, ``tan(phi) = w / E``.

    ``w`` LOS rate (rad/s), ``E`` expansion rate (1/s, > 0 closing), ``theta`` apparent size (rad);
    inf when not closing (``E <= 0``)."""
    if expansion_per_s <= 0.0:
        return math.inf
    sin_phi = los_rate_radps / math.hypot(los_rate_radps, expansion_per_s)
    return sin_phi / (2.0 * math.sin(0.5 * min(angular_size_rad, math.pi)))


def assess(inp: GuardInput, cfg: GuardConfig) -> tuple[Course, float, float, str]:
    """The CBDR condition at one step: (UNKNOWN / CLEAR / SUSPECTED, miss, pessimistic miss (sizes), reason).

    SUSPECTED here is the monitor's CONFIRMED candidate when the pessimistic miss is within the bound."""
    if not inp.los_ready or not all(math.isfinite(v) for v in (inp.los_rate, inp.los_rate_std)):
        return Course.UNKNOWN, math.nan, math.nan, "LOS rates not estimated yet"
    size = (inp.angular_size, inp.expansion_rate, inp.expansion_std)
    if not inp.size_ready or not all(math.isfinite(v) for v in size) or inp.angular_size <= 0.0:
        return Course.UNKNOWN, math.nan, math.nan, "apparent size not estimated"
    e, e_std = inp.expansion_rate, inp.expansion_std
    if e <= cfg.expansion_sigmas * e_std:
        why = f"size not growing: expansion {e:+.3f} <= {cfg.expansion_sigmas * e_std:.3f} 1/s"
        return Course.CLEAR, math.inf, math.inf, why
    w, n = inp.los_rate, cfg.confirm_sigmas
    miss = miss_in_sizes(w, e, inp.angular_size)
    upper = miss_in_sizes(w + n * inp.los_rate_std, e - n * e_std, inp.angular_size)
    if miss > cfg.miss_sizes:
        why = f"bearing drifts: predicted miss {miss:.1f} > {cfg.miss_sizes:g} sizes (LOS rate {w:.3f} rad/s)"
        return Course.CLEAR, miss, upper, why
    why = (f"constant bearing and growing size: predicted miss {miss:.2f} (at worst {upper:.2f}) sizes, "
           f"LOS rate {w:.3f} rad/s, expansion {e:+.3f} 1/s")
    return Course.SUSPECTED, miss, upper, why



class CollisionCourseMonitor:
    """CBDR monitor: :meth:`add_frame` at each camera frame, :meth:`step` once per control step.

    It keeps least-squares windows (``window_s``) of the colatitude, the world azimuth (rad) and
    ``ln(theta)``, whose slopes are the LOS rates and the expansion rate; they are ready once they
    span half the window. Frame noise: ``measurement_std_rad`` (angles), ``size_noise_std`` (ln size).
    """

    def __init__(self, cfg: GuardConfig) -> None:
        self.cfg = cfg
        w, gap = cfg.window_s, cfg.max_gap_s
        self.sigma = SlopeWindow(w, gap, cfg.measurement_std_rad)
        self.azimuth = SlopeWindow(w, gap, cfg.measurement_std_rad, wrapped=True)
        self.log_size = SlopeWindow(w, gap, cfg.size_noise_std)
        self._since: float | None = None
        self._receding_since: float | None = None
        self.state = UNKNOWN_STATE

    def restart(self) -> None:
        """Forget the windows and the confirmation: a new estimate from the next frames on.

        For a feature-filter restart, and when control switches from the spiral to regular control
        (the relative motion measured so far was the spiral's)."""
        for win in (self.sigma, self.azimuth, self.log_size):
            win.restart()
        self._since = None
        self._receding_since = None
        self.state = UNKNOWN_STATE

    def add_frame(self, t: float, sigma: float, azimuth_world: float, angular_size: float | None) -> None:
        """One camera frame at ``t`` (s): colatitude, world azimuth ``psi + gamma`` and apparent size (rad)."""
        self.sigma.add(t, sigma)
        self.azimuth.add(t, azimuth_world)
        if angular_size is not None and math.isfinite(angular_size) and angular_size > 0.0:
            self.log_size.add(t, math.log(angular_size))

    def observe(self, t: float) -> GuardInput:
        """The windows' estimates as of ``t`` (s)."""
        half = 0.5 * self.cfg.window_s - 1e-9
        fs, fa, fz = self.sigma.fit(), self.azimuth.fit(), self.log_size.fit()
        if fs is not None and fa is not None:
            los_ready = min(fs.span_s, fa.span_s) >= half
            w, w_std = math.hypot(fs.slope, math.sin(fs.value) * fa.slope), max(fs.std, fa.std)
        else:
            los_ready, w, w_std = False, math.nan, math.inf
        if fz is not None:
            size_ready, theta, e, e_std = fz.span_s >= half, math.exp(fz.value), fz.slope, fz.std
        else:
            size_ready, theta, e, e_std = False, math.nan, math.nan, math.inf
        return GuardInput(t, w, w_std, los_ready, theta, e, e_std, size_ready)

    def step(self, t: float) -> GuardState:
        """:meth:`update` with :meth:`observe` of ``t``."""
        return self.update(self.observe(t))

    def update(self, inp: GuardInput) -> GuardState:
        """Assess ``inp`` and advance the confirmation timer; returns (and keeps) the new state."""
        course, miss, upper, reason = assess(inp, self.cfg)
        receding = 0.0
        shrinking = inp.size_ready and math.isfinite(inp.expansion_rate) and math.isfinite(inp.expansion_std)
        if shrinking and inp.expansion_rate < -self.cfg.expansion_sigmas * inp.expansion_std:
            if self._receding_since is None:
                self._receding_since = inp.t
            receding = inp.t - self._receding_since
        else:
            self._receding_since = None
        held = 0.0
        if course is Course.SUSPECTED and upper <= self.cfg.miss_sizes:
            if self._since is None:
                self._since = inp.t
            held = inp.t - self._since
            if held >= self.cfg.confirm_s - 1e-9:
                course = Course.CONFIRMED
        else:
            self._since = None
        self.state = GuardState(inp.t, course, inp.los_rate, miss, upper, inp.expansion_rate, held, reason, receding)
        return self.state
