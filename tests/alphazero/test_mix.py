"""One network for many map sizes: padded windows, the summary planes, missions drawn per episode, warm start."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from mapping import Belief, update
from mapping.grid import Grid
from planning.alphazero.features import SUMMARY_PLANES, FeatureEncoder, encoder_for, in_channels
from planning.alphazero.model import load_model, new_model, warm_start
from planning.alphazero.network import Architecture
from planning.alphazero.planner import AlphaZeroPlanner
from planning.alphazero.search import SearchConfig
from planning.alphazero.selfplay import (
    EpisodeConfig,
    EpisodeTask,
    MissionMix,
    draw_mission,
    edge_actions,
    generate_episodes,
    task_payload,
)
from planning.alphazero.train import TrainConfig
from planning.config import ConfigError
from planning.problem import PlanningProblem, preset
from tests.alphazero.conftest import TINY

SUMMARY_TINY = replace(TINY, summary=True, window=15, value_scale=120.0)


def _problem(rows: int, cols: int, budget_s: float = 150.0) -> PlanningProblem:
    return PlanningProblem(replace(preset("benchmark"), grid=Grid(rows, cols, 2.5), budget_s=budget_s))


def test_a_map_smaller_than_the_window_is_padded_and_its_actions_keep_their_cells() -> None:
    problem = _problem(10, 12)
    encoder = FeatureEncoder(problem, "spatial", (15, 15), summary=True)
    assert encoder.shape == (in_channels("spatial", 2, True), 15, 15) and encoder.padded
    state = problem.initial_state()
    planes = encoder.encode_state(state)
    on_map = planes[-SUMMARY_PLANES]
    assert on_map.sum() == 120 and on_map[:10, :12].all()
    assert np.all(planes[:-SUMMARY_PLANES, 10:, :] == 0) and np.all(planes[:-SUMMARY_PLANES, :, 12:] == 0)
    actions = problem.valid_actions(state)
    index = encoder.logit_index(np.asarray(state.position_m), actions)
    level, cell = np.divmod(actions, problem.grid.n_cells)
    row, col = np.divmod(cell, problem.grid.cols)
    np.testing.assert_array_equal(index, level * 225 + row * 15 + col)
    # The valid-action planes hold exactly these actions at those window cells.
    valid = planes[3 + 2:3 + 4].reshape(-1)
    assert set(np.flatnonzero(valid)) == set(index.tolist())


def test_the_coarse_plane_shows_uncertainty_outside_the_window() -> None:
    problem = _problem(40, 40, 600.0)
    encoder = FeatureEncoder(problem, "spatial", (15, 15), summary=True)
    prior = problem.prior_belief()
    # Measure the north-east corner, far outside the window around the south-west start.
    belief = prior
    for x, y in ((90.0, 90.0), (80.0, 90.0), (90.0, 80.0), (80.0, 80.0)):
        model = problem.measurement_model((x, y, 8.0))
        belief = update(belief, model, np.full(len(model.cells), 0.5))
    start = problem.initial_state()
    before = encoder.encode_state(start)
    after = encoder.encode_state(replace(start, belief=belief))
    window = slice(0, in_channels("spatial", 2) - 1)  # the paper's planes but the reach plane: local only
    np.testing.assert_array_equal(before[window][[0, 2]], after[window][[0, 2]])
    coarse_before, coarse_after = before[-SUMMARY_PLANES + 1], after[-SUMMARY_PLANES + 1]
    assert coarse_after[12:, 12:].mean() < 0.5 * coarse_before[12:, 12:].mean()
    np.testing.assert_allclose(coarse_after[:5, :5], coarse_before[:5, :5], rtol=1e-4)
    footprint = after[-SUMMARY_PLANES + 2]
    assert footprint[0, 0] == 1 and footprint[-1, -1] == 0  # the window sits at the south-west corner
    assert np.all(after[-1] == np.float32(600.0 / 600.0))  # budget in seconds: 600 s left of 600


def test_drawn_missions_stay_in_their_bounds_and_budgets_grow_with_the_map() -> None:
    mix = MissionMix()
    base = preset("benchmark")
    rng = np.random.default_rng(4)
    draws = [draw_mission(base, mix, rng) for _ in range(300)]
    sides = np.array([[c.grid.rows, c.grid.cols] for c, _ in draws])
    assert sides.min() == 10 and sides.max() == 40
    budgets = np.array([c.budget_s for c, _ in draws])
    assert budgets.min() >= 150.0 and budgets.max() <= 600.0
    big = budgets[np.sqrt(sides.prod(axis=1)) > 30]
    small = budgets[np.sqrt(sides.prod(axis=1)) < 15]
    assert np.median(big) > 2 * np.median(small)
    variance = np.array([c.gp.variance for c, _ in draws])
    assert 0.02 <= variance.min() and variance.max() <= 2.0 and np.median(variance) < 0.5  # log-uniform
    for config, alpha in draws:
        assert 2.0 <= alpha <= 3.5 and config.grid.contains(config.start_m[0], config.start_m[1])
        side = 0.5 * (config.grid.width_m + config.grid.height_m)
        assert 0.08 * side - 1e-9 <= config.gp.lengthscale_m <= 0.8 * side + 1e-9
    exact = replace(mix, budget_spread=1.0)
    config, _ = draw_mission(base, replace(exact, cells=(15, 15)), np.random.default_rng(0))
    assert config.budget_s == pytest.approx(150.0)
    problem = _problem(10, 12)
    edge = edge_actions(problem)
    assert len(edge) == 2 * (2 * 10 + 2 * 12 - 4)


def test_mixed_episodes_share_one_input_shape_and_their_targets_sit_on_valid_outputs() -> None:
    base = PlanningProblem(preset("benchmark"))
    net = new_model(base, SUMMARY_TINY, seed=2).net
    task = EpisodeTask(base.config, SUMMARY_TINY, SearchConfig(simulations=3, batch_size=2, training=True),
                       EpisodeConfig(max_steps=3, mix=MissionMix()), "torch", seed=5, iteration=0,
                       indices=(0, 1, 2))
    episodes = generate_episodes(task_payload(task, net.state_dict()))
    channels = in_channels("spatial", 2, True)
    for e in episodes:
        assert e["features"].shape[1:] == (channels, 15, 15) and e["policy"].shape[1] == 2 * 225
        np.testing.assert_allclose(e["policy"].sum(axis=1), 1.0, rtol=1e-5)
        assert np.all(e["policy"][~e["valid"]] == 0)
    again = generate_episodes(task_payload(task, net.state_dict()))
    for a, b in zip(episodes, again, strict=True):
        np.testing.assert_array_equal(a["actions"], b["actions"])


def test_a_share_of_mixed_episodes_are_greedy_demonstrations_spread_over_the_indices() -> None:
    from planning.alphazero.selfplay import demonstration

    config = EpisodeConfig(teacher_share=0.25)
    flags = [demonstration(config, k) for k in range(64)]
    assert sum(flags) == 16 and all(flags[4 * j:4 * j + 4].count(True) == 1 for j in range(16))
    assert not any(demonstration(EpisodeConfig(), k) for k in range(64))
    base = PlanningProblem(preset("benchmark"))
    net = new_model(base, SUMMARY_TINY, seed=2).net
    search = SearchConfig(simulations=6, batch_size=2, training=True)

    def played(share: float) -> list[dict]:  # type: ignore[type-arg]
        task = EpisodeTask(base.config, SUMMARY_TINY, search, EpisodeConfig(max_steps=4, mix=MissionMix(),
                           teacher_share=share), "torch", seed=5, iteration=0, indices=(0, 1))
        return generate_episodes(task_payload(task, net.state_dict()))

    searched, taught = played(0.5)  # index 1 is the demonstration: ⌊2 · 0.5⌋ > ⌊1 · 0.5⌋
    assert np.all(taught["policy"].max(axis=1) == 1.0)  # one-hot: the greedy choice is the target
    assert np.all((taught["policy"] > 0).sum(axis=1) == 1)
    assert (searched["policy"] > 0).sum() > len(searched["policy"])  # a search's target spreads
    np.testing.assert_array_equal(searched["actions"], played(0.0)[0]["actions"])  # episode 0 is unchanged


def test_mix_needs_a_summary_network() -> None:
    with pytest.raises(ConfigError, match="episode.mix"):
        TrainConfig(episode=EpisodeConfig(mix=MissionMix()))
    with pytest.raises(ConfigError, match="mix.cells"):
        MissionMix(cells=(30, 20))
    with pytest.raises(ConfigError, match="network.summary"):
        Architecture(summary=True)


def test_a_warm_started_summary_network_first_plays_as_the_shipped_one(benchmark: PlanningProblem) -> None:
    shipped = load_model()
    arch = replace(shipped.config.architecture, summary=True, window=15,
                   value_scale=shipped.config.architecture.value_scale * 600.0 / 150.0)
    model = new_model(benchmark, arch, seed=0)
    warm_start(model, shipped)
    model.net.eval()
    state = benchmark.initial_state()
    state = replace(state, budget_s=97.0)
    old = FeatureEncoder(benchmark, "spatial").encode_state(state)
    new = encoder_for(benchmark, arch).encode_state(state)
    np.testing.assert_array_equal(new[:old.shape[0]], old)
    with torch.inference_mode():
        logits_old, value_old = shipped.net(torch.from_numpy(old[None]))
        logits_new, value_new = model.net(torch.from_numpy(new[None]))
    torch.testing.assert_close(logits_new, logits_old, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(value_new, value_old, rtol=1e-5, atol=1e-5)
    cold = new_model(benchmark, arch, seed=0)
    cold.net.eval()
    with torch.inference_mode():
        assert not torch.allclose(cold.net(torch.from_numpy(new[None]))[1], value_old, rtol=1e-3)


@pytest.mark.parametrize("rows, cols", [(10, 10), (12, 30), (40, 40)])
def test_a_summary_model_plans_on_any_map_size(rows: int, cols: int, tmp_path: pytest.TempPathFactory) -> None:
    from planning.alphazero.model import save_model

    path = tmp_path / "summary.pt"  # type: ignore[operator]
    save_model(new_model(PlanningProblem(preset("benchmark")), SUMMARY_TINY, seed=1), path)
    problem = _problem(rows, cols, 300.0)
    planner = AlphaZeroPlanner(problem, AlphaZeroPlanner.Config(model=str(path), simulations=4, engine="torch"))
    assert planner.search.encoder.window == (15, 15)
    plan = planner.plan(problem.initial_state(Belief.prior(problem.grid, problem.config.gp)),
                        np.random.default_rng(0))
    assert len(plan.waypoints_m) >= 1
    for waypoint in plan.waypoints_m:
        assert problem.in_bounds(waypoint)
