"""Encounter generator: geometry of each kind, bounds, JSON round trip, campaign seeding."""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from spiral_avoid.core.errors import InvalidInputError
from spiral_avoid.sim.camera import CameraConfig, SphericalCamera
from spiral_avoid.sim.encounters import (
    Encounter,
    EncounterConfig,
    camera_rng,
    campaign_encounter_seed,
    generate_campaign,
    generate_encounter,
    plant_rng,
    unavoided_cpa,
    unavoided_min_range,
)
from spiral_avoid.sim.plant import PlantConfig, QuadrotorPlant

CFG = EncounterConfig()


def batch(kind: str, n: int = 300) -> list[Encounter]:
    return [generate_encounter(kind, seed, CFG) for seed in range(n)]


def check_common_bounds(e: Encounter) -> None:
    rel0 = np.asarray(e.intruder_position_ned) - np.asarray(e.own_position_ned)
    assert e.r0_m == pytest.approx(float(np.linalg.norm(rel0)), abs=1e-9)
    assert CFG.r0_min_m <= e.r0_m <= CFG.r0_max_m
    assert CFG.t_cpa_min_s <= e.t_cpa_s <= CFG.t_cpa_max_s
    assert max(abs(v) for v in e.intruder_velocity_ned) <= CFG.intruder_speed_max_mps
    assert e.duration_s == pytest.approx(e.t_cpa_s + CFG.duration_margin_s)
    assert e.own_speed_mps == CFG.own_speed_mps


def test_collision_geometry() -> None:
    encs = batch("collision")
    for e in encs:
        check_common_bounds(e)
        t, r = unavoided_cpa(e)
        assert r < 1e-9
        assert unavoided_min_range(e) < 1e-9
        assert t == pytest.approx(e.t_cpa_s, abs=1e-6)
        assert np.allclose(e.intruder_position_at(e.t_cpa_s), e.own_unavoided_position_at(e.t_cpa_s))
        assert e.miss_distance_m == 0.0
    t_cpa = np.array([e.t_cpa_s for e in encs])
    assert t_cpa.min() < 10.0 and t_cpa.max() > 45.0  # the whole range is used


def test_non_collision_geometry() -> None:
    encs = batch("non-collision")
    for e in encs:
        check_common_bounds(e)
        assert CFG.miss_distance_min_m <= e.miss_distance_m <= CFG.miss_distance_max_m
        t, r = unavoided_cpa(e)
        assert r == pytest.approx(e.miss_distance_m, abs=1e-9)
        assert t == pytest.approx(e.t_cpa_s, abs=1e-6)
    assert min(e.miss_distance_m for e in encs) > 2 * 0.25  # never a collision unavoided


def test_random_geometry() -> None:
    for e in batch("random"):
        check_common_bounds(e)
        t, r = unavoided_cpa(e)
        assert t == pytest.approx(e.t_cpa_s, abs=1e-9)
        assert r == pytest.approx(e.miss_distance_m, abs=1e-9)


def test_r0_bound_is_enforced_by_resampling() -> None:
    tight = replace(CFG, r0_max_m=10.0)
    for seed in range(100):
        for kind in ("collision", "non-collision", "random"):
            assert generate_encounter(kind, seed, tight).r0_m <= 10.0


@pytest.mark.parametrize("kind", ["collision", "non-collision", "random"])
def test_json_round_trip_is_exact(kind: str) -> None:
    e = generate_encounter(kind, 1234, CFG, index=7, campaign_seed=99)
    text = e.to_json()
    back = Encounter.from_json(text)
    assert back == e
    assert back.to_json() == text
    assert Encounter.from_dict(json.loads(json.dumps(e.to_dict()))) == e
    assert json.loads(text)["kind"] == kind


def test_from_dict_rejects_bad_records() -> None:
    d = generate_encounter("collision", 1, CFG).to_dict()
    with pytest.raises(InvalidInputError):
        Encounter.from_dict({**d, "extra": 1})
    with pytest.raises(InvalidInputError):
        Encounter.from_dict({k: v for k, v in d.items() if k != "t_cpa_s"})
    with pytest.raises(InvalidInputError):
        Encounter.from_dict({**d, "kind": "head-on"})
    with pytest.raises(InvalidInputError):
        Encounter.from_json("[1, 2]")
    with pytest.raises(InvalidInputError):
        generate_encounter("head-on", 1, CFG)


