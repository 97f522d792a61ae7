"""The simulated downward camera: frames of the ground-truth field through the sensor model, and their metadata.

Geometry. The camera looks straight down from altitude ``h`` with a square field of view ``FoV``; the image
covers the ground square of side ``s(h) = 2 h tan(FoV/2)`` centred below the vehicle (the footprint of
:class:`mapping.CameraModel`). A gimbal holds the image "up" direction at ``yaw_deg`` clockwise from north; the
simulator sets it to the map's heading (``−rotation_deg``), so image rows run along the map's rows and, on an
unrotated map, row 0 is the north edge and column 0 the west edge (north-up). Pixel ``(i, j)`` of a
``H × W`` image sees the ground point

    p = c + s(h) · [((j + ½)/W − ½) · right + (½ − (i + ½)/H) · up],

and its value is the ground truth of the grid cell containing ``p`` (``NaN`` outside the map).

Noise (the documented choice). Each *measurement unit* of the sensor model, i.e. a grid cell at or below
``coarse_altitude_m`` and an ``f × f`` block of cells (aligned with the grid, as in :mod:`mapping.sensor`) above
it, gets one draw ``ε_u ~ N(0, σ²(h))``, ``σ²(h) = a(1 − e^{−b h})``, shared by every pixel that falls in the
unit. A projection that averages the pixels of a cell, and then the cells of a block, gets exactly
``z = H x_true + ε`` with ``Var ε = σ²(h)``, the measurement that :meth:`mapping.MeasurementModel.simulate`
produces. This holds for any number of pixels per cell and at clipped footprint edges, which i.i.d. per-pixel
noise (variance ``σ²(h)`` × pixels per unit) would only give for fully covered units.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mapping import CameraModel, GeoFrame, Grid
from mapping.grid import FloatArray
from sitl.flavours import Flavour


@dataclass(frozen=True)
class Capture:
    """One camera trigger, with the pose the autopilot reports for it (its estimate, GPS glitches included)."""

    seq: int
    """0-based count of captures since boot (PX4 image_index / CAMERA_TRIGGER.seq; ArduPilot img_idx = seq + 1)."""
    image_index: int
    """The index as sent in the flavour's camera message."""
    time_usec: int
    """Autopilot boot clock, microseconds."""
    time_unix_usec: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    alt_rel_m: float
    roll_deg: float
    pitch_deg: float
    vehicle_yaw_deg: float
    yaw_deg: float
    """Camera yaw (image up direction), degrees clockwise from north."""


def write_frame(frames_dir: Path, stem: str, image: NDArray[np.float32], meta: dict[str, Any]) -> Path:
    """``stem.npy`` and its metadata ``stem.json`` (with ``image`` naming the pixels), each written under a hidden
    temporary name and renamed, so that a reader never sees half a file; the metadata comes last."""
    npy = frames_dir / f"{stem}.npy"
    tmp = frames_dir / f".{stem}.npy.tmp"
    with open(tmp, "wb") as fh:
        np.save(fh, image)
    os.replace(tmp, npy)
    js = frames_dir / f"{stem}.json"
    tmp = frames_dir / f".{stem}.json.tmp"
    tmp.write_text(json.dumps({**meta, "image": npy.name}, indent=1))
    os.replace(tmp, js)
    return npy


