"""The status page's server process: serves the bytes the companion sends it, imports only the standard library.

:class:`companion.status.server.StatusServer` starts it as ``python -I -S child.py LISTEN_FD CONTROL_FD``: no
site-packages and not the project on its path (an import of anything else fails its start, loudly), so it costs
a bare interpreter's memory and none of the loop's interpreter lock. ``LISTEN_FD`` is the listening socket,
bound by the companion (a taken port is the companion's one-line error, before it flies); ``CONTROL_FD`` one end
of a Unix socket pair to the companion, which sends frames ``kind (1 byte) | wall_time_s (double) | length
(uint32) | payload``, big-endian:

- ``T``: the token (empty: none), first and once; the answer is the line ``ready``;
- ``M``: the map picture (``/api/map.png``), sent before the first state that refers to it;
- ``S``: a snapshot's ``/api/state`` JSON (without ``age_s``), ``wall_time_s`` the time the loop published it.

The end of that stream (the companion closed it, exited or was killed) ends this process at once: it never
outlives the companion. SIGINT and SIGTERM are ignored (a Ctrl-C at the terminal or ``systemctl stop`` reaches
the whole group; the page stays up while the companion lands, and goes with it). It lowers its own priority by
``NICE`` first: on the companion's cores the loop comes before the page.

Routes (all ``GET``/``HEAD``; anything else is refused with 501, the page is read-only)::

    /               the page (page.html, beside this file)
    /api/state      the latest JSON with ``age_s`` (seconds since the loop published it) put first
    /api/map.png    the latest picture
    /api/events     server-sent events: one ``data: <the /api/state JSON>`` per snapshot, as it arrives

With a token every route needs it, as ``?token=...`` or ``Authorization: Bearer ...`` (constant-time
comparison); without it the answer is 401. One thread answers requests one after the other (each is a few
cached bytes; a client that stalls is dropped after ``REQUEST_TIMEOUT_S``), one more reads the companion's
frames and pushes each snapshot to every event stream with non-blocking sends (a stream that cannot take it is
closed; browsers reconnect by themselves).
"""

from __future__ import annotations

import hmac
import os
import select
import signal
import socket
import struct
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

MAX_STREAMS = 16
"""Server-sent event streams open at once; more are answered 503."""
KEEPALIVE_S = 15.0
"""An idle event stream gets a comment line this often (proxies and phones drop silent connections)."""
REQUEST_TIMEOUT_S = 2.0
"""A client that sends its request no faster than this is dropped (requests are answered one at a time)."""
NICE = 19
"""Added to the companion's niceness (up to the lowest priority): the page yields the cores to the loop, the
planner and the fusion, and answers with what CPU they leave (on Linux it also asks for ``SCHED_IDLE``)."""
FRAME = struct.Struct(">cdI")
"""A frame's header: kind, wall_time_s, payload length."""
READY = b"ready\n"
_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # the token may be in the URL
    "Content-Security-Policy": "default-src 'none'; img-src 'self'; connect-src 'self'; "
                               "style-src 'unsafe-inline'; script-src 'unsafe-inline'",
}


class Cache:
    """What the companion sent last, and the open event streams."""

    def __init__(self, token: bytes | None, page: bytes) -> None:
        self.token = token
        self.page = page
        self.state: tuple[float, bytes] | None = None
        """``(wall_time_s, JSON)`` of the latest snapshot."""
        self.png = b""
        self.streams: list[socket.socket] = []
        self.lock = threading.Lock()

    def authorised(self, query: dict[str, list[str]], authorization: str | None) -> bool:
        if self.token is None:
            return True
        given = query.get("token", [""])[0]
        if not given and authorization is not None and authorization.startswith("Bearer "):
            given = authorization.removeprefix("Bearer ").strip()
        return hmac.compare_digest(given.encode(), self.token)

    def adopt_stream(self, sock: socket.socket) -> bool:
        """Take over an event stream whose headers are sent; ``False`` when there are too many already."""
        with self.lock:
            if len(self.streams) >= MAX_STREAMS:
                return False
            sock.setblocking(False)
            self.streams.append(sock)
            return True

    def push(self, message: bytes) -> None:
        """``message`` to every event stream; one that cannot take all of it is closed."""
        with self.lock:
            streams = list(self.streams)
        for sock in streams:
            try:
                complete = sock.send(message) == len(message)
            except OSError:
                complete = False
            if not complete:  # gone, or so far behind that its buffer is full: the browser reconnects
                with self.lock:
                    if sock in self.streams:
                        self.streams.remove(sock)
                sock.close()


def with_age(state: tuple[float, bytes], now_s: float) -> bytes:
    """The state JSON with ``age_s`` (seconds since the loop published it) put first."""
    wall_time_s, body = state
    return b'{"age_s":%.3f,' % max(0.0, now_s - wall_time_s) + body[1:]


