"""Feature-rate estimation from image-rate features (a small Kalman filter on wrapped angles).

Each feature (sigma, gamma) has its own constant-rate Kalman filter with state [angle, rate].
Two filters run side by side on the same frames: a responsive one (``process_noise``) whose
features and rates feed the controller, and a slow one (``decision_process_noise``) whose rates
feed Algorithms 1-2. The estimate is ``ready`` for the decision once the slow filter's rate
standard deviation is at most ``ready_rate_std_radps`` (the parameter ``rate_bound_radps``: the paper's
expected rate uncertainty vs_sdot, the very value the decision's eta = vs_s * vs_sdot uses, so eta means
what the paper assumes) and ``min_frames`` have been fused; the measurement noise std is
``feature_bound_rad`` (vs_s), the decision's too.
Innovations use the wrapped difference, so gamma crossing +-pi does not produce a rate spike;
sigma is kept in [0, pi]. Frames may be missing: the filter predicts over the real elapsed
time, and a gap longer than ``max_gap_s`` restarts it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from spiral_avoid.core.angles import angle_diff, wrap
from spiral_avoid.core.errors import InvalidInputError

INITIAL_RATE_STD = 1.0  # rad/s, prior on the rate at (re)start


@dataclass(frozen=True)
class RateFilterConfig:
    """Noise model: measurement std (rad), white-acceleration PSD (rad^2/s^3), gap and warm-up."""

    measurement_std_rad: float = 0.04
    process_noise: float = 0.05
    max_gap_s: float = 1.0
    min_frames: int = 5
    decision_process_noise: float = 0.001
    ready_rate_std_radps: float = 0.04

    @classmethod
    def from_params(cls, p: Mapping[str, Any]) -> RateFilterConfig:
        """From ``load_params()["feature_ingest"]``."""
        return cls(
            measurement_std_rad=float(p["feature_bound_rad"]),
            process_noise=float(p["rate_process_noise"]),
            max_gap_s=float(p["max_frame_gap_s"]),
            min_frames=int(p["min_frames_for_rate"]),
            decision_process_noise=float(p["decision_process_noise"]),
            ready_rate_std_radps=float(p["rate_bound_radps"]),
        )


@dataclass(frozen=True)
class FeatureEstimate:
    """Filtered features (rad) and rates (rad/s) at time ``t`` (s); ``ready`` once warmed up."""

    t: float
    sigma: float
    gamma: float
    sigma_dot: float
    gamma_dot: float
    ready: bool
    frames: int
    decision_sigma_dot: float = 0.0
    decision_gamma_dot: float = 0.0
    rate_std: float = math.inf

    def at(self, t: float) -> tuple[float, float]:
        """``(sigma, gamma)`` extrapolated with the rates to ``t`` (s, not before :attr:`t`): sigma
        clipped to [0, pi], gamma wrapped. The same prediction :meth:`FeatureRateFilter.estimate`
        makes from the filter state, for a consumer that holds only the published estimate (the
        ``vpc_controller`` node between 10 Hz frames)."""
        dt = max(0.0, t - self.t)
        return min(math.pi, max(0.0, self.sigma + self.sigma_dot * dt)), wrap(self.gamma + self.gamma_dot * dt)


class ConstantRateKF:
    """Constant-rate Kalman filter [value, rate] for one scalar; ``wrapped`` uses circle-minus innovations."""

    def __init__(self, wrapped: bool, r: float, q: float) -> None:
        self.wrapped = wrapped
        self.r = r
        self.q = q
        self.x = 0.0
        self.v = 0.0
        self.p00 = self.p01 = self.p11 = 0.0

    def start(self, z: float) -> None:
        self.x, self.v = z, 0.0
        self.p00, self.p01, self.p11 = self.r, 0.0, INITIAL_RATE_STD**2

    def predict(self, dt: float) -> None:
        q = self.q
        self.x += self.v * dt
        if self.wrapped:
            self.x = wrap(self.x)
        p00 = self.p00 + dt * (2.0 * self.p01 + dt * self.p11) + q * dt**3 / 3.0
        p01 = self.p01 + dt * self.p11 + q * dt**2 / 2.0
        self.p00, self.p01, self.p11 = p00, p01, self.p11 + q * dt

    def update(self, z: float) -> None:
        innov = angle_diff(z, self.x) if self.wrapped else z - self.x
        s = self.p00 + self.r
        k0, k1 = self.p00 / s, self.p01 / s
        self.x += k0 * innov
        self.v += k1 * innov
        if self.wrapped:
            self.x = wrap(self.x)
        p00, p01, p11 = self.p00, self.p01, self.p11
        self.p00 = (1.0 - k0) * p00
        self.p01 = (1.0 - k0) * p01
        self.p11 = p11 - k1 * p01

    def peek(self, dt: float) -> tuple[float, float]:
        x = self.x + self.v * dt
        return (wrap(x) if self.wrapped else x), self.v


def steady_rate_std(measurement_std_rad: float, process_noise: float, frame_period_s: float) -> float:
    """The rate standard deviation (rad/s) a :class:`ConstantRateKF` settles at with frames every
    ``frame_period_s`` (s): the lowest the readiness test can ever see. A ``ready_rate_std_radps`` at or
    below it is never reached, so the decision would never be taken."""
    kf = ConstantRateKF(False, measurement_std_rad**2, process_noise)
    kf.start(0.0)
    prev = math.inf
    for _ in range(100_000):
        kf.predict(frame_period_s)
        kf.update(0.0)
        if abs(kf.p11 - prev) <= 1e-15 * max(1.0, kf.p11):
            break
        prev = kf.p11
    return math.sqrt(kf.p11)


class FeatureRateFilter:
    """Filters de-rotated features arriving at the image rate; call :meth:`update` per frame."""

    def __init__(self, cfg: RateFilterConfig | None = None) -> None:
        self.cfg = cfg or RateFilterConfig()
        r = self.cfg.measurement_std_rad**2
        self._sigma = ConstantRateKF(False, r, self.cfg.process_noise)
        self._gamma = ConstantRateKF(True, r, self.cfg.process_noise)
        self._sigma_d = ConstantRateKF(False, r, self.cfg.decision_process_noise)
        self._gamma_d = ConstantRateKF(True, r, self.cfg.decision_process_noise)
        self._filters = ((self._sigma, self._sigma_d), (self._gamma, self._gamma_d))
        self._t: float | None = None
        self._frames = 0
        self.restarts = 0

    @property
    def frames(self) -> int:
        """Frames fused since the last (re)start."""
        return self._frames

    def reset(self) -> None:
        """Forget everything; the next frame starts the filter again."""
        self._t = None
        self._frames = 0

    def update(self, t: float, sigma: float, gamma: float) -> FeatureEstimate:
        """Fuse one frame taken at ``t`` (s). Raises :class:`InvalidInputError` on NaN or time reversal."""
        for name, v in (("t", t), ("sigma", sigma), ("gamma", gamma)):
            if not math.isfinite(v):
                raise InvalidInputError(f"feature frame has non-finite {name}: {v!r}")
        if not 0.0 <= sigma <= math.pi:
            raise InvalidInputError(f"sigma must lie in [0, pi], got {sigma!r}")
        gamma = wrap(gamma)
        if self._t is not None and t < self._t:
            raise InvalidInputError(f"frame time {t:.6f} s is before the previous frame {self._t:.6f} s")
        if self._t is None or t - self._t > self.cfg.max_gap_s:
            if self._t is not None:
                self.restarts += 1
            for pair, z in zip(self._filters, (sigma, gamma), strict=True):
                for kf in pair:
                    kf.start(z)
            self._frames = 1
        else:
            dt = t - self._t
            for pair, z in zip(self._filters, (sigma, gamma), strict=True):
                for kf in pair:
                    kf.predict(dt)
                    kf.update(z)
            for kf in self._filters[0]:
                kf.x = min(math.pi, max(0.0, kf.x))
            self._frames += 1
        self._t = t
        return self.estimate(t)

    def estimate(self, t: float) -> FeatureEstimate:
        """Estimate predicted to time ``t`` (s) without fusing; valid after the first frame."""
        if self._t is None:
            raise InvalidInputError("no feature frame received yet")
        dt = max(0.0, t - self._t)
        s, sd = self._sigma.peek(dt)
        g, gd = self._gamma.peek(dt)
        rate_std = math.sqrt(max(self._sigma_d.p11, self._gamma_d.p11))
        return FeatureEstimate(
            t=t,
            sigma=min(math.pi, max(0.0, s)),
            gamma=g,
            sigma_dot=sd,
            gamma_dot=gd,
            ready=self._frames >= self.cfg.min_frames
            and dt <= self.cfg.max_gap_s
            and rate_std <= self.cfg.ready_rate_std_radps,
            frames=self._frames,
            decision_sigma_dot=self._sigma_d.v,
            decision_gamma_dot=self._gamma_d.v,
            rate_std=rate_std,
        )
