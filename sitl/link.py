"""The vehicle's end of a MAVLink link: a UDP server, a UDP client or a TCP server, with pymavlink framing.

Endpoints use pymavlink's spelling, seen from the vehicle:

- ``udpin:HOST:PORT``: listen on UDP; replies go to every peer that has sent something in the last
  ``peer_timeout_s`` wall seconds (30 s: a MAVLink peer sends HEARTBEAT at 1 Hz, so a client that went away,
  or restarted on another source port, stops being sent to; port 0 picks a free port). Clients connect with
  ``udpout:HOST:PORT``.
- ``udpout:HOST:PORT``: send to a listening client (what ArduPilot's SITL does towards a GCS on 14550); the
  client listens with ``udpin:HOST:PORT``.
- ``tcpin:HOST:PORT``: TCP server (like ArduPilot SITL's 5760), any number of clients, each sees all traffic.
  Clients connect with ``tcp:HOST:PORT``. A client that connects after one went away gets the deferred messages
  sent meanwhile first (:attr:`Link.deferred_ids`).

Incoming bytes are parsed per peer with pymavlink's MAVLink 2 parser (``ardupilotmega`` dialect); garbage, and
with a signing key unsigned or badly signed messages, are skipped. Outgoing messages are packed once and written
to every peer.
"""

from __future__ import annotations

import select
import socket
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_MAX_DATAGRAM = 65535
_ACCEPTED = "udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT"


def parse_endpoint(endpoint: str) -> tuple[str, str, int]:
    """``"udpin:127.0.0.1:0"`` → ``("udpin", "127.0.0.1", 0)``; raises ``ValueError`` with a one-line message."""
    kind, _, rest = endpoint.partition(":")
    host, _, port_text = rest.rpartition(":")
    if kind not in ("udpin", "udpout", "tcpin") or not host:
        raise ValueError(f"sitl: endpoint {endpoint!r} is not one of {_ACCEPTED}")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"sitl: endpoint {endpoint!r} has no valid port; accepted: {_ACCEPTED}") from None
    if not 0 <= port <= 65535 or (kind == "udpout" and port == 0):
        raise ValueError(f"sitl: endpoint {endpoint!r}: port must be in 1..65535 (0 only to listen), got {port}")
    return kind, host, port


def _msg_id(data: bytes) -> int | None:
    """The message id of one packed MAVLink frame (v2 or v1); ``None`` for anything else."""
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] | data[8] << 8 | data[9] << 16
    if len(data) >= 6 and data[0] == 0xFE:
        return data[5]
    return None


def _parser(signing_key: bytes | None) -> mavlink.MAVLink:
    p = mavlink.MAVLink(None)
    p.robust_parsing = True
    if signing_key is not None:
        p.signing.secret_key = signing_key
        p.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS
    return p


