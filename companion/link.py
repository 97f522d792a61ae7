"""The MAVLink connection: open, read, write, reconnect, sign, and record every byte as a ``.tlog``.

One :class:`Link` owns one pymavlink connection (serial ``DEVICE:BAUD``, ``udpin:``, ``udpout:``, ``tcp:``,
``tcpin:``), MAVLink 2 with the ``ardupilotmega`` dialect. It reads the transport itself (``select`` on the file
descriptor, then the transport's ``recv``) and parses with pymavlink, so a stream socket that reaches EOF or a
serial port that errors is noticed at once; the connection is then closed and reopened every
``reconnect_interval_s`` until it works. Bytes that do not parse (garbage, truncated packets, bad CRC, a bad
signature, an unknown message id) are counted in :attr:`Link.bad_packets` and dropped, never raised. Over UDP
each datagram is parsed on its own: a truncated packet in one cannot swallow the start of the next.

The companion identifies as an onboard computer: :meth:`Link.heartbeat` sends ``MAV_TYPE_ONBOARD_CONTROLLER``
(18) / ``MAV_AUTOPILOT_INVALID`` from component 191 with the vehicle's system id (never ``MAV_TYPE_GCS``).

Signing (optional): outgoing messages are signed with the key; incoming unsigned (or badly signed) messages are
accepted except commands (``COMMAND_LONG``, ``COMMAND_INT``), which are dropped, so nobody without the key can
hand the vehicle over or command the companion.

``.tlog``: each message, received or sent, as an 8-byte big-endian Unix time in microseconds followed by the raw
packet, the format MAVProxy and ``mavlogdump.py`` read.
"""

from __future__ import annotations

import hashlib
import os
import select
import socket
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported, or mission_type fields are silently dropped

from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("ardupilotmega")
mavlink: Any = mavutil.mavlink

from companion.mav import (  # noqa: E402
    MAV_AUTOPILOT_INVALID,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_STATE_ACTIVE,
    MAV_TYPE_ONBOARD_CONTROLLER,
    MSG_COMMAND_INT,
    MSG_COMMAND_LONG,
)

