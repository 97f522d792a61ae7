"""The prior planes: what the prior is against the camera's noise, for one network over many priors."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from mapping import Belief
from mapping.gp import GPParams
from planning.alphazero.features import FeatureEncoder, budget_channel, encoder_for, in_channels, prior_planes
from planning.alphazero.model import load_model, new_model, save_model, warm_start
from planning.alphazero.network import Architecture
from planning.alphazero.planner import AlphaZeroPlanner
from planning.alphazero.search import SearchConfig
from planning.alphazero.selfplay import EpisodeConfig, EpisodeTask, MissionMix, generate_episodes, task_payload
from planning.alphazero.train import TrainConfig
from planning.config import ConfigError
from planning.problem import PlanningProblem, preset
from tests.alphazero.conftest import TINY

PRIOR_TINY = replace(TINY, prior_planes=True)


def _with_prior(variance: float, lengthscale_m: float) -> PlanningProblem:
    config = preset("benchmark")
    return PlanningProblem(replace(config, gp=replace(config.gp, variance=variance, lengthscale_m=lengthscale_m)))


def test_the_prior_planes_are_the_noise_share_per_level_and_the_length_scale_in_cells() -> None:
    problem = _with_prior(0.03, 5.0)
    encoder = FeatureEncoder(problem, "spatial", prior=True)
    plain = FeatureEncoder(problem, "spatial")
    assert encoder.channels == plain.channels + 3 == in_channels("spatial", 2, prior=True)
    state = replace(problem.initial_state(), budget_s=91.0)
    planes, old = encoder.encode_state(state), plain.encode_state(state)
    np.testing.assert_array_equal(planes[:plain.channels], old)
    # σ_n²(h) = 0.05 (1 − e^{−0.2 h}) at 8 m and 14 m, against σ² 0.03; ℓ 5 m on 2.5 m cells: log₂ 2 / 4
    noise = [0.05 * (1.0 - math.exp(-0.2 * h)) for h in (8.0, 14.0)]
    expected = [n / (n + 0.03) for n in noise] + [0.25]
    for plane, value in zip(planes[plain.channels:], expected, strict=True):
        assert np.all(plane == np.float32(value))
    paper = prior_planes(PlanningProblem.from_preset("benchmark"))  # σ² 1.82: images nearly exact
    assert paper[0] < 0.03 and prior_planes(problem)[0] > 0.5
    assert budget_channel("spatial", 2) == 5 + 4  # the budget plane does not move


def test_summary_and_prior_planes_together_keep_the_budget_plane_where_the_value_head_reads_it() -> None:
    arch = replace(TINY, summary=True, window=15, value_scale=120.0, prior_planes=True)
    problem = _with_prior(0.5, 10.0)
    model = new_model(problem, arch, seed=0)
    encoder = encoder_for(problem, arch)
    assert model.config.in_channels == encoder.channels == in_channels("spatial", 2, True) + 3
    state = replace(problem.initial_state(), budget_s=123.0)
    planes = encoder.encode_state(state)
    assert np.all(planes[model.config.budget_channel] == np.float32(123.0 / 600.0))
    np.testing.assert_array_equal(planes[-3:, 0, 0], prior_planes(problem).astype(np.float32))


def test_a_warm_started_prior_network_first_plays_as_the_shipped_one(benchmark: PlanningProblem) -> None:
    shipped = load_model()
    arch = replace(shipped.config.architecture, prior_planes=True)
    model = new_model(benchmark, arch, seed=0)
    warm_start(model, shipped)
    model.net.eval()
    problem = _with_prior(0.03, 5.0)  # any prior: the new planes' weights are zero
    state = replace(problem.initial_state(), budget_s=97.0)
    old = FeatureEncoder(problem, "spatial").encode_state(state)
    new = encoder_for(problem, arch).encode_state(state)
    with torch.inference_mode():
        logits_old, value_old = shipped.net(torch.from_numpy(old[None]))
        logits_new, value_new = model.net(torch.from_numpy(new[None]))
    torch.testing.assert_close(logits_new, logits_old, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(value_new, value_old, rtol=1e-5, atol=1e-5)
    with torch.no_grad():  # the new planes do reach the output once their weights are not zero
        model.net.state_dict()["stem.0.weight"][:, -3:] = 0.5
    with torch.inference_mode():
        assert not torch.allclose(model.net(torch.from_numpy(new[None]))[1], value_old, rtol=1e-3)


def test_a_prior_model_plans_from_its_file_and_a_plain_encoder_is_refused(tmp_path: pytest.TempPathFactory) -> None:
    from planning.alphazero.spec import ModelMismatch, check_fits

    path = tmp_path / "prior.pt"  # type: ignore[operator]
    model = new_model(PlanningProblem(preset("benchmark")), PRIOR_TINY, seed=1)
    save_model(model, path)
    problem = _with_prior(0.05, 6.0)
    planner = AlphaZeroPlanner(problem, AlphaZeroPlanner.Config(model=str(path), simulations=4, engine="torch"))
    assert planner.search.encoder.prior and planner.search.encoder.channels == model.config.in_channels
    plan = planner.plan(problem.initial_state(Belief.prior(problem.grid, GPParams(0.05, 6.0, 0.5))),
                        np.random.default_rng(0))
    assert len(plan.waypoints_m) >= 1
    plain = replace(model.config, architecture=replace(PRIOR_TINY, prior_planes=False))
    with pytest.raises(ModelMismatch, match="input planes"):
        check_fits(plain, model.geometry, problem)
    with pytest.raises(ConfigError, match="network.prior_planes"):
        Architecture(encoding="covariance", prior_planes=True)


def test_a_mix_of_priors_on_one_map_size_trains_a_whole_map_network() -> None:
    mix = MissionMix(cells=(15, 15), budget_s=(150.0, 150.0), variance=(0.01, 2.0))
    TrainConfig(network=PRIOR_TINY, episode=EpisodeConfig(mix=mix))  # one size: no summary planes needed
    with pytest.raises(ConfigError, match=r"episode.mix.*10-40 cells"):
        TrainConfig(network=PRIOR_TINY, episode=EpisodeConfig(mix=MissionMix()))
    base = PlanningProblem(preset("benchmark"))
    net = new_model(base, PRIOR_TINY, seed=2).net
    task = EpisodeTask(base.config, PRIOR_TINY, SearchConfig(simulations=3, batch_size=2, training=True),
                       EpisodeConfig(max_steps=3, mix=mix), "torch", seed=5, iteration=0, indices=(0, 1, 2))
    episodes = generate_episodes(task_payload(task, net.state_dict()))
    shares = set()
    for e in episodes:
        assert e["features"].shape[1:] == (in_channels("spatial", 2, prior=True), 15, 15)
        assert e["policy"].shape[1] == 2 * 225
        shares.add(float(e["features"][0, -3, 0, 0]))
        assert np.all(e["features"][:, -3:] == e["features"][:1, -3:])  # constant over an episode
    assert len(shares) == 3  # three priors drawn, three noise shares
