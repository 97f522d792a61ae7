"""``status.listen`` (``HOST:PORT``) and ``status.token_file``: parsed and checked before anything flies."""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from pathlib import Path

LISTEN_FORMS = ("HOST:PORT", "[IPV6]:PORT")
"""Accepted ``status.listen`` forms: ``HOST`` an IPv4 address, ``localhost`` or a host name, ``IPV6`` an IPv6
address; ``PORT`` 0-65535 (0: any free port, printed at start)."""
_IPV6 = re.compile(r"\[([0-9A-Fa-f:.]+)\]:(\d+)")
_HOST = re.compile(r"([A-Za-z0-9.-]+):(\d+)")


@dataclass(frozen=True)
class ListenAddress:
    """Where the status page listens."""

    host: str
    port: int
    ipv6: bool

    @property
    def loopback(self) -> bool:
        """Only this computer can reach it (127.0.0.0/8, ::1, ``localhost``): no token is needed."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False  # a host name other than localhost may resolve to any interface

    def url(self, port: int | None = None) -> str:
        host = f"[{self.host}]" if self.ipv6 else self.host
        return f"http://{host}:{self.port if port is None else port}/"


def parse_listen(text: str) -> ListenAddress:
    """``HOST:PORT`` or ``[IPV6]:PORT``; ``ValueError`` naming the value and the accepted forms otherwise."""
    v6, v4 = _IPV6.fullmatch(text), _HOST.fullmatch(text)
    match = v6 or v4
    if match is None:
        raise ValueError(f"is not an address, got {text!r}; accepted: {', '.join(LISTEN_FORMS)}")
    host, port = match.group(1), int(match.group(2))
    if v6 is not None:
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ValueError(f"has {host!r}, which is not an IPv6 address, got {text!r}") from None
    if port > 65535:
        raise ValueError(f"has port {port}, which must be 0-65535 (0: any free port), got {text!r}")
    return ListenAddress(host, port, v6 is not None)


def read_token(path: str) -> bytes:
    """The token in ``path`` (surrounding whitespace stripped); ``ValueError`` when it is missing or empty."""
    p = Path(path)
    try:
        token = p.read_bytes().strip()
    except FileNotFoundError:
        raise ValueError(f"names {path!r}, which does not exist; accepted: a readable file holding the token")\
            from None
    except OSError as exc:
        raise ValueError(f"names {path!r}, which cannot be read ({exc.strerror})") from None
    if not token:
        raise ValueError(f"names {path!r}, which is empty; accepted: a file holding the token (any non-blank text)")
    return token
