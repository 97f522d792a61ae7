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

import math
import os
import statistics
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import CompanionConfig
from companion.geo import MissionArea, MissionItem
from companion.link import Link, Tlog, load_signing_key
from companion.mission import CommandLong, MissionDownload, MissionUpload, Outcome
from companion.missionlog import MissionLogWriter, encode_array
from companion.missionplan import CompanionMission, plan_upload
from companion.planner_host import PlannerError, PlannerHost
from companion.profiles import AutopilotProfile
from companion.safety import flight_gate, preflight_gate
from companion.sdnotify import Notifier
from companion.sensing import SensingSource
from companion.state import MISSION_RESTART_TEXT, MissionRecord, belief_digest, find_resumable, new_mission_dir
from companion.timesync import ClockMap
from companion.vehicle import Capture, VehicleState
from mapping import Belief, evaluate_map, predict_covariance, roi_trace, update
from planning.problem import PlanningProblem, PlanningState, Position

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_DO_SET_MISSION_CURRENT = 224
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_USER_1 = 31010
_SEVERITY = {"warning": 4, "notice": 5, "info": 6}
# Message ids whose rates are requested after every (re)connection (the rates are not persistent).
_RATES_HZ = {33: None, 42: 1.0, 242: 1.0, 245: 1.0, 2: 1.0}  # GLOBAL_POSITION_INT (configured), MISSION_CURRENT,
# HOME_POSITION, EXTENDED_SYS_STATE, SYSTEM_TIME
_MSG_HOME_POSITION = 242
_STEERING = frozenset({MAV_CMD_DO_SET_MODE, MAV_CMD_DO_SET_MISSION_CURRENT})
"""Commands that steer the vehicle: sent only while the safety gate is open, checked at every send."""
_STATUS_PER_S = 2.0
_POSE_WAIT = 0.1
"""Wait this fraction of ``link.heartbeat_timeout_s`` (0.3 s by default) for the measured pose of an image
first announced without one (PX4 sends CAMERA_TRIGGER, then CAMERA_IMAGE_CAPTURED)."""
_ASSOCIATE_AHEAD = 4
_TLOG_FLUSH_S = 0.25


