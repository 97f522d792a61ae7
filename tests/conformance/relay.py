"""Loopback relays that a test can cut: TCP (the companion connects to it, it connects on to the vehicle) and UDP.

:meth:`TcpRelay.sever` closes both sides of every relayed connection and the listening socket, so that for
``refuse_s`` seconds the companion's reconnection attempts are refused (as when a radio or a network goes away);
then the relay listens on the same port again and relays the next connection it accepts. The relay runs in its
own thread and keeps a timeline of what happened (:attr:`TcpRelay.events`, monotonic seconds).

:meth:`TcpRelay.sever_at_next_upload` cuts at the worst moment for the mission protocol: the companion's next
MISSION_COUNT or MISSION_WRITE_PARTIAL_LIST reaches the vehicle, the items after it do not, so the vehicle is left
waiting for an upload that the companion no longer knows about.

:meth:`TcpRelay.block_uploads` keeps the connection up but drops every mission upload message from the companion
(MISSION_COUNT, MISSION_WRITE_PARTIAL_LIST, MISSION_ITEM_INT) for a while, as a link slow and lossy enough that no
upload lands; everything else (commands, downloads, the vehicle's side) goes through.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_UPLOAD_STARTS = frozenset({"MISSION_COUNT", "MISSION_WRITE_PARTIAL_LIST"})
_UPLOAD_MESSAGES = _UPLOAD_STARTS | {"MISSION_ITEM_INT", "MISSION_ITEM"}
_CUT_DELAY_S = 0.2


def _stream_parser() -> mavlink.MAVLink:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    return parser


def _upload_start_end(parser: mavlink.MAVLink, data: bytes) -> int | None:
    """Where in ``data`` the first MISSION_COUNT / MISSION_WRITE_PARTIAL_LIST ends (all of it when its bytes are
    not found whole in ``data``, as when a stream split it), or ``None`` when it holds none."""
    for msg in parser.parse_buffer(data) or []:
        if msg.get_type() in _UPLOAD_STARTS:
            buf = bytes(msg.get_msgbuf())
            at = data.find(buf)
            return at + len(buf) if at >= 0 else len(data)
    return None


class _Relay:
    """What both relays share: the cut commands, the event list and the relay thread's lifetime."""

    def __init__(self) -> None:
        self._sever_for: float | None = None
        self._sever_at_upload: float | None = None
        self._through_seq: int | None = None
        """With :meth:`sever_at_next_upload`: the cut upload's items before this index still reach the vehicle."""
        self._upload_begun = False
        self._cut_at: float | None = None
        """After an upload's start went through: nothing more from the companion, and the cut at this time."""
        self._block_until: float | None = None
        """Monotonic time until which the companion's upload messages are dropped (:meth:`block_uploads`)."""
        self.blocked_messages = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.events: list[tuple[float, str]] = []
        """``(monotonic s, what)``."""
        self.severed_wall_s: float | None = None
        """Unix time of the last cut (for the .tlog, whose stamps are Unix times)."""
        self.armed: dict[str, Any] = {}
        self.tap: Callable[[bytes], None] | None = None
        """Called with everything the vehicle sends, also while the companion is cut off (a camera on a link of
        its own sees it)."""
        self._thread = threading.Thread(target=self._run, name=type(self).__name__, daemon=True)

    def sever(self, refuse_s: float) -> None:
        """Cut the link now, for ``refuse_s`` seconds."""
        with self._lock:
            self._sever_for = refuse_s

    def sever_at_next_upload(self, refuse_s: float, through_seq: int | None = None) -> None:
        """Let the companion's next MISSION_COUNT / MISSION_WRITE_PARTIAL_LIST through, then cut as
        :meth:`sever` does (the upload's items are dropped). ``through_seq``: its items before that index go
        through too, and the cut comes at the first item from there on (TCP relay)."""
        with self._lock:
            self._sever_at_upload = refuse_s
            self._through_seq = through_seq
            self._upload_begun = False

    def block_uploads(self, seconds: float) -> None:
        """Drop the companion's upload messages for ``seconds`` from now; the link stays up."""
        with self._lock:
            self._block_until = time.monotonic() + seconds
        self._note(f"blocking uploads for {seconds:g} s")

    def uploads_blocked(self) -> bool:
        with self._lock:
            return self._block_until is not None and time.monotonic() < self._block_until

    def cut_after(self, images: int, refuse_s: float) -> Callable[[Any], None]:
        """A :meth:`companion.fieldtest.FieldTest.fly` ``during`` that arms :meth:`sever_at_next_upload` once
        ``images`` images are fused and the companion has been active; :attr:`armed` then says when and after
        how many images."""

        def during(log: Any) -> None:
            if self.armed or len(log.of_kind("measurement")) < images:
                return
            if not any(r["state"] == "active" for r in log.of_kind("state")):
                return
            self.armed.update(at=time.monotonic(), images=len(log.of_kind("measurement")))
            self.sever_at_next_upload(refuse_s)

        return during

    def times(self, what: str) -> list[float]:
        return [t for t, e in self.events if e.startswith(what)]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def _note(self, what: str) -> None:
        self.events.append((time.monotonic(), what))

    def _run(self) -> None:
        raise NotImplementedError


