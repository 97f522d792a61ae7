"""The planning problem: cost model, lattice, validity, state immutability, reward, presets."""

import math

import numpy as np
import pytest

from mapping import Belief, Grid, trace_reduction
from planning.problem import (
    HISTORY_DEPTH,
    PRESETS,
    FlightModel,
    Lattice,
    Plan,
    PlanningProblem,
    ProblemConfig,
    distances_m,
)


@pytest.mark.parametrize(("distance_m", "time_s"), [(1.0, math.sqrt(2.0)), (5.0, 3.5), (11.0, 6.5), (0.0, 0.0),
                                                    (2.0, 2.0)])
def test_trapezoidal_flight_time_matches_hand_computed_values(distance_m: float, time_s: float) -> None:
    # 2 m: accelerate 1 m (1 s) to 2 m/s, brake 1 m (1 s); no cruise.
    assert FlightModel().flight_time_s(distance_m) == pytest.approx(time_s, abs=1e-12)


def test_cost_adds_the_measurement_time_and_is_vectorised() -> None:
    f = FlightModel(measurement_time_s=0.5)
    np.testing.assert_allclose(f.cost_s(np.array([[1.0, 5.0], [11.0, 0.0]])),
                               [[math.sqrt(2) + 0.5, 4.0], [7.0, 0.5]])


def test_max_distance_inverts_the_flight_time() -> None:
    f = FlightModel(acceleration_m_s2=1.5, max_speed_m_s=3.0)
    d = np.linspace(0.0, 40.0, 81)
    np.testing.assert_allclose([f.max_distance_m(float(t)) for t in f.flight_time_s(d)], d, atol=1e-9)


def test_cost_uses_3d_distance_including_vertical_moves() -> None:
    problem = PlanningProblem(PRESETS["benchmark"])
    cost = problem.cost_s((1.25, 1.25, 14.0), np.array([[1.25, 1.25, 8.0], [4.25, 5.25, 14.0]]))
    np.testing.assert_allclose(cost, [FlightModel().flight_time_s(6.0), 3.5])


def test_lattice_positions_and_index_round_trip() -> None:
    lattice = Lattice(Grid(3, 4, 2.0), (8.0, 14.0))
    assert lattice.positions.shape == (24, 3)
    assert not lattice.positions.flags.writeable
    # a = level * N + row * cols + col; cell centre ((col + .5) r, (row + .5) r).
    assert lattice.position(12 + 1 * 4 + 2) == (5.0, 3.0, 14.0)
    for a in range(lattice.size):
        assert lattice.index_of(lattice.position(a)) == a
    assert lattice.index_of((5.1, 3.0, 14.0)) is None
    cell, level = lattice.cell_and_level(np.array([0, 13, 23]))
    assert cell.tolist() == [0, 1, 11] and level.tolist() == [0, 1, 1]


def test_valid_actions_respect_radius_budget_and_exclude_staying() -> None:
    problem = PlanningProblem(PRESETS["benchmark"])
    here = problem.lattice.position(7 * 15 + 7)  # centre cell at 8 m
    mask = problem.valid_mask(here, budget_s=150.0)
    d = distances_m(here, problem.lattice.positions)
    assert mask.shape == (450,)
    assert not mask[7 * 15 + 7]
    np.testing.assert_array_equal(mask, (d > 0) & (d <= 11.0))
    assert 80 <= mask.sum() <= 115  # DESIGN §3
    tight = problem.valid_mask(here, budget_s=3.5)
    np.testing.assert_array_equal(tight, (d > 0) & (d <= 5.0 + 1e-9))
    assert not problem.valid_mask(here, budget_s=0.0).any()


def test_planning_state_is_immutable_and_keeps_a_bounded_history() -> None:
    problem = PlanningProblem(PRESETS["ablation"])
    s0 = problem.initial_state()
    assert s0.position_m == (2.0, 2.0, 14.0) and s0.budget_s == 150.0 and s0.elapsed_s == 0.0
    with pytest.raises(AttributeError):
        s0.budget_s = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        s0.belief.cov[0, 0] = 0.0
    s = s0
    for k in range(4):
        s = s.advanced(s.belief, (float(k), 1.0, 8.0), 10.0)
    assert s.budget_s == 110.0 and s.elapsed_s == 40.0
    assert len(s.history) == HISTORY_DEPTH
    assert [p for _, p in s.history] == [(2.0, 1.0, 8.0), (1.0, 1.0, 8.0)]
    assert s.charged(2.5).budget_s == 107.5 and s.charged(2.5).position_m == s.position_m


