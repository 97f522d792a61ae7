"""Low-rank covariance prediction equals chaining the dense Kalman prediction."""

import numpy as np
import pytest

from mapping import Belief, predict_covariance, trace_reduction, update
from planning.prediction import ImageRows, PredictedCovariance
from planning.problem import PlanningProblem


def test_low_rank_chain_matches_dense_predictions_and_trace_reductions() -> None:
    problem = PlanningProblem.from_preset("benchmark")
    rng = np.random.default_rng(2)
    belief = problem.prior_belief()
    truth = rng.uniform(0, 1, 225)
    for a in (3, 250, 400):  # a belief that is not the prior
        m = problem.action_model(a)
        belief = update(belief, m, m.simulate(truth, rng))
    roi = rng.random(225) > 0.4
    predicted, dense = PredictedCovariance(belief.cov), belief.cov
    for a in (17, 17, 240, 449, 100, 0, 224):  # repeats, both altitudes, corners
        model = problem.action_model(a)
        assert predicted.gain(model, roi) == pytest.approx(trace_reduction(dense, model, roi), rel=1e-10)
        predicted, gain = predicted.after(model, roi)
        new_dense = predict_covariance(dense, model)
        assert gain == pytest.approx(np.diag(dense)[roi].sum() - np.diag(new_dense)[roi].sum(), rel=1e-9)
        dense = new_dense
        np.testing.assert_allclose(predicted.dense(), dense, atol=1e-12)
        np.testing.assert_allclose(predicted.variance, np.diag(dense), atol=1e-12)
    assert predicted.n_predicted == sum(problem.action_model(a).n_measurements for a in (17, 17, 240, 449, 100, 0, 224))
    assert isinstance(Belief.of(belief.mean, predicted.dense()), Belief)


def test_base_covariance_is_never_written() -> None:
    problem = PlanningProblem.from_preset("ablation")
    cov = problem.prior_belief().cov
    before = cov.copy()
    p = PredictedCovariance(cov)
    for a in range(0, 200, 37):
        p, _ = p.after(problem.action_model(a))
    np.testing.assert_array_equal(cov, before)


def test_batched_gains_equal_one_at_a_time_on_every_footprint_shape() -> None:
    problem = PlanningProblem.from_preset("benchmark")
    rng = np.random.default_rng(4)
    predicted = PredictedCovariance(problem.prior_belief().cov)
    models = [problem.action_model(a) for a in range(problem.lattice.size)]  # edges and corners clip footprints
    assert len({m.h.shape for m in models}) > 2
    roi = rng.random(225) > 0.5
    for _ in range(3):  # the prior, then with predicted images (the F term)
        for mask in (None, roi):
            one = np.array([predicted.gain(m, mask) for m in models])
            np.testing.assert_allclose(predicted.gains(models, mask), one, rtol=1e-9, atol=1e-12)
        predicted, _ = predicted.after(models[int(rng.integers(len(models)))], roi)
    assert predicted.n_predicted > 0
    assert predicted.gains([], roi).shape == (0,)


def test_action_gains_equal_gains_on_every_footprint_shape_with_and_without_predictions() -> None:
    problem = PlanningProblem.from_preset("benchmark")
    rng = np.random.default_rng(7)
    images = ImageRows(problem.action_model, problem.lattice.size)
    predicted = PredictedCovariance(problem.prior_belief().cov)
    everything = np.arange(problem.lattice.size)  # edges and corners clip footprints at both altitudes
    roi = rng.random(225) > 0.5
    for _ in range(3):  # the prior, then with predicted images (the F term)
        for mask in (None, roi):
            some = rng.choice(everything, 60, replace=False)  # a fresh table meets actions in any order
            for actions in (some, everything):
                expected = predicted.gains([problem.action_model(int(a)) for a in actions], mask)
                np.testing.assert_allclose(predicted.action_gains(images, actions, mask), expected,
                                           rtol=1e-9, atol=1e-12)
        predicted, _ = predicted.after(problem.action_model(int(rng.integers(problem.lattice.size))), roi)
    assert predicted.action_gains(images, np.zeros(0, dtype=np.intp), roi).shape == (0,)
    # every row of every image is one support, and one support is never stored twice
    rows, live, noise = images.rows(everything)
    assert live.sum() == sum(problem.action_model(int(a)).n_measurements for a in everything)
    cells, weights = images.supports(np.unique(rows[live]))
    keys = {(tuple(c[w > 0]), tuple(w[w > 0])) for c, w in zip(cells, weights, strict=True)}
    assert len(keys) == len(cells)
    np.testing.assert_array_equal(noise, [problem.action_model(int(a)).noise_variance for a in everything])