def recv_exact(sock: socket.socket, n: int) -> bytes:
    """``n`` bytes from ``sock``; ``EOFError`` when it ends first."""
    data = bytearray()
    while len(data) < n:
        part = sock.recv(n - len(data))
        if not part:
            raise EOFError
        data += part
    return bytes(data)


def read_frame(sock: socket.socket) -> tuple[bytes, float, bytes]:
    kind, wall_time_s, length = FRAME.unpack(recv_exact(sock, FRAME.size))
    return kind, wall_time_s, recv_exact(sock, length)


def feed(control: socket.socket, cache: Cache) -> None:
    """The companion's frames into the cache and onto the event streams, until the companion is gone."""
    try:
        while True:
            readable, _, _ = select.select([control], [], [], KEEPALIVE_S)
            if not readable:
                cache.push(b": keepalive\n\n")
                continue
            kind, wall_time_s, payload = read_frame(control)
            if kind == b"M":
                with cache.lock:
                    cache.png = payload
            elif kind == b"S":
                state = (wall_time_s, payload)
                with cache.lock:
                    cache.state = state
                cache.push(b"data: " + with_age(state, time.time()) + b"\n\n")
    except (EOFError, OSError):
        pass
    os._exit(0)  # the companion is gone (or closed the page): so is its page, streams and all


class _Server(HTTPServer):
    cache: Cache

    def shutdown_request(self, request: Any) -> None:
        if request in self.cache.streams:
            return  # an event stream lives on, written by the feed thread
        super().shutdown_request(request)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    timeout = REQUEST_TIMEOUT_S
    server_version = "companion-status"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        pass  # no line per request in the service's log

    def do_HEAD(self) -> None:
        self._serve(head=True)

    def do_GET(self) -> None:
        self._serve(head=False)

    def _reply(self, status: HTTPStatus, kind: str, body: bytes, head: bool,
               extra: dict[str, str] | None = None) -> None:
        self.send_response(status)
        for key, value in {**_HEADERS, **(extra or {})}.items():
            self.send_header(key, value)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _serve(self, head: bool) -> None:
        cache = self.server.cache
        url = urlsplit(self.path)
        if not cache.authorised(parse_qs(url.query), self.headers.get("Authorization")):
            self._reply(HTTPStatus.UNAUTHORIZED, "text/plain; charset=utf-8",
                        b"401: this status page needs its token (?token=... or Authorization: Bearer ...)\n",
                        head, {"WWW-Authenticate": 'Bearer realm="companion status"'})
            return
        if url.path == "/":
            self._reply(HTTPStatus.OK, "text/html; charset=utf-8", cache.page, head)
            return
        if url.path not in ("/api/state", "/api/map.png", "/api/events"):
            self._reply(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"404: not a page of this server\n", head)
            return
        with cache.lock:
            state, png = cache.state, cache.png
        if url.path == "/api/events":
            self._events(head)
        elif state is None:
            self._reply(HTTPStatus.SERVICE_UNAVAILABLE, "application/json",
                        b'{"error":"the companion has not published its first snapshot yet"}', head)
        elif url.path == "/api/state":
            self._reply(HTTPStatus.OK, "application/json", with_age(state, time.time()), head)
        else:
            self._reply(HTTPStatus.OK, "image/png", png, head)

    def _events(self, head: bool) -> None:
        cache = self.server.cache
        if len(cache.streams) >= MAX_STREAMS:
            self._reply(HTTPStatus.SERVICE_UNAVAILABLE, "text/plain; charset=utf-8",
                        b"503: too many open event streams; poll /api/state instead\n", head)
            return
        self.send_response(HTTPStatus.OK)
        for key, value in _HEADERS.items():
            self.send_header(key, value)
        self.send_header("Content-Type", "text/event-stream")
        self.end_headers()
        if head:
            return
        with cache.lock:
            state = cache.state
        if state is not None:  # the page draws at once, not at the next snapshot
            self.wfile.write(b"data: " + with_age(state, time.time()) + b"\n\n")
        cache.adopt_stream(self.connection)


def main(argv: list[str]) -> int:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    os.nice(NICE)
    if hasattr(os, "SCHED_IDLE"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except OSError:
            pass  # not allowed here: the niceness above stays
    listen_fd, control_fd = (int(a) for a in argv)
    listening = socket.socket(fileno=listen_fd)
    control = socket.socket(fileno=control_fd)
    kind, _, token = read_frame(control)
    if kind != b"T":
        print(f"companion status page: the first frame is {kind!r}, not the token", file=sys.stderr)
        return 2
    cache = Cache(token or None, Path(__file__).with_name("page.html").read_bytes())
    httpd = _Server(listening.getsockname()[:2], _Handler, bind_and_activate=False)
    httpd.socket.close()  # the companion's listening socket instead of a new one
    httpd.socket, httpd.server_address, httpd.cache = listening, listening.getsockname(), cache
    threading.Thread(target=feed, args=(control, cache), name="status-feed", daemon=True).start()
    control.sendall(READY)
    httpd.serve_forever(poll_interval=0.5)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
