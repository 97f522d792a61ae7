"""The status page's HTTP server: standard library only, in daemon threads beside the MAVLink loop.

Routes (all ``GET``/``HEAD``; anything else is refused, the page is read-only)::

    /               the page (one HTML file: works on a phone, redraws on every snapshot)
    /api/state      the latest snapshot as JSON (docs/companion.md, "Status page"), with its age_s
    /api/map.png    mean | variance with the ROI contour (companion.status.render)
    /api/events     server-sent events: one ``data: <the /api/state JSON>`` per snapshot, as it is published

With a token (``status.token_file``; required on any non-loopback address) every route needs it, as
``?token=...`` or ``Authorization: Bearer ...``; without it the answer is 401. The comparison is constant-time.

Each snapshot is rendered once, however many clients ask (the JSON and PNG are cached by version), in the
thread of the first request that needs it; the loop only publishes (companion.status.snapshot).
"""

from __future__ import annotations

import hmac
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from socket import AF_INET6
from typing import Any
from urllib.parse import parse_qs, urlsplit

from companion.status import render
from companion.status.address import parse_listen, read_token
from companion.status.snapshot import Snapshot, StatusPublisher

MAX_STREAMS = 8
"""Server-sent event streams open at once (each holds a thread); more are answered 503."""
KEEPALIVE_S = 15.0
"""An idle event stream gets a comment line this often (proxies and phones drop silent connections)."""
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
        self.streams = 0
        self.requests = 0
        self._lock = threading.Lock()
        self._state_cache: tuple[int, bytes] = (-1, b"")
        self._png_cache: tuple[int, bytes] = (-1, b"")
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.5},
                                        name="status-http", daemon=True)
        self._thread.start()

    def attach(self, publisher: StatusPublisher) -> None:
        """Serve ``publisher``'s snapshots (the loop starts publishing them)."""
        self.publisher = publisher
        publisher.attach(self.url)

    def close(self) -> None:
        self.closing = True
        if self.publisher is not None:
            with self.publisher.changed:
                self.publisher.changed.notify_all()
            self.publisher.url = None
        self._httpd.shutdown()
        self._httpd.server_close()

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


def open_server(listen: str | None, token_file: str | None) -> StatusServer | None:
    """The server for the ``status`` section (``None`` when ``listen`` is null); see :class:`StatusServer`."""
    return None if listen is None else StatusServer(listen, token_file)


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False
    status: StatusServer


class _Server6(_Server):
    address_family = AF_INET6


def _with_age(body: bytes, snapshot: Snapshot, now_s: float) -> bytes:
    """The cached state JSON with ``age_s`` (seconds since the loop published it) put first."""
    return b'{"age_s":%.3f,' % max(0.0, now_s - snapshot.wall_time_s) + body[1:]


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    timeout = 10.0
    """A client that stops reading or sending is dropped after this long (it cannot hold a thread)."""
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
        with status._lock:
            full = status.streams >= MAX_STREAMS
            if not full:
                status.streams += 1
        if full:
            self._reply(HTTPStatus.SERVICE_UNAVAILABLE, "text/plain; charset=utf-8",
                        b"503: too many open event streams; poll /api/state instead\n", head)
            return
        try:
            self.send_response(HTTPStatus.OK)
            for key, value in _HEADERS.items():
                self.send_header(key, value)
            self.send_header("Content-Type", "text/event-stream")
            self.end_headers()
            if head:
                return
            publisher = status.publisher
            seen = -1
            while not status.closing and publisher is not None:
                with publisher.changed:
                    publisher.changed.wait_for(lambda seen=seen: status.closing or (  # type: ignore[misc]
                        publisher.latest is not None and publisher.latest.version != seen), timeout=KEEPALIVE_S)
                snapshot = publisher.latest
                if status.closing:
                    break
                if snapshot is None or snapshot.version == seen:
                    self.wfile.write(b": keepalive\n\n")
                    continue
                seen = snapshot.version
                self.wfile.write(b"data: " + _with_age(status.state_body(snapshot), snapshot, time.time()) + b"\n\n")
        except OSError:
            pass  # the client went away
        finally:
            with status._lock:
                status.streams -= 1
