"""What makes the simulated autopilot look like ArduCopter or like PX4 to a client.

Each :class:`Flavour` is a table of facts (checked against the ArduPilot and PX4 sources, see DESIGN §7):
HEARTBEAT identity and custom-mode encoding, which modes exist and what they do, mission-protocol habits
(home at item 0, atomic or live uploads, legacy MISSION_REQUEST, invalid-sequence handling, partial writes,
re-request and give-up times), default message rates on a fresh link, and the few parameters it exposes.
The behaviour itself lives in :mod:`sitl.autopilot` and :mod:`sitl.mission`; they only read these tables.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink


class Behaviour(enum.Enum):
    """What the vehicle does in a mode."""

    HOLD = "hold"
    """Brake and hover where it is (pilot modes with the sticks centred)."""
    GUIDED = "guided"
    """Hover, accept takeoff and position targets from a companion."""
    MISSION = "mission"
    """Fly the stored mission."""
    RTL = "rtl"
    """Climb to the return altitude, fly home, land, disarm."""
    LAND = "land"
    """Descend where it is, disarm on touchdown."""
    TAKEOFF = "takeoff"
    """Climb to the takeoff altitude, then switch to the flavour's guided mode (PX4 AUTO.TAKEOFF)."""


@dataclass(frozen=True)
class Mode:
    name: str
    custom_mode: int
    behaviour: Behaviour
    armable: bool
    base_flags: int
    """``MAV_MODE_FLAG_*`` bits of HEARTBEAT.base_mode in this mode (armed bit and custom bit added later)."""


@dataclass(frozen=True)
class Param:
    """A parameter mapped onto a vehicle setting: ``setting = value × scale``."""

    name: str
    setting: str
    scale: float
    zero_is_none: bool = False
    """The setting may be ``None`` (no limit), which the parameter reads as 0."""


_MANUAL = mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
_STAB = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
_GUIDED = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
_AUTO = mavlink.MAV_MODE_FLAG_AUTO_ENABLED


def px4_custom_mode(main_mode: int, sub_mode: int) -> int:
    """PX4 packs ``custom_mode`` as ``main << 16 | sub << 24`` (``px4_custom_mode.h``)."""
    return (main_mode << 16) | (sub_mode << 24)


@dataclass(frozen=True)
class Flavour:
    name: str
    autopilot: int
    """HEARTBEAT.autopilot: 3 = ArduPilot, 12 = PX4."""
    modes: tuple[Mode, ...]
    boot_mode: str
    pilot_mode: str
    """The mode a pilot takeover switches to (LOITER / Position)."""
    mission_mode: str
    guided_mode: str
    rtl_mode: str
    land_mode: str
    takeoff_mode: str | None
    """PX4 has a takeoff mode; ArduCopter takes off inside GUIDED."""
    home_item: bool
    """Item 0 of the mission is the home position (ArduPilot)."""
    atomic_upload: bool
    """A new mission replaces the old one only after its last item (PX4); else items are written live."""
    request_int: bool
    """Ask for items with MISSION_REQUEST_INT (PX4) or the legacy MISSION_REQUEST (ArduPilot)."""
    recoverable_invalid_sequence: bool
    """An out-of-order item is answered with INVALID_SEQUENCE and the transfer goes on (ArduPilot); PX4 aborts."""
    partial_write: bool
    retry_s: float
    """Re-request an item after this long without it."""
    upload_timeout_s: float
    """Give up an upload after this long without any item."""
    default_rates_hz: dict[int, float]
    """Messages streamed on a fresh link before any rate is requested (HEARTBEAT is always 1 Hz)."""
    params: tuple[Param, ...]
    flight_sw_version: int
    capabilities: int
    rtl_altitude_m: float
    takeoff_altitude_m: float
    land_speed_m_s: float
    restarts_current: bool = True
    """``DO_SET_MISSION_CURRENT`` to the item being flown starts it again, e.g. a ``NAV_LOITER_TIME``'s timer
    (ArduCopter, measured); ``False``: it is answered UNSUPPORTED and the item goes on (PX4, measured on a hold:
    it left the 20 s hold 19.6 s after arriving, the command sent 12.4 s in)."""
    deferred: frozenset[int] = frozenset()
    """Message ids sent as deferred messages, a flag per channel with the latest value rather than a queue: on a
    TCP port whose client went away the latest of each waits, and the next client gets it first (ArduPilot,
    measured on the real ArduCopter, docs/real-autopilot.md: after a 5 s outage its first messages on the new
    connection were the CAMERA_FEEDBACK of the last image and the MISSION_ITEM_REACHED of the last waypoint,
    both from the outage; the images before that one were never sent)."""

    def mode(self, name: str) -> Mode:
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(name)

    def mode_from_custom(self, custom_mode: int) -> Mode | None:
        for m in self.modes:
            if m.custom_mode == custom_mode:
                return m
        return None

    def mode_from_command(self, param2: int, param3: int) -> Mode | None:
        """The mode asked for by MAV_CMD_DO_SET_MODE (param2 = custom mode, or PX4 main mode + param3 sub mode)."""
        if self.name == "px4":
            if not (0 <= param2 < 256 and 0 <= param3 < 256):
                return None
            return self.mode_from_custom(px4_custom_mode(param2, param3))
        return self.mode_from_custom(param2)


_CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)


def _version(major: int, minor: int, patch: int) -> int:
    # FIRMWARE_VERSION_TYPE_OFFICIAL in the low byte.
    return (major << 24) | (minor << 16) | (patch << 8) | 255


