"""Covariances predicted along a planned path, kept in low-rank form.

Planners look ahead a few measurements from the current covariance ``P₀`` without fusing data (the
covariance does not depend on the measured values). After measurements through models ``1 … j`` the
predicted covariance is

    P_j = P₀ − Σ_{i ≤ j} W_iᵀ W_i = P₀ − Fᵀ F,      F = [W_1; …; W_j]   [M, N],  M = Σ m_i

with ``W_i = L_i⁻¹ U_iᵀ`` the whitened gain of step ``i`` (:mod:`mapping.kalman`): ``U_i = P_{i−1}[:, c] hᵀ``,
``L_i L_iᵀ = h U_i[c] + σ² I``. Only the touched columns of ``P_{i−1}`` are ever needed,

    P_{i−1}[:, c] hᵀ = P₀[:, c] hᵀ − Fᵀ (F[:, c] hᵀ)         O(N k m + N M m)

so a step costs O(N m (k + M)) instead of the O(N² m) of forming ``P_i``, and nothing of size ``N × N`` is
allocated. The ROI trace reduction of a step is ``Σ_{i ∈ ROI} Σ_r W_ri²`` as in
:func:`mapping.trace_reduction`. At 15 × 15 cells this is several times faster than chaining
:func:`mapping.predict_covariance`; :meth:`PredictedCovariance.dense` gives the full matrix when one is needed.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from mapping import MeasurementModel
from mapping.grid import FloatArray
from mapping.kalman import gain_factor


class PredictedCovariance:
    """``P = P₀ − Fᵀ F``: a read-only base covariance and the stacked gains of the predicted measurements."""

    __slots__ = ("base", "factor", "_variance")

    def __init__(self, base: FloatArray, factor: FloatArray | None = None) -> None:
        self.base = base
        """``[N, N]`` covariance the prediction starts from (never written)."""
        self.factor = np.empty((0, base.shape[0])) if factor is None else factor
        """``[M, N]`` stacked whitened gains ``F``."""
        self._variance: FloatArray | None = None

    @property
    def n_predicted(self) -> int:
        """Rows of ``F`` (predicted scalar measurements so far)."""
        return int(self.factor.shape[0])

    @property
    def variance(self) -> FloatArray:
        """``[N]`` ``diag(P) = diag(P₀) − Σ_r F_r²``."""
        if self._variance is None:
            self._variance = np.diagonal(self.base) - np.einsum("ij,ij->j", self.factor, self.factor)
        return self._variance

    def dense(self) -> FloatArray:
        """``[N, N]`` ``P₀ − Fᵀ F`` as a new array."""
        return self.base - self.factor.T @ self.factor

    def gain_factor(self, model: MeasurementModel) -> FloatArray:
        """``W [m, N]`` of one more measurement through ``model``."""
        c, h = model.cells, model.h
        # P₀ is symmetric: its rows c are contiguous where the columns c are a strided gather (N cache lines
        # per column; at 40 × 40 cells that gather was most of this function's time).
        u = (h @ self.base[c]).T
        if self.factor.shape[0]:
            u -= self.factor.T @ (self.factor[:, c] @ h.T)
        w, _ = gain_factor(u, model)
        return w

    def gain(self, model: MeasurementModel, mask: NDArray[np.bool_] | None = None) -> float:
        """``Tr_mask(P) − Tr_mask(P⁺)`` of one more measurement (whole map when ``mask`` is ``None``)."""
        if model.n_measurements == 0:
            return 0.0
        w = self.gain_factor(model)
        if mask is not None:
            w = w[:, mask]
        return float(np.einsum("ij,ij->", w, w))

    def gains(self, models: Sequence[MeasurementModel], mask: NDArray[np.bool_] | None = None) -> FloatArray:
        """``[len(models)]`` :meth:`gain` of each model, computed together. Equal to :meth:`gain` up to rounding.

        With ``U = P[:, c] hᵀ`` and ``S = h P[c, c] hᵀ + σ² I`` an image's gain over the mask ``I`` is
        ``tr(S⁻¹ U_Iᵀ U_I)``, and ``U_Iᵀ U_I = h G[c, c] hᵀ`` with ``G = P[C, I] P[I, C]`` over the union ``C`` of
        the images' cells. Candidates near the vehicle share most of their cells, so ``C`` is small (≈ 200 cells
        for the lattice within an 11 m radius, whatever the map size) and the whole batch costs one
        ``|C| × |I| × |C|`` product plus ``m × m`` systems; no ``[images, m, N]`` block of ``P`` is gathered (what
        made this cost one greedy step at 40 × 40 cells). The systems are solved in batches by footprint shape
        ``(m, k)``."""
        out = np.zeros(len(models))
        groups: dict[tuple[int, int], list[int]] = defaultdict(list)
        for i, model in enumerate(models):
            if model.n_measurements:
                groups[model.h.shape].append(i)
        if not groups:
            return out
        union = np.unique(np.concatenate([models[i].cells for index in groups.values() for i in index]))
        local = np.full(self.base.shape[0], -1, dtype=np.intp)
        local[union] = np.arange(len(union))
        f = self.factor
        cols = np.arange(self.base.shape[0]) if mask is None else np.flatnonzero(mask)
        p_ci = self.base[np.ix_(union, cols)]                                    # P[C, I]
        p_cc = self.base[np.ix_(union, union)]                                   # P[C, C]
        if f.shape[0]:
            fc = f[:, union]
            p_ci = p_ci - fc.T @ f[:, cols]
            p_cc = p_cc - fc.T @ fc
        g = p_ci @ p_ci.T                                                        # G = P[C, I] P[I, C]
        for index in groups.values():
            cells = local[np.stack([models[i].cells for i in index])]            # [A, k] positions in C
            h = np.stack([models[i].h for i in index])                           # [A, m, k]
            noise = np.array([models[i].noise_variance for i in index])          # [A]
            ht = h.transpose(0, 2, 1)
            pairs = cells[:, :, None] * len(union) + cells[:, None, :]           # [A, k, k] flat (c_i, c_j) in C × C
            s = h @ p_cc.take(pairs) @ ht                                        # [A, m, m] = h P[c, c] hᵀ
            s += noise[:, None, None] * np.eye(s.shape[1])
            num = h @ g.take(pairs) @ ht                                         # [A, m, m] = U_Iᵀ U_I
            out[index] = np.trace(np.linalg.solve(s, num), axis1=1, axis2=2)
        return out

    def after(self, model: MeasurementModel, mask: NDArray[np.bool_] | None = None) -> tuple[
        PredictedCovariance, float
    ]:
        """The prediction after one more measurement, and that measurement's trace reduction over ``mask``."""
        if model.n_measurements == 0:
            return self, 0.0
        w = self.gain_factor(model)
        wm = w if mask is None else w[:, mask]
        return PredictedCovariance(self.base, np.vstack([self.factor, w])), float(np.einsum("ij,ij->", wm, wm))
