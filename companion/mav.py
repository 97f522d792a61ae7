"""The MAVLink numbers the companion uses, in one place, taken from pymavlink's dialect where it defines them.

The companion speaks the ``ardupilotmega`` dialect (a superset of ``common``, which is what PX4 speaks). Every
module imports its message ids, commands, frames, results and states from here, so a number is written down once
and comes from the MAVLink XML through pymavlink; the few the installed dialect does not define are spelt out
with the XML's value and said so. Autopilot-specific mode numbers (ArduCopter and PX4 ``custom_mode``) are the
autopilot profiles' (:mod:`companion.profiles`), not here.
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as _mavlink

mavlink: Any = _mavlink
"""The dialect module (message classes, ``MAVLink`` encoder, every enum)."""

# --- messages -------------------------------------------------------------------------------------------------
MSG_SYSTEM_TIME: int = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
MSG_GLOBAL_POSITION_INT: int = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_MISSION_CURRENT: int = mavlink.MAVLINK_MSG_ID_MISSION_CURRENT
MSG_COMMAND_INT: int = mavlink.MAVLINK_MSG_ID_COMMAND_INT
MSG_COMMAND_LONG: int = mavlink.MAVLINK_MSG_ID_COMMAND_LONG
MSG_CAMERA_TRIGGER: int = mavlink.MAVLINK_MSG_ID_CAMERA_TRIGGER
MSG_CAMERA_FEEDBACK: int = mavlink.MAVLINK_MSG_ID_CAMERA_FEEDBACK
MSG_HOME_POSITION: int = mavlink.MAVLINK_MSG_ID_HOME_POSITION
MSG_EXTENDED_SYS_STATE: int = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_CAMERA_IMAGE_CAPTURED: int = mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED

# --- components -----------------------------------------------------------------------------------------------
MAV_COMP_ID_AUTOPILOT1: int = mavlink.MAV_COMP_ID_AUTOPILOT1
MAV_COMP_ID_ONBOARD_COMPUTER: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
"""The companion's own component id (191)."""
MAV_COMP_ID_MISSIONPLANNER: int = mavlink.MAV_COMP_ID_MISSIONPLANNER
"""The scripted operator's component id (190), a ground station's."""

# --- commands -------------------------------------------------------------------------------------------------
MAV_CMD_NAV_WAYPOINT: int = mavlink.MAV_CMD_NAV_WAYPOINT
MAV_CMD_NAV_LOITER_UNLIM: int = mavlink.MAV_CMD_NAV_LOITER_UNLIM
MAV_CMD_NAV_LOITER_TURNS: int = mavlink.MAV_CMD_NAV_LOITER_TURNS
MAV_CMD_NAV_LOITER_TIME: int = mavlink.MAV_CMD_NAV_LOITER_TIME
MAV_CMD_NAV_LAST: int = mavlink.MAV_CMD_NAV_LAST
"""Commands numbered above it are not NAV commands (DO and CONDITION items)."""
MISSION_STATE_NOT_STARTED: int = mavlink.MISSION_STATE_NOT_STARTED
MISSION_STATE_COMPLETE: int = mavlink.MISSION_STATE_COMPLETE
MAV_CMD_NAV_RETURN_TO_LAUNCH: int = mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH
MAV_CMD_NAV_LAND: int = mavlink.MAV_CMD_NAV_LAND
MAV_CMD_NAV_TAKEOFF: int = mavlink.MAV_CMD_NAV_TAKEOFF
MAV_CMD_NAV_LOITER_TO_ALT: int = mavlink.MAV_CMD_NAV_LOITER_TO_ALT
MAV_CMD_NAV_SPLINE_WAYPOINT: int = mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT
MAV_CMD_NAV_VTOL_TAKEOFF: int = mavlink.MAV_CMD_NAV_VTOL_TAKEOFF
MAV_CMD_NAV_VTOL_LAND: int = mavlink.MAV_CMD_NAV_VTOL_LAND
MAV_CMD_DO_SET_MODE: int = mavlink.MAV_CMD_DO_SET_MODE
MAV_CMD_DO_CHANGE_SPEED: int = mavlink.MAV_CMD_DO_CHANGE_SPEED
MAV_CMD_DO_DIGICAM_CONTROL: int = mavlink.MAV_CMD_DO_DIGICAM_CONTROL
MAV_CMD_DO_SET_MISSION_CURRENT: int = mavlink.MAV_CMD_DO_SET_MISSION_CURRENT
MAV_CMD_MISSION_START: int = mavlink.MAV_CMD_MISSION_START
MAV_CMD_COMPONENT_ARM_DISARM: int = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
MAV_CMD_SET_MESSAGE_INTERVAL: int = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
MAV_CMD_REQUEST_MESSAGE: int = mavlink.MAV_CMD_REQUEST_MESSAGE
MAV_CMD_USER_1: int = mavlink.MAV_CMD_USER_1
"""The companion's hand-over request from a ground station (param1 = 1)."""