ARDUPILOT = Flavour(
    name="ardupilot",
    autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes=(
        Mode("STABILIZE", 0, Behaviour.HOLD, True, _MANUAL | _STAB),
        Mode("ALT_HOLD", 2, Behaviour.HOLD, True, _MANUAL | _STAB),
        Mode("AUTO", 3, Behaviour.MISSION, False, _MANUAL | _STAB | _GUIDED),
        Mode("GUIDED", 4, Behaviour.GUIDED, True, _MANUAL | _STAB | _GUIDED),
        Mode("LOITER", 5, Behaviour.HOLD, True, _MANUAL | _STAB),
        Mode("RTL", 6, Behaviour.RTL, False, _MANUAL | _STAB | _GUIDED),
        Mode("LAND", 9, Behaviour.LAND, False, _MANUAL | _STAB | _GUIDED),
        Mode("POSHOLD", 16, Behaviour.HOLD, True, _MANUAL | _STAB),
        Mode("BRAKE", 17, Behaviour.HOLD, True, _MANUAL | _STAB | _GUIDED),
    ),
    boot_mode="STABILIZE",
    pilot_mode="LOITER",
    mission_mode="AUTO",
    guided_mode="GUIDED",
    rtl_mode="RTL",
    land_mode="LAND",
    takeoff_mode=None,
    home_item=True,
    atomic_upload=False,
    request_int=False,
    recoverable_invalid_sequence=True,
    partial_write=True,
    retry_s=1.0,
    upload_timeout_s=8.0,
    # A fresh ArduPilot link carries HEARTBEAT and STATUSTEXT only until rates are requested.
    default_rates_hz={},
    params=(
        # ArduCopter 4.8 names and units (the real V4.8.0-dev: WPNAV_SPEED in cm/s became WP_SPD in m/s, ...).
        Param("WP_SPD", "speed_m_s", 1.0),
        Param("WP_ACC", "acceleration_m_s2", 1.0),
        Param("WP_JERK", "jerk_m_s3", 1.0, zero_is_none=True),
        Param("RTL_ALT_M", "rtl_altitude_m", 1.0),
        Param("LAND_SPEED", "land_speed_m_s", 0.01),
        Param("DISARM_DELAY", "auto_disarm_s", 1.0),
    ),
    flight_sw_version=_version(4, 5, 7),
    capabilities=_CAPABILITIES | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
    rtl_altitude_m=15.0,
    takeoff_altitude_m=2.5,
    land_speed_m_s=0.5,
    deferred=frozenset((mavlink.MAVLINK_MSG_ID_CAMERA_FEEDBACK, mavlink.MAVLINK_MSG_ID_MISSION_ITEM_REACHED)),
)

_AUTO_FLAGS = _AUTO | _STAB | _GUIDED
PX4 = Flavour(
    name="px4",
    autopilot=mavlink.MAV_AUTOPILOT_PX4,
    modes=(
        Mode("MANUAL", px4_custom_mode(1, 0), Behaviour.HOLD, True, _MANUAL),
        Mode("ALTCTL", px4_custom_mode(2, 0), Behaviour.HOLD, True, _MANUAL | _STAB),
        Mode("POSCTL", px4_custom_mode(3, 0), Behaviour.HOLD, True, _MANUAL | _STAB | _GUIDED),
        Mode("AUTO_TAKEOFF", px4_custom_mode(4, 2), Behaviour.TAKEOFF, True, _AUTO_FLAGS),
        Mode("AUTO_LOITER", px4_custom_mode(4, 3), Behaviour.GUIDED, True, _AUTO_FLAGS),
        Mode("AUTO_MISSION", px4_custom_mode(4, 4), Behaviour.MISSION, True, _AUTO_FLAGS),
        Mode("AUTO_RTL", px4_custom_mode(4, 5), Behaviour.RTL, False, _AUTO_FLAGS),
        Mode("AUTO_LAND", px4_custom_mode(4, 6), Behaviour.LAND, False, _AUTO_FLAGS),
        Mode("STABILIZED", px4_custom_mode(7, 0), Behaviour.HOLD, True, _MANUAL | _STAB),
    ),
    boot_mode="POSCTL",
    pilot_mode="POSCTL",
    mission_mode="AUTO_MISSION",
    guided_mode="AUTO_LOITER",
    rtl_mode="AUTO_RTL",
    land_mode="AUTO_LAND",
    takeoff_mode="AUTO_TAKEOFF",
    home_item=False,
    atomic_upload=True,
    request_int=True,
    recoverable_invalid_sequence=False,
    partial_write=False,
    restarts_current=False,
    retry_s=0.25,
    upload_timeout_s=5.0,
    default_rates_hz={
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    },
    params=(
        Param("MPC_XY_CRUISE", "speed_m_s", 1.0),
        Param("MPC_ACC_HOR", "acceleration_m_s2", 1.0),
        Param("MPC_JERK_AUTO", "jerk_m_s3", 1.0, zero_is_none=True),
        Param("RTL_RETURN_ALT", "rtl_altitude_m", 1.0),
        Param("MPC_LAND_SPEED", "land_speed_m_s", 1.0),
        Param("MIS_TAKEOFF_ALT", "takeoff_altitude_m", 1.0),
        Param("COM_DISARM_PRFLT", "auto_disarm_s", 1.0),
        Param("TRIG_MODE", "trigger_mode", 1.0),
    ),
    flight_sw_version=_version(1, 15, 0),
    capabilities=_CAPABILITIES | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
    rtl_altitude_m=60.0,
    takeoff_altitude_m=2.5,
    land_speed_m_s=0.7,
)

FLAVOURS: dict[str, Flavour] = {f.name: f for f in (ARDUPILOT, PX4)}


def flavour(name: str) -> Flavour:
    try:
        return FLAVOURS[name]
    except KeyError:
        raise ValueError(f"sitl: flavour {name!r} is not one of {', '.join(FLAVOURS)}") from None
