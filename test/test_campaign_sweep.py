"""Threshold sweeps of the campaign (``--sweep``) and the system operating curve."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from spiral_avoid.campaign import engines
from spiral_avoid.campaign.cli import build_parser
from spiral_avoid.campaign.cli import main as campaign_main
from spiral_avoid.campaign.operating_curve import CurvePoint, pareto_front, plot_operating_curve
from spiral_avoid.campaign.sweep import (
    EPSILON_KEY,
    RATE_BOUND,
    build_settings,
    parse_grid,
    plan_jobs,
)
from spiral_avoid.core.errors import SpiralAvoidError
from spiral_avoid.core.params import SCHEMA, ParamSpec
from spiral_avoid.sim.encounters import generate_campaign

Params = dict[str, dict[str, Any]]

# 4 encounters of the paper mix, seed 1: one non-collision encounter's J_psi* bottoms out between
# 0.15 and 0.3, so epsilon = 0.3 resolves it while the paper's 0.15 does not.
TINY = ["--encounters", "4", "--mix", "paper", "--seed", "1", "--plots", "0", "--no-progress"]
SWEEP = ["--sweep", "epsilon=0.15,0.3"]


@pytest.mark.parametrize(
    ("texts", "expected"),
    [
        (["eta=0.0032,0.0016"], [("eta", RATE_BOUND, (0.0032, 0.0016))]),
        (["epsilon=0.05, 0.15"], [("epsilon", EPSILON_KEY, (0.05, 0.15))]),
        (["resolution_supervisor.epsilon=0.1"], [("epsilon", EPSILON_KEY, (0.1,))]),
        (["resolution_supervisor.lambda=0.05,0.1"],
         [("resolution_supervisor.lambda", ("resolution_supervisor", "lambda"), (0.05, 0.1))]),
        (["vpc_controller.horizon=5,10"], [("vpc_controller.horizon", ("vpc_controller", "horizon"), (5, 10))]),
        (["quadrotor_sim.wind_enabled=true,false"],
         [("quadrotor_sim.wind_enabled", ("quadrotor_sim", "wind_enabled"), (True, False))]),
        (["eta=1e-3", "epsilon=0.2,0.3"],
         [("eta", RATE_BOUND, (0.001,)), ("epsilon", EPSILON_KEY, (0.2, 0.3))]),
    ],
)
def test_grid_parsing(params: Params, texts: list[str], expected: list[tuple[str, Any, tuple[Any, ...]]]) -> None:
    axes = parse_grid(texts, params)
    assert [(a.name, a.target, a.values) for a in axes] == expected
    for a, (_, _, values) in zip(axes, expected, strict=True):
        assert [type(v) for v in a.values] == [type(v) for v in values]  # int stays int, bool stays bool


@pytest.mark.parametrize(
    ("texts", "needle"),
    [
        (["bogus=1"], "unknown parameter 'bogus'"),
        (["resolution_supervisor.nope=1"], "unknown parameter"),
        (["nosection.epsilon=1"], "unknown parameter"),
        (["epsilon"], "expected KEY=V1,V2"),
        (["epsilon="], "expected KEY=V1,V2"),
        (["epsilon=abc"], "cannot parse 'abc'"),
        (["epsilon=0.1,"], "cannot parse ''"),
        (["epsilon=nan"], "not finite"),
        (["eta=0.001,inf"], "not finite"),
        (["epsilon=-1"], "must be >= 0"),
        (["vpc_controller.horizon=2.5"], "integer"),
        (["quadrotor_sim.wind_enabled=yes"], "true or false"),
        (["epsilon=0.1,0.1"], "duplicate"),
        (["epsilon=0.1,1e-1"], "duplicate"),
        (["eta=0.001", "eta=0.002"], "more than once"),
        (["epsilon=0.1", "resolution_supervisor.epsilon=0.2"], "more than once"),
        (["eta=0.001", "avoidance_decision.rate_bound_radps=0.1"], "more than once"),
        (["quadrotor_sim.t_cpa_min_s=1,2"], "encounters"),
        (["vpc_controller.q_weights=1"], "cannot be swept"),
        (["quadrotor_sim.substep_rate_hz=400,"], "cannot parse ''"),
    ],
)
def test_grid_parsing_errors(params: Params, texts: list[str], needle: str) -> None:
    with pytest.raises(SpiralAvoidError) as err:
        parse_grid(texts, params)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg


def test_string_parameters_can_be_swept(params: Params, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(SCHEMA["avoidance_decision"], "cue", ParamSpec("str"))
    with_cue = {**params, "avoidance_decision": {**params["avoidance_decision"], "cue": "truth"}}
    (axis,) = parse_grid(["avoidance_decision.cue=truth, image"], with_cue)
    assert axis.values == ("truth", "image")
    with pytest.raises(SpiralAvoidError, match="duplicate"):
        parse_grid(["avoidance_decision.cue=image,image"], with_cue)


def test_eta_maps_to_rate_bound_exactly(params: Params) -> None:
    fb = params["avoidance_decision"]["feature_bound_rad"]
    settings = build_settings(parse_grid(["eta=0.0032,0.0064"], params), params, None)
    assert [s.params["avoidance_decision"]["rate_bound_radps"] for s in settings[:2]] == [0.0032 / fb, 0.0064 / fb]
    assert all(s.params["avoidance_decision"]["feature_bound_rad"] == fb for s in settings)
    # vs_sdot is one value for every node (the feature filter's readiness too): set in every section
    assert [s.overrides for s in settings[:2]] == [
        {section: {"rate_bound_radps": 0.0032 / fb} for section in params},
        {section: {"rate_bound_radps": 0.0064 / fb} for section in params},
    ]
    assert all(s.params[section]["rate_bound_radps"] == 0.0032 / fb for section in params for s in settings[:1])
    # with feature_bound_rad swept too, each setting divides by its own feature bound
    both = build_settings(parse_grid(["avoidance_decision.feature_bound_rad=0.02,0.05", "eta=0.004"], params),
                          params, None)
    assert [s.params["avoidance_decision"]["rate_bound_radps"] for s in both[:2]] == [0.004 / 0.02, 0.004 / 0.05]
    with pytest.raises(SpiralAvoidError, match="rate_bound_radps"):  # 0.5 / 0.04 rad/s is out of range
        build_settings(parse_grid(["eta=0.5"], params), params, None)


def test_paper_setting_is_always_reported(params: Params) -> None:
    grid = build_settings(parse_grid(["eta=0.0032,0.0016", "epsilon=0.15,0.3"], params), params, None)
    assert len(grid) == 4 and [s.paper for s in grid] == [False, False, True, False]
    assert grid[2].overrides == {} and grid[2].in_grid  # the loaded parameters are the paper's
    extra = build_settings(parse_grid(["epsilon=0.05,0.3"], params), params, None)
    assert len(extra) == 3 and [s.paper for s in extra] == [False, False, True] and not extra[2].in_grid
    assert extra[2].epsilon == 0.15 and extra[2].eta == pytest.approx(0.0016, rel=1e-12)


def test_baseline_is_planned_once_unless_a_key_can_change_it(params: Params) -> None:
    encs = generate_campaign("paper", 2, 1)
    thresholds = build_settings(parse_grid(["eta=0.0032,0.0016", "epsilon=0.15,0.3"], params), params, None)
    plan = plan_jobs(encs, thresholds, baseline=True)
    assert len(plan.jobs) == 4 * 2 + 2 and plan.baselines == [{}] and plan.baseline_of == [0, 0, 0, 0]
    assert [j[1] for j in plan.jobs] == [True] * 8 + [False] * 2
    gust = build_settings(parse_grid(["quadrotor_sim.turbulence_scale=0.5,1.0"], params), params, None)
    plan2 = plan_jobs(encs, gust, baseline=True)
    assert len(plan2.baselines) == len({str(s.overrides) for s in gust}) >= 2
    assert plan_jobs(encs, thresholds, baseline=False).baselines == []


def test_workers_cache_one_runner_per_override_set_and_share_the_vpc(params: Params) -> None:
    engines._init_worker(params)
    plain = engines.runner_for({})
    eps = engines.runner_for({"resolution_supervisor": {"epsilon": 0.3}})
    assert eps is not plain and eps.vpc is plain.vpc  # thresholds do not rebuild the VPC
    assert engines.runner_for({"resolution_supervisor": {"epsilon": 0.3}}) is eps
    assert eps.params["resolution_supervisor"]["epsilon"] == 0.3
    assert plain.params["resolution_supervisor"]["epsilon"] == 0.15
    horizon = engines.runner_for({"vpc_controller": {"horizon": 8}})
    assert horizon.vpc is not plain.vpc
    both = engines.runner_for({"vpc_controller": {"horizon": 8}, "resolution_supervisor": {"epsilon": 0.3}})
    assert both.vpc is horizon.vpc


def _run(out: Path, *extra: str) -> int:
    return campaign_main([*TINY, *SWEEP, "--out", str(out), *extra])


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "sweep.csv").open() as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 2-setting x 4-encounter sweep (workers 1) and an ordinary campaign on the same encounters."""
    sweep = tmp_path_factory.mktemp("sweep")
    assert _run(sweep, "--workers", "1") == 0
    camp = tmp_path_factory.mktemp("campaign")
    assert campaign_main([*TINY, "--workers", "1", "--out", str(camp)]) == 0
    return sweep, camp


