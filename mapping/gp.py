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
    """The fitted noise variance, or the mean of the known ones (:attr:`Observations.noise_variance`)."""
    mean: float
    log_marginal_likelihood: float
    """Total log marginal likelihood at the optimum (summed over datasets)."""
    n_observations: int

    @property
    def params(self) -> GPParams:
        """The fitted prior."""
        return GPParams(self.variance, self.lengthscale_m, self.mean)


@dataclass(frozen=True)
class Observations:
    """Linear observations ``z = H x + ε`` of the field at cells of one map.

    ``cells``: ``[k]`` flat cell indices touched; ``h``: ``[m, k]`` weights; ``z``: ``[m]`` values;
    ``noise_variance``: ``[m]`` the known variance of each value's ``ε`` (e.g. the camera's ``σ²(h)``), or
    ``None`` when the fit is to estimate one noise variance for all values.
    """

    cells: NDArray[np.intp]
    h: FloatArray
    z: FloatArray
    noise_variance: FloatArray | None = None


@dataclass
class _Design:
    """Datasets that share cells, ``h`` and noise, reduced once to what the likelihood needs at every step.

    Whitened: ``H̃ = R^(−1/2) H = Q T`` (reduced QR, ``Q [m, p]`` orthonormal, ``T [p, k]``, ``p = min(m, k)``)
    with the known ``R``, or with ``R = I`` when one noise variance ``σ_n²`` is fitted (it is then applied as
    ``s² = 1/σ_n²`` at each step). ``c = [z̃_1 … z̃_D, H̃1]`` are the whitened values and mean directions.
    """

    distances_m: FloatArray
    """``[k, k]`` between the touched cells' centres."""
    t: FloatArray
    """``[p, k]`` the triangular factor ``T``."""
    projected: FloatArray
    """``[p, D + 1]`` ``Qᵀ c``."""
    outside: FloatArray
    """``[D + 1, D + 1]`` ``cᵀ c − (Qᵀc)ᵀ(Qᵀc)``: the part of the Gram matrix outside the span of ``Q``."""
    m: int
    """Values per dataset."""
    log_det_noise: float | None
    """``Σ log R_ii`` with known noise; ``None`` when it is fitted."""

    @property
    def datasets(self) -> int:
        return self.projected.shape[1] - 1


def _designs(grid: Grid, datasets: Sequence[Observations]) -> list[_Design]:
    groups: dict[tuple[bytes, bytes, bytes], list[Observations]] = {}
    for d in datasets:
        known = b"" if d.noise_variance is None else np.ascontiguousarray(d.noise_variance, np.float64).tobytes()
        key = (np.ascontiguousarray(d.cells).tobytes(), np.ascontiguousarray(d.h).tobytes(), known)
        groups.setdefault(key, []).append(d)
    out = []
    for members in groups.values():
        d = members[0]
        centres = grid.centres_m[d.cells]
        h = np.asarray(d.h, dtype=np.float64)
        c = np.column_stack([*(np.asarray(m.z, dtype=np.float64) for m in members), h.sum(axis=1)])
        log_det = None
        if d.noise_variance is not None:
            noise = np.asarray(d.noise_variance, dtype=np.float64)
            if not np.all(noise > 0):
                raise ValueError("gp fit: known noise variances must be positive")
            scale = 1.0 / np.sqrt(noise)
            h, c = h * scale[:, None], c * scale[:, None]
            log_det = float(np.log(noise).sum())
        q, t = np.linalg.qr(h, mode="reduced")
        projected = q.T @ c
        out.append(_Design(pairwise_distances(centres, centres), t, projected, c.T @ c - projected.T @ projected,
                           h.shape[0], log_det))
    return out


_FAILED = 1e300
"""The objective where a factorisation failed (the optimiser steps back)."""