_COMMAND_MESSAGES = frozenset({MSG_COMMAND_INT, MSG_COMMAND_LONG})
_READ_CHUNK = 4096
_DATAGRAM_BYTES = 1400
"""A burst over UDP goes in datagrams no larger than this (no IP fragmentation on an Ethernet or Wi-Fi hop)."""
_MAX_READS = 256


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte key in a key file: 64 hex digits, or else a passphrase hashed with SHA-256 (as MAVProxy)."""
    text = Path(path).read_text().strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if not text:
        raise ValueError(f"signing key file {path} is empty; put 64 hex digits or a passphrase in it")
    return hashlib.sha256(text.encode()).digest()


class Tlog:
    """Append-only ``.tlog`` writer, buffered and flushed by :meth:`flush` (the service calls it a few times a
    second): a write syscall per message would hand the interpreter lock to the planner thread each time."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file = open(path, "ab")  # noqa: SIM115 - lives as long as the link

    def write(self, packet: bytes, unix_time_s: float | None = None) -> None:
        usec = int((time.time() if unix_time_s is None else unix_time_s) * 1e6) & ~3
        self._file.write(struct.pack(">Q", usec) + bytes(packet))

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class Link:
    """A MAVLink 2 connection that reconnects by itself."""

    def __init__(self, connection: str, *, component_id: int = MAV_COMP_ID_ONBOARD_COMPUTER,
                 system_id: int | None = None, signing_key: bytes | None = None, reconnect_interval_s: float = 1.0,
                 tlog: Tlog | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.connection = connection
        self.component_id = component_id
        self.system_id = system_id
        self.signing_key = signing_key
        self.reconnect_interval_s = reconnect_interval_s
        self.tlog = tlog
        self._clock = clock
        self._conn: Any = None
        self._next_open_s = 0.0
        self._stream = connection.startswith(("tcp:", "tcpin:"))
        self._datagrams = connection.startswith(("udp", "mcast:"))
        self.opens = 0
        """How many times the connection was (re)opened."""
        self.bad_packets = 0
        """Bytes that did not parse as a valid (and, with signing, acceptable) packet, counted per BAD_DATA."""
        self.last_error: str | None = None

    # --- connection ---------------------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._conn is not None

    def _open(self) -> bool:
        now = self._clock()
        if now < self._next_open_s:
            return False
        self._next_open_s = now + self.reconnect_interval_s
        try:
            device, baud = _device_and_baud(self.connection)
            conn = mavutil.mavlink_connection(device, baud=baud, source_system=self.system_id or 1,
                                              source_component=self.component_id, dialect="ardupilotmega",
                                              autoreconnect=False, retries=0)
        except Exception as exc:  # noqa: BLE001 - serial, socket and DNS errors all mean "not yet"
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        conn.mav.robust_parsing = True
        if self.signing_key is not None:
            conn.setup_signing(self.signing_key, sign_outgoing=True,
                               allow_unsigned_callback=lambda _mav, msg_id: msg_id not in _COMMAND_MESSAGES)
        if self.tlog is not None:
            tlog = self.tlog
            conn.mav.set_send_callback(lambda msg: tlog.write(msg.get_msgbuf()))
        self._conn = conn
        self.opens += 1
        return True

    def _drop(self, why: str) -> None:
        self.last_error = why
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:  # noqa: BLE001 - closing a broken port may fail in many ways; it is gone anyway
                pass
        self._conn = None

    @property
    def local_address(self) -> tuple[str, int] | None:
        """``(host, port)`` this end of a UDP or TCP link is bound to (``None`` while closed, before a UDP client's
        first send, or for a serial port): where a test sends traffic that should reach the companion."""
        sock = getattr(self._conn, "port", None)
        if not isinstance(sock, socket.socket):
            return None
        try:
            host, port = sock.getsockname()[:2]
        except OSError:
            return None
        return None if port == 0 else (host, port)

    def reopen(self) -> None:
        """Close the connection now; :meth:`poll` opens it again (e.g. after a silent link)."""
        self._drop("reopened on request")
        self._next_open_s = 0.0

    def close(self) -> None:
        self._drop("closed")
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None

    def set_system_id(self, system_id: int) -> None:
        """Send as ``system_id`` from now on (the vehicle's id, learnt from its heartbeat)."""
        self.system_id = system_id
        if self._conn is not None:
            self._conn.mav.srcSystem = system_id

    # --- traffic -------------------------------------------------------------------------------------------------
    @property
    def mav(self) -> Any:
        """The pymavlink encoder (``link.mav.heartbeat_encode(...)``); valid while open."""
        if self._conn is None:
            raise ConnectionError(f"link {self.connection} is not open")
        return self._conn.mav

    def poll(self, timeout_s: float) -> list[Any]:
        """Messages received within ``timeout_s`` (returns as soon as some arrive); ``[]`` when none or closed.

        Everything already waiting is read (up to ``_MAX_READS`` chunks or datagrams), so a busy link is drained
        in one call.
        """
        if self._conn is None and not self._open():
            time.sleep(min(timeout_s, 0.05))
            return []
        conn = self._conn
        out: list[Any] = []
        try:
            fd = conn.fd
            if fd is not None:
                readable, _, _ = select.select([fd], [], [], timeout_s)
                if not readable:
                    return []
            for i in range(_MAX_READS):
                data = conn.recv(_READ_CHUNK)
                if not data:
                    if i == 0 and self._stream:
                        self._drop("connection closed by the other end")  # readable, yet nothing: EOF
                    elif i == 0 and fd is None:
                        time.sleep(min(timeout_s, 0.01))
                    break
                out += self._parse(conn, data)
        except Exception as exc:  # noqa: BLE001 - any transport error: reopen later
            self._drop(f"{type(exc).__name__}: {exc}")
        return out

    def _parse(self, conn: Any, data: bytes) -> list[Any]:
        out = []
        mav = conn.mav
        msgs = mav.parse_buffer(data) or []
        if self._datagrams and mav.buf_len() > 0:
            # A UDP datagram carries whole packets: bytes left over are a truncated packet (or junk that looked
            # like a header). Kept, they would swallow the start of the next datagram, another sender's too, and
            # a good packet from the vehicle would be lost behind a stranger's broken one.
            self.bad_packets += 1
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        for m in msgs:
            if m.get_type() == "BAD_DATA" or isinstance(m, mavlink.MAVLink_unknown):
                # (an unknown message id is not checked against a CRC extra: random bytes pass as one)
                self.bad_packets += 1
                continue
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
            out.append(m)
        return out

    def send(self, msg: Any) -> bool:
        """Send an encoded message; ``False`` when the link is down."""
        if self._conn is None:
            return False
        try:
            self._conn.mav.send(msg)
        except Exception as exc:  # noqa: BLE001 - a broken port: reopen later
            self._drop(f"{type(exc).__name__}: {exc}")
            return False
        return True

    def send_many(self, msgs: list[Any]) -> bool:
        """Send encoded messages in as few writes as the transport takes (one for a stream or serial port,
        datagrams of at most ``_DATAGRAM_BYTES`` for UDP), so that they reach the vehicle together; ``False``
        when the link is down."""
        conn = self._conn
        if conn is None:
            return False
        chunks: list[bytearray] = [bytearray()]
        limit = _DATAGRAM_BYTES if self.connection.startswith("udp") else None

        class _Collect:
            @staticmethod
            def write(buf: bytes) -> None:
                if limit is not None and chunks[-1] and len(chunks[-1]) + len(buf) > limit:
                    chunks.append(bytearray())
                chunks[-1] += buf

        real = conn.mav.file
        conn.mav.file = _Collect()
        try:
            for msg in msgs:
                conn.mav.send(msg)
        finally:
            conn.mav.file = real
        try:
            for chunk in chunks:
                conn.write(bytes(chunk))
        except Exception as exc:  # noqa: BLE001 - a broken port: reopen later
            self._drop(f"{type(exc).__name__}: {exc}")
            return False
        return True

    def heartbeat(self) -> bool:
        """One HEARTBEAT as an onboard controller.

        Until the vehicle's system id is known it goes out as system 1: a UDP server endpoint (``udpout:`` on
        our side) only answers peers that have sent something.
        """
        if self._conn is None:
            return False
        return self.send(self.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                                   MAV_STATE_ACTIVE))


_NETWORK_PREFIXES = ("udp", "tcp", "uds:", "unix:", "ws", "mcast:")


def _device_and_baud(connection: str) -> tuple[str, int]:
    """pymavlink's device string and baud: serial ``DEVICE:BAUD`` or ``DEVICE,BAUD`` is split (pymavlink only
    splits the comma form itself); network strings pass through."""
    if connection.startswith(_NETWORK_PREFIXES):
        return connection, 115200
    for sep in (":", ","):
        device, _, tail = connection.rpartition(sep)
        if device and tail.isdigit():
            return device, int(tail)
    return connection, 115200
