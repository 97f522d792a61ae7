"""Telemetry: a snapshot of the vehicle's reported state, the messages built from it, and the stream schedule.

Streams are scheduled on the simulation clock: a message with interval ``T`` is sent at the first simulation
step at or after each multiple of ``T`` since it was (re)scheduled, so rates are honoured up to the step rate
(``1 / step_s``, 50 Hz by default). ``SET_MESSAGE_INTERVAL`` (interval µs; −1 stops, 0 restores the default)
and ArduPilot's legacy ``REQUEST_DATA_STREAM`` groups change the schedule; nothing persists across a restart.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.flavours import Flavour

M = mavlink

STREAMABLE = frozenset({
    M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_MISSION_CURRENT, M.MAVLINK_MSG_ID_GPS_RAW_INT,
    M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_HEARTBEAT,
})
"""Messages that can be streamed at a requested rate."""

EVENTS = frozenset({
    M.MAVLINK_MSG_ID_CAMERA_FEEDBACK, M.MAVLINK_MSG_ID_CAMERA_TRIGGER, M.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED,
    M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED, M.MAVLINK_MSG_ID_STATUSTEXT,
})
"""Messages sent when something happens; an interval request is accepted and −1 silences them."""

# ArduPilot's REQUEST_DATA_STREAM groups (GCS_MAVLink stream sets).
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                                        M.MAVLINK_MSG_ID_MISSION_CURRENT),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_BATTERY_STATUS,
                               M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, M.MAVLINK_MSG_ID_HOME_POSITION),
}

_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
            | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
            | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | M.MAV_SYS_STATUS_PREARM_CHECK)


@dataclass(frozen=True)
class VehicleState:
    """What the autopilot reports at one instant (its estimate: GPS glitches included)."""

    t_s: float
    time_unix_usec: int
    armed: bool
    mode: str
    custom_mode: int
    base_mode: int
    system_status: int
    landed_state: int
    gps_fix: bool
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    rel_alt_m: float
    local_ned_m: tuple[float, float, float]
    """Estimated position north, east, down from home, metres."""
    velocity_ned_m_s: tuple[float, float, float]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    home: tuple[float, float, float]
    """Home latitude, longitude (degrees) and altitude AMSL (metres)."""
    battery_remaining_pct: int
    battery_voltage_v: float
    battery_current_a: float
    battery_consumed_mah: float
    mission_seq: int
    mission_total: int
    mission_state: int

    @property
    def time_boot_ms(self) -> int:
        return int(self.t_s * 1000.0)

    @property
    def true_heading_cdeg(self) -> int:
        return round(math.degrees(self.yaw_rad) % 360.0 * 100) % 36000


def build(msg_id: int, s: VehicleState, mav: mavlink.MAVLink, flavour: Flavour) -> mavlink.MAVLink_message | None:
    """The telemetry message ``msg_id`` for state ``s``, or ``None`` when the autopilot would not send it now."""
    n, e, d = s.local_ned_m
    vn, ve, vd = s.velocity_ned_m_s
    lat, lon = round(s.lat_deg * 1e7), round(s.lon_deg * 1e7)
    if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
        return mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, flavour.autopilot, s.base_mode, s.custom_mode,
                                    s.system_status, 3)
    if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
        gps = M.MAV_SYS_STATUS_SENSOR_GPS if s.gps_fix else 0
        health = (_SENSORS & ~M.MAV_SYS_STATUS_SENSOR_GPS) | gps
        return mav.sys_status_encode(_SENSORS, _SENSORS, health, 150, round(s.battery_voltage_v * 1000),
                                     round(s.battery_current_a * 100), s.battery_remaining_pct, 0, 0, 0, 0, 0, 0)
    if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
        speed = math.hypot(vn, ve)
        cog = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) % 36000 if speed > 0.1 else 65535
        return mav.gps_raw_int_encode(round(s.t_s * 1e6), 3 if s.gps_fix else 1, lat if s.gps_fix else 0,
                                      lon if s.gps_fix else 0, round(s.alt_msl_m * 1000), 80, 120,
                                      round(speed * 100), cog, 14 if s.gps_fix else 3)
    if msg_id == M.MAVLINK_MSG_ID_SYSTEM_TIME:
        return mav.system_time_encode(s.time_unix_usec, s.time_boot_ms)
    if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
        return mav.attitude_encode(s.time_boot_ms, s.roll_rad, s.pitch_rad, s.yaw_rad, 0.0, 0.0, 0.0)
    if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        return mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, s.landed_state)
    if msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS:
        voltages = [round(s.battery_voltage_v * 1000)] + [65535] * 9
        return mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767, voltages,
                                         round(s.battery_current_a * 100), round(s.battery_consumed_mah), -1,
                                         s.battery_remaining_pct, 0, M.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0],
                                         0, 0)
    if msg_id == M.MAVLINK_MSG_ID_MISSION_CURRENT:
        return mav.mission_current_encode(s.mission_seq, s.mission_total, s.mission_state, 0)
    if msg_id == M.MAVLINK_MSG_ID_VFR_HUD:
        speed = math.hypot(vn, ve)
        return mav.vfr_hud_encode(speed, speed, round(math.degrees(s.yaw_rad)) % 360, 50 if s.armed else 0,
                                  s.alt_msl_m, -vd)
    if not s.gps_fix:
        # No position estimate yet: ArduPilot sends zeros in GLOBAL_POSITION_INT, PX4 sends nothing.
        if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and flavour.name == "ardupilot":
            return mav.global_position_int_encode(s.time_boot_ms, 0, 0, 0, 0, 0, 0, 0, 65535)
        return None
    if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        return mav.global_position_int_encode(s.time_boot_ms, lat, lon, round(s.alt_msl_m * 1000),
                                              round(s.rel_alt_m * 1000), round(vn * 100), round(ve * 100),
                                              round(vd * 100), s.true_heading_cdeg)
    if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        return mav.local_position_ned_encode(s.time_boot_ms, n, e, d, vn, ve, vd)
    if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
        h_lat, h_lon, h_alt = s.home
        return mav.home_position_encode(round(h_lat * 1e7), round(h_lon * 1e7), round(h_alt * 1000), 0.0, 0.0,
                                        0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, round(s.t_s * 1e6))
    return None


class Streams:
    """Per-message intervals and due times on the simulation clock."""

    def __init__(self, flavour: Flavour, step_s: float) -> None:
        self._defaults = {M.MAVLINK_MSG_ID_HEARTBEAT: 1.0, **flavour.default_rates_hz}
        self._step_s = step_s
        self.interval_s: dict[int, float] = {m: 1.0 / hz for m, hz in self._defaults.items()}
        self._due_s: dict[int, float] = dict.fromkeys(self.interval_s, 0.0)
        self.silenced: set[int] = set()

    def set_interval(self, msg_id: int, interval_us: float, t_s: float) -> bool:
        """Apply SET_MESSAGE_INTERVAL; ``False`` if the message cannot be streamed."""
        if msg_id in EVENTS:
            if interval_us < 0:
                self.silenced.add(msg_id)
            else:
                self.silenced.discard(msg_id)
            return True
        if msg_id not in STREAMABLE:
            return False
        if interval_us < 0:
            self.interval_s.pop(msg_id, None)
            self._due_s.pop(msg_id, None)
        elif interval_us == 0:
            if msg_id in self._defaults:
                self._schedule(msg_id, 1.0 / self._defaults[msg_id], t_s)
            else:
                self.interval_s.pop(msg_id, None)
                self._due_s.pop(msg_id, None)
        else:
            self._schedule(msg_id, max(interval_us * 1e-6, self._step_s), t_s)
        return True

    def interval_us(self, msg_id: int) -> int:
        """For MESSAGE_INTERVAL: µs, or −1 when not streamed (0 would mean "default rate")."""
        interval = self.interval_s.get(msg_id)
        return -1 if interval is None else round(interval * 1e6)

    def request_data_stream(self, stream_id: int, rate_hz: int, start: bool, t_s: float) -> None:
        groups = DATA_STREAMS.values() if stream_id == M.MAV_DATA_STREAM_ALL else [DATA_STREAMS.get(stream_id, ())]
        for group in groups:
            for msg_id in group:
                self.set_interval(msg_id, 1e6 / rate_hz if start and rate_hz > 0 else -1, t_s)

    def _schedule(self, msg_id: int, interval_s: float, t_s: float) -> None:
        self.interval_s[msg_id] = interval_s
        self._due_s[msg_id] = t_s

    def due(self, t_s: float, emit: Callable[[int], None]) -> None:
        """Call ``emit(msg_id)`` for every stream due at ``t_s`` (at most once per stream per step)."""
        for msg_id, due in list(self._due_s.items()):
            if due <= t_s + 1e-9:
                interval = self.interval_s[msg_id]
                # Keep the phase (no drift), but never queue a backlog after a pause.
                nxt = due + interval
                self._due_s[msg_id] = nxt if nxt > t_s else t_s + interval
                emit(msg_id)
