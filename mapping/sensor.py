"""Downward-looking camera: footprint, altitude-dependent noise, measurement matrix ``H`` and noise ``R``.

For a camera at local position ``(x, y)`` and altitude ``h`` with field of view ``FoV``:

- footprint: the axis-aligned square of side ``s(h) = 2 h tan(FoV / 2)`` centred below the camera, clipped at the
  map border; it covers the cells whose centres lie inside it;
- noise: each measured value has variance ``σ²(h) = a (1 − exp(−b h))``; ``R = σ²(h) I``;
- resolution: up to ``coarse_altitude_m`` every covered cell is one measurement (a row of ``H`` with a single 1).
  Above it, the camera resolves only ``f × f`` blocks of cells (blocks aligned with the grid, ``f =
  coarse_factor``): each measurement is the mean of the covered cells of one block (a row of ``H`` with weights
  ``1/count``).

The simulated measurement goes through exactly the same ``H`` and ``R``: ``z = H x_true + σ(h) ε``,
``ε ~ N(0, I)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mapping.grid import FloatArray, Grid

# Footprint edges that fall exactly on a cell centre (e.g. 14 m over 4 m cells) must not flicker with rounding.
_EDGE_TOL_M = 1e-9


@dataclass(frozen=True)
class MeasurementModel:
    """``H`` and ``R`` of one image, restricted to the cells it touches.

    The dense measurement matrix is ``H[:, cells] = h`` (zero elsewhere) and ``R = noise_variance · I_m``.
    """

    cells: NDArray[np.intp]
    """``[k]`` sorted flat indices of the cells inside the footprint."""
    h: FloatArray
    """``[m, k]`` weights; each row sums to 1."""
    noise_variance: float
    """``σ²(h)`` of every measured value."""
    altitude_m: float

    @property
    def n_measurements(self) -> int:
        return int(self.h.shape[0])

    def dense(self, n_cells: int) -> FloatArray:
        """The full ``[m, N]`` measurement matrix."""
        full = np.zeros((self.n_measurements, n_cells))
        full[:, self.cells] = self.h
        return full

    def simulate(self, truth: FloatArray, rng: np.random.Generator | None) -> FloatArray:
        """A measurement ``[m]`` of the flat ground truth ``[N]``; noise-free when ``rng`` is ``None``."""
        z = self.h @ np.asarray(truth, dtype=np.float64)[self.cells]
        if rng is not None:
            z = z + math.sqrt(self.noise_variance) * rng.standard_normal(z.shape)
        return z


@dataclass(frozen=True)
class CameraModel:
    """A square downward camera with altitude-dependent noise and resolution."""

    fov_deg: float = 60.0
    """Full field of view of the square image, degrees."""
    noise_a: float = 0.05
    """``a`` in ``σ²(h) = a (1 − exp(−b h))``."""
    noise_b: float = 0.2
    """``b`` in ``σ²(h) = a (1 − exp(−b h))``, per metre."""
    coarse_altitude_m: float = 10.0
    """Above this altitude each measurement averages an ``f × f`` block of cells."""
    coarse_factor: int = 2
    """``f``: the block side, in cells, above ``coarse_altitude_m``."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.fov_deg) and 0.0 < self.fov_deg < 180.0):
            raise ValueError(f"sensor: fov_deg must be in (0, 180) degrees, got {self.fov_deg!r}")
        if not (math.isfinite(self.noise_a) and self.noise_a > 0):
            raise ValueError(f"sensor: noise_a must be positive, got {self.noise_a!r}")
        if not (math.isfinite(self.noise_b) and self.noise_b > 0):
            raise ValueError(f"sensor: noise_b must be positive, got {self.noise_b!r}")
        if not math.isfinite(self.coarse_altitude_m):
            raise ValueError(f"sensor: coarse_altitude_m must be finite, got {self.coarse_altitude_m!r}")
        if int(self.coarse_factor) != self.coarse_factor or self.coarse_factor < 1:
            raise ValueError(f"sensor: coarse_factor must be an integer ≥ 1, got {self.coarse_factor!r}")

    def footprint_side_m(self, altitude_m: float) -> float:
        """``s(h) = 2 h tan(FoV/2)``."""
        return 2.0 * altitude_m * math.tan(math.radians(self.fov_deg) / 2.0)

    def noise_variance(self, altitude_m: float) -> float:
        """``σ²(h) = a (1 − exp(−b h))``."""
        return self.noise_a * (1.0 - math.exp(-self.noise_b * altitude_m))

    def block_factor(self, altitude_m: float) -> int:
        """Cells per block side at this altitude (1 at full resolution)."""
        return self.coarse_factor if altitude_m > self.coarse_altitude_m else 1

    def footprint_cells(self, grid: Grid, x_m: float, y_m: float, altitude_m: float) -> tuple[
        NDArray[np.intp], NDArray[np.intp]
    ]:
        """Rows and columns ``([ky], [kx])`` of the cells whose centres lie inside the clipped footprint."""
        half = self.footprint_side_m(altitude_m) / 2.0 + _EDGE_TOL_M
        r = grid.resolution_m
        # Centre of column c is (c + 0.5) r: solve |(c + 0.5) r − x| ≤ half for integer c.
        c0 = max(0, math.ceil((x_m - half) / r - 0.5))
        c1 = min(grid.cols - 1, math.floor((x_m + half) / r - 0.5))
        r0 = max(0, math.ceil((y_m - half) / r - 0.5))
        r1 = min(grid.rows - 1, math.floor((y_m + half) / r - 0.5))
        return np.arange(r0, r1 + 1, dtype=np.intp), np.arange(c0, c1 + 1, dtype=np.intp)

    def measurement_model(self, grid: Grid, x_m: float, y_m: float, altitude_m: float) -> MeasurementModel:
        """``H`` (restricted to the touched cells) and ``R`` for an image taken at ``(x, y, altitude)``."""
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            raise ValueError(f"sensor: altitude must be a positive number of metres, got {altitude_m!r}")
        rows, cols = self.footprint_cells(grid, x_m, y_m, altitude_m)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        cells = grid.flat_index(rr.ravel(), cc.ravel())
        f = self.block_factor(altitude_m)
        if f == 1:
            h = np.eye(len(cells))
        else:
            block_id = (rr.ravel() // f) * (grid.cols // f + 1) + (cc.ravel() // f)
            blocks, inverse, counts = np.unique(block_id, return_inverse=True, return_counts=True)
            h = np.zeros((len(blocks), len(cells)))
            h[inverse, np.arange(len(cells))] = 1.0 / counts[inverse]
        return MeasurementModel(cells, h, self.noise_variance(altitude_m), float(altitude_m))
