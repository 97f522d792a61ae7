"""The flight model the companion plans with: the vehicle's own limits, read over the link, plus what flight taught.

**Reading.** Before the hand-over (at every connection while the mission has no flight model yet) the companion asks
the autopilot for its waypoint-navigation limits with ``PARAM_REQUEST_READ``, each name resent every
``link.command_timeout_s`` up to ``link.command_retries`` times (:data:`LIMITS`):

==================  ====================================  ================
FlightModel         ArduCopter (4.8 name, older name)     PX4
==================  ====================================  ================
``max_speed_m_s``   ``WP_SPD`` m/s, ``WPNAV_SPEED`` cm/s  ``MPC_XY_CRUISE``
``acceleration``    ``WP_ACC`` m/s², ``WPNAV_ACCEL`` cm/s²  ``MPC_ACC_HOR``
``jerk_m_s3``       ``WP_JERK``, ``WPNAV_JERK`` m/s³      ``MPC_JERK_AUTO``
==================  ====================================  ================

**The vehicle's profile** is ``problem.flight`` with the acceleration and jerk limit the vehicle reported (a jerk of
0, which the built-in SITL reports when it flies trapezoids, means none) and, only when the mission does not set
the speed (``mission.set_speed: false``), its cruise speed: with ``set_speed`` the mission's DO_CHANGE_SPEED makes
the vehicle fly ``problem.flight.max_speed_m_s``. A limit that does not come keeps its configured value, with one
warning (logged and sent to the GCS). It is logged as a ``flight_model`` record (what came, what is missing, the
profile), so a resumed mission plans with it again. ``mission.flight_model: configured`` skips the reading.

**Planning model** (:attr:`FlightSource.planning`): the profile plus the leg correction learnt in flight
(:mod:`companion.legtime`) as its leg overhead ``c0 + c1·d``: what the planner costs the legs ahead with, what the
budget charges for the queued legs, and what each flown leg is compared with (``leg_overhead_s``).
``mission.learn_leg_time: false`` plans with the profile alone.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from planning.config import ConfigError, from_mapping, to_mapping
from planning.problem import FlightModel

if TYPE_CHECKING:
    from companion.legtime import LegTimeModel
    from companion.service import Service


@dataclass(frozen=True)
class Limit:
    """One field of :class:`FlightModel` and the parameters that hold it, in order of preference."""

    field: str
    names: tuple[tuple[str, float], ...]
    """``(parameter name, scale to SI units)``."""


LIMITS: dict[str, tuple[Limit, ...]] = {
    "ardupilot": (
        Limit("max_speed_m_s", (("WP_SPD", 1.0), ("WPNAV_SPEED", 0.01))),
        Limit("acceleration_m_s2", (("WP_ACC", 1.0), ("WPNAV_ACCEL", 0.01))),
        Limit("jerk_m_s3", (("WP_JERK", 1.0), ("WPNAV_JERK", 1.0))),
    ),
    "px4": (
        Limit("max_speed_m_s", (("MPC_XY_CRUISE", 1.0),)),
        Limit("acceleration_m_s2", (("MPC_ACC_HOR", 1.0),)),
        Limit("jerk_m_s3", (("MPC_JERK_AUTO", 1.0),)),
    ),
}

_INT_TYPES = frozenset(range(1, 9))
"""MAV_PARAM_TYPE_UINT8 … INT64: PX4 sends them byte-wise in the float field (PARAM_ENCODE_BYTEWISE)."""


def param_value(msg: Any, bytewise: bool) -> float:
    """A PARAM_VALUE's value as a number: integers PX4 packs byte-wise are unpacked, ArduPilot casts them."""
    value = float(msg.param_value)
    if bytewise and int(msg.param_type) in _INT_TYPES:
        raw = struct.pack("<f", value)
        signed = int(msg.param_type) in (2, 4, 6, 8)
        return float(int.from_bytes(raw, "little", signed=signed))
    return value


def _name(msg: Any) -> str:
    name = msg.param_id
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    return str(name).rstrip("\x00")


class ParamReader:
    """``PARAM_REQUEST_READ`` by name for a set of parameters, resent until answered or given up."""

    def __init__(self, mav: Any, send: Callable[[Any], Any], target: tuple[int, int], names: list[str],
                 timeout_s: float, retries: int, bytewise: bool,
                 wanted: Callable[[dict[str, float]], bool] | None = None) -> None:
        self.mav = mav
        self.send = send
        self.target = target
        self.names = list(names)
        self.timeout_s = timeout_s
        self.retries = retries
        self.bytewise = bytewise
        self._wanted = wanted
        """Done early once this holds for what has come (alternative names need not all answer)."""
        self.values: dict[str, float] = {}
        self.sends = 0
        self._deadline_s = 0.0
        self.done = False

    def start(self, now_s: float) -> None:
        self._request(now_s)

    def _request(self, now_s: float) -> None:
        for name in self.names:
            if name not in self.values:
                self.send(self.mav.param_request_read_encode(*self.target, name.encode("ascii"), -1))
        self.sends += 1
        self._deadline_s = now_s + self.timeout_s

    def handle(self, msg: Any) -> None:
        if self.done or msg.get_type() != "PARAM_VALUE" or msg.get_srcSystem() != self.target[0]:
            return
        name = _name(msg)
        if name in self.names:
            self.values[name] = param_value(msg, self.bytewise)
            if len(self.values) == len(self.names) or (self._wanted is not None and self._wanted(self.values)):
                self.done = True

    def poll(self, now_s: float) -> None:
        if self.done or now_s < self._deadline_s:
            return
        if self.sends > self.retries:
            self.done = True
            return
        self._request(now_s)