class TcpRelay(_Relay):
    def __init__(self, upstream: tuple[str, int], host: str = "127.0.0.1") -> None:
        super().__init__()
        self.upstream = upstream
        self.host = host
        self._listener: socket.socket | None = self._listen(0)
        self.port: int = self._listener.getsockname()[1]
        self._pairs: dict[socket.socket, socket.socket] = {}
        self._parser = _stream_parser()
        self._clients: set[socket.socket] = set()
        self._filter = _stream_parser()
        self._items = _stream_parser()
        self._listen_at: float | None = None
        # events: "accepted", "upstream refused: ...", "upload started: cutting", "severed", "listening"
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

    # --- the relay thread ---------------------------------------------------------------------------------------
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
        self._clients = {client}
        self._parser = _stream_parser()
        self._items = _stream_parser()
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
        if sock not in self._clients and self.tap is not None:
            self.tap(data)
        cut = False
        if sock in self._clients and self._cut_at is not None:
            return  # the rest of the cut upload: dropped
        if sock in self._clients and self.uploads_blocked():
            # Message by message (a frame split across reads waits in the parser), upload messages left out.
            msgs = self._filter.parse_buffer(data) or []
            kept = [m for m in msgs if m.get_type() not in _UPLOAD_MESSAGES]
            self.blocked_messages += len(msgs) - len(kept)
            data = b"".join(bytes(m.get_msgbuf()) for m in kept)
            if not data:
                return
        elif sock in self._clients:
            self._filter = _stream_parser()  # a block that ends starts the next one afresh
            with self._lock:
                armed, through = self._sever_at_upload, self._through_seq
            if armed is not None and through is not None:
                data, cut = self._items_before(data, through)
            elif armed is not None:
                end = _upload_start_end(self._parser, data)
                if end is not None:
                    data, cut = data[:end], True
        try:
            other.sendall(data)
        except OSError:
            pass  # the other end is gone: its own read sees that
        if cut:
            # Cut a moment later, not now: closing a socket with unread data resets the connection, and the
            # vehicle's side would lose the MISSION_COUNT it has not read yet.
            self._cut_at = time.monotonic() + _CUT_DELAY_S
            self._note("upload started: cutting")

    def _items_before(self, data: bytes, through: int) -> tuple[bytes, bool]:
        """``data`` message by message up to the first item at index ``through`` or later of an upload that
        began (MISSION_COUNT / MISSION_WRITE_PARTIAL_LIST) since :meth:`sever_at_next_upload`; whether that item
        came (then the cut is due, and nothing after it goes through)."""
        kept = []
        for m in self._items.parse_buffer(data) or []:
            if m.get_type() in _UPLOAD_STARTS:
                self._upload_begun = True
            elif self._upload_begun and m.get_type() in ("MISSION_ITEM_INT", "MISSION_ITEM") and m.seq >= through:
                self._upload_begun = False
                return b"".join(kept), True
            kept.append(bytes(m.get_msgbuf()))
        return b"".join(kept), False

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                with self._lock:
                    sever_for, self._sever_for = self._sever_for, None
                if self._cut_at is not None and time.monotonic() >= self._cut_at:
                    with self._lock:
                        sever_for, self._sever_at_upload = self._sever_at_upload, None
                    self._cut_at = None
                if sever_for is not None:
                    self._close_pairs()
                    if self._listener is not None:
                        self._listener.close()
                        self._listener = None
                    self._listen_at = time.monotonic() + sever_for
                    self.severed_wall_s = time.time()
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


