import math

import numpy as np
import pytest

from mapping import evaluate_map, evaluation_roi, mean_log_loss, rmse, roi_mask, roi_trace


def test_roi_mask_with_confidence_width():
    mean = np.array([0.1, 0.35, 0.5])
    var = np.array([0.5, 0.1, 0.0])
    np.testing.assert_array_equal(roi_mask(mean, var), [False, False, True])
    np.testing.assert_array_equal(roi_mask(mean, var, beta=1.0), [True, True, True])
    np.testing.assert_array_equal(evaluation_roi(np.array([0.39, 0.4, 0.9])), [False, True, True])


def test_metric_values_by_hand():
    truth = np.array([0.2, 0.5, 1.0])
    mean = np.array([0.0, 0.6, 0.8])
    var = np.array([1.0, 0.04, 0.16])
    mask = evaluation_roi(truth)
    assert roi_trace(np.diag(var), mask) == pytest.approx(0.2)
    assert roi_trace(var) == pytest.approx(1.2)
    assert rmse(mean, truth, mask) == pytest.approx(math.sqrt((0.01 + 0.04) / 2))
    assert rmse(mean, truth, mask, weighted=True) == pytest.approx(math.sqrt((0.5 * 0.01 + 1.0 * 0.04) / 1.5))
    nll = [0.5 * math.log(2 * math.pi * 0.04) + 0.01 / 0.08, 0.5 * math.log(2 * math.pi * 0.16) + 0.04 / 0.32]
    assert mean_log_loss(mean, var, truth, mask) == pytest.approx(np.mean(nll))
    assert mean_log_loss(mean, var, truth, mask, weighted=True) == pytest.approx((0.5 * nll[0] + nll[1]) / 1.5)
    m = evaluate_map(mean, np.diag(var), truth)
    assert m.roi_cells == 2 and m.roi_trace == pytest.approx(0.2) and m.trace == pytest.approx(1.2)


def test_log_loss_divides_by_the_variance():
    # A confident wrong belief must be penalised more than an unsure one (the reference multiplied instead).
    truth = np.array([1.0])
    confident = mean_log_loss(np.array([0.0]), np.array([0.01]), truth)
    unsure = mean_log_loss(np.array([0.0]), np.array([1.0]), truth)
    assert confident > unsure


def test_empty_roi_gives_nan_not_an_error():
    truth = np.zeros(3)
    m = evaluate_map(np.zeros(3), np.ones(3), truth)
    assert m.roi_cells == 0 and m.roi_trace == 0.0 and math.isnan(m.roi_rmse)
