"""The encounter models: the paper mix's level intruders and the stated joint draws (fixed seeds).

``level`` (the paper mix) draws t_cpa ~ U[5, 55] s, r0 ~ U[0.3, 40] m and a level relative-velocity
heading chi ~ U[0, 2 pi), implies the relative velocity and rejects draws whose intruder speed
exceeds 0.5 m/s. The accepted distributions follow from that rule; the tests below compare them
with the same rule integrated analytically, so a generator that draws anything else fails.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from spiral_avoid.sim.encounters import (
    MIX_MODELS,
    MODELS,
    Encounter,
    EncounterConfig,
    generate_campaign,
    generate_encounter,
    unavoided_cpa,
)

CFG = EncounterConfig()
N = 2000


def ks_pvalue(sample: np.ndarray, cdf: Callable[[np.ndarray], np.ndarray]) -> float:
    """One-sample Kolmogorov-Smirnov test: asymptotic p-value of the sup distance to ``cdf``."""
    x = np.sort(np.asarray(sample, dtype=float))
    n = len(x)
    f = cdf(x)
    d = max(float(np.max(np.arange(1, n + 1) / n - f)), float(np.max(f - np.arange(n) / n)))
    lam = (math.sqrt(n) + 0.12 + 0.11 / math.sqrt(n)) * d
    p = 2.0 * sum((-1) ** (j - 1) * math.exp(-2.0 * j * j * lam * lam) for j in range(1, 101))
    return min(1.0, max(0.0, p))


def uniform_cdf(lo: float, hi: float) -> Callable[[np.ndarray], np.ndarray]:
    return lambda x: np.clip((x - lo) / (hi - lo), 0.0, 1.0)


def speeds(encs: list[Encounter]) -> np.ndarray:
    return np.array([float(np.linalg.norm(e.intruder_velocity_ned)) for e in encs])


@pytest.fixture(scope="module")
def level_collisions() -> list[Encounter]:
    return [generate_encounter("collision", seed, CFG) for seed in range(N)]


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("kind", ["collision", "non-collision", "random"])
def test_every_model_keeps_every_bound_and_its_geometry(model: str, kind: str) -> None:
    cfg = replace(CFG, model=model)
    for seed in range(200):
        e = generate_encounter(kind, seed, cfg)
        assert cfg.r0_min_m <= e.r0_m <= cfg.r0_max_m
        assert cfg.t_cpa_min_s <= e.t_cpa_s <= cfg.t_cpa_max_s
        t, r = unavoided_cpa(e)
        assert t == pytest.approx(e.t_cpa_s, abs=1e-6)
        assert r == pytest.approx(e.miss_distance_m, abs=1e-9)
        v = np.asarray(e.intruder_velocity_ned)
        if model == "per-axis-3d":
            assert np.max(np.abs(v)) <= cfg.intruder_speed_max_mps
        else:
            assert v[2] == 0.0  # level flight (Section III.B, beta = 0)
            assert float(np.linalg.norm(v)) <= cfg.intruder_speed_max_mps + 1e-12


def test_paper_mix_uses_the_level_model_and_stress_mix_is_3d() -> None:
    assert MIX_MODELS == {"paper": "level", "paper-speed": "level-speed", "stress-3d": "per-axis-3d"}
    paper = generate_campaign("paper", 40, 3, CFG)
    stress = generate_campaign("stress-3d", 40, 3, CFG)
    assert all(e.intruder_velocity_ned[2] == 0.0 for e in paper)
    assert sum(abs(e.intruder_velocity_ned[2]) > 0.05 for e in stress) > 20
    assert [e.kind for e in paper] == ["collision", "non-collision"] * 20


def _acceptance(w: np.ndarray, v_own: float, v_max: float) -> np.ndarray:
    """P over chi ~ U[0, 2 pi) that |v_own x + w (cos chi, sin chi)| <= v_max."""
    with np.errstate(divide="ignore", invalid="ignore"):
        c = (v_max**2 - v_own**2 - w**2) / (2.0 * v_own * w)
    return 1.0 - np.arccos(np.clip(c, -1.0, 1.0)) / math.pi


def _level_r0_cdf(cfg: EncounterConfig) -> tuple[np.ndarray, np.ndarray]:
    """Analytic CDF of the accepted r0 of ``level`` collision encounters (numerical integration)."""
    r = np.linspace(cfg.r0_min_m, cfg.r0_max_m, 801)
    t = np.linspace(cfg.t_cpa_min_s, cfg.t_cpa_max_s, 801)
    acc = _acceptance(r[:, None] / t[None, :], cfg.own_speed_mps, cfg.intruder_speed_max_mps)
    density = acc.mean(axis=1)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(r))])
    return r, cdf / cdf[-1]


def test_level_r0_follows_the_stated_joint_draw(level_collisions: list[Encounter]) -> None:
    r, cdf = _level_r0_cdf(CFG)
    r0 = np.array([e.r0_m for e in level_collisions])
    p = ks_pvalue(r0, lambda x: np.interp(x, r, cdf))
    assert p > 0.01, p
    # and it is not uniform on [0.3, 40] m: the speed bound rejects long fast starts
    assert ks_pvalue(r0, uniform_cdf(CFG.r0_min_m, CFG.r0_max_m)) < 1e-6


def test_level_t_cpa_given_r0_and_relative_heading(level_collisions: list[Encounter]) -> None:
    # Below r0 = 2 m, |v_rel| = r0 / t_cpa <= 0.4 m/s, so |v_own + v_rel| <= 0.5 m/s: no draw is
    # rejected and t_cpa and the relative heading chi keep their uniform distributions there.
    close = [e for e in level_collisions if e.r0_m < 2.0]
    assert len(close) > 50
    t = np.array([e.t_cpa_s for e in close])
    assert ks_pvalue(t, uniform_cdf(CFG.t_cpa_min_s, CFG.t_cpa_max_s)) > 0.01
    chi = np.array([math.atan2(-e.intruder_position_ned[1], -e.intruder_position_ned[0]) for e in close])
    assert ks_pvalue(np.mod(chi, 2 * math.pi), uniform_cdf(0.0, 2 * math.pi)) > 0.01


def test_level_intruder_heading_is_mirror_symmetric(level_collisions: list[Encounter]) -> None:
    """Nothing in the draw prefers left or right of the own heading (north)."""
    east = np.array([e.intruder_velocity_ned[1] for e in level_collisions])
    assert abs(float(np.mean(east > 0.0)) - 0.5) < 4 * 0.5 / math.sqrt(N)
    assert abs(float(np.mean(east))) < 4 * float(np.std(east)) / math.sqrt(N)
    assert speeds(level_collisions).max() <= CFG.intruder_speed_max_mps


def test_level_speed_model_draws_the_speed_and_heading_of_table_ii() -> None:
    """``level-speed``: signed speed ~ U[-0.5, 0.5] along Phi ~ U[0, 2 pi), kept when r0 <= 40 m;
    with a generous r0 bound nothing is rejected and the draws are exactly the stated ones."""
    cfg = replace(CFG, model="level-speed", r0_min_m=0.0, r0_max_m=1e3)
    encs = [generate_encounter("collision", seed, cfg) for seed in range(N)]
    s = speeds(encs)
    assert ks_pvalue(s, uniform_cdf(0.0, 0.5)) > 0.01  # |U[-0.5, 0.5]|
    phi = np.array([math.atan2(e.intruder_velocity_ned[1], e.intruder_velocity_ned[0]) for e in encs])
    assert ks_pvalue(np.mod(phi, 2 * math.pi), uniform_cdf(0.0, 2 * math.pi)) > 0.01
    assert all(e.intruder_velocity_ned[2] == 0.0 for e in encs)