def test_seeds_reproduce_encounters_and_noise() -> None:
    assert generate_encounter("random", 42, CFG) == generate_encounter("random", 42, CFG)
    assert generate_encounter("random", 42, CFG) != generate_encounter("random", 43, CFG)
    from_rng = generate_encounter("collision", np.random.default_rng(3), CFG)
    assert generate_encounter("collision", from_rng.seed, CFG) == from_rng
    e = generate_encounter("collision", 42, CFG)
    assert plant_rng(e).standard_normal(4).tolist() == plant_rng(e).standard_normal(4).tolist()
    assert plant_rng(e).standard_normal(4).tolist() != camera_rng(e).standard_normal(4).tolist()


def test_campaign_mix_counts() -> None:
    def kinds(mix: str, n: int) -> Counter[str]:
        return Counter(e.kind for e in generate_campaign(mix, n, 5, CFG))

    assert kinds("paper", 10) == {"collision": 5, "non-collision": 5}
    assert kinds("paper", 7) == {"collision": 4, "non-collision": 3}
    assert kinds("collision", 6) == {"collision": 6}
    assert kinds("non-collision", 6) == {"non-collision": 6}
    assert kinds("random", 6) == {"random": 6}
    with pytest.raises(InvalidInputError):
        generate_campaign("mixed", 4, 5, CFG)


def test_campaign_seeding_is_per_index() -> None:
    full = generate_campaign("paper", 12, 2024, CFG)
    assert [e.index for e in full] == list(range(12))
    assert len({e.seed for e in full}) == 12
    assert all(0 <= e.seed < 2**63 for e in full)
    # any worker can rebuild encounter i from (campaign seed, i) alone
    for e in full:
        assert generate_encounter(
            e.kind, campaign_encounter_seed(2024, e.index), CFG, index=e.index, campaign_seed=2024
        ) == e
    assert generate_campaign("paper", 6, 2024, CFG) == full[:6]
    assert generate_campaign("paper", 12, 2025, CFG) != full


def test_config_from_params(params: dict[str, dict[str, Any]]) -> None:
    cfg = EncounterConfig.from_params(params["quadrotor_sim"])
    assert (cfg.t_cpa_min_s, cfg.t_cpa_max_s) == (5.0, 55.0)
    assert (cfg.r0_min_m, cfg.r0_max_m) == (0.3, 40.0)  # Table II's 0, moved outside the 0.25 m collision radius
    assert cfg.model == "level"
    assert cfg.own_speed_mps == params["quadrotor_sim"]["forward_speed_mps"]
    assert generate_campaign("paper", 4, 1) == generate_campaign("paper", 4, 1, cfg)


def test_unavoided_plant_meets_a_collision_intruder() -> None:
    """The generator's 'unavoided path' is what the clean plant flies at hover thrust."""
    e = generate_encounter("collision", 17, CFG)
    plant = QuadrotorPlant(
        PlantConfig().without_disturbances(),
        plant_rng(e),
        position_ned=e.own_position_ned,
        yaw_rad=e.own_heading_rad,
        speed_mps=e.own_speed_mps,
    )
    cam = SphericalCamera(CameraConfig(noise_enabled=False), camera_rng(e))
    ts = 0.025
    ranges, sigmas = [], []
    for k in range(round(e.duration_s / ts)):
        t = k * ts
        rel = e.intruder_position_at(t) - plant.state.position
        ranges.append(float(np.linalg.norm(rel)))
        if cam.frame_due(k) and ranges[-1] > 0.5:
            sigmas.append(float(np.arccos(np.clip(cam.observe(plant.state, e.intruder_position_at(t))[2], -1, 1))))
        plant.step(plant.hover_thrust(), 0.0, ts)
    assert min(ranges) < 0.05
    assert abs(int(np.argmin(ranges)) * ts - e.t_cpa_s) < 0.5
    assert all(math.isfinite(s) for s in sigmas)
