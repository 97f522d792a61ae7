"""Mission execution in AUTO: the current item, NAV and DO commands, progress messages, missions replaced in flight.

- The current item ``k`` is a NAV command (waypoint, takeoff, land, RTL, loiter); the DO commands that follow a
  NAV command run at the instant it completes (a DO_DIGICAM_CONTROL with param5 = 1, or an IMAGE_START_CAPTURE,
  fires the camera), and every item gets a MISSION_ITEM_REACHED. A waypoint's param1 is a hold time.
- ArduPilot: item 0 is home; the mission is written live. After every write seen while flying a waypoint in
  AUTO (once the writes pause for a simulation step: a burst counts once), the current command restarts ("Auto
  mission changed, restarted command") whatever was written, as the real ArduCopter V4.8.0-dev does (measured:
  an identical rewrite of the last item restarts it too); it cannot restart if the new mission is shorter than
  the current index: then the old target completes and the vehicle hovers in AUTO. MISSION_ITEM_REACHED comes
  for NAV items only. Armed on the ground, AUTO waits at its NAV_TAKEOFF ("Mission: 1 Takeoff") until
  MAV_CMD_MISSION_START (there is no RC throttle to raise). Each command started is announced ("Mission: 3 WP").
- PX4: a new mission arrives whole; the vehicle retargets at once to the item marked ``current`` (else keeps its
  index, and re-flies the item there if it changed); the same mission again is ignored. MISSION_ITEM_REACHED
  carries only the latest item reached, sent on 10 consecutive steps: a waypoint whose DO items run in the same
  step is never reported (0, 2, 3 for takeoff, waypoint, camera, waypoint); none for RTL. At RTL start PX4 sends
  NAV_RETURN_TO_LAUNCH and DO_TRIGGER_CONTROL to component 0, at touchdown a COMMAND_LONG with command 0, each
  4 times unless acknowledged.
- Entering AUTO resumes at the current item when the mission was paused (or the current item was set), else
  starts from the first item.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mapping.grid import FloatArray
from sitl.mission import MissionItem, MissionStore

if TYPE_CHECKING:
    from sitl.autopilot import Autopilot, Route

M = mavlink
_ABSOLUTE_FRAMES = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT})
_REACHED_REPEATS = 10
"""PX4 sends its latest MISSION_ITEM_REACHED this many times."""
_COMMAND_NAMES = {M.MAV_CMD_NAV_WAYPOINT: "WP", M.MAV_CMD_NAV_TAKEOFF: "Takeoff", M.MAV_CMD_NAV_LAND: "Land",
                  M.MAV_CMD_NAV_RETURN_TO_LAUNCH: "RTL", M.MAV_CMD_NAV_LOITER_TIME: "LoitTime",
                  M.MAV_CMD_NAV_LOITER_UNLIM: "LoitUnlim", M.MAV_CMD_DO_DIGICAM_CONTROL: "DigiCamCtrl",
                  M.MAV_CMD_DO_CHANGE_SPEED: "ChangeSpeed"}
"""ArduPilot's names in its "Mission: N NAME" announcements."""


