"""The input planes: what each spatial plane holds, the paper's covariance planes, history, no mutation."""

from __future__ import annotations

import numpy as np

from mapping import Belief, update
from planning.alphazero.features import FeatureEncoder, budget_channel
from planning.problem import PlanningProblem, PlanningState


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
