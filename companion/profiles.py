"""Autopilot profiles: every ArduPilot / PX4 difference the companion has to respect (DESIGN §7).

A profile is chosen from the autopilot's HEARTBEAT (``autopilot`` = 3 ArduPilot, 12 PX4) and owns:

- mode numbers: ArduCopter ``custom_mode`` (STABILIZE 0, ALT_HOLD 2, AUTO 3, GUIDED 4, LOITER 5, RTL 6, LAND 9,
  POSHOLD 16, BRAKE 17); PX4 ``custom_mode = sub_mode << 24 | main_mode << 16`` (AUTO = main 4 with sub modes
  READY 1, TAKEOFF 2, LOITER 3, MISSION 4, RTL 5, LAND 6), both set with ``DO_SET_MODE`` (param1 =
  ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``, param2 = custom or main mode, param3 = PX4 sub mode);
- the mission layout: ArduPilot's item 0 is home (a placeholder is uploaded and ignored on download), PX4's
  item 0 is a normal item;
- how a mission is replaced in flight: both keep the flown prefix and replace the tail. ArduPilot writes uploads
  into the live mission item by item and keeps the current index, so when the current item must change the
  profile follows the upload with ``DO_SET_MISSION_CURRENT``; PX4 switches the whole mission in atomically after
  the last item and retargets to the item flagged ``current``, so the flag goes into the upload itself;
- how uploads meet ArduCopter's mission change detector: after every write it sees while flying a waypoint in
  AUTO, the real ArduCopter V4.8.0-dev restarts the current command and sends CRITICAL "Auto mission changed,
  restarted command", whatever was written (an identical rewrite of the last item does it too; measured, see
  docs/real-autopilot.md), once per pass of its receive loop. So ArduPilot uploads are bursts in one transfer
  (``burst_upload``): one restart per upload. ``min_queue_depth`` 2 keeps the restarted leg a long one;
- the camera messages to expect: ``CAMERA_FEEDBACK`` (ArduPilot), ``CAMERA_TRIGGER`` + ``CAMERA_IMAGE_CAPTURED``
  (PX4). The companion accepts all three from either; the profile only says which rates to request.

Mode names used across the companion: ``AUTO`` (ArduPilot AUTO / PX4 AUTO.MISSION), ``GUIDED``, ``LOITER``
(ArduPilot LOITER / PX4 AUTO.LOITER), ``RTL``, ``LAND``, ``TAKEOFF``, and the rest by their own names.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.mav import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MSG_CAMERA_FEEDBACK,
    MSG_CAMERA_IMAGE_CAPTURED,
    MSG_CAMERA_TRIGGER,
)

_ARDUCOPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                     7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 15: "AUTOTUNE", 16: "POSHOLD",
                     17: "BRAKE", 18: "THROW", 21: "SMART_RTL", 27: "AUTO_RTL"}
_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}
_PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "AUTO", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
                 9: "PRECLAND"}
_PX4_AUTO_MAIN = 4


@dataclass(frozen=True)
class AutopilotProfile:
    """The quirks of one autopilot family."""

    name: str
    """``ardupilot`` or ``px4``."""
    autopilot: int
    """``MAV_AUTOPILOT`` value in the HEARTBEAT."""
    home_is_item0: bool
    """Item 0 of the mission is home (ArduPilot)."""
    atomic_upload: bool
    """Uploads replace the mission only after the last item arrives (PX4)."""
    camera_messages: tuple[int, ...]
    """Message ids of the camera events this autopilot emits."""
    min_queue_depth: int
    """Waypoints to keep queued beyond the one being flown to, so that appending does not disturb it."""
    burst_upload: bool = False
    """Send every item of an upload at once after the opening message (see :class:`companion.mission.
    MissionUpload`), in one transfer: ArduCopter restarts its current waypoint once per write it sees in AUTO."""
    restarts_hold: bool = False
    """``DO_SET_MISSION_CURRENT`` to the ``NAV_LOITER_TIME`` the vehicle is flying restarts its timer (ArduCopter,
    measured: it left the 20 s hold 20.2 s after the command, 32.4 s after arriving). PX4 answers it
    UNSUPPORTED (3) and leaves the hold when its time is up (measured; :class:`companion.hold.HoldKeeper`)."""

    @property
    def first_seq(self) -> int:
        """The sequence number of the companion's first item on the vehicle."""
        return 1 if self.home_is_item0 else 0

    def mode_name(self, custom_mode: int) -> str:
        """The companion's name for a HEARTBEAT ``custom_mode``."""
        if self.name == "ardupilot":
            return _ARDUCOPTER_MODES.get(custom_mode, f"MODE{custom_mode}")
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        if main == _PX4_AUTO_MAIN:
            return _PX4_AUTO_SUB.get(sub, f"AUTO.{sub}")
        return _PX4_MAIN.get(main, f"MODE{main}")

    def mode_params(self, mode: str) -> tuple[float, float, float]:
        """``DO_SET_MODE`` (param1, param2, param3) for a mode name; ``ValueError`` if it has none."""
        if self.name == "ardupilot":
            for number, name in _ARDUCOPTER_MODES.items():
                if name == mode:
                    return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number), 0.0)
        else:
            for sub, name in _PX4_AUTO_SUB.items():
                if name == mode:
                    return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(_PX4_AUTO_MAIN), float(sub))
            for main, name in _PX4_MAIN.items():
                if name == mode:
                    return (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), 0.0)
        raise ValueError(f"{self.name}: no mode named {mode!r}")

    def custom_mode(self, mode: str) -> int:
        """The HEARTBEAT ``custom_mode`` this autopilot reports in ``mode``."""
        _, p2, p3 = self.mode_params(mode)
        if self.name == "ardupilot":
            return int(p2)
        return (int(p3) << 24) | (int(p2) << 16)


ARDUPILOT = AutopilotProfile("ardupilot", MAV_AUTOPILOT_ARDUPILOTMEGA, home_is_item0=True, atomic_upload=False,
                             camera_messages=(MSG_CAMERA_FEEDBACK,), min_queue_depth=2, burst_upload=True,
                             restarts_hold=True)
PX4 = AutopilotProfile("px4", MAV_AUTOPILOT_PX4, home_is_item0=False, atomic_upload=True,
                       camera_messages=(MSG_CAMERA_TRIGGER, MSG_CAMERA_IMAGE_CAPTURED), min_queue_depth=1)
PROFILES = {p.name: p for p in (ARDUPILOT, PX4)}


def profile_for(autopilot: int) -> AutopilotProfile | None:
    """The profile of a HEARTBEAT's ``autopilot`` field, ``None`` for autopilots the companion does not fly."""
    for p in (ARDUPILOT, PX4):
        if p.autopilot == autopilot:
            return p
    return None
