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
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix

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

    def _blocks(self, union: NDArray[np.intp], mask: NDArray[np.bool_] | None) -> tuple[FloatArray, FloatArray]:
        """``(P[C, C], G = P[C, I] P[I, C])`` over the cells ``C = union`` and the mask's cells ``I``."""
        f = self.factor
        cols = np.arange(self.base.shape[0]) if mask is None else np.flatnonzero(mask)
        p_ci = self.base[np.ix_(union, cols)]                                    # P[C, I]
        p_cc = self.base[np.ix_(union, union)]                                   # P[C, C]
        if f.shape[0]:
            fc = f[:, union]
            p_ci = p_ci - fc.T @ f[:, cols]
            p_cc = p_cc - fc.T @ fc
        return p_cc, p_ci @ p_ci.T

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
        p_cc, g = self._blocks(union, mask)                                      # P[C, C], G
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

    def action_gains(self, images: ImageRows, actions: NDArray[np.integer], mask: NDArray[np.bool_] | None = None
                     ) -> FloatArray:
        """``[len(actions)]`` :meth:`gain` of the images of ``actions`` (indices into ``images``); equal to
        :meth:`gains` of their models up to rounding, and cheaper when they are many.

        Every image is a set of rows over shared *supports* (:class:`ImageRows`): the ≈ 100 candidate images in the
        open are ≈ 1 400 rows, but only ≈ 250 distinct supports (a cell, or a coarse block clipped by the footprint;
        320 rows and 63 supports at a corner). So ``Ŝ = Hs P[C, C] Hsᵀ`` and ``N̂ = Hs G Hsᵀ`` over the supports
        ``Hs`` in use, with ``G = P[C, I] P[I, C]`` as in :meth:`gains`, are formed once, and each image's ``S =
        Ŝ[r, r] + σ² I``, ``U_Iᵀ U_I = N̂[r, r]`` are gathered from them at its rows ``r``: no per-image ``h X hᵀ``
        products and no ``[images, k, k]`` gathers. Images with fewer rows than the longest are padded with rows
        decoupled from the rest (``σ²`` on the diagonal of ``S``, zero in ``U_Iᵀ U_I``), so one batch of ``m × m``
        systems serves all; ``tr(S⁻¹ U_Iᵀ U_I)`` is ``Σ S⁻¹ ∘ U_Iᵀ U_I`` (both symmetric)."""
        out = np.zeros(len(actions))
        rows, live, noise = images.rows(actions)                                  # [A, m], [A, m], [A]
        if not live.any():
            return out
        used, where = np.unique(rows[live], return_inverse=True)                  # supports in use
        local_rows = np.zeros(rows.shape, dtype=np.intp)
        local_rows[live] = where
        support_cells, support_weights = images.supports(used)                   # [U, q], [U, q]
        union, cell_local = np.unique(support_cells, return_inverse=True)         # C, and each entry's index in it
        cell_local = cell_local.reshape(support_cells.shape)
        p_cc, g = self._blocks(union, mask)                                      # P[C, C], G
        s_hat, n_hat = _supports_sandwich(cell_local, support_weights, len(union), p_cc, g)     # [U, U] each
        pairs = local_rows[:, :, None] * len(used) + local_rows[:, None, :]     # [A, m, m] flat (r_i, r_j)
        both = live[:, :, None] & live[:, None, :]
        m = rows.shape[1]
        s = np.where(both, s_hat.take(pairs), 0.0) + noise[:, None, None] * np.eye(m)
        num = np.where(both, n_hat.take(pairs), 0.0)
        out[:] = np.einsum("aij,aij->a", np.linalg.inv(s), num)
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


def _supports_sandwich(cells: NDArray[np.intp], weights: FloatArray, n: int, *xs: FloatArray) -> list[FloatArray]:
    """``[U, U]`` ``Hs X Hsᵀ`` of each symmetric ``X [n, n]`` in ``xs``, for supports ``u`` with entries at
    positions ``cells[u]`` and weights ``weights[u]`` (padding has weight 0); ``Hs`` as a sparse matrix, whose
    products cost ``O(U q n)`` where the dense ones would cost ``O(U n²)``."""
    u, q = cells.shape
    hs = csr_matrix((weights.ravel(), cells.ravel(), np.arange(0, u * q + 1, q)), shape=(u, n))
    left = hs @ np.hstack(xs)                                                    # [U, n · len(xs)]: Hs X
    return [np.asarray(hs @ left[:, i * n:(i + 1) * n].T) for i in range(len(xs))]  # Hs (Hs X)ᵀ = Hs X Hsᵀ


