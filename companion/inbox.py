"""What arrives on the link, and where each message goes.

Every message is shown to the vehicle state first (:class:`companion.vehicle.VehicleState`: it binds the vehicle,
drops junk and foreign traffic and turns a camera event into a capture). A message it rejected goes no further;
the others go to the autopilot clock (TIMESYNC), the hand-over commands (COMMAND_LONG from a ground station), the
log (the autopilot's STATUSTEXT), the protocol runner (mission transfers, COMMAND_ACK), the flight parameters
(PARAM_VALUE) and, for a capture, fusion.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from companion.state import MISSION_RESTART_TEXT
from companion.vehicle import text_of

if TYPE_CHECKING:
    from companion.service import Service


class Inbox:
    """The service's message dispatch."""

    def __init__(self, service: Service) -> None:
        self.svc = service

    def handle(self, msg: Any, now: float) -> None:
        svc = self.svc
        vehicle = svc.vehicle
        kind = msg.get_type()
        was_known, reboots = vehicle.known, vehicle.reboots
        capture = vehicle.handle(msg, now)
        for notice in vehicle.pop_notices():
            svc.event(notice.kind, **notice.payload)
            if notice.text is not None:
                svc.announce(notice.text, "warning")
        if vehicle.rejected:
            return
        if not was_known and vehicle.known:
            self._vehicle_found()
            for early in vehicle.pop_early():  # its camera events from before it was bound
                self.handle(early, now)
        if vehicle.reboots != reboots:
            svc.autopilot_clock.reset()
            svc.flight.forget()
            svc.event("autopilot_reboot")
        if kind == "TIMESYNC":
            svc.autopilot_clock.handle(msg, now)
        elif kind == "COMMAND_LONG":
            svc.safety.command_long(msg)
        elif kind == "STATUSTEXT" and vehicle.is_autopilot(msg):
            text = text_of(msg.text)
            svc.event("autopilot_statustext", severity=int(msg.severity), text=text)
            if text.startswith(MISSION_RESTART_TEXT) and svc.record.budget_start_s is not None:
                svc.record.mission_restarts += 1
        svc.protocol.handle(msg, now)
        svc.flight.handle(msg)
        if capture is not None:
            svc.fusion.add(capture, now)

    def _vehicle_found(self) -> None:
        svc = self.svc
        v = svc.vehicle
        assert v.system_id is not None
        if svc.config.link.system_id is None:
            svc.link.set_system_id(v.system_id)
        svc.event("vehicle", autopilot=svc.profile.name, system_id=v.system_id, component_id=v.component_id,
                  type=v.type_name)
        if not v.multicopter:
            svc.event("vehicle_type_refused", type=v.type_name, reason="not a multicopter: staying passive")
            svc.announce(f"{v.type_name} is not a multicopter: passive", "warning")
