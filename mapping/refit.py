"""The prior refitted from the mission's own images: σ² and ℓ by ML-II, bounded, on a schedule of image counts.

The images fused so far form one dataset ``z = H x + ε`` (:func:`image_observations`: every image's rows of
``H`` over the union of the cells they touch, ``R = diag(σ²(h))`` of each image, known from the camera model).
:class:`PriorRefit` maximises its marginal likelihood (:func:`mapping.fit_hyperparameters`) over ``σ²`` and
``ℓ`` within the configured bounds, the mean ``μ₀`` kept at the configured one, starting from the current
prior (and ``restarts`` random starts). The map is then the new prior with every image fused again in order
(:func:`refitted_belief`): the same Kalman updates as the live map, so a replay that applies the logged refit
values at the logged image counts rebuilds the same map bit for bit.

Refits happen after image ``n`` for ``n = after_images, after_images + every_images, …`` (only once with
``every_images = 0``): a handful of images says little about the length scale, and each refit costs one
factorisation of the ``[Σ m, Σ m]`` innovation covariance per optimiser step.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mapping.gp import GPParams, Observations, fit_hyperparameters
from mapping.grid import Grid
from mapping.kalman import Belief, update
from mapping.sensor import MeasurementModel


def image_observations(models: Sequence[MeasurementModel], values: Sequence[NDArray[np.floating]],
                       known_noise: bool = False) -> Observations:
    """Images as one dataset: cells = the union ``[k]`` of the footprints (sorted), ``h`` ``[Σ m_i, k]`` with
    each image's rows placed at its cells' columns, ``z [Σ m_i]``; with ``known_noise`` also each value's
    ``σ²(h)`` from its image (else the fit estimates one noise variance)."""
    if not models:
        raise ValueError("observations: a mission without images has nothing to fit")
    cells = np.unique(np.concatenate([m.cells for m in models]))
    h = np.zeros((sum(m.n_measurements for m in models), cells.size))
    row = 0
    for m in models:
        h[row:row + m.n_measurements, np.searchsorted(cells, m.cells)] = m.h
        row += m.n_measurements
    noise = np.concatenate([np.full(m.n_measurements, m.noise_variance) for m in models]) if known_noise else None
    return Observations(cells.astype(np.intp), h,
                        np.concatenate([np.asarray(z, dtype=np.float64) for z in values]), noise)


def refitted_belief(grid: Grid, prior: GPParams, models: Sequence[MeasurementModel],
                    values: Sequence[NDArray[np.floating]]) -> Belief:
    """The map under ``prior`` after fusing the images ``(models[i], values[i])`` in order."""
    belief = Belief.prior(grid, prior)
    for model, z in zip(models, values, strict=True):
        belief = update(belief, model, z)
    return belief


def _bounds(name: str, value: tuple[float, float]) -> None:
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"gp fit: {name} must be [low, high] with 0 < low < high, got {list(value)}")


@dataclass(frozen=True)
class RefitConfig:
    """When and within what the prior is refitted (``problem.gp.fit``)."""

    after_images: int = 10
    """The first refit follows the image that brings the mission to this many (≥ 2)."""
    every_images: int = 10
    """Then one refit every this many images; 0: only the first."""
    variance_bounds: tuple[float, float] = (0.001, 1.0)
    """``[low, high]`` of ``σ²`` (fields are normalised to [0, 1], so their variance is below 0.25)."""
    lengthscale_bounds_m: tuple[float, float] | None = None
    """``[low, high]`` of ``ℓ`` in metres; ``null``: one cell side to twice the map's longer side."""
    restarts: int = 1
    """Random starts of the optimiser within the bounds, besides the one at the current prior."""

    def __post_init__(self) -> None:
        if int(self.after_images) != self.after_images or self.after_images < 2:
            raise ValueError(f"gp fit: after_images must be an integer ≥ 2, got {self.after_images!r}")
        if int(self.every_images) != self.every_images or self.every_images < 0:
            raise ValueError(f"gp fit: every_images must be an integer ≥ 0, got {self.every_images!r}")
        if int(self.restarts) != self.restarts or self.restarts < 0:
            raise ValueError(f"gp fit: restarts must be an integer ≥ 0, got {self.restarts!r}")
        _bounds("variance_bounds", self.variance_bounds)
        if self.lengthscale_bounds_m is not None:
            _bounds("lengthscale_bounds_m", self.lengthscale_bounds_m)

    def due(self, images: int) -> bool:
        """Whether a refit follows the image that brings the mission to ``images``."""
        if images < self.after_images:
            return False
        if self.every_images == 0:
            return images == self.after_images
        return (images - self.after_images) % self.every_images == 0

    def lengthscale_range_m(self, grid: Grid) -> tuple[float, float]:
        """The bounds of ``ℓ`` on ``grid``."""
        if self.lengthscale_bounds_m is not None:
            return self.lengthscale_bounds_m
        return grid.resolution_m, 2.0 * max(grid.width_m, grid.height_m)


