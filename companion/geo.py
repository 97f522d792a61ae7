"""The mission area on the Earth: local ↔ geodetic positions, clipping, and plans as MAVLink mission items.

Positions in the map's local frame are ``(x_m, y_m, z_m)`` (:mod:`mapping.grid`: x east, y north from the map's
south-west corner, ``z`` above home). A waypoint is valid when it lies inside the map (edges included), between
the altitude limits and inside the geofence polygon when one is configured; :meth:`MissionArea.clip` moves any
position to the nearest valid one.

Mission items mirror ``MISSION_ITEM_INT`` (MAVLink 2). A measurement is a ``NAV_WAYPOINT`` in
``GLOBAL_RELATIVE_ALT_INT`` (lat/lon in degE7 in ``x``/``y``, altitude above home in metres in ``z``) followed by
``DO_DIGICAM_CONTROL`` in ``MAV_FRAME_MISSION`` with shoot = 1 (its param5 travels in the integer ``x``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.mav import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_DIGICAM_CONTROL,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_LOITER_TO_ALT,
    MAV_CMD_NAV_LOITER_TURNS,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_SPLINE_WAYPOINT,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_VTOL_LAND,
    MAV_CMD_NAV_VTOL_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL,
    MAV_FRAME_GLOBAL_INT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_GLOBAL_TERRAIN_ALT,
    MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    MAV_FRAME_MISSION,
    SPEED_TYPE_GROUNDSPEED,
)
from mapping import GeoFrame, Grid
from planning.problem import Position

_INSIDE_EPS_M = 1e-3


_POSITIONAL_COMMANDS = frozenset({MAV_CMD_NAV_WAYPOINT, MAV_CMD_NAV_LOITER_UNLIM, MAV_CMD_NAV_LOITER_TURNS,
                                  MAV_CMD_NAV_LOITER_TIME, MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF,
                                  MAV_CMD_NAV_LOITER_TO_ALT, MAV_CMD_NAV_SPLINE_WAYPOINT, MAV_CMD_NAV_VTOL_TAKEOFF,
                                  MAV_CMD_NAV_VTOL_LAND})
"""NAV commands whose ``x``/``y``/``z`` are a position (WAYPOINT, LOITER_UNLIM/TURNS/TIME, LAND, TAKEOFF,
LOITER_TO_ALT, SPLINE_WAYPOINT, VTOL_TAKEOFF/LAND); in every other command they are params 5-7."""
_ALTITUDE_REFERENCE = {MAV_FRAME_GLOBAL: "amsl", MAV_FRAME_GLOBAL_INT: "amsl", MAV_FRAME_GLOBAL_RELATIVE_ALT: "home",
                       MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: "home", MAV_FRAME_GLOBAL_TERRAIN_ALT: "terrain",
                       MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: "terrain"}
"""Frames by what their altitude is measured from: the ``_INT`` frame and its float twin are the same
(ArduPilot stores GLOBAL_RELATIVE_ALT_INT and returns GLOBAL_RELATIVE_ALT)."""
_BEHAVIOUR_PARAMS: dict[int, tuple[int, ...]] = {
    # hold, acceptance radius (0 = not kept, as ArduCopter returns it), yaw (param3, the fixed-wing pass radius,
    # PX4 zeroes)
    MAV_CMD_NAV_WAYPOINT: (1, 2, 4),
    MAV_CMD_NAV_TAKEOFF: (4,),           # yaw (PX4 zeroes params 1-3; they are for planes)
    MAV_CMD_NAV_LOITER_TIME: (1,),       # time (ArduPilot turns param3 xtrack 0 into 1; planes only)
    MAV_CMD_NAV_LOITER_UNLIM: (),        # radius and yaw are for planes
    MAV_CMD_NAV_LAND: (4,),              # yaw
    MAV_CMD_NAV_RETURN_TO_LAUNCH: (),    # no parameters
    MAV_CMD_DO_CHANGE_SPEED: (1, 2, 3),  # speed type, speed, throttle
}
"""The params (1-4) a copter's behaviour depends on, per command; commands not listed compare all four."""


def _params_equal(a: float, b: float) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-4)


def _f32_spacing_dege7(value_dege7: int) -> float:
    """The float32 spacing at a latitude or longitude, in degE7: the resolution of a float position. A whole
    spacing, not half: ArduPilot rounds twice (int32 degE7 to float32, then × 1e-7f)."""
    return float(np.spacing(np.float32(abs(value_dege7) / 1e7))) * 1e7


