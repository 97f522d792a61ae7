"""Network inputs: a search node (or a planning state) as image planes (paper §IV-E, DESIGN §5).

A :class:`Snapshot` is what one step contributes: covariance ``P [N, N]`` (as a
:class:`~planning.prediction.PredictedCovariance`, ``P₀ − FᵀF``: inside the tree only low-rank factors are added,
and the spatial planes read only ``diag P``), position ``[3]`` m, remaining budget ``b`` s. The encoder sees the
current snapshot and the :data:`~planning.problem.HISTORY_DEPTH` previous ones (newest first; a missing one
repeats the oldest present, so a mission's first step shows "no change"), the belief mean ``μ`` and the planning
ROI (fixed from the root's belief for a whole search: only the covariance evolves inside the tree), and the
valid-action mask ``[A]``. ``L`` altitude levels, ``N = rows · cols`` cells, ``B`` the mission budget, ``σ²`` the
configured prior variance, ``c(p, a)`` the cost of measuring at ``a`` next.

``spatial`` — ``[7 + 2L + 4·2, rows, cols]`` (19 planes for two levels); any map size, or an ``h × w`` window of
it around the current position (``FeatureEncoder(window=...)``: the same planes, cut):

====================  ==============================================================================
planes                content
====================  ==============================================================================
1                     ROI-masked variance ``P_ii / σ²`` (0 outside the ROI)
1                     mean ``μ_i``
1                     ROI mask
L                     cost to reach each cell at each level, ``c(p, a) / c(radius)``, clipped to ``[0, 4]``
L                     valid-action mask at each level
1                     position: ``exp(−d² / 2r²)`` of the horizontal distance to each cell centre (``r`` = cell)
1                     altitude normalised to the lattice's altitude range (constant plane)
1                     budget ``b / B`` (constant plane)
4 per history step    ROI-masked variance (current ROI), position, altitude, budget of that step
1                     reach-weighted ROI variance ``P_ii / σ² · exp(−min_l c(p, a_{l,i}) / 2 c(radius))``
====================  ==============================================================================

``summary`` (a fixed ``h × w`` window on any map: :attr:`Architecture.summary`) appends five planes:

====================  ==============================================================================
planes                content
====================  ==============================================================================
1                     on the map: 1 for window cells on the map, 0 for the padding of a smaller map
1                     coarse ROI variance: ``P_ii / σ²`` over the ROI of the *whole* map, averaged onto an
                      ``h × w`` grid (a map no larger than the window: the window's own plane)
1                     the window's footprint on that coarse grid
1                     the coarse grid's scale, ``log₂`` of map cells per coarse cell (0: no pooling)
1                     remaining budget ``b / 600 s`` (seconds, not the mission's fraction)
====================  ==============================================================================

``prior`` (:attr:`Architecture.prior_planes`) appends ``L + 1`` constant planes, after the summary planes if any:

====================  ==============================================================================
planes                content
====================  ==============================================================================
L                     noise share of a single-cell image at each level, ``σ_n²(h_l) / (σ_n²(h_l) + σ²)``
1                     length scale, ``log₂(ℓ / cell) / 4``
====================  ==============================================================================

The reach-weighted plane is beyond the paper's inputs: it is the product of two planes the network already has, given
because a small CNN approximates products poorly and this one is what the value needs most, "how much
uncertainty is how far from me" (without it the trained planner hopped in place once its surroundings were
measured: docs/alphazero.md).

``covariance`` — the paper's planes, ``[5 + L + 5·2, N, N]`` (17 planes for two levels); one map size only:

====================  ==============================================================================
planes                content
====================  ==============================================================================
1                     ROI-restricted covariance (rows and columns outside the ROI zeroed), min-max
1                     budget ``b / B``
3                     position ``(x, y, z)`` normalised to the action-space bounds (constant planes)
L                     costs ``C_l[i, :] = c(p, a_{l·N+i})``, min-max normalised
5 per history step    ROI-restricted covariance (current ROI), budget, position of that step
====================  ==============================================================================

The history's ROI is the current one, so the difference between current and past variance planes is the
information gained *where it matters now*. Encoders never write into the arrays they are given.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from mapping.grid import FloatArray
from planning.alphazero.spec import Architecture, Encoding
from planning.prediction import PredictedCovariance
from planning.problem import HISTORY_DEPTH, BoolArray, IntArray, PlanningProblem, PlanningState

T = TypeVar("T")

_COST_CLIP = 4.0
_SPLAT_CACHE = 1024
"""Position planes an encoder keeps (≈ 2 MB at 15 × 15 planes); cleared when full."""
_COST_PLANE_CACHE = 256
"""Cost planes an encoder keeps (≈ 1.4 MB at 15 × 15 planes and two levels); cleared when full."""
SUMMARY_PLANES = 5
"""Planes a ``summary`` encoder adds (see the module docstring)."""
BUDGET_REFERENCE_S = 600.0
"""The ``summary`` budget plane is ``b / BUDGET_REFERENCE_S``."""


@dataclass(frozen=True)
class Snapshot:
    """One step as the encoder sees it."""

    cov: PredictedCovariance
    """``[N, N]`` covariance ``P₀ − FᵀF`` (never written; a state's own belief has ``F`` empty)."""
    position_m: FloatArray
    """``[3]`` vehicle position, m."""
    budget_s: float
    """Remaining budget, s."""


def in_channels(encoding: Encoding, levels: int, summary: bool = False, prior: bool = False) -> int:
    """Number of input planes of an encoding for ``levels`` altitude levels (``summary``: with the coarse
    whole-map planes; ``prior``: with the ``L + 1`` prior planes)."""
    if encoding == "spatial":
        return (7 + 2 * levels + 4 * HISTORY_DEPTH + (SUMMARY_PLANES if summary else 0)
                + (levels + 1 if prior else 0))
    return 5 + levels + 5 * HISTORY_DEPTH


def budget_channel(encoding: Encoding, levels: int, summary: bool = False) -> int:
    """Index of the plane a ``value_per_budget`` head scales the value by (constant over the plane): the
    current budget ``b / B``, or with ``summary`` planes ``b / 600 s`` (so that one network's values scale
    with the seconds left whatever the mission's budget)."""
    if summary:
        return in_channels(encoding, levels, summary) - 1  # the prior planes, if any, come after it
    return 5 + 2 * levels if encoding == "spatial" else 1


def state_snapshots(problem: PlanningProblem, state: PlanningState) -> list[Snapshot]:
    """``[current, previous, ...]`` of a planning state.

    A state keeps past beliefs and positions but not past budgets; each is reconstructed as the later budget
    plus the flight cost of the move in between (the planning time spent then is not known here).
    """
    out = [Snapshot(PredictedCovariance(state.belief.cov), np.asarray(state.position_m, dtype=np.float64),
                    state.budget_s)]
    for belief, position in state.history:
        later = out[-1]
        p = np.asarray(position, dtype=np.float64)
        budget = later.budget_s + float(problem.cost_s(p, later.position_m[None, :])[0])
        out.append(Snapshot(PredictedCovariance(belief.cov), p, budget))
    return out


def reach_cells(problem: PlanningProblem) -> int:
    """Cells a valid move can reach to each side of the vehicle's cell: ``⌊radius / resolution + ½⌋`` (the
    vehicle may be anywhere inside its cell; a reachable cell's centre is within ``radius``)."""
    return int(math.floor(problem.config.radius_m / problem.grid.resolution_m + 0.5))


def _pooling(n: int, k: int) -> FloatArray:
    """``[k, n]`` row-stochastic matrix: coarse cell ``i`` averages map cells ``⌊i n / k⌋ … ⌊(i + 1) n / k⌋ − 1``
    (``n > k``); ``n ≤ k``: the first ``n`` coarse cells are the map's, the rest padding (zero rows)."""
    m = np.zeros((k, n))
    if n <= k:
        m[np.arange(n), np.arange(n)] = 1.0
        return m
    for i in range(k):
        lo, hi = (i * n) // k, max(((i + 1) * n) // k, (i * n) // k + 1)
        m[i, lo:hi] = 1.0 / (hi - lo)
    return m


def _min_max(a: NDArray[np.floating]) -> NDArray[np.floating]:
    lo, hi = float(a.min()), float(a.max())
    return (a - lo) / (hi - lo) if hi > lo else np.zeros_like(a)


def encoder_for(problem: PlanningProblem, architecture: Architecture, window: int = 0) -> FeatureEncoder:
    """The encoder a network of ``architecture`` is trained and run with on ``problem``: its own window
    (``architecture.window``; ``window`` > 0 overrides it), or the whole map."""
    side = window or architecture.window
    return FeatureEncoder(problem, architecture.encoding, (side, side) if side else None, architecture.summary,
                          architecture.prior_planes)


def noise_shares(problem: PlanningProblem) -> FloatArray:
    """``[L]``: the noise share ``σ_n²(h_l) / (σ_n²(h_l) + σ²)`` of a single-cell image at each lattice level
    under the problem's prior variance ``σ²``."""
    c = problem.config
    noise = np.array([c.camera.noise_variance(h) for h in c.altitudes_m])
    return noise / (noise + c.gp.variance)


def _kept(cache: dict[Any, T], key: Any, limit: int, make: Callable[[], T]) -> T:
    """``cache[key]``, made by ``make()`` the first time; the cache is emptied when it holds ``limit``."""
    value = cache.get(key)
    if value is None:
        if len(cache) >= limit:
            cache.clear()
        value = cache[key] = make()
    return value


def prior_planes(problem: PlanningProblem) -> FloatArray:
    """``[L + 1]``: :func:`noise_shares`, then ``log₂(ℓ / cell) / 4`` (the constant ``prior`` planes: module
    docstring)."""
    c = problem.config
    return np.append(noise_shares(problem), math.log2(c.gp.lengthscale_m / c.grid.resolution_m) / 4.0)


class FeatureEncoder:
    """Turns snapshots into ``float32 [channels, H, W]`` planes for one problem and encoding.

    ``window = (h, w)`` (``spatial`` only): the planes cover the ``h × w`` cells around the current position
    instead of the whole map (:meth:`window_origin`), so one network evaluation costs the same on any map
    size; ``None``, or a window at least the map's size, is the whole map.
    """

    def __init__(self, problem: PlanningProblem, encoding: Encoding, window: tuple[int, int] | None = None,
                 summary: bool = False, prior: bool = False) -> None:
        self.problem = problem
        self.encoding: Encoding = encoding
        self.levels = len(problem.config.altitudes_m)
        self.summary = summary
        self.prior = prior
        self.channels = in_channels(encoding, self.levels, summary, prior)
        if prior and encoding != "spatial":
            raise ValueError(f"features: prior planes need the 'spatial' encoding, not {encoding!r}")
        self.prior_values = prior_planes(problem) if prior else np.zeros(0)
        """``[L + 1]`` the values of the constant prior planes (module docstring); empty without them."""
        grid = problem.grid
        n = grid.n_cells
        if window is not None and encoding != "spatial":
            raise ValueError(f"features: a window needs the 'spatial' encoding, not {encoding!r}")
        if summary and window is None:
            raise ValueError("features: 'summary' planes need a window")
        if window is None:
            h, w = grid.rows, grid.cols
        elif summary:  # fixed: a smaller map is padded into it
            h, w = window
        else:
            h, w = min(window[0], grid.rows), min(window[1], grid.cols)
        reach = reach_cells(problem)
        if min(h, w) < 2 * reach + 1:
            raise ValueError(f"features: a window of {h}×{w} cells cannot hold every valid action; a move of "
                             f"{problem.config.radius_m:g} m reaches {reach} cells of {grid.resolution_m:g} m to "
                             f"each side, so it needs at least {2 * reach + 1} cells a side")
        self.window: tuple[int, int] = (h, w)
        """``(h, w)`` cells the ``spatial`` planes cover (the whole map: ``(rows, cols)``)."""
        self.whole_map = (h, w) == (grid.rows, grid.cols)
        self.padded = grid.rows < h or grid.cols < w
        """The map is smaller than the window in one direction at least: its planes sit in the window's first
        rows and columns, the rest is zero."""
        self.shape: tuple[int, int, int] = (self.channels, h, w) if encoding == "spatial" else (self.channels, n, n)
        self.n_outputs = self.levels * h * w if encoding == "spatial" else problem.lattice.size
        """Policy logits of a network for this encoder (``spatial``: one per level and window cell)."""
        if summary:
            self._pool_rows, self._pool_cols = _pooling(grid.rows, h), _pooling(grid.cols, w)
            scale = math.sqrt(max(grid.rows / h, 1.0) * max(grid.cols / w, 1.0))
            self._coarse_scale = math.log2(scale)
        self._variance_scale = problem.config.gp.variance
        self._cost_scale = float(problem.flight.cost_s(problem.config.radius_m)) + 1e-9
        lo, hi = problem.bounds_m
        self._lo, self._span = lo, np.where(hi > lo, hi - lo, 1.0)
        self._budget = problem.config.budget_s
        self._centres = grid.centres_m
        self._splat_scale = 1.0 / (2.0 * grid.resolution_m ** 2)
        self._cells: dict[tuple[int, int], IntArray] = {}
        self._splats: dict[tuple[bytes, tuple[int, int]], FloatArray] = {}
        self._costs: dict[tuple[bytes, tuple[int, int]], tuple[FloatArray, FloatArray]] = {}

    def window_origin(self, position_m: FloatArray) -> tuple[int, int]:
        """``(row, col)`` of the window's first cell: centred on the cell under ``position_m``, moved inside
        the map at its edges. Every lattice point within ``radius_m`` of ``position_m`` lies in it."""
        grid = self.problem.grid
        h, w = self.window
        row = min(int(position_m[1] // grid.resolution_m), grid.rows - 1)
        col = min(int(position_m[0] // grid.resolution_m), grid.cols - 1)
        return (max(min(max(row - (h - 1) // 2, 0), grid.rows - h), 0),
                max(min(max(col - (w - 1) // 2, 0), grid.cols - w), 0))

    def window_cells(self, position_m: FloatArray) -> IntArray:
        """``[h · w]`` flat map indices of the window's cells, row-major (:meth:`window_origin`); a padded
        window's cells off the map hold index 0 (:attr:`on_map` tells them apart)."""
        origin = self.window_origin(position_m)
        cells = self._cells.get(origin)
        if cells is None:
            h, w = self.window
            grid = self.problem.grid
            rows = np.minimum(origin[0] + np.arange(h), grid.rows - 1)[:, None]
            cols = np.minimum(origin[1] + np.arange(w), grid.cols - 1)[None, :]
            cells = grid.flat_index(rows, cols).ravel()
            if self.padded:
                cells = np.where(self.on_map, cells, 0)
            self._cells[origin] = cells
        return cells

    @functools.cached_property
    def on_map(self) -> BoolArray:
        """``[h · w]``: which window cells lie on the map (all but a padded window's)."""
        h, w = self.window
        grid = self.problem.grid
        return ((np.arange(h) < grid.rows)[:, None] & (np.arange(w) < grid.cols)[None, :]).ravel()

    def logit_index(self, position_m: FloatArray, actions: IntArray) -> IntArray:
        """``[K]`` where each lattice action's logit is in the network's output for planes encoded at
        ``position_m``: ``a = level · N + cell`` → ``level · h w + (row − row₀) w + (col − col₀)``."""
        if self.whole_map or self.encoding != "spatial":
            return actions
        grid = self.problem.grid
        h, w = self.window
        r0, c0 = self.window_origin(position_m)
        level, cell = np.divmod(actions, grid.n_cells)
        row, col = np.divmod(cell, grid.cols)
        if np.any((row < r0) | (row >= r0 + h) | (col < c0) | (col >= c0 + w)):
            raise AssertionError("features: a valid action lies outside the window")  # excluded by __init__
        return level * (h * w) + (row - r0) * w + (col - c0)

    def encode_state(self, state: PlanningState, out: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
        """The planes of a planning state (its own ROI and valid actions)."""
        p = self.problem
        return self.encode(state.belief.mean, p.roi(state.belief), state_snapshots(p, state),
                           p.valid_mask(state.position_m, state.budget_s), out)

    def encode(self, mean: FloatArray, roi: BoolArray, snapshots: Sequence[Snapshot], valid: BoolArray,
               out: NDArray[np.float32] | None = None, cost_s: FloatArray | None = None) -> NDArray[np.float32]:
        """Planes ``[channels, H, W]`` from ``[current, previous, ...]`` snapshots (see the module docstring).

        ``cost_s [A]``: the cost of every lattice action from the current position, when the caller has it."""
        if out is None:
            out = np.empty(self.shape, dtype=np.float32)
        history = [snapshots[min(k, len(snapshots) - 1)] for k in range(1, HISTORY_DEPTH + 1)]
        if self.encoding == "spatial":
            self._spatial(mean, roi, snapshots[0], history, valid, out, cost_s)
        else:
            self._covariance(roi, snapshots[0], history, out, cost_s)
        return out

    def _altitude(self, s: Snapshot) -> float:
        return float((s.position_m[2] - self._lo[2]) / self._span[2])

    def _splat(self, s: Snapshot, cells: IntArray | slice, origin: tuple[int, int]) -> FloatArray:
        """The position plane of ``s`` over ``cells`` (the window at ``origin``), computed once per position and
        window: a search encodes the same few positions (the path's) over and over."""
        def make() -> FloatArray:
            d2 = ((self._centres[cells] - s.position_m[:2]) ** 2).sum(axis=1)
            return np.exp(-d2 * self._splat_scale)

        return _kept(self._splats, (s.position_m[:2].tobytes(), origin), _SPLAT_CACHE, make)

    def _cost_planes(self, now: Snapshot, cost_s: FloatArray | None, cells: IntArray | slice,
                     origin: tuple[int, int]) -> tuple[FloatArray, FloatArray]:
        """``(min(c / c_r, clip) [L, cells], exp(−c_min / (2 c_r)) [cells])``: the cost planes and the reach
        weight of the position of ``now`` (costs ``c`` scaled by the cost of a move of ``radius_m``), computed
        once per position and window like :meth:`_splat`."""
        def make() -> tuple[FloatArray, FloatArray]:
            cost = self._cost(now, cost_s).reshape(self.levels, -1)[:, cells] / self._cost_scale
            return np.minimum(cost, _COST_CLIP), np.exp(-0.5 * cost.min(axis=0))

        return _kept(self._costs, (now.position_m.tobytes(), origin), _COST_PLANE_CACHE, make)

    def _cost(self, now: Snapshot, cost_s: FloatArray | None) -> FloatArray:
        return self.problem.cost_s(now.position_m, self.problem.lattice.positions) if cost_s is None else cost_s

    def _spatial(self, mean: FloatArray, roi: BoolArray, now: Snapshot, history: list[Snapshot],
                 valid: BoolArray, out: NDArray[np.float32], cost_s: FloatArray | None) -> None:
        L = self.levels
        origin = (0, 0) if self.whole_map else self.window_origin(now.position_m)
        cells: IntArray | slice = slice(None) if self.whole_map else self.window_cells(now.position_m)
        on_map = self.on_map if self.padded else None
        flat = out.reshape(self.channels, -1)
        roi_here = roi[cells] if on_map is None else roi[cells] & on_map
        roi_variance = np.where(roi_here, now.cov.variance[cells], 0.0) / self._variance_scale
        flat[0] = roi_variance
        flat[1] = mean[cells] if on_map is None else np.where(on_map, mean[cells], 0.0)
        flat[2] = roi_here
        clipped, nearness = self._cost_planes(now, cost_s, cells, origin)
        flat[3:3 + L] = clipped
        reach = 7 + 2 * L + 4 * HISTORY_DEPTH - 1
        flat[reach] = roi_variance * nearness
        flat[3 + L:3 + 2 * L] = valid.reshape(L, -1)[:, cells]
        c = 3 + 2 * L
        for step, s in enumerate((now, *history)):
            if step > 0:
                flat[c] = np.where(roi_here, s.cov.variance[cells], 0.0) / self._variance_scale
                c += 1
            flat[c] = self._splat(s, cells, origin)
            flat[c + 1] = self._altitude(s)
            flat[c + 2] = s.budget_s / self._budget
            c += 3
        if on_map is not None:
            flat[3:reach + 1] *= on_map
        if self.summary:
            self._summary(roi, now, flat[reach + 1:reach + 1 + SUMMARY_PLANES], on_map)
        if self.prior:
            flat[self.channels - L - 1:] = self.prior_values[:, None]

    def _summary(self, roi: BoolArray, now: Snapshot, flat: NDArray[np.float32], on_map: BoolArray | None) -> None:
        """The five ``summary`` planes (module docstring) into ``flat [5, h · w]``."""
        grid = self.problem.grid
        h, w = self.window
        flat[0] = 1.0 if on_map is None else on_map
        variance = np.where(roi, now.cov.variance, 0.0).reshape(grid.rows, grid.cols) / self._variance_scale
        flat[1] = (self._pool_rows @ variance @ self._pool_cols.T).ravel()
        r0, c0 = self.window_origin(now.position_m)
        rows = self._pool_rows[:, r0:r0 + h].sum(axis=1) > 0
        cols = self._pool_cols[:, c0:c0 + w].sum(axis=1) > 0
        flat[2] = (rows[:, None] & cols[None, :]).ravel()
        flat[3] = self._coarse_scale
        flat[4] = now.budget_s / BUDGET_REFERENCE_S

    def _covariance(self, roi: BoolArray, now: Snapshot, history: list[Snapshot],
                    out: NDArray[np.float32], cost_s: FloatArray | None) -> None:
        L, n = self.levels, self.problem.grid.n_cells
        outside = ~roi
        c = 0
        for step, s in enumerate((now, *history)):
            restricted = s.cov.dense() if s.cov.n_predicted else np.array(s.cov.base)
            restricted[outside, :] = 0.0
            restricted[:, outside] = 0.0
            out[c] = _min_max(restricted)
            out[c + 1] = s.budget_s / self._budget
            out[c + 2:c + 5] = ((s.position_m - self._lo) / self._span)[:, None, None]
            c += 5
            if step == 0:
                cost = self._cost(now, cost_s).reshape(L, n)
                out[c:c + L] = _min_max(cost)[:, :, None]
                c += L
