"""What the companion knows about the vehicle, learnt from its telemetry, and camera events made uniform.

:class:`VehicleState` follows the autopilot (the component-1 HEARTBEAT whose ``autopilot`` is not INVALID):
mode, armed, landed state, position history, home, mission progress, clock. It never sends anything.

Camera events: ArduPilot's ``CAMERA_FEEDBACK`` (pose, ``time_usec`` in GPS-derived Unix time), PX4's
``CAMERA_IMAGE_CAPTURED`` (pose, ``time_boot_ms``) and ``CAMERA_TRIGGER`` (``time_usec`` since boot or Unix
time, no pose) all become one :class:`Capture` ``(image index, capture time in autopilot seconds since boot,
pose)``. Unix times are mapped to boot time with ``SYSTEM_TIME``; a capture without a pose gets one interpolated
linearly in time from the GLOBAL_POSITION_INT history. PX4 sends TRIGGER and IMAGE_CAPTURED for the same image:
captures are de-duplicated by image index, the one with a measured pose wins.

Which autopilot: ``link.vehicle_system_id`` names it; ``null`` binds to the only one heard once it has been
the only one for ``link.heartbeat_timeout_s`` (any other autopilot on the link would have sent its HEARTBEAT by
then), so that a second vehicle whose HEARTBEAT happens to arrive first is not taken for this one. With ``null``
and two heard before that, it binds to neither and waits (a :class:`Notice` says so, naming both ids and
the key). Once bound, nothing from any other system changes this state. Commands to the companion
(``MAV_CMD_USER_1``) are taken from ground stations only: systems whose HEARTBEAT says ``MAV_TYPE_GCS``, or the
systems in ``link.gcs_system_ids`` when it is set.

Inputs are checked at the edge (:meth:`VehicleState.handle`): a message from the vehicle with a non-finite or
out-of-range field it uses (latitude beyond ±90°, an altitude of 1e30, a NaN yaw, a ``time_boot_ms`` far ahead
of the vehicle's clock, ...) is dropped whole and counted per reason in :attr:`VehicleState.dropped`, so no
such value reaches the map, the clock or a waypoint (a corrupted frame that still passes the CRC, or a buggy
driver, must not put a NaN in the map).
"""

from __future__ import annotations

import bisect
import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

from companion.mav import (
    MAV_COMP_ID_AUTOPILOT1,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_LANDED_STATE_UNDEFINED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_TYPE_GCS,
    MULTICOPTER_TYPES,
    NOT_AUTOPILOT_TYPES,
    mavlink,
)
from companion.profiles import AutopilotProfile, profile_for

_UNIX_EPOCH_MIN_US = 10**15  # anything later than 2001-09 is a Unix time, not time since boot
_UNIX_MAX_US = 4 * 10**15  # 2096: a later Unix time is junk
_HISTORY_S = 120.0
_EARLY_KINDS = frozenset(("SYSTEM_TIME", "CAMERA_FEEDBACK", "CAMERA_TRIGGER", "CAMERA_IMAGE_CAPTURED"))
_EARLY_KEPT = 32
_MAX_ALT_M = 1e5
"""Altitudes (above home or MSL) beyond ±100 km are junk, metres."""
_CLOCK_AHEAD_S = 30.0
_CLOCK_RATE = 100.0
"""An autopilot time more than ``_CLOCK_AHEAD_S`` + ``_CLOCK_RATE`` × (local seconds since its clock was last
read) ahead of that reading is junk: its clock runs at most this much faster than ours (a sped-up simulator).
Counted from the last accepted time, not from the last message of any kind: after a link outage the vehicle's
HEARTBEATs (which carry no time) arrive first, and would otherwise reset the allowance while every timed message
is still rejected as being ahead of a clock that then never moves again (seen on ArduCopter SITL at 10×: after a
5 s TCP outage, every position and CAMERA_FEEDBACK of the rest of the flight dropped)."""
_FIELDS: dict[str, tuple[tuple[str, float, float], ...]] = {
    "GLOBAL_POSITION_INT": (("lat", 1e-7, 90.0), ("lon", 1e-7, 180.0), ("alt", 1e-3, _MAX_ALT_M),
                            ("relative_alt", 1e-3, _MAX_ALT_M)),
    "HOME_POSITION": (("latitude", 1e-7, 90.0), ("longitude", 1e-7, 180.0), ("altitude", 1e-3, _MAX_ALT_M)),
    "CAMERA_FEEDBACK": (("lat", 1e-7, 90.0), ("lng", 1e-7, 180.0), ("alt_rel", 1.0, _MAX_ALT_M),
                        ("yaw", 1.0, 360.0)),
    "CAMERA_IMAGE_CAPTURED": (("lat", 1e-7, 90.0), ("lon", 1e-7, 180.0), ("relative_alt", 1e-3, _MAX_ALT_M)),
    "CAMERA_TRIGGER": (("time_usec", 1e-6, _UNIX_MAX_US / 1e6), ("seq", 1.0, 2.0**32)),
    "SYSTEM_TIME": (("time_unix_usec", 1e-6, _UNIX_MAX_US / 1e6),),
    "TIMESYNC": (("tc1", 1e-9, 2.0**63 / 1e9), ("ts1", 1e-9, 2.0**63 / 1e9)),
    "MISSION_CURRENT": (("seq", 1.0, 65535.0),),
}
"""The fields the companion uses, per message: ``(name, scale to SI, largest magnitude)``; a value must be finite
and its scaled magnitude at most that. Time stamps and sequence numbers must also be ≥ 0."""
_UNSIGNED = frozenset({"time_usec", "seq", "time_unix_usec", "tc1", "ts1"})


