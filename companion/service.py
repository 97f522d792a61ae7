"""The onboard service: hand-over, safety gate, and the replanning loop over MAVLink (DESIGN §6).

States (each change is logged and announced to the GCS as STATUSTEXT)::

    connecting ─ heartbeat ─▶ syncing ─ rates requested, position, mission downloaded ─▶ passive ─ hand-over ─▶ active
        ▲                                                                                  ▲   │                 │
        └─────────────────── autopilot heartbeat lost (> 3 s) from any state ◀─────────────┘   takeover,     budget
                                                                                               disarm,       spent
                                                                                               failsafe ◀────┤
                                                                                  done ◀─ end action ─ ending

- **passive**: nothing is commanded; the companion sends its heartbeat, TIMESYNC and rate requests only. Before
  take-off it may upload the first mission (``handover.preflight_upload``) for the operator to start.
- **hand-over** (``handover.trigger``): armed in ``handover.mode`` (on the ground as the mission starts, or
  airborne) with the companion's mission (checked by downloading it); or ``MAV_CMD_USER_1`` (param1 = 1) from
  the GCS while armed and airborne, after which the companion uploads its mission and asks for ``handover.mode``
  itself.
- **active**: each camera event → measurement → Kalman update; the planner runs in a worker thread from the last
  queued waypoint (where the vehicle will be when the plan is ready), with the remaining budget
  ``B − reserve − (elapsed on the autopilot's clock + flight time of the queued legs)``, while the vehicle flies
  the queue. Its waypoint is clipped to the area, passed by the safety gate, appended and uploaded (only what
  changed, see :mod:`companion.missionplan`). A mode change the companion did not ask for, a disarm or a
  failsafe is a takeover: back to passive.
- **ending**: nothing affordable is left and the queue is flown: the end action is commanded (``DO_SET_MODE``)
  until COMMAND_ACK accepts it or the mode changes. **done**: the summary is logged; once the vehicle is down
  and disarmed the next flight starts a new mission (the service keeps running).

The budget clock starts when the vehicle leaves the take-off item of the companion's mission (or at hand-over
without one). Hover wait: autopilot time during which the vehicle had reached its last queued waypoint and the
next one was not uploaded yet.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion import readout
from companion.announcer import Announcer, AutopilotClock
from companion.budget import Budget
from companion.config import CompanionConfig
from companion.ending import EndAction
from companion.flightparams import FlightSource
from companion.fusion import Fusion
from companion.geo import MissionArea
from companion.hold import HoldKeeper, MissionRestarter
from companion.housekeeping import Housekeeping
from companion.inbox import Inbox
from companion.link import Link, load_signing_key
from companion.missionfiles import MissionFiles
from companion.missionlog import MissionLogWriter
from companion.missionstate import MissionState
from companion.planner_host import PlannerHost
from companion.profiles import AutopilotProfile
from companion.protocol import ProtocolRunner
from companion.replanner import Replanner
from companion.safety import Safety
from companion.sdnotify import Notifier
from companion.sensing import SensingSource
from companion.state import MissionRecord, find_resumable
from companion.status.snapshot import StatusPublisher
from companion.uploads import Uploads
from companion.vehicle import VehicleState
from planning.problem import PlanningProblem


class Service:
    """One companion: a link, a vehicle, a map, a planner, a mission log; the state machine over them.

    The parts, each in its module: :class:`~companion.protocol.ProtocolRunner` (transfers, commands,
    ``cancel_all``), :class:`~companion.uploads.Uploads`, :class:`~companion.fusion.Fusion`,
    :class:`~companion.replanner.Replanner`, :class:`~companion.budget.Budget`,
    :class:`~companion.safety.Safety` (gate, hand-over, takeover), :class:`~companion.missionstate.MissionState`
    (the mission's queries), :class:`~companion.ending.EndAction` (into ``ending`` and ``done``),
    :class:`~companion.announcer.Announcer` and :class:`~companion.announcer.AutopilotClock`,
    :class:`~companion.inbox.Inbox` (message dispatch), :class:`~companion.housekeeping.Housekeeping` (timers),
    :class:`~companion.missionfiles.MissionFiles` (the log and record). Read-outs (summary, progress):
    :mod:`companion.readout`.
    """

    def __init__(self, config: CompanionConfig, sensing: SensingSource, *,
                 clock: Callable[[], float] = time.monotonic, notifier: Notifier | None = None,
                 on_progress: Callable[[dict[str, Any]], None] | None = None,
                 header_extra: dict[str, Any] | None = None) -> None:
        self.config = config
        self.sensing = sensing
        self.clock = clock
        self.notifier = notifier or Notifier()
        self.on_progress = on_progress
        self.problem = PlanningProblem(config.problem)
        self.area = MissionArea.with_geofence(config.area.grid, config.area.frame, config.area.min_altitude_m,
                                              config.area.max_altitude_m, config.area.geofence)
        self.planner_name = config.planner.name
        self.planner = PlannerHost(self.planner_name, config.problem, config.planner.settings,
                                   config.planner.isolation)
        self.vehicle = VehicleState(config.link.vehicle_system_id, config.link.gcs_system_ids,
                                    config.link.heartbeat_timeout_s)
        self.state = "connecting"
        self.stop_reason: str | None = None
        self.fatal_error: str | None = None
        """Set when the service cannot work at all (the planner cannot be built); :meth:`run` returns."""
        self.header_extra = header_extra or {}
        self.log: MissionLogWriter
        self.record: MissionRecord

        key = load_signing_key(config.link.signing_key_file) if config.link.signing_key_file else None
        self.link = Link(config.link.connection, component_id=config.link.component_id,
                         system_id=config.link.system_id, signing_key=key,
                         reconnect_interval_s=config.link.reconnect_interval_s, clock=clock)
        self.autopilot_clock = AutopilotClock(self.link, self.vehicle, clock)
        self.announcer = Announcer(self.link, clock, config.log.statustext_interval_s)
        self.safety = Safety(self)
        self.protocol = ProtocolRunner(self.link, config.link, lambda: self.target, clock, self.event,
                                       self.safety.steering_refused)
        self.uploads = Uploads(self)
        self.fusion = Fusion(self)
        self.replanner = Replanner(self)
        self.budget = Budget(self)
        self.mission = MissionState(self)
        self.ending = EndAction(self)
        self.hold = HoldKeeper(self)
        self.restarter = MissionRestarter(self)
        self.flight = FlightSource(self)
        self.inbox = Inbox(self)
        self.housekeeping = Housekeeping(self)
        self.files = MissionFiles(self)
        self._stay_done = False
        """``run(until_landed=True)``: after the end action, wait in done for the landing instead of the next
        flight."""
        self._passes = 0
        """Loop passes so far; ``_state_pass``: the pass in which the state was last entered."""
        self._state_pass = 0
        self.previous_state = "connecting"
        """The state before this one; ``state_since_s``: when (local clock) this one was entered."""
        self.state_since_s = 0.0
        self.landed = False
        """The vehicle was seen down and disarmed after this mission was done."""

        state_dir = Path(config.log.state_dir)
        resumed = find_resumable(state_dir, config.as_mapping(), config.planner.name) if config.log.resume else None
        if resumed is None:
            self.files.open_new()
        else:
            self.files.resume(resumed)
        self.status_page = StatusPublisher()
        """What the operator's status page shows (companion.status); idle until a server attaches to it."""

    @property
    def log_dir(self) -> Path:
        return self.log.directory

    # ---------------------------------------------------------------------------------------------------------
    # running
    def run(self, until_done: bool = True, max_wall_s: float | None = None,
            stop: Callable[[], bool] | None = None, on_step: Callable[[], None] | None = None,
            until_landed: bool = False) -> dict[str, Any]:
        """Run the loop and return the summary; ``until_done``: return once the mission is done, and with
        ``until_landed`` only once the vehicle is also down and disarmed after its end action (RTL, LAND; a
        LOITER end action never lands, so done is enough there).

        ``on_step`` is called after every pass (the dry run steps its operator there).
        """
        start = time.monotonic()
        self._stay_done = until_done and until_landed and self.config.mission.end_action != "LOITER"
        try:
            while True:
                self.step(0.005)
                if on_step is not None:
                    on_step()
                if until_done and self.state == "done" and (not self._stay_done or self.landed):
                    break
                if self.fatal_error is not None:
                    self.stop_reason = self.fatal_error
                    break
                if stop is not None and stop():
                    self.stop_reason = "stopped"
                    break
                if max_wall_s is not None and time.monotonic() - start > max_wall_s:
                    self.stop_reason = f"gave up after {max_wall_s:g} s"
                    break
        finally:
            self.close()
        return readout.summary(self)

    def close(self) -> None:
        self.fusion.close()
        self.planner.close()
        self.link.close()
        self.log.close()
        self.notifier.stopping()

    def step(self, timeout_s: float) -> None:
        """One pass: read what arrived, then timers, the state machine, transfers, the planner, captures."""
        msgs = self.link.poll(timeout_s)
        now = self.clock()
        self._passes += 1
        self.housekeeping.ready()
        # Heartbeats first: a pilot's takeover anywhere in this batch ends every transfer before a request read
        # with it is answered (not one more item after the takeover's HEARTBEAT was read, whatever the order in
        # which the datagrams came; the .tlog logs them as read).
        beats = [msg for msg in msgs if msg.get_type() == "HEARTBEAT"]
        for msg in beats:
            self.inbox.handle(msg, now)
        if beats and self.state == "active":
            self._let_go_if_taken_over()
        for msg in msgs:
            if msg.get_type() != "HEARTBEAT":
                self.inbox.handle(msg, now)
        self.housekeeping.poll(now)
        self.flight.poll(now)
        if not self.planner.ready:
            self.replanner.ready()
        self._advance(now)
        self.protocol.poll(now)
        self.replanner.poll()
        self.fusion.poll(now)
        self.status_page.maybe_publish(self, now)

    # ---------------------------------------------------------------------------------------------------------
    # what the parts share
    @property
    def target(self) -> tuple[int, int]:
        assert self.vehicle.system_id is not None and self.vehicle.component_id is not None
        return (self.vehicle.system_id, self.vehicle.component_id)

    @property
    def profile(self) -> AutopilotProfile:
        assert self.vehicle.profile is not None
        return self.vehicle.profile

    def event(self, kind: str, **payload: Any) -> None:
        """Log one record of ``kind``, stamped with the autopilot's time."""
        self.log.append(kind, {"autopilot_time_s": self.autopilot_clock.now(), **payload})

    def announce(self, text: str, severity: str = "info", replan_note: bool = False) -> None:
        """STATUSTEXT "IPP: ..." to the GCS (:class:`~companion.announcer.Announcer`)."""
        self.announcer.announce(text, severity, replan_note)

    def set_state(self, state: str, reason: str) -> None:
        if state == self.state:
            return
        previous, self.state = self.state, state
        self._state_pass = self._passes
        self.previous_state, self.state_since_s = previous, self.clock()
        self.event("state", previous=previous, state=state, reason=reason)
        self.announce(f"{state}: {reason}", "warning" if previous == "active" and state != "ending" else "notice")
        self.notifier.status(f"{state}: {reason}")

    # ---------------------------------------------------------------------------------------------------------
    # the state machine
    def _advance(self, now: float) -> None:
        v = self.vehicle
        timeout_s = self.config.link.heartbeat_timeout_s
        if self.state != "connecting" and v.link_lost(now, timeout_s):
            self._lose_link(now)
        elif self.state == "connecting":
            if v.link_found(now, timeout_s):
                self.set_state("syncing", f"{self.profile.name} autopilot found")
                self._sync()
        elif self.state == "syncing":
            if self.protocol.transfer is None and v.position is not None and self.uploads.vehicle_items is not None:
                r = self.record
                if r.budget_start_s is not None and not r.finished and self.ending.began_while_away():
                    return  # the vehicle flew this mission's end action while the link was down: it is over
                self.set_state("passive", "vehicle state learnt")
                self.safety.take_back_after_sync()
        elif self.state == "passive":
            self._passive()
        elif self.state == "active":
            self._active()
        elif self.state == "ending":
            self.ending.poll(now)
        elif self.state == "done" and self._state_pass < self._passes and not v.armed and \
                not v.airborne(self.config.handover.airborne_altitude_m):
            # Not in the pass that finished the mission: a disarm seen in this pass's HEARTBEATs (read before the
            # state machine) finishes it there, and ``run(until_done=True)`` must see done before the next one.
            if not self.landed:
                self.landed = True
                self.event("landed", mode=v.mode)
            if self._stay_done:
                return
            self.files.next_mission()
            self.set_state("passive", "ready for the next flight")

    def _lose_link(self, now: float) -> None:
        self.set_state("connecting", f"autopilot link lost (silent {self.vehicle.silence_s(now):.1f} s, heartbeat "
                                      f"{self.vehicle.heartbeat_age_s(now):.1f} s old)")
        self.protocol.cancel_all("autopilot link lost", report=False)
        self.uploads.link_lost()
        self.safety.checked_mode = None
        if not self.link.connection.startswith("udp"):
            self.link.reopen()  # a stream or serial port may be half-dead; datagram sockets cannot be

    def _sync(self) -> None:
        """After (re)connection: request the rates again and learn the vehicle's mission by download."""
        r = self.record
        boot = self.vehicle.boot_time_s
        if r.budget_start_s is not None and boot is not None and boot < r.budget_start_s - 1.0:
            # The autopilot rebooted since this mission started: its flight is over.
            self.files.finish("autopilot rebooted since the mission started")
            self.files.next_mission()
        self.protocol.request_rates(self.profile.camera_messages)
        self.uploads.sync()
        self.flight.start(self.clock())

    # --- passive -----------------------------------------------------------------------------------------------
    def _passive(self) -> None:
        v, h, r = self.vehicle, self.config.handover, self.record
        if self.protocol.transfer is not None or self.planner.busy or not v.multicopter:
            return  # (not a multicopter: the companion only watches)
        if self._over_since_the_resync():
            return
        # Armed in the hand-over mode, the vehicle is starting the mission (ArduPilot AUTO climbs through the
        # NAV_TAKEOFF, PX4 arms in AUTO.MISSION): check it now, not once airborne, so a download slowed by a lossy
        # link does not make the first waypoints fly, and their images go unused, while the companion is passive.
        starting = v.armed and v.mode == h.mode and h.trigger != "user_command" and bool(r.waypoints)
        if not self.mission.flying() and not starting:
            self.safety.checked_mode = None
            self.safety.user_handover = False
            if h.preflight_upload and not v.armed and v.home is not None and r.budget_start_s is None \
                    and not v.airborne(h.airborne_altitude_m):
                if not r.waypoints:
                    self.replanner.preflight()
                elif r.uploaded_waypoints < len(r.waypoints) or self.uploads.wanted:
                    self.uploads.upload()
            return
        self.safety.handover()

    def _over_since_the_resync(self) -> bool:
        """Passive since a resync (after a link loss or a restart) with this mission begun and not finished, not
        handed over again yet: did the vehicle end it meanwhile? The same judgement as at the resync
        (:meth:`~companion.ending.EndAction.began_while_away`: the budget spent, the end action begun, or the
        vehicle down at its end item), each pass while the vehicle is disarmed, still in the hand-over mode, or in
        the end action's mode (PX4 flies its RTL item in AUTO.RTL); in any other mode it was taken over, and the
        hand-over check decides as ever. The hand-over check's
        download can take tens of seconds on a lossy link, and once the vehicle is down it is never made: a
        vehicle whose hold ran out meanwhile flew home and landed, and the mission stayed unfinished for good."""
        r, v = self.record, self.vehicle
        if self.previous_state != "syncing" or r.budget_start_s is None or r.finished:
            return False
        if v.armed and v.mode not in (self.config.handover.mode, self.config.mission.end_action):
            return False
        return self.ending.began_while_away("since the resync")

    # --- active ------------------------------------------------------------------------------------------------
    def _active(self) -> None:
        r = self.record
        if self._let_go_if_taken_over():
            return
        self.mission.note_end_item()
        if self.ending.left_to_its_end_item():
            return
        self.budget.start_when_due()
        busy = self.protocol.transfer is not None
        self.safety.switch_mode_when_uploaded()
        if self.uploads.wanted and not busy:
            self.uploads.upload()
        self.hold.poll()
        self.restarter.poll()
        if not r.planning_done and not self.planner.busy and self.mission.queued_ahead() < self.mission.queue_depth:
            self.replanner.plan_next()
        if self.mission.flying_to() >= r.uploaded_waypoints and r.waypoints and not r.planning_done:
            self.budget.hover_start(self.autopilot_clock.now())
        if r.budget_start_s is not None and self.budget.left_s() <= 0:
            self.ending.budget_spent()
        elif r.planning_done and self.protocol.transfer is None and not self.uploads.wanted:
            self.ending.when_flown()

    def _let_go_if_taken_over(self) -> bool:
        """Whether the companion has lost the vehicle (a takeover, a disarm, a failsafe); it goes passive at once
        unless the vehicle began the end action by itself."""
        why = self.safety.takeover_reason()
        if why is None:
            return False
        if not self.ending.began_by_itself():
            self._go_passive(why)
        return True

    def _go_passive(self, reason: str) -> None:
        # Not one more item or command after a takeover: the vehicle keeps the mission as far as it got (the next
        # hand-over's download sees it, and the next upload completes it).
        self.protocol.cancel_all(reason)
        self.uploads.wanted = False
        self.safety.let_go()
        self.set_state("passive", reason)

    def finish(self, reason: str) -> None:
        self.protocol.cancel_all(reason)
        self.set_state("done", reason)
        self.files.finish(reason)
        self.fusion.clear()
