"""The companion's mission and how it lands on the vehicle: item layout, and what a replan must upload.

A companion mission is, in flight order: an optional ``NAV_TAKEOFF`` (missions started on the ground), then for
each measurement position a ``NAV_WAYPOINT`` followed by a camera item, then the end action. On ArduPilot a home
placeholder comes first (item 0 is home there). Sequence numbers on the vehicle::

    seq(waypoint k) = first_seq + takeoff + 2k,   seq(camera k) = seq(waypoint k) + 1,
    seq(end) = first_seq + takeoff + 2n            (first_seq = 1 on ArduPilot, 0 on PX4)

A replan only ever appends: the waypoints already sent (flown, or queued ahead of the vehicle) stay, the end
item moves behind the new ones. So old and new missions share a prefix, and the vehicle keeps flying the item it
is on while the new mission is written. :func:`plan_upload` decides what to send: nothing when the missions are
equal; on ArduPilot a partial write of the changed range when the length is unchanged, else the whole mission;
and which item must become current when the vehicle is already at or past the first changed item (it reached
the old end while the plan was late): ``DO_SET_MISSION_CURRENT`` after the upload on ArduPilot, the ``current``
flag inside the atomic upload on PX4.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.geo import (
    MAV_CMD_NAV_WAYPOINT,
    MissionArea,
    MissionItem,
    camera_item,
    end_item,
    takeoff_item,
)
from companion.profiles import AutopilotProfile
from planning.problem import Position


@dataclass(frozen=True)
class CompanionMission:
    """Measurement positions (local frame) in flight order, an optional takeoff, and the end action."""

    waypoints_m: tuple[Position, ...]
    end_action: str = "RTL"
    takeoff_m: Position | None = None
    """Climb here first with NAV_TAKEOFF (only for missions uploaded on the ground)."""

    def extended(self, positions_m: tuple[Position, ...]) -> CompanionMission:
        return CompanionMission(self.waypoints_m + tuple(positions_m), self.end_action, self.takeoff_m)

    def _offset(self, profile: AutopilotProfile) -> int:
        return profile.first_seq + (1 if self.takeoff_m is not None else 0)

    def seq_of_waypoint(self, k: int, profile: AutopilotProfile) -> int:
        """Vehicle sequence number of waypoint ``k``'s NAV_WAYPOINT."""
        return self._offset(profile) + 2 * k

    def end_seq(self, profile: AutopilotProfile) -> int:
        return self._offset(profile) + 2 * len(self.waypoints_m)

    def waypoint_of_seq(self, seq: int, profile: AutopilotProfile) -> int | None:
        """Index of the waypoint whose NAV_WAYPOINT or camera item is at ``seq``, ``None`` for other items."""
        k, _ = divmod(seq - self._offset(profile), 2)
        return k if seq >= self._offset(profile) and k < len(self.waypoints_m) else None

    def items(self, area: MissionArea, profile: AutopilotProfile) -> list[MissionItem]:
        """The mission as the vehicle stores it (ArduPilot: with the home placeholder at 0)."""
        out: list[MissionItem] = []
        if profile.home_is_item0:
            # Placeholder: ArduPilot keeps its own home in item 0 whatever is uploaded there.
            out.append(area.waypoint_item((0.0, 0.0, 0.0)))
        if self.takeoff_m is not None:
            out.append(takeoff_item(area, self.takeoff_m))
        for p in self.waypoints_m:
            out += [area.waypoint_item(p), camera_item()]
        last = self.waypoints_m[-1] if self.waypoints_m else (self.takeoff_m or (0.0, 0.0, area.min_altitude_m))
        out.append(end_item(self.end_action, area, last))
        return out

    def matches(self, downloaded: list[MissionItem], area: MissionArea, profile: AutopilotProfile) -> bool:
        """Whether a mission downloaded from the vehicle is this one (ArduPilot's item 0 is not compared)."""
        mine = self.items(area, profile)
        if len(downloaded) != len(mine):
            return False
        skip = 1 if profile.home_is_item0 else 0
        return all(a.same_as(b) for a, b in zip(mine[skip:], downloaded[skip:], strict=True))


@dataclass(frozen=True)
class UploadPlan:
    """What to send to turn the vehicle's mission into ``items``."""

    items: tuple[MissionItem, ...]
    """The whole new mission as the vehicle will store it."""
    partial: tuple[int, int] | None
    """``(start, end)`` inclusive: write only this range (ArduPilot, unchanged length); ``None``: whole mission."""
    set_current: int | None
    """Sequence number that must become current, ``None`` to leave the vehicle's current item alone."""
    first_changed: int

    @property
    def items_sent(self) -> int:
        return len(self.items) if self.partial is None else self.partial[1] - self.partial[0] + 1


def plan_upload(profile: AutopilotProfile, old: list[MissionItem] | None, new: list[MissionItem],
                vehicle_current: int | None) -> UploadPlan | None:
    """The cheapest safe upload from ``old`` (what the vehicle has; ``None`` if unknown) to ``new``.

    ``vehicle_current`` is the vehicle's current sequence number (MISSION_CURRENT), ``None`` if unknown.
    Returns ``None`` when nothing has to change.
    """
    skip = profile.first_seq if profile.home_is_item0 else 0
    if old is not None and len(old) == len(new) and all(
            a.same_as(b) for a, b in zip(old[skip:], new[skip:], strict=True)):
        return None
    first = skip
    if old is not None:
        while first < min(len(old), len(new)) and old[first].same_as(new[first]):
            first += 1
    partial = None
    if old is not None and not profile.atomic_upload and len(old) == len(new):
        last = len(new) - 1
        while last > first and old[last].same_as(new[last]):
            last -= 1
        partial = (first, last)
    set_current = None
    if vehicle_current is not None and old is not None and vehicle_current >= first:
        nav = [s for s in range(first, len(new)) if new[s].command == MAV_CMD_NAV_WAYPOINT]
        set_current = nav[0] if nav else first
    return UploadPlan(tuple(new), partial, set_current, first)
