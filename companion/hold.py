"""The hold is a dead man's timer, not an upload deadline: while the companion works, it does not run out.

Every mission ends with ``NAV_LOITER_TIME(hold_s)`` at its last waypoint (:mod:`companion.missionplan`). A
vehicle that reaches it before the next upload lands waits there; once ``hold_s`` is up it begins the end action
by itself, and that ends the mission. That is right when the companion is gone (its link cut, or itself killed),
but on a slow, lossy link a live companion's upload can take longer than the hold: at 20 % loss each way on the
stand-in, at 1×, 2 of 5 missions of 80 s ended that way after 4–5 images (``benchmarks/lossy_link.py``).

So on ArduPilot, while the service is active and has more of the mission to send, :class:`HoldKeeper` restarts
the hold: ``DO_SET_MISSION_CURRENT`` to the hold item each time the vehicle has waited ``hold_s`` / 4 there since
it arrived or the last restart was answered. Unanswered, it is sent again every ``hold_s`` / 10 of the vehicle's
time and queued again once its retries are spent, so that about eight sends fit in what is left of the hold (at
20 % loss each way one send in three gets no answer; the first version, at ``hold_s`` / 2 with four sends, lost a
hold in about one mission in fifty). The real ArduCopter restarts a ``NAV_LOITER_TIME`` it is flying on that
command (measured). The command is a steering command: it passes the safety gate, and a takeover, a failsafe or a
link loss stops it with everything else. Also while an upload is in flight: ArduPilot writes items in place as
they arrive, so the item at the hold's index is still the hold (restarted) or already the next waypoint, which the
upload makes current once it lands anyway. The risk in the second case: the vehicle flies that waypoint at once
and may run on into a copy of the end item not yet overwritten (seen once in about fifty 80 s missions at 20 %
loss on the stand-in at 10×: it flew its RTL and landed, and the mission ended there). Not restarting while an
upload writes the hold's index avoids that but lets slow uploads run the hold out: over the same 40 missions
(seeds 400–439) 2 ended under 60 s with it and none without, 9.2 images against 10.2 on average.

PX4 answers the command UNSUPPORTED and keeps its timer (measured), so there the hold is as uploaded
(``profile.restarts_hold``). ``mission.keep_hold: false`` turns it off.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from companion.mav import (
    MAV_CMD_DO_SET_MISSION_CURRENT,
    MAV_CMD_MISSION_START,
    MAV_CMD_NAV_LAST,
    MAV_CMD_NAV_LOITER_TIME,
    MISSION_STATE_COMPLETE,
    MISSION_STATE_NOT_STARTED,
)
from companion.mission import CommandLong, MissionUpload, Outcome

if TYPE_CHECKING:
    from companion.service import Service


class HoldKeeper:
    """Restarts the vehicle's hold while the companion still has waypoints for it."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self._seq: int | None = None
        """The hold item the vehicle was last seen at."""
        self._since_s: float | None = None
        """When (autopilot time) the vehicle was first seen at it, or its restart was last answered."""
        self._sent_s = 0.0
        """When (autopilot time) the restart in flight was last sent."""

    def reset(self) -> None:
        self._seq = None
        self._since_s = None

    def poll(self) -> None:
        """Active, each pass: restart the hold when the vehicle has waited a quarter of it and more is to come."""
        svc = self.svc
        now = svc.autopilot_clock.now()
        seq = self._at_hold()
        if seq is None or now is None:
            self.reset()
            return
        if seq != self._seq or self._since_s is None:
            self._seq, self._since_s = seq, now
            return
        hold_s = svc.config.mission.hold_s
        mine = self._in_flight()
        if mine is not None:
            # Unanswered for a tenth of the hold (vehicle time): sent again now. The command's own retry
            # (``link.command_timeout_s``, wall seconds) is ten times as long in the vehicle's time at 10×, longer
            # than what is left of the hold (seen at 20 % loss: one lost command, and the vehicle left for home).
            if now - self._sent_s >= hold_s / 10:
                mine.expire()
                self._sent_s = now
            return
        waited_s = now - self._since_s
        if waited_s < hold_s / 4 or not self._more_to_come() or not self._quiet():
            return
        if svc.safety.gate([]) is not None:
            return
        self._sent_s = now

        def answered(c: CommandLong) -> None:
            if c.outcome is Outcome.DONE and self._seq == seq:
                at = svc.autopilot_clock.now()
                self._since_s = at if at is not None else now
                svc.event("hold_restarted", item=seq, waited_s=waited_s, sends=c.sends)

        svc.protocol.queue_command(MAV_CMD_DO_SET_MISSION_CURRENT, (float(seq),), answered)

    def _in_flight(self) -> CommandLong | None:
        """This keeper's restart, sent and not answered yet."""
        c = self.svc.protocol.command
        if c is None or c.command != MAV_CMD_DO_SET_MISSION_CURRENT or self._seq is None \
                or int(c.params[0]) != self._seq:
            return None
        return c

    def _at_hold(self) -> int | None:
        """The vehicle's sequence number when it is flying a hold, armed, in the hand-over mode, and restarting it
        is on; else ``None``. A hold is the one ``NAV_LOITER_TIME`` of a companion mission: at MISSION_CURRENT
        in the vehicle's items as known (unknown after a failed upload: at the hold's index as counted), or in
        the upload in flight (whose items may have landed already, their
        final ACK lost: on a 20 %-loss link the vehicle reached that upload's hold, one waypoint further on than
        the companion counted, and left it for its RTL item unrestarted)."""
        svc = self.svc
        v, m = svc.vehicle, svc.config.mission
        if not m.keep_hold or m.hold_s <= 0 or v.profile is None or not svc.profile.restarts_hold:
            return None
        current = v.mission_current
        if not v.armed or v.mode != svc.config.handover.mode or current is None:
            return None
        known = svc.uploads.vehicle_items
        if current == self._seq and (known is None or current >= len(known)):
            # Still at the hold it was seen at, and nothing known says that index holds another item now (an
            # upload that failed after its items landed leaves them unknown): the vehicle runs the command it
            # began there until it reports another item.
            return current
        if known is None:
            # Unknown since a failed upload: the hold's index as the companion counts its mission.
            on_board = svc.mission.on_board()
            if on_board is not None and current == on_board.tail_seq(svc.profile):
                return current
        transfer = svc.protocol.transfer
        for items in (known, transfer.items if isinstance(transfer, MissionUpload) else None):
            if items is not None and 0 <= current < len(items) and items[current].command == MAV_CMD_NAV_LOITER_TIME:
                return current
        return None

    def _more_to_come(self) -> bool:
        """Budget is left, and the companion is planning or has waypoints the vehicle does not hold yet."""
        svc = self.svc
        r = svc.record
        if r.budget_start_s is None or svc.budget.left_s() <= 0:
            return False
        return not r.planning_done or r.uploaded_waypoints < len(r.waypoints) or svc.uploads.wanted

    def _quiet(self) -> bool:
        """No ``DO_SET_MISSION_CURRENT`` in flight or queued (a restart, or the jump after an upload)."""
        p = self.svc.protocol
        if p.command is not None and p.command.command == MAV_CMD_DO_SET_MISSION_CURRENT:
            return False
        return MAV_CMD_DO_SET_MISSION_CURRENT not in p.queued_commands


