"""The service's timers: its own HEARTBEAT (1 Hz), the ``.tlog`` flush, the autopilot clock's TIMESYNC, systemd's
READY and watchdog, and the announcer's periodic STATUSTEXT."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from companion.service import Service

TLOG_FLUSH_S = 0.25


class Housekeeping:
    """What runs on every pass whatever the state."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self._next_heartbeat_s = 0.0
        self._next_watchdog_s = 0.0
        self._next_flush_s = 0.0
        self._ready_sent = False

    def ready(self) -> None:
        """systemd's Type=notify, on the first pass: up and heart-beating; the autopilot may come later (STATUS
        says so)."""
        if not self._ready_sent:
            self._ready_sent = True
            svc = self.svc
            svc.notifier.ready(f"{svc.state}: waiting for the autopilot on {svc.config.link.connection}")

    def poll(self, now: float) -> None:
        svc = self.svc
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + 1.0
            svc.link.heartbeat()
        if now >= self._next_flush_s and svc.link.tlog is not None:
            self._next_flush_s = now + TLOG_FLUSH_S
            svc.link.tlog.flush()
        svc.autopilot_clock.poll(now)
        interval = svc.notifier.watchdog_interval_s()
        if interval is not None and now >= self._next_watchdog_s:
            self._next_watchdog_s = now + interval
            svc.notifier.watchdog()
        # (or saying which vehicle to fly, when two autopilots are heard)
        svc.announcer.poll(now, svc.vehicle.known or len(svc.vehicle.candidates) > 1)
