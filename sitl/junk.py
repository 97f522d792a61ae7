"""Junk and foreign-system traffic on a MAVLink link, for the fuzz test and ``benchmarks/junk_link.py``.

:class:`Junk` makes datagrams, one kind drawn uniformly per datagram from :data:`KINDS`, all from one seeded
generator (the same seed gives the same datagrams in the same order):

- ``random_bytes``: 1-280 random bytes, half of them starting with the MAVLink 2 magic byte 0xFD;
- ``bad_crc``: a real vehicle message (system 1, component 1) with its checksum flipped;
- ``truncated``: a real vehicle message cut short;
- from the foreign system (default 42, component 1), each a valid frame addressed to the companion:
  ``mission_ack_error`` (a random error result), ``mission_request_int`` (random seq 0-40),
  ``mission_count_65535``, ``camera_feedback_bad`` (NaN or ±1e30 coordinates and attitude, random image
  index), ``command_user_1`` (hand over, param1 = 1), ``command_do_set_mode`` (random modes), ``statustext``
  (random bytes), ``global_position_int`` (every field random).

:class:`JunkSender` sends them from its own UDP socket to one address at ``rate_hz`` datagrams per second, in a
thread, optionally with a HEARTBEAT of the foreign system at ``heartbeat_hz`` (a second vehicle: quadrotor,
ArduPilot); :attr:`JunkSender.counts` says how many of each kind went out.

As a process (``python -m sitl.junk --to 127.0.0.1:14551 --rate 100 --seed 0 [--heartbeat-hz 1] [--duration S]
[--kinds a,b]``) it sends until interrupted (or for ``--duration`` wall seconds), then prints the counts as one
JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

M = mavlink
KINDS = ("random_bytes", "bad_crc", "truncated", "mission_ack_error", "mission_request_int", "mission_count_65535",
         "camera_feedback_bad", "command_user_1", "command_do_set_mode", "statustext", "global_position_int")
"""The datagram kinds of the mix, each drawn with the same probability."""
COMPANION_COMPONENT = 191
_MISSION_ERRORS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15)
"""Every MAV_MISSION_RESULT but ACCEPTED (0)."""
_BAD_FLOATS = (math.nan, math.inf, -math.inf, 1e30, -1e30)
_INT32 = (-(2**31), 2**31 - 1)


class Junk:
    """Seeded junk datagrams (see the module docstring).

    ``vehicle``: the vehicle's ``(system, component)``, whose messages the bad-CRC and truncated frames imitate;
    ``foreign_system``: the system id of the other traffic; ``companion_system``: the target of foreign
    messages addressed to the companion (its component is 191).
    """

    def __init__(self, seed: int = 0, *, kinds: Sequence[str] = KINDS, foreign_system: int = 42,
                 vehicle: tuple[int, int] = (1, 1), companion_system: int = 1) -> None:
        unknown = [k for k in kinds if k not in KINDS]
        if unknown or not kinds:
            raise ValueError(f"junk: kinds must be a non-empty subset of {', '.join(KINDS)}, got {list(kinds)!r}")
        if not 1 <= foreign_system <= 255:
            raise ValueError(f"junk: foreign_system must be in 1..255, got {foreign_system}")
        self.kinds = tuple(kinds)
        self._rng = np.random.default_rng(seed)
        self._foreign = M.MAVLink(None, srcSystem=foreign_system, srcComponent=1)
        self._vehicle = M.MAVLink(None, srcSystem=vehicle[0], srcComponent=vehicle[1])
        self._to_companion = (companion_system, COMPANION_COMPONENT)
        self.counts: Counter[str] = Counter()
        """Datagrams made, per kind (``heartbeat`` for :meth:`heartbeat`)."""

    # --- helpers --------------------------------------------------------------------------------------------
    def _int(self, lo: int, hi: int) -> int:
        """Uniform in ``[lo, hi]``."""
        return int(self._rng.integers(lo, hi, endpoint=True))

    def _bad_float(self) -> float:
        return float(_BAD_FLOATS[self._int(0, len(_BAD_FLOATS) - 1)])

    def _pack(self, encoder: Any, msg: Any) -> bytes:
        return bytes(msg.pack(encoder))

    def _vehicle_frame(self) -> bytes:
        """A plausible message from the vehicle, as it would come if it were not damaged."""
        v = self._vehicle
        choice = self._int(0, 3)
        if choice == 0:
            msg = v.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, self._int(0, 20), 4)
        elif choice == 1:
            msg = v.global_position_int_encode(self._int(0, 2**31), self._int(*_INT32), self._int(*_INT32),
                                               self._int(*_INT32), self._int(*_INT32), 0, 0, 0, 0)
        elif choice == 2:
            msg = v.mission_ack_encode(*self._to_companion, self._int(1, 15), 0)
        else:
            msg = v.mission_item_reached_encode(self._int(0, 40))
        return self._pack(v, msg)

    # --- kinds ----------------------------------------------------------------------------------------------
    def random_bytes(self) -> bytes:
        data = bytearray(self._rng.integers(0, 256, self._int(1, 280), dtype=np.uint8).tobytes())
        if self._int(0, 1):
            data[0] = M.PROTOCOL_MARKER_V2
        return bytes(data)

    def bad_crc(self) -> bytes:
        frame = bytearray(self._vehicle_frame())
        frame[-1] ^= self._int(1, 255)  # the checksum's high byte: never the right one any more
        return bytes(frame)

    def truncated(self) -> bytes:
        frame = self._vehicle_frame()
        return frame[:self._int(1, len(frame) - 1)]

    def mission_ack_error(self) -> bytes:
        result = _MISSION_ERRORS[self._int(0, len(_MISSION_ERRORS) - 1)]
        return self._pack(self._foreign, self._foreign.mission_ack_encode(*self._to_companion, result, 0))

    def mission_request_int(self) -> bytes:
        return self._pack(self._foreign, self._foreign.mission_request_int_encode(*self._to_companion,
                                                                                  self._int(0, 40), 0))

    def mission_count_65535(self) -> bytes:
        return self._pack(self._foreign, self._foreign.mission_count_encode(*self._to_companion, 65535, 0))

    def camera_feedback_bad(self) -> bytes:
        f = self._foreign
        bad = self._bad_float
        msg = f.camera_feedback_encode(self._int(0, 2**62), 1, 0, self._int(0, 40), self._int(*_INT32),
                                       self._int(*_INT32), bad(), bad(), bad(), bad(), bad(), 0.0, 0)
        return self._pack(f, msg)

    def command_user_1(self) -> bytes:
        f = self._foreign
        return self._pack(f, f.command_long_encode(*self._to_companion, 31010, 0, 1, 0, 0, 0, 0, 0, 0))

    def command_do_set_mode(self) -> bytes:
        f = self._foreign
        target = (self._to_companion[0], self._int(0, 1) * COMPANION_COMPONENT)
        return self._pack(f, f.command_long_encode(*target, M.MAV_CMD_DO_SET_MODE, 0, float(self._int(0, 255)),
                                                   float(self._int(0, 30)), 0, 0, 0, 0, 0))

    def statustext(self) -> bytes:
        f = self._foreign
        text = self._rng.integers(0, 256, 50, dtype=np.uint8).tobytes()
        return self._pack(f, f.statustext_encode(self._int(0, 7), text))

    def global_position_int(self) -> bytes:
        f = self._foreign
        i = self._int
        msg = f.global_position_int_encode(i(0, 2**32 - 1), i(*_INT32), i(*_INT32), i(*_INT32), i(*_INT32),
                                           i(-32768, 32767), i(-32768, 32767), i(-32768, 32767), i(0, 65535))
        return self._pack(f, msg)

    # --- public ---------------------------------------------------------------------------------------------
    def next(self) -> bytes:
        """One datagram of a kind drawn from :attr:`kinds`."""
        kind = self.kinds[self._int(0, len(self.kinds) - 1)]
        self.counts[kind] += 1
        make: Callable[[], bytes] = getattr(self, kind)
        return make()

    def heartbeat(self) -> bytes:
        """The foreign system's HEARTBEAT as a second vehicle: quadrotor, ArduPilot, disarmed, STANDBY."""
        self.counts["heartbeat"] += 1
        f = self._foreign
        return self._pack(f, f.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, M.MAV_STATE_STANDBY))


