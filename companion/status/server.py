"""The status page's HTTP server: standard library only, in two daemon threads beside the MAVLink loop.

Routes (all ``GET``/``HEAD``; anything else is refused, the page is read-only)::

    /               the page (one HTML file: works on a phone, redraws on every snapshot)
    /api/state      the latest snapshot as JSON (docs/companion.md, "Status page"), with its age_s
    /api/map.png    mean | variance, one colour block per cell (companion.status.render)
    /api/events     server-sent events: one ``data: <the /api/state JSON>`` per snapshot, as it is published

With a token (``status.token_file``; required on any non-loopback address) every route needs it, as
``?token=...`` or ``Authorization: Bearer ...``; without it the answer is 401. The comparison is constant-time.

The server shares the interpreter (and its lock) with the loop, so it is built to hold that lock as little as
possible: one thread answers requests one after the other (no thread per request; each is a few cached bytes,
and a client that stalls is dropped after ``REQUEST_TIMEOUT_S``), one more pushes each new snapshot to every
event stream with non-blocking sends (a stream that cannot take it is closed; browsers reconnect by themselves).
Each snapshot is rendered once, however many clients ask (the JSON and PNG are cached by version).
"""

from __future__ import annotations

import hmac
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, HTTPServer
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from companion.status import render
from companion.status.address import parse_listen, read_token
from companion.status.snapshot import Snapshot, StatusPublisher

MAX_STREAMS = 16
"""Server-sent event streams open at once; more are answered 503."""
KEEPALIVE_S = 15.0
"""An idle event stream gets a comment line this often (proxies and phones drop silent connections)."""
REQUEST_TIMEOUT_S = 2.0
"""A client that sends its request no faster than this is dropped (requests are answered one at a time)."""
_PAGE = resources.files("companion.status").joinpath("page.html").read_bytes()
_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # the token may be in the URL
    "Content-Security-Policy": "default-src 'none'; img-src 'self'; connect-src 'self'; "
                               "style-src 'unsafe-inline'; script-src 'unsafe-inline'",
}


class StatusServer:
    """Serves one :class:`StatusPublisher` at ``listen`` (``HOST:PORT``); binds and reads the token at once.

    Raises ``ValueError`` with a one-line message naming the key (a bad address, a port that is taken, a missing
    or empty token file, no token on a non-loopback address), before the service starts flying.
    """

    def __init__(self, listen: str, token_file: str | None = None) -> None:
        try:
            address = parse_listen(listen)
        except ValueError as exc:
            raise ValueError(f"status.listen {exc}") from None
        try:
            self.token = read_token(token_file) if token_file is not None else None
        except ValueError as exc:
            raise ValueError(f"status.token_file {exc}") from None
        if self.token is None and not address.loopback:
            raise ValueError(f"status.token_file is required when status.listen ({listen}) is not a loopback address")
        server_class = _Server6 if address.ipv6 else _Server
        try:
            self._httpd = server_class((address.host, address.port), _Handler)
        except OSError as exc:
            raise ValueError(f"status.listen {listen}: cannot listen there ({exc.strerror}); accepted: a free port "
                             f"on an address of this computer, or null for no page") from None
        self._httpd.status = self
        self.port = int(self._httpd.server_address[1])
        self.url = address.url(self.port)
        self.publisher: StatusPublisher | None = None
        self.closing = False
        self.requests = 0
        self.streams: list[socket.socket] = []
        """Open event streams (sockets handed over by the request thread, written by the pusher)."""
        self._lock = threading.Lock()
        self._state_cache: tuple[int, bytes] = (-1, b"")
        self._png_cache: tuple[int, bytes] = (-1, b"")
        self._threads = [threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.5},
                                          name="status-http", daemon=True),
                         threading.Thread(target=self._push, name="status-events", daemon=True)]
        for t in self._threads:
            t.start()

    def attach(self, publisher: StatusPublisher) -> None:
        """Serve ``publisher``'s snapshots (the loop starts publishing them)."""
        self.publisher = publisher
        publisher.attach(self.url)

    def close(self) -> None:
        self.closing = True
        if self.publisher is not None:
            self.publisher.url = None
            with self.publisher.changed:
                self.publisher.changed.notify_all()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._threads[1].join(timeout=2)

    def authorised(self, query: dict[str, list[str]], authorization: str | None) -> bool:
        if self.token is None:
            return True
        given = query.get("token", [""])[0]
        if not given and authorization is not None and authorization.startswith("Bearer "):
            given = authorization.removeprefix("Bearer ").strip()
        return hmac.compare_digest(given.encode(), self.token)

    def state_body(self, snapshot: Snapshot) -> bytes:
        with self._lock:
            if self._state_cache[0] != snapshot.version:
                self._state_cache = (snapshot.version, render.state_json(snapshot))
            return self._state_cache[1]

    def png_body(self, snapshot: Snapshot) -> bytes:
        with self._lock:
            if self._png_cache[0] != snapshot.map_version:
                self._png_cache = (snapshot.map_version, render.map_png(snapshot))
            return self._png_cache[1]

    def adopt_stream(self, sock: socket.socket) -> bool:
        """Take over an event stream whose headers are sent; ``False`` when there are too many already."""
        with self._lock:
            if len(self.streams) >= MAX_STREAMS:
                return False
            sock.setblocking(False)
            self.streams.append(sock)
            return True

    def _push(self) -> None:
        """The event thread: each new snapshot to every stream, a keep-alive comment when there is none."""
        seen = -1
        while not self.closing:
            publisher = self.publisher
            if publisher is None:
                time.sleep(0.1)
                continue
            with publisher.changed:
                latest = publisher.latest
                if not self.closing and (latest is None or latest.version == seen):
                    publisher.changed.wait(KEEPALIVE_S)  # notified by each publish, and by close
            snapshot = publisher.latest
            if self.closing:
                break
            if snapshot is None or snapshot.version == seen:
                message = b": keepalive\n\n"
            else:
                seen = snapshot.version
                message = b"data: " + _with_age(self.state_body(snapshot), snapshot, time.time()) + b"\n\n"
            with self._lock:
                streams = list(self.streams)
            for sock in streams:
                try:
                    complete = sock.send(message) == len(message)
                except OSError:
                    complete = False
                if not complete:  # gone, or so far behind that its buffer is full: the browser reconnects
                    self._drop(sock)
        with self._lock:
            streams, self.streams = self.streams, []
        for sock in streams:
            sock.close()

    def _drop(self, sock: socket.socket) -> None:
        with self._lock:
            if sock in self.streams:
                self.streams.remove(sock)
        sock.close()


