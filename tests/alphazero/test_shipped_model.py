"""The default model shipped inside the package: present, small, loaded by default, and better than a sweep."""

from __future__ import annotations

import time

import numpy as np
import pytest

from companion.config import resolve_auto
from planning.alphazero.model import DEFAULT_MODEL, load_model
from planning.evaluation import EvaluationSettings, compare
from planning.planner import make_planner
from planning.problem import PlanningProblem, preset


def test_the_default_model_ships_inside_the_package_and_is_small() -> None:
    assert DEFAULT_MODEL.is_file(), f"no shipped model at {DEFAULT_MODEL}"
    assert DEFAULT_MODEL.stat().st_size <= 10 * 2**20


def test_the_shipped_model_records_how_it_was_trained(benchmark: PlanningProblem) -> None:
    model = load_model()
    model.check_fits(benchmark)
    provenance = model.provenance
    assert provenance["command"].startswith("companion train --preset benchmark --iterations ")
    assert provenance["seed"] == 0 and provenance["iterations_done"] == len(provenance["metrics"])
    assert provenance["wall_s"] <= 2 * 3600  # the recipe's limit on the 2-core machine


def test_the_planner_and_auto_use_the_shipped_model_by_default(benchmark: PlanningProblem) -> None:
    planner = make_planner("alphazero", benchmark, {})
    plan = planner.plan(benchmark.initial_state(), np.random.default_rng(0))
    assert len(plan.waypoints_m) >= 1
    assert resolve_auto(preset("benchmark"), None) == "alphazero"


def test_the_shipped_model_beats_the_lawnmower_sweep(benchmark: PlanningProblem) -> None:
    """Two paired benchmark missions: the trained planner ends with less ROI uncertainty than the sweep (the
    evaluation shows ≈ 3× less; an untrained network of the same shape does not reach that)."""
    planners = [make_planner("alphazero", benchmark, {}), make_planner("lawnmower", benchmark, {})]
    result = compare(benchmark, planners, seed=5, count=2, settings=EvaluationSettings(), clock=time.perf_counter)
    final = {name: np.mean([m.steps[-1].metrics.roi_trace for m in result.of(name)]) for name in
             ("alphazero", "lawnmower")}
    assert final["alphazero"] < 0.6 * final["lawnmower"], final


@pytest.mark.parametrize("grid", [{"rows": 12, "cols": 18}])
def test_the_spatial_model_runs_on_another_map_size(grid: dict[str, int]) -> None:
    from dataclasses import replace

    from mapping.grid import Grid

    base = preset("benchmark")
    problem = PlanningProblem(replace(base, grid=Grid(grid["rows"], grid["cols"], base.grid.resolution_m)))
    plan = make_planner("alphazero", problem, {}).plan(problem.initial_state(), np.random.default_rng(0))
    assert len(plan.waypoints_m) >= 1


def test_the_shipped_model_passes_the_planner_contract_on_both_presets() -> None:
    from tests.planning.contract import check_mission_within_budget, check_planner_contract

    for preset_name in ("benchmark", "ablation"):
        check_planner_contract("alphazero", {}, preset=preset_name)
    check_mission_within_budget("alphazero", {}, preset="benchmark")