class Service:
    """One companion: a link, a vehicle, a map, a planner, a mission log."""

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
        self.clock_map = ClockMap()
        self.state = "connecting"
        self.stop_reason: str | None = None
        self.fatal_error: str | None = None
        """Set when the service cannot work at all (the planner cannot be built); :meth:`run` returns."""
        self._header_extra = header_extra or {}

        state_dir = Path(config.log.state_dir)
        resumed = find_resumable(state_dir, config.as_mapping(), config.planner.name) if config.log.resume else None
        if resumed is None:
            self._open_new_log()
        else:
            self.log = MissionLogWriter(resumed.directory, fsync=config.log.fsync)
            self.record = resumed.record
            self._event("resume", measurements=self.record.measurements, waypoints=len(self.record.waypoints),
                        budget_start_s=self.record.budget_start_s, belief_sha256=belief_digest(self.record.belief),
                        pid=os.getpid())

        key = load_signing_key(config.link.signing_key_file) if config.link.signing_key_file else None
        self.link = Link(config.link.connection, component_id=config.link.component_id,
                         system_id=config.link.system_id, signing_key=key,
                         reconnect_interval_s=config.link.reconnect_interval_s, clock=clock)
        self._attach_tlog()

        # Protocol state.
        self._transfer: MissionUpload | MissionDownload | None = None
        self._transfer_done: Callable[[Any], None] | None = None
        self._commands: deque[tuple[CommandLong, Callable[[CommandLong], None] | None]] = deque()
        self._command: tuple[CommandLong, Callable[[CommandLong], None] | None] | None = None
        self._next_heartbeat_s = 0.0
        self._next_timesync_s = 0.0
        self._next_watchdog_s = 0.0
        self._next_flush_s = 0.0
        self._timesync_sent: dict[int, float] = {}
        self._status_queue: deque[tuple[int, str]] = deque()
        self._next_status_s = 0.0
        self._last_replan_note_s = -math.inf
        self._ready_sent = False
        # Mission state beyond the record.
        self.vehicle_items: list[MissionItem] | None = None
        """What the vehicle holds, as far as the companion knows (``None``: unknown)."""
        self.requested_modes: set[str] = set()
        """Modes the companion asked for: entering them is not a takeover."""
        self._handover_checked: str | None = None
        self._user_handover = False
        self._switch_mode_pending = False
        self._upload_wanted = False
        self._at_end_item = False
        self._end_seen_seq: int | None = None
        """The vehicle was last seen (armed, in the hand-over mode) at its mission's end-action item."""
        self._plan_for = 0
        self._pending_captures: list[tuple[Capture, float]] = []
        self._end_sent_s: float | None = None
        self._passed_end_s: float | None = None
        self._last_refusal: tuple[str, str] | None = None
        self._last_capture_s: float | None = None
        self._history: deque[tuple[Belief, Position]] = deque(maxlen=2)
        self._bursts = True
        """ArduPilot uploads go as bursts (see :class:`MissionUpload`) until one is lost on this link."""
        self._stay_done = False
        """``run(until_landed=True)``: after the end action, wait in done for the landing instead of the next
        flight."""
        self._landed = False
        """The vehicle was seen down and disarmed after this mission was done."""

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
        self._history = deque(maxlen=2)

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
            self._planner_ready()
        self._advance(now)
        self._poll_protocol(now)
        self._poll_planner()
        self._process_captures(now)

    # ---------------------------------------------------------------------------------------------------------
    # time
    def autopilot_now(self) -> float | None:
        """Autopilot seconds since boot now: the TIMESYNC map once its rate is fitted, never earlier than the
        newest autopilot timestamp received (a hard lower bound), that timestamp alone before the fit."""
        latest = self.vehicle.boot_time_s
        t = self.clock_map.remote_s(self.clock()) if self.clock_map.fitted else None
        if t is None:
            return latest
        return t if latest is None else max(t, latest)

    def elapsed_s(self) -> float:
        """Effective mission time spent: autopilot seconds since the budget clock started."""
        now = self.autopilot_now()
        if self.record.budget_start_s is None or now is None:
            return 0.0
        return max(0.0, now - self.record.budget_start_s)

    def budget_left_s(self) -> float:
        return self.config.problem.budget_s - self.elapsed_s()

    # ---------------------------------------------------------------------------------------------------------
    # messages
    @property
    def target(self) -> tuple[int, int]:
        assert self.vehicle.system_id is not None and self.vehicle.component_id is not None
        return (self.vehicle.system_id, self.vehicle.component_id)

    @property
    def profile(self) -> AutopilotProfile:
        assert self.vehicle.profile is not None
        return self.vehicle.profile

    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        was_known, reboots = self.vehicle.known, self.vehicle.reboots
        capture = self.vehicle.handle(msg, now)
        for notice in self.vehicle.pop_notices():
            self._event(notice.kind, **notice.payload)
            if notice.text is not None:
                self.announce(notice.text, "warning")
        if self.vehicle.rejected:
            return
        if not was_known and self.vehicle.known:
            self._vehicle_found()
        if self.vehicle.reboots != reboots:
            self.clock_map.reset()
            self._event("autopilot_reboot")
        if kind == "TIMESYNC":
            self._timesync(msg, now)
        elif kind == "COMMAND_LONG":
            self._command_long(msg)
        elif kind == "STATUSTEXT" and self.vehicle.is_autopilot(msg):
            text = _text(msg.text)
            self._event("autopilot_statustext", severity=int(msg.severity), text=text)
            if text.startswith(MISSION_RESTART_TEXT) and self.record.budget_start_s is not None:
                self.record.mission_restarts += 1
        if self._transfer is not None:
            self._transfer.handle(msg, now)
        if self._command is not None:
            self._command[0].handle(msg, now)
        if capture is not None:
            self._pending_captures.append((capture, now))

    def _vehicle_found(self) -> None:
        v = self.vehicle
        assert v.system_id is not None
        if self.config.link.system_id is None:
            self.link.set_system_id(v.system_id)
        self._event("vehicle", autopilot=self.profile.name, system_id=v.system_id, component_id=v.component_id,
                    type=v.type_name)
        if not v.multicopter:
            self._event("vehicle_type_refused", type=v.type_name, reason="not a multicopter: staying passive")
            self.announce(f"{v.type_name} is not a multicopter: passive", "warning")

    def _timesync(self, msg: Any, now: float) -> None:
        if not self.vehicle.is_autopilot(msg):
            return
        if msg.tc1 == 0:
            # The autopilot asks for our clock (PX4 does, to sync with onboard computers): answer it.
            self.link.send(self.link.mav.timesync_encode(time.monotonic_ns(), msg.ts1))
            return
        sent = self._timesync_sent.pop(int(msg.ts1), None)
        if sent is not None:
            self.clock_map.add_round_trip(sent, now, msg.tc1 / 1e9)

    def _command_long(self, msg: Any) -> None:
        if msg.command != MAV_CMD_USER_1 or msg.target_system not in (0, self.link.system_id) or \
                msg.target_component not in (0, self.config.link.component_id):
            return
        if not self.vehicle.may_command(msg):
            self.vehicle.dropped["MAV_CMD_USER_1 not from a ground station"] += 1
            return
        accepted = self.state == "passive" and int(msg.param1) == 1 and self.vehicle.multicopter and \
            self.config.handover.trigger in ("user_command", "either")
        self.link.send(self.link.mav.command_ack_encode(MAV_CMD_USER_1, 0 if accepted else 1))
        if accepted:
            self._user_handover = True
            self._event("handover_request", source_system=msg.get_srcSystem())

    # ---------------------------------------------------------------------------------------------------------
    # timers, announcements, log
    def _timers(self, now: float) -> None:
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + 1.0
            self.link.heartbeat()
        if now >= self._next_flush_s and self.link.tlog is not None:
            self._next_flush_s = now + _TLOG_FLUSH_S
            self.link.tlog.flush()
        if now >= self._next_timesync_s and self.vehicle.known and self.link.is_open:
            # Fast until the clock's rate is known (a sped-up simulator runs many seconds per second), then 1 Hz.
            self._next_timesync_s = now + (1.0 if self.clock_map.fitted else 0.05)
            ns = time.monotonic_ns()
            self._timesync_sent = {k: v for k, v in self._timesync_sent.items() if now - v < 5.0}
            self._timesync_sent[ns] = now
            self.link.send(self.link.mav.timesync_encode(0, ns))
        interval = self.notifier.watchdog_interval_s()
        if interval is not None and now >= self._next_watchdog_s:
            self._next_watchdog_s = now + interval
            self.notifier.watchdog()
        if self._status_queue and now >= self._next_status_s and self.link.is_open and \
                (self.vehicle.known or len(self.vehicle.candidates) > 1):  # (or saying which vehicle to fly)
            severity, text = self._status_queue.popleft()
            self._next_status_s = now + 1.0 / _STATUS_PER_S
            self.link.send(self.link.mav.statustext_encode(severity, text[:50].encode()))

    def announce(self, text: str, severity: str = "info", replan_note: bool = False) -> None:
        """STATUSTEXT "IPP: ..." to the GCS; replan notes are rate-limited and replace each other."""
        if replan_note:
            now = self.clock()
            if now - self._last_replan_note_s < self.config.log.statustext_interval_s:
                return
            self._last_replan_note_s = now
            self._status_queue = deque(s for s in self._status_queue if not s[1].startswith("IPP: replan"))
        self._status_queue.append((_SEVERITY[severity], f"IPP: {text}"))

    def _event(self, kind: str, **payload: Any) -> None:
        self.log.append(kind, {"autopilot_time_s": self.autopilot_now(), **payload})

    def _set_state(self, state: str, reason: str) -> None:
        if state == self.state:
            return
        previous, self.state = self.state, state
        self._event("state", previous=previous, state=state, reason=reason)
        self.announce(f"{state}: {reason}", "warning" if previous == "active" and state != "ending" else "notice")
        self.notifier.status(f"{state}: {reason}")

    # ---------------------------------------------------------------------------------------------------------
    # protocol plumbing
    def _start_transfer(self, transfer: MissionUpload | MissionDownload, done: Callable[[Any], None]) -> None:
        assert self._transfer is None, "one mission transfer at a time"
        self._transfer, self._transfer_done = transfer, done
        transfer.start(self.clock())

    def _queue_command(self, command: int, params: tuple[float, ...],
                       done: Callable[[CommandLong], None] | None = None) -> None:
        c = CommandLong(self.link.mav, self.link.send, self.target, command, params,
                        self.config.link.command_timeout_s, self.config.link.command_retries)
        self._commands.append((c, done))

    def _poll_protocol(self, now: float) -> None:
        if self._transfer is not None:
            self._transfer.poll(now)
            if self._transfer.outcome is not Outcome.RUNNING:
                transfer, done = self._transfer, self._transfer_done
                self._transfer = self._transfer_done = None
                assert done is not None
                done(transfer)
        # Steering commands pass the safety gate at every send, not only when they were queued.
        if self._command is not None and self._command[0].outcome is Outcome.RUNNING:
            closed = self._steering_refused(self._command[0])
            if closed is not None:
                self._cancel_commands(closed)
        if self._command is not None:
            self._command[0].poll(now)
            if self._command[0].outcome is not Outcome.RUNNING:
                c, done = self._command
                self._command = None
                self._event("command", command=c.command, params=list(c.params), result=c.result,
                            ok=c.outcome is Outcome.DONE, sends=c.sends)
                if done is not None:
                    done(c)
        if self._command is None and self._commands and self.link.is_open:
            self._command = self._commands.popleft()
            closed = self._steering_refused(self._command[0])
            if closed is not None:
                self._cancel_commands(closed)
                return
            self._command[0].start(now)

    def _steering_refused(self, command: CommandLong) -> str | None:
        """Why a steering command may not go out now (``None``: it may, or it does not steer)."""
        if command.command not in _STEERING:
            return None
        why = self._gate([])
        return None if why is None else f"safety gate closed: {why}"

    def _cancel_commands(self, reason: str) -> None:
        """Drop every queued command and stop the one in flight: called on every takeover, failsafe, link loss
        and end, so that nothing the companion asked for before can override the pilot afterwards."""
        dropped = [c.command for c, _ in self._commands]
        self._commands.clear()
        if self._command is not None:
            c, _ = self._command
            if c.outcome is Outcome.RUNNING:
                c.cancel()
                dropped.insert(0, c.command)
            self._command = None
        if dropped:
            self._event("commands_cancelled", commands=dropped, reason=reason)

    def _request_rates(self) -> None:
        def until_answered(c: CommandLong) -> None:
            # Unanswered after every resend (a lossy link): ask again, or the position stream may never start
            # and the companion never leaves syncing (a refusal is an answer, and is not repeated).
            if c.result is None:
                self._queue_command(c.command, c.params, until_answered)

        for msg_id, hz in _RATES_HZ.items():
            rate = self.config.link.position_rate_hz if hz is None else hz
            self._queue_command(MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / rate), until_answered)
        for msg_id in self.profile.camera_messages:  # events: 0 = at the autopilot's default (on capture)
            self._queue_command(MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 0.0), until_answered)
        self._queue_command(MAV_CMD_REQUEST_MESSAGE, (float(_MSG_HOME_POSITION),), until_answered)

    def _download(self, done: Callable[[list[MissionItem] | None], None]) -> None:
        d = MissionDownload(self.link.mav, self.link.send, self.target, self.config.link.mission_timeout_s,
                            self.config.link.mission_retries)
        self._start_transfer(d, lambda t: done(t.items if t.outcome is Outcome.DONE else None))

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
            if self._transfer is None and v.position is not None and self.vehicle_items is not None:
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
                self._event("landed", mode=v.mode)
            if self._stay_done:
                return
            self.log.close()
            self._open_new_log()
            self._attach_tlog()
            self._set_state("passive", "ready for the next flight")

    def _lose_link(self, now: float) -> None:
        self._set_state("connecting", f"autopilot link lost (silent {self.vehicle.silence_s(now):.1f} s, heartbeat "
                                      f"{self.vehicle.heartbeat_age_s(now):.1f} s old)")
        self._transfer = self._transfer_done = None
        self._cancel_commands("autopilot link lost")
        self.vehicle_items = None
        self._handover_checked = None
        self._upload_wanted = False
        self._bursts = True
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
        self._request_rates()

        def synced(items: list[MissionItem] | None) -> None:
            self.vehicle_items = items
            mine = self._my_mission()
            same = mine is not None and items is not None and mine.accepts(items, self.area, self.profile)
            self._event("synced", items=None if items is None else len(items), companion_mission=same)
            if items is None:
                self.vehicle_items = []  # unknown contents; treated as "not the companion's"

        self._download(synced)

    def _my_mission(self, waypoints: int | None = None) -> CompanionMission | None:
        """The companion's mission: all its waypoints, or the first ``waypoints`` (as far as the vehicle holds
        it, with ``record.uploaded_waypoints``)."""
        r = self.record
        kept = r.waypoints if waypoints is None else r.waypoints[:waypoints]
        if not kept:
            return None
        m = self.config.mission
        speed = self.config.problem.flight.max_speed_m_s if m.set_speed else None
        return CompanionMission(tuple(kept), m.end_action, r.takeoff_m, m.hold_s, speed, m.acceptance_radius_m)

    def _flying(self) -> bool:
        return self.vehicle.armed and self.vehicle.airborne(self.config.handover.airborne_altitude_m)

    # --- passive -----------------------------------------------------------------------------------------------
    def _passive(self) -> None:
        v, h, r = self.vehicle, self.config.handover, self.record
        if self._transfer is not None or self.planner.busy or not v.multicopter:
            return  # (not a multicopter: the companion only watches)
        # Armed in the hand-over mode, the vehicle is starting the mission (ArduPilot AUTO climbs through the
        # NAV_TAKEOFF, PX4 arms in AUTO.MISSION): check it now, not once airborne, so a download slowed by a lossy
        # link does not make the first waypoints fly, and their images go unused, while the companion is passive.
        starting = v.armed and v.mode == h.mode and h.trigger != "user_command" and bool(r.waypoints)
        if not self._flying() and not starting:
            self._handover_checked = None
            self._user_handover = False
            if h.preflight_upload and not v.armed and v.home is not None and r.budget_start_s is None \
                    and not v.airborne(h.airborne_altitude_m):
                if not r.waypoints:
                    self._preflight()
                elif r.uploaded_waypoints < len(r.waypoints) or self._upload_wanted:
                    self._upload()
            return
        if self._user_handover and self._flying():
            self._user_handover = False
            self._take_over_by_command()
            return
        if v.mode != h.mode:
            self._handover_checked = None
            return
        if h.trigger == "user_command" or not r.waypoints or self._handover_checked == v.mode:
            return
        self._handover_checked = v.mode

        def downloaded(items: list[MissionItem] | None) -> None:
            if items is None:
                # Lost on a lossy link, not an answer: check again on the next pass (only a mission that is
                # not the companion's refuses the hand-over in this mode).
                self._handover_checked = None
                self._event("handover_check_failed", reason="mission download failed; downloading again")
                return
            self.vehicle_items = items
            mine = self._my_mission()
            if mine is not None and mine.accepts(items, self.area, self.profile) and self.vehicle.mode == h.mode:
                self._activate(f"handed over in {h.mode}")
            else:
                diff = None if mine is None else mine.first_difference(items, self.area, self.profile)
                self._event("handover_refused", reason="the vehicle's mission is not the companion's",
                            first_difference=diff)

        self._download(downloaded)

    def _activate(self, reason: str) -> None:
        self.requested_modes.clear()
        self._set_state("active", reason)
        self._event("handover", reason=reason, mode=self.vehicle.mode, start_m=self.record.start_m)

    def _start_position(self) -> Position | None:
        """Where planning starts: the vehicle clipped into the area, at the top lattice altitude on the ground."""
        p = self.vehicle.position
        if p is None:
            return None
        x, y, z = self.area.to_local(p.lat_deg, p.lon_deg, p.relative_alt_m)
        top = max(self.problem.config.altitudes_m)
        return self.area.clip((x, y, z if self._flying() else top))

    def _preflight(self) -> None:
        start = self._start_position()
        if start is None or self.planner.busy or not self._planner_ready():
            return  # (the worker may still be starting: plan, and log it, once it is ready)
        r = self.record
        r.start_m = start
        r.takeoff_m = start if self.config.mission.takeoff else None
        self._event("preflight", start_m=list(start), takeoff_m=None if r.takeoff_m is None else list(start))
        self._plan_next()

    def _take_over_by_command(self) -> None:
        """MAV_CMD_USER_1 in flight: plan from here, upload, then switch to the hand-over mode."""
        start = self._start_position()
        if start is None:
            return
        if not self.record.waypoints:
            self.record.start_m = start
        mode = self.vehicle.mode
        self._activate("handed over by MAV_CMD_USER_1")
        if mode is not None:
            self.requested_modes.add(mode)  # until the switch to the hand-over mode is done
        self.requested_modes.add(self.config.handover.mode)
        self._switch_mode_pending = True
        self._upload_wanted = bool(self.record.waypoints)

    # --- active ------------------------------------------------------------------------------------------------
    def _flying_to(self) -> int:
        """The waypoint the vehicle is flying to (or at), from MISSION_CURRENT and the measured images."""
        r, current = self.record, self.vehicle.mission_current
        mission = self._my_mission()
        k = r.next_waypoint
        if mission is not None and current is not None and r.budget_start_s is not None:
            if current >= mission.tail_seq(self.profile):
                return max(k, len(r.waypoints))
            at = mission.waypoint_of_seq(current, self.profile)
            if at is not None:
                k = max(k, at)
        return k

    @property
    def _queue_depth(self) -> int:
        """``planner.queue_depth``, raised to what the autopilot needs (ArduPilot: 2)."""
        depth = self.config.planner.queue_depth
        return max(depth, self.profile.min_queue_depth) if self.vehicle.profile is not None else depth

    def _queued_ahead(self) -> int:
        """Committed waypoints beyond the one the vehicle is flying to."""
        return len(self.record.waypoints) - self._flying_to() - 1

    def _active(self) -> None:
        v, r = self.vehicle, self.record
        why = self._takeover_reason()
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
        on_board = self._my_mission(self.record.uploaded_waypoints)
        at_end = on_board is not None and v.mission_current is not None and \
            v.mission_current >= on_board.end_seq(self.profile)
        if at_end:
            self._end_seen_seq = v.mission_current
        # Sticky until the vehicle reports another item: an upload that lands after the vehicle began its end
        # action moves the end item further on, but the vehicle is still flying the old one (ArduCopter does not
        # leave an RTL item for a write; measured on the real firmware).
        self._at_end_item = at_end or (self._end_seen_seq is not None and v.mission_current == self._end_seen_seq)
        mission = self._my_mission()
        if r.budget_start_s is None and mission is not None:
            if mission.takeoff_m is None or (v.mission_current is not None
                                             and v.mission_current > self.profile.first_seq):
                r.budget_start_s = self.autopilot_now()
                self._event("budget_start", budget_start_s=r.budget_start_s)
        if self._switch_mode_pending and self._transfer is None and not self._upload_wanted \
                and r.uploaded_waypoints > 0:
            self._switch_mode_pending = False
            self._queue_command(MAV_CMD_DO_SET_MODE, self.profile.mode_params(self.config.handover.mode))
        if self._upload_wanted and self._transfer is None:
            self._upload()
        if not r.planning_done and not self.planner.busy and self._queued_ahead() < self._queue_depth:
            self._plan_next()
        if self._flying_to() >= r.uploaded_waypoints and r.waypoints and r.waiting_since_s is None \
                and not r.planning_done:
            since = self.autopilot_now()
            if since is not None:
                r.waiting_since_s = since
                self._event("hover_start", since_s=since)
        if r.budget_start_s is not None and self.budget_left_s() <= 0:
            # An image already received counts first: it often comes in the same read as the telemetry that
            # shows the budget spent (the vehicle reached its waypoint just in time).
            self._process_captures(self.clock())
            # Out of time (late uploads, a lossy link): the queued waypoints are dropped, the end action is now.
            for missed in range(r.next_waypoint, len(r.waypoints)):
                self._event("waypoint_missed", index=missed, reason="budget spent")
            r.next_waypoint = len(r.waypoints)
            if not r.planning_done:
                r.planning_done = True
                self._event("plan", chosen_m=None, planning_ms=0.0, budget_left_s=self.budget_left_s())
            self._begin_end("budget spent", at_last_image=False)
            return
        if r.planning_done and self._transfer is None and not self._upload_wanted:
            if r.next_waypoint >= len(r.waypoints):
                self._begin_end("budget spent" if r.waypoints else "nothing affordable to measure")
            elif self._flying_to() >= len(r.waypoints):
                # The vehicle went past its last waypoint; give a late image (or its frame) time to arrive.
                if self._passed_end_s is None:
                    self._passed_end_s = self.clock()
                elif self.clock() - self._passed_end_s > self.config.sensing.frame_timeout_s \
                        and not self._pending_captures:
                    for missed in range(r.next_waypoint, len(r.waypoints)):
                        self._event("waypoint_missed", index=missed)
                    r.next_waypoint = len(r.waypoints)
                    self._begin_end("budget spent", at_last_image=False)

    def _takeover_reason(self) -> str | None:
        v, h = self.vehicle, self.config.handover
        if not v.armed:
            return "vehicle disarmed"
        if v.system_status in (5, 6):  # MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY
            return "autopilot failsafe"
        mode = v.mode
        if mode == h.mode:
            self.requested_modes.intersection_update({self.config.mission.end_action})
            return None
        if mode not in self.requested_modes:
            return f"pilot took over (mode {mode})"
        return None

    def _go_passive(self, reason: str) -> None:
        t, done = self._transfer, self._transfer_done
        if isinstance(t, MissionUpload) and t.outcome is Outcome.RUNNING and done is not None:
            # Not one more item after a takeover: the vehicle keeps the mission as far as it got (the next
            # hand-over's download sees it, and the next upload completes it).
            t.cancel(self.clock(), reason)
            self._transfer = self._transfer_done = None
            done(t)
        self._upload_wanted = False
        self._switch_mode_pending = False
        self._handover_checked = None
        self.requested_modes.clear()
        self._cancel_commands(reason)
        self._set_state("passive", reason)

    def _gate(self, positions: list[Position]) -> str | None:
        v, now = self.vehicle, self.clock()
        if not v.multicopter:
            return f"vehicle type {v.type_name} is not a multicopter"
        if self.state == "passive":
            return preflight_gate(v, now, heartbeat_timeout_s=self.config.link.heartbeat_timeout_s,
                                  link_open=self.link.is_open, positions_m=positions, area=self.area,
                                  airborne_altitude_m=self.config.handover.airborne_altitude_m)
        if self.state not in ("active", "ending"):
            return f"companion is {self.state}"
        return flight_gate(v, now, handed_mode=self.config.handover.mode, requested_modes=self.requested_modes,
                           heartbeat_timeout_s=self.config.link.heartbeat_timeout_s, link_open=self.link.is_open,
                           positions_m=positions, area=self.area)

    def _refused(self, action: str, why: str) -> None:
        """Count a gate refusal; log and announce it when the reason changes (not on every loop pass)."""
        self.record.gate_refusals += 1
        if self._last_refusal != (action, why):
            self._last_refusal = (action, why)
            self._event("gate_refused", action=action, reason=why)
            self.announce(f"{action} refused: {why}", "warning")

    # --- planning ----------------------------------------------------------------------------------------------
    def _queue_flight_s(self) -> float:
        """Flight time from the vehicle through the committed waypoints it has not reached yet."""
        r = self.record
        rest = r.waypoints[self._flying_to():]
        if not rest:
            return 0.0
        if r.budget_start_s is None and r.takeoff_m is not None:
            here: Position = r.takeoff_m
        else:
            p = self.vehicle.position
            here = self.area.to_local(p.lat_deg, p.lon_deg, p.relative_alt_m) if p is not None else rest[0]
        return self.problem.path_cost_s(here, np.asarray(rest))

    def _planning_belief(self) -> Belief:
        """The map with the images of the committed, unmeasured waypoints predicted (covariance only)."""
        belief = self.record.belief
        cov = belief.cov
        for p in self.record.waypoints[self.record.next_waypoint:]:
            cov = predict_covariance(cov, self.problem.measurement_model(p))
        return belief if cov is belief.cov else Belief(belief.mean, cov)

    def _plan_next(self) -> None:
        r = self.record
        origin = r.waypoints[-1] if r.waypoints else r.start_m
        if origin is None or self.planner.busy or not self._planner_ready():
            return
        # Legs take longer than the model when the vehicle restarts a command, yaws, fights wind or is jerk-limited,
        # shorter when it blends through waypoints: charge the correction learnt on the legs flown so far to each
        # leg still ahead (the queued ones and the new one).
        spent = self.elapsed_s() + self._queue_flight_s() + self._queued_charge_s()
        remaining = self.config.problem.budget_s - self.config.mission.reserve_s - spent
        state = PlanningState(self._planning_belief(), origin, remaining, spent, tuple(self._history))
        self._history.appendleft((state.belief, origin))
        self._plan_for = len(r.waypoints)
        self.planner.submit(state, (self.config.planner.seed, len(r.waypoints)))

    def _planner_ready(self) -> bool:
        if self.fatal_error is not None:
            return False
        try:
            ready = self.planner.poll_ready()
        except PlannerError as exc:
            self.fatal_error = str(exc)
            self._event("planner_error", error=self.fatal_error)
            return False
        if ready and self.planner.name != self.planner_name:
            self._event("planner", name=self.planner.name, configured=self.planner_name)
            self.planner_name = self.planner.name
        return ready

    def _planner_failed(self, why: str) -> None:
        r = self.record
        self._event("planner_error", error=why)
        if not r.planning_done:
            self.announce("planner failed: ending the mission", "warning")
            r.planning_done = True
            self._event("plan", chosen_m=None, planning_ms=0.0, budget_left_s=self.budget_left_s())

    def _poll_planner(self) -> None:
        try:
            answer = self.planner.poll()
        except PlannerError as exc:
            self._planner_failed(str(exc))
            return
        if answer is None:
            return
        plan, planning_ms = answer
        r = self.record
        latency_ms = (time.perf_counter() - self.planner.submitted_s) * 1e3
        if self._plan_for != len(r.waypoints) or self.state not in ("passive", "active") or (
                self.state == "passive" and (self._flying() or r.budget_start_s is not None)):
            return  # stale: the mission moved on, or the pilot took over while it was planning
        r.replan_ms.append(planning_ms)
        if plan.done:
            r.planning_done = True
            self._event("plan", chosen_m=None, planning_ms=planning_ms, latency_ms=latency_ms,
                        budget_left_s=self.budget_left_s())
            return
        raw = plan.waypoints_m[0]
        wp = self.area.clip(raw)
        r.waypoints.append(wp)
        self._event("plan", index=len(r.waypoints) - 1, chosen_m=list(wp), clipped=wp != raw,
                    horizon_m=[list(p) for p in plan.waypoints_m], planning_ms=planning_ms,
                    latency_ms=latency_ms, budget_left_s=self.budget_left_s())
        if self.state == "active":
            self.announce(f"replanned, {self._queued_ahead() + 1} wp queued, {self.budget_left_s():.0f} s left",
                          replan_note=True)
            self._upload_wanted = True
        elif len(r.waypoints) <= self._queue_depth:
            self._plan_next()  # pre-flight: the first waypoint and the queue behind it, then one upload
        else:
            self._upload()

    # --- uploads -----------------------------------------------------------------------------------------------
    def _upload(self) -> None:
        self._upload_wanted = False
        mission = self._my_mission()
        if mission is None or self._transfer is not None:
            return
        why = self._gate(list(mission.waypoints_m))
        if why is not None:
            self._refused("upload", why)
            return
        profile = self.profile
        items = mission.items(self.area, profile)
        up = plan_upload(profile, self.vehicle_items, items, self.vehicle.mission_current, self._bursts)
        if up is None:
            self.record.uploaded_waypoints = len(mission.waypoints_m)
            self._upload_landed()
            return
        n_waypoints = len(mission.waypoints_m)
        skip = profile.first_seq if profile.home_is_item0 else 0
        totals = {"items_sent": 0, "resends": 0, "restarts": 0, "verified": False, "started": self.clock()}

        def same(got: list[MissionItem], ref: tuple[MissionItem, ...]) -> bool:
            return len(got) == len(ref) and all(a.same_as(b) for a, b in zip(got[skip:], ref[skip:], strict=True))

        def start(i: int) -> None:
            step = up.steps[i]
            last = i == len(up.steps) - 1
            transfer = MissionUpload(self.link.mav, self.link.send, self.target, list(step.items), step.partial,
                                     up.set_current if profile.atomic_upload and last else None,
                                     self.config.link.mission_timeout_s, self.config.link.mission_retries,
                                     compare=lambda got: same(got, step.items),
                                     burst=profile.burst_upload and self._bursts,
                                     send_many=self.link.send_many)
            self._start_transfer(transfer, lambda t: done(i, t))

        def done(i: int, t: MissionUpload) -> None:
            ok = t.outcome is Outcome.DONE
            totals["items_sent"] += t.stats.items_sent
            totals["resends"] += t.stats.resends
            totals["restarts"] += t.stats.restarts
            totals["verified"] = bool(totals["verified"] or t.stats.verified_by_download)
            if t.stats.burst_fell_back and self._bursts:
                # A lossy link: a burst of many items rarely arrives whole. Item by item from now on (until the
                # link is reconnected): one restart per item on ArduCopter, but no hover.
                self._bursts = False
                self._event("bursts_off", reason="a burst upload got no ACK")
            if ok:
                self.vehicle_items = list(up.steps[i].items)
                if i + 1 < len(up.steps):
                    start(i + 1)
                    return
            r = self.record
            r.uploads += 1
            r.upload_retries += int(totals["resends"]) + int(totals["restarts"])
            r.items_sent += int(totals["items_sent"])
            self._event("upload", ok=ok, waypoints=n_waypoints, count=len(up.items), steps=i + 1,
                        items_sent=totals["items_sent"], partial=[list(st.partial) if st.partial else None
                                                                 for st in up.steps[:i + 1]],
                        first_changed=up.first_changed, set_current=up.set_current, resends=totals["resends"],
                        restarts=totals["restarts"], verified_by_download=totals["verified"], error=t.stats.error,
                        duration_ms=(self.clock() - float(totals["started"])) * 1e3,
                        items=[it.as_dict() for it in up.items])
            if not ok:
                self.vehicle_items = None  # unknown now: the next upload sends everything
                if t.stats.cancelled:
                    return  # this side ended it (a takeover): not a failure, and nothing to retry
                r.upload_failures += 1
                self.announce(f"upload failed: {t.stats.error}", "warning")
                self._upload_wanted = self.state == "active"
                return
            r.uploaded_waypoints = n_waypoints
            self._upload_landed()
            if up.set_current is not None and not profile.atomic_upload and self.state == "active" \
                    and self._gate([]) is None:
                self._queue_command(MAV_CMD_DO_SET_MISSION_CURRENT, (float(up.set_current),))

        start(0)

    def _upload_landed(self) -> None:
        """The vehicle holds the new waypoints: a running hover wait ends."""
        r = self.record
        now = self.autopilot_now()
        if r.waiting_since_s is not None and now is not None:
            wait = max(0.0, now - r.waiting_since_s)
            r.hover_wait_s += wait
            r.waiting_since_s = None
            self._event("hover", wait_s=wait)

    # --- measurements ------------------------------------------------------------------------------------------
    def _process_captures(self, now: float) -> None:
        keep = []
        pose_wait_s = _POSE_WAIT * self.config.link.heartbeat_timeout_s
        for capture, seen in self._pending_captures:
            best = self.vehicle.best_capture(capture.image_index) or capture
            if (not best.pose_measured and now - seen < pose_wait_s) or not self._measure(best, now, seen):
                keep.append((capture, seen))
        self._pending_captures = keep

    def _measure(self, capture: Capture, now: float, seen: float) -> bool:
        """Fuse one image; ``False`` to try again later (its frame is not there yet)."""
        r = self.record
        if self.state not in ("active", "ending") or r.budget_start_s is None:
            self._event("capture_ignored", image_index=capture.image_index, state=self.state)
            return True
        pose = self.area.to_local(capture.lat_deg, capture.lon_deg, capture.relative_alt_m)
        ahead = range(r.next_waypoint, min(len(r.waypoints), r.next_waypoint + _ASSOCIATE_AHEAD))
        k = min(ahead, key=lambda j: math.dist(pose, r.waypoints[j]), default=None)
        distance = math.inf if k is None else math.dist(pose, r.waypoints[k])
        if k is None or distance > self.config.mission.max_pose_error_m:
            r.skipped_captures += 1
            self._event("capture_skipped", image_index=capture.image_index, pose_m=list(pose), distance_m=distance,
                        reason="no queued waypoint within mission.max_pose_error_m")
            self.announce(f"image {capture.image_index} off its waypoint: skipped", "warning")
            return True
        m = self.sensing.measure(capture.image_index, pose, capture.yaw_deg, capture.time_s)
        if m is None and now - seen < self.config.sensing.frame_timeout_s:
            return False
        for missed in range(r.next_waypoint, k):
            self._event("waypoint_missed", index=missed)
        self._time_leg(k, capture.time_s)
        if m is None:
            r.skipped_captures += 1
            self._event("capture_skipped", image_index=capture.image_index, reason="no frame for the image")
            self._event("waypoint_missed", index=k)
            return True
        if r.next_waypoint >= r.uploaded_waypoints and not r.planning_done and r.waiting_since_s is None:
            r.waiting_since_s = capture.time_s
            self._event("hover_start", since_s=capture.time_s)
        r.belief = update(r.belief, m.model, m.z)
        r.measurements += 1
        self._event("measurement", index=k, image_index=capture.image_index, capture_time_s=capture.time_s,
                    pose_m=list(m.pose_m), pose_measured=capture.pose_measured, message=capture.message,
                    lat_deg=capture.lat_deg, lon_deg=capture.lon_deg, relative_alt_m=capture.relative_alt_m,
                    cells=m.model.cells, h=m.model.h, z=m.z, noise_variance=m.model.noise_variance,
                    altitude_m=m.model.altitude_m, elapsed_s=self.elapsed_s(), roi_trace=self.roi_trace(r.belief),
                    leg_overhead_s=r.leg_overhead_s, leg_residual_s=r.leg_residual_s, legs_timed=r.legs_timed)
        if r.measurements % self.config.log.checkpoint_every == 0:
            self._checkpoint()
        if self.on_progress is not None:
            self.on_progress(self.progress())
        return True

    def _leg_charge_s(self, distance_m: float) -> float:
        """What a leg of ``distance_m`` is charged beyond the flight model: the correction learnt from the legs
        flown (:mod:`companion.legtime`), never so negative that the leg would cost less than half its model."""
        model = float(self.problem.flight.cost_s(distance_m))
        return max(-0.5 * model, self.record.leg_model.correction_s(distance_m))

    def _queued_charge_s(self) -> float:
        """The correction for the legs still ahead: into each queued waypoint, and the one being planned (at the
        mean length of the legs flown so far, or of the queued ones)."""
        r = self.record
        wp = r.waypoints
        lengths = [math.dist(wp[j - 1], wp[j]) for j in range(max(self._flying_to(), 1), len(wp))]
        flown = r.leg_distance_sum_m / r.legs_timed if r.legs_timed else None
        typical = flown if flown is not None else (sum(lengths) / len(lengths) if lengths else 0.0)
        return sum(self._leg_charge_s(d) for d in lengths) + self._leg_charge_s(typical)

    def _time_leg(self, k: int, capture_time_s: float) -> None:
        """Waypoint ``k`` was reached at ``capture_time_s``: update the measured per-leg overhead (against the
        flight model), the residual (against what the budget was charged for the leg: model + correction), and
        the correction itself."""
        r = self.record
        if self._last_capture_s is not None and k >= 1 and r.next_waypoint == k:
            distance = math.dist(r.waypoints[k - 1], r.waypoints[k])
            predicted = float(self.problem.flight.cost_s(distance))
            flown = capture_time_s - self._last_capture_s
            overhead = flown - predicted
            charged = self._leg_charge_s(distance)
            residual = overhead - charged
            r.leg_model.add(distance, overhead)
            r.leg_distance_sum_m += distance
            self._event("leg", index=k, distance_m=distance, flown_s=flown, model_s=predicted, charged_s=charged,
                        residual_s=residual)
            r.legs_timed += 1
            r.leg_overhead_s += (overhead - r.leg_overhead_s) / r.legs_timed
            r.leg_residual_s += (residual - r.leg_residual_s) / r.legs_timed
        r.next_waypoint = k + 1
        self._last_capture_s = capture_time_s

    def roi_trace(self, belief: Belief) -> float:
        """Uncertainty over the ROI: the ground truth's (≥ 0.4) when known, else the belief's planning ROI."""
        if self.sensing.truth is not None:
            return evaluate_map(belief.mean, belief.variance, self.sensing.truth).roi_trace
        return roi_trace(belief.variance, self.problem.roi(belief))

    def _checkpoint(self) -> None:
        r = self.record
        self._event("checkpoint", measurements=r.measurements, mean=r.belief.mean, cov=r.belief.cov)

    # --- ending ------------------------------------------------------------------------------------------------
    def _begin_end(self, reason: str, at_last_image: bool = True) -> None:
        r = self.record
        # After the last waypoint the informative part ended with its image (capture time, autopilot clock);
        # otherwise (out of time, nothing affordable) it ends now.
        last = self._last_capture_s
        r.mission_time_s = last - r.budget_start_s if at_last_image and last is not None and \
            r.budget_start_s is not None else self.elapsed_s()
        self._event("end_action", action=self.config.mission.end_action, mission_time_s=self.record.mission_time_s)
        self._end_sent_s = None
        self.requested_modes.add(self.config.mission.end_action)
        self._set_state("ending", reason)

    def _ending(self, now: float) -> None:
        end_mode = self.config.mission.end_action
        if self.vehicle.mode == end_mode:
            self._finish("end action confirmed by the mode change")
            return
        why = self._takeover_reason()
        if why is not None:
            self._finish(f"{why} during the end action")
            return
        if self._end_sent_s is not None and now - self._end_sent_s < self.config.mission.end_timeout_s:
            return
        why = self._gate([])
        if why is not None:
            self._refused("end action", why)
            return
        self._end_sent_s = now

        def done(c: CommandLong) -> None:
            if c.outcome is Outcome.DONE and self.state == "ending":
                self._finish("end action confirmed by COMMAND_ACK")

        self._queue_command(MAV_CMD_DO_SET_MODE, self.profile.mode_params(end_mode), done)

    def _finish(self, reason: str) -> None:
        self._cancel_commands(reason)
        self._set_state("done", reason)
        self._finish_log(reason)
        self._pending_captures.clear()

    def _finish_log(self, reason: str) -> None:
        self._checkpoint()
        self.record.finished = True
        self._event("end", reason=reason, summary=self.summary())

    # ---------------------------------------------------------------------------------------------------------
    # read-outs
    def progress(self) -> dict[str, Any]:
        r = self.record
        return {"state": self.state, "measurements": r.measurements, "waypoints": len(r.waypoints),
                "elapsed_s": self.elapsed_s(), "budget_s": self.config.problem.budget_s,
                "roi_trace": self.roi_trace(r.belief)}

    def summary(self) -> dict[str, Any]:
        """The mission's figures (the keys ``companion --sitl`` prints)."""
        r = self.record
        final = r.belief
        truth = self.sensing.truth
        rmse = evaluate_map(final.mean, final.variance, truth).roi_rmse if truth is not None else None
        ms = sorted(r.replan_ms)
        mission_time = r.mission_time_s if r.mission_time_s is not None else self.elapsed_s()
        return {
            "planner": self.planner_name,
            "flavour": self.vehicle.profile.name if self.vehicle.profile else None,
            "waypoints": len(r.waypoints),
            "measurements": r.measurements,
            "budget_s": self.config.problem.budget_s,
            "mission_time_s": round(mission_time, 3),
            "hover_wait_s": round(r.hover_wait_s, 3),
            "initial_roi_trace": round(self.roi_trace(self.problem.prior_belief()), 4),
            "final_roi_trace": round(self.roi_trace(final), 4),
            "final_roi_rmse": None if rmse is None else round(rmse, 4),
            "replan_ms_p50": round(statistics.median(ms), 2) if ms else None,
            "replan_ms_p95": round(ms[min(len(ms) - 1, math.ceil(0.95 * len(ms)) - 1)], 2) if ms else None,
            "uploads": r.uploads,
            "upload_retries": r.upload_retries,
            "upload_failures": r.upload_failures,
            "skipped_captures": r.skipped_captures,
            "mission_restarts": r.mission_restarts,
            "leg_overhead_s": round(r.leg_overhead_s, 3),
            "leg_residual_s": round(r.leg_residual_s, 3),
            "legs_timed": r.legs_timed,
            "dropped_inputs": dict(self.vehicle.dropped),
            "state": self.state,
            "log_dir": str(self.log_dir),
        }


def _text(raw: Any) -> str:
    if isinstance(raw, bytes | bytearray):
        return raw.decode(errors="replace").rstrip("\0")
    return str(raw).rstrip("\0")
