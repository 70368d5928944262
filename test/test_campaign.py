"""In-process encounters and the Monte Carlo campaign (issue: Table I reproduction)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from spiral_avoid.campaign.cli import main as campaign_main
from spiral_avoid.campaign.encounter_run import EncounterResult, EncounterRunner
from spiral_avoid.campaign.engines import jobs_for, run_local, run_ray
from spiral_avoid.campaign.stats import risk_ratio, wilson
from spiral_avoid.core.outcome import classify, is_collision
from spiral_avoid.core.params import load_params
from spiral_avoid.sim.encounters import Encounter, generate_campaign

OWN = (0.0, 0.0, -10.0)


def head_on(seed: int = 3) -> Encounter:
    """Intruder 8 m dead ahead flying south at 0.2 m/s: unavoided CPA 0 m at t = 26.7 s."""
    return Encounter(
        kind="collision", seed=seed, t_cpa_s=8.0 / 0.3, r0_m=8.0, miss_distance_m=0.0, duration_s=50.0,
        own_position_ned=OWN, own_heading_rad=0.0, own_speed_mps=0.1,
        intruder_position_ned=(8.0, 0.0, -10.0), intruder_velocity_ned=(-0.2, 0.0, 0.0),
    )


def behind_right(seed: int = 4) -> Encounter:
    """Intruder behind on the right (gamma about 135 deg), outside the danger area."""
    return Encounter(
        kind="random", seed=seed, t_cpa_s=5.0, r0_m=5.0, miss_distance_m=3.5, duration_s=12.0,
        own_position_ned=OWN, own_heading_rad=0.0, own_speed_mps=0.1,
        intruder_position_ned=(-3.5, 3.5, -10.0), intruder_velocity_ned=(0.0, 0.05, 0.0),
    )


@pytest.fixture(scope="module")
def runner() -> EncounterRunner:
    return EncounterRunner(load_params())


def strip_wall(r: EncounterResult) -> EncounterResult:
    return replace(r, wall_s=0.0)


def test_classification() -> None:
    assert classify(0.1, True) == "collision"
    assert classify(math.nan, False) == "collision"
    assert classify(0.3, True) == "successful"
    assert classify(0.3, False) == "unsuccessful"
    assert classify(0.25, False) == "unsuccessful"  # at the radius: not inside it
    assert classify(None, True) == "successful" and not is_collision(None)  # no range known


def test_fixed_encounter_is_bit_for_bit_reproducible(runner: EncounterRunner) -> None:
    enc = Encounter.from_json(head_on().to_json())
    a = runner.fly(enc, record=True)
    b = runner.fly(enc, record=True)
    assert a.min_range_m == b.min_range_m and a.k_d == b.k_d and a.k_s == b.k_s
    assert [tuple(p) for p in a.own] == [tuple(p) for p in b.own]
    assert a.thrust_n == b.thrust_n and a.yaw_rate_cmd == b.yaw_rate_cmd


def test_head_on_collision_is_avoided_and_stop_fires(runner: EncounterRunner) -> None:
    base = runner.run(head_on(), avoidance=False)
    assert base.outcome == "collision"  # it really is a collision without avoidance
    res = runner.run(head_on(), avoidance=True)
    assert res.outcome == "successful", res
    assert res.min_range_m > 0.25 and res.k_s is not None and res.k_d is not None and res.k_s > res.k_d
    assert res.azimuth_branch == "danger/convergent" and "CAR 162(2)" in res.rule


def test_outside_danger_area_produces_no_movement(runner: EncounterRunner) -> None:
    log = runner.fly(behind_right(), record=True)
    d = log.decision
    assert d is not None and d.azimuth.branch.value == "outside"
    k_d = log.k_d
    assert k_d is not None
    # gamma* is the azimuth seen at detection, so the VPC has no feature error to remove
    assert d.gamma_ref == log.gamma[k_d] and d.gamma_ref > math.pi / 2
    heading_change = max(abs(y) for y in log.yaw)
    assert heading_change < math.radians(10.0)


def test_collision_encounters_collide_without_avoidance(runner: EncounterRunner) -> None:
    encs = [e for e in generate_campaign("collision", 4, 11)]
    outcomes = [runner.run(e, avoidance=False).outcome for e in encs]
    assert outcomes == ["collision"] * 4


def test_worker_count_and_engine_do_not_change_results() -> None:
    encs = generate_campaign("paper", 4, 5)
    for e in encs:  # keep it short: the first 8 s of each encounter
        assert e.duration_s > 8.0
    short = [replace(e, duration_s=8.0) for e in encs]
    params = load_params()
    jobs = jobs_for(short, baseline=True)

    def norm(rs: list[EncounterResult]) -> list[EncounterResult]:
        return sorted((strip_wall(r) for r in rs), key=lambda r: (r.index, r.avoidance))

    one = norm(list(run_local(jobs, params, workers=1)))
    two = norm(list(run_local(jobs, params, workers=2)))
    assert one == two
    ray = pytest.importorskip("ray")
    del ray
    via_ray = norm(list(run_ray(jobs, params, workers=2, address=None)))
    assert via_ray == one


def test_intervals() -> None:
    lo, hi = wilson(14, 500)
    assert lo < 14 / 500 < hi and lo > 0.0 and hi < 0.05
    rr, (rlo, rhi) = risk_ratio(14, 500, 480, 500)
    assert rlo < rr < rhi and rr == pytest.approx((14 / 500) / (480 / 500))
    rr0, ci0 = risk_ratio(0, 10, 10, 10)  # zero cells: Haldane correction, still finite
    assert math.isfinite(rr0) and ci0[0] < rr0 < ci0[1]


def test_cli_quick_writes_every_output(tmp_path: Path) -> None:
    out = tmp_path / "c"
    rc = campaign_main(["--quick", "--encounters", "2", "--workers", "1", "--out", str(out), "--plots", "1",
                        "--no-progress", "--seed", "2"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["collision"]["total"] + summary["non_collision"]["total"] == 12
    assert set(summary["collision"]) >= {"total", "collisions", "successful", "unsuccessful"}
    assert "baseline_no_avoidance" in summary and "risk_ratio" in summary
    assert summary["wall_s"] > 0 and summary["sim_s"] > 0
    assert "paper 14" in (out / "table.md").read_text()
    rows = (out / "encounters.csv").read_text().splitlines()
    assert len(rows) == 13 and "decision_branch" in rows[0] and "k_s" in rows[0]
    assert list(out.glob("tracks_*.png")) and list(out.glob("flight_*.png"))


def test_cli_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert campaign_main(["--encounters", "0", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "error" in capsys.readouterr().err


def overtaken_ahead(seed: int = 0) -> Encounter:
    """Own vehicle at 0.5 m/s catching up an intruder 3 m ahead that flies the same way at 0.1 m/s."""
    return Encounter(
        kind="random", seed=seed, t_cpa_s=7.0, r0_m=3.0, miss_distance_m=0.05, duration_s=2.0,
        own_position_ned=OWN, own_heading_rad=0.0, own_speed_mps=0.5,
        intruder_position_ned=(3.0, 0.05, -10.1), intruder_velocity_ned=(0.1, 0.0, 0.0),
    )


def test_results_carry_both_overtaking_cues_and_the_one_that_decided(runner: EncounterRunner) -> None:
    # Overtaking, seen without camera noise: ground truth and image agree, and either cue decides CAR 162(3).
    p = load_params()
    p["quadrotor_sim"].update(forward_speed_mps=0.5, feature_noise_enabled=False)
    for cue in ("truth", "image"):
        r = EncounterRunner(p, vpc=runner.vpc, overtaking_cue=cue).run(overtaken_ahead())
        assert (r.overtaking_cue, r.overtaking_truth, r.overtaking_image) == (cue, True, True), r
        assert r.overtaking_image_reason == "overtaking" and r.rule == "CAR 162(4); CAR 162(3)"
    # Head-on: not overtaking by either cue. The cue may come from the parameters; "truth" is the default
    # and gives the same flight as "image" when both say no.
    short = replace(head_on(), duration_s=3.0)
    via_param = load_params()
    via_param["avoidance_decision"]["overtaking_cue"] = "image"
    image = EncounterRunner(via_param, vpc=runner.vpc).run(short)
    truth = runner.run(short)
    assert (truth.overtaking_cue, image.overtaking_cue) == ("truth", "image")
    assert truth.overtaking_truth is False and truth.overtaking_image is False
    assert truth.overtaking_image_reason in ("not_behind", "not_closing")
    assert replace(strip_wall(image), overtaking_cue="truth") == strip_wall(truth)
    # No decision, no cue values.
    base = runner.run(short, avoidance=False)
    assert (base.overtaking_truth, base.overtaking_image, base.overtaking_image_reason) == (None, None, "")