def vehicle_profile(configured: FlightModel, autopilot: str, values: dict[str, float],
                    set_speed: bool) -> tuple[FlightModel, dict[str, Any], list[str]]:
    """``(profile, what was used, limits that did not come)`` from the parameters read (see the module docstring)."""
    changes: dict[str, Any] = {}
    used: dict[str, Any] = {}
    missing: list[str] = []
    for limit in LIMITS[autopilot]:
        found = next(((n, s) for n, s in limit.names if n in values), None)
        if found is None:
            missing.append(limit.names[0][0])
            continue
        name, scale = found
        value = values[name] * scale
        used[name] = values[name]
        if limit.field == "max_speed_m_s" and set_speed:
            continue  # the mission's DO_CHANGE_SPEED sets the speed flown
        if limit.field == "jerk_m_s3":
            changes[limit.field] = value if value > 0 else None
        elif value > 0:
            changes[limit.field] = value
    try:
        profile = replace(configured, **changes)
    except ConfigError:  # a value FlightModel refuses (an absurd parameter): the configured model
        return configured, used, missing + sorted(changes)
    return profile, used, missing


def planning_model(profile: FlightModel, legs: LegTimeModel | None) -> FlightModel:
    """The profile plus the learnt correction ``c0 + c1·d`` (on top of any configured overhead)."""
    if legs is None or legs.legs == 0:
        return profile
    c0, c1 = legs.coefficients()
    return profile.with_overhead(profile.overhead_s + c0, profile.overhead_s_per_m + c1)


class FlightSource:
    """Reads the vehicle's limits and gives the service its profile and planning model."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self._reader: ParamReader | None = None
        self._known: tuple[FlightModel, dict[str, Any]] | None = None
        """The profile read from this vehicle since it booted (and the record of it), for the next mission."""

    @property
    def reads(self) -> bool:
        return self.svc.config.mission.flight_model == "vehicle"

    @property
    def settled(self) -> bool:
        """Planning may start: the mission has its profile (or plans with the configured one)."""
        return not self.reads or self.svc.record.flight_profile is not None

    @property
    def profile(self) -> FlightModel:
        """The vehicle's profile, or ``problem.flight`` until it is known."""
        p = self.svc.record.flight_profile
        return p if p is not None else self.svc.config.problem.flight

    @property
    def planning(self) -> FlightModel:
        """What the planner costs legs with (see the module docstring)."""
        learn = self.svc.config.mission.learn_leg_time
        return planning_model(self.profile, self.svc.record.leg_model if learn else None)

    def forget(self) -> None:
        """The autopilot rebooted: its parameters may have changed."""
        self._known = None
        self._reader = None

    def new_mission(self) -> None:
        """A new mission log: it gets the profile already read from this vehicle."""
        if self.reads and self._known is not None and self.svc.record.flight_profile is None:
            profile, record = self._known
            self.svc.record.flight_profile = profile
            self.svc.event("flight_model", **record)

    def start(self, now_s: float) -> None:
        """After (re)connection: read the limits unless the mission has its profile."""
        svc = self.svc
        if not self.reads or svc.record.flight_profile is not None or self._reader is not None:
            return
        if self._known is not None:
            self.new_mission()
            return
        autopilot = svc.profile.name
        names = [n for limit in LIMITS[autopilot] for n, _ in limit.names]
        limits = LIMITS[autopilot]

        def complete(values: dict[str, float]) -> bool:
            return all(any(n in values for n, _ in limit.names) for limit in limits)

        link = svc.config.link
        self._reader = ParamReader(svc.link.mav, svc.link.send, svc.target, names, link.command_timeout_s,
                                   link.command_retries, autopilot == "px4", complete)
        self._reader.start(now_s)

    def handle(self, msg: Any) -> None:
        if self._reader is not None and self.svc.vehicle.is_autopilot(msg):
            self._reader.handle(msg)

    def poll(self, now_s: float) -> None:
        svc = self.svc
        if self._reader is None and not self.settled and svc.vehicle.known and svc.state != "connecting":
            self.start(now_s)  # a new mission after the autopilot rebooted: read again
        reader = self._reader
        if reader is None:
            return
        reader.poll(now_s)
        if reader.done:
            self._reader = None
            self._read(reader.values)

    def _read(self, values: dict[str, float]) -> None:
        svc = self.svc
        autopilot = svc.profile.name
        profile, used, missing = vehicle_profile(svc.config.problem.flight, autopilot, values,
                                                 svc.config.mission.set_speed)
        record = {"autopilot": autopilot, "params": used, "missing": missing, "profile": to_mapping(profile)}
        self._known = (profile, record)
        svc.record.flight_profile = profile
        svc.event("flight_model", **record)
        if missing:
            # one line, within STATUSTEXT's 50 characters; the log record names them all
            more = f" +{len(missing) - 1}" if len(missing) > 1 else ""
            svc.announce(f"{missing[0]}{more} not read: configured value", "warning")


def profile_of(record: dict[str, Any]) -> FlightModel | None:
    """The profile of a ``flight_model`` log record (``None`` if it does not load here)."""
    try:
        return from_mapping(FlightModel, record.get("profile"))
    except (ConfigError, TypeError):
        return None
