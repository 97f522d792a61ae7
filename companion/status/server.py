"""The status page's server: a separate process (standard library only) that the companion feeds with bytes.

:class:`StatusServer` parses ``status.listen``, reads the token and binds the listening socket here, in the
companion, so that every one of those errors is one line before the service starts flying; then it starts
:mod:`companion.status.child` (``python -I -S``, by ``subprocess``: a fresh interpreter, no fork of this
threaded one) with that socket and one end of a Unix socket pair, and waits for its ``ready``. Every request is
answered there (``/``, ``/api/state``, ``/api/map.png``, ``/api/events``, the token, 401/404/501), so no HTTP
parsing ever holds this interpreter's lock.

What stays here is one daemon thread, started by :meth:`StatusServer.attach`: it waits for each snapshot the
loop publishes (:class:`~companion.status.snapshot.StatusPublisher`, 2 a second), renders it once (the
``/api/state`` JSON; the PNG only when ``map_version`` changes) and sends the bytes to the child. That costs the
same whether nobody or twenty phones are looking. The child ends when its end of the pair does: on
:meth:`StatusServer.close`, and when the companion exits or is killed, whatever way.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
from pathlib import Path

from companion.status import render
from companion.status.address import parse_listen, read_token
from companion.status.child import FRAME, READY
from companion.status.snapshot import Snapshot, StatusPublisher

BACKLOG = 16
"""Connections the kernel queues while the child answers one (five phones polling twice a second, and more)."""
START_TIMEOUT_S = 30.0
"""How long the child has to say ``ready`` (a fresh interpreter on a loaded 2-core board)."""
CHILD = Path(__file__).with_name("child.py")


class StatusServer:
    """Serves one :class:`StatusPublisher` at ``listen`` (``HOST:PORT``); binds and reads the token at once.

    Raises ``ValueError`` with a one-line message naming the key (a bad address, a port that is taken, a missing
    or empty token file, no token on a non-loopback address, a server process that does not start), before the
    service starts flying.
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
        listening = socket.socket(socket.AF_INET6 if address.ipv6 else socket.AF_INET, socket.SOCK_STREAM)
        try:
            listening.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restart may leave TIME_WAITs
            listening.bind((address.host, address.port))
            listening.listen(BACKLOG)
        except OSError as exc:
            listening.close()
            raise ValueError(f"status.listen {listen}: cannot listen there ({exc.strerror}); accepted: a free port "
                             f"on an address of this computer, or null for no page") from None
        self.port = int(listening.getsockname()[1])
        self.url = address.url(self.port)
        self.publisher: StatusPublisher | None = None
        self.closing = False
        self._thread: threading.Thread | None = None
        self._send_lock = threading.Lock()
        try:
            self._control, self._child = _start_child(listening, self.token or b"")
        except OSError as exc:
            raise ValueError(f"status.listen {listen}: the page's server process did not start ({exc})") from None
        finally:
            listening.close()  # the child has its own copy; the port is free again when it exits

    @property
    def pid(self) -> int:
        """The server process's id."""
        return self._child.pid

    def attach(self, publisher: StatusPublisher) -> None:
        """Serve ``publisher``'s snapshots (the loop starts publishing them)."""
        self.publisher = publisher
        publisher.attach(self.url)
        self._thread = threading.Thread(target=self._forward, args=(publisher,), name="status-publish",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop publishing, end the server process (idempotent)."""
        if self.closing:
            return
        self.closing = True
        if self.publisher is not None:
            self.publisher.url = None
            with self.publisher.changed:
                self.publisher.changed.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2)
        try:
            self._control.shutdown(socket.SHUT_RDWR)  # the child's EOF: it exits at once
        except OSError:
            pass
        self._control.close()
        try:
            self._child.wait(timeout=2)
        except subprocess.TimeoutExpired:
            self._child.kill()
            self._child.wait()

    def _send(self, kind: bytes, wall_time_s: float, payload: bytes) -> None:
        with self._send_lock:
            self._control.sendall(FRAME.pack(kind, wall_time_s, len(payload)) + payload)

    def _forward(self, publisher: StatusPublisher) -> None:
        """The publisher thread: each new snapshot rendered once, its bytes to the child."""
        seen, map_seen = -1, -1
        failed: str | None = None
        while True:
            with publisher.changed:
                while not self.closing and (publisher.latest is None or publisher.latest.version == seen):
                    publisher.changed.wait()  # notified by each publish, and by close
                snapshot: Snapshot | None = publisher.latest
            if self.closing or snapshot is None:
                return
            seen = snapshot.version
            try:
                png = render.map_png(snapshot) if snapshot.map_version != map_seen else None
                state = render.state_json(snapshot)
            except Exception as exc:  # noqa: BLE001 - the page shows the last good snapshot; the loop goes on
                why = f"{type(exc).__name__}: {exc}"
                if why != failed:
                    print(f"companion: status page: snapshot {seen} not rendered ({why})", file=sys.stderr)
                    failed = why
                continue
            try:
                if png is not None:  # before the state that refers to it
                    self._send(b"M", 0.0, png)
                    map_seen = snapshot.map_version
                self._send(b"S", snapshot.wall_time_s, state)
            except OSError as exc:
                if not self.closing:
                    print(f"companion: status page: its server process is gone ({exc.strerror or exc}); the "
                          f"mission goes on without it", file=sys.stderr)
                return


def open_server(listen: str | None, token_file: str | None) -> StatusServer | None:
    """The server for the ``status`` section (``None`` when ``listen`` is null); see :class:`StatusServer`."""
    return None if listen is None else StatusServer(listen, token_file)


def _start_child(listening: socket.socket, token: bytes) -> tuple[socket.socket, subprocess.Popen[bytes]]:
    """The server process on ``listening``, told ``token``, once it has said ``ready``: ``(control, process)``."""
    control, theirs = socket.socketpair()
    try:
        child = subprocess.Popen([sys.executable, "-I", "-S", str(CHILD), str(listening.fileno()),
                                  str(theirs.fileno())], pass_fds=(listening.fileno(), theirs.fileno()),
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    except OSError:
        control.close()
        raise
    finally:
        theirs.close()
    try:
        control.settimeout(START_TIMEOUT_S)
        control.sendall(FRAME.pack(b"T", 0.0, len(token)) + token)
        answer = b""
        while len(answer) < len(READY):
            part = control.recv(len(READY) - len(answer))
            if not part:
                break
            answer += part
        if answer != READY:
            code = child.wait(timeout=START_TIMEOUT_S)
            raise OSError(f"it exited with status {code} before serving; its error is above")
        control.settimeout(None)
    except (OSError, subprocess.TimeoutExpired) as exc:
        control.close()
        child.kill()
        child.wait()
        if isinstance(exc, (TimeoutError, subprocess.TimeoutExpired)):
            raise OSError(f"it did not say ready within {START_TIMEOUT_S:g} s") from None
        raise
    return control, child