def test_paper_row_equals_an_ordinary_campaign(tiny: tuple[Path, Path]) -> None:
    sweep, camp = tiny
    rows = _rows(sweep)
    assert [(r["epsilon"], r["paper_setting"], r["in_grid"]) for r in rows] == [("0.15", "True", "True"),
                                                                                ("0.3", "False", "True")]
    assert not (sweep / "operating_curve.png").exists()  # --plots 0
    summary = json.loads((camp / "summary.json").read_text())
    paper = rows[0]
    for group in ("collision", "non_collision"):
        for field in ("collisions", "successful", "unsuccessful"):
            assert int(paper[f"{group}_{field}"]) == summary[group][field], (group, field)
        assert int(paper[f"{group}_n"]) == summary[group]["total"]
    doc = json.loads((sweep / "sweep.json").read_text())
    base = summary["baseline_no_avoidance"]
    assert len(doc["baseline_no_avoidance"]) == 1
    assert doc["baseline_p_collision"]["collision"] == base["collision"]["collisions"] / base["collision"]["total"]
    assert doc["command"].startswith("spiral-avoid-campaign ") and "--sweep epsilon=0.15,0.3" in doc["command"]


def test_epsilon_row_follows_from_the_paper_flights(tiny: tuple[Path, Path]) -> None:
    """Until the stop first fires a flight is the same under either epsilon, so with epsilon = 0.3 exactly
    the paper setting's unsuccessful flights whose J_psi* never went below 0.3 stay unsuccessful."""
    sweep, camp = tiny
    with (camp / "encounters.csv").open() as fh:
        flights = list(csv.DictReader(fh))
    paper_unsucc = [f for f in flights if f["outcome"] == "unsuccessful"]
    expected = sum(float(f["min_j_psi"]) > 0.3 for f in paper_unsucc)
    assert expected < len(paper_unsucc), "these encounters no longer exercise epsilon: choose another --seed"
    row = _rows(sweep)[1]
    assert int(row["all_unsuccessful"]) == expected
    assert float(row["all_p_unsuccessful"]) == expected / 4
    lo, hi = float(row["all_p_unsuccessful_lo"]), float(row["all_p_unsuccessful_hi"])
    assert lo <= expected / 4 <= hi and 0.0 <= lo < hi <= 1.0


