"""The hold is a dead man's timer, not an upload deadline: while the companion works, it does not run out.

Every mission ends with ``NAV_LOITER_TIME(hold_s)`` at its last waypoint (:mod:`companion.missionplan`). A
vehicle that reaches it before the next upload lands waits there; once ``hold_s`` is up it begins the end action
by itself, and that ends the mission. That is right when the companion is gone (its link cut, or itself killed),
but on a slow, lossy link a live companion's upload can take longer than the hold: at 20 % loss each way on the
stand-in, at 1×, 2 of 5 missions of 80 s ended that way after 4–5 images (``benchmarks/lossy_link.py``).

So on ArduPilot, while the service is active and has more of the mission to send, :class:`HoldKeeper` restarts
the hold: ``DO_SET_MISSION_CURRENT`` to the hold item each time the vehicle has waited ``hold_s`` / 2 there (the
real ArduCopter restarts a ``NAV_LOITER_TIME`` it is flying on that command, measured). The command is a
steering command: it passes the safety gate, and a takeover, a failsafe or a link loss stops it with everything
else. Also while an upload is in flight: ArduPilot writes its mission in place as the items arrive, so the item
at the hold's index is either still the hold (restarted) or already the next waypoint, which the upload makes
current once it lands anyway (``DO_SET_MISSION_CURRENT`` to the first new waypoint); only then the vehicle
starts it a little earlier. PX4 answers the command UNSUPPORTED and keeps its timer
(measured), so there the hold is as uploaded (``profile.restarts_hold``). ``mission.keep_hold: false`` turns it
off.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from companion.mav import MAV_CMD_DO_SET_MISSION_CURRENT, MAV_CMD_NAV_LOITER_TIME

if TYPE_CHECKING:
    from companion.service import Service


class HoldKeeper:
    """Restarts the vehicle's hold while the companion still has waypoints for it."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self._seq: int | None = None
        """The hold item the vehicle was last seen at."""
        self._since_s: float | None = None
        """When (autopilot time) the vehicle was first seen at it, or it was last restarted."""

    def reset(self) -> None:
        self._seq = None
        self._since_s = None

    def poll(self) -> None:
        """Active, each pass: restart the hold when the vehicle has waited half of it and more is to come."""
        svc = self.svc
        now = svc.autopilot_clock.now()
        seq = self._at_hold()
        if seq is None or now is None:
            self.reset()
            return
        if seq != self._seq or self._since_s is None:
            self._seq, self._since_s = seq, now
            return
        waited_s = now - self._since_s
        if waited_s < svc.config.mission.hold_s / 2 or not self._more_to_come() or not self._quiet():
            return
        if svc.safety.gate([]) is not None:
            return
        self._since_s = now
        svc.event("hold_restarted", seq=seq, waited_s=waited_s)
        svc.protocol.queue_command(MAV_CMD_DO_SET_MISSION_CURRENT, (float(seq),))

    def _at_hold(self) -> int | None:
        """The vehicle's sequence number when it is flying the hold of the mission it holds, armed, in the
        hand-over mode, and restarting it is on; else ``None``."""
        svc = self.svc
        v, r, m = svc.vehicle, svc.record, svc.config.mission
        if not m.keep_hold or m.hold_s <= 0 or v.profile is None or not svc.profile.restarts_hold:
            return None
        if not v.armed or v.mode != svc.config.handover.mode or v.mission_current is None:
            return None
        on_board = svc.mission.mine(r.uploaded_waypoints)
        if on_board is None or v.mission_current != on_board.tail_seq(svc.profile):
            return None
        items = svc.uploads.vehicle_items
        if items is not None and (v.mission_current >= len(items)
                                  or items[v.mission_current].command != MAV_CMD_NAV_LOITER_TIME):
            return None
        return v.mission_current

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