class MissionRunner:
    """The mission state of one vehicle: current item, MISSION_STATE, and the execution of the items."""

    def __init__(self, autopilot: Autopilot, store: MissionStore) -> None:
        self.ap = autopilot
        self.store = store
        self.current = store.first_index
        self.state = M.MISSION_STATE_NO_MISSION
        self.active = False
        """Executing in AUTO (armed, mission not complete)."""
        self.reached: list[int] = []
        """Every MISSION_ITEM_REACHED sent, in order."""
        self._active_item: MissionItem | None = None
        self._watch_version = 0
        self._step_version = 0
        self.waiting_for_start = False
        """ArduPilot: AUTO entered armed on the ground; the NAV_TAKEOFF waits for MISSION_START."""
        self._reached_repeats: list[int] = []

    @property
    def reported_state(self) -> int:
        return self.state if self.store.has_mission else M.MISSION_STATE_NO_MISSION

    @property
    def total(self) -> int:
        """MISSION_CURRENT.total: without home on ArduPilot, so that the last item's seq equals it there."""
        return len(self.store) - self.store.first_index

    def send_current(self) -> None:
        self.ap.send(self.ap.mav.mission_current_encode(self.current, self.total, self.reported_state, 0))

    def first_nav_command(self) -> int | None:
        return next((it.command for it in self.store.items[self.store.first_index:] if it.is_nav), None)

    # -- starting and stopping -------------------------------------------------------------------------------
    def pause(self) -> None:
        self.waiting_for_start = False
        if self.active:
            self.active = False
            self.state = M.MISSION_STATE_PAUSED

    def enter(self, t_s: float) -> None:
        """AUTO entered (or armed in AUTO): resume or start, if armed and there is a mission."""
        if not self.ap.armed or not self.store.has_mission:
            return
        start = self.current if self.state == M.MISSION_STATE_PAUSED else self.store.first_index
        self.active = True
        self.state = M.MISSION_STATE_ACTIVE
        if self.ap.flavour.name == "ardupilot" and self.ap.landed:
            # No RC throttle to raise: sit at the take-off until MAV_CMD_MISSION_START.
            self.current = start
            self.waiting_for_start = True
            self.ap.statustext(M.MAV_SEVERITY_INFO, f"Mission: {start} {self._name(self.store.items[start])}")
            self.send_current()
            return
        self.run_from(start, t_s)

    def start(self, t_s: float) -> None:
        """MAV_CMD_MISSION_START in AUTO: the waiting take-off begins; a finished mission given a new index
        (NOT_STARTED, :meth:`set_current`) is flown from there."""
        if self.waiting_for_start:
            self.waiting_for_start = False
            self.run_from(self.current, t_s, announce=False)
        elif not self.active and self.state == M.MISSION_STATE_NOT_STARTED and self.ap.armed and \
                self.ap.in_mission_mode and self.ap.flavour.name == "ardupilot":
            self.active = True
            self.state = M.MISSION_STATE_ACTIVE
            self.run_from(self.current, t_s)
        elif not self.active:
            self.enter(t_s)

    def set_current(self, seq: int, t_s: float) -> int:
        """DO_SET_MISSION_CURRENT / MISSION_SET_CURRENT: fly item ``seq`` now (in AUTO) or resume there later."""
        if not self.store.first_index <= seq < len(self.store):
            return M.MAV_RESULT_FAILED
        self.current = seq
        if self.state == M.MISSION_STATE_COMPLETE and self.ap.flavour.name == "ardupilot" and self.ap.armed:
            # The real ArduCopter does not fly a finished mission again on this: the index is set, NOT_STARTED,
            # and MAV_CMD_MISSION_START flies it from there (measured; companion/hold.py, MissionRestarter).
            self.state = M.MISSION_STATE_NOT_STARTED
        elif self.ap.in_mission_mode and self.ap.armed:
            self.active = True
            self.state = M.MISSION_STATE_ACTIVE
            self.run_from(seq, t_s)
        else:
            self.state = M.MISSION_STATE_PAUSED
        self.send_current()
        return M.MAV_RESULT_ACCEPTED

    def complete(self, t_s: float) -> None:
        self.active = False
        self.state = M.MISSION_STATE_COMPLETE
        self._active_item = None
        self.ap.hold(t_s)
        self.send_current()

    # -- execution -------------------------------------------------------------------------------------------
    @staticmethod
    def _name(item: MissionItem) -> str:
        return _COMMAND_NAMES.get(item.command, f"Cmd{item.command}")

    def run_from(self, k: int, t_s: float, announce: bool = True) -> None:
        """Run the DO items from ``k`` on, then start the first NAV item (or complete the mission)."""
        items = self.store.items
        k = max(k, self.store.first_index)
        ardupilot = self.ap.flavour.name == "ardupilot"
        while k < len(items):
            item = items[k]
            if ardupilot and announce:
                self.ap.statustext(M.MAV_SEVERITY_INFO, f"Mission: {k} {self._name(item)}")
            announce = True
            if item.is_nav:
                if not self.ap.armed:
                    break
                if k != self.current:
                    self.current = k
                    self.send_current()
                self._watch_version = self._step_version = self.store.version
                self._active_item = item
                self._begin_nav(k, item, t_s)
                return
            self._do_command(item, t_s)
            self._mark_reached(k, nav=False)
            k += 1
        self.complete(t_s)

    def _mark_reached(self, k: int, nav: bool) -> None:
        if self.ap.flavour.name == "ardupilot":
            if nav:
                self.reached.append(k)
                self.ap.send(self.ap.mav.mission_item_reached_encode(k))
            return
        # PX4: only the latest item of a step is reported (a later one in the same step replaces it).
        if self.reached and self._reached_repeats and self._reached_repeats[0] == _REACHED_REPEATS:
            self.reached.pop()
        self.reached.append(k)
        self._reached_repeats = [_REACHED_REPEATS, k]

    def tick(self) -> None:
        """Once per simulation step: PX4 repeats its latest MISSION_ITEM_REACHED."""
        if self._reached_repeats:
            left, k = self._reached_repeats
            self.ap.send(self.ap.mav.mission_item_reached_encode(k))
            self._reached_repeats = [left - 1, k] if left > 1 else []

    def _nav_done(self, k: int) -> Callable[[float], None]:
        def done(t_s: float) -> None:
            self._mark_reached(k, nav=True)
            self.run_from(k + 1, t_s)
        return done

    def _altitude_m(self, item: MissionItem) -> float:
        return item.z - self.ap.home[2] if item.frame in _ABSOLUTE_FRAMES else item.z

    def _target_m(self, item: MissionItem, t_s: float) -> FloatArray:
        """The item's position in local ENU metres; lat = lon = 0 is "here", altitude 0 is "this height"."""
        p = self.ap.position_m(t_s)
        if item.x == 0 and item.y == 0:
            east, north = float(p[0]), float(p[1])
        else:
            east, north = self.ap.nav_frame.to_local(item.x * 1e-7, item.y * 1e-7)
        return np.array([east, north, float(p[2]) if item.z == 0 else self._altitude_m(item)])

    def _begin_nav(self, k: int, item: MissionItem, t_s: float) -> None:
        ap, cmd, v = self.ap, item.command, self.ap.settings.speed_m_s
        done = self._nav_done(k)
        if cmd == M.MAV_CMD_NAV_WAYPOINT:
            target = self._target_m(item, t_s)
            route: Route = [(target, v)]
            if ap.landed:
                # Started on the ground (PX4 mission takeoff): climb first, then fly level.
                p = ap.position_m(t_s)
                route.insert(0, (np.array([p[0], p[1], target[2]]), v))
            hold_s = max(float(item.param1), 0.0)
            ap.fly(route, (lambda t1: ap.fly([], done, t1, wait_s=hold_s)) if hold_s > 0 else done, t_s)
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            p = ap.position_m(t_s)
            altitude = self._altitude_m(item)
            ap.fly([(np.array([p[0], p[1], altitude]), v)] if p[2] < altitude - 0.1 else [], done, t_s)
        elif cmd == M.MAV_CMD_NAV_LAND:
            target = self._target_m(item, t_s)
            xy = None if item.x == 0 and item.y == 0 else (float(target[0]), float(target[1]))
            ap.fly(ap.land_route(t_s, xy), done, t_s)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if ap.flavour.name == "px4":
                # PX4 hands the vehicle to its RTL mode: the mission is over (no MISSION_ITEM_REACHED for it).
                self.complete(t_s)
                ap.set_mode(ap.flavour.mode(ap.flavour.rtl_mode), t_s)
            else:
                ap.fly(ap.rtl_route(t_s), done, t_s)
        elif cmd == M.MAV_CMD_NAV_LOITER_UNLIM:
            ap.fly([], None, t_s)
        elif cmd == M.MAV_CMD_NAV_LOITER_TIME:
            ap.fly([], lambda t1: ap.fly([], done, t1, wait_s=max(float(item.param1), 0.0)), t_s)
        else:
            ap.statustext(M.MAV_SEVERITY_WARNING, f"Skipping unsupported command {cmd}")
            ap.fly([], done, t_s)

    def _do_command(self, item: MissionItem, t_s: float) -> None:
        if item.command == M.MAV_CMD_DO_DIGICAM_CONTROL and self.ap.flavour.name == "px4" \
                and self.ap.settings.trigger_mode == 0:
            self.ap.command_to_components(M.MAV_CMD_DO_DIGICAM_CONTROL, t_s)  # TRIG_MODE 0: no camera here
        elif item.command == M.MAV_CMD_DO_DIGICAM_CONTROL and item.x == 1:
            self.ap.capture(t_s)
        elif item.command == M.MAV_CMD_IMAGE_START_CAPTURE:
            self.ap.capture(t_s)
        elif item.command == M.MAV_CMD_DO_CHANGE_SPEED and item.param2 > 0:
            self.ap.settings.speed_m_s = float(item.param2)

    # -- missions changed under it ---------------------------------------------------------------------------
    def watch(self, t_s: float) -> None:
        """ArduPilot's mission-change detector, as the real one behaves: any write seen while flying a waypoint
        in AUTO restarts the current command (once per step that received items)."""
        if self.ap.flavour.atomic_upload or not self.active or self._watch_version == self.store.version:
            return
        if self._step_version != self.store.version:
            # Written in this step: a burst may go on in the next one (the real vehicle reads what has arrived in
            # one pass of its receive loop, a burst on a fast link at once); decide once the writes pause.
            self._step_version = self.store.version
            return
        self._watch_version = self.store.version
        if self._active_item is None or self._active_item.command != M.MAV_CMD_NAV_WAYPOINT:
            return
        if self.current < len(self.store):
            self.ap.statustext(M.MAV_SEVERITY_CRITICAL, "Auto mission changed, restarted command")
            if self.store.items[self.current] != self._active_item:
                self.run_from(self.current, t_s)  # a new target: brake and fly there
            else:
                # The same waypoint: ArduCopter re-plans the leg from where it is, at the speed it has.
                self.ap.statustext(M.MAV_SEVERITY_INFO, f"Mission: {self.current} WP")
        else:
            self.ap.statustext(M.MAV_SEVERITY_CRITICAL, "Auto mission changed but failed to restart command")

    def on_replaced(self, marked: int | None) -> None:
        """PX4: a whole new mission has been switched in; ``marked`` is the item flagged ``current``."""
        t_s = self.ap.t_s
        if not self.active:
            self.current = marked if marked is not None else 0
            self.state = M.MISSION_STATE_PAUSED if marked is not None else M.MISSION_STATE_NOT_STARTED
            self.send_current()
        elif marked is not None:
            self.run_from(marked, t_s)
        elif self.current >= len(self.store):
            self.complete(t_s)
        elif self.store.items[self.current] != self._active_item:
            self.run_from(self.current, t_s)

    def may_clear(self) -> bool:
        """ArduPilot refuses MISSION_CLEAR_ALL while flying the mission."""
        return self.ap.flavour.atomic_upload or not self.active

    def on_cleared(self) -> None:
        if self.active:
            self.complete(self.ap.t_s)
        self.current = self.store.first_index
        self.state = M.MISSION_STATE_NO_MISSION
        self.send_current()
