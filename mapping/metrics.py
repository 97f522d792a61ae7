"""Regions of interest and map-quality metrics.

Planning ROI (paper eq. 4), from the belief:   X_I = { i : μ_i + β P_ii ≥ μ_th }.
Evaluation ROI (DESIGN §10), from the ground truth:   { i : x_i ≥ μ_th }  (μ_th = 0.4).

Metrics over a mask ``I`` with ``n = |I|``, mean ``μ``, variance ``σ²_i = P_ii`` and ground truth ``x``:

- ``roi_trace``  = Σ_{i∈I} P_ii
- ``rmse``       = sqrt( Σ_{i∈I} (μ_i − x_i)² / n )
- ``wrmse``      = sqrt( Σ_{i∈I} w_i (μ_i − x_i)² / Σ w_i ),   w_i = x_i (high values weigh more)
- ``mll``        = Σ_{i∈I} [ ½ log(2π σ²_i) + (μ_i − x_i)² / (2 σ²_i) ] / n   (mean negative log density; the
                   squared error is *divided* by the variance)
- ``wmll``       = the same mean with weights ``w_i = x_i``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from mapping.grid import FloatArray

ROI_THRESHOLD = 0.4
"""μ_th of the paper and of the evaluation ROI."""

BoolArray = NDArray[np.bool_]


def roi_mask(mean: FloatArray, variance: FloatArray, threshold: float = ROI_THRESHOLD, beta: float = 0.0) -> BoolArray:
    """``[N]`` planning ROI ``μ_i + β P_ii ≥ μ_th``."""
    return np.asarray(mean) + beta * np.asarray(variance) >= threshold


def evaluation_roi(truth: FloatArray, threshold: float = ROI_THRESHOLD) -> BoolArray:
    """``[N]`` evaluation ROI: ground truth ``≥ μ_th``."""
    return np.asarray(truth) >= threshold


def roi_trace(cov_or_variance: FloatArray, mask: BoolArray | None = None) -> float:
    """``Σ_{i∈mask} P_ii`` from a covariance ``[N, N]`` or a variance vector ``[N]``."""
    var = np.diagonal(cov_or_variance) if np.ndim(cov_or_variance) == 2 else np.asarray(cov_or_variance)
    return float(var.sum() if mask is None else var[mask].sum())


def _weighted_mean(values: FloatArray, weights: FloatArray | None) -> float:
    if values.size == 0:
        return math.nan
    if weights is None:
        return float(values.mean())
    total = float(weights.sum())
    return float((weights * values).sum() / total) if total > 0 else math.nan


def rmse(mean: FloatArray, truth: FloatArray, mask: BoolArray | None = None, weighted: bool = False) -> float:
    """Root mean squared error over ``mask`` (weights ``x_i`` when ``weighted``)."""
    err2 = (np.asarray(mean) - np.asarray(truth)) ** 2
    t = np.asarray(truth)
    if mask is not None:
        err2, t = err2[mask], t[mask]
    return math.sqrt(_weighted_mean(err2, t if weighted else None))


def mean_log_loss(
    mean: FloatArray, variance: FloatArray, truth: FloatArray, mask: BoolArray | None = None, weighted: bool = False
) -> float:
    """Mean negative Gaussian log density of the truth under the belief's marginals over ``mask``."""
    var = np.asarray(variance)
    t = np.asarray(truth)
    nll = 0.5 * np.log(2.0 * math.pi * var) + (np.asarray(mean) - t) ** 2 / (2.0 * var)
    if mask is not None:
        nll, t = nll[mask], t[mask]
    return _weighted_mean(nll, t if weighted else None)


@dataclass(frozen=True)
class MapMetrics:
    """All metrics of one belief against one ground truth, over the evaluation ROI."""

    roi_trace: float
    roi_rmse: float
    roi_wrmse: float
    roi_mll: float
    roi_wmll: float
    trace: float
    """Trace over the whole map."""
    rmse: float
    """RMSE over the whole map."""
    roi_cells: int

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def evaluate_map(mean: FloatArray, cov_or_variance: FloatArray, truth: FloatArray,
                 threshold: float = ROI_THRESHOLD) -> MapMetrics:
    """Every metric above for a belief ``(mean [N], P [N, N] or diag [N])`` against a flat ground truth ``[N]``."""
    var = np.diagonal(cov_or_variance) if np.ndim(cov_or_variance) == 2 else np.asarray(cov_or_variance)
    mask = evaluation_roi(truth, threshold)
    return MapMetrics(
        roi_trace=roi_trace(var, mask),
        roi_rmse=rmse(mean, truth, mask),
        roi_wrmse=rmse(mean, truth, mask, weighted=True),
        roi_mll=mean_log_loss(mean, var, truth, mask),
        roi_wmll=mean_log_loss(mean, var, truth, mask, weighted=True),
        trace=roi_trace(var),
        rmse=rmse(mean, truth),
        roi_cells=int(mask.sum()),
    )
