"""The ``alphazero`` planner: the planner contract, determinism, model-file checks, plans from the tree."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mapping import Grid
from planning.alphazero.model import ModelMismatch, new_model, save_model
from planning.alphazero.network import Architecture
from planning.config import ConfigError
from planning.evaluation import EvaluationSettings, repetitions, run_mission
from planning.planner import make_planner
from planning.problem import PlanningProblem, preset
from tests.planning.contract import check_mission_within_budget, check_planner_contract


def test_alphazero_passes_the_planner_contract(tiny_model_file: Path) -> None:
    check_planner_contract("alphazero", {"model": str(tiny_model_file), "simulations": 6})


def test_alphazero_mission_never_exceeds_the_budget(tiny_model_file: Path) -> None:
    check_mission_within_budget("alphazero", {"model": str(tiny_model_file), "simulations": 6})


def test_same_seed_same_first_actions(ablation: PlanningProblem, tiny_model_file: Path) -> None:
    settings = {"model": str(tiny_model_file), "simulations": 12, "batch_size": 4}
    state = ablation.initial_state()
    plans = [make_planner("alphazero", ablation, settings).plan(state, np.random.default_rng(s)) for s in (0, 0, 7)]
    assert plans[0] == plans[1] == plans[2]  # mission time: no noise, so not even the seed matters
    assert len(plans[0].waypoints_m) >= 2
    torch_plan = make_planner("alphazero", ablation, {**settings, "engine": "torch"}).plan(
        state, np.random.default_rng(0))
    assert torch_plan.next_m == plans[0].next_m


def test_a_greedy_share_of_the_root_prior_weighs_greedy_choice_against_the_network(
        benchmark: PlanningProblem) -> None:
    from planning.baselines.simple import greedy_path

    state = benchmark.initial_state()
    greedy_first = greedy_path(benchmark, state, 1, benchmark.config.radius_m)[0]
    plain = make_planner("alphazero", benchmark, {"greedy_prior": 0.0, "greedy_prior_rule": "fixed"})
    assert plain.plan(state, np.random.default_rng(0)).next_m != tuple(greedy_first)  # the network alone differs
    follows = make_planner("alphazero", benchmark, {"greedy_prior": 1.0})
    np.testing.assert_allclose(follows.plan(state, np.random.default_rng(0)).next_m, greedy_first)
    half = make_planner("alphazero", benchmark, {"greedy_prior": 0.5})
    root = half.search.root(state)  # type: ignore[attr-defined]
    half.search.run(root, np.random.default_rng(0))  # type: ignore[attr-defined]
    slot = int(np.flatnonzero(root.actions == benchmark.lattice.index_of(greedy_first))[0])
    assert root.prior[slot] >= 0.5 and root.child_n[slot] >= 1  # searched, whatever the network thinks of it
    with pytest.raises(ConfigError, match="greedy_prior"):
        make_planner("alphazero", benchmark, {"greedy_prior": 1.5})


def test_the_greedy_share_grows_with_the_noise_share_of_an_image(benchmark: PlanningProblem) -> None:
    from planning.alphazero.planner import noise_share

    noise = benchmark.config.camera.noise_variance(min(benchmark.config.altitudes_m))
    assert noise_share(benchmark) == pytest.approx(noise / (noise + 1.82))  # the paper's prior: ≈ 0.02
    rough = benchmark.variant(replace(benchmark.config, gp=replace(benchmark.config.gp, variance=noise / 2)))
    assert noise_share(rough) == pytest.approx(2 / 3)

    def share(problem: PlanningProblem, settings: dict[str, object]) -> float:
        return make_planner("alphazero", problem, settings).search.config.greedy_prior  # type: ignore[attr-defined]

    assert share(benchmark, {}) == 0.25                       # the floor where images are nearly exact
    assert share(rough, {}) == pytest.approx(2 / 3)           # the noise share where the camera's noise dominates
    assert share(rough, {"greedy_prior": 0.8}) == 0.8
    assert share(rough, {"greedy_prior_rule": "fixed"}) == 0.25
    assert share(rough, {"greedy_prior": 0.0, "greedy_prior_rule": "fixed"}) == 0.0  # the network alone
    with pytest.raises(ConfigError, match="greedy_prior_rule.*'fixed', 'noise_share'"):
        make_planner("alphazero", benchmark, {"greedy_prior_rule": "noise"})


def test_with_follow_refit_the_planner_scales_and_shares_by_the_refitted_prior(benchmark: PlanningProblem) -> None:
    """After an onboard refit the map is rebuilt under the new σ², ℓ; with ``follow_refit`` the learned planner
    is rebuilt with it: its variance planes and rewards are scaled by the refitted σ², and λ and the planning ROI
    follow it."""
    from mapping import GPParams
    from planning.planner import for_prior

    noise = benchmark.config.camera.noise_variance(min(benchmark.config.altitudes_m))
    shipped = make_planner("alphazero", benchmark)
    assert for_prior(shipped, GPParams(noise / 2, 4.0, 0.34)) is shipped  # the default keeps the configured scales
    planner = make_planner("alphazero", benchmark, {"follow_refit": True})
    gp = benchmark.config.gp
    assert for_prior(planner, GPParams(gp.variance, gp.lengthscale_m, gp.mean)) is planner  # unchanged: no rebuild
    refitted = for_prior(planner, GPParams(noise / 2, 4.0, 0.34))
    new = refitted.problem.config  # type: ignore[attr-defined]
    assert (new.gp.variance, new.gp.lengthscale_m, new.gp.mean, new.gp.fit) == (noise / 2, 4.0, 0.34, gp.fit)
    assert new.grid == benchmark.config.grid and new.budget_s == benchmark.config.budget_s
    assert refitted.search.config.greedy_prior == pytest.approx(2 / 3)  # type: ignore[attr-defined]
    assert planner.search.config.greedy_prior == 0.25  # type: ignore[attr-defined]
    assert refitted.search.encoder._variance_scale == noise / 2  # type: ignore[attr-defined]
    start = refitted.problem.initial_state()  # type: ignore[attr-defined]  # the map at the refitted μ₀ 0.34
    planner.search.root(start)  # type: ignore[attr-defined]
    assert not planner.search._roi.any()  # type: ignore[attr-defined]  # configured μ₀ 0.5: β 0, nothing left
    refitted.search.root(start)  # type: ignore[attr-defined]
    assert refitted.search._roi.all()  # type: ignore[attr-defined]  # below the threshold: unmeasured cells stay
    greedy = make_planner("greedy", benchmark)
    assert for_prior(greedy, GPParams(noise / 2, 4.0, 0.34)) is greedy  # the baselines read only the map


def test_plan_follows_the_most_visited_chain(ablation: PlanningProblem, tiny_model_file: Path) -> None:
    planner = make_planner("alphazero", ablation, {"model": str(tiny_model_file), "simulations": 30,
                                                   "horizon": 3})
    state = ablation.initial_state()
    plan = planner.plan(state, np.random.default_rng(0))
    root = planner.search.root(state)  # type: ignore[attr-defined]
    planner.search.run(root, np.random.default_rng(0))  # type: ignore[attr-defined]
    first = ablation.lattice.index_of(plan.next_m)
    assert root.child_n[int(np.flatnonzero(root.actions == first)[0])] == root.child_n.max()
    assert 1 <= len(plan.waypoints_m) <= 3


def test_a_model_that_does_not_fit_the_map_is_a_clear_error(ablation: PlanningProblem, benchmark: PlanningProblem,
                                                            tmp_path: Path) -> None:
    path = tmp_path / "cov15.pt"
    save_model(new_model(benchmark, Architecture(encoding="covariance", channels=8, blocks=1, pooled_channels=4,
                                                 head_channels=4, downsample=1), seed=0), path)
    with pytest.raises(ModelMismatch) as info:
        make_planner("alphazero", ablation, {"model": str(path)})
    message = str(info.value)
    assert "\n" not in message and str(path) in message and "10×10" in message
    make_planner("alphazero", benchmark, {"model": str(path), "simulations": 2})  # fits its own grid
    with pytest.raises(ModelMismatch, match="does not exist"):
        make_planner("alphazero", ablation, {"model": str(tmp_path / "nope.pt")})


def test_bad_settings_are_config_errors(tiny_model_file: Path, ablation: PlanningProblem) -> None:
    with pytest.raises(ConfigError, match=r"planner\.alphazero\.simulations must be ≥ 1, got 0"):
        make_planner("alphazero", ablation, {"model": str(tiny_model_file), "simulations": 0})
    with pytest.raises(ConfigError, match=r"planner\.alphazero\.engine must be one of"):
        make_planner("alphazero", ablation, {"model": str(tiny_model_file), "engine": "tensorrt"})


def test_the_planner_searches_with_the_reward_its_model_was_trained_on(ablation: PlanningProblem,
                                                                      tmp_path: Path) -> None:
    for reward in ("ratio", "gain"):
        path = tmp_path / f"{reward}.pt"
        save_model(new_model(ablation, Architecture(channels=8, blocks=1, pooled_channels=4, head_channels=4,
                                                    reward=reward), seed=0), path)  # type: ignore[arg-type]
        planner = make_planner("alphazero", ablation, {"model": str(path), "simulations": 2})
        assert planner.search.reward == reward  # type: ignore[attr-defined]


def test_on_a_larger_map_the_network_sees_the_window_it_was_trained_on(tiny_model_file: Path) -> None:
    big = PlanningProblem(replace(preset("ablation"), grid=Grid(25, 25, 4.0), budget_s=400.0))
    planner = make_planner("alphazero", big, {"model": str(tiny_model_file), "simulations": 8})
    assert planner.search.encoder.shape == (19, 10, 10)  # type: ignore[attr-defined]  # the tiny model's 10×10
    whole = make_planner("alphazero", big, {"model": str(tiny_model_file), "simulations": 8, "window": 100000})
    assert whole.search.encoder.shape == (19, 25, 25)  # type: ignore[attr-defined]
    settings = EvaluationSettings(charge_planning_time=False)
    mission = run_mission(big, planner, next(repetitions(big, 1, 1, settings)), settings, time.perf_counter)
    assert mission.waypoints > 20 and sum(s.cost_s for s in mission.steps) <= 400.0  # run_mission checks the lattice
    with pytest.raises(ConfigError, match=r"planner\.alphazero\.window is 5 cells: .*at least 7 cells a side"):
        make_planner("alphazero", big, {"model": str(tiny_model_file), "window": 5})


def test_the_gumbel_root_passes_the_planner_contract(tiny_model_file: Path) -> None:
    check_planner_contract("alphazero", {"model": str(tiny_model_file), "simulations": 6, "root": "gumbel",
                                         "gumbel_considered": 4})


def test_below_the_threshold_the_planning_roi_keeps_unmeasured_cells(benchmark: PlanningProblem) -> None:
    from mapping import update
    from planning.alphazero.search import planning_roi

    low = benchmark.variant(replace(benchmark.config, gp=replace(benchmark.config.gp, mean=0.34, variance=0.03,
                                                                   lengthscale_m=5.0)))
    start = low.initial_state()
    assert not low.roi(start.belief).any()                       # eq. 4 with β = 0: nothing to plan for
    assert planning_roi(low, start.belief, True).all()           # every unmeasured cell counts
    assert not planning_roi(low, start.belief, False).any()
    model = low.action_model(int(low.lattice.index_of((18.75, 18.75, 8.0))))  # type: ignore[arg-type]
    belief = start.belief
    for _ in range(4):                                           # measured well below the threshold
        belief = update(belief, model, np.full(model.n_measurements, 0.1))
    roi = planning_roi(low, belief, True)
    assert not roi[model.cells].any()                           # measured low: out
    assert roi[[0, 14, 210, 224]].all()                         # the corners, 15+ m away: still in
    planner = make_planner("alphazero", low)
    planner.search.root(start)  # type: ignore[attr-defined]
    assert planner.search._roi.all()  # type: ignore[attr-defined]
    off = make_planner("alphazero", low, {"unmeasured_in_roi": False})
    off.search.root(start)  # type: ignore[attr-defined]
    assert not off.search._roi.any()  # type: ignore[attr-defined]
    state = benchmark.initial_state()                            # μ₀ 0.5 ≥ 0.4: the problem's ROI as it is
    np.testing.assert_array_equal(planning_roi(benchmark, state.belief, True), benchmark.roi(state.belief))
