"""A :class:`~companion.status.snapshot.Snapshot` as the page's JSON and as the map picture (in the companion's
process, by the server's publisher thread: once per snapshot, the picture once per map; the server process only
serves the bytes).

The picture (``/api/map.png``) is the map's mean and its uncertainty (per-cell variance) side by side, north up,
``cell_px`` pixels per cell (at most 4: the page scales it up with crisp edges, so it stays a few hundred bytes
to encode and send). Everything else is drawn by the page over it as vector graphics, from the JSON: the
planning ROI's contour (``roi_contour_m``: the cell edges between ROI cells, where ``μ + β σ² ≥ μ_th`` (eq. 4),
and the others), the path flown, the images and the waypoints, all in map metres; in picture pixels::

    x_px = panel.x_px + x_m · px_per_m        y_px = (height_m − y_m) · px_per_m

Colour scales change as little as possible, so that a change of colour is a change of the map: the mean from 0
to 1, widened only when the mean leaves that range (``min(0, μ)`` to ``max(1, μ)``), the variance from 0 to the
prior's ``σ²``. The PNG is encoded here (filter 0 rows, zlib) rather than with an imaging library.
"""

from __future__ import annotations

import json
import statistics
import struct
import zlib
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.status.snapshot import Snapshot

_VIRIDIS = ((0x44, 0x01, 0x54), (0x3B, 0x52, 0x8B), (0x21, 0x91, 0x8C), (0x5E, 0xC9, 0x62), (0xFD, 0xE7, 0x25))
_INFERNO = ((0x00, 0x00, 0x04), (0x57, 0x10, 0x6E), (0xBC, 0x37, 0x54), (0xF9, 0x8E, 0x09), (0xFC, 0xFF, 0xA4))
"""Colour maps as five evenly spaced anchors (matplotlib's viridis and inferno at 0, ¼, ½, ¾, 1)."""
MAX_CELL_PX = 4
PANEL_PX = 240
"""A panel's longer side is at most this many pixels (whole pixels per cell, 1 to ``MAX_CELL_PX``)."""
_GAP_RGB = (255, 255, 255)


def _lut(anchors: tuple[tuple[int, int, int], ...]) -> NDArray[np.uint8]:
    """``[256, 3]`` colours interpolated linearly between the anchors."""
    a = np.asarray(anchors, dtype=np.float64)
    t = np.linspace(0.0, 1.0, 256)
    at = np.linspace(0.0, 1.0, len(a))
    return np.stack([np.interp(t, at, a[:, c]) for c in range(3)], axis=1).round().astype(np.uint8)


MEAN_LUT = _lut(_VIRIDIS)
VARIANCE_LUT = _lut(_INFERNO)


def encode_png(rgb: NDArray[np.uint8]) -> bytes:
    """An 8-bit RGB PNG of ``rgb [H, W, 3]``."""
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), np.ascontiguousarray(rgb).reshape(h, w * 3)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + \
        chunk(b"IEND", b"")