@dataclass(frozen=True)
class PositionFix:
    time_s: float
    """Autopilot seconds since boot."""
    lat_deg: float
    lon_deg: float
    relative_alt_m: float


@dataclass(frozen=True)
class Notice:
    """Something about the link the service logs (``kind``, ``payload``) and, with ``text``, announces."""

    kind: str
    payload: dict[str, Any]
    text: str | None = None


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

    def __init__(self, vehicle_system_id: int | None = None, gcs_system_ids: tuple[int, ...] = (),
                 bind_after_s: float = 3.0) -> None:
        self.vehicle_system_id = vehicle_system_id
        """``link.vehicle_system_id``: the only system this state binds to; ``None``: the only autopilot heard."""
        self.bind_after_s = bind_after_s
        """``vehicle_system_id`` null: bind once an autopilot has been the only one heard this long (local s)."""
        self.gcs_system_ids = frozenset(gcs_system_ids)
        """``link.gcs_system_ids``: the systems commands are taken from; empty: any ground station heard."""
        self.system_id: int | None = None
        self.component_id: int | None = None
        self.profile: AutopilotProfile | None = None
        self.mav_type: int | None = None
        """The vehicle's ``MAV_TYPE``, from its HEARTBEAT."""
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
        self.mission_state = 0
        """MISSION_CURRENT.mission_state (MAV_MISSION_STATE; 0, unknown, from autopilots that do not send it)."""
        self.last_reached: int | None = None
        self.boot_time_s: float | None = None
        """Latest autopilot time since boot seen in any message."""
        self._boot_time_local_s: float | None = None
        """Local monotonic time at which :attr:`boot_time_s` was last read from a message."""
        self._unix_minus_boot_us: int | None = None
        self._fixes: deque[PositionFix] = deque()
        self._captured: dict[int, Capture] = {}
        self.reboots = 0
        self.candidates: dict[int, float] = {}
        """Unbound (``vehicle_system_id`` null): autopilot system id → local time of its first HEARTBEAT."""
        self.others: dict[int, int] = {}
        """Autopilots heard that are not the vehicle: system id → ``MAV_TYPE``."""
        self._early: deque[Any] = deque(maxlen=_EARLY_KEPT)
        """Camera events heard before the vehicle was bound."""
        self._early_time: dict[int, Any] = {}
        """System id → its latest SYSTEM_TIME heard before the vehicle was bound (it dates the camera events). Kept
        apart from them: SYSTEM_TIME comes with every HEARTBEAT (10 a second from a SITL at 10×), and in one queue
        the ``heartbeat_timeout_s`` spent finding the vehicle pushed the camera event out."""
        self.ground_stations: set[int] = set()
        """Systems whose HEARTBEAT says ``MAV_TYPE_GCS``."""
        self.dropped: Counter[str] = Counter()
        """Messages from the vehicle dropped at the edge, per reason (``"GLOBAL_POSITION_INT.lat out of range"``)."""
        self.rejected = False
        """The last message given to :meth:`handle` was dropped at the edge."""
        self._notices: list[Notice] = []

    # --- derived -------------------------------------------------------------------------------------------------
    @property
    def known(self) -> bool:
        return self.profile is not None

    @property
    def multicopter(self) -> bool:
        return self.mav_type in MULTICOPTER_TYPES

    @property
    def type_name(self) -> str:
        """The vehicle's ``MAV_TYPE`` as pymavlink names it (``QUADROTOR``, ``FIXED_WING``), or ``unknown``."""
        entry = mavlink.enums["MAV_TYPE"].get(self.mav_type) if self.mav_type is not None else None
        return entry.name.removeprefix("MAV_TYPE_") if entry is not None else "unknown"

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

    def link_lost(self, local_now_s: float, timeout_s: float) -> bool:
        """Nothing heard for ``timeout_s``, or no HEARTBEAT for twice that (a single late HEARTBEAT on a lossy link
        only closes the safety gate until the next one arrives)."""
        return self.silence_s(local_now_s) > timeout_s or self.heartbeat_age_s(local_now_s) > 2 * timeout_s

    def link_found(self, local_now_s: float, timeout_s: float) -> bool:
        """The bound autopilot is heard, and its latest HEARTBEAT is at most ``timeout_s`` old.

        After a loss, other messages alone do not bring the link back: an outage of 5–6 s (1 Hz HEARTBEAT, 3 s
        timeout) ends with a HEARTBEAT 5–6 s old, so "not lost" would hold until the next one is due, and lapse
        (no HEARTBEAT for 6 s) if it came a moment late or was lost: a second loss in the middle of the resync.
        The link's own loss needs silence or a HEARTBEAT older than ``timeout_s``, so a HEARTBEAT this fresh
        was heard after it (and the silence is no longer than its age: a HEARTBEAT is heard too)."""
        return self.known and self.heartbeat_age_s(local_now_s) <= timeout_s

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

    def may_command(self, msg: Any) -> bool:
        """Whether a command to the companion (``MAV_CMD_USER_1``) from ``msg``'s sender is taken: a ground station
        (``link.gcs_system_ids`` when set, else any system heard as ``MAV_TYPE_GCS``), never another vehicle."""
        source = msg.get_srcSystem()
        return source in self.gcs_system_ids if self.gcs_system_ids else source in self.ground_stations

    def pop_early(self) -> list[Any]:
        """Once the vehicle is bound: the camera events it sent before (SYSTEM_TIME first, to date them), to be
        handled now. ArduCopter sends the CAMERA_FEEDBACK of the last image taken while no client was on its TCP
        port as the first message on a new connection, before the companion can know which autopilot it follows
        (``link.vehicle_system_id`` null: the one heard alone for ``heartbeat_timeout_s``)."""
        early, self._early = list(self._early), deque(maxlen=_EARLY_KEPT)
        times, self._early_time = self._early_time, {}
        mine = [m for m in early if m.get_srcSystem() == self.system_id]
        time = times.get(self.system_id) if self.system_id is not None else None
        return ([time] if time is not None and mine else []) + mine

    def pop_notices(self) -> list[Notice]:
        """What happened on the link since the last call that the service should log (and maybe announce)."""
        notices, self._notices = self._notices, []
        return notices

    def handle(self, msg: Any, local_now_s: float) -> Capture | None:
        """Update from one message; returns a new :class:`Capture` when the message reports one.

        :attr:`rejected` says whether the message was dropped at the edge (the service then ignores it too)."""
        self.rejected = False
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._heartbeat(msg, local_now_s)
            return None
        if not self.is_autopilot(msg):
            if self.system_id is None and kind in _EARLY_KINDS and msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1:
                if kind == "SYSTEM_TIME":
                    self._early_time[msg.get_srcSystem()] = msg
                else:
                    self._early.append(msg)
            return None
        reason = self._drop_reason(msg, kind, local_now_s)
        if reason is not None:
            self.rejected = True
            self.dropped[reason] += 1
            if self.dropped[reason] == 1:
                self._notices.append(Notice("input_dropped", {"reason": reason, "dropped": dict(self.dropped)}))
            return None
        self.heard_local_s = local_now_s
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            self._clock(boot_ms / 1e3)
            self._boot_time_local_s = local_now_s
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
            self.mission_state = int(getattr(msg, "mission_state", 0))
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

    def _drop_reason(self, msg: Any, kind: str, local_now_s: float) -> str | None:
        for name, scale, largest in _FIELDS.get(kind, ()):
            value = getattr(msg, name, None)
            if value is None:
                continue
            if not math.isfinite(value):
                return f"{kind}.{name} not finite"
            if abs(value * scale) > largest or (name in _UNSIGNED and value < 0):
                return f"{kind}.{name} out of range"
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None and not (math.isfinite(boot_ms) and boot_ms >= 0):
            return f"{kind}.time_boot_ms out of range"
        if boot_ms is not None and self._far_ahead(boot_ms / 1e3, local_now_s):
            return f"{kind}.time_boot_ms ahead of the vehicle's clock"
        if kind == "TIMESYNC" and msg.tc1 > 0 and self._far_ahead(msg.tc1 / 1e9, local_now_s):
            return "TIMESYNC.tc1 ahead of the vehicle's clock"
        if kind in ("CAMERA_FEEDBACK", "CAMERA_TRIGGER"):
            t = self._usec_to_boot_s(int(msg.time_usec))
            if t is not None and self._far_ahead(t, local_now_s):
                return f"{kind}.time_usec ahead of the vehicle's clock"
        return None

    def _far_ahead(self, boot_s: float, local_now_s: float) -> bool:
        if self.boot_time_s is None:
            return False
        read_s = self._boot_time_local_s
        gap = 0.0 if read_s is None else max(0.0, local_now_s - read_s)
        return boot_s > self.boot_time_s + _CLOCK_AHEAD_S + _CLOCK_RATE * gap

    def _heartbeat(self, msg: Any, local_now_s: float) -> None:
        source = msg.get_srcSystem()
        if msg.type == MAV_TYPE_GCS:
            self.ground_stations.add(source)
        if msg.get_srcComponent() != MAV_COMP_ID_AUTOPILOT1 or msg.type in NOT_AUTOPILOT_TYPES:
            return
        profile = profile_for(int(msg.autopilot))
        if profile is None:
            return
        if self.system_id is None and not self._bind(source, profile, local_now_s):
            return
        if source != self.system_id:
            if source not in self.others:
                self.others[source] = int(msg.type)
                self._notices.append(Notice("other_autopilot", {"system_id": source, "vehicle_system_id":
                                                                self.system_id, "type": int(msg.type)}))
            return
        self.heartbeat_local_s = self.heard_local_s = local_now_s
        self.mav_type = int(msg.type)
        self.custom_mode = int(msg.custom_mode)
        self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.system_status = int(msg.system_status)

    def _bind(self, source: int, profile: AutopilotProfile, local_now_s: float) -> bool:
        """Whether the HEARTBEAT of autopilot ``source`` makes it the vehicle (it then is, from now on)."""
        if self.vehicle_system_id is None:
            before = len(self.candidates)
            first_s = self.candidates.setdefault(source, local_now_s)
            if len(self.candidates) > 1:
                if len(self.candidates) > before:
                    ids = sorted(self.candidates)
                    listed = ", ".join(str(i) for i in ids)
                    self._notices.append(Notice(
                        "vehicle_ambiguous", {"system_ids": ids, "key": "link.vehicle_system_id"},
                        f"systems {listed}: set link.vehicle_system_id"))
                return False
            if local_now_s - first_s < self.bind_after_s:
                return False
        elif source != self.vehicle_system_id:
            return False
        self.system_id, self.component_id, self.profile = source, MAV_COMP_ID_AUTOPILOT1, profile
        return True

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


def text_of(raw: Any) -> str:
    """A STATUSTEXT's ``text`` as a string (NUL padding stripped, bytes decoded)."""
    if isinstance(raw, bytes | bytearray):
        return raw.decode(errors="replace").rstrip("\0")
    return str(raw).rstrip("\0")