def _neg_log_ml(theta: FloatArray, designs: list[_Design], fixed_mean: float | None) -> tuple[float, float]:
    """``(−log p(z | θ), μ₀)`` with ``θ = (log σ², log ℓ[, log σ_n²])`` and ``μ₀`` fixed or by GLS.

    With ``S = H K Hᵀ + R`` and the whitened ``H̃ = Q T`` of :class:`_Design` (Sylvester and Woodbury), for a
    residual ``r`` (whitened ``r̃``, ``u = Qᵀ r̃``) and ``M = I_p + s² T K Tᵀ``::

        rᵀ S⁻¹ r = s² (r̃ᵀ r̃ − uᵀu + uᵀ M⁻¹ u),     log det S = log det R + log det M

    so a step costs ``O(p k² + p³)`` however many values there are (``s² = 1`` with known noise).
    """
    variance, lengthscale = float(np.exp(theta[0])), float(np.exp(theta[1]))
    s2 = float(np.exp(-theta[2])) if len(theta) > 2 else 1.0
    solved = []
    gls_num = gls_den = 0.0
    for g in designs:
        k = matern32(g.distances_m, variance, lengthscale)
        mat = s2 * (g.t @ k @ g.t.T)
        mat.flat[:: mat.shape[0] + 1] += 1.0
        try:
            chol = scipy.linalg.cho_factor(mat, lower=True, check_finite=False)
        except np.linalg.LinAlgError:
            return _FAILED, math.nan
        gram = s2 * (g.outside + g.projected.T @ scipy.linalg.cho_solve(chol, g.projected, check_finite=False))
        gls_num += float(gram[:-1, -1].sum())
        gls_den += g.datasets * float(gram[-1, -1])
        solved.append((gram, 2.0 * float(np.log(np.diag(chol[0])).sum())))
    mu = fixed_mean if fixed_mean is not None else gls_num / gls_den
    total = 0.0
    for g, (gram, log_det_m) in zip(designs, solved, strict=True):
        quad = float(np.trace(gram[:-1, :-1])) - 2.0 * mu * float(gram[:-1, -1].sum()) \
            + mu * mu * g.datasets * float(gram[-1, -1])
        log_det_r = g.log_det_noise if g.log_det_noise is not None else -g.m * math.log(s2)
        total += 0.5 * quad + 0.5 * g.datasets * (log_det_r + log_det_m + g.m * math.log(2.0 * math.pi))
    return total, mu