def test_two_workers_and_ray_give_identical_rows(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    one = (tiny[0] / "sweep.csv").read_text()
    assert _run(tmp_path / "two", "--workers", "2") == 0
    assert (tmp_path / "two" / "sweep.csv").read_text() == one
    pytest.importorskip("ray")
    assert _run(tmp_path / "ray", "--workers", "2", "--engine", "ray") == 0
    assert (tmp_path / "ray" / "sweep.csv").read_text() == one


@pytest.mark.parametrize("bad", ["bogus.key=1", "epsilon=abc", "eta=0.5"])
def test_bad_sweep_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], bad: str) -> None:
    out = tmp_path / "out"
    assert campaign_main([*TINY, "--sweep", bad, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("spiral-avoid-campaign: error: --sweep")
    assert not out.exists()  # rejected before anything is flown or written


def test_help_documents_the_syntax_and_the_eta_mapping() -> None:
    text = " ".join(build_parser().format_help().split())
    assert "--sweep KEY=V1,V2,..." in text and "rate_bound_radps = v / feature_bound_rad" in text


def test_operating_curve_plot_and_front(tmp_path: Path) -> None:
    pts = [CurvePoint("a", 0.1, 0.05, 0.2, 0.3, 0.2, 0.4), CurvePoint("b", 0.2, 0.1, 0.3, 0.1, 0.05, 0.2, paper=True),
           CurvePoint("c", 0.3, 0.2, 0.4, 0.2, 0.1, 0.3), CurvePoint("d", 0.4, 0.3, 0.5, 0.05, 0.0, 0.1)]
    assert [p.label for p in pareto_front(pts)] == ["a", "b", "d"]  # c is beaten by b on both axes
    path = plot_operating_curve({"all": pts, "collision": pts[:2]}, tmp_path / "oc.png",
                                baseline={"all": 0.35, "collision": 0.95}, title="t")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


@pytest.mark.parametrize("axes", [
    ["eta=0.0016", "feature_ingest.rate_bound_radps=0.05"],  # eta sets vs_sdot, named here by another node
    ["avoidance_decision.rate_bound_radps=0.05", "feature_ingest.rate_bound_radps=0.02"],
    ["vpc_controller.feature_bound_rad=0.05", "feature_ingest.feature_bound_rad=0.02"],
])
def test_a_common_key_is_one_parameter_whichever_node_names_it(params: Params, axes: list[str]) -> None:
    with pytest.raises(SpiralAvoidError, match="swept more than once"):
        parse_grid(axes, params)


def test_eta_divides_by_the_swept_vs_s_whichever_node_names_it(params: Params) -> None:
    both = build_settings(parse_grid(["feature_ingest.feature_bound_rad=0.02,0.05", "eta=0.004"], params),
                          params, None)
    for s, fb in zip(both[:2], (0.02, 0.05), strict=True):
        assert {sec["feature_bound_rad"] for sec in s.params.values()} == {fb}
        assert {sec["rate_bound_radps"] for sec in s.params.values()} == {0.004 / fb}
        assert s.eta == pytest.approx(0.004, rel=1e-12)


def test_an_eta_the_feature_filter_can_never_reach_is_refused_before_anything_flies(params: Params) -> None:
    """vs_sdot = eta / vs_s is also the filter's readiness: 0.0004 / 0.04 = 0.01 rad/s lies below the 0.029
    rad/s its decision-rate std settles at, so no decision would ever be taken (every intruder flown into)."""
    with pytest.raises(SpiralAvoidError, match=r"eta=0.0004.*settles at 0.02909 rad/s"):
        build_settings(parse_grid(["eta=0.0004,0.0016"], params), params, None)
