"""Feature-rate filter on wrapped angles, with missing frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spiral_avoid.core.angles import wrap
from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.core.rates import FeatureRateFilter, RateFilterConfig


def feed(
    f: FeatureRateFilter,
    times: np.ndarray,
    sigma0: float,
    sdot: float,
    gamma0: float,
    gdot: float,
    noise: float,
    seed: int = 1,
):
    rng = np.random.default_rng(seed)
    est = None
    for t in times:
        s = sigma0 + sdot * t + rng.normal(0, noise)
        g = wrap(gamma0 + gdot * t + rng.normal(0, noise))
        est = f.update(float(t), s, g)
    assert est is not None
    return est


def test_recovers_constant_rates_with_noise() -> None:
    f = FeatureRateFilter(RateFilterConfig(measurement_std_rad=0.04, process_noise=0.01))
    est = feed(f, np.arange(0, 5, 0.1), 1.2, 0.05, 0.3, -0.08, 0.04)
    assert est.ready
    assert est.sigma_dot == pytest.approx(0.05, abs=0.03)
    assert est.gamma_dot == pytest.approx(-0.08, abs=0.03)


def test_wrap_across_pi_gives_no_rate_spike() -> None:
    f = FeatureRateFilter(RateFilterConfig(measurement_std_rad=0.01, process_noise=0.01))
    times = np.arange(0, 3, 0.1)
    rates = []
    for t in times:
        est = f.update(float(t), 1.5, wrap(math.pi - 0.5 + 0.4 * t))  # crosses +pi at t = 1.25 s
        rates.append(est.gamma_dot)
    assert max(abs(r - 0.4) for r in rates[10:]) < 0.1


def test_missing_frames_predict_over_real_time() -> None:
    f = FeatureRateFilter(RateFilterConfig(measurement_std_rad=0.001, process_noise=0.001, max_gap_s=1.0))
    times = np.array([t for t in np.arange(0, 4, 0.1) if not 1.0 < t < 1.8])  # 0.7 s hole
    est = feed(f, times, 1.0, 0.1, 0.0, 0.1, 0.0)
    assert est.sigma_dot == pytest.approx(0.1, abs=0.01) and f.restarts == 0
    ahead = f.estimate(float(times[-1]) + 0.05)
    assert ahead.sigma == pytest.approx(est.sigma + 0.005, abs=1e-3)


def test_long_gap_restarts_and_warms_up_again() -> None:
    f = FeatureRateFilter(RateFilterConfig(max_gap_s=0.5, min_frames=5))
    feed(f, np.arange(0, 1, 0.1), 1.0, 0.0, 0.0, 0.0, 0.0)
    est = f.update(3.0, 1.0, 0.0)
    assert f.restarts == 1 and not est.ready and est.frames == 1


@pytest.mark.parametrize(
    ("t", "s", "g"),
    [(math.nan, 1.0, 0.0), (0.1, math.nan, 0.0), (0.1, 1.0, math.inf), (0.1, -0.2, 0.0), (0.1, 4.0, 0.0)],
)
def test_bad_frames_are_rejected(t: float, s: float, g: float) -> None:
    f = FeatureRateFilter()
    with pytest.raises(InvalidInputError):
        f.update(t, s, g)


def test_time_reversal_is_rejected_and_state_kept() -> None:
    f = FeatureRateFilter()
    f.update(1.0, 1.0, 0.0)
    with pytest.raises(InvalidInputError):
        f.update(0.5, 1.0, 0.0)
    assert f.frames == 1