class JunkSender:
    """Send :class:`Junk` from a socket of its own to ``address`` at ``rate_hz`` (0: none) datagrams per wall
    second, plus the foreign HEARTBEAT at ``heartbeat_hz`` (0: none), in a daemon thread."""

    def __init__(self, address: tuple[str, int], rate_hz: float = 100.0, *, seed: int = 0,
                 heartbeat_hz: float = 0.0, **junk: Any) -> None:
        for name, value in (("rate_hz", rate_hz), ("heartbeat_hz", heartbeat_hz)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"junk: {name} must be a number ≥ 0, got {value!r}")
        self.address = address
        self.rate_hz = rate_hz
        self.heartbeat_hz = heartbeat_hz
        self.junk = Junk(seed, **junk)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def counts(self) -> Counter[str]:
        return self.junk.counts

    def start(self) -> JunkSender:
        self._thread = threading.Thread(target=self._run, name="junk-sender", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._sock.close()

    def __enter__(self) -> JunkSender:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        # Paced on an absolute schedule: a late wake-up sends what is due at once, so the mean rate holds on a
        # loaded machine (the datagrams then come in short bursts, as a busy radio delivers them).
        start = time.monotonic()
        sent = beats = 0
        while not self._stop.is_set():
            now = time.monotonic() - start
            due_junk = int(now * self.rate_hz) + 1 if self.rate_hz > 0 else 0
            due_beats = int(now * self.heartbeat_hz) + 1 if self.heartbeat_hz > 0 else 0
            while beats < due_beats:
                self._send(self.junk.heartbeat())
                beats += 1
            while sent < due_junk:
                self._send(self.junk.next())
                sent += 1
            next_due = min(sent / self.rate_hz if self.rate_hz > 0 else math.inf,
                           beats / self.heartbeat_hz if self.heartbeat_hz > 0 else math.inf)
            self._stop.wait(min(max(0.0, next_due - (time.monotonic() - start)), 1.0))

    def _send(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self.address)
        except OSError:
            pass  # nobody listening (yet): junk is fire and forget


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"--to must be HOST:PORT with a port in 1..65535, got {text!r}")
    return host, int(port)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.junk", description=__doc__.splitlines()[0])
    ap.add_argument("--to", type=_address, required=True, metavar="HOST:PORT", help="where the datagrams go")
    ap.add_argument("--rate", type=float, default=100.0, help="junk datagrams per second (default 100)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--heartbeat-hz", type=float, default=0.0,
                    help="also a HEARTBEAT of the foreign system (a second vehicle) at this rate (default none)")
    ap.add_argument("--foreign-system", type=int, default=42)
    ap.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated subset of {', '.join(KINDS)}")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    args = ap.parse_args(argv)
    try:
        sender = JunkSender(args.to, args.rate, seed=args.seed, heartbeat_hz=args.heartbeat_hz,
                            foreign_system=args.foreign_system, kinds=[k for k in args.kinds.split(",") if k])
    except ValueError as exc:
        print(f"sitl.junk: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()

    def _stop(_sig: int, _frame: FrameType | None) -> None:
        done.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    with sender:
        done.wait(args.duration)
    print(json.dumps(dict(sorted(sender.counts.items()))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
