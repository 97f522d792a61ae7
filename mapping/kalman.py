"""Kalman-filter map: Gaussian belief over the grid, fused one image at a time (no motion model).

With ``H`` non-zero only on the touched cells ``c`` (``H[:, c] = h``) and ``R = σ² I``:

    U  = P[:, c] hᵀ                 [N, m]   (= P Hᵀ, only the touched columns are read)
    S  = h U[c] + σ² I = L Lᵀ       [m, m]   (innovation covariance and its Cholesky factor)
    W  = L⁻¹ Uᵀ                     [m, N]
    P⁺ = P − Wᵀ W                    (= P − P Hᵀ S⁻¹ H P)
    μ⁺ = μ + Wᵀ L⁻¹ (z − h μ[c])     (= μ + K (z − H μ))

Numerical form: the *Cholesky-factored symmetric* update. ``Wᵀ W`` is computed as a symmetric rank-m product
(BLAS ``syrk``), so ``P⁺`` is exactly symmetric whenever ``P`` is, and the subtracted term is PSD by
construction; the innovation is never inverted explicitly. The Joseph form would cost O(N³) per update for a
dense ``P``; this costs O(N² m). The covariance does not depend on ``z``, so planners call
:func:`predict_covariance` (or the cheaper :func:`trace_reduction`) without a measurement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg.lapack
from numpy.typing import NDArray

from mapping.gp import GPParams, prior_covariance
from mapping.grid import FloatArray, Grid
from mapping.sensor import MeasurementModel

_potrf = scipy.linalg.lapack.dpotrf
_trtrs = scipy.linalg.lapack.dtrtrs


def _frozen(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Belief:
    """Gaussian map belief ``N(mean, cov)``; its arrays are read-only so nobody can edit a shared state."""

    mean: FloatArray
    """``[N]`` posterior mean in flat index order."""
    cov: FloatArray
    """``[N, N]`` dense posterior covariance."""

    @classmethod
    def prior(cls, grid: Grid, params: GPParams) -> Belief:
        """The GP prior ``N(μ₀ 1, K)``."""
        return cls(_frozen(np.full(grid.n_cells, params.mean)), _frozen(prior_covariance(grid, params)))

    @classmethod
    def of(cls, mean: NDArray[np.floating], cov: NDArray[np.floating]) -> Belief:
        """A belief from arrays (copied and frozen)."""
        m = np.array(mean, dtype=np.float64)
        p = np.array(cov, dtype=np.float64)
        if m.ndim != 1 or p.shape != (m.size, m.size):
            raise ValueError(f"belief: need mean [N] and cov [N, N], got {m.shape} and {p.shape}")
        return cls(_frozen(m), _frozen(p))

    @property
    def variance(self) -> FloatArray:
        """``[N]`` per-cell variance ``diag(P)``."""
        return np.diagonal(self.cov)


def gain_factor(u: FloatArray, model: MeasurementModel) -> tuple[FloatArray, FloatArray]:
    """``(W [m, N], L [m, m])`` from the cross-covariance ``U = P Hᵀ [N, m]`` of the update above.

    Public so that a caller holding ``P`` in another form (e.g. a low-rank ``P₀ − FᵀF`` during look-ahead) can
    form its own ``U`` and share the rest.
    """
    # LAPACK directly: at 15×15 the wrappers' argument checking costs more than the arithmetic.
    s = model.h @ u[model.cells]
    s.flat[:: s.shape[0] + 1] += model.noise_variance
    chol, info = _potrf(s, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"kalman: innovation covariance is not positive definite (potrf info {info})")
    w, info = _trtrs(chol, u.T, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"kalman: triangular solve failed (trtrs info {info})")
    return w, chol


def _gain_factor(cov: FloatArray, model: MeasurementModel) -> tuple[FloatArray, FloatArray]:
    """``(W, L)`` for a dense covariance: only the footprint's columns of ``P`` are read."""
    return gain_factor(cov[:, model.cells] @ model.h.T, model)


def _downdate(cov: FloatArray, w: FloatArray) -> FloatArray:
    """``P − Wᵀ W`` as a new array: ``Wᵀ W`` by ``syrk`` (exactly symmetric), subtracted in place into it, so
    only one N×N array is allocated."""
    out = w.T @ w
    np.subtract(cov, out, out=out)
    return out


def predict_covariance(cov: FloatArray, model: MeasurementModel) -> FloatArray:
    """``P⁺ = P − P Hᵀ (H P Hᵀ + R)⁻¹ H P`` as a new read-only array (``P`` untouched)."""
    if model.n_measurements == 0:
        return cov
    w, _ = _gain_factor(cov, model)
    return _frozen(_downdate(cov, w))


def trace_reduction(cov: FloatArray, model: MeasurementModel, mask: NDArray[np.bool_] | None = None) -> float:
    """``Tr(P) − Tr(P⁺)`` over the cells in ``mask`` (all cells when ``None``), in O(N·m·k) without forming P⁺.

    ``diag(Wᵀ W)_i = Σ_j W_ji²``, so the reduction is the squared norm of W's columns in the mask.
    """
    if model.n_measurements == 0:
        return 0.0
    w, _ = _gain_factor(cov, model)
    if mask is not None:
        w = w[:, mask]
    return float(np.einsum("ij,ij->", w, w))


def update(belief: Belief, model: MeasurementModel, z: NDArray[np.floating]) -> Belief:
    """Fuse one image's values ``z [m]`` taken through ``model``; returns a new belief."""
    z = np.asarray(z, dtype=np.float64)
    if z.shape != (model.n_measurements,):
        raise ValueError(f"kalman: measurement has shape {z.shape}, the model expects ({model.n_measurements},)")
    if not np.all(np.isfinite(z)):
        raise ValueError("kalman: measurement contains NaN or infinite values")
    if model.n_measurements == 0:
        return belief
    w, chol = _gain_factor(belief.cov, model)
    innovation = z - model.h @ belief.mean[model.cells]
    white, _ = _trtrs(chol, innovation, lower=1)
    return Belief(_frozen(belief.mean + w.T @ white), _frozen(_downdate(belief.cov, w)))

