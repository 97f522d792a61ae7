"""Sensing sources: where the measurement of a captured image comes from. One interface, two sources.

``measure(image_index, pose_m, yaw_deg, time_s) -> Measurement | None`` returns the measurement ``(H, R, z)`` of the
image taken at ``pose_m = (x_m, y_m, altitude_m)`` in the map frame, or ``None`` when it is not available (yet).
``truth`` is the ground truth ``[N]`` when the source knows it (for the summary's error metrics).

- :class:`SimulatedSource` samples a ground-truth field through the sensor model at the pose:
  ``z = H x_true + σ(h) ε`` (:meth:`mapping.MeasurementModel.simulate`), with ``ε`` drawn from a generator
  seeded by ``(noise_seed, image index)``, so a restarted service measures the same image the same way.
- :class:`FramesSource` reads the frames a camera driver (or the built-in SITL camera) writes to a directory:
  for image ``k`` a metadata file ``*.json`` with ``image_index = k`` naming its pixel file (``image``: a 2-D
  ``.npy``, grayscale ``.png`` or ``.tif``; ``NaN`` = no value) and optionally the pose (``lat_deg``,
  ``lon_deg``, ``alt_rel_m``), the camera yaw ``yaw_deg`` (image up, clockwise from north; default 0), the field
  of view ``fov_deg`` and the boot time ``time_usec``. Writers must make each file appear atomically (write
  then rename).

Projection of a frame (``H × W`` pixels, square footprint of side ``s(h) = 2 h tan(FoV/2)`` centred below the
camera, nadir view): pixel ``(i, j)`` sees the ground point
``p = c + s(h)·[((j + ½)/W − ½)·right + (½ − (i + ½)/H)·up]`` with ``up`` the yaw direction and ``right`` 90°
clockwise from it. Pixels are averaged into the grid cells they fall in; each row of the sensor model's ``H``
(one cell, or an ``f × f`` block above the coarse altitude) is then the ``h``-weighted mean of its cells'
averages, over the cells that received pixels (weights renormalised; rows without any pixel are dropped). The
noise variance is the sensor model's ``σ²(h)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from mapping import CameraModel, GeoFrame, Grid, MeasurementModel, gaussian_random_field, load_raster
from mapping.grid import FloatArray
from planning.problem import Position


@dataclass(frozen=True)
class Measurement:
    model: MeasurementModel
    z: FloatArray
    """``[m]`` measured values."""
    pose_m: Position
    """Pose used for the model, map frame."""


@dataclass(frozen=True)
class Recovered:
    """An image whose camera event was never heard, measured from what the source alone knows of it."""

    measurement: Measurement
    time_s: float | None
    """When it was taken (the vehicle's boot clock, seconds), ``None`` when the source does not say."""


class SensingSource(Protocol):
    truth: FloatArray | None

    def measure(self, image_index: int, pose_m: Position, yaw_deg: float | None,
                time_s: float | None = None) -> Measurement | None: ...

    def recover(self, image_index: int) -> Recovered | None:
        """Image ``image_index`` measured at the pose the source itself recorded for it, ``None`` when the source
        has no such image or no pose of its own for it (a lost camera event gives no pose to measure at)."""
        ...


class SimulatedSource:
    """A ground-truth field seen through the sensor model."""

    def __init__(self, grid: Grid, camera: CameraModel, truth: FloatArray, noise_seed: int) -> None:
        if truth.shape != grid.shape:
            raise ValueError(f"sensing: ground truth has shape {truth.shape}, the map needs {grid.shape}")
        self.grid = grid
        self.camera = camera
        self.truth: FloatArray | None = np.asarray(truth, dtype=np.float64).ravel()
        self.noise_seed = noise_seed

    @classmethod
    def from_settings(cls, grid: Grid, camera: CameraModel, field: str | None, field_seed: int,
                      noise_seed: int) -> SimulatedSource:
        """From a raster file, or a seeded Gaussian random field when ``field`` is ``None``."""
        truth = load_raster(field, grid) if field is not None else gaussian_random_field(
            grid, np.random.default_rng(field_seed))
        return cls(grid, camera, truth, noise_seed)

    def measure(self, image_index: int, pose_m: Position, yaw_deg: float | None,
                time_s: float | None = None) -> Measurement | None:
        x, y, h = pose_m
        model = self.camera.measurement_model(self.grid, x, y, h)
        assert self.truth is not None
        z = model.simulate(self.truth, np.random.default_rng([self.noise_seed, image_index]))
        return Measurement(model, z, pose_m)

    def recover(self, image_index: int) -> Recovered | None:
        return None  # the field is sampled where the vehicle says an image was taken: no event, no pose


def _read_pixels(path: Path) -> NDArray[np.float64]:
    if path.suffix.lower() == ".npy":
        return np.asarray(np.load(path, allow_pickle=False), dtype=np.float64)
    if path.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        return np.asarray(tifffile.imread(path), dtype=np.float64)
    from PIL import Image

    with Image.open(path) as img:
        return np.asarray(img, dtype=np.float64)


def project_frame(pixels: NDArray[np.float64], grid: Grid, map_rotation_deg: float, pose_m: Position,
                  yaw_deg: float, fov_deg: float) -> tuple[NDArray[np.intp], FloatArray]:
    """Cells hit by the frame's pixels and the mean pixel value in each: ``(cells [k] sorted, means [k])``."""
    if pixels.ndim != 2:
        raise ValueError(f"sensing: a frame must be a 2-D image, got shape {pixels.shape}")
    height, width = pixels.shape
    x, y, h = pose_m
    side = 2.0 * h * math.tan(math.radians(fov_deg) / 2.0)
    psi = math.radians(yaw_deg)
    up_en = np.array([math.sin(psi), math.cos(psi)])
    right_en = np.array([math.cos(psi), -math.sin(psi)])
    theta = math.radians(map_rotation_deg)
    to_map = np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
    up, right = to_map @ up_en, to_map @ right_en
    u = ((np.arange(width) + 0.5) / width - 0.5) * side
    v = (0.5 - (np.arange(height) + 0.5) / height) * side
    px = x + v[:, None] * up[0] + u[None, :] * right[0]
    py = y + v[:, None] * up[1] + u[None, :] * right[1]
    col = np.floor(px / grid.resolution_m).astype(np.intp)
    row = np.floor(py / grid.resolution_m).astype(np.intp)
    ok = (col >= 0) & (col < grid.cols) & (row >= 0) & (row < grid.rows) & np.isfinite(pixels)
    cells = row[ok] * grid.cols + col[ok]
    sums = np.bincount(cells, weights=pixels[ok], minlength=grid.n_cells)
    counts = np.bincount(cells, minlength=grid.n_cells)
    hit = np.flatnonzero(counts)
    return hit, sums[hit] / counts[hit]


def frame_measurement(camera: CameraModel, grid: Grid, pose_m: Position, cells: NDArray[np.intp],
                      means: FloatArray) -> Measurement | None:
    """The sensor model's rows at ``pose_m`` filled from per-cell pixel means (see the module docstring)."""
    x, y, h = pose_m
    model = camera.measurement_model(grid, x, y, h)
    value = np.full(grid.n_cells, np.nan)
    value[cells] = means
    have = np.isfinite(value[model.cells])
    weights = model.h * have[None, :]
    row_weight = weights.sum(axis=1)
    keep = row_weight > 0
    if not keep.any():
        return None
    h_kept = weights[keep] / row_weight[keep, None]
    used = h_kept.any(axis=0)
    h_kept = np.ascontiguousarray(h_kept[:, used])  # C order, like the logged copy: replay is bit for bit
    kept_cells = model.cells[used]
    z = h_kept @ value[kept_cells]
    return Measurement(MeasurementModel(kept_cells, h_kept, model.noise_variance, model.altitude_m), z, pose_m)


_POSE_KEYS = frozenset({"lat_deg", "lon_deg", "alt_rel_m"})
"""A frame's own pose in its metadata."""


class FramesSource:
    """Frames and metadata that a camera driver writes to a directory."""

    def __init__(self, directory: str | Path, grid: Grid, frame: GeoFrame, camera: CameraModel) -> None:
        self.directory = Path(directory)
        self.grid = grid
        self.frame = frame
        self.camera = camera
        self.truth: FloatArray | None = None
        self._index: dict[int, list[tuple[Path, dict[str, Any]]]] = {}
        self._seen: dict[Path, tuple[int, int]] = {}

    def _scan(self) -> None:
        if not self.directory.is_dir():
            return
        for meta_path in self.directory.glob("*.json"):
            try:
                st = meta_path.stat()
            except OSError:
                continue
            stamp = (st.st_mtime_ns, st.st_size)
            if self._seen.get(meta_path) == stamp:
                continue
            try:
                meta = json.loads(meta_path.read_text())
                index = int(meta["image_index"])
            except (OSError, ValueError, KeyError, TypeError):
                continue  # not (yet) a complete metadata file of a frame
            self._seen[meta_path] = stamp
            for entries in self._index.values():  # a rewritten file replaces what it said before
                entries[:] = [e for e in entries if e[0] != meta_path]
            self._index.setdefault(index, []).append((meta_path, meta))

    def find(self, image_index: int, time_s: float | None = None) -> tuple[Path, dict[str, Any]] | None:
        """The metadata of image ``image_index`` (the one closest in time when several frames share it)."""
        self._scan()
        found = self._index.get(image_index, [])
        if time_s is not None:
            timed = [f for f in found if "time_usec" in f[1] and abs(f[1]["time_usec"] / 1e6 - time_s) <= 1.0]
            found = timed or [f for f in found if "time_usec" not in f[1]]
        return found[-1] if found else None

    def measure(self, image_index: int, pose_m: Position, yaw_deg: float | None,
                time_s: float | None = None) -> Measurement | None:
        entry = self.find(image_index, time_s)
        if entry is None:
            return None
        return self._measure(entry, pose_m, yaw_deg)

    def recover(self, image_index: int) -> Recovered | None:
        """A frame whose metadata has its pose (``lat_deg``, ``lon_deg``, ``alt_rel_m``): a camera driver that
        geotags its images keeps them through a link outage, when the vehicle's camera event is lost."""
        entry = self.find(image_index)
        if entry is None or not _POSE_KEYS <= entry[1].keys():
            return None
        m = self._measure(entry, (0.0, 0.0, 0.0), None)
        if m is None:
            return None
        stamp = entry[1].get("time_usec")
        try:
            time_s = float(stamp) / 1e6 if stamp is not None else None
        except (TypeError, ValueError):
            time_s = None
        return Recovered(m, time_s)

    def _measure(self, entry: tuple[Path, dict[str, Any]], pose_m: Position,
                 yaw_deg: float | None) -> Measurement | None:
        meta_path, meta = entry
        pixel_path = meta_path.parent / str(meta.get("image", meta_path.with_suffix(".npy").name))
        try:
            pixels = _read_pixels(pixel_path)
        except (OSError, ValueError):
            return None
        if _POSE_KEYS <= meta.keys():
            x, y = self.frame.to_local(float(meta["lat_deg"]), float(meta["lon_deg"]))
            pose_m = (x, y, float(meta["alt_rel_m"]))
        yaw = float(meta.get("yaw_deg", yaw_deg if yaw_deg is not None else 0.0))
        fov = float(meta.get("fov_deg", self.camera.fov_deg))
        if not pose_m[2] > 0:
            return None
        cells, means = project_frame(pixels, self.grid, self.frame.rotation_deg, pose_m, yaw, fov)
        return frame_measurement(self.camera, self.grid, pose_m, cells, means)
