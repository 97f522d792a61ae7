"""Behaviour of each baseline against hand-checkable expectations."""

import math

import numpy as np
import pytest

from mapping import update
from planning.baselines.simple import LawnmowerConfig, lawnmower_path
from planning.planner import make_planner
from planning.problem import PlanningProblem, PlanningState


@pytest.fixture(scope="module")
def problem() -> PlanningProblem:
    return PlanningProblem.from_preset("benchmark")


@pytest.fixture(scope="module")
def state(problem: PlanningProblem) -> PlanningState:
    rng = np.random.default_rng(4)
    truth = rng.uniform(0, 1, 225)
    s = problem.initial_state()
    for a in (230, 300):
        m = problem.action_model(a)
        s = s.advanced(update(s.belief, m, m.simulate(truth, rng)), problem.lattice.position(a), 10.0)
    return s


def test_lawnmower_is_a_boustrophedon_inside_the_margin(problem: PlanningProblem) -> None:
    path = lawnmower_path(problem, LawnmowerConfig())
    assert path.shape == (49, 3) and np.all(path[:, 2] == 8.0)
    xs = np.unique(path[:, 0])
    np.testing.assert_allclose(xs, 3.75 + 5.0 * np.arange(7))
    assert path[:, 0].min() >= 3.0 and path[:, 0].max() <= 37.5 - 3.0
    # First lane eastwards from the corner nearest the start (2, 2), the next one westwards.
    np.testing.assert_allclose(path[:7, 1], 3.75)
    assert np.all(np.diff(path[:7, 0]) > 0) and np.all(np.diff(path[7:14, 0]) < 0)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    np.testing.assert_allclose(steps, 5.0)
    turned = lawnmower_path(problem, LawnmowerConfig(angle_deg=90.0))
    np.testing.assert_allclose(np.diff(turned[:7, 0]), 0.0, atol=1e-9)  # lanes now run north


def test_lawnmower_continues_along_its_pattern_within_the_budget(problem: PlanningProblem) -> None:
    planner = make_planner("lawnmower", problem)
    start = problem.initial_state()
    plan = planner.plan(start, np.random.default_rng(0))
    assert plan.next_m == (3.75, 3.75, 8.0) and len(plan.waypoints_m) == 42  # 42 of the 49 fit in 150 s
    on_path = PlanningState(start.belief, (8.75, 3.75, 8.0), 7.0, 143.0)
    assert planner.plan(on_path, np.random.default_rng(0)).waypoints_m == ((13.75, 3.75, 8.0), (18.75, 3.75, 8.0))


def test_greedy_takes_the_best_one_step_reward(problem: PlanningProblem, state: PlanningState) -> None:
    actions = problem.valid_actions(state)
    rewards = problem.action_rewards(state, actions)
    plan = make_planner("greedy", problem).plan(state, np.random.default_rng(0))
    assert plan.next_m == problem.lattice.position(int(actions[np.argmax(rewards)]))


def test_random_is_uniform_over_the_actions_within_the_budget(problem: PlanningProblem) -> None:
    planner = make_planner("random", problem)
    start = problem.initial_state()
    tight = PlanningState(start.belief, start.position_m, 6.5, 143.5)  # 6.5 s: moves up to 11 m
    rng = np.random.default_rng(1)
    seen = {problem.lattice.index_of(planner.plan(tight, rng).next_m) for _ in range(600)}
    allowed = set(np.flatnonzero(problem.valid_mask(start.position_m, 6.5, math.inf)).tolist())
    assert seen <= allowed and len(seen) >= 0.9 * len(allowed)
    far = {planner.plan(start, rng).next_m for _ in range(50)}
    assert max(np.linalg.norm(np.subtract(p, start.position_m)) for p in far) > 11.0  # the whole lattice


def test_cmaes_never_returns_worse_than_its_greedy_start(problem: PlanningProblem, state: PlanningState) -> None:
    from planning.baselines.simple import greedy_path

    planner = make_planner("cmaes", problem, {"generations": 8})
    plan = planner.plan(state, np.random.default_rng(3))
    init = greedy_path(problem, state, 5, math.inf)
    assert len(plan.waypoints_m) == 5
    assert planner.path_value(state, np.array(plan.waypoints_m)) >= planner.path_value(state, init) - 1e-12
    # J of a single step is the problem's reward of that step.
    a = int(problem.valid_actions(state)[0])
    one = planner.path_value(state, problem.lattice.positions[[a]])
    assert one == pytest.approx(float(problem.action_rewards(state, np.array([a]))[0]))


def test_mcts_with_one_simulation_expands_the_best_one_step_action(problem: PlanningProblem,
                                                                   state: PlanningState) -> None:
    planner = make_planner("mcts", problem, {"simulations": 1, "expand_epsilon": 0.0})
    greedy = make_planner("greedy", problem).plan(state, np.random.default_rng(0))
    assert planner.plan(state, np.random.default_rng(0)).next_m == greedy.next_m


def test_mcts_plan_follows_valid_moves_within_the_budget(problem: PlanningProblem, state: PlanningState) -> None:
    plan = make_planner("mcts", problem, {"simulations": 60}).plan(state, np.random.default_rng(5))
    position, budget = state.position_m, state.budget_s
    assert 1 <= len(plan.waypoints_m) <= 5
    for wp in plan.waypoints_m:
        a = problem.lattice.index_of(wp)
        assert a is not None and problem.valid_mask(position, budget)[a]
        budget -= float(problem.cost_s(position, np.asarray(wp)))
        position = wp
