"""What the MAVLink loop hands the status page: a :class:`Snapshot`, published at most twice a second.

The loop calls :meth:`StatusPublisher.maybe_publish` once per pass. Until a server is attached that returns at
once; after, each pass costs two integer comparisons and a look at the announcement queue (so every fused image
and every STATUSTEXT is seen), and every ``period_s`` the loop builds one :class:`Snapshot`: references to
immutable objects (the map :class:`mapping.Belief`, whose arrays are read-only; the area; the problem), tuples of
the few small sequences that change, and numbers the service computes anyway. Rendering (JSON, PNG) happens in
the server's publisher thread from the snapshot alone (and requests are answered in another process); nothing
there touches the service.

Everything read from the service is read in :meth:`StatusPublisher._snapshot` and :meth:`StatusPublisher._watch`
(its record, vehicle, announcement queue, budget helpers), so a change of the service's attributes is a change
here only. A failure while publishing never reaches the loop: it is kept as :attr:`Snapshot.error` and shown.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from companion.geo import MissionArea
    from companion.vehicle import PositionFix
    from mapping import Belief
    from planning.problem import PlanningProblem, Position

TRACK_POINTS = 1000
"""The flown path keeps at most this many positions; when full, every other one is dropped (and the rest of the
flight is sampled at the same, halved density), so a long flight costs the same as a short one."""
TRACK_STEP_M = 0.25
"""A position joins the flown path when it is this far (east + north) from the last one kept (a hover adds none)."""
STATES = ("connecting", "syncing", "passive", "active", "ending", "done")


@dataclass(frozen=True)
class Snapshot:
    """The companion as the loop saw it at one pass (see the module docstring for what is copied)."""

    version: int
    """Increases with every snapshot published."""
    wall_time_s: float
    """Unix time of the pass (the age a client is shown)."""
    state: str
    reason: str | None
    """Why the companion entered ``state`` (the text of its STATUSTEXT), when seen."""
    mode: str | None
    armed: bool
    flavour: str | None
    planner: str
    last_statustext: str | None
    """The last announcement to the GCS ("IPP: ..."), whole (the GCS gets its first 50 characters)."""
    measurements: int
    elapsed_s: float
    budget_s: float
    reserve_s: float
    committed_s: float
    """Budget the queued waypoints not flown yet will take (the planning model: the vehicle's profile + the learnt
    leg correction, what the planner is charged), seconds."""
    roi_trace: float
    belief: Belief
    map_version: int
    """Changes when ``belief`` does (a fused image, a new mission)."""
    position: PositionFix | None
    position_m: Position | None
    """``position`` in the map frame (metres)."""
    waypoints: tuple[Position, ...]
    """Committed waypoints in flight order, map frame (metres)."""
    next_waypoint: int
    """``waypoints[:next_waypoint]`` are flown (imaged or given up), the rest queued or planned."""
    uploaded_waypoints: int
    """``waypoints[next_waypoint:uploaded_waypoints]`` are on the vehicle; the rest planned, not uploaded yet."""
    images: tuple[int, ...]
    """Indices of the waypoints whose image was fused."""
    track: tuple[tuple[float, float], ...]
    """The path flown, map frame ``(x_m, y_m)``, sampled at each publish."""
    replan_ms: tuple[float, ...]
    area: MissionArea
    problem: PlanningProblem
    error: str | None = None
    """Why the last publish failed, if it did (the page says so; the loop carries on)."""


class StatusPublisher:
    """The loop's side: watches every pass, publishes a :class:`Snapshot` every ``period_s`` (service clock)."""

    def __init__(self, period_s: float = 0.5) -> None:
        self.period_s = period_s
        self.latest: Snapshot | None = None
        self.changed = threading.Condition()
        """Notified after every publish (server-sent events wait on it)."""
        self.url: str | None = None
        """Where the page is served; ``None`` while no server is attached (then the loop does nothing here)."""
        self._next_s = 0.0
        self._version = 0
        self._record: Any = None
        self._map_version = 0
        self._belief: Any = None
        self._roi_trace = 0.0
        self._images: list[int] = []
        self._imaged: set[int] = set()
        self._measurements = 0
        self._track: list[tuple[float, float]] = []
        self._track_stride = 1
        self._fixes = 0
        self._last_fix: Any = None
        self._announced = 0
        self._statustext: str | None = None
        self._reasons: dict[str, str] = {}

    def attach(self, url: str) -> None:
        """A server now serves this publisher at ``url``: publish from the next pass on."""
        self.url = url

    def maybe_publish(self, service: Any, now: float) -> None:
        """Called once per loop pass with the service and its clock's ``now``."""
        if self.url is None:
            return
        try:
            self._watch(service)
            if now >= self._next_s or service.state != (self.latest.state if self.latest else None):
                self._next_s = now + self.period_s
                self._publish(self._snapshot(service))
        except Exception as exc:  # noqa: BLE001 - the page must never stop the loop; the error is shown there
            self._next_s = now + self.period_s
            if self.latest is not None:
                self._publish(_replace_error(self.latest, self._version + 1, f"{type(exc).__name__}: {exc}"))

    def _publish(self, snapshot: Snapshot) -> None:
        self._version = snapshot.version
        with self.changed:
            self.latest = snapshot
            self.changed.notify_all()

    # ---------------------------------------------------------------------------------------------------------
    # the loop's side: every pass
    def _watch(self, service: Any) -> None:
        record = service.record
        if record is not self._record:  # a new mission (or the first pass)
            self._record = record
            self._images, self._imaged, self._measurements = [], set(), 0
            self._track, self._track_stride, self._fixes = [], 1, 0
        if record.measurements != self._measurements:
            self._note_images(record.measurements - self._measurements, record.next_waypoint)
            self._measurements = record.measurements
        announcer = service.announcer
        if announcer.count != self._announced:
            fresh = min(announcer.count - self._announced, len(announcer.recent))
            self._note_announcements(list(announcer.recent)[len(announcer.recent) - fresh:])
            self._announced = announcer.count

    def _note_images(self, new: int, next_waypoint: int) -> None:
        """``new`` images were fused since the last pass: each for a waypoint before ``next_waypoint`` (the
        service moves it past the waypoint an image was taken at, and past any it gave up)."""
        for k in range(next_waypoint - 1, -1, -1):
            if new <= 0:
                break
            if k not in self._imaged:
                self._imaged.add(k)
                self._images.append(k)
                new -= 1

    def _note_announcements(self, texts: Iterable[str]) -> None:
        """The texts announced since the last pass, oldest first: the last one, and each state's reason."""
        for text in texts:
            self._statustext = text
            state, sep, reason = text.removeprefix("IPP: ").partition(": ")
            if sep and state in STATES:
                self._reasons[state] = reason

    # ---------------------------------------------------------------------------------------------------------
    # the loop's side: every period_s
    def _snapshot(self, service: Any) -> Snapshot:
        r, v, config = service.record, service.vehicle, service.config
        if r.belief is not self._belief:
            self._belief = r.belief
            self._map_version += 1
            self._roi_trace = float(service.fusion.roi_trace(r.belief))
        fix = v.position
        local = None if fix is None else service.area.to_local(fix.lat_deg, fix.lon_deg, fix.relative_alt_m)
        if local is not None and fix is not self._last_fix and self._moved(local):
            self._last_fix = fix
            self._fixes += 1
            if self._fixes % self._track_stride == 0:
                self._track.append((round(local[0], 2), round(local[1], 2)))
                if len(self._track) >= TRACK_POINTS:
                    self._track = self._track[::2]
                    self._track_stride *= 2
        committed = 0.0
        if r.waypoints and v.profile is not None:
            committed = service.budget.queue_flight_s()
        return Snapshot(
            version=self._version + 1, wall_time_s=time.time(), state=service.state,
            reason=self._reasons.get(service.state), mode=v.mode, armed=v.armed,
            flavour=v.profile.name if v.profile is not None else None, planner=service.planner_name,
            last_statustext=self._statustext, measurements=r.measurements, elapsed_s=service.budget.elapsed_s(),
            budget_s=config.problem.budget_s, reserve_s=config.mission.reserve_s, committed_s=committed,
            roi_trace=self._roi_trace, belief=r.belief, map_version=self._map_version, position=fix,
            position_m=local,
            waypoints=tuple(r.waypoints), next_waypoint=r.next_waypoint, uploaded_waypoints=r.uploaded_waypoints,
            images=tuple(self._images), track=tuple(self._track), replan_ms=tuple(r.replan_ms),
            area=service.area, problem=service.problem)


    def _moved(self, local: Position) -> bool:
        if not self._track:
            return True
        x, y = self._track[-1]
        return abs(local[0] - x) + abs(local[1] - y) >= TRACK_STEP_M


def _replace_error(snapshot: Snapshot, version: int, error: str) -> Snapshot:
    return replace(snapshot, version=version, wall_time_s=time.time(), error=error)
