"""Pure numerical core: grid geometry, GP prior and its fits, camera model, Kalman map, ROI metrics, scalar fields.

No I/O except :func:`mapping.fields.load_raster`, which decodes a raster file into an array.
Index order and frames: see :mod:`mapping.grid`.
"""

from mapping.fields import gaussian_random_field, load_raster, normalise, resample_area
from mapping.gp import FitResult, GPParams, Observations, fit_fields, fit_hyperparameters, matern32, prior_covariance
from mapping.grid import GeoFrame, Grid
from mapping.kalman import Belief, predict_covariance, trace_reduction, update
from mapping.metrics import (
    ROI_THRESHOLD,
    MapMetrics,
    evaluate_map,
    evaluation_roi,
    mean_log_loss,
    rmse,
    roi_mask,
    roi_trace,
)
from mapping.refit import PriorRefit, Refit, RefitConfig, image_observations, refitted_belief
from mapping.sensor import CameraModel, MeasurementModel

__all__ = [
    "ROI_THRESHOLD",
    "Belief",
    "CameraModel",
    "FitResult",
    "GPParams",
    "GeoFrame",
    "Grid",
    "MapMetrics",
    "MeasurementModel",
    "Observations",
    "PriorRefit",
    "Refit",
    "RefitConfig",
    "evaluate_map",
    "evaluation_roi",
    "fit_fields",
    "fit_hyperparameters",
    "gaussian_random_field",
    "image_observations",
    "load_raster",
    "matern32",
    "mean_log_loss",
    "normalise",
    "predict_covariance",
    "prior_covariance",
    "refitted_belief",
    "resample_area",
    "rmse",
    "roi_mask",
    "roi_trace",
    "trace_reduction",
    "update",
]
