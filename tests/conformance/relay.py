"""A loopback TCP relay that a test can cut: the companion connects to it, it connects on to the vehicle.

:meth:`TcpRelay.sever` closes both sides of every relayed connection and the listening socket, so that for
``refuse_s`` seconds the companion's reconnection attempts are refused (as when a radio or a network goes away);
then the relay listens on the same port again and relays the next connection it accepts. The relay runs in its
own thread and keeps a timeline of what happened (:attr:`TcpRelay.events`, monotonic seconds).
"""

from __future__ import annotations

import select
import socket
import threading
import time


class TcpRelay:
    def __init__(self, upstream: tuple[str, int], host: str = "127.0.0.1") -> None:
        self.upstream = upstream
        self.host = host
        self._listener: socket.socket | None = self._listen(0)
        self.port: int = self._listener.getsockname()[1]
        self._pairs: dict[socket.socket, socket.socket] = {}
        self._sever_for: float | None = None
        self._listen_at: float | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.events: list[tuple[float, str]] = []
        """``(monotonic s, what)``: "accepted", "upstream refused: ...", "severed", "listening"."""
        self._thread = threading.Thread(target=self._run, name="tcp-relay", daemon=True)
        self._thread.start()

    @property
    def connection(self) -> str:
        """The companion's connection string."""
        return f"tcp:{self.host}:{self.port}"

    def _listen(self, port: int) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, port))
        sock.listen(4)
        return sock

    def sever(self, refuse_s: float) -> None:
        """Cut every relayed connection now and refuse new ones for ``refuse_s`` seconds."""
        with self._lock:
            self._sever_for = refuse_s

    def times(self, what: str) -> list[float]:
        return [t for t, e in self.events if e.startswith(what)]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)

    # --- the relay thread ---------------------------------------------------------------------------------------
    def _note(self, what: str) -> None:
        self.events.append((time.monotonic(), what))

    def _close_pairs(self) -> None:
        for sock in list(self._pairs):
            try:
                sock.close()
            except OSError:
                pass
        self._pairs.clear()

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            client, _ = self._listener.accept()
        except OSError:
            return
        try:
            up = socket.create_connection(self.upstream, timeout=2.0)
        except OSError as exc:
            self._note(f"upstream refused: {exc}")
            client.close()  # the companion sees EOF and tries again
            return
        for s in (client, up):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._pairs[client] = up
        self._pairs[up] = client
        self._note("accepted")

    def _pump(self, sock: socket.socket) -> None:
        other = self._pairs.get(sock)
        if other is None:
            return
        try:
            data = sock.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._note("closed by an end")
            for s in (sock, other):
                self._pairs.pop(s, None)
                s.close()
            return
        try:
            other.sendall(data)
        except OSError:
            pass  # the other end is gone: its own read sees that

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                with self._lock:
                    sever_for, self._sever_for = self._sever_for, None
                if sever_for is not None:
                    self._close_pairs()
                    if self._listener is not None:
                        self._listener.close()
                        self._listener = None
                    self._listen_at = time.monotonic() + sever_for
                    self._note("severed")
                if self._listener is None and self._listen_at is not None and time.monotonic() >= self._listen_at:
                    self._listener = self._listen(self.port)
                    self._listen_at = None
                    self._note("listening")
                socks = list(self._pairs) + ([self._listener] if self._listener is not None else [])
                if not socks:
                    time.sleep(0.02)
                    continue
                readable, _, _ = select.select(socks, [], [], 0.02)
                for sock in readable:
                    if sock is self._listener:
                        self._accept()
                    else:
                        self._pump(sock)
        finally:
            self._close_pairs()
            if self._listener is not None:
                self._listener.close()
