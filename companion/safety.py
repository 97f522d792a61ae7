"""The safety gate in front of every command and mission upload the companion sends.

The gate is a pure check of what the companion knows; it answers ``None`` (go) or the reason it refuses, which
the service logs and announces. In flight (:func:`flight_gate`), all of these must hold:

- the autopilot's HEARTBEAT is fresh (age ≤ ``heartbeat_timeout_s``, 3 s by default) and the link is open;
- the vehicle is armed, in the mode it was handed over in (or in a mode the companion itself asked for), and
  not in a failsafe (``system_status`` CRITICAL or EMERGENCY);
- every position about to be sent is valid: finite, inside the map, within the altitude limits and inside the
  geofence.

Before flight (:func:`preflight_gate`, the mission an operator will start): fresh heartbeat, open link,
disarmed, on the ground, valid positions. Anything else is the pilot's business, and the companion stays out.
"""

from __future__ import annotations

from collections.abc import Iterable

from companion.geo import MissionArea
from companion.vehicle import VehicleState
from planning.problem import Position

MAV_STATE_CRITICAL = 5
MAV_STATE_EMERGENCY = 6


def _link_and_positions(vehicle: VehicleState, now_s: float, heartbeat_timeout_s: float, link_open: bool,
                        positions_m: Iterable[Position], area: MissionArea) -> str | None:
    if not link_open:
        return "link closed"
    age = vehicle.heartbeat_age_s(now_s)
    if age > heartbeat_timeout_s:
        return f"autopilot heartbeat {age:.1f} s old"
    for p in positions_m:
        if not area.is_valid(p):
            return f"waypoint ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) m outside the area, altitude limits or fence"
    return None


def flight_gate(vehicle: VehicleState, now_s: float, *, handed_mode: str, requested_modes: Iterable[str],
                heartbeat_timeout_s: float, link_open: bool, positions_m: Iterable[Position] = (),
                area: MissionArea) -> str | None:
    """``None`` when the companion may command the vehicle in flight, else why not."""
    why = _link_and_positions(vehicle, now_s, heartbeat_timeout_s, link_open, positions_m, area)
    if why is not None:
        return why
    if not vehicle.armed:
        return "vehicle disarmed"
    if vehicle.system_status in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY):
        return "autopilot in failsafe"
    mode = vehicle.mode
    if mode != handed_mode and mode not in set(requested_modes):
        return f"mode {mode} is not {handed_mode}"
    return None


def preflight_gate(vehicle: VehicleState, now_s: float, *, heartbeat_timeout_s: float, link_open: bool,
                   positions_m: Iterable[Position], area: MissionArea, airborne_altitude_m: float) -> str | None:
    """``None`` when a mission may be uploaded for the operator to start, else why not."""
    why = _link_and_positions(vehicle, now_s, heartbeat_timeout_s, link_open, positions_m, area)
    if why is not None:
        return why
    if vehicle.armed:
        return "vehicle armed"
    if vehicle.airborne(airborne_altitude_m):
        return "vehicle airborne"
    return None
