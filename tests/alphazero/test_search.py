"""PUCT on a hand-built tree, pruned targets, no noise at mission time, valid-action masking, virtual loss,
deferred final leaves."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from mapping import predict_covariance, update
from planning.alphazero.features import FeatureEncoder
from planning.alphazero.inference import make_evaluator
from planning.alphazero.model import Model
from planning.alphazero.search import (
    Node,
    SearchConfig,
    TreeSearch,
    best_slot,
    normalised_q,
    plan_is_settled,
    principal_variation,
    pruned_visits,
    puct_scores,
    step_reward,
)
from planning.planner import make_planner
from planning.prediction import PredictedCovariance
from planning.problem import PlanningProblem, PlanningState


def _hand_node(prior: list[float], visits: list[float], q: list[float], value: float) -> Node:
    k = len(prior)
    node = Node(PredictedCovariance(np.eye(2)), np.zeros(3), 100.0, 0, (), np.arange(k), np.ones(k))
    node.prior = np.array(prior)
    node.child_n = np.array(visits, dtype=float)
    node.child_w = np.array(q) * node.child_n
    node.value = value
    return node


def test_puct_values_on_a_hand_built_tree() -> None:
    node = _hand_node([0.5, 0.3, 0.2], [2, 1, 0], [3.0, 5.0, 0.0], value=4.0)
    # V̄ = (4 + 2·3 + 1·5) / (1 + 3) = 3.75; Q̃: min-max over the visited Q (3, 5); unvisited takes V̄.
    assert node.mean_value() == pytest.approx(3.75)
    np.testing.assert_allclose(normalised_q(node), [0.0, 1.0, 0.375])
    low = _hand_node([0.5, 0.3, 0.2], [2, 1, 0], [3.0, 5.0, 0.0], value=-40.0)  # V̄ below every Q: clipped
    np.testing.assert_allclose(normalised_q(low), [0.0, 1.0, 0.0])
    single = _hand_node([0.5, 0.3, 0.2], [5, 0, 0], [3.0, 0.0, 0.0], value=1.0)  # one visited: no range yet
    np.testing.assert_allclose(normalised_q(single), [0.5, 0.5, 0.5])
    c1, c2 = 4.0, 10000.0
    factor = math.sqrt(3) * (c1 + math.log((3 + c2 + 1) / c2))
    expected = [0.0 + 0.5 * factor / 3, 1.0 + 0.3 * factor / 2, 0.375 + 0.2 * factor / 1]
    np.testing.assert_allclose(puct_scores(node, c1, c2), expected, rtol=1e-12)
    np.testing.assert_allclose(expected, [1.154816, 2.039334, 1.760779], rtol=1e-6)
    # c2 matters when N is comparable to it.
    small_c2 = puct_scores(node, c1, 1.0)
    assert small_c2[0] == pytest.approx(0.5 * math.sqrt(3) * (c1 + math.log(5.0)) / 3)


def test_flat_q_normalises_to_one_half() -> None:
    node = _hand_node([0.6, 0.4], [1, 1], [2.0, 2.0], value=2.0)
    np.testing.assert_allclose(normalised_q(node), [0.5, 0.5])


def test_pruned_policy_target_on_a_hand_built_root() -> None:
    node = _hand_node([0.4, 0.3, 0.2, 0.1], [10, 3, 1, 0], [1.0, 0.0, 0.0, 0.0], value=0.0)
    c1, c2, k = 4.0, 10000.0, 2.0
    pruned = pruned_visits(node, c1, c2, k)
    f = math.sqrt(14) * (c1 + math.log((14 + c2 + 1) / c2))
    best_puct = 1.0 + 0.4 * f / 11
    # Action 1: at most √(k P N) = 2.90 forced visits come off, but only down to where PUCT(1) = PUCT(best).
    floor_1 = 0.3 * f / best_puct - 1.0
    assert 3 - math.sqrt(k * 0.3 * 14) < floor_1 < 3
    np.testing.assert_allclose(pruned, [10.0, floor_1, 0.0, 0.0], rtol=1e-12)
    assert pruned[1] == pytest.approx(1.908277, rel=1e-5)
    # Action 2 would keep < 1 visit: pruned outright. The most visited action keeps everything.
    assert pruned[0] == 10 and pruned[2] == 0


def test_first_visit_goes_to_the_highest_prior(ablation: PlanningProblem, tiny_model: Model) -> None:
    search = _search(ablation, tiny_model, SearchConfig(simulations=1, batch_size=1))
    root = search.root(ablation.initial_state())
    search.run(root, np.random.default_rng(0))
    assert int(np.argmax(root.child_n)) == int(np.argmax(root.prior))


def _search(problem: PlanningProblem, model: Model, config: SearchConfig) -> TreeSearch:
    encoder = FeatureEncoder(problem, "spatial")
    return TreeSearch(problem, encoder, make_evaluator(model.net, encoder.shape, "torch"), config)


def _network_prior(search: TreeSearch, state: PlanningState) -> np.ndarray:
    root = search.root(state)
    logits, _ = search.evaluator(root.features[None])  # type: ignore[index]
    z = logits[0, root.actions].astype(np.float64)
    return np.exp(z - z.max()) / np.exp(z - z.max()).sum()


def test_no_noise_and_no_forced_playouts_at_mission_time(ablation: PlanningProblem, tiny_model: Model) -> None:
    state = ablation.initial_state()
    mission = SearchConfig(simulations=24, batch_size=1, training=False, dirichlet_epsilon=0.25,
                           forced_playouts=True)
    search = _search(ablation, tiny_model, mission)
    results = [search.run(search.root(state), np.random.default_rng(seed)) for seed in (0, 1)]
    np.testing.assert_allclose(results[0].prior, _network_prior(search, state), rtol=1e-6)
    np.testing.assert_array_equal(results[0].visits, results[1].visits)  # the rng is not used
    np.testing.assert_allclose(results[0].target, results[0].visits / results[0].visits.sum())
    plain = _search(ablation, tiny_model, SearchConfig(simulations=24, batch_size=1, forced_playouts=False))
    np.testing.assert_array_equal(plain.run(plain.root(state), np.random.default_rng(0)).visits,
                                  results[0].visits)
    training = _search(ablation, tiny_model, SearchConfig(simulations=24, batch_size=1, training=True,
                                                          dirichlet_alpha=0.3))
    noisy = training.run(training.root(state), np.random.default_rng(0))
    assert np.abs(noisy.prior - results[0].prior).max() > 1e-3
    np.testing.assert_allclose(noisy.prior.sum(), 1.0)


def test_forced_playouts_only_in_training(ablation: PlanningProblem, tiny_model: Model) -> None:
    # PUCT prefers action 0 (1 + 1.09 against 0 + 0.66), but action 1 has 1 visit < √(2 · 0.1 · 11) = 1.48.
    root = _hand_node([0.9, 0.1], [10, 1], [1.0, 0.0], value=0.0)
    scores = puct_scores(root, 4.0, 10000.0)
    assert scores[0] > scores[1]
    mission = _search(ablation, tiny_model, SearchConfig(c1=4.0, training=False, forced_playouts=True))
    training = _search(ablation, tiny_model, SearchConfig(c1=4.0, training=True, forced_playouts=True))
    assert mission._select(root, is_root=True) == 0
    assert training._select(root, is_root=True) == 1
    assert training._select(root, is_root=False) == 0  # forced playouts are a root-only rule
    unvisited = _hand_node([0.97, 0.03], [10, 0], [1.0, 0.0], value=0.0)  # n_forced(1) = 0.77 > 0 visits
    assert training._select(unvisited, is_root=True) == 0  # only actions that already have a visit


def _walk(node: Node) -> list[Node]:
    out = [node]
    for child in node.children:
        if child is not None:
            out.extend(_walk(child))
    return out


@pytest.mark.parametrize("budget_s", [150.0, 9.0])
def test_every_edge_in_the_tree_is_a_valid_action(ablation: PlanningProblem, tiny_model: Model,
                                                 budget_s: float) -> None:
    state = PlanningState(ablation.prior_belief(), (20.0, 20.0, 8.0), budget_s)
    search = _search(ablation, tiny_model, SearchConfig(simulations=60, batch_size=4, c1=15.0))
    root = search.root(state)
    search.run(root, np.random.default_rng(0))
    nodes = _walk(root)
    assert len(nodes) > 10
    positions = ablation.lattice.positions
    for node in nodes:
        np.testing.assert_array_equal(node.actions, np.flatnonzero(ablation.valid_mask(node.position_m,
                                                                                       node.budget_s)))
        assert node.budget_s >= 0.0
        for k, child in enumerate(node.children):
            if child is None:
                continue
            move_m = float(np.linalg.norm(positions[node.actions[k]] - node.position_m))
            assert 0.0 < move_m <= ablation.config.radius_m + 1e-9
            cost_s = float(ablation.cost_s(node.position_m, positions[node.actions[k]]))
            assert cost_s <= node.budget_s + 1e-9  # seconds compared with seconds
            assert child.budget_s == pytest.approx(node.budget_s - cost_s)
            assert child.depth == node.depth + 1
            assert child.history[0].position_m is node.position_m  # the history is the path it came by
    if budget_s < 10:
        assert any(n.terminal for n in nodes), "a 9 s budget must run out inside the tree"


def test_only_the_covariance_evolves_and_rewards_are_roi_trace_reductions(ablation: PlanningProblem,
                                                                          tiny_model: Model) -> None:
    state = ablation.initial_state()
    search = _search(ablation, tiny_model, SearchConfig(simulations=8, batch_size=1))
    root = search.root(state)
    search.run(root, np.random.default_rng(0))
    roi = ablation.roi(state.belief)
    for k, child in enumerate(root.children):
        if child is None or not child.made:  # a deferred final leaf: never evaluated, never predicted
            continue
        a = int(root.actions[k])
        gain = ablation.gain(state.belief.cov, ablation.action_model(a), roi)
        assert search.reward == "gain"
        assert root.child_r[k] == pytest.approx(gain / ablation.config.gp.variance, rel=1e-9)
        assert step_reward(ablation, "ratio", gain, float(root.costs_s[k])) == pytest.approx(
            gain / (float(root.costs_s[k]) + ablation.config.reward_cost_offset_s))
        # The child holds the root's covariance plus one low-rank factor, not a copy: P₀ − FᵀF.
        assert child.cov.base is state.belief.cov and child.cov.n_predicted == ablation.action_model(a).n_measurements
        np.testing.assert_allclose(child.cov.dense(), predict_covariance(state.belief.cov, ablation.action_model(a)),
                                   atol=1e-12)
    assert not state.belief.cov.flags.writeable


@pytest.mark.parametrize("batch_size", [1, 4, 16])
def test_every_simulation_adds_one_root_visit(ablation: PlanningProblem, tiny_model: Model,
                                             batch_size: int) -> None:
    search = _search(ablation, tiny_model, SearchConfig(simulations=30, batch_size=batch_size))
    root = search.root(ablation.initial_state())
    search.run(root, np.random.default_rng(0))
    assert root.child_n.sum() == 30
    nodes = _walk(root)
    for node in nodes:  # virtual losses are all undone: visits equal the children's visits plus one
        for k, child in enumerate(node.children):
            if child is not None and not child.terminal and child.depth < search.config.max_depth:
                assert node.child_n[k] == child.child_n.sum() + 1
    assert 0 <= best_slot(root) < len(root.actions)


def test_nodes_hold_low_rank_factors_and_a_finished_tree_is_freed_without_the_collector(
        ablation: PlanningProblem, tiny_model: Model) -> None:
    import gc
    import weakref

    search = _search(ablation, tiny_model, SearchConfig(simulations=30, batch_size=4))
    state = ablation.initial_state()
    root = search.root(state)
    search.run(root, np.random.default_rng(0))
    nodes = [n for n in _walk(root) if n.made]
    assert all(n.value is None and n.visits == 0 for n in _walk(root) if not n.made)  # deferred leaves only
    largest = max(ablation.action_model(a).n_measurements for a in range(ablation.lattice.size))
    for node in nodes:  # P₀ shared, F grows by one image's rows per level: nothing N×N per node
        assert node.cov.base is state.belief.cov
        assert node.cov.n_predicted <= node.depth * largest
    refs = [weakref.ref(n.cov.factor) for n in nodes]  # (nodes have __slots__ and no weak references)
    gc.disable()
    try:
        del root, nodes, node
        assert all(r() is None for r in refs)  # no reference cycle (children do not point back at parents)
    finally:
        gc.enable()


def test_a_plan_is_settled_unless_a_pending_leaf_lies_below_a_tie_on_its_chain() -> None:
    root = _hand_node([0.5, 0.3, 0.2], [3, 3, 1], [1.0, 2.0, 0.0], value=0.0)  # tie at the top: Q decides
    child = _hand_node([0.6, 0.4], [2, 0], [1.0, 0.0], value=0.0)
    root.children[1] = child  # best_slot(root) = 1 (higher Q), then the child's unique most visited action
    assert plan_is_settled(root, [])
    assert plan_is_settled(root, [([(root, 2)], child)])  # below an action outside the tie
    assert not plan_is_settled(root, [([(root, 0)], child)])  # its value could lift action 0's Q over 1's
    assert not plan_is_settled(root, [([(root, 1), (child, 0)], child)])
    child.child_n[:] = [1, 1]  # a tie one step down the chain, with a pending leaf below it
    assert not plan_is_settled(root, [([(root, 1), (child, 1)], child)])
    assert plan_is_settled(_hand_node([0.5, 0.5], [4, 3], [1.0, 2.0], value=0.0), [([(root, 1)], child)])


def test_deferred_final_leaves_give_the_full_searchs_plans_with_fewer_network_calls(
        benchmark: PlanningProblem) -> None:
    planner = make_planner("alphazero", benchmark, {})
    full = TreeSearch(benchmark, planner.search.encoder, planner.search.evaluator,  # type: ignore[attr-defined]
                      replace(planner.search.config, defer_final_leaves=False))  # type: ignore[attr-defined]
    lazy = TreeSearch(benchmark, full.encoder, full.evaluator, replace(full.config, defer_final_leaves=True))
    rng = np.random.default_rng(4)
    truth = rng.uniform(0.0, 1.0, benchmark.grid.n_cells)
    state, deferred, settled_by_values = benchmark.initial_state(), 0, 0
    for _ in range(12):
        roots = [lazy.root(state), full.root(state)]
        results = [search.run(root, rng) for search, root in zip((lazy, full), roots, strict=True)]
        assert results[0].action_slot == results[1].action_slot
        np.testing.assert_array_equal(results[0].visits, results[1].visits)
        assert principal_variation(roots[0], results[0].action_slot, 99) == \
            principal_variation(roots[1], results[1].action_slot, 99)
        deferred += results[0].deferred
        settled_by_values += results[0].deferred == 0
        assert results[1].deferred == 0
        target = benchmark.lattice.positions[int(roots[0].actions[results[0].action_slot])]
        model = benchmark.measurement_model(target)
        state = state.advanced(update(state.belief, model, model.simulate(truth, rng)), target,
                               float(benchmark.cost_s(state.position_m, target)))
    assert deferred > 0 and settled_by_values > 0  # both branches ran
