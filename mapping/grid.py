"""Grid geometry and the local east-north frame.

Index order (used everywhere in this project)
---------------------------------------------
The map is ``rows × cols`` cells of side ``resolution_m``. ``row`` counts northwards from the south edge,
``col`` counts eastwards from the west edge. A 2-D array of cell values has shape ``(rows, cols)`` and is
stored C-order, so the flat index of cell ``(row, col)`` is ``row * cols + col`` and ``field.ravel()`` gives
the flat vector used by the Kalman map. Cell ``(row, col)`` has its centre at local coordinates
``x = (col + 0.5)·r`` (east) and ``y = (row + 0.5)·r`` (north), with the origin at the south-west corner of
the map. ``z`` is altitude above the map plane (above home on a real vehicle).

Raster files are stored top row first (north up); loaders flip them into this order.

The local frame is anchored to the Earth by :class:`GeoFrame`: the map's south-west corner sits at a geodetic
origin and the map's ``x`` axis may be rotated counter-clockwise from east by ``rotation_deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Grid:
    """A ``rows × cols`` grid of square cells of side ``resolution_m`` metres."""

    rows: int
    """Number of cells along north (``g_y``)."""
    cols: int
    """Number of cells along east (``g_x``)."""
    resolution_m: float
    """Cell side ``r`` in metres."""

    def __post_init__(self) -> None:
        if int(self.rows) != self.rows or self.rows < 1:
            raise ValueError(f"grid: rows must be a positive integer, got {self.rows!r}")
        if int(self.cols) != self.cols or self.cols < 1:
            raise ValueError(f"grid: cols must be a positive integer, got {self.cols!r}")
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0):
            raise ValueError(f"grid: resolution_m must be a positive number of metres, got {self.resolution_m!r}")

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)``: the shape of a 2-D array of cell values."""
        return (self.rows, self.cols)

    @property
    def n_cells(self) -> int:
        """``N = rows · cols``."""
        return self.rows * self.cols

    @property
    def width_m(self) -> float:
        """Extent along east (x) in metres."""
        return self.cols * self.resolution_m

    @property
    def height_m(self) -> float:
        """Extent along north (y) in metres."""
        return self.rows * self.resolution_m

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """World bounds ``(x_min, y_min, x_max, y_max)`` in the local frame."""
        return (0.0, 0.0, self.width_m, self.height_m)

    def flat_index(self, row: int | NDArray[np.integer], col: int | NDArray[np.integer]) -> NDArray[np.intp]:
        """Flat index ``row * cols + col``."""
        return np.asarray(row, dtype=np.intp) * self.cols + np.asarray(col, dtype=np.intp)

    def row_col(self, index: int | NDArray[np.integer]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Inverse of :meth:`flat_index`."""
        row, col = np.divmod(np.asarray(index, dtype=np.intp), self.cols)
        return row, col

    @cached_property
    def centres_m(self) -> FloatArray:
        """Cell centres, ``[N, 2]`` (x east, y north) in metres, in flat index order."""
        r = self.resolution_m
        rows, cols = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        xy = np.stack([(cols.ravel() + 0.5) * r, (rows.ravel() + 0.5) * r], axis=1)
        xy.setflags(write=False)
        return xy

    def cell_of(self, x_m: float, y_m: float) -> tuple[int, int] | None:
        """``(row, col)`` of the cell containing the point, or ``None`` outside the map."""
        if not (0.0 <= x_m < self.width_m and 0.0 <= y_m < self.height_m):
            return None
        return int(y_m // self.resolution_m), int(x_m // self.resolution_m)

    def contains(self, x_m: float, y_m: float) -> bool:
        """Whether the point lies inside the map's bounds (edges included)."""
        return 0.0 <= x_m <= self.width_m and 0.0 <= y_m <= self.height_m


# WGS-84
_A = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


def _geodetic_to_ecef(lat_rad: float, lon_rad: float, h_m: float) -> FloatArray:
    sin_lat = math.sin(lat_rad)
    n = _A / math.sqrt(1.0 - _E2 * sin_lat * sin_lat)
    cos_lat = math.cos(lat_rad)
    return np.array(
        [
            (n + h_m) * cos_lat * math.cos(lon_rad),
            (n + h_m) * cos_lat * math.sin(lon_rad),
            (n * (1.0 - _E2) + h_m) * sin_lat,
        ]
    )


def _ecef_to_geodetic(p: FloatArray) -> tuple[float, float, float]:
    """ECEF to geodetic latitude/longitude (radians) and ellipsoidal height, by fixed-point iteration."""
    x, y, z = (float(v) for v in p)
    lon = math.atan2(y, x)
    rho = math.hypot(x, y)
    lat = math.atan2(z, rho * (1.0 - _E2))
    h = 0.0
    for _ in range(10):
        sin_lat = math.sin(lat)
        n = _A / math.sqrt(1.0 - _E2 * sin_lat * sin_lat)
        h = rho / math.cos(lat) - n
        new_lat = math.atan2(z, rho * (1.0 - _E2 * n / (n + h)))
        if abs(new_lat - lat) < 1e-15:
            lat = new_lat
            break
        lat = new_lat
    return lat, lon, h


def _enu_basis(lat_rad: float, lon_rad: float) -> FloatArray:
    """Rows: unit east, north, up in ECEF."""
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    so, co = math.sin(lon_rad), math.cos(lon_rad)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


@dataclass(frozen=True)
class GeoFrame:
    """The map's local frame on the WGS-84 ellipsoid.

    The local origin (the map's south-west corner) is at ``(origin_lat_deg, origin_lon_deg)``. The map's x axis
    points ``rotation_deg`` counter-clockwise from east. Horizontal positions are projected orthogonally
    (along the ellipsoid normal) between the tangent plane at the origin and the ellipsoid, which is exact in
    both directions; ``z`` is carried through unchanged as altitude relative to the origin (``relative_alt``
    in MAVLink terms).
    """

    origin_lat_deg: float
    origin_lon_deg: float
    rotation_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.origin_lat_deg) and -90.0 < self.origin_lat_deg < 90.0):
            raise ValueError(f"geo: origin latitude must be in (-90, 90) degrees, got {self.origin_lat_deg!r}")
        if not (math.isfinite(self.origin_lon_deg) and -180.0 <= self.origin_lon_deg <= 180.0):
            raise ValueError(f"geo: origin longitude must be in [-180, 180] degrees, got {self.origin_lon_deg!r}")
        if not math.isfinite(self.rotation_deg):
            raise ValueError(f"geo: rotation_deg must be a finite number of degrees, got {self.rotation_deg!r}")

    @cached_property
    def _origin(self) -> tuple[FloatArray, FloatArray]:
        lat, lon = math.radians(self.origin_lat_deg), math.radians(self.origin_lon_deg)
        return _geodetic_to_ecef(lat, lon, 0.0), _enu_basis(lat, lon)

    def _rot(self) -> tuple[float, float]:
        t = math.radians(self.rotation_deg)
        return math.cos(t), math.sin(t)

    def to_geodetic(self, x_m: float, y_m: float) -> tuple[float, float]:
        """Local ``(x, y)`` in metres → ``(lat_deg, lon_deg)``."""
        c, s = self._rot()
        east, north = c * x_m - s * y_m, s * x_m + c * y_m
        p0, basis = self._origin
        lat, lon, _ = _ecef_to_geodetic(p0 + east * basis[0] + north * basis[1])
        return math.degrees(lat), math.degrees(lon)

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """``(lat_deg, lon_deg)`` → local ``(x, y)`` in metres (exact inverse of :meth:`to_geodetic`)."""
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        p0, basis = self._origin
        surface = _geodetic_to_ecef(lat, lon, 0.0)
        normal = _enu_basis(lat, lon)[2]
        # Walk along the ellipsoid normal until the tangent plane at the origin is met.
        h = -float((surface - p0) @ basis[2]) / float(normal @ basis[2])
        d = surface + h * normal - p0
        east, north = float(d @ basis[0]), float(d @ basis[1])
        c, s = self._rot()
        return c * east + s * north, -s * east + c * north
