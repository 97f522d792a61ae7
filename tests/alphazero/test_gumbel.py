"""The Gumbel root: sequential-halving schedule, completed Q and σ, the improved policy, whole searches."""

from __future__ import annotations

import numpy as np
import pytest

from planning.alphazero import gumbel
from planning.alphazero.features import FeatureEncoder
from planning.alphazero.inference import make_evaluator
from planning.alphazero.model import Model
from planning.alphazero.search import SearchConfig, TreeSearch
from planning.problem import PlanningProblem


@pytest.mark.parametrize(("m", "n", "phases"), [
    (8, 16, [(8, 1), (4, 1), (2, 2)]),    # 3 planned phases: ⌊16 / 24⌋ → 1, ⌊16 / 12⌋ = 1, ⌊16 / 6⌋ = 2
    (4, 16, [(4, 2), (2, 4)]),
    (16, 16, [(16, 1)]),                  # one visit each: the budget ends in the first phase
    (8, 5, [(8, 1)]),                     # cut: 5 of the 8 get their visit
    (3, 10, [(3, 1), (2, 2), (2, 2)]),    # halving stops at 2 actions, which share the rest (3 + 4 + 3 cut)
    (1, 7, [(1, 7)]),
])
def test_halving_phases(m: int, n: int, phases: list[tuple[int, int]]) -> None:
    assert gumbel.halving_phases(m, n) == phases
    left, total = n, 0
    for size, rounds in phases:
        order = gumbel.phase_order(list(range(size)), rounds, left)
        left -= len(order)
        total += len(order)
    assert total == n
    with pytest.raises(ValueError, match="considered action"):
        gumbel.halving_phases(0, 4)


def test_completed_q_sigma_and_the_improved_policy() -> None:
    q = np.array([3.0, 5.0, 0.0, 0.0])
    visits = np.array([2.0, 1.0, 0.0, 0.0])
    prior = np.array([0.4, 0.1, 0.3, 0.2])
    # v_mix = (v̂ + N Σ π Q / Σ π) / (1 + N) over the visited = (4 + 3 (0.4·3 + 0.1·5) / 0.5) / 4 = 3.55
    completed = gumbel.completed_q(q, visits, prior, value=4.0)
    np.testing.assert_allclose(completed, [3.0, 5.0, 3.55, 3.55])
    sig = gumbel.sigma(completed, visits, c_visit=50.0, c_scale=0.1)
    np.testing.assert_allclose(sig, 5.2 * (completed - 3.0) / 2.0)  # (50 + 2) · 0.1 · q̂
    np.testing.assert_allclose(gumbel.completed_q(q, np.zeros(4), prior, value=4.0), 4.0)  # nothing visited
    np.testing.assert_array_equal(gumbel.sigma(np.full(3, 2.0), np.zeros(3), 50.0, 0.1), 0.0)
    logits = gumbel.log_policy(prior)
    improved = gumbel.improved_policy(logits, sig)
    expected = prior * np.exp(sig)
    np.testing.assert_allclose(improved, expected / expected.sum())
    # Policy improvement: the improved policy's expected completed Q is at least the prior's.
    rng = np.random.default_rng(0)
    for _ in range(200):
        p = rng.dirichlet(np.ones(6))
        cq = rng.normal(size=6)
        s = gumbel.sigma(cq, rng.integers(0, 5, 6).astype(float), 50.0, rng.uniform(0.01, 1.0))
        assert gumbel.improved_policy(gumbel.log_policy(p), s) @ cq >= p @ cq - 1e-12
    assert np.isfinite(gumbel.log_policy(np.array([0.0, 1.0]))).all()


def _search(problem: PlanningProblem, model: Model, **settings: object) -> TreeSearch:
    encoder = FeatureEncoder(problem, "spatial")
    return TreeSearch(problem, encoder, make_evaluator(model.net, encoder.shape, "torch"),
                      SearchConfig(root="gumbel", **settings))  # type: ignore[arg-type]


@pytest.mark.parametrize("batch_size", [1, 4])
def test_a_mission_time_gumbel_search_follows_the_halving_schedule(ablation: PlanningProblem, tiny_model: Model,
                                                                   batch_size: int) -> None:
    search = _search(ablation, tiny_model, simulations=16, gumbel_considered=4, batch_size=batch_size)
    state = ablation.initial_state()
    results = []
    for seed in (0, 1):
        root = search.root(state)
        results.append((search.run(root, np.random.default_rng(seed)), root))
    (result, root), (other, _) = results
    np.testing.assert_array_equal(result.visits, other.visits)  # no Gumbel noise at mission time
    assert result.action_slot == other.action_slot
    top4 = np.argsort(-root.prior, kind="stable")[:4]
    # 4 actions × 2 visits, then the best 2 × 4 more: [6, 6, 2, 2] on the four most probable, 0 elsewhere.
    assert sorted(result.visits[top4]) == [2.0, 2.0, 6.0, 6.0] and result.visits.sum() == 16
    assert result.visits[result.action_slot] == 6
    # The pick is the better of the two finalists by ℓ + σ(q̂), and the target is softmax(ℓ + σ(q̂)).
    logits = gumbel.log_policy(root.prior)
    completed = gumbel.completed_q(root.q_values(), root.child_n, root.prior, float(root.value))  # type: ignore[arg-type]
    sig = gumbel.sigma(completed, root.child_n, 50.0, 0.1)
    finalists = np.flatnonzero(result.visits == 6)
    assert result.action_slot == finalists[np.argmax((logits + sig)[finalists])]
    np.testing.assert_allclose(result.target, gumbel.improved_policy(logits, sig))
    np.testing.assert_allclose(result.target.sum(), 1.0)


def test_in_training_the_gumbel_noise_picks_the_considered_actions(ablation: PlanningProblem,
                                                                   tiny_model: Model) -> None:
    search = _search(ablation, tiny_model, simulations=8, gumbel_considered=8, training=True)
    state = ablation.initial_state()
    considered = []
    for seed in range(4):
        result = search.run(search.root(state), np.random.default_rng(seed))
        assert result.visits.sum() == 8
        considered.append(frozenset(np.flatnonzero(result.visits > 0)))
        np.testing.assert_allclose(result.prior.sum(), 1.0)  # no Dirichlet mixing with the Gumbel root
    assert len(set(considered)) > 1


def test_gumbel_self_play_trains_on_the_improved_policy(ablation: PlanningProblem, tiny_model: Model) -> None:
    from planning.alphazero.selfplay import EpisodeConfig, play_episode
    from planning.alphazero.train import TrainConfig, search_config

    config = search_config(TrainConfig(root="gumbel", simulations=8), 0)
    assert config.root == "gumbel" and config.training
    search = _search(ablation, tiny_model, **{k: getattr(config, k) for k in ("simulations", "training")})
    episode = play_episode(ablation, search, EpisodeConfig(max_steps=4), np.random.default_rng(0))
    assert len(episode.actions) == 4
    for policy, valid in zip(episode.policy, episode.valid, strict=True):
        np.testing.assert_allclose(policy.sum(), 1.0, rtol=1e-5)
        assert np.all(policy[valid] > 0) and np.all(policy[~valid] == 0)  # softmax over every valid action
