"""systemd's notify protocol: ``READY=1``, ``WATCHDOG=1``, ``STATUS=...`` over ``$NOTIFY_SOCKET``.

The protocol is one unix datagram per notification, sent to the socket path systemd puts in ``NOTIFY_SOCKET``
(a leading ``@`` names an abstract socket). Without the variable (not started by systemd) every call is a no-op,
so the service code calls it unconditionally. ``WATCHDOG_USEC`` tells how often systemd expects ``WATCHDOG=1``;
:meth:`Notifier.watchdog_interval_s` returns half of it, the rate ``sd_watchdog_enabled(3)`` recommends.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends notifications to systemd when started by it; silent otherwise."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self._address: str | bytes | None = None
        if path.startswith("@"):
            self._address = b"\0" + path[1:].encode()
        elif path.startswith("/"):
            self._address = path
        watchdog_usec = env.get("WATCHDOG_USEC", "")
        watchdog_pid = env.get("WATCHDOG_PID", "")
        self._watchdog_s: float | None = None
        if watchdog_usec.isdigit() and int(watchdog_usec) > 0 and watchdog_pid in ("", str(os.getpid())):
            self._watchdog_s = int(watchdog_usec) / 1e6

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def watchdog_interval_s(self) -> float | None:
        """How often to send ``WATCHDOG=1`` (half the configured timeout), or ``None`` without a watchdog."""
        return None if self._watchdog_s is None else self._watchdog_s / 2.0

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=value`` lines in one datagram; ``True`` when it was delivered."""
        if self._address is None:
            return False
        payload = "\n".join(assignments).encode()
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
                # Never block the loop: a reader that does not keep up loses notifications, not the vehicle.
                sock.sendto(payload, socket.MSG_DONTWAIT, self._address)
        except OSError:
            # systemd gone, its queue full or the socket unreadable: the service keeps flying.
            return False
        return True

    def ready(self, status: str) -> bool:
        return self.notify("READY=1", f"STATUS={status}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, status: str) -> bool:
        return self.notify(f"STATUS={status}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")