def test_reward_is_roi_trace_reduction_over_cost_plus_offset() -> None:
    problem = PlanningProblem(PRESETS["benchmark"])
    rng = np.random.default_rng(3)
    prior = problem.prior_belief()
    belief = Belief.of(rng.uniform(0.0, 1.0, 225), prior.cov)
    state = problem.initial_state(belief)
    actions = problem.valid_actions(state)
    rewards = problem.action_rewards(state, actions)
    roi = belief.mean >= 0.4
    for a, r in zip(actions[:5], rewards[:5], strict=True):
        model = problem.action_model(int(a))
        cov_after = prior.cov - prior.cov[:, model.cells] @ model.h.T @ np.linalg.solve(
            model.h @ prior.cov[np.ix_(model.cells, model.cells)] @ model.h.T
            + model.noise_variance * np.eye(model.n_measurements),
            model.h @ prior.cov[model.cells],
        )
        gain = np.trace(prior.cov[np.ix_(roi, roi)]) - np.trace(cov_after[np.ix_(roi, roi)])
        cost = float(problem.cost_s(state.position_m, problem.lattice.positions[a]))
        assert r == pytest.approx(gain / (cost + 1.0), rel=1e-9)
        assert gain == pytest.approx(trace_reduction(prior.cov, model, roi), rel=1e-9)


def test_presets_match_the_paper() -> None:
    ablation, benchmark = PRESETS["ablation"], PRESETS["benchmark"]
    assert (ablation.grid.rows, ablation.grid.resolution_m) == (10, 4.0)
    assert (benchmark.grid.rows, benchmark.grid.resolution_m) == (15, 2.5)
    for p in (ablation, benchmark):
        assert p.budget_s == 150.0 and p.start_m == (2.0, 2.0, 14.0) and p.radius_m == 11.0
        assert p.altitudes_m == (8.0, 14.0)
    assert PlanningProblem(ablation).lattice.size == 200
    assert PlanningProblem(benchmark).lattice.size == 450


def test_plan_from_array() -> None:
    plan = Plan.of(np.array([[1, 2, 3], [4, 5, 6]]))
    assert plan.next_m == (1.0, 2.0, 3.0) and len(plan.waypoints_m) == 2 and not plan.done
    assert Plan(()).done and Plan(()).next_m is None


def test_problem_config_rejects_a_start_outside_the_map() -> None:
    with pytest.raises(ValueError, match="start_m must lie over the map"):
        ProblemConfig(start_m=(-1.0, 2.0, 14.0))


def test_moves_equal_valid_mask_and_cost_through_the_cache_and_after_it_wraps() -> None:
    problem = PlanningProblem.from_preset("benchmark")
    rng = np.random.default_rng(3)
    positions = problem.lattice.positions
    # lattice points (met again and again) and off-lattice ones, more than the cache holds, each asked twice
    chosen = [positions[int(i)] for i in rng.integers(problem.lattice.size, size=300)]
    chosen += [rng.uniform([0, 0, 8], [37.5, 37.5, 14]) for _ in range(20)]
    for _ in range(2):
        for position in chosen:
            budget = float(rng.uniform(0, 40))
            valid, cost = problem.moves(position, budget)
            np.testing.assert_array_equal(valid, problem.valid_mask(position, budget))
            np.testing.assert_array_equal(cost, problem.cost_s(position, positions))
    valid, cost = problem.moves(chosen[0], 10.0)
    cost[:] = -1.0  # the caller's own arrays: writing them changes nothing kept
    valid[:] = True
    again_valid, again_cost = problem.moves(chosen[0], 10.0)
    np.testing.assert_array_equal(again_cost, problem.cost_s(chosen[0], positions))
    np.testing.assert_array_equal(again_valid, problem.valid_mask(chosen[0], 10.0))