def geometry(snapshot: Snapshot) -> dict[str, Any]:
    """The picture's layout and colour scales (what the page needs to draw over it)."""
    grid = snapshot.area.grid
    cell_px = max(1, min(MAX_CELL_PX, PANEL_PX // max(grid.rows, grid.cols)))
    w, h = grid.cols * cell_px, grid.rows * cell_px
    mean = snapshot.belief.mean
    return {
        "version": snapshot.map_version, "width_px": 2 * w + cell_px, "height_px": h, "cell_px": cell_px,
        "px_per_m": cell_px / grid.resolution_m, "width_m": grid.width_m, "height_m": grid.height_m,
        "panels": [
            {"name": "mean", "x_px": 0, "min": min(0.0, float(mean.min())), "max": max(1.0, float(mean.max()))},
            {"name": "variance", "x_px": w + cell_px, "min": 0.0,
             "max": float(snapshot.problem.config.gp.variance)},
        ],
    }


def roi_mask(snapshot: Snapshot) -> NDArray[np.bool_]:
    """``[rows, cols]`` planning ROI of the snapshot's map (row 0 south)."""
    grid = snapshot.area.grid
    return np.asarray(snapshot.problem.roi(snapshot.belief), dtype=bool).reshape(grid.rows, grid.cols)


def roi_contour_m(snapshot: Snapshot) -> list[list[float]]:
    """``[x0, y0, x1, y1]`` map-metre segments: every cell edge with an ROI cell on one side only."""
    roi = roi_mask(snapshot)
    r = snapshot.area.grid.resolution_m
    # Between columns c and c + 1 of a row: a vertical edge at x = (c + 1) r; between rows: a horizontal one.
    rows, cols = np.nonzero(roi[:, :-1] != roi[:, 1:])
    vertical = np.stack([cols + 1, rows, cols + 1, rows + 1], axis=1)
    rows, cols = np.nonzero(roi[:-1, :] != roi[1:, :])
    horizontal = np.stack([cols, rows + 1, cols + 1, rows + 1], axis=1)
    segments: list[list[float]] = (np.concatenate([vertical, horizontal]) * r).round(3).tolist()
    return segments


def map_png(snapshot: Snapshot) -> bytes:
    """Mean | variance, north up, ``cell_px`` pixels per cell (see the module docstring)."""
    g = geometry(snapshot)
    grid = snapshot.area.grid
    s = g["cell_px"]
    panels = []
    for panel, values, lut in ((g["panels"][0], snapshot.belief.mean, MEAN_LUT),
                               (g["panels"][1], snapshot.belief.variance, VARIANCE_LUT)):
        span = max(panel["max"] - panel["min"], 1e-12)
        level = np.clip((np.asarray(values) - panel["min"]) / span, 0.0, 1.0)
        rgb = lut[(level * 255).round().astype(np.intp)].reshape(grid.rows, grid.cols, 3)[::-1]
        panels.append(rgb.repeat(s, axis=0).repeat(s, axis=1))
    gap = np.empty((grid.rows * s, s, 3), dtype=np.uint8)
    gap[:] = _GAP_RGB
    return encode_png(np.concatenate([panels[0], gap, panels[1]], axis=1))


def _xyz(points: Any) -> list[list[float]]:
    """Positions ``[n, 3]`` as lists of centimetre-rounded metres."""
    rounded: list[list[float]] = np.asarray(points, dtype=np.float64).reshape(-1, 3).round(2).tolist()
    return rounded


def state(snapshot: Snapshot) -> dict[str, Any]:
    """The ``/api/state`` document (docs/companion.md, "Status page"), without ``age_s``."""
    s = snapshot
    wp = s.waypoints
    used = min(s.elapsed_s, s.budget_s)
    committed = max(0.0, min(s.committed_s, s.budget_s - used))
    fix = s.position
    return {
        "version": s.version, "time_unix_s": round(s.wall_time_s, 3),
        "state": s.state, "reason": s.reason, "mode": s.mode, "armed": s.armed, "flavour": s.flavour,
        "planner": s.planner, "last_statustext": s.last_statustext,
        "measurements": s.measurements, "elapsed_s": round(s.elapsed_s, 2), "budget_s": s.budget_s,
        "budget": {"used_s": round(used, 2), "committed_s": round(committed, 2), "reserve_s": s.reserve_s,
                   "left_s": round(max(0.0, s.budget_s - s.reserve_s - used - committed), 2)},
        "roi_trace": round(s.roi_trace, 4),
        "roi_cells": int(np.count_nonzero(roi_mask(s))),
        "roi_contour_m": roi_contour_m(s),
        "replan_ms_p50": round(statistics.median(s.replan_ms), 2) if s.replan_ms else None,
        "replans": len(s.replan_ms),
        "position": None if fix is None or s.position_m is None else {
            "lat_deg": fix.lat_deg, "lon_deg": fix.lon_deg, "relative_alt_m": round(fix.relative_alt_m, 2),
            "x_m": round(s.position_m[0], 2), "y_m": round(s.position_m[1], 2)},
        "waypoints": {"flown": _xyz(wp[:s.next_waypoint]),
                      "queued": _xyz(wp[s.next_waypoint:max(s.next_waypoint, s.uploaded_waypoints)]),
                      "planned": _xyz(wp[max(s.next_waypoint, s.uploaded_waypoints):])},
        "images": _xyz([wp[k] for k in s.images if k < len(wp)]),
        "track": s.track,
        "map": {**geometry(s), "png": f"api/map.png?v={s.map_version}"},
        "error": s.error,
    }


def state_json(snapshot: Snapshot) -> bytes:
    return json.dumps(state(snapshot), separators=(",", ":"), allow_nan=False).encode()
