"""The simulated autopilot: arming, modes, takeoff / RTL / land, motion, the camera trigger, the reported state.

Motion is a queue of stop-and-go legs (:mod:`sitl.vehicle`): a *route* of targets flown one after the other,
then an optional callback at the exact arrival time of the last leg. Changing plans mid-leg brakes to rest
first. Mission execution in AUTO is :mod:`sitl.runner`.

Frames: vehicle positions are local east-north-up metres from home (``z`` = height above home).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mapping import GeoFrame
from mapping.grid import FloatArray
from sitl.camera import Camera, Capture
from sitl.faults import Faults
from sitl.flavours import Behaviour, Flavour, Mode
from sitl.mission import MissionItem, MissionServer, MissionStore
from sitl.runner import MissionRunner
from sitl.telemetry import VehicleState
from sitl.vehicle import Segment, brake, hover, leg

log = logging.getLogger("sitl")
M = mavlink

_GROUND_M = 0.01
_LAND_SLOW_M = 10.0
"""Landing descends at cruise speed down to this height, then at the landing speed (ArduPilot LAND_ALT_LOW)."""
_GRAVITY_M_S2 = 9.80665
_BATTERY_MAH = 5000.0

OK, DENIED, FAILED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED, M.MAV_RESULT_FAILED


@dataclass
class Settings:
    """Vehicle settings that parameters and DO_CHANGE_SPEED may change in flight."""

    speed_m_s: float
    acceleration_m_s2: float
    rtl_altitude_m: float
    land_speed_m_s: float
    takeoff_altitude_m: float
    auto_disarm_s: float
    """Disarm after this long armed on the ground without moving (0: never)."""
    jerk_m_s3: float | None = None
    """The legs' jerk limit (ArduCopter WP_JERK, PX4 MPC_JERK_AUTO): S-curves; ``None`` (the parameter reads 0):
    trapezoids, the planner's default flight model."""
    trigger_mode: float = 4.0
    """PX4 TRIG_MODE: 0 (PX4's default) takes no images, DO_DIGICAM_CONTROL is only passed on to component 0;
    4 (mission-based) fires the camera. The stand-in starts at 4, as a vehicle set up for this companion is."""


Route = list[tuple[FloatArray, float]]
"""Targets ``[3]`` (local ENU metres) and the top speed of the leg to each."""


