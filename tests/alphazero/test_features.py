"""The input planes: what each spatial plane holds, the paper's covariance planes, history, no mutation, windows."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mapping import Belief, Grid, update
from planning.alphazero.features import FeatureEncoder, budget_channel
from planning.problem import PlanningProblem, PlanningState, preset


def _mid_mission(problem: PlanningProblem) -> PlanningState:
    rng = np.random.default_rng(4)
    truth = rng.uniform(0, 1, problem.grid.n_cells)
    state = problem.initial_state()
    for a in (11, 57, 120):
        model = problem.action_model(a)
        state = state.advanced(update(state.belief, model, model.simulate(truth, rng)), problem.lattice.position(a),
                               4.0)
    return state


def test_spatial_planes_hold_what_the_docstring_says(ablation: PlanningProblem) -> None:
    state = _mid_mission(ablation)
    planes = FeatureEncoder(ablation, "spatial").encode_state(state).reshape(19, -1)
    roi = ablation.roi(state.belief)
    var = np.diagonal(state.belief.cov) / ablation.config.gp.variance
    np.testing.assert_allclose(planes[0], np.where(roi, var, 0.0), rtol=1e-6)
    np.testing.assert_allclose(planes[1], state.belief.mean, rtol=1e-6)
    np.testing.assert_array_equal(planes[2], roi)
    cost = ablation.cost_s(state.position_m, ablation.lattice.positions) / float(ablation.flight.cost_s(11.0))
    np.testing.assert_allclose(planes[3:5].ravel(), np.minimum(cost, 4.0), rtol=1e-5)
    valid = ablation.valid_mask(state.position_m, state.budget_s)
    np.testing.assert_array_equal(planes[5:7].ravel(), valid)
    assert planes[7].argmax() == ablation.grid.flat_index(*ablation.grid.cell_of(*state.position_m[:2]))
    assert np.all(planes[budget_channel("spatial", 2)] == np.float32(state.budget_s / 150.0))
    np.testing.assert_allclose(planes[18], np.where(roi, var, 0.0) * np.exp(-0.5 * cost.reshape(2, -1).min(0)),
                               rtol=1e-5)
    # History: the previous step's variance under the current ROI; it was higher before the last image.
    previous = np.diagonal(state.history[0][0].cov) / ablation.config.gp.variance
    np.testing.assert_allclose(planes[10], np.where(roi, previous, 0.0), rtol=1e-6)
    assert planes[10].sum() > planes[0].sum()


def test_the_first_step_repeats_the_current_snapshot_as_history(ablation: PlanningProblem) -> None:
    planes = FeatureEncoder(ablation, "spatial").encode_state(ablation.initial_state())
    np.testing.assert_array_equal(planes[10], planes[0])
    np.testing.assert_array_equal(planes[11:14], planes[7:10])
    np.testing.assert_array_equal(planes[14:18], planes[10:14])


def test_covariance_planes_are_the_papers(ablation: PlanningProblem) -> None:
    state = _mid_mission(ablation)
    planes = FeatureEncoder(ablation, "covariance").encode_state(state)
    n = ablation.grid.n_cells
    assert planes.shape == (17, n, n)
    roi = ablation.roi(state.belief)
    assert planes[0].min() == 0.0 and planes[0].max() == 1.0
    zero = planes[0][~roi, :][0, 0]  # where a zeroed entry lands after min-max (covariances can be < 0)
    assert np.all(planes[0][~roi, :] == zero) and np.all(planes[0][:, ~roi] == zero)
    assert len(np.unique(planes[0][np.ix_(roi, roi)])) > n
    assert np.all(planes[1] == np.float32(state.budget_s / 150.0))
    lo, hi = ablation.bounds_m
    np.testing.assert_allclose(planes[2:5, 0, 0], (np.array(state.position_m) - lo) / (hi - lo), rtol=1e-6)
    assert np.all(planes[5] == planes[5][:, :1])  # C[i, :] = c(p, a_i): constant along each row
    assert planes[5:7].min() == 0.0 and planes[5:7].max() == 1.0


def test_encoding_never_writes_into_the_state(ablation: PlanningProblem) -> None:
    state = _mid_mission(ablation)
    cov = state.belief.cov.copy()
    for encoding in ("spatial", "covariance"):
        FeatureEncoder(ablation, encoding).encode_state(state)  # type: ignore[arg-type]
    np.testing.assert_array_equal(state.belief.cov, cov)
    assert isinstance(state.belief, Belief) and not state.belief.cov.flags.writeable


def test_a_window_is_the_whole_map_planes_cut_around_the_vehicle() -> None:
    problem = PlanningProblem(replace(preset("benchmark"), grid=Grid(24, 20, 2.5)))
    whole = FeatureEncoder(problem, "spatial")
    window = FeatureEncoder(problem, "spatial", (11, 11))
    assert window.shape == (19, 11, 11) and whole.shape == (19, 24, 20)
    rng = np.random.default_rng(0)
    truth = rng.uniform(0, 1, problem.grid.n_cells)
    # Corners, edges and the middle, at both altitudes, and the off-lattice start.
    for a in (0, 19, 23 * 20, 24 * 20 - 1, 5 * 20 + 9, 480 + 12 * 20 + 10, 480 + 23 * 20 + 2, None):
        state = problem.initial_state()
        if a is not None:
            model = problem.action_model(a)
            state = state.advanced(update(state.belief, model, model.simulate(truth, rng)),
                                   problem.lattice.position(a), 4.0)
        r0, c0 = window.window_origin(np.asarray(state.position_m))
        assert 0 <= r0 <= 24 - 11 and 0 <= c0 <= 20 - 11
        full = whole.encode_state(state)
        np.testing.assert_array_equal(window.encode_state(state), full[:, r0:r0 + 11, c0:c0 + 11])
        # Every valid action lies in the window, and its logit index points at its own cell and level there.
        actions = problem.valid_actions(state)
        index = window.logit_index(np.asarray(state.position_m), actions)
        level, cell = np.divmod(actions, problem.grid.n_cells)
        row, col = np.divmod(cell, problem.grid.cols)
        np.testing.assert_array_equal(index, level * 121 + (row - r0) * 11 + (col - c0))
        valid_planes = window.encode_state(state)[5:7].ravel()
        assert valid_planes[index].all() and valid_planes.sum() == len(actions)


def test_a_window_too_small_for_a_move_or_larger_than_the_map(ablation: PlanningProblem) -> None:
    with pytest.raises(ValueError, match="needs at least 7 cells a side"):  # 11 m on 4 m cells: 3 to each side
        FeatureEncoder(ablation, "spatial", (5, 5))
    big = FeatureEncoder(ablation, "spatial", (40, 40))
    assert big.whole_map and big.shape == (19, 10, 10)
    state = _mid_mission(ablation)
    np.testing.assert_array_equal(big.encode_state(state), FeatureEncoder(ablation, "spatial").encode_state(state))
    with pytest.raises(ValueError, match="'spatial' encoding"):
        FeatureEncoder(ablation, "covariance", (9, 9))