class ImageRows:
    """The images of a fixed action set (a planning lattice) as rows over shared *supports*.

    Row ``r`` of an image's ``h`` is a weighted set of cells, its support; images side by side share most of
    them (every cell at full resolution; a coarse block, whole or clipped the same way by the footprint, above
    it). This table gives each support an index the first time an action that uses it is asked for, and holds
    the supports' cells and weights as ``[S, q]`` arrays (``q`` the largest support, padding weight 0), for
    :meth:`PredictedCovariance.action_gains`. Filled lazily, so a 40 × 40 lattice costs nothing up front.
    """

    def __init__(self, model_of: Callable[[int], MeasurementModel], size: int) -> None:
        self._model_of = model_of
        self._table = np.zeros((size, 0), dtype=np.intp)                        # [size, m]: support ids, 0-padded
        self._lengths = np.full(size, -1, dtype=np.intp)                         # rows per action; -1: unregistered
        self._noise = np.zeros(size)
        self._index: dict[tuple[bytes, bytes], int] = {}
        self._cells: list[NDArray[np.intp]] = []
        self._weights: list[FloatArray] = []
        self._packed: tuple[NDArray[np.intp], FloatArray] | None = None

    def _register(self, action: int) -> None:
        model = self._model_of(action)
        m = model.n_measurements
        rows, cols = np.nonzero(model.h)                                         # row-major: by row, then cell
        cells, weights = model.cells[cols], model.h[rows, cols]
        bounds = np.searchsorted(rows, np.arange(m + 1))                         # row r: entries bounds[r]:bounds[r+1]
        cell_bytes, weight_bytes = cells.tobytes(), weights.tobytes()
        size, wsize = cells.itemsize, weights.itemsize
        ids = np.empty(m, dtype=np.intp)
        for r in range(m):
            lo, hi = int(bounds[r]), int(bounds[r + 1])
            key = (cell_bytes[lo * size:hi * size], weight_bytes[lo * wsize:hi * wsize])
            index = self._index.get(key)
            if index is None:
                index = self._index[key] = len(self._cells)
                self._cells.append(cells[lo:hi])
                self._weights.append(weights[lo:hi])
                self._packed = None
            ids[r] = index
        if m > self._table.shape[1]:
            self._table = np.pad(self._table, ((0, 0), (0, m - self._table.shape[1])))
        self._table[action, :m] = ids
        self._lengths[action] = m
        self._noise[action] = model.noise_variance

    def rows(self, actions: NDArray[np.integer]) -> tuple[NDArray[np.intp], NDArray[np.bool_], FloatArray]:
        """``(rows [A, m], live [A, m], noise [A])``: each action's support indices, zero-padded to the longest
        image (``live`` marks the real ones), and its measurement noise variance."""
        actions = np.asarray(actions, dtype=np.intp)
        lengths = self._lengths[actions]
        for a in actions[lengths < 0]:
            self._register(int(a))
        lengths = self._lengths[actions]
        m = int(lengths.max(initial=0))
        live = np.arange(m)[None, :] < lengths[:, None]
        return self._table[actions, :m], live, self._noise[actions]

    def supports(self, indices: NDArray[np.intp]) -> tuple[NDArray[np.intp], FloatArray]:
        """``(cells [U, q], weights [U, q])`` of the supports ``indices`` (padding: the support's first cell,
        weight 0)."""
        if self._packed is None:
            q = max(len(c) for c in self._cells)
            cells = np.empty((len(self._cells), q), dtype=np.intp)
            weights = np.zeros((len(self._cells), q))
            for i, (c, w) in enumerate(zip(self._cells, self._weights, strict=True)):
                cells[i, :len(c)], cells[i, len(c):] = c, c[0]
                weights[i, :len(w)] = w
            self._packed = cells, weights
        cells, weights = self._packed
        return cells[indices], weights[indices]
