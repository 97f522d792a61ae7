"""Dispatch of received MAVLink messages to the autopilot: commands, modes, parameters, rates, time sync.

Every COMMAND_LONG / COMMAND_INT addressed to the autopilot (system 1, component 1 or 0) is answered with a
COMMAND_ACK; commands the stand-in does not implement get MAV_RESULT_UNSUPPORTED. Every received command is
logged at info level on the ``sitl`` logger.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl import telemetry
from sitl.autopilot import FAILED, OK, Autopilot
from sitl.telemetry import Streams

log = logging.getLogger("sitl")
M = mavlink

SYSTEM_ID = 1
COMPONENT_ID = 1
_FORCE_MAGIC = 21196
_MISSION_MESSAGES = frozenset({
    "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_REQUEST_LIST", "MISSION_REQUEST",
    "MISSION_REQUEST_INT", "MISSION_CLEAR_ALL", "MISSION_WRITE_PARTIAL_LIST", "MISSION_ACK",
})


@dataclass(frozen=True)
class Command:
    """COMMAND_LONG and COMMAND_INT in one shape (``x``/``y`` are param5/param6, degE7 in COMMAND_INT)."""

    command: int
    params: tuple[float, float, float, float]
    x: float
    y: float
    z: float
    is_int: bool


def _int(value: float, default: int = 0) -> int:
    """A command parameter as an integer; NaN (an unused parameter, as MAVSDK sends them) → ``default``."""
    return round(value) if math.isfinite(value) else default


def _addressed_to_us(msg: mavlink.MAVLink_message) -> bool:
    system = getattr(msg, "target_system", 0)
    component = getattr(msg, "target_component", 0)
    return system in (0, SYSTEM_ID) and component in (0, COMPONENT_ID)


class Dispatcher:
    """Routes messages to :class:`Autopilot`, its mission server and the telemetry streams."""

    def __init__(self, autopilot: Autopilot, streams: Streams) -> None:
        self.ap = autopilot
        self.streams = streams
        self.mav = autopilot.mav

    def handle(self, msg: mavlink.MAVLink_message, t_s: float) -> None:
        """Act on one message; a message the handlers choke on is logged and dropped, never fatal."""
        try:
            self._handle(msg, t_s)
        except Exception:  # noqa: BLE001 - a malformed message must not stop the vehicle
            log.exception("sitl: could not handle %s", msg)

    def _handle(self, msg: mavlink.MAVLink_message, t_s: float) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_ACK":
            self.ap.acknowledged(int(msg.command))  # an answer to a command PX4 sent its components
            return
        if kind == "HEARTBEAT" or not _addressed_to_us(msg):
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            log.info("sitl: received %s", msg)
            self._command(msg, t_s)
        elif kind in _MISSION_MESSAGES:
            self.ap.server.handle(msg, t_s)
        elif kind == "MISSION_SET_CURRENT":
            log.info("sitl: received %s", msg)
            if self.ap.mission.set_current(msg.seq, t_s) != OK and self.ap.flavour.name == "px4":
                self.ap.mission.send_current()
        elif kind == "SET_MODE":
            log.info("sitl: received %s", msg)
            mode = self.ap.flavour.mode_from_custom(msg.custom_mode)
            result = M.MAV_RESULT_DENIED if mode is None else self.ap.set_mode(mode, t_s)
            self.ap.send(self.mav.command_ack_encode(M.MAVLINK_MSG_ID_SET_MODE, result, 0, 0,
                                                     msg.get_srcSystem(), msg.get_srcComponent()))
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                self.ap.send(self.mav.timesync_encode(round(t_s * 1e9), msg.ts1))
        elif kind in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            self._param(msg, kind)
        elif kind == "REQUEST_DATA_STREAM" and self.ap.flavour.name == "ardupilot":
            log.info("sitl: received %s", msg)
            self.streams.request_data_stream(msg.req_stream_id, msg.req_message_rate, bool(msg.start_stop), t_s)

    # -- commands --------------------------------------------------------------------------------------------
    def _command(self, msg: mavlink.MAVLink_message, t_s: float) -> None:
        if msg.get_type() == "COMMAND_INT":
            cmd = Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4), msg.x, msg.y, msg.z, True)
        else:
            cmd = Command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4), msg.param5, msg.param6,
                          msg.param7, False)
        follow_up: list[mavlink.MAVLink_message] = []
        result = self._execute(cmd, t_s, follow_up)
        self.ap.send(self.mav.command_ack_encode(cmd.command, result, 0, 0, msg.get_srcSystem(),
                                                 msg.get_srcComponent()))
        for m in follow_up:
            self.ap.send(m)

    def _execute(self, cmd: Command, t_s: float, follow_up: list[mavlink.MAVLink_message]) -> int:
        ap, p = self.ap, cmd.params
        c = cmd.command
        if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _int(p[1]) == _FORCE_MAGIC
            return ap.arm(t_s, force) if _int(p[0]) == 1 else ap.disarm(t_s, force)
        if c == M.MAV_CMD_DO_SET_MODE:
            mode = ap.flavour.mode_from_command(_int(p[1], -1), _int(p[2]))
            return M.MAV_RESULT_DENIED if mode is None else ap.set_mode(mode, t_s)
        if c == M.MAV_CMD_NAV_TAKEOFF:
            if ap.flavour.name == "px4":
                altitude = cmd.z - ap.home[2] if math.isfinite(cmd.z) else ap.settings.takeoff_altitude_m
            else:
                altitude = cmd.z
            return ap.takeoff(altitude, t_s)
        if c == M.MAV_CMD_MISSION_START:
            result = ap.set_mode(ap.flavour.mode(ap.flavour.mission_mode), t_s)
            first = _int(p[0])
            if result != OK:
                return result
            if ap.store.first_index < first < len(ap.store):
                ap.mission.waiting_for_start = False
                return ap.mission.set_current(first, t_s)
            ap.mission.start(t_s)
            return OK
        if c == M.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = _int(p[0], -1)
            if not ap.flavour.restarts_current and seq == ap.mission.current and ap.mission.active:
                return M.MAV_RESULT_UNSUPPORTED
            return ap.mission.set_current(seq, t_s)
        if c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.set_mode(ap.flavour.mode(ap.flavour.rtl_mode), t_s)
        if c == M.MAV_CMD_NAV_LAND:
            return ap.set_mode(ap.flavour.mode(ap.flavour.land_mode), t_s)
        if c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            interval_us = p[1] if math.isfinite(p[1]) else 0.0
            return OK if self.streams.set_interval(_int(p[0], -1), interval_us, t_s) else FAILED
        if c == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            follow_up.append(self.mav.message_interval_encode(_int(p[0]), self.streams.interval_us(_int(p[0]))))
            return OK
        if c == M.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(_int(p[0], -1), follow_up)
        if c == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, follow_up)
        if c == M.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(M.MAVLINK_MSG_ID_HOME_POSITION, follow_up)
        if c == M.MAV_CMD_DO_DIGICAM_CONTROL:
            if _int(cmd.x) == 1:
                ap.capture(t_s)
            return OK
        if c == M.MAV_CMD_IMAGE_START_CAPTURE:
            ap.capture(t_s)
            return OK
        if c == M.MAV_CMD_DO_CHANGE_SPEED:
            if not (math.isfinite(p[1]) and p[1] > 0):
                return FAILED
            ap.settings.speed_m_s = float(p[1])
            return OK
        return M.MAV_RESULT_UNSUPPORTED

    def _request_message(self, msg_id: int, follow_up: list[mavlink.MAVLink_message]) -> int:
        ap = self.ap
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            follow_up.append(self.mav.autopilot_version_encode(
                ap.flavour.capabilities, ap.flavour.flight_sw_version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                0x5349544C, [0] * 18))
            return OK
        if msg_id not in telemetry.STREAMABLE:
            return M.MAV_RESULT_UNSUPPORTED
        msg = telemetry.build(msg_id, ap.state(), self.mav, ap.flavour)
        if msg is None:
            return FAILED
        follow_up.append(msg)
        return OK

    # -- parameters ------------------------------------------------------------------------------------------
    def _param(self, msg: mavlink.MAVLink_message, kind: str) -> None:
        params = self.ap.flavour.params
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(params)):
                self._send_param(i)
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
        index = next((i for i, prm in enumerate(params) if prm.name == name), None)
        by_name = True
        if kind == "PARAM_REQUEST_READ" and msg.param_index >= 0:
            index = msg.param_index if msg.param_index < len(params) else None
            by_name = False
        if index is None or params[index].name in self.ap.faults.unknown_params:
            return  # an unknown name gets no answer (both firmwares)
        if kind == "PARAM_SET":
            log.info("sitl: received %s", msg)
            value = float(msg.param_value)
            prm = params[index]
            if not (math.isfinite(value) and value >= 0):
                self.ap.statustext(M.MAV_SEVERITY_WARNING, f"Param {name}: bad value {value}")
            else:
                setattr(self.ap.settings, prm.setting, None if prm.zero_is_none and value == 0 else value * prm.scale)
        # ArduPilot answers a read by name with param_index -1 (65535 on the wire); PX4 with the index.
        self._send_param(index, by_name and kind == "PARAM_REQUEST_READ" and self.ap.flavour.name == "ardupilot")

    def _send_param(self, index: int, unindexed: bool = False) -> None:
        prm = self.ap.flavour.params[index]
        setting = getattr(self.ap.settings, prm.setting)
        value = 0.0 if setting is None else setting / prm.scale
        self.ap.send(self.mav.param_value_encode(prm.name.encode(), value, M.MAV_PARAM_TYPE_REAL32,
                                                 len(self.ap.flavour.params), 65535 if unindexed else index))
