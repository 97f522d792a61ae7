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

:class:`Safety` is the service's side of it: the gate on its current state, hand-over (the vehicle armed in
``handover.mode`` with the companion's mission, checked by download; or ``MAV_CMD_USER_1`` from a ground station)
and takeover (a mode the companion did not ask for, a disarm, a failsafe).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from companion.geo import MissionArea, MissionItem
from companion.mav import FAILSAFE_STATES, MAV_CMD_DO_SET_MODE, MAV_CMD_USER_1
from companion.mission import CommandLong
from companion.protocol import STEERING
from companion.vehicle import VehicleState
from planning.problem import Position

if TYPE_CHECKING:
    from companion.service import Service

_CHECK_AGAIN_S = 0.25
"""Seconds (the service's clock) between hand-over checks whose mission download failed."""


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
    if vehicle.system_status in FAILSAFE_STATES:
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


class Safety:
    """Hand-over, takeover and the safety gate for the service's current state."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self.requested_modes: set[str] = set()
        """Modes the companion asked for: entering them is not a takeover."""
        self.user_handover = False
        """A ground station asked for the hand-over (MAV_CMD_USER_1); taken once the vehicle is airborne."""
        self.checked_mode: str | None = None
        """The mode in which the vehicle's mission was last checked for an automatic hand-over."""
        self.switch_mode_pending = False
        """Handed over by command: switch to ``handover.mode`` once the mission is on the vehicle."""
        self._check_after_s = 0.0
        """A failed hand-over check is not tried again before this (the service's clock)."""
        self._last_refusal: tuple[str, str] | None = None

    # --- the gate -------------------------------------------------------------------------------------------
    def gate(self, positions: list[Position]) -> str | None:
        """``None`` when the companion may send ``positions`` (and steer) now, else why not."""
        svc = self.svc
        v, now, link = svc.vehicle, svc.clock(), svc.config.link
        if not v.multicopter:
            return f"vehicle type {v.type_name} is not a multicopter"
        if svc.state == "passive":
            return preflight_gate(v, now, heartbeat_timeout_s=link.heartbeat_timeout_s,
                                  link_open=svc.link.is_open, positions_m=positions, area=svc.area,
                                  airborne_altitude_m=svc.config.handover.airborne_altitude_m)
        if svc.state not in ("active", "ending"):
            return f"companion is {svc.state}"
        return flight_gate(v, now, handed_mode=svc.config.handover.mode, requested_modes=self.requested_modes,
                           heartbeat_timeout_s=link.heartbeat_timeout_s, link_open=svc.link.is_open,
                           positions_m=positions, area=svc.area)

    def steering_refused(self, command: CommandLong) -> str | None:
        """Why a steering command may not go out now (``None``: it may, or it does not steer)."""
        if command.command not in STEERING:
            return None
        why = self.gate([])
        return None if why is None else f"safety gate closed: {why}"

    def refused(self, action: str, why: str) -> None:
        """Count a gate refusal; log and announce it when the reason changes (not on every loop pass)."""
        self.svc.record.gate_refusals += 1
        if self._last_refusal != (action, why):
            self._last_refusal = (action, why)
            self.svc.event("gate_refused", action=action, reason=why)
            self.svc.announce(f"{action} refused: {why}", "warning")

    # --- takeover -------------------------------------------------------------------------------------------
    def takeover_reason(self) -> str | None:
        """Why the companion must let go now (``None``: it keeps the vehicle)."""
        svc = self.svc
        v, h = svc.vehicle, svc.config.handover
        if not v.armed:
            return "vehicle disarmed"
        if v.system_status in FAILSAFE_STATES:
            return "autopilot failsafe"
        mode = v.mode
        if mode == h.mode:
            self.requested_modes.intersection_update({svc.config.mission.end_action})
            return None
        if mode not in self.requested_modes:
            return f"pilot took over (mode {mode})"
        return None

    def let_go(self) -> None:
        """Passive again: no hand-over pending, nothing the companion asked for counts any more."""
        self.checked_mode = None
        self.user_handover = False
        self.switch_mode_pending = False
        self.requested_modes.clear()

    # --- hand-over ------------------------------------------------------------------------------------------
    def command_long(self, msg: Any) -> None:
        """A COMMAND_LONG to the companion: MAV_CMD_USER_1 (param1 = 1) from a ground station asks for the
        hand-over; it is acknowledged (accepted only when passive, on a multicopter, with that trigger)."""
        svc = self.svc
        if msg.command != MAV_CMD_USER_1 or msg.target_system not in (0, svc.link.system_id) or \
                msg.target_component not in (0, svc.config.link.component_id):
            return
        if not svc.vehicle.may_command(msg):
            svc.vehicle.dropped["MAV_CMD_USER_1 not from a ground station"] += 1
            return
        accepted = svc.state == "passive" and int(msg.param1) == 1 and svc.vehicle.multicopter and \
            svc.config.handover.trigger in ("user_command", "either")
        svc.link.send(svc.link.mav.command_ack_encode(MAV_CMD_USER_1, 0 if accepted else 1))
        if accepted:
            self.user_handover = True
            svc.event("handover_request", source_system=msg.get_srcSystem())

    def handover(self) -> None:
        """Passive, the vehicle flying or starting its mission: hand over when it is time (by command, or the
        vehicle in ``handover.mode`` with the companion's mission)."""
        svc = self.svc
        h = svc.config.handover
        if self.user_handover and svc.mission.flying():
            self.user_handover = False
            self._take_over_by_command()
            return
        if svc.vehicle.mode != h.mode:
            self.checked_mode = None
            return
        if h.trigger != "user_command" and svc.record.waypoints:
            self._check_handover()

    def take_back_after_sync(self) -> None:
        """Passive just now after a resync (a link loss, a restart) in the middle of this mission: when the
        resync's own download showed the companion's mission and the vehicle flies it in the hand-over mode, hand
        over on that download instead of asking for the mission a second time. On a 20 %-loss link that second
        download kept the companion passive for 8-40 s of the vehicle's time (22 reconnects of the stand-in at
        10x, 25 December), while the vehicle's hold ran out unattended and its budget was not watched."""
        svc = self.svc
        h, v, r = svc.config.handover, svc.vehicle, svc.record
        if r.budget_start_s is None or r.finished or h.trigger == "user_command" or not svc.mission.flying() or \
                v.mode != h.mode or not svc.uploads.vehicle_items or not svc.mission.is_mine(svc.uploads.vehicle_items):
            return
        self.checked_mode = v.mode
        self.activate(f"handed over in {h.mode}")

    def activate(self, reason: str) -> None:
        """Handed over: ``active``. Waypoints committed but not on the vehicle (a resumed mission, a takeover
        mid-upload) go up now, not only with the next plan: the planner may still be starting, and the vehicle
        would hover meanwhile."""
        svc = self.svc
        self.requested_modes.clear()
        svc.set_state("active", reason)
        svc.event("handover", reason=reason, mode=svc.vehicle.mode, start_m=svc.record.start_m)
        r, items, mine = svc.record, svc.uploads.vehicle_items, svc.mission.mine()
        # Also when the vehicle holds less than was confirmed (an upload cut by a link loss, half-written).
        half_written = items is not None and len(items) > 0 and mine is not None and \
            not mine.matches(items, svc.area, svc.profile)
        svc.uploads.wanted = r.uploaded_waypoints < len(r.waypoints) or half_written

    def _take_over_by_command(self) -> None:
        """MAV_CMD_USER_1 in flight: plan from here, upload, then switch to the hand-over mode."""
        svc = self.svc
        start = svc.mission.start_position()
        if start is None:
            return
        if not svc.record.waypoints:
            svc.record.start_m = start
        mode = svc.vehicle.mode
        self.activate("handed over by MAV_CMD_USER_1")
        if mode is not None:
            self.requested_modes.add(mode)  # until the switch to the hand-over mode is done
        self.requested_modes.add(svc.config.handover.mode)
        self.switch_mode_pending = True
        svc.uploads.wanted = bool(svc.record.waypoints)

    def switch_mode_when_uploaded(self) -> None:
        """After a hand-over by command: ``DO_SET_MODE handover.mode`` once the first upload has landed."""
        svc = self.svc
        if self.switch_mode_pending and svc.protocol.transfer is None and not svc.uploads.wanted \
                and svc.record.uploaded_waypoints > 0:
            self.switch_mode_pending = False
            svc.protocol.queue_command(MAV_CMD_DO_SET_MODE, svc.profile.mode_params(svc.config.handover.mode))

    def _check_handover(self) -> None:
        """The vehicle is in the hand-over mode: download its mission, and hand over if it is the companion's
        (once per entry into the mode; again when the download was lost)."""
        svc = self.svc
        mode = svc.config.handover.mode
        if self.checked_mode == svc.vehicle.mode or svc.clock() < self._check_after_s:
            return
        self.checked_mode = svc.vehicle.mode

        def downloaded(items: list[MissionItem] | None) -> None:
            if items is None:
                # Lost on a lossy link, not an answer: check again on the next pass (only a mission that is
                # not the companion's refuses the hand-over in this mode).
                # Not at once: a refusal comes back at once, and ArduCopter refuses (MISSION_ACK DENIED) for as
                # long as it still receives an upload that a link loss cut off (8 s of its time, then "Mission
                # upload timeout"): asked again in a loop, that was ~150 downloads and log records a second.
                self.checked_mode = None
                self._check_after_s = svc.clock() + _CHECK_AGAIN_S
                svc.event("handover_check_failed", reason="mission download failed; downloading again")
                return
            svc.uploads.vehicle_items = items
            if svc.mission.is_mine(items) and svc.vehicle.mode == mode:
                self.activate(f"handed over in {mode}")
            else:
                mine = svc.mission.mine()
                diff = None if mine is None else mine.first_difference(items, svc.area, svc.profile)
                svc.event("handover_refused", reason="the vehicle's mission is not the companion's",
                          first_difference=diff)

        svc.protocol.download(downloaded)