def open_server(listen: str | None, token_file: str | None) -> StatusServer | None:
    """The server for the ``status`` section (``None`` when ``listen`` is null); see :class:`StatusServer`."""
    return None if listen is None else StatusServer(listen, token_file)


class _Server(HTTPServer):
    status: StatusServer

    def shutdown_request(self, request: Any) -> None:
        if request in self.status.streams:
            return  # an event stream lives on in the pusher thread
        super().shutdown_request(request)


class _Server6(_Server):
    address_family = socket.AF_INET6


def _with_age(body: bytes, snapshot: Snapshot, now_s: float) -> bytes:
    """The cached state JSON with ``age_s`` (seconds since the loop published it) put first."""
    return b'{"age_s":%.3f,' % max(0.0, now_s - snapshot.wall_time_s) + body[1:]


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
        status = self.server.status
        status.requests += 1
        url = urlsplit(self.path)
        if not status.authorised(parse_qs(url.query), self.headers.get("Authorization")):
            self._reply(HTTPStatus.UNAUTHORIZED, "text/plain; charset=utf-8",
                        b"401: this status page needs its token (?token=... or Authorization: Bearer ...)\n",
                        head, {"WWW-Authenticate": 'Bearer realm="companion status"'})
            return
        if url.path == "/":
            self._reply(HTTPStatus.OK, "text/html; charset=utf-8", _PAGE, head)
            return
        if url.path not in ("/api/state", "/api/map.png", "/api/events"):
            self._reply(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"404: not a page of this server\n", head)
            return
        snapshot = status.publisher.latest if status.publisher is not None else None
        if url.path == "/api/events":
            self._events(head)
        elif snapshot is None:
            self._reply(HTTPStatus.SERVICE_UNAVAILABLE, "application/json",
                        b'{"error":"the companion has not published its first snapshot yet"}', head)
        elif url.path == "/api/state":
            self._reply(HTTPStatus.OK, "application/json",
                        _with_age(status.state_body(snapshot), snapshot, time.time()), head)
        else:
            self._reply(HTTPStatus.OK, "image/png", status.png_body(snapshot), head)

    def _events(self, head: bool) -> None:
        status = self.server.status
        if len(status.streams) >= MAX_STREAMS:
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
        snapshot = status.publisher.latest if status.publisher is not None else None
        if snapshot is not None:  # the page draws at once, not at the next publish
            self.wfile.write(b"data: " + _with_age(status.state_body(snapshot), snapshot, time.time()) + b"\n\n")
        status.adopt_stream(self.connection)