class MissionRestarter:
    """Sets a finished mission going again when it has grown.

    A mission whose end the vehicle never got is flown to its last item and then finished: ArduCopter hovers
    there in AUTO, MISSION_CURRENT's ``mission_state`` COMPLETE. A whole upload cut by a link loss leaves such a
    mission (ArduCopter writes an upload's items as they arrive: the new mission's first items, no hold or end
    action after them; ``benchmarks/cut_upload_probe.py``). An upload that appends to it does not make the vehicle
    go on, and ``DO_SET_MISSION_CURRENT`` alone only sets the index (``mission_state`` NOT_STARTED);
    ``MAV_CMD_MISSION_START`` (0, 0) then flies it from there (all measured on the real ArduCopter). So on
    ArduPilot, active, nothing else in flight: a vehicle airborne in the hand-over mode with its mission COMPLETE
    and a NAV item after MISSION_CURRENT in the items as known gets ``DO_SET_MISSION_CURRENT`` to that item and
    ``MAV_CMD_MISSION_START``; one NOT_STARTED gets the start alone. At most once every 2 s of the vehicle's time.
    """

    RETRY_S = 2.0

    def __init__(self, service: Service) -> None:
        self.svc = service
        self._sent_s: float | None = None

    def poll(self) -> None:
        svc = self.svc
        v, p = svc.vehicle, svc.protocol
        if v.profile is None or svc.profile.atomic_upload or v.mission_state not in (MISSION_STATE_COMPLETE,
                                                                                  MISSION_STATE_NOT_STARTED):
            return
        if p.transfer is not None or p.command is not None or p.queued_commands:
            return
        items, current, now = svc.uploads.vehicle_items, v.mission_current, svc.autopilot_clock.now()
        if not items or current is None or now is None or v.mode != svc.config.handover.mode or \
                not svc.mission.flying():
            return
        if self._sent_s is not None and now - self._sent_s < self.RETRY_S:
            return
        target = None
        if v.mission_state == MISSION_STATE_COMPLETE:
            target = next((s for s in range(current + 1, len(items)) if items[s].command <= MAV_CMD_NAV_LAST), None)
            if target is None:
                return  # nothing after it yet: the next upload brings it
        if svc.safety.gate([]) is not None:
            return
        self._sent_s = now
        if target is not None:
            p.queue_command(MAV_CMD_DO_SET_MISSION_CURRENT, (float(target),))
        p.queue_command(MAV_CMD_MISSION_START, (0.0, 0.0))
        svc.event("mission_restarted", state=v.mission_state, current=current, target=target)