# --- frames, speed types --------------------------------------------------------------------------------------
MAV_FRAME_GLOBAL: int = mavlink.MAV_FRAME_GLOBAL
MAV_FRAME_MISSION: int = mavlink.MAV_FRAME_MISSION
MAV_FRAME_GLOBAL_RELATIVE_ALT: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
MAV_FRAME_GLOBAL_INT: int = mavlink.MAV_FRAME_GLOBAL_INT
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
MAV_FRAME_GLOBAL_TERRAIN_ALT: int = mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT
MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: int = mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT
SPEED_TYPE_GROUNDSPEED: int = getattr(mavlink, "SPEED_TYPE_GROUNDSPEED", 1)
"""``DO_CHANGE_SPEED`` param1 for a ground speed (common.xml ``SPEED_TYPE``, 1): pymavlink 2.4.50 defines it,
older releases that ``pyproject.toml`` allows may not, hence the XML's value as the fallback."""

# --- mission protocol and command results ---------------------------------------------------------------------
MAV_MISSION_TYPE_MISSION: int = mavlink.MAV_MISSION_TYPE_MISSION
MAV_MISSION_ACCEPTED: int = mavlink.MAV_MISSION_ACCEPTED
MAV_MISSION_INVALID_SEQUENCE: int = mavlink.MAV_MISSION_INVALID_SEQUENCE
MAV_MISSION_DENIED: int = mavlink.MAV_MISSION_DENIED
MAV_MISSION_OPERATION_CANCELLED: int = mavlink.MAV_MISSION_OPERATION_CANCELLED
MAV_RESULT_ACCEPTED: int = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_TEMPORARILY_REJECTED: int = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_IN_PROGRESS: int = mavlink.MAV_RESULT_IN_PROGRESS

# --- heartbeat: types, autopilots, modes, states --------------------------------------------------------------
MAV_TYPE_GCS: int = mavlink.MAV_TYPE_GCS
MAV_TYPE_ONBOARD_CONTROLLER: int = mavlink.MAV_TYPE_ONBOARD_CONTROLLER
MULTICOPTER_TYPES = frozenset({mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_COAXIAL, mavlink.MAV_TYPE_HELICOPTER,
                               mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_TYPE_OCTOROTOR, mavlink.MAV_TYPE_TRICOPTER,
                               mavlink.MAV_TYPE_DODECAROTOR})
"""The vehicle types the companion flies: its missions, modes and flight model are a multicopter's (ArduPlane
and ArduRover also report ``MAV_AUTOPILOT_ARDUPILOTMEGA``, and RTL = 6 is FBWB on a plane)."""
NOT_AUTOPILOT_TYPES = frozenset({mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GIMBAL,
                                 mavlink.MAV_TYPE_ADSB})
"""HEARTBEAT types that are never the vehicle, whatever their ``autopilot`` field says."""
MAV_AUTOPILOT_ARDUPILOTMEGA: int = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_AUTOPILOT_PX4: int = mavlink.MAV_AUTOPILOT_PX4
MAV_AUTOPILOT_INVALID: int = mavlink.MAV_AUTOPILOT_INVALID
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: int = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_MODE_FLAG_SAFETY_ARMED: int = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MAV_STATE_ACTIVE: int = mavlink.MAV_STATE_ACTIVE
MAV_STATE_CRITICAL: int = mavlink.MAV_STATE_CRITICAL
MAV_STATE_EMERGENCY: int = mavlink.MAV_STATE_EMERGENCY
FAILSAFE_STATES = frozenset({MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY})
"""``HEARTBEAT.system_status`` values that mean the autopilot is in a failsafe: the companion lets go."""
MAV_LANDED_STATE_UNDEFINED: int = mavlink.MAV_LANDED_STATE_UNDEFINED
MAV_LANDED_STATE_ON_GROUND: int = mavlink.MAV_LANDED_STATE_ON_GROUND

# --- STATUSTEXT severities ------------------------------------------------------------------------------------
SEVERITY: dict[str, int] = {"warning": mavlink.MAV_SEVERITY_WARNING, "notice": mavlink.MAV_SEVERITY_NOTICE,
                            "info": mavlink.MAV_SEVERITY_INFO}