@dataclass(frozen=True)
class MissionItem:
    """One ``MISSION_ITEM_INT`` without its addressing (target, seq, mission type) and ``current`` flag."""

    command: int
    frame: int = MAV_FRAME_MISSION
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    """Latitude in degE7 (positional commands) or param5 as an integer."""
    y: int = 0
    """Longitude in degE7 (positional commands) or param6 as an integer."""
    z: float = 0.0
    """Altitude in metres (positional commands) or param7."""
    autocontinue: int = 1
    float_position: bool = field(default=False, compare=False)
    """Read from a legacy float ``MISSION_ITEM``: ``x``/``y`` carry float32 rounding (≈ 0.4-1.5 m)."""

    @property
    def positional(self) -> bool:
        return self.command in _POSITIONAL_COMMANDS

    def as_dict(self) -> dict[str, float | int]:
        return {f: getattr(self, f) for f in ("command", "frame", "param1", "param2", "param3", "param4",
                                              "x", "y", "z", "autocontinue")}

    def same_as(self, other: MissionItem, tolerance_m: float = 0.05) -> bool:
        """Whether a copter flies the two items the same: what identifies an item across an autopilot's round
        trip (upload, then download), not byte equality.

        Compared: the command; for positional commands the position to the protocol's resolution (1 degE7, or
        float32 when either side came as a legacy float item), the altitude within ``tolerance_m`` in the same
        reference (frames 3 and 6 are both "above home"); the params the command's behaviour depends on; for
        other commands params 5-7 (``x``, ``y``, ``z``) too, and never the frame (ArduPilot returns DO items sent
        in MAV_FRAME_MISSION in frame 0). Autopilot normalisations this absorbs, each seen on the real firmware
        (tests/fixtures/real_missions/): ArduPilot 6 → 3 and 2 → 0 frames, NAV_LOITER_TIME param3 0 → 1,
        NAV_WAYPOINT acceptance radius dropped (any → 0: Copter does not store it); PX4
        NAV_TAKEOFF params 1-3 and NAV_WAYPOINT param3 → 0, float32 positions in legacy downloads.
        """
        if self.command != other.command or self.autocontinue != other.autocontinue:
            return False
        wanted = _BEHAVIOUR_PARAMS.get(self.command, (1, 2, 3, 4))
        mine = (self.param1, self.param2, self.param3, self.param4)
        theirs = (other.param1, other.param2, other.param3, other.param4)
        for i in wanted:
            a, b = mine[i - 1], theirs[i - 1]
            if not _params_equal(a, b) and not (self.command == MAV_CMD_NAV_WAYPOINT and i == 2 and 0.0 in (a, b)):
                return False
        if not self.positional:
            return (self.x, self.y) == (other.x, other.y) and _params_equal(self.z, other.z)
        reference = _ALTITUDE_REFERENCE.get(self.frame, f"frame {self.frame}")
        if reference != _ALTITUDE_REFERENCE.get(other.frame, f"frame {other.frame}"):
            return False
        loose = self.float_position or other.float_position
        for a, b in ((self.x, other.x), (self.y, other.y)):
            tolerance = max(1.0, _f32_spacing_dege7(a) + 1.0) if loose else 0.0
            if abs(a - b) > tolerance:
                return False
        return abs(self.z - other.z) <= tolerance_m


def _point_in_polygon(x: float, y: float, poly: Sequence[tuple[float, float]]) -> bool:
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside


def _nearest_on_segment(px: float, py: float, a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    t = 0.0 if length2 == 0 else min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / length2))
    return ax + t * dx, ay + t * dy