class Link:
    """One endpoint with any number of peers. Not thread-safe: the simulation thread owns it."""

    def __init__(self, endpoint: str, signing_key: bytes | None = None, peer_timeout_s: float = 30.0) -> None:
        self.kind, host, port = parse_endpoint(endpoint)
        self._signing_key = signing_key
        self.peer_timeout_s = peer_timeout_s
        self._parsers: dict[object, mavlink.MAVLink] = {}
        self._udp_peers: dict[tuple[str, int], float] = {}  # peer → when it last sent (monotonic s; udpout: inf)
        self._tcp_clients: list[socket.socket] = []
        self.deferred_ids: frozenset[int] = frozenset()
        """``tcpin``: message ids sent as deferred messages. While a client that went away has not been replaced,
        the latest message of each is kept, and the next client to connect gets them first (ArduPilot's,
        :attr:`sitl.flavours.Flavour.deferred`)."""
        self._vacant = 0
        self._held: dict[int, bytes] = {}
        if self.kind == "tcpin":
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((host, port))
            self._sock.listen(4)
        else:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if self.kind == "udpin":
                self._sock.bind((host, port))
            else:
                self._sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
                self._udp_peers[(socket.gethostbyname(host), port)] = float("inf")  # the client never expires
        self._sock.setblocking(False)
        self.host = host
        self.port = self._sock.getsockname()[1] if self.kind != "udpout" else port

    @property
    def client_endpoint(self) -> str:
        """The connection string a pymavlink client uses to reach this endpoint."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return {"udpin": "udpout", "udpout": "udpin", "tcpin": "tcp"}[self.kind] + f":{host}:{self.port}"

    def poll(self, timeout_s: float) -> list[mavlink.MAVLink_message]:
        """Wait up to ``timeout_s`` for traffic, then return every complete message that has arrived."""
        sockets = [self._sock, *self._tcp_clients]
        readable, _, _ = select.select(sockets, [], [], max(0.0, timeout_s))
        messages: list[mavlink.MAVLink_message] = []
        for sock in readable:
            if sock is self._sock and self.kind == "tcpin":
                self._accept()
            elif self.kind == "tcpin":
                self._read_tcp(sock, messages)
            else:
                self._read_udp(messages)
        return messages

    def send(self, data: bytes) -> None:
        """Write one packed message to every peer (a peer that fails is forgotten)."""
        if self.kind == "tcpin":
            if self._vacant and (key := _msg_id(data)) in self.deferred_ids:
                self._held[key] = data
            for client in list(self._tcp_clients):
                try:
                    client.sendall(data)
                except OSError:
                    self._close_client(client)
            return
        if self.kind == "udpin":
            self._prune_udp_peers()
        for peer in self._udp_peers:
            try:
                self._sock.sendto(data, peer)
            except OSError:
                # ICMP port unreachable from a client that went away; UDP keeps no state to repair.
                pass

    @property
    def peers(self) -> list[object]:
        """Who is sent to now: UDP addresses, or TCP client sockets."""
        return list(self._udp_peers) if self.kind != "tcpin" else list(self._tcp_clients)

    def _prune_udp_peers(self) -> None:
        now = time.monotonic()
        for peer in [p for p, heard in self._udp_peers.items() if now - heard > self.peer_timeout_s]:
            del self._udp_peers[peer]
            self._parsers.pop(peer, None)

    def close(self) -> None:
        for client in list(self._tcp_clients):
            self._close_client(client)
        self._sock.close()

    def _accept(self) -> None:
        try:
            client, _ = self._sock.accept()
        except BlockingIOError:
            return
        client.setblocking(True)
        client.settimeout(1.0)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._tcp_clients.append(client)
        self._parsers[client] = _parser(self._signing_key)
        if self._vacant:  # it takes the place of one that went away, and what was held for it
            self._vacant -= 1
            held, self._held = list(self._held.values()), {}
            try:
                for data in held:
                    client.sendall(data)
            except OSError:
                self._close_client(client)

    def _close_client(self, client: socket.socket) -> None:
        self._vacant += 1
        self._tcp_clients.remove(client)
        self._parsers.pop(client, None)
        client.close()

    def _read_tcp(self, client: socket.socket, out: list[mavlink.MAVLink_message]) -> None:
        try:
            data = client.recv(_MAX_DATAGRAM)
        except OSError:
            data = b""
        if not data:
            self._close_client(client)
            return
        self._decode(client, data, out)

    def _read_udp(self, out: list[mavlink.MAVLink_message]) -> None:
        while True:
            try:
                data, peer = self._sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, ConnectionRefusedError):
                return
            if self.kind == "udpin":
                self._udp_peers[peer] = time.monotonic()
            self._decode(peer, data, out)

    def _decode(self, peer: object, data: bytes, out: list[mavlink.MAVLink_message]) -> None:
        parser = self._parsers.get(peer)
        if parser is None:
            parser = self._parsers[peer] = _parser(self._signing_key)
        try:
            messages = parser.parse_buffer(data) or []
        except mavlink.MAVError:
            return
        out.extend(m for m in messages if m.get_type() != "BAD_DATA")
