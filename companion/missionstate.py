"""Where the companion's mission stands: its mission as the vehicle should hold it, the waypoint the vehicle is
flying to, the queue ahead of it, where planning starts, and whether the vehicle is at the end-action item.

Queries over the service's record, vehicle and config; the one thing :class:`MissionState` keeps is the
end-item latch (:meth:`MissionState.note_end_item`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from companion.geo import MissionItem
from companion.missionplan import CompanionMission
from planning.problem import Position

if TYPE_CHECKING:
    from companion.service import Service


class MissionState:
    """The service's current mission, as the parts ask about it."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self.at_end_item = False
        """The vehicle is at (or was last seen at) its mission's end-action item."""
        self._end_seen_seq: int | None = None
        """The vehicle was last seen (armed, in the hand-over mode) at its mission's end-action item."""

    def reset(self) -> None:
        """A new mission: not at any end item."""
        self.at_end_item = False
        self._end_seen_seq = None

    def mine(self, waypoints: int | None = None) -> CompanionMission | None:
        """The companion's mission: all its waypoints, or the first ``waypoints`` (as far as the vehicle holds
        it, with ``record.uploaded_waypoints``)."""
        svc = self.svc
        r = svc.record
        kept = r.waypoints if waypoints is None else r.waypoints[:waypoints]
        if not kept:
            return None
        m = svc.config.mission
        speed = svc.config.problem.flight.max_speed_m_s if m.set_speed else None
        return CompanionMission(tuple(kept), m.end_action, r.takeoff_m, m.hold_s, speed, m.acceptance_radius_m)

    def on_board(self) -> CompanionMission | None:
        """The companion's mission as far as the vehicle holds it (``record.uploaded_waypoints``)."""
        return self.mine(self.svc.record.uploaded_waypoints)

    def is_mine(self, items: list[MissionItem] | None) -> bool:
        """Whether a mission downloaded from the vehicle is the companion's, or an earlier or half-written
        version of it (:meth:`CompanionMission.accepts`)."""
        svc = self.svc
        mine = self.mine()
        return mine is not None and items is not None and mine.accepts(items, svc.area, svc.profile)

    def flying(self) -> bool:
        v = self.svc.vehicle
        return v.armed and v.airborne(self.svc.config.handover.airborne_altitude_m)

    def flying_to(self) -> int:
        """The waypoint the vehicle is flying to (or at), from MISSION_CURRENT and the measured images."""
        svc = self.svc
        r, current = svc.record, svc.vehicle.mission_current
        mission = self.mine()
        k = r.next_waypoint
        if mission is not None and current is not None and r.budget_start_s is not None:
            if current >= mission.tail_seq(svc.profile):
                return max(k, len(r.waypoints))
            at = mission.waypoint_of_seq(current, svc.profile)
            if at is not None:
                k = max(k, at)
        return k

    @property
    def queue_depth(self) -> int:
        """``planner.queue_depth``, raised to what the autopilot needs (ArduPilot: 2)."""
        svc = self.svc
        depth = svc.config.planner.queue_depth
        return max(depth, svc.profile.min_queue_depth) if svc.vehicle.profile is not None else depth

    def queued_ahead(self) -> int:
        """Committed waypoints beyond the one the vehicle is flying to."""
        return len(self.svc.record.waypoints) - self.flying_to() - 1

    def start_position(self) -> Position | None:
        """Where planning starts: the vehicle clipped into the area, at the top lattice altitude on the ground."""
        svc = self.svc
        p = svc.vehicle.position
        if p is None:
            return None
        x, y, z = svc.area.to_local(p.lat_deg, p.lon_deg, p.relative_alt_m)
        top = max(svc.problem.config.altitudes_m)
        return svc.area.clip((x, y, z if self.flying() else top))

    def note_end_item(self) -> None:
        """Active, each pass: whether the vehicle is at the end-action item of the mission it holds."""
        svc = self.svc
        current = svc.vehicle.mission_current
        on_board = self.on_board()
        at_end = on_board is not None and current is not None and current >= on_board.end_seq(svc.profile)
        if at_end:
            self._end_seen_seq = current
        # Sticky until the vehicle reports another item: an upload that lands after the vehicle began its end
        # action moves the end item further on, but the vehicle is still flying the old one (ArduCopter does not
        # leave an RTL item for a write; measured on the real firmware).
        self.at_end_item = at_end or (self._end_seen_seq is not None and current == self._end_seen_seq)

    def end_seen_at(self, seq: int) -> bool:
        """Whether the vehicle was last seen at its mission's end-action item at sequence number ``seq``."""
        return self._end_seen_seq is not None and self._end_seen_seq == seq

    def give_up_waypoints(self, reason: str | None) -> None:
        """The waypoints not measured yet will not be: each is logged as ``waypoint_missed``."""
        svc = self.svc
        r = svc.record
        for missed in range(r.next_waypoint, len(r.waypoints)):
            svc.event("waypoint_missed", index=missed, **({} if reason is None else {"reason": reason}))
        r.next_waypoint = len(r.waypoints)