@dataclass(frozen=True)
class MissionArea:
    """The map's grid anchored on the Earth, with altitude limits and an optional geofence."""

    grid: Grid
    frame: GeoFrame
    min_altitude_m: float
    max_altitude_m: float
    geofence_m: tuple[tuple[float, float], ...] = ()
    """Geofence polygon in the local frame (``(x_m, y_m)`` vertices), empty for none."""

    @classmethod
    def with_geofence(cls, grid: Grid, frame: GeoFrame, min_altitude_m: float, max_altitude_m: float,
                      geofence_deg: Sequence[tuple[float, float]]) -> MissionArea:
        """An area whose geofence is given as ``(lat_deg, lon_deg)`` vertices."""
        local = tuple(frame.to_local(lat, lon) for lat, lon in geofence_deg)
        return cls(grid, frame, min_altitude_m, max_altitude_m, local)

    def to_local(self, lat_deg: float, lon_deg: float, relative_alt_m: float) -> Position:
        x, y = self.frame.to_local(lat_deg, lon_deg)
        return (x, y, relative_alt_m)

    def to_geodetic(self, position_m: Position) -> tuple[float, float, float]:
        """``(lat_deg, lon_deg, relative_alt_m)``."""
        lat, lon = self.frame.to_geodetic(position_m[0], position_m[1])
        return (lat, lon, float(position_m[2]))

    def in_geofence(self, x_m: float, y_m: float) -> bool:
        return not self.geofence_m or _point_in_polygon(x_m, y_m, self.geofence_m)

    def is_valid(self, position_m: Position, tolerance_m: float = 1e-6) -> bool:
        """Inside the map, within the altitude limits and inside the geofence (all finite)."""
        x, y, z = (float(v) for v in position_m)
        if not all(math.isfinite(v) for v in (x, y, z)):
            return False
        w, h = self.grid.width_m, self.grid.height_m
        if not (-tolerance_m <= x <= w + tolerance_m and -tolerance_m <= y <= h + tolerance_m):
            return False
        if not (self.min_altitude_m - tolerance_m <= z <= self.max_altitude_m + tolerance_m):
            return False
        return self.in_geofence(x, y)

    def clip(self, position_m: Position) -> Position:
        """The nearest valid position: clamped to the map and altitude limits, then pulled inside the geofence.

        A non-finite coordinate is replaced by the map's centre (x, y) or the lower altitude limit (z).
        """
        x, y, z = (float(v) for v in position_m)
        w, h = self.grid.width_m, self.grid.height_m
        x = min(max(x if math.isfinite(x) else w / 2, 0.0), w)
        y = min(max(y if math.isfinite(y) else h / 2, 0.0), h)
        z = min(max(z if math.isfinite(z) else self.min_altitude_m, self.min_altitude_m), self.max_altitude_m)
        if not self.in_geofence(x, y):
            x, y = self._into_geofence(x, y)
        return (x, y, z)

    def _into_geofence(self, x: float, y: float) -> tuple[float, float]:
        poly = self.geofence_m
        candidates = [_nearest_on_segment(x, y, poly[i], poly[(i + 1) % len(poly)]) for i in range(len(poly))]
        bx, by = min(candidates, key=lambda p: math.hypot(p[0] - x, p[1] - y))
        # Step from the boundary towards the fence's centroid until strictly inside (and inside the map).
        cx, cy = float(np.mean([p[0] for p in poly])), float(np.mean([p[1] for p in poly]))
        for step in (_INSIDE_EPS_M, 0.01, 0.1, 0.5, 1.0):
            d = math.hypot(cx - bx, cy - by) or 1.0
            px, py = bx + (cx - bx) * step / d, by + (cy - by) * step / d
            if _point_in_polygon(px, py, poly) and self.grid.contains(px, py):
                return px, py
        return cx, cy

    # --- mission items ------------------------------------------------------------------------------------------
    def waypoint_item(self, position_m: Position, hold_s: float = 0.0, acceptance_m: float = 0.0) -> MissionItem:
        """``NAV_WAYPOINT`` at a local position (``GLOBAL_RELATIVE_ALT_INT``)."""
        lat, lon, alt = self.to_geodetic(position_m)
        return MissionItem(MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, param1=hold_s,
                           param2=acceptance_m, x=round(lat * 1e7), y=round(lon * 1e7), z=round(alt, 3))

    def position_of(self, item: MissionItem) -> Position:
        """Local position of a global-frame item (inverse of :meth:`waypoint_item` up to degE7 rounding)."""
        return self.to_local(item.x / 1e7, item.y / 1e7, item.z)


def camera_item() -> MissionItem:
    """``DO_DIGICAM_CONTROL`` with shoot = 1: the camera fires when the preceding waypoint is reached."""
    return MissionItem(MAV_CMD_DO_DIGICAM_CONTROL, MAV_FRAME_MISSION, x=1)


def speed_item(speed_m_s: float) -> MissionItem:
    """``DO_CHANGE_SPEED`` to a ground speed; throttle (param3) -1 = unchanged."""
    return MissionItem(MAV_CMD_DO_CHANGE_SPEED, MAV_FRAME_MISSION, param1=SPEED_TYPE_GROUNDSPEED,
                       param2=speed_m_s, param3=-1.0)


def takeoff_item(area: MissionArea, position_m: Position) -> MissionItem:
    """``NAV_TAKEOFF`` to the altitude of ``position_m`` above the given position."""
    lat, lon, alt = area.to_geodetic(position_m)
    return MissionItem(MAV_CMD_NAV_TAKEOFF, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                       x=round(lat * 1e7), y=round(lon * 1e7), z=round(alt, 3))


def hold_item(area: MissionArea, position_m: Position, hold_s: float) -> MissionItem:
    """``NAV_LOITER_TIME`` of ``hold_s`` seconds at ``position_m``."""
    lat, lon, alt = area.to_geodetic(position_m)
    return MissionItem(MAV_CMD_NAV_LOITER_TIME, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, param1=hold_s,
                       x=round(lat * 1e7), y=round(lon * 1e7), z=round(alt, 3))


END_ACTIONS = ("RTL", "LAND", "LOITER")
END_COMMANDS = {"RTL": MAV_CMD_NAV_RETURN_TO_LAUNCH, "LAND": MAV_CMD_NAV_LAND, "LOITER": MAV_CMD_NAV_LOITER_UNLIM}
"""The mission item's command of each end action."""


def end_item(action: str, area: MissionArea, last_m: Position) -> MissionItem:
    """The mission's last item: ``RTL`` (return to launch), ``LAND`` or ``LOITER`` (unlimited) at ``last_m``."""
    if action == "RTL":
        return MissionItem(MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_FRAME_MISSION)
    lat, lon, alt = area.to_geodetic(last_m)
    command = END_COMMANDS.get(action)
    if command is None:
        raise ValueError(f"mission: end action must be one of {', '.join(END_ACTIONS)}, got {action!r}")
    return MissionItem(command, MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=round(lat * 1e7), y=round(lon * 1e7),
                       z=0.0 if action == "LAND" else round(alt, 3))
