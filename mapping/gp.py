"""Gaussian-process prior on the grid and its maximum-marginal-likelihood (ML-II) fit.

Matérn-3/2 kernel on distances ``d`` in metres:

    k(d) = σ² (1 + √3 d / ℓ) exp(−√3 d / ℓ)

The prior map belief is ``N(μ₀·1, K)`` with ``K_ij = k(‖c_i − c_j‖)`` over cell centres ``c``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import NDArray

from mapping.grid import FloatArray, Grid

_SQRT3 = math.sqrt(3.0)


@dataclass(frozen=True)
class GPParams:
    """Hyperparameters of the Matérn-3/2 prior."""

    variance: float = 1.82
    """Signal variance σ²."""
    lengthscale_m: float = 3.67
    """Length scale ℓ in metres."""
    mean: float = 0.5
    """Constant prior mean μ₀."""

    def __post_init__(self) -> None:
        for name in ("variance", "lengthscale_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"gp: {name} must be a positive number, got {value!r}")
        if not math.isfinite(self.mean):
            raise ValueError(f"gp: mean must be a finite number, got {self.mean!r}")


def matern32(distance_m: NDArray[np.float64], variance: float, lengthscale_m: float) -> FloatArray:
    """Matérn-3/2 covariance for an array of distances (any shape)."""
    s = _SQRT3 * np.asarray(distance_m, dtype=np.float64) / lengthscale_m
    return variance * (1.0 + s) * np.exp(-s)


def pairwise_distances(a: FloatArray, b: FloatArray) -> FloatArray:
    """Euclidean distances ``[len(a), len(b)]`` between two point sets ``[n, 2]``, ``[m, 2]``."""
    diff = a[:, None, :] - b[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def prior_covariance(grid: Grid, params: GPParams) -> FloatArray:
    """Dense prior covariance ``[N, N]`` over the grid's cell centres."""
    c = grid.centres_m
    return matern32(pairwise_distances(c, c), params.variance, params.lengthscale_m)


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_hyperparameters`."""

    variance: float
    lengthscale_m: float
    noise_variance: float
    mean: float
    log_marginal_likelihood: float
    """Total log marginal likelihood at the optimum (summed over datasets)."""
    n_observations: int


@dataclass(frozen=True)
class Observations:
    """Linear observations ``z = H x + ε`` of the field at cells of one map.

    ``cells``: ``[k]`` flat cell indices touched; ``h``: ``[m, k]`` weights; ``z``: ``[m]`` values.
    """

    cells: NDArray[np.intp]
    h: FloatArray
    z: FloatArray


def _neg_log_ml(
    theta: FloatArray,
    data: list[tuple[FloatArray, FloatArray, FloatArray]],
    fixed_mean: float | None,
) -> float:
    variance, lengthscale, noise = np.exp(theta)
    total = 0.0
    for centres, h, z in data:
        k = matern32(pairwise_distances(centres, centres), variance, lengthscale)
        s = h @ k @ h.T + noise * np.eye(len(z))
        try:
            chol = scipy.linalg.cho_factor(s, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return 1e300
        ones = h.sum(axis=1)
        if fixed_mean is None:
            # Generalised least squares for the constant mean, closed form.
            a = scipy.linalg.cho_solve(chol, ones, check_finite=False)
            mu = float(a @ z) / float(a @ ones)
        else:
            mu = fixed_mean
        r = z - mu * ones
        alpha = scipy.linalg.cho_solve(chol, r, check_finite=False)
        logdet = 2.0 * float(np.log(np.diag(chol[0])).sum())
        total += 0.5 * float(r @ alpha) + 0.5 * logdet + 0.5 * len(z) * math.log(2.0 * math.pi)
    return total


def fit_hyperparameters(
    grid: Grid,
    datasets: Sequence[Observations],
    *,
    mean: float | None = None,
    initial: tuple[float, float, float] = (1.0, 4.0, 0.05),
    rng: np.random.Generator | None = None,
    restarts: int = 4,
) -> FitResult:
    """ML-II fit of (σ², ℓ, noise variance) from one or more independent datasets on ``grid``.

    Maximises ``Σ_d log N(z_d | μ₀ H_d 1, H_d K H_dᵀ + σ_n² I)`` over ``log σ², log ℓ, log σ_n²`` with L-BFGS-B
    from ``initial`` and ``restarts`` random starts. The constant mean μ₀ is fixed to ``mean`` when given,
    else profiled out by generalised least squares (the same μ₀ for every dataset in the value reported: the
    one of the largest dataset).
    """
    if not datasets:
        raise ValueError("gp fit: need at least one dataset of observations, got none")
    data = []
    n_obs = 0
    for d in datasets:
        if d.h.shape != (len(d.z), len(d.cells)):
            raise ValueError(
                f"gp fit: observation shapes disagree: h {d.h.shape}, z {d.z.shape}, cells {d.cells.shape}"
            )
        if len(d.z) < 2:
            continue
        data.append((grid.centres_m[d.cells], d.h, d.z))
        n_obs += len(d.z)
    if n_obs < 3:
        raise ValueError(f"gp fit: need at least 3 observations, got {n_obs}")
    rng = rng if rng is not None else np.random.default_rng(0)
    max_len = 4.0 * max(grid.width_m, grid.height_m)
    bounds = [(math.log(1e-4), math.log(1e3)), (math.log(0.1 * grid.resolution_m), math.log(max_len)),
              (math.log(1e-6), math.log(1e2))]
    starts = [np.log(np.asarray(initial, dtype=np.float64))]
    for _ in range(restarts):
        starts.append(np.array([rng.uniform(lo, hi) for lo, hi in bounds]))
    best: scipy.optimize.OptimizeResult | None = None
    for x0 in starts:
        x0 = np.clip(x0, [b[0] for b in bounds], [b[1] for b in bounds])
        res = scipy.optimize.minimize(_neg_log_ml, x0, args=(data, mean), method="L-BFGS-B", bounds=bounds)
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    variance, lengthscale, noise = (float(v) for v in np.exp(best.x))
    if mean is None:
        centres, h, z = max(data, key=lambda t: len(t[2]))
        k = matern32(pairwise_distances(centres, centres), variance, lengthscale)
        s = h @ k @ h.T + noise * np.eye(len(z))
        ones = h.sum(axis=1)
        a = np.linalg.solve(s, ones)
        fitted_mean = float(a @ z) / float(a @ ones)
    else:
        fitted_mean = mean
    return FitResult(variance, lengthscale, noise, fitted_mean, -float(best.fun), n_obs)
