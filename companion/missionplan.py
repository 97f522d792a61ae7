"""The companion's mission and how it lands on the vehicle: item layout, and what a replan must upload.

A companion mission is, in flight order: an optional ``NAV_TAKEOFF`` (missions started on the ground), an
optional ``DO_CHANGE_SPEED`` to the planner's cruise speed (so that the vehicle flies the legs at the speed they
were costed at, not at its own WP_SPD / MPC_XY_CRUISE), then for each measurement position a ``NAV_WAYPOINT``
followed by a camera item, then a hold (``NAV_LOITER_TIME`` of ``hold_s`` at the last waypoint), then the end
action. On ArduPilot a home placeholder comes first (item 0 is home there). Sequence numbers on the vehicle::

    seq(waypoint k) = first_seq + takeoff + speed + 2k,   seq(camera k) = seq(waypoint k) + 1,
    seq(hold) = seq(waypoint n),   seq(end) = seq(hold) + 1   (first_seq = 1 on ArduPilot, 0 on PX4)

The hold is what makes a late plan harmless: a vehicle that reaches its last queued waypoint before the next one
is uploaded waits there (the hover wait) instead of starting the end action, which on PX4 would also leave the
mission mode. If the companion is gone for longer than ``hold_s``, the vehicle carries on with the end action by
itself. ``hold_s = 0`` leaves the hold out.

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
    MissionArea,
    MissionItem,
    camera_item,
    end_item,
    hold_item,
    speed_item,
    takeoff_item,
)
from companion.mav import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_DIGICAM_CONTROL,
    MAV_CMD_NAV_LOITER_TIME,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
)
from companion.profiles import AutopilotProfile
from planning.problem import Position

_BODY_COMMANDS = (MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_CHANGE_SPEED, MAV_CMD_NAV_WAYPOINT, MAV_CMD_DO_DIGICAM_CONTROL)


@dataclass(frozen=True)
class CompanionMission:
    """Measurement positions (local frame) in flight order, an optional takeoff, and the end action."""

    waypoints_m: tuple[Position, ...]
    end_action: str = "RTL"
    takeoff_m: Position | None = None
    """Climb here first with NAV_TAKEOFF (only for missions uploaded on the ground)."""
    hold_s: float = 0.0
    """Loiter this long at the last waypoint before the end action (0: no hold item)."""
    speed_m_s: float | None = None
    """Cruise speed set by a DO_CHANGE_SPEED before the first waypoint (``None``: the vehicle's own)."""
    acceptance_m: float = 0.0
    """Each NAV_WAYPOINT's acceptance radius (param2; 0: the autopilot's default, PX4 NAV_ACC_RAD = 2 m)."""

    def extended(self, positions_m: tuple[Position, ...]) -> CompanionMission:
        return CompanionMission(self.waypoints_m + tuple(positions_m), self.end_action, self.takeoff_m,
                                self.hold_s, self.speed_m_s, self.acceptance_m)

    def _offset(self, profile: AutopilotProfile) -> int:
        return profile.first_seq + (1 if self.takeoff_m is not None else 0) + (1 if self.speed_m_s else 0)

    def seq_of_waypoint(self, k: int, profile: AutopilotProfile) -> int:
        """Vehicle sequence number of waypoint ``k``'s NAV_WAYPOINT."""
        return self._offset(profile) + 2 * k

    def tail_seq(self, profile: AutopilotProfile) -> int:
        """Sequence number of the first item after the last camera item (the hold, or the end action)."""
        return self._offset(profile) + 2 * len(self.waypoints_m)

    def end_seq(self, profile: AutopilotProfile) -> int:
        return self.tail_seq(profile) + (1 if self.hold_s > 0 and self.waypoints_m else 0)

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
        if self.speed_m_s:
            out.append(speed_item(self.speed_m_s))
        for p in self.waypoints_m:
            out += [area.waypoint_item(p, acceptance_m=self.acceptance_m), camera_item()]
        if self.hold_s > 0 and self.waypoints_m:
            out.append(hold_item(area, self.waypoints_m[-1], self.hold_s))
        last = self.waypoints_m[-1] if self.waypoints_m else (self.takeoff_m or (0.0, 0.0, area.min_altitude_m))
        out.append(end_item(self.end_action, area, last))
        return out

    def accepts(self, downloaded: list[MissionItem], area: MissionArea, profile: AutopilotProfile) -> bool:
        """Whether the vehicle flies this mission, or an earlier or half-written version of it: its take-off,
        waypoint and camera items are a prefix of this mission's, and only holds and end actions (possibly
        repeated, as between the steps of a partial upload) follow, ending with the end action. On ArduPilot
        the end may be missing: it writes an upload's items as they arrive, so a whole upload cut by a link loss
        leaves the new mission's first items and nothing after them (the next upload completes it). Used to
        recognise the companion's mission after a reconnection or a restart (ArduPilot's item 0 is not
        compared)."""
        mine = self.items(area, profile)
        skip = 1 if profile.home_is_item0 else 0
        body = downloaded[skip:]
        n = 0
        while n < len(body) and body[n].command in _BODY_COMMANDS:
            n += 1
        if n == 0 or n > len(mine) - skip or any(not a.same_as(b) for a, b in zip(body[:n], mine[skip:skip + n],
                                                                                 strict=True)):
            return False
        tail, end = body[n:], mine[-1].command
        if not all(t.command in (end, MAV_CMD_NAV_LOITER_TIME) for t in tail):
            return False
        # Without its end action only where uploads are written live (a PX4 mission is replaced whole).
        return (bool(tail) and tail[-1].command == end) or not profile.atomic_upload

    def first_difference(self, downloaded: list[MissionItem], area: MissionArea, profile: AutopilotProfile
                         ) -> dict[str, object] | None:
        """Where a downloaded mission first differs from this one (for the log of a refused hand-over)."""
        mine = self.items(area, profile)
        skip = 1 if profile.home_is_item0 else 0
        for seq in range(skip, max(len(mine), len(downloaded))):
            a = mine[seq] if seq < len(mine) else None
            b = downloaded[seq] if seq < len(downloaded) else None
            if a is None or b is None or not a.same_as(b):
                return {"seq": seq, "companion": None if a is None else a.as_dict(),
                        "vehicle": None if b is None else b.as_dict()}
        return None

    def matches(self, downloaded: list[MissionItem], area: MissionArea, profile: AutopilotProfile) -> bool:
        """Whether a mission downloaded from the vehicle is this one (ArduPilot's item 0 is not compared)."""
        mine = self.items(area, profile)
        if len(downloaded) != len(mine):
            return False
        skip = 1 if profile.home_is_item0 else 0
        return all(a.same_as(b) for a, b in zip(mine[skip:], downloaded[skip:], strict=True))


@dataclass(frozen=True)
class UploadStep:
    """One transfer: after it the vehicle holds ``items``."""

    items: tuple[MissionItem, ...]
    """The whole mission as the vehicle stores it after this step."""
    partial: tuple[int, int] | None
    """``(start, end)`` inclusive: a MISSION_WRITE_PARTIAL_LIST of this range; ``None``: the whole mission."""

    @property
    def items_sent(self) -> int:
        return len(self.items) if self.partial is None else self.partial[1] - self.partial[0] + 1


@dataclass(frozen=True)
class UploadPlan:
    """What to send to turn the vehicle's mission into ``items``, in order."""

    steps: tuple[UploadStep, ...]
    set_current: int | None
    """Sequence number that must become current, ``None`` to leave the vehicle's current item alone."""
    first_changed: int

    @property
    def items(self) -> tuple[MissionItem, ...]:
        return self.steps[-1].items

    @property
    def items_sent(self) -> int:
        return sum(s.items_sent for s in self.steps)


def plan_upload(profile: AutopilotProfile, old: list[MissionItem] | None, new: list[MissionItem],
                vehicle_current: int | None, bursts: bool = True) -> UploadPlan | None:
    """The cheapest safe way from ``old`` (what the vehicle has; ``None`` if unknown) to ``new``.

    PX4, or an unknown or shorter old mission: one whole (MISSION_COUNT) upload. ArduPilot, which sends its
    uploads as bursts (``profile.burst_upload``): one transfer, since every transfer written in AUTO restarts the
    current waypoint once: a partial write of the changed range when the length is unchanged, else the whole
    mission. Without bursts (``bursts`` False: they are off on a lossy link): partial writes when they cost
    fewer messages than the whole mission (see
    :func:`_messages`). A partial write may end at most one item past the current end (ArduPilot's
    ``end_index ≤ count`` rule), so a mission that grows by ``g`` items first gets ``g`` one-item writes that
    append copies of its last item (the end action: the live mission always ends with it), then one write of the
    changed range. ``vehicle_current`` is the vehicle's current sequence number (MISSION_CURRENT), ``None`` if
    unknown. Returns ``None`` when nothing has to change.
    """
    skip = profile.first_seq if profile.home_is_item0 else 0
    if old is not None and len(old) == len(new) and all(
            a.same_as(b) for a, b in zip(old[skip:], new[skip:], strict=True)):
        return None
    first = skip
    if old is not None:
        while first < min(len(old), len(new)) and old[first].same_as(new[first]):
            first += 1
    set_current = None
    if vehicle_current is not None and old is not None and vehicle_current >= first:
        nav = [s for s in range(first, len(new)) if new[s].command == MAV_CMD_NAV_WAYPOINT]
        set_current = nav[0] if nav else first
    whole = UploadPlan((UploadStep(tuple(new), None),), set_current, first)
    if profile.atomic_upload or old is None or len(old) <= skip or len(new) < len(old):
        return whole
    last = len(new) - 1
    if profile.burst_upload and bursts:
        if len(new) != len(old):
            return whole
        while last > first and old[last].same_as(new[last]):
            last -= 1
        return UploadPlan((UploadStep(tuple(new), (first, last)),), set_current, first)
    steps = []
    live = list(old)
    while len(live) < len(new):
        live.append(live[-1])
        steps.append(UploadStep(tuple(live), (len(live) - 1, len(live) - 1)))
    while last > first and live[last].same_as(new[last]):
        last -= 1
    if first <= last:
        steps.append(UploadStep(tuple(new), (first, last)))
    partial = UploadPlan(tuple(steps), set_current, first)
    return partial if _messages(partial) < _messages(whole) else whole


def _messages(plan: UploadPlan) -> int:
    """Messages a plan costs on the link: per transfer the opening and the final ACK, per item its request and
    the item itself. What a slow or lossy link pays for."""
    return sum(2 + 2 * step.items_sent for step in plan.steps)
