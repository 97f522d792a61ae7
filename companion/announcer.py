"""What the companion says on the link by itself: its HEARTBEAT, STATUSTEXT to the ground station, TIMESYNC.

- :class:`Announcer` queues ``"IPP: ..."`` STATUSTEXT s and sends them at most :data:`STATUS_PER_S` a second (a
  burst of state changes must not crowd the vehicle's radio); replan notes are rate-limited
  (``log.statustext_interval_s``) and replace each other, so the ground station sees the newest.
- :class:`AutopilotClock` is the autopilot's clock as the companion knows it: TIMESYNC round trips fitted into
  a map from local to autopilot time (:class:`companion.timesync.ClockMap`), never earlier than the newest
  autopilot timestamp received. It answers the autopilot's own TIMESYNC requests (PX4 syncs with onboard
  computers). All budget arithmetic is on this clock, so a sped-up simulator or a stalled companion does not
  change what a mission may spend.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from companion.link import Link
from companion.mav import SEVERITY
from companion.timesync import ClockMap
from companion.vehicle import VehicleState

STATUS_PER_S = 2.0
"""STATUSTEXT s the companion sends per second at most."""
_REPLAN_PREFIX = "IPP: replan"


class Announcer:
    """The STATUSTEXT queue to the ground station."""

    def __init__(self, link: Link, clock: Callable[[], float], replan_interval_s: float) -> None:
        self.link = link
        self.clock = clock
        self.replan_interval_s = replan_interval_s
        self._queue: deque[tuple[int, str]] = deque()
        self._next_s = 0.0
        self._last_replan_note_s = -math.inf
        self.recent: deque[str] = deque(maxlen=64)
        """The latest texts announced (queued, whether sent yet or not), oldest first."""
        self.count = 0
        """Texts announced so far (a reader compares it with the count it saw last)."""

    @property
    def pending(self) -> list[str]:
        """Texts not sent yet, oldest first."""
        return [text for _, text in self._queue]

    def announce(self, text: str, severity: str = "info", replan_note: bool = False) -> None:
        """Queue ``"IPP: <text>"`` (``severity``: one of :data:`companion.mav.SEVERITY`)."""
        if replan_note:
            now = self.clock()
            if now - self._last_replan_note_s < self.replan_interval_s:
                return
            self._last_replan_note_s = now
            self._queue = deque(s for s in self._queue if not s[1].startswith(_REPLAN_PREFIX))
        self._queue.append((SEVERITY[severity], f"IPP: {text}"))
        self.recent.append(f"IPP: {text}")
        self.count += 1

    def poll(self, now: float, may_send: bool) -> None:
        """Send the oldest queued text when its turn has come and ``may_send`` (there is someone to tell)."""
        if self._queue and may_send and now >= self._next_s and self.link.is_open:
            severity, text = self._queue.popleft()
            self._next_s = now + 1.0 / STATUS_PER_S
            self.link.send(self.link.mav.statustext_encode(severity, text[:50].encode()))


class AutopilotClock:
    """Autopilot time (seconds since its boot) from TIMESYNC and the timestamps it sends."""

    def __init__(self, link: Link, vehicle: VehicleState, clock: Callable[[], float]) -> None:
        self.link = link
        self.vehicle = vehicle
        self.clock = clock
        self.map = ClockMap()
        self._sent: dict[int, float] = {}
        self._next_s = 0.0

    def now(self) -> float | None:
        """Autopilot seconds since boot now: the TIMESYNC map once its rate is fitted, never earlier than the
        newest autopilot timestamp received (a hard lower bound), that timestamp alone before the fit."""
        latest = self.vehicle.boot_time_s
        t = self.map.remote_s(self.clock()) if self.map.fitted else None
        if t is None:
            return latest
        return t if latest is None else max(t, latest)

    def reset(self) -> None:
        """The autopilot rebooted: its clock starts again."""
        self.map.reset()

    def handle(self, msg: Any, now: float) -> None:
        """A TIMESYNC from the vehicle: the answer to one of ours, or its own request (answered)."""
        if not self.vehicle.is_autopilot(msg):
            return
        if msg.tc1 == 0:
            self.link.send(self.link.mav.timesync_encode(time.monotonic_ns(), msg.ts1))
            return
        sent = self._sent.pop(int(msg.ts1), None)
        if sent is not None:
            self.map.add_round_trip(sent, now, msg.tc1 / 1e9)

    def poll(self, now: float) -> None:
        """Send the next TIMESYNC request: fast until the clock's rate is known (a sped-up simulator runs many
        seconds per second), then 1 Hz."""
        if now < self._next_s or not self.vehicle.known or not self.link.is_open:
            return
        self._next_s = now + (1.0 if self.map.fitted else 0.05)
        ns = time.monotonic_ns()
        self._sent = {k: v for k, v in self._sent.items() if now - v < 5.0}
        self._sent[ns] = now
        self.link.send(self.link.mav.timesync_encode(0, ns))
