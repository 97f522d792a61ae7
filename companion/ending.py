"""The end of a mission: when it begins, and the end action commanded until the vehicle takes it.

The end begins when nothing affordable is left and the queue is flown, when the budget is spent (the queued
waypoints are dropped), or when the vehicle began its end action by itself (its hold ran out before the next
upload landed). In ``ending`` the end action (``mission.end_action``) is sent as ``DO_SET_MODE`` through the
safety gate, again every ``mission.end_timeout_s``, until COMMAND_ACK accepts it or the mode changes; a takeover
meanwhile also finishes the mission. A vehicle that began its end-action item in the mission mode (ArduPilot
flies a mission's RTL item in AUTO) is commanded nothing: with ``mission.resume_after_end_action`` off (the
default) the mission ends there (``ending`` until the images already heard are fused, then ``done``) and the
vehicle is left to fly its end action, as PX4 does in AUTO.RTL.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from companion.geo import END_COMMANDS
from companion.mav import MAV_CMD_DO_SET_MODE, MAV_CMD_NAV_LAST
from companion.mission import CommandLong, Outcome

if TYPE_CHECKING:
    from companion.service import Service


FLYING_ITS_END_ITEM = "the vehicle flies its mission's end-action item"
"""Why a mission ends when the vehicle began its end-action item in the mission mode."""


class EndAction:
    """The service's way out of ``active``: into ``ending``, then ``done``."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self._sent_s: float | None = None
        self._passed_end_s: float | None = None
        self._flying_it = False
        """The vehicle flies its mission's end-action item by itself: nothing to command."""

    def reset(self) -> None:
        """A new mission: nothing sent, the last waypoint not passed."""
        self._sent_s = None
        self._passed_end_s = None
        self._flying_it = False

    def begin(self, reason: str, at_last_image: bool = True, mission_time_s: float | None = None) -> None:
        svc = self.svc
        svc.record.mission_time_s = svc.budget.mission_time_at_end(at_last_image) if mission_time_s is None \
            else mission_time_s
        svc.event("end_action", action=svc.config.mission.end_action, mission_time_s=svc.record.mission_time_s)
        self._sent_s = None
        self._flying_it = False
        svc.safety.requested_modes.add(svc.config.mission.end_action)
        svc.set_state("ending", reason)

    def began_by_itself(self) -> bool:
        """A takeover seen while active: is it the vehicle flying its own end action? Then the mission is over
        (said so, and finished once the vehicle is down); ``False``: a real takeover."""
        svc = self.svc
        v = svc.vehicle
        if not self._at_own_end():
            return False
        # Not a takeover: the hold ran out before the next upload landed (a slow, lossy link) and the vehicle
        # flew its mission's end action by itself. The mission is over; say so and finish.
        self.begin(f"the vehicle began the end action by itself (hold of {svc.config.mission.hold_s:g} s over "
                   f"before the next upload landed)")
        if not v.armed:
            svc.finish("the vehicle landed after its own end action")
        return True

    def _at_own_end(self) -> bool:
        """The vehicle is at its mission's end-action item, in the end mode or down already."""
        svc = self.svc
        v = svc.vehicle
        return svc.mission.at_end_item and (not v.armed or v.mode == svc.config.mission.end_action)

    def flying_own_end_item(self) -> bool:
        """The vehicle flies its mission's end-action item in the mission mode (ArduPilot's RTL item runs in
        AUTO), and ``mission.resume_after_end_action`` is off, so that is the mission's end.

        Judged from the vehicle's items as the companion knows them (``uploads.vehicle_items``) at MISSION_CURRENT:
        the end action's command there, or a DO item at the index where the vehicle was last seen at its end item
        (ArduPilot reports its current NAV command; after a write that put a camera item at that index, it still
        runs the end item it held before, and is not taken back from it). Never while an upload is in flight: the
        vehicle's items are being rewritten then, and a vehicle flying the new waypoints at the indices of the old
        hold and end item is not ending (on a 20 %-loss link that ended missions early, with no hover before).
        A vehicle at an index beyond the items known holds a longer mission than the companion knows: not its
        end. Items unknown (after a failed upload): the end item's index as the companion counts its mission."""
        svc = self.svc
        v = svc.vehicle
        if svc.config.mission.resume_after_end_action or not v.armed or v.mode != svc.config.handover.mode:
            return False
        if svc.protocol.transfer is not None:
            return False
        items, current = svc.uploads.vehicle_items, v.mission_current
        if current is None:
            return False
        if items is None:
            # Unknown items: the end item's own index as counted, exactly. A vehicle flying waypoints that landed
            # unconfirmed is further on (a new waypoint takes the old hold's index, the next one the index after
            # the old end: two items a waypoint), so "at or past the end" was taken for the end on a lossy link.
            on_board = svc.mission.on_board()
            return on_board is not None and current == on_board.end_seq(svc.profile)
        if not 0 <= current < len(items):
            return False
        command = items[current].command
        return command == END_COMMANDS[svc.config.mission.end_action] or (
            command > MAV_CMD_NAV_LAST and svc.mission.end_seen_at(current))

    def left_to_its_end_item(self) -> bool:
        """Active, each pass: has the vehicle begun its mission's end-action item by itself, in the mission mode
        (the hold ran out before the next upload landed)? Then the mission is over and the vehicle is left to fly
        it (``mission.resume_after_end_action`` off): ``True``, the service ending (:meth:`poll` finishes it)."""
        svc = self.svc
        if svc.record.budget_start_s is None or not self.flying_own_end_item():
            return False
        self._left_to_fly_it(f"the vehicle began the end action by itself (hold of {svc.config.mission.hold_s:g} s "
                             f"over before the next upload landed)")
        return True

    def _left_to_fly_it(self, why: str) -> None:
        """The mission is over where the vehicle flies its end-action item: ``ending`` with nothing to command,
        until the images already heard are fused (:meth:`poll`)."""
        self.begin(why)
        self._flying_it = True

    def began_while_away(self, when: str = "while the link was lost") -> bool:
        """After a link loss, once the vehicle's state is learnt again (and each pass after that until it is
        handed over again, ``when`` "since the resync"): is this mission over? It is when its budget ran out
        meanwhile, or when the vehicle began the mission's end action by itself (its hold ran out; in the end
        mode, down already, or flying the end-action item in the mission mode with
        ``mission.resume_after_end_action`` off). Then the end is begun (and the mission finished at once if the
        vehicle has landed) and ``True`` returned; ``False``: the companion goes on as after any reconnect
        (passive, then the hand-over check)."""
        svc = self.svc
        v = svc.vehicle
        svc.mission.note_end_item()
        began = f"the vehicle began the end action by itself {when}"
        if svc.budget.left_s() <= 0:
            self._end_of_budget(f"budget spent {when}", svc.config.problem.budget_s)
        elif self._at_own_end():
            self.begin(began)
        elif self.flying_own_end_item():
            self._left_to_fly_it(began)
            return True
        else:
            return False
        if not v.armed:
            svc.finish(f"the vehicle landed {when}")
        return True

    def budget_spent(self) -> None:
        """Out of time (late uploads, a lossy link): the queued waypoints are dropped, the end action is now."""
        svc = self.svc
        spent_at_s = svc.budget.elapsed_s()  # before the images below are fused: the mission ended now
        # An image already received counts first: it often comes in the same read as the telemetry that shows the
        # budget spent (the vehicle reached its waypoint just in time).
        for _ in range(len(svc.fusion.pending)):
            svc.fusion.poll(svc.clock())
            svc.fusion.collect(wait=True)
        self._end_of_budget("budget spent", spent_at_s)

    def _end_of_budget(self, why: str, mission_time_s: float) -> None:
        """The budget is gone: drop the queued waypoints, stop planning, begin the end action now."""
        svc = self.svc
        svc.mission.give_up_waypoints(why)
        if not svc.record.planning_done:
            svc.replanner.end_planning(0.0)
        self.begin(why, at_last_image=False, mission_time_s=mission_time_s)

    def when_flown(self) -> None:
        """Planning is done and the vehicle holds the whole mission: end once every waypoint is measured, or once
        the vehicle went past its last one and a late image (or its frame) had time to arrive."""
        svc, r = self.svc, self.svc.record
        if r.next_waypoint >= len(r.waypoints):
            self.begin("budget spent" if r.waypoints else "nothing affordable to measure")
        elif svc.mission.flying_to() >= len(r.waypoints):
            if self._passed_end_s is None:
                self._passed_end_s = svc.clock()
            elif svc.clock() - self._passed_end_s > svc.config.sensing.frame_timeout_s \
                    and not svc.fusion.pending and not svc.fusion.busy:
                svc.mission.give_up_waypoints(None)
                self.begin("budget spent", at_last_image=False)

    def poll(self, now: float) -> None:
        """``ending``, each pass: done once the vehicle is in the end mode, else (re)send it through the gate."""
        svc = self.svc
        end_mode = svc.config.mission.end_action
        if self._flying_it:
            # The vehicle flies its end-action item by itself: the images heard before it (or held through a
            # reconnect) are fused, then the waypoints it will not fly are missed and the mission finished.
            if not svc.fusion.pending and not svc.fusion.busy:
                svc.mission.give_up_waypoints("the vehicle began its end action")
                svc.finish(FLYING_ITS_END_ITEM)
            return
        if svc.vehicle.mode == end_mode:
            svc.finish("end action confirmed by the mode change")
            return
        why = svc.safety.takeover_reason()
        if why is not None:
            svc.finish(f"{why} during the end action")
            return
        if self._sent_s is not None and now - self._sent_s < svc.config.mission.end_timeout_s:
            return
        why = svc.safety.gate([])
        if why is not None:
            svc.safety.refused("end action", why)
            return
        self._sent_s = now

        def done(c: CommandLong) -> None:
            if c.outcome is Outcome.DONE and svc.state == "ending":
                svc.finish("end action confirmed by COMMAND_ACK")

        svc.protocol.queue_command(MAV_CMD_DO_SET_MODE, svc.profile.mode_params(end_mode), done)