def _unit_ids(rows: NDArray[np.intp], cols: NDArray[np.intp], f: int, grid: Grid) -> NDArray[np.intp]:
    return (rows // f) * (grid.cols // f + 1) + (cols // f)


class Camera:
    """Renders frames and writes them, with their metadata, into ``frames_dir`` (when given)."""

    def __init__(self, grid: Grid, map_frame: GeoFrame, truth: FloatArray, model: CameraModel, width_px: int,
                 height_px: int, frames_dir: str | Path | None, rng: np.random.Generator) -> None:
        if truth.shape != grid.shape:
            raise ValueError(f"sitl: ground truth has shape {truth.shape}, the grid needs {grid.shape}")
        if width_px < 1 or height_px < 1:
            raise ValueError(f"sitl: image size must be ≥ 1 × 1 pixels, got {width_px} × {height_px}")
        self.grid = grid
        self.map_frame = map_frame
        self.truth = truth
        self.model = model
        self.width_px = width_px
        self.height_px = height_px
        self.frames_dir = Path(frames_dir) if frames_dir is not None else None
        if self.frames_dir is not None:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        self._rng = rng
        self.count = 0

    @property
    def yaw_deg(self) -> float:
        """Camera yaw that aligns the image with the map grid."""
        return (-self.map_frame.rotation_deg) % 360.0

    def render(self, x_m: float, y_m: float, altitude_m: float) -> tuple[NDArray[np.float32], float, int]:
        """The ``[H, W]`` image seen from map position ``(x, y)`` at ``altitude_m``; also σ² and the block side f."""
        side = self.model.footprint_side_m(max(altitude_m, 1e-3))
        psi = math.radians(self.yaw_deg)
        up_en = np.array([math.sin(psi), math.cos(psi)])
        right_en = np.array([math.cos(psi), -math.sin(psi)])
        theta = math.radians(self.map_frame.rotation_deg)
        c, s = math.cos(theta), math.sin(theta)
        to_map = np.array([[c, s], [-s, c]])  # east-north → map x-y
        up, right = to_map @ up_en, to_map @ right_en
        u = ((np.arange(self.width_px) + 0.5) / self.width_px - 0.5) * side
        v = (0.5 - (np.arange(self.height_px) + 0.5) / self.height_px) * side
        px = x_m + v[:, None] * up[0] + u[None, :] * right[0]
        py = y_m + v[:, None] * up[1] + u[None, :] * right[1]
        r = self.grid.resolution_m
        col = np.floor(px / r).astype(np.intp)
        row = np.floor(py / r).astype(np.intp)
        inside = (col >= 0) & (col < self.grid.cols) & (row >= 0) & (row < self.grid.rows)
        image = np.full((self.height_px, self.width_px), np.nan)
        variance = self.model.noise_variance(max(altitude_m, 0.0))
        f = self.model.block_factor(altitude_m)
        rows_in, cols_in = row[inside], col[inside]
        units = _unit_ids(rows_in, cols_in, f, self.grid)
        unique, inverse = np.unique(units, return_inverse=True)
        noise = math.sqrt(variance) * self._rng.standard_normal(len(unique))
        image[inside] = self.truth[rows_in, cols_in] + noise[inverse]
        return image.astype(np.float32), variance, f

    def capture(self, flavour: Flavour, t_s: float, time_unix_usec: int, true_map_xy: tuple[float, float],
                altitude_m: float, lat_deg: float, lon_deg: float, alt_msl_m: float, attitude_deg: tuple[float, ...]
                ) -> Capture:
        """Trigger: count the image, render and write the frame. ``attitude_deg`` is (roll, pitch, yaw)."""
        seq = self.count
        self.count += 1
        cap = Capture(seq, seq + 1 if flavour.name == "ardupilot" else seq, round(t_s * 1e6), time_unix_usec,
                      lat_deg, lon_deg, alt_msl_m, altitude_m, attitude_deg[0], attitude_deg[1],
                      attitude_deg[2] % 360.0, self.yaw_deg)
        if self.frames_dir is not None:
            image, variance, f = self.render(true_map_xy[0], true_map_xy[1], altitude_m)
            self._write(cap, image, variance, f, flavour)
        return cap

    def image_path(self, seq: int) -> Path | None:
        return None if self.frames_dir is None else self.frames_dir / f"IMG_{seq:05d}.npy"

    def _write(self, cap: Capture, image: NDArray[np.float32], variance: float, f: int, flavour: Flavour) -> None:
        assert self.frames_dir is not None
        stem = f"IMG_{cap.seq:05d}"
        meta = {
            **asdict(cap),
            "image": f"{stem}.npy",
            "flavour": flavour.name,
            "fov_deg": self.model.fov_deg,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "footprint_side_m": self.model.footprint_side_m(cap.alt_rel_m),
            "noise": {
                "model": "per_unit_gaussian",
                "variance": variance,
                "unit_cells": f,
                "noise_a": self.model.noise_a,
                "noise_b": self.model.noise_b,
                "coarse_altitude_m": self.model.coarse_altitude_m,
                "coarse_factor": self.model.coarse_factor,
            },
            "grid": {
                "rows": self.grid.rows,
                "cols": self.grid.cols,
                "resolution_m": self.grid.resolution_m,
                "origin_lat_deg": self.map_frame.origin_lat_deg,
                "origin_lon_deg": self.map_frame.origin_lon_deg,
                "rotation_deg": self.map_frame.rotation_deg,
            },
        }
        write_frame(self.frames_dir, stem, image, meta)

    def messages(self, mav: mavlink.MAVLink, flavour: Flavour, cap: Capture, time_boot_ms: int
                 ) -> list[mavlink.MAVLink_message]:
        """ArduPilot: CAMERA_FEEDBACK; PX4: CAMERA_TRIGGER then CAMERA_IMAGE_CAPTURED."""
        lat, lon = round(cap.lat_deg * 1e7), round(cap.lon_deg * 1e7)
        if flavour.name == "ardupilot":
            return [mav.camera_feedback_encode(
                cap.time_unix_usec, 0, 0, cap.image_index, lat, lon, cap.alt_msl_m, cap.alt_rel_m,
                cap.roll_deg, cap.pitch_deg, cap.vehicle_yaw_deg, 0.0, mavlink.CAMERA_FEEDBACK_PHOTO,
                cap.image_index)]
        half = math.radians(cap.yaw_deg) / 2.0
        path = self.image_path(cap.seq)
        url = str(path.resolve()) if path is not None and len(str(path.resolve())) <= 205 else ""
        return [
            mav.camera_trigger_encode(cap.time_unix_usec, cap.seq),
            mav.camera_image_captured_encode(
                time_boot_ms, cap.time_unix_usec, 0, lat, lon, round(cap.alt_msl_m * 1000),
                round(cap.alt_rel_m * 1000), [math.cos(half), 0.0, 0.0, math.sin(half)], cap.image_index, 1,
                url.encode()),
        ]