def fit_hyperparameters(
    grid: Grid,
    datasets: Sequence[Observations],
    *,
    mean: float | None = None,
    initial: tuple[float, float, float] = (1.0, 4.0, 0.05),
    rng: np.random.Generator | None = None,
    restarts: int = 4,
    variance_bounds: tuple[float, float] = (1e-4, 1e3),
    lengthscale_bounds_m: tuple[float, float] | None = None,
) -> FitResult:
    """ML-II fit of (σ², ℓ[, noise variance]) from one or more independent datasets on ``grid``.

    Maximises ``Σ_d log N(z_d | μ₀ H_d 1, H_d K H_dᵀ + R_d)`` over ``log σ², log ℓ`` (and ``log σ_n²`` with
    ``R_d = σ_n² I`` when the datasets carry no noise variances; with known ones ``R_d = diag(noise_variance)``)
    with L-BFGS-B from ``initial`` and ``restarts`` random starts within the bounds (``lengthscale_bounds_m``
    ``None``: a tenth of a cell to four map sides). The constant mean μ₀ is fixed to ``mean`` when given, else
    profiled out by generalised least squares, one μ₀ for all datasets:
    ``μ₀ = Σ_d 1ᵀH_dᵀ S_d⁻¹ z_d / Σ_d 1ᵀH_dᵀ S_d⁻¹ H_d 1``. Datasets with the same cells, ``h`` and noise share
    one factorisation per step (e.g. many fully observed fields).
    """
    if not datasets:
        raise ValueError("gp fit: need at least one dataset of observations, got none")
    known = [d.noise_variance is not None for d in datasets]
    if any(known) and not all(known):
        raise ValueError("gp fit: either every dataset gives its noise variances or none does, got a mix")
    used = []
    for d in datasets:
        if d.h.shape != (len(d.z), len(d.cells)):
            raise ValueError(
                f"gp fit: observation shapes disagree: h {d.h.shape}, z {d.z.shape}, cells {d.cells.shape}"
            )
        if d.noise_variance is not None and np.shape(d.noise_variance) != np.shape(d.z):
            raise ValueError(f"gp fit: noise_variance has shape {np.shape(d.noise_variance)}, z {d.z.shape}")
        if len(d.z) >= 2:
            used.append(d)
    n_obs = sum(len(d.z) for d in used)
    if n_obs < 3:
        raise ValueError(f"gp fit: need at least 3 observations, got {n_obs}")
    for name, (lo, hi) in (("variance_bounds", variance_bounds), ("lengthscale_bounds_m", lengthscale_bounds_m
                                                                  or (1.0, 1.0))):
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"gp fit: {name} must be 0 < low ≤ high, got {[lo, hi]}")
    designs = _designs(grid, used)
    rng = rng if rng is not None else np.random.default_rng(0)
    length_lo, length_hi = lengthscale_bounds_m or (0.1 * grid.resolution_m, 4.0 * max(grid.width_m, grid.height_m))
    bounds = [(math.log(variance_bounds[0]), math.log(variance_bounds[1])),
              (math.log(length_lo), math.log(length_hi))]
    x_initial = [initial[0], initial[1]]
    if not all(known):
        bounds.append((math.log(1e-6), math.log(1e2)))
        x_initial.append(initial[2])
    lower, upper = np.array([b[0] for b in bounds]), np.array([b[1] for b in bounds])
    starts = [np.log(np.asarray(x_initial, dtype=np.float64))]
    starts += [rng.uniform(lower, upper) for _ in range(restarts)]
    best: scipy.optimize.OptimizeResult | None = None
    for x0 in starts:
        res = scipy.optimize.minimize(lambda t: _neg_log_ml(t, designs, mean)[0], np.clip(x0, lower, upper),
                                      method="L-BFGS-B", bounds=bounds)
        if best is None or res.fun < best.fun:
            best = res
    assert best is not None
    if not best.fun < _FAILED:
        raise ValueError("gp fit: the innovation covariance was not positive definite anywhere the fit looked")
    _, fitted_mean = _neg_log_ml(best.x, designs, mean)
    variance, lengthscale = (float(v) for v in np.exp(best.x[:2]))
    noise = float(np.exp(best.x[2])) if len(best.x) > 2 else float(np.mean(np.concatenate(
        [np.asarray(d.noise_variance, dtype=np.float64) for d in used])))
    return FitResult(variance, lengthscale, noise, fitted_mean, -float(best.fun), n_obs)


def fit_fields(grid: Grid, fields: NDArray[np.floating], *, jitter: float = 1e-6, restarts: int = 2,
               rng: np.random.Generator | None = None) -> FitResult:
    """ML-II fit of σ², ℓ and the mean μ₀ to fully known fields ``[D, rows, cols]`` (or ``[D, N]``).

    Every cell of every field is one exact observation (``H = I``); ``jitter`` is the noise variance put on the
    diagonal only to keep ``K`` numerically positive definite. The fields count as independent draws of one
    prior, with one μ₀ (see :func:`fit_hyperparameters`).
    """
    f = np.asarray(fields, dtype=np.float64).reshape(len(fields), -1)
    if f.shape[1] != grid.n_cells:
        raise ValueError(f"gp fit: fields have {f.shape[1]} cells, the grid {grid.n_cells}")
    if not np.all(np.isfinite(f)):
        raise ValueError("gp fit: fields contain NaN or infinite values")
    cells = np.arange(grid.n_cells, dtype=np.intp)
    eye, noise = np.eye(grid.n_cells), np.full(grid.n_cells, jitter)
    spread = float(np.var(f)) if f.size else 1.0
    return fit_hyperparameters(grid, [Observations(cells, eye, row, noise) for row in f],
                               initial=(max(spread, 1e-3), 2.0 * grid.resolution_m, jitter), rng=rng,
                               restarts=restarts)