class UdpRelay(_Relay):
    """A loopback UDP relay that a test can silence, for vehicles whose companion link is UDP (PX4's onboard link).

    UDP has no connection to lose: a cut is silence. The relay stands where the companion would: with
    ``listen_port`` it binds the port the vehicle streams to (PX4's onboard link streams to 14540+N and fixes its
    partner from the first datagram it receives, which then comes from this port, as from a companion listening
    there); with ``server`` it sends to a vehicle that answers every peer (the stand-in's ``udpin`` server). What
    the vehicle sends goes on to the companion's ``udpin`` port (:attr:`connection`) and its replies come back.

    :meth:`sever` drops every datagram both ways for ``refuse_s`` seconds; :meth:`sever_at_next_upload` lets the
    companion's next MISSION_COUNT / MISSION_WRITE_PARTIAL_LIST through (the rest of its datagram is dropped) and
    then does the same. :attr:`events` notes "upload started: cutting", "severed" and "restored".
    """

    def __init__(self, host: str = "127.0.0.1", listen_port: int | None = None,
                 server: tuple[str, int] | None = None) -> None:
        if (listen_port is None) == (server is None):
            raise ValueError("UdpRelay: give listen_port or server")
        super().__init__()
        self.host = host
        self._vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle_sock.bind((host, listen_port if listen_port is not None else 0))
        self._vehicle_addr: tuple[str, int] | None = server
        self._server = server
        self._heard_vehicle = False
        self._next_prime = 0.0
        self._companion_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._companion_sock.bind((host, 0))
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind((host, 0))
        self.port: int = probe.getsockname()[1]
        """The companion's port (it listens there with ``udpin``)."""
        probe.close()
        self._silent_until: float | None = None
        self.dropped = 0
        """Datagrams dropped while silent (both ways)."""
        self._thread.start()

    @property
    def connection(self) -> str:
        return f"udpin:{self.host}:{self.port}"

    def _silent(self, now: float) -> bool:
        if self._silent_until is None:
            return False
        if now < self._silent_until:
            return True
        self._silent_until = None
        self._note("restored")
        return False

    def _from_companion(self, data: bytes, addr: tuple[str, int]) -> None:
        now = time.monotonic()
        if self._cut_at is not None or self._silent(now):
            self.dropped += 1
            return
        with self._lock:
            armed = self._sever_at_upload
        if armed is not None:
            end = _upload_start_end(_stream_parser(), data)
            if end is not None:
                data = data[:end]
                self._cut_at = now + _CUT_DELAY_S
                self._note("upload started: cutting")
        if self._vehicle_addr is not None:
            self._vehicle_sock.sendto(data, self._vehicle_addr)

    def _from_vehicle(self, data: bytes, addr: tuple[str, int]) -> None:
        self._vehicle_addr = addr
        self._heard_vehicle = True
        if self.tap is not None:
            self.tap(data)
        if self._silent(time.monotonic()):
            self.dropped += 1
            return
        self._companion_sock.sendto(data, (self.host, self.port))

    def _run(self) -> None:
        socks = [self._vehicle_sock, self._companion_sock]
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                with self._lock:
                    sever_for, self._sever_for = self._sever_for, None
                    if self._cut_at is not None and now >= self._cut_at:
                        sever_for, self._sever_at_upload = self._sever_at_upload, None
                        self._cut_at = None
                if sever_for is not None:
                    self._silent_until = now + sever_for
                    self.severed_wall_s = time.time()
                    self._note("severed")
                self._silent(now)
                if self._server is not None and not self._heard_vehicle and now >= self._next_prime:
                    # A server answers the peers it has heard: an empty datagram makes the relay one.
                    self._next_prime = now + 0.5
                    self._vehicle_sock.sendto(b"", self._server)
                readable, _, _ = select.select(socks, [], [], 0.02)
                for sock in readable:
                    try:
                        data, addr = sock.recvfrom(65536)
                    except OSError:
                        continue  # ICMP port unreachable from an end not listening yet
                    if sock is self._vehicle_sock:
                        self._from_vehicle(data, addr)
                    else:
                        self._from_companion(data, addr)
        finally:
            for s in socks:
                s.close()