@dataclass(frozen=True)
class Refit:
    """One refit: what it replaced, what it found, and how (the ``prior_refit`` record of a mission log)."""

    images: int
    """Images fused when it ran (it follows the image with this count)."""
    previous: GPParams
    prior: GPParams
    """The new prior (``== previous`` when the fit failed)."""
    log_marginal_likelihood: float | None
    """At the optimum; ``None`` when the fit failed."""
    at_bounds: tuple[str, ...]
    """``variance`` / ``lengthscale_m`` when the optimum lies on a bound (the data would go further)."""
    fit_s: float
    """Wall-clock of the fit, seconds."""
    error: str | None = None
    """Why the fit failed (the prior is then kept)."""

    def record(self) -> dict[str, Any]:
        """Plain data for a log record; :meth:`from_record` reads it back."""
        return {"images": self.images, "variance": self.prior.variance, "lengthscale_m": self.prior.lengthscale_m,
                "mean": self.prior.mean, "previous": {"variance": self.previous.variance,
                                                      "lengthscale_m": self.previous.lengthscale_m,
                                                      "mean": self.previous.mean},
                "log_marginal_likelihood": self.log_marginal_likelihood, "at_bounds": list(self.at_bounds),
                "fit_s": round(self.fit_s, 4), "error": self.error}

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> Refit:
        """The inverse of :meth:`record` (floats round-trip exactly through JSON)."""
        prev = record["previous"]
        lml = record.get("log_marginal_likelihood")
        return cls(int(record["images"]),
                   GPParams(float(prev["variance"]), float(prev["lengthscale_m"]), float(prev["mean"])),
                   GPParams(float(record["variance"]), float(record["lengthscale_m"]), float(record["mean"])),
                   None if lml is None else float(lml), tuple(record.get("at_bounds") or ()),
                   float(record.get("fit_s") or 0.0), None if record.get("error") is None else str(record["error"]))


class PriorRefit:
    """Collects a mission's images and refits the prior when :meth:`RefitConfig.due` says so.

    ``prior``: the prior in force (the configured one, or the last refit's when a mission resumes); ``images``:
    the ``(model, z)`` fused so far, for a resumed mission. The caller fuses each image into its map as usual,
    then calls :meth:`add`; on a :class:`Refit` with a changed prior it replaces its map with
    :meth:`belief` (= :func:`refitted_belief`).
    """

    def __init__(self, grid: Grid, config: RefitConfig, prior: GPParams,
                 images: Sequence[tuple[MeasurementModel, NDArray[np.floating]]] = ()) -> None:
        self.grid = grid
        self.config = config
        self.prior = prior
        self._models = [m for m, _ in images]
        self._values = [np.asarray(z, dtype=np.float64) for _, z in images]

    @property
    def images(self) -> int:
        return len(self._models)

    def add(self, model: MeasurementModel, z: NDArray[np.floating]) -> Refit | None:
        """Record one fused image; the refit when one is due after it, else ``None``."""
        self._models.append(model)
        self._values.append(np.asarray(z, dtype=np.float64))
        if not self.config.due(self.images):
            return None
        return self.refit()

    def refit(self) -> Refit:
        """Refit now on the images so far; the new prior becomes :attr:`prior` (unless the fit failed)."""
        t0 = time.perf_counter()
        previous = self.prior
        var_lo, var_hi = self.config.variance_bounds
        len_lo, len_hi = self.config.lengthscale_range_m(self.grid)
        start = (min(max(previous.variance, var_lo), var_hi), min(max(previous.lengthscale_m, len_lo), len_hi), 0.0)
        try:
            fit = fit_hyperparameters(
                self.grid, [image_observations(self._models, self._values, known_noise=True)], mean=previous.mean,
                initial=start, rng=np.random.default_rng(self.images), restarts=self.config.restarts,
                variance_bounds=(var_lo, var_hi), lengthscale_bounds_m=(len_lo, len_hi))
        except (ValueError, np.linalg.LinAlgError) as exc:
            return Refit(self.images, previous, previous, None, (), time.perf_counter() - t0, str(exc))
        at = tuple(name for name, v, lo, hi in (("variance", fit.variance, var_lo, var_hi),
                                                ("lengthscale_m", fit.lengthscale_m, len_lo, len_hi))
                   if not lo * (1 + 1e-6) < v < hi * (1 - 1e-6))
        self.prior = GPParams(fit.variance, fit.lengthscale_m, previous.mean)
        return Refit(self.images, previous, self.prior, fit.log_marginal_likelihood, at, time.perf_counter() - t0)

    def belief(self) -> Belief:
        """The map under :attr:`prior` with every image so far fused again, in order."""
        return refitted_belief(self.grid, self.prior, self._models, self._values)

