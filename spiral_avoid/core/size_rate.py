"""Expansion-rate estimation from the intruder's apparent angular size (image rate).

The camera reports the intruder's apparent angular size ``theta`` (rad) with each bearing. For an
object of fixed physical size ``L`` at range ``r``, ``theta ~ L / r`` once ``r >> L``, so
``d ln(theta)/dt = -r_dot / r``: the *expansion rate* (1/s) is range-free (it needs neither ``L``
nor ``r``) and positive while the range closes. A constant-rate Kalman filter on ``ln(theta)``
estimates it; the log makes relative (log-normal) size noise additive with a constant std.
This is the paper's "qualitative measure of the rate of change of object size" (Section IV.A).
Frames may be missing: the filter predicts over the real elapsed time, and a gap longer than
``max_gap_s`` restarts it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.rates import ConstantRateKF

MIN_ANGULAR_SIZE_RAD = 1e-6
"""Smallest size accepted (rad); a detector reports at least a pixel, far above this."""


@dataclass(frozen=True)
class SizeFilterConfig:
    """Noise model: std of ``ln(theta)`` per frame (relative size noise), PSD (1/s^3), gap (s)."""

    log_size_noise_std: float = 0.05
    process_noise: float = 0.001
    max_gap_s: float = 1.0
    min_frames: int = 5

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> SizeFilterConfig:
        """From ``load_params()["feature_ingest"]``."""
        return cls(
            log_size_noise_std=float(p["size_noise_std"]),
            process_noise=float(p["size_process_noise"]),
            max_gap_s=float(p["max_frame_gap_s"]),
            min_frames=int(p["min_frames_for_rate"]),
        )


@dataclass(frozen=True)
class SizeEstimate:
    """Filtered angular size (rad) and expansion rate ``d ln(theta)/dt`` (1/s) with its std."""

    t: float
    angular_size_rad: float
    expansion_rate_per_s: float
    expansion_std_per_s: float
    frames: int
    ready: bool

    @property
    def growing(self) -> bool:
        """True when the size grows by more than two standard deviations of the rate."""
        return self.ready and self.expansion_rate_per_s > 2.0 * self.expansion_std_per_s


class SizeRateFilter:
    """Filters angular sizes arriving at the image rate; call :meth:`update` per frame."""

    def __init__(self, cfg: SizeFilterConfig | None = None) -> None:
        self.cfg = cfg or SizeFilterConfig()
        self._kf = ConstantRateKF(False, self.cfg.log_size_noise_std**2, self.cfg.process_noise)
        self._t: float | None = None
        self._frames = 0
        self.restarts = 0

    def reset(self) -> None:
        """Forget everything; the next frame starts the filter again."""
        self._t = None
        self._frames = 0

    def update(self, t: float, angular_size_rad: float) -> SizeEstimate:
        """Fuse one size taken at ``t`` (s). Raises :class:`InvalidInputError` on bad input."""
        if not math.isfinite(t) or not math.isfinite(angular_size_rad):
            raise InvalidInputError(f"size frame has a non-finite value: t={t!r}, size={angular_size_rad!r}")
        if not MIN_ANGULAR_SIZE_RAD <= angular_size_rad <= math.pi:
            raise InvalidInputError(f"angular size must lie in [1e-6, pi] rad, got {angular_size_rad!r}")
        if self._t is not None and t < self._t:
            raise InvalidInputError(f"size time {t:.6f} s is before the previous one {self._t:.6f} s")
        z = math.log(angular_size_rad)
        if self._t is None or t - self._t > self.cfg.max_gap_s:
            if self._t is not None:
                self.restarts += 1
            self._kf.start(z)
            self._frames = 1
        else:
            self._kf.predict(t - self._t)
            self._kf.update(z)
            self._frames += 1
        self._t = t
        return self.estimate(t)

    def estimate(self, t: float) -> SizeEstimate:
        """Estimate predicted to ``t`` (s) without fusing; valid after the first frame."""
        if self._t is None:
            raise InvalidInputError("no size frame received yet")
        dt = max(0.0, t - self._t)
        log_size, rate = self._kf.peek(dt)
        return SizeEstimate(
            t=t,
            angular_size_rad=math.exp(log_size),
            expansion_rate_per_s=rate,
            expansion_std_per_s=math.sqrt(max(0.0, self._kf.p11)),
            frames=self._frames,
            ready=self._frames >= self.cfg.min_frames and dt <= self.cfg.max_gap_s,
        )