class Autopilot:
    """One vehicle. Owned by the simulation thread; ``send`` transmits a message to the link."""

    def __init__(self, flavour: Flavour, home: tuple[float, float, float], settings: Settings, camera: Camera,
                 faults: Faults, mav: mavlink.MAVLink, send: Callable[[mavlink.MAVLink_message], None],
                 gps_fix_delay_s: float, epoch_unix_s: float) -> None:
        self.flavour = flavour
        self.home = home
        self.settings = settings
        self.camera = camera
        self.faults = faults
        self.mav = mav
        self._send = send
        self.gps_fix_delay_s = gps_fix_delay_s
        self.epoch_unix_s = epoch_unix_s
        self.nav_frame = GeoFrame(home[0], home[1])
        self.t_s = 0.0
        self.armed = False
        self.mode: Mode = flavour.mode(flavour.boot_mode)
        self.landed = True
        self._taking_off = False
        self._landing = False
        self.segment: Segment = hover(np.zeros(3), 0.0)
        self._route: Route = []
        self._on_done: Callable[[float], None] | None = None
        self._yaw_rad = 0.0
        self._idle_since_s = 0.0
        self._consumed_mah = 0.0
        self._gps_announced = False
        self.store = MissionStore(flavour.home_item)
        self.mission = MissionRunner(self, self.store)
        self.captures: list[Capture] = []
        self.silenced: set[int] = set()
        self._own_commands: list[list[float]] = []
        """PX4's commands to component 0: [command, sends left, next send time]."""
        self.server = MissionServer(flavour, self.store, mav, self.send, faults, self.home_item, self.statustext,
                                    self.mission.on_replaced, self.mission.may_clear, self.mission.on_cleared,
                                    lambda: self.mission.current)

    # -- output ----------------------------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message) -> None:
        if msg.get_msgId() not in self.silenced:
            self._send(msg)

    def statustext(self, severity: int, text: str) -> None:
        log.info("sitl: STATUSTEXT %s", text)
        self.send(self.mav.statustext_encode(severity, text.encode()[:50], 0, 0))

    def home_item(self) -> MissionItem:
        lat, lon, alt = self.home
        return MissionItem(M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, round(lat * 1e7),
                           round(lon * 1e7), alt)

    @property
    def gps_fix(self) -> bool:
        return self.t_s >= self.gps_fix_delay_s

    # -- the simulation step ---------------------------------------------------------------------------------
    def step(self, t_s: float) -> None:
        """Advance to ``t_s``: faults due, motion and its events, mission changes, battery, protocol timers."""
        dt = t_s - self.t_s
        self.t_s = t_s
        self.faults.advance(t_s)
        for _ in range(self.faults.due_mode_changes(t_s)):
            log.info("sitl: fault: pilot takes over, mode %s", self.flavour.pilot_mode)
            self.set_mode(self.flavour.mode(self.flavour.pilot_mode), t_s)
        self._advance_motion(t_s)
        self.mission.watch(t_s)
        self.mission.tick()
        self._send_own_commands(t_s)
        if self.gps_fix and not self._gps_announced:
            self._gps_announced = True
            self.statustext(M.MAV_SEVERITY_INFO, "EKF3 IMU0 is using GPS" if self.flavour.name == "ardupilot"
                            else "[ekf2] GPS checks passed")
        current_a = (18.0 if not self.landed else 2.0) if self.armed else 0.3
        self._consumed_mah += current_a * dt / 3.6
        if self.armed and self.landed and not self._route and self.segment.t_end_s <= t_s:
            if 0 < self.settings.auto_disarm_s <= t_s - self._idle_since_s:
                self.statustext(M.MAV_SEVERITY_INFO, "Disarming motors")
                self.disarm(t_s)
        self.server.update(t_s)

    def _advance_motion(self, t_s: float) -> None:
        while self.segment.t_end_s <= t_s:
            t_arrival = self.segment.t_end_s
            if self.segment.length_m > 0 and not self.landed and self.segment.end_m[2] <= _GROUND_M:
                self._touchdown(t_arrival)
            self._taking_off = False
            if self._route:
                target, speed = self._route.pop(0)
                self._start_leg(target, speed, t_arrival)
            elif self._on_done is not None:
                done, self._on_done = self._on_done, None
                done(t_arrival)
            else:
                return

    def _start_leg(self, target: FloatArray, speed_m_s: float, t_s: float) -> None:
        start = self.segment.end_m
        self.segment = leg(start, target, t_s, speed_m_s, self.settings.acceleration_m_s2,
                           self.settings.jerk_m_s3)
        horizontal = self.segment.direction[:2]
        if self.segment.length_m > 0 and float(np.hypot(*horizontal)) > 0.1:
            self._yaw_rad = math.atan2(horizontal[0], horizontal[1])
        climbing_off = self.landed and target[2] > _GROUND_M
        if climbing_off:
            self.landed = False
            self._taking_off = True
        self._landing = target[2] <= _GROUND_M and start[2] > _GROUND_M

    def command_to_components(self, command: int, t_s: float) -> None:
        """PX4 tells its other components (component 0 = all) what it does: 4 times unless acknowledged."""
        if self.flavour.name == "px4":
            self._own_commands.append([float(command), 4.0, t_s])

    def acknowledged(self, command: int) -> None:
        self._own_commands = [c for c in self._own_commands if int(c[0]) != command]

    def _send_own_commands(self, t_s: float) -> None:
        for c in self._own_commands:
            if t_s >= c[2]:
                self.send(self.mav.command_long_encode(self.mav.srcSystem, 0, int(c[0]), 0, 0, 0, 0, 0, 0, 0, 0))
                c[1] -= 1
                c[2] = t_s + 0.5
        self._own_commands = [c for c in self._own_commands if c[1] > 0]

    def _touchdown(self, t_s: float) -> None:
        self.command_to_components(0, t_s)
        self.landed = True
        self._landing = False
        self._idle_since_s = t_s
        if self.armed:
            # Disarm on touchdown, but let the plan finish (a mission's LAND or RTL item is reached now).
            self.statustext(M.MAV_SEVERITY_INFO, "Land complete" if self.flavour.name == "ardupilot"
                            else "Landing detected")
            self.armed = False

    def fly(self, route: Route, on_done: Callable[[float], None] | None, t_s: float, wait_s: float = 0.0) -> None:
        """Replace the plan at ``t_s``: brake if moving, optionally wait, then fly ``route``, then ``on_done``."""
        if self.segment.t_end_s > t_s and self.segment.length_m > 0:
            self.segment = brake(self.segment, t_s, self.settings.acceleration_m_s2)
        else:
            self.segment = hover(self.segment.position_m(t_s), t_s, wait_s)
        self._route = list(route)
        self._on_done = on_done

    def hold(self, t_s: float) -> None:
        """Stop (braking if moving) and hover, or stay on the ground."""
        self.fly([], None, t_s)

    @property
    def in_mission_mode(self) -> bool:
        return self.mode.behaviour is Behaviour.MISSION

    def position_m(self, t_s: float | None = None) -> FloatArray:
        """True position (local ENU metres from home) at ``t_s`` (default: now)."""
        return self.segment.position_m(self.t_s if t_s is None else t_s)

    # -- arming, modes, takeoff ------------------------------------------------------------------------------
    def _refuse(self) -> int:
        return FAILED if self.flavour.name == "ardupilot" else DENIED

    def arm(self, t_s: float, force: bool = False) -> int:
        if self.armed:
            return OK
        if not self.gps_fix and not force:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Arm: Need Position Estimate"
                            if self.flavour.name == "ardupilot" else "Preflight Fail: No valid global position")
            return self._refuse()
        if not self.mode.armable and not force:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Arm: Mode not armable"
                            if self.flavour.name == "ardupilot" else "Arming denied: mode not armable")
            return self._refuse()
        self.armed = True
        self._idle_since_s = t_s
        self.statustext(M.MAV_SEVERITY_INFO, "Arming motors" if self.flavour.name == "ardupilot" else "Armed")
        if self.mode.behaviour is Behaviour.MISSION:
            self.mission.enter(t_s)
        return OK

    def disarm(self, t_s: float, force: bool = False) -> int:
        if not self.armed:
            return OK
        if not self.landed and not force:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Disarm: not landed")
            return self._refuse()
        self.armed = False
        if not self.landed:
            # Motors stop in the air: the vehicle drops to the ground.
            p = self.position_m(t_s)
            self.segment = hover(np.array([p[0], p[1], 0.0]), t_s)
            self.landed = True
        self._route, self._on_done = [], None
        self.mission.pause()
        return OK

    def set_mode(self, mode: Mode, t_s: float) -> int:
        if mode == self.mode:
            return OK
        if mode.behaviour is Behaviour.MISSION:
            if not self.store.has_mission:
                self.statustext(M.MAV_SEVERITY_WARNING, "Mode change failed: no mission")
                return self._refuse()
            if (self.flavour.name == "ardupilot" and self.armed and self.landed
                    and self.mission.first_nav_command() != M.MAV_CMD_NAV_TAKEOFF):
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Auto: Missing Takeoff Cmd")
                return FAILED
        log.info("sitl: mode %s → %s", self.mode.name, mode.name)
        self.mission.pause()
        self.mode = mode
        behaviour = mode.behaviour
        if behaviour in (Behaviour.HOLD, Behaviour.GUIDED):
            self.fly([], None, t_s)
        elif behaviour is Behaviour.MISSION:
            self.fly([], None, t_s)
            self.mission.enter(t_s)
        elif behaviour is Behaviour.RTL:
            self.fly([] if self.landed else self.rtl_route(t_s), None, t_s)
            self.command_to_components(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, t_s)
            self.command_to_components(M.MAV_CMD_DO_TRIGGER_CONTROL, t_s)
        elif behaviour is Behaviour.LAND:
            self.fly([] if self.landed else self.land_route(t_s), None, t_s)
        elif behaviour is Behaviour.TAKEOFF:
            self._takeoff_to(self.settings.takeoff_altitude_m, t_s)
        return OK

    def takeoff(self, altitude_m: float, t_s: float) -> int:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home."""
        if not self.armed or not self.landed or not (math.isfinite(altitude_m) and altitude_m > 0):
            self.statustext(M.MAV_SEVERITY_WARNING, "Takeoff refused: not armed, flying, or bad altitude")
            return self._refuse()
        if self.flavour.takeoff_mode is not None:
            self.mode = self.flavour.mode(self.flavour.takeoff_mode)
            self.mission.pause()
        elif self.mode.name not in ("GUIDED", "LOITER", "ALT_HOLD", "POSHOLD"):
            self.statustext(M.MAV_SEVERITY_WARNING, "Takeoff: mode has no user takeoff")
            return FAILED
        self._takeoff_to(altitude_m, t_s)
        return OK

    def _takeoff_to(self, altitude_m: float, t_s: float) -> None:
        if not self.armed:
            self.fly([], None, t_s)
            return
        p = self.position_m(t_s)

        def climbed(_t: float) -> None:
            if self.flavour.takeoff_mode is not None and self.mode.name == self.flavour.takeoff_mode:
                self.mode = self.flavour.mode(self.flavour.guided_mode)

        self.fly([(np.array([p[0], p[1], altitude_m]), self.settings.speed_m_s)], climbed, t_s)

    def rtl_route(self, t_s: float) -> Route:
        p = self.position_m(t_s)
        z = max(float(p[2]), self.settings.rtl_altitude_m)
        v = self.settings.speed_m_s
        route: Route = [(np.array([p[0], p[1], z]), v), (np.array([0.0, 0.0, z]), v)]
        if z > _LAND_SLOW_M:
            route.append((np.array([0.0, 0.0, _LAND_SLOW_M]), v))
        return [*route, (np.zeros(3), min(v, self.settings.land_speed_m_s))]

    def land_route(self, t_s: float, xy: tuple[float, float] | None = None) -> Route:
        """Fly to ``xy`` (default: stay), descend at cruise speed to ``_LAND_SLOW_M``, then at the landing speed."""
        p = self.position_m(t_s)
        x, y = (float(p[0]), float(p[1])) if xy is None else xy
        v = self.settings.speed_m_s
        route: Route = [(np.array([x, y, p[2]]), v)]
        if p[2] > _LAND_SLOW_M:
            route.append((np.array([x, y, _LAND_SLOW_M]), v))
        route.append((np.array([x, y, 0.0]), min(v, self.settings.land_speed_m_s)))
        return route

    # -- camera ----------------------------------------------------------------------------------------------
    def capture(self, t_s: float) -> Capture:
        s = self._state_at(t_s)
        true = self.position_m(t_s)
        lat, lon = self.nav_frame.to_geodetic(float(true[0]), float(true[1]))
        map_xy = self.camera.map_frame.to_local(lat, lon)
        attitude = (math.degrees(s.roll_rad), math.degrees(s.pitch_rad), math.degrees(s.yaw_rad))
        cap = self.camera.capture(self.flavour, t_s, s.time_unix_usec, map_xy, float(true[2]), s.lat_deg,
                                  s.lon_deg, s.alt_msl_m, attitude)
        self.captures.append(cap)
        log.info("sitl: camera capture %d at t=%.3f s", cap.seq, t_s)
        for msg in self.camera.messages(self.mav, self.flavour, cap, int(t_s * 1000)):
            self.send(msg)
        return cap

    # -- reported state --------------------------------------------------------------------------------------
    def state(self) -> VehicleState:
        """The reported state now."""
        return self._state_at(self.t_s)

    def _state_at(self, t_s: float) -> VehicleState:
        p = self.segment.position_m(t_s)
        v = self.segment.velocity_m_s(t_s)
        a = self.segment.acceleration_m_s2(t_s)
        glitch_n, glitch_e = self.faults.gps_offset_m(t_s)
        east, north = float(p[0]) + glitch_e, float(p[1]) + glitch_n
        lat, lon = self.nav_frame.to_geodetic(east, north)
        yaw = self._yaw_rad
        forward = a[0] * math.sin(yaw) + a[1] * math.cos(yaw)
        right = a[0] * math.cos(yaw) - a[1] * math.sin(yaw)
        if self.landed:
            landed_state = M.MAV_LANDED_STATE_ON_GROUND
        elif self._taking_off:
            landed_state = M.MAV_LANDED_STATE_TAKEOFF
        elif self._landing:
            landed_state = M.MAV_LANDED_STATE_LANDING
        else:
            landed_state = M.MAV_LANDED_STATE_IN_AIR
        remaining = max(0.0, 1.0 - self._consumed_mah / _BATTERY_MAH)
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self.mode.base_flags
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return VehicleState(
            t_s=t_s, time_unix_usec=round((self.epoch_unix_s + t_s) * 1e6), armed=self.armed, mode=self.mode.name,
            custom_mode=self.mode.custom_mode, base_mode=base,
            system_status=M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY, landed_state=landed_state,
            gps_fix=t_s >= self.gps_fix_delay_s, lat_deg=lat, lon_deg=lon, alt_msl_m=self.home[2] + float(p[2]),
            rel_alt_m=float(p[2]), local_ned_m=(north, east, -float(p[2])),
            velocity_ned_m_s=(float(v[1]), float(v[0]), -float(v[2])),
            roll_rad=math.atan2(right, _GRAVITY_M_S2), pitch_rad=-math.atan2(forward, _GRAVITY_M_S2), yaw_rad=yaw,
            home=self.home, battery_remaining_pct=round(remaining * 100), battery_voltage_v=14.0 + 2.8 * remaining,
            battery_current_a=(18.0 if not self.landed else 2.0) if self.armed else 0.3,
            battery_consumed_mah=self._consumed_mah, mission_seq=self.mission.current,
            mission_total=self.mission.total, mission_state=self.mission.reported_state)
