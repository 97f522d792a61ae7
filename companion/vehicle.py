"""What the companion knows about the vehicle, learnt from its telemetry, and camera events made uniform.

:class:`VehicleState` follows the autopilot (the component-1 HEARTBEAT whose ``autopilot`` is not INVALID):
mode, armed, landed state, position history, home, mission progress, clock. It never sends anything.

Camera events: ArduPilot's ``CAMERA_FEEDBACK`` (pose, ``time_usec`` in GPS-derived Unix time), PX4's
``CAMERA_IMAGE_CAPTURED`` (pose, ``time_boot_ms``) and ``CAMERA_TRIGGER`` (``time_usec`` since boot or Unix
time, no pose) all become one :class:`Capture` ``(image index, capture time in autopilot seconds since boot,
pose)``. Unix times are mapped to boot time with ``SYSTEM_TIME``; a capture without a pose gets one interpolated
linearly in time from the GLOBAL_POSITION_INT history. PX4 sends TRIGGER and IMAGE_CAPTURED for the same image:
captures are de-duplicated by image index, the one with a measured pose wins.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from companion.profiles import MAV_MODE_FLAG_SAFETY_ARMED, AutopilotProfile, profile_for

MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
_UNIX_EPOCH_MIN_US = 10**15  # anything later than 2001-09 is a Unix time, not time since boot
_HISTORY_S = 120.0


@dataclass(frozen=True)
class PositionFix:
    time_s: float
    """Autopilot seconds since boot."""
    lat_deg: float
    lon_deg: float
    relative_alt_m: float


@dataclass(frozen=True)
class Capture:
    """One image: which, when, where."""

    image_index: int
    time_s: float
    """Capture time, autopilot seconds since boot."""
    lat_deg: float
    lon_deg: float
    relative_alt_m: float
    yaw_deg: float | None
    pose_measured: bool
    """``False`` when the pose was interpolated from the position history."""
    message: str
    """The message it came from."""


class VehicleState:
    """The autopilot's state as last reported."""

    def __init__(self) -> None:
        self.system_id: int | None = None
        self.component_id: int | None = None
        self.profile: AutopilotProfile | None = None
        self.heartbeat_local_s: float | None = None
        """Local monotonic time of the last autopilot HEARTBEAT."""
        self.heard_local_s: float | None = None
        """Local monotonic time of the last message of any kind from the autopilot."""
        self.custom_mode: int | None = None
        self.armed = False
        self.system_status = 0
        self.landed_state = MAV_LANDED_STATE_UNDEFINED
        self.home: tuple[float, float, float] | None = None
        """``(lat_deg, lon_deg, alt_msl_m)`` from HOME_POSITION."""
        self.mission_current: int | None = None
        self.mission_total: int | None = None
        self.last_reached: int | None = None
        self.boot_time_s: float | None = None
        """Latest autopilot time since boot seen in any message."""
        self._unix_minus_boot_us: int | None = None
        self._fixes: deque[PositionFix] = deque()
        self._captured: dict[int, Capture] = {}
        self.reboots = 0

    # --- derived -------------------------------------------------------------------------------------------------
    @property
    def known(self) -> bool:
        return self.profile is not None

    @property
    def mode(self) -> str | None:
        if self.profile is None or self.custom_mode is None:
            return None
        return self.profile.mode_name(self.custom_mode)

    @property
    def position(self) -> PositionFix | None:
        return self._fixes[-1] if self._fixes else None

    def heartbeat_age_s(self, local_now_s: float) -> float:
        return math.inf if self.heartbeat_local_s is None else local_now_s - self.heartbeat_local_s

    def silence_s(self, local_now_s: float) -> float:
        """Seconds since anything at all was heard from the autopilot."""
        return math.inf if self.heard_local_s is None else local_now_s - self.heard_local_s

    def airborne(self, min_altitude_m: float) -> bool:
        if self.landed_state != MAV_LANDED_STATE_UNDEFINED:
            return self.landed_state != MAV_LANDED_STATE_ON_GROUND
        p = self.position
        return p is not None and p.relative_alt_m > min_altitude_m

    def position_at(self, time_s: float) -> PositionFix | None:
        """The position at autopilot time ``time_s``, interpolated linearly (clamped to the history's ends)."""
        if not self._fixes:
            return None
        times = [f.time_s for f in self._fixes]
        i = bisect.bisect_left(times, time_s)
        if i <= 0:
            return self._fixes[0]
        if i >= len(times):
            return self._fixes[-1]
        a, b = self._fixes[i - 1], self._fixes[i]
        w = 0.0 if b.time_s == a.time_s else (time_s - a.time_s) / (b.time_s - a.time_s)
        return PositionFix(time_s, a.lat_deg + w * (b.lat_deg - a.lat_deg), a.lon_deg + w * (b.lon_deg - a.lon_deg),
                           a.relative_alt_m + w * (b.relative_alt_m - a.relative_alt_m))

    def best_capture(self, image_index: int) -> Capture | None:
        """The best-known version of an image reported earlier (a measured pose replaces an interpolated one)."""
        return self._captured.get(image_index)

    # --- updates -------------------------------------------------------------------------------------------------
    def is_autopilot(self, msg: Any) -> bool:
        """Whether ``msg`` comes from the autopilot this state follows (the first one heard)."""
        if self.system_id is None:
            return False
        return bool(msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == self.component_id)

    def handle(self, msg: Any, local_now_s: float) -> Capture | None:
        """Update from one message; returns a new :class:`Capture` when the message reports one."""
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._heartbeat(msg, local_now_s)
            return None
        if not self.is_autopilot(msg):
            return None
        self.heard_local_s = local_now_s
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            self._clock(boot_ms / 1e3)
        if kind == "GLOBAL_POSITION_INT":
            if msg.lat == 0 and msg.lon == 0:
                return None  # no EKF origin yet
            fix = PositionFix(msg.time_boot_ms / 1e3, msg.lat / 1e7, msg.lon / 1e7, msg.relative_alt / 1e3)
            self._fixes.append(fix)
            while self._fixes and self._fixes[0].time_s < fix.time_s - _HISTORY_S:
                self._fixes.popleft()
        elif kind == "HOME_POSITION":
            self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif kind == "MISSION_CURRENT":
            self.mission_current = int(msg.seq)
            self.mission_total = int(getattr(msg, "total", 0)) or self.mission_total
        elif kind == "MISSION_ITEM_REACHED":
            self.last_reached = int(msg.seq)
        elif kind == "SYSTEM_TIME":
            if msg.time_unix_usec > 0 and msg.time_boot_ms > 0:
                self._unix_minus_boot_us = int(msg.time_unix_usec) - int(msg.time_boot_ms) * 1000
        elif kind == "CAMERA_FEEDBACK":
            return self._capture(int(msg.img_idx), self._usec_to_boot_s(int(msg.time_usec)),
                                 (msg.lat / 1e7, msg.lng / 1e7, float(msg.alt_rel)), float(msg.yaw), kind)
        elif kind == "CAMERA_IMAGE_CAPTURED":
            if msg.capture_result != 1:
                return None
            pose = (msg.lat / 1e7, msg.lon / 1e7, msg.relative_alt / 1e3)
            return self._capture(int(msg.image_index), msg.time_boot_ms / 1e3, pose, None, kind)
        elif kind == "CAMERA_TRIGGER":
            return self._capture(int(msg.seq), self._usec_to_boot_s(int(msg.time_usec)), None, None, kind)
        return None

    def _heartbeat(self, msg: Any, local_now_s: float) -> None:
        if msg.get_srcComponent() != 1 or msg.type in (6, 18, 26, 27):  # GCS, onboard, gimbal, ADS-B
            return
        profile = profile_for(int(msg.autopilot))
        if profile is None:
            return
        if self.system_id is None:
            self.system_id, self.component_id, self.profile = msg.get_srcSystem(), msg.get_srcComponent(), profile
        elif msg.get_srcSystem() != self.system_id:
            return
        self.heartbeat_local_s = self.heard_local_s = local_now_s
        self.custom_mode = int(msg.custom_mode)
        self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.system_status = int(msg.system_status)

    def _clock(self, boot_s: float) -> None:
        if self.boot_time_s is not None and boot_s < self.boot_time_s - 5.0:
            # The autopilot's clock went back: it rebooted. Its position history and images are another flight.
            self.reboots += 1
            self._fixes.clear()
            self._captured.clear()
            self.home = None
        self.boot_time_s = boot_s if self.boot_time_s is None else max(self.boot_time_s, boot_s)

    def _usec_to_boot_s(self, time_usec: int) -> float | None:
        if time_usec < _UNIX_EPOCH_MIN_US:
            return time_usec / 1e6 if time_usec > 0 else None
        if self._unix_minus_boot_us is None:
            return None
        return (time_usec - self._unix_minus_boot_us) / 1e6

    def _capture(self, index: int, time_s: float | None, pose: tuple[float, float, float] | None,
                 yaw_deg: float | None, message: str) -> Capture | None:
        previous = self._captured.get(index)
        if previous is not None and (previous.pose_measured or pose is None):
            return None
        if time_s is None:
            time_s = previous.time_s if previous is not None else self.boot_time_s
        if time_s is None:
            return None
        if pose is None or (pose[0] == 0 and pose[1] == 0):
            fix = self.position_at(time_s)
            if fix is None:
                return None
            capture = Capture(index, time_s, fix.lat_deg, fix.lon_deg, fix.relative_alt_m, yaw_deg, False, message)
        else:
            capture = Capture(index, time_s, pose[0], pose[1], pose[2], yaw_deg, True, message)
        self._captured[index] = capture
        if previous is not None:
            return None  # the better pose of an image already reported: kept, not reported twice
        return capture
