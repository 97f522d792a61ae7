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

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from companion import readout
from companion.announcer import Announcer, AutopilotClock
from companion.budget import Budget
from companion.config import CompanionConfig
from companion.fusion import Fusion
from companion.geo import MissionArea, MissionItem
from companion.link import Link, Tlog, load_signing_key
from companion.mav import MAV_CMD_DO_SET_MODE
from companion.mission import CommandLong, Outcome
from companion.missionlog import MissionLogWriter, encode_array, read_log
from companion.missionplan import CompanionMission
from companion.planner_host import PlannerHost
from companion.profiles import AutopilotProfile
from companion.protocol import ProtocolRunner
from companion.replanner import Replanner
from companion.safety import Safety
from companion.sdnotify import Notifier
from companion.sensing import SensingSource
from companion.state import MISSION_RESTART_TEXT, MissionRecord, belief_digest, find_resumable, new_mission_dir
from companion.status.snapshot import StatusPublisher
from companion.uploads import Uploads
from companion.vehicle import VehicleState
from planning.problem import PlanningProblem, Position

_TLOG_FLUSH_S = 0.25


class Service:
    """One companion: a link, a vehicle, a map, a planner, a mission log; the state machine over them.

    The parts, each in its module: :class:`~companion.protocol.ProtocolRunner` (transfers, commands,
    ``cancel_all``), :class:`~companion.uploads.Uploads`, :class:`~companion.fusion.Fusion`,
    :class:`~companion.replanner.Replanner`, :class:`~companion.budget.Budget`,
    :class:`~companion.safety.Safety` (gate, hand-over, takeover), :class:`~companion.announcer.Announcer` and
    :class:`~companion.announcer.AutopilotClock`.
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
        self._header_extra = header_extra or {}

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

        state_dir = Path(config.log.state_dir)
        resumed = find_resumable(state_dir, config.as_mapping(), config.planner.name) if config.log.resume else None
        if resumed is None:
            self._open_new_log()
        else:
            self.log = MissionLogWriter(resumed.directory, fsync=config.log.fsync)
            self.record = resumed.record
            self.fusion.start_mission(read_log(resumed.directory))
            self.event("resume", measurements=self.record.measurements, waypoints=len(self.record.waypoints),
                       budget_start_s=self.record.budget_start_s, belief_sha256=belief_digest(self.record.belief),
                       pid=os.getpid())
        self._attach_tlog()

        self._next_heartbeat_s = 0.0
        self._next_watchdog_s = 0.0
        self._next_flush_s = 0.0
        self._ready_sent = False
        self._at_end_item = False
        self._end_seen_seq: int | None = None
        """The vehicle was last seen (armed, in the hand-over mode) at its mission's end-action item."""
        self._end_sent_s: float | None = None
        self._passed_end_s: float | None = None
        self._stay_done = False
        """``run(until_landed=True)``: after the end action, wait in done for the landing instead of the next
        flight."""
        self._landed = False
        """The vehicle was seen down and disarmed after this mission was done."""
        self.status_page = StatusPublisher()
        """What the operator's status page shows (companion.status); idle until a server attaches to it."""

    def _open_new_log(self) -> None:
        c = self.config
        header: dict[str, Any] = {
            "config": c.as_mapping(), "planner": c.planner.name,
            "grid": {"rows": c.area.rows, "cols": c.area.cols, "resolution_m": c.area.resolution_m},
            "gp": {"variance": c.problem.gp.variance, "lengthscale_m": c.problem.gp.lengthscale_m,
                   "mean": c.problem.gp.mean},
            **self._header_extra,
        }
        if self.sensing.truth is not None:
            header["truth"] = encode_array(np.asarray(self.sensing.truth))
        self.log = MissionLogWriter(new_mission_dir(Path(c.log.state_dir)), header, fsync=c.log.fsync)
        self.record = MissionRecord.fresh(self.problem.prior_belief())
        self._landed = False
        self.replanner.reset()
        self.budget.last_capture_s = None
        self.fusion.start_mission()

    def _attach_tlog(self) -> None:
        if self.link.tlog is not None:
            self.link.tlog.close()
        self.link.tlog = Tlog(self.log.tlog_path) if self.config.link.tlog else None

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
                if until_done and self.state == "done" and (not self._stay_done or self._landed):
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
        return self.summary()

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
        if not self._ready_sent:
            # systemd's Type=notify: up and heart-beating; the autopilot may come later (STATUS says so).
            self._ready_sent = True
            self.notifier.ready(f"{self.state}: waiting for the autopilot on {self.config.link.connection}")
        for msg in msgs:
            self._handle(msg, now)
        self._timers(now)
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

    def my_mission(self, waypoints: int | None = None) -> CompanionMission | None:
        """The companion's mission: all its waypoints, or the first ``waypoints`` (as far as the vehicle holds
        it, with ``record.uploaded_waypoints``)."""
        r = self.record
        kept = r.waypoints if waypoints is None else r.waypoints[:waypoints]
        if not kept:
            return None
        m = self.config.mission
        speed = self.config.problem.flight.max_speed_m_s if m.set_speed else None
        return CompanionMission(tuple(kept), m.end_action, r.takeoff_m, m.hold_s, speed, m.acceptance_radius_m)

    def flying(self) -> bool:
        return self.vehicle.armed and self.vehicle.airborne(self.config.handover.airborne_altitude_m)

    def flying_to(self) -> int:
        """The waypoint the vehicle is flying to (or at), from MISSION_CURRENT and the measured images."""
        r, current = self.record, self.vehicle.mission_current
        mission = self.my_mission()
        k = r.next_waypoint
        if mission is not None and current is not None and r.budget_start_s is not None:
            if current >= mission.tail_seq(self.profile):
                return max(k, len(r.waypoints))
            at = mission.waypoint_of_seq(current, self.profile)
            if at is not None:
                k = max(k, at)
        return k

    @property
    def queue_depth(self) -> int:
        """``planner.queue_depth``, raised to what the autopilot needs (ArduPilot: 2)."""
        depth = self.config.planner.queue_depth
        return max(depth, self.profile.min_queue_depth) if self.vehicle.profile is not None else depth

    def queued_ahead(self) -> int:
        """Committed waypoints beyond the one the vehicle is flying to."""
        return len(self.record.waypoints) - self.flying_to() - 1

    # ---------------------------------------------------------------------------------------------------------
    # messages and timers
    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        was_known, reboots = self.vehicle.known, self.vehicle.reboots
        capture = self.vehicle.handle(msg, now)
        for notice in self.vehicle.pop_notices():
            self.event(notice.kind, **notice.payload)
            if notice.text is not None:
                self.announce(notice.text, "warning")
        if self.vehicle.rejected:
            return
        if not was_known and self.vehicle.known:
            self._vehicle_found()
        if self.vehicle.reboots != reboots:
            self.autopilot_clock.reset()
            self.event("autopilot_reboot")
        if kind == "TIMESYNC":
            self.autopilot_clock.handle(msg, now)
        elif kind == "COMMAND_LONG":
            self.safety.command_long(msg)
        elif kind == "STATUSTEXT" and self.vehicle.is_autopilot(msg):
            text = _text(msg.text)
            self.event("autopilot_statustext", severity=int(msg.severity), text=text)
            if text.startswith(MISSION_RESTART_TEXT) and self.record.budget_start_s is not None:
                self.record.mission_restarts += 1
        self.protocol.handle(msg, now)
        if capture is not None:
            self.fusion.add(capture, now)

    def _vehicle_found(self) -> None:
        v = self.vehicle
        assert v.system_id is not None
        if self.config.link.system_id is None:
            self.link.set_system_id(v.system_id)
        self.event("vehicle", autopilot=self.profile.name, system_id=v.system_id, component_id=v.component_id,
                   type=v.type_name)
        if not v.multicopter:
            self.event("vehicle_type_refused", type=v.type_name, reason="not a multicopter: staying passive")
            self.announce(f"{v.type_name} is not a multicopter: passive", "warning")

    def _timers(self, now: float) -> None:
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + 1.0
            self.link.heartbeat()
        if now >= self._next_flush_s and self.link.tlog is not None:
            self._next_flush_s = now + _TLOG_FLUSH_S
            self.link.tlog.flush()
        self.autopilot_clock.poll(now)
        interval = self.notifier.watchdog_interval_s()
        if interval is not None and now >= self._next_watchdog_s:
            self._next_watchdog_s = now + interval
            self.notifier.watchdog()
        # (or saying which vehicle to fly, when two autopilots are heard)
        self.announcer.poll(now, self.vehicle.known or len(self.vehicle.candidates) > 1)

    def _set_state(self, state: str, reason: str) -> None:
        if state == self.state:
            return
        previous, self.state = self.state, state
        self.event("state", previous=previous, state=state, reason=reason)
        self.announce(f"{state}: {reason}", "warning" if previous == "active" and state != "ending" else "notice")
        self.notifier.status(f"{state}: {reason}")

    # ---------------------------------------------------------------------------------------------------------
    # the state machine
    def _advance(self, now: float) -> None:
        v = self.vehicle
        # The link is lost when the autopilot falls silent. A late HEARTBEAT alone (two lost in a row on a lossy
        # link) only closes the safety gate until the next one arrives.
        lost = v.silence_s(now) > self.config.link.heartbeat_timeout_s or \
            v.heartbeat_age_s(now) > 2 * self.config.link.heartbeat_timeout_s
        if self.state != "connecting" and lost:
            self._lose_link(now)
        elif self.state == "connecting":
            if v.known and not lost:
                self._set_state("syncing", f"{self.profile.name} autopilot found")
                self._sync()
        elif self.state == "syncing":
            if self.protocol.transfer is None and v.position is not None and self.uploads.vehicle_items is not None:
                self._set_state("passive", "vehicle state learnt")
        elif self.state == "passive":
            self._passive()
        elif self.state == "active":
            self._active()
        elif self.state == "ending":
            self._ending(now)
        elif self.state == "done" and not v.armed and not v.airborne(self.config.handover.airborne_altitude_m):
            if not self._landed:
                self._landed = True
                self.event("landed", mode=v.mode)
            if self._stay_done:
                return
            self.log.close()
            self._open_new_log()
            self._attach_tlog()
            self._set_state("passive", "ready for the next flight")

    def _lose_link(self, now: float) -> None:
        self._set_state("connecting", f"autopilot link lost (silent {self.vehicle.silence_s(now):.1f} s, heartbeat "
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
            self._finish_log("autopilot rebooted since the mission started")
            self._open_new_log()
            self._attach_tlog()
        self.protocol.request_rates(self.profile.camera_messages)

        def synced(items: list[MissionItem] | None) -> None:
            mine = self.my_mission()
            same = mine is not None and items is not None and mine.accepts(items, self.area, self.profile)
            self.event("synced", items=None if items is None else len(items), companion_mission=same)
            self.uploads.vehicle_items = [] if items is None else items  # unknown: "not the companion's"

        self.protocol.download(synced)

    # --- passive -----------------------------------------------------------------------------------------------
    def _passive(self) -> None:
        v, h, r = self.vehicle, self.config.handover, self.record
        if self.protocol.transfer is not None or self.planner.busy or not v.multicopter:
            return  # (not a multicopter: the companion only watches)
        # Armed in the hand-over mode, the vehicle is starting the mission (ArduPilot AUTO climbs through the
        # NAV_TAKEOFF, PX4 arms in AUTO.MISSION): check it now, not once airborne, so a download slowed by a lossy
        # link does not make the first waypoints fly, and their images go unused, while the companion is passive.
        starting = v.armed and v.mode == h.mode and h.trigger != "user_command" and bool(r.waypoints)
        if not self.flying() and not starting:
            self.safety.checked_mode = None
            self.safety.user_handover = False
            if h.preflight_upload and not v.armed and v.home is not None and r.budget_start_s is None \
                    and not v.airborne(h.airborne_altitude_m):
                if not r.waypoints:
                    self._preflight()
                elif r.uploaded_waypoints < len(r.waypoints) or self.uploads.wanted:
                    self.uploads.upload()
            return
        self.safety.handover()

    def activate(self, reason: str) -> None:
        self.safety.requested_modes.clear()
        self._set_state("active", reason)
        self.event("handover", reason=reason, mode=self.vehicle.mode, start_m=self.record.start_m)
        # Waypoints committed but not on the vehicle (a resumed mission, a takeover mid-upload) go up now, not
        # only with the next plan: the planner may still be starting, and the vehicle would hover meanwhile.
        self.uploads.wanted = self.record.uploaded_waypoints < len(self.record.waypoints)

    def start_position(self) -> Position | None:
        """Where planning starts: the vehicle clipped into the area, at the top lattice altitude on the ground."""
        p = self.vehicle.position
        if p is None:
            return None
        x, y, z = self.area.to_local(p.lat_deg, p.lon_deg, p.relative_alt_m)
        top = max(self.problem.config.altitudes_m)
        return self.area.clip((x, y, z if self.flying() else top))

    def _preflight(self) -> None:
        start = self.start_position()
        if start is None or self.planner.busy or not self.replanner.ready():
            return  # (the worker may still be starting: plan, and log it, once it is ready)
        r = self.record
        r.start_m = start
        r.takeoff_m = start if self.config.mission.takeoff else None
        self.event("preflight", start_m=list(start), takeoff_m=None if r.takeoff_m is None else list(start))
        self.replanner.plan_next()

    # --- active ------------------------------------------------------------------------------------------------
    def _active(self) -> None:
        v, r = self.vehicle, self.record
        why = self.safety.takeover_reason()
        if why is not None:
            if self._at_end_item and (not v.armed or v.mode == self.config.mission.end_action):
                # Not a takeover: the hold ran out before the next upload landed (a slow, lossy link) and the
                # vehicle flew its mission's end action by itself. The mission is over; say so and finish.
                self._begin_end(f"the vehicle began the end action by itself (hold of "
                                f"{self.config.mission.hold_s:g} s over before the next upload landed)")
                if not v.armed:
                    self._finish("the vehicle landed after its own end action")
                return
            self._go_passive(why)
            return
        on_board = self.my_mission(r.uploaded_waypoints)
        at_end = on_board is not None and v.mission_current is not None and \
            v.mission_current >= on_board.end_seq(self.profile)
        if at_end:
            self._end_seen_seq = v.mission_current
        # Sticky until the vehicle reports another item: an upload that lands after the vehicle began its end
        # action moves the end item further on, but the vehicle is still flying the old one (ArduCopter does not
        # leave an RTL item for a write; measured on the real firmware).
        self._at_end_item = at_end or (self._end_seen_seq is not None and v.mission_current == self._end_seen_seq)
        mission = self.my_mission()
        if r.budget_start_s is None and mission is not None:
            if mission.takeoff_m is None or (v.mission_current is not None
                                             and v.mission_current > self.profile.first_seq):
                r.budget_start_s = self.autopilot_clock.now()
                self.event("budget_start", budget_start_s=r.budget_start_s)
        busy = self.protocol.transfer is not None
        self.safety.switch_mode_when_uploaded()
        if self.uploads.wanted and not busy:
            self.uploads.upload()
        if not r.planning_done and not self.planner.busy and self.queued_ahead() < self.queue_depth:
            self.replanner.plan_next()
        if self.flying_to() >= r.uploaded_waypoints and r.waypoints and not r.planning_done:
            self.budget.hover_start(self.autopilot_clock.now())
        if r.budget_start_s is not None and self.budget.left_s() <= 0:
            # An image already received counts first: it often comes in the same read as the telemetry that
            # shows the budget spent (the vehicle reached its waypoint just in time).
            for _ in range(len(self.fusion.pending)):
                self.fusion.poll(self.clock())
                self.fusion.collect(wait=True)
            # Out of time (late uploads, a lossy link): the queued waypoints are dropped, the end action is now.
            self._give_up_waypoints("budget spent")
            if not r.planning_done:
                self.replanner.end_planning(0.0)
            self._begin_end("budget spent", at_last_image=False)
            return
        if r.planning_done and self.protocol.transfer is None and not self.uploads.wanted:
            if r.next_waypoint >= len(r.waypoints):
                self._begin_end("budget spent" if r.waypoints else "nothing affordable to measure")
            elif self.flying_to() >= len(r.waypoints):
                # The vehicle went past its last waypoint; give a late image (or its frame) time to arrive.
                if self._passed_end_s is None:
                    self._passed_end_s = self.clock()
                elif self.clock() - self._passed_end_s > self.config.sensing.frame_timeout_s \
                        and not self.fusion.pending and not self.fusion.busy:
                    self._give_up_waypoints(None)
                    self._begin_end("budget spent", at_last_image=False)

    def _give_up_waypoints(self, reason: str | None) -> None:
        r = self.record
        for missed in range(r.next_waypoint, len(r.waypoints)):
            self.event("waypoint_missed", index=missed, **({} if reason is None else {"reason": reason}))
        r.next_waypoint = len(r.waypoints)

    def _go_passive(self, reason: str) -> None:
        # Not one more item or command after a takeover: the vehicle keeps the mission as far as it got (the next
        # hand-over's download sees it, and the next upload completes it).
        self.protocol.cancel_all(reason)
        self.uploads.wanted = False
        self.safety.let_go()
        self._set_state("passive", reason)

    # --- ending ------------------------------------------------------------------------------------------------
    def _begin_end(self, reason: str, at_last_image: bool = True) -> None:
        self.record.mission_time_s = self.budget.mission_time_at_end(at_last_image)
        self.event("end_action", action=self.config.mission.end_action, mission_time_s=self.record.mission_time_s)
        self._end_sent_s = None
        self.safety.requested_modes.add(self.config.mission.end_action)
        self._set_state("ending", reason)

    def _ending(self, now: float) -> None:
        end_mode = self.config.mission.end_action
        if self.vehicle.mode == end_mode:
            self._finish("end action confirmed by the mode change")
            return
        why = self.safety.takeover_reason()
        if why is not None:
            self._finish(f"{why} during the end action")
            return
        if self._end_sent_s is not None and now - self._end_sent_s < self.config.mission.end_timeout_s:
            return
        why = self.safety.gate([])
        if why is not None:
            self.safety.refused("end action", why)
            return
        self._end_sent_s = now

        def done(c: CommandLong) -> None:
            if c.outcome is Outcome.DONE and self.state == "ending":
                self._finish("end action confirmed by COMMAND_ACK")

        self.protocol.queue_command(MAV_CMD_DO_SET_MODE, self.profile.mode_params(end_mode), done)

    def _finish(self, reason: str) -> None:
        self.protocol.cancel_all(reason)
        self._set_state("done", reason)
        self._finish_log(reason)
        self.fusion.clear()

    def _finish_log(self, reason: str) -> None:
        self.fusion.collect(wait=True)
        self.fusion.checkpoint()
        self.record.finished = True
        self.event("end", reason=reason, summary=self.summary())

    # ---------------------------------------------------------------------------------------------------------
    # read-outs
    def progress(self) -> dict[str, Any]:
        return readout.progress(self)

    def summary(self) -> dict[str, Any]:
        """The mission's figures (the keys ``companion --sitl`` prints, :func:`companion.readout.summary`)."""
        return readout.summary(self)

def _text(raw: Any) -> str:
    if isinstance(raw, bytes | bytearray):
        return raw.decode(errors="replace").rstrip("\0")
    return str(raw).rstrip("\0")
