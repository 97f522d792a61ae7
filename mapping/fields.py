"""Scalar ground-truth fields: Gaussian random fields and real rasters resampled to the grid.

Random fields by spectral synthesis: white noise ``w ~ N(0, 1)`` on the grid, ``F = FFT(w)``, amplitude
``|k|^(−α)`` (``k`` the radial frequency in cycles per cell from ``numpy.fft.fftfreq`` along each axis, so odd and
non-square grids are handled; the zero frequency is removed), ``f = Re IFFT(F · |k|^(−α))``, then min-max
normalised to ``[0, 1]``. The amplitude is a real even function of ``k``, so the spectrum keeps the Hermitian
symmetry of the real noise and the inverse transform is real for every grid size.

Rasters (``.npy``, grayscale ``.png``, GeoTIFF ``.tif``/``.tiff``) are stored north-up (first row = north edge);
:func:`load_raster` flips them into the grid's south-first row order (see :mod:`mapping.grid`) and resamples
them to the grid by exact area averaging.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mapping.grid import FloatArray, Grid


def gaussian_random_field(grid: Grid, rng: np.random.Generator, alpha: float = 2.5) -> FloatArray:
    """A ``(rows, cols)`` field in ``[0, 1]`` with power-law spectrum ``|k|^(−α)``."""
    if not (math.isfinite(alpha) and alpha >= 0):
        raise ValueError(f"fields: alpha must be a non-negative number, got {alpha!r}")
    rows, cols = grid.shape
    noise = rng.standard_normal((rows, cols))
    ky = np.fft.fftfreq(rows)[:, None]
    kx = np.fft.fftfreq(cols)[None, :]
    k = np.hypot(ky, kx)
    amplitude = np.zeros_like(k)
    nonzero = k > 0
    amplitude[nonzero] = k[nonzero] ** (-alpha)
    field = np.fft.ifft2(np.fft.fft2(noise) * amplitude).real
    return normalise(field)


def normalise(field: NDArray[np.floating]) -> FloatArray:
    """Min-max to ``[0, 1]`` (a constant field becomes all 0.5)."""
    f = np.asarray(field, dtype=np.float64)
    lo, hi = float(f.min()), float(f.max())
    if hi - lo <= 0:
        return np.full(f.shape, 0.5)
    return (f - lo) / (hi - lo)


def _overlap_matrix(n_out: int, n_in: int) -> FloatArray:
    """``[n_out, n_in]`` area weights: output bin ``i`` covers ``[i, i+1)·n_in/n_out`` of the input samples."""
    edges = np.linspace(0.0, n_in, n_out + 1)
    lo = np.maximum(edges[:-1, None], np.arange(n_in)[None, :])
    hi = np.minimum(edges[1:, None], np.arange(1, n_in + 1)[None, :])
    w = np.clip(hi - lo, 0.0, None)
    return w / w.sum(axis=1, keepdims=True)


def resample_area(raster: NDArray[np.floating], shape: tuple[int, int]) -> FloatArray:
    """Resample a 2-D array to ``shape`` by exact area averaging (up- or down-sampling, separable)."""
    a = np.asarray(raster, dtype=np.float64)
    return _overlap_matrix(shape[0], a.shape[0]) @ a @ _overlap_matrix(shape[1], a.shape[1]).T


def _read(path: Path) -> NDArray[np.floating]:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            data = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ValueError(f"field file {path}: not a plain numeric .npy array ({exc})") from None
    elif suffix == ".png":
        from PIL import Image

        with Image.open(path) as img:
            if img.mode not in ("L", "I", "I;16", "I;16B", "F"):
                raise ValueError(
                    f"field file {path}: PNG mode {img.mode} is not grayscale; save a single-band image (L, I;16)"
                )
            data = np.asarray(img, dtype=np.float64)
    elif suffix in (".tif", ".tiff"):
        import tifffile

        data = np.asarray(tifffile.imread(path))
        if data.ndim == 3 and 1 in data.shape:
            data = data.squeeze()
    else:
        raise ValueError(f"field file {path}: unknown format {suffix!r}; accepted: .npy, .png (grayscale), .tif/.tiff")
    return data


def load_raster(path: str | Path, grid: Grid, normalize: bool = True) -> FloatArray:
    """Read a raster file and return a ``(rows, cols)`` field in grid order (south row first).

    ``normalize`` min-max scales the resampled values to ``[0, 1]``, the range the ROI threshold assumes.
    Raises ``ValueError`` with a one-line message on a missing, unreadable, non-2-D, non-numeric or
    non-finite raster.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"field file {p}: no such file")
    try:
        data = _read(p)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - decoder errors of three libraries, reported as one line
        raise ValueError(f"field file {p}: cannot be read ({type(exc).__name__}: {exc})") from None
    if data.ndim != 2:
        raise ValueError(f"field file {p}: need a single-band 2-D raster, got shape {data.shape}")
    if not np.issubdtype(data.dtype, np.number) or np.issubdtype(data.dtype, np.complexfloating):
        raise ValueError(f"field file {p}: need real numbers, got dtype {data.dtype}")
    if min(data.shape) < 1:
        raise ValueError(f"field file {p}: raster is empty, shape {data.shape}")
    data = data.astype(np.float64)
    if not np.all(np.isfinite(data)):
        raise ValueError(f"field file {p}: raster has {int((~np.isfinite(data)).sum())} NaN or infinite values")
    field = resample_area(data[::-1], grid.shape)
    return normalise(field) if normalize else field
