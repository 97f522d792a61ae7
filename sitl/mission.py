"""The mission store and the vehicle side of the MAVLink mission protocol (upload, download, clear, partial write).

Upload: the client sends MISSION_COUNT; the vehicle asks for each item (MISSION_REQUEST_INT, or the legacy
MISSION_REQUEST on ArduPilot), re-asks after ``retry_s`` without an answer and gives up after
``upload_timeout_s``; the client answers with MISSION_ITEM_INT (or MISSION_ITEM); the vehicle closes with
MISSION_ACK. ArduPilot writes every item into the live mission as it arrives (and truncates it at MISSION_COUNT);
PX4 collects the items and swaps the whole mission in after the last one. An out-of-order item is answered with
MAV_MISSION_INVALID_SEQUENCE; ArduPilot goes on waiting for the right one, PX4 aborts the transfer (a repeat of the
previous item is ignored). MISSION_WRITE_PARTIAL_LIST (ArduPilot) rewrites items ``start..end`` in place.

Download: MISSION_REQUEST_LIST → MISSION_COUNT, then one item per request (INT or legacy, as asked).
On ArduPilot item 0 is the home position: downloads return home there and uploads ignore it.

Items are stored the way each firmware stores them, so downloads differ from uploads as the real ones do
(recorded on the real firmware: tests/fixtures/real_missions/): ArduPilot returns ``_INT`` frames as their float
twins (6 → 3, 5 → 0, 11 → 10), non-positional commands in frame 0, NAV_LOITER_TIME's param3 (xtrack) 0 as 1 and
a waypoint's acceptance and pass radii (params 2-3) as 0; PX4 zeroes NAV_TAKEOFF's params 1-3 and
NAV_WAYPOINT's param3, answers a legacy MISSION_REQUEST for a positional item in frame 3 (float32 degrees), and
flags its own current item in ``current`` on download.

Only mission type 0 (the mission) is stored: fence and rally downloads report 0 items, uploads are refused with
MAV_MISSION_UNSUPPORTED.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.faults import Faults
from sitl.flavours import Flavour

log = logging.getLogger("sitl")

MAX_ITEMS = 700
"""Largest mission accepted (MAV_MISSION_NO_SPACE above)."""

_POSITIONAL_COMMANDS = frozenset({16, 17, 18, 19, 21, 22, 31, 82, 84, 85})
"""NAV commands whose x/y/z are a position; in the others they are params 5-7."""
_FLOAT_TWIN = {mavlink.MAV_FRAME_GLOBAL_INT: mavlink.MAV_FRAME_GLOBAL,
               mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
               mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT}
_GLOBAL_FRAMES = frozenset({
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
})


@dataclass(frozen=True)
class MissionItem:
    """One stored item, in MISSION_ITEM_INT terms (``x``/``y`` are degE7 in global frames, else param5/param6)."""

    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float

    @property
    def is_nav(self) -> bool:
        return self.command < mavlink.MAV_CMD_NAV_LAST

    @property
    def is_global(self) -> bool:
        return self.frame in _GLOBAL_FRAMES

    @property
    def is_positional(self) -> bool:
        return self.command in _POSITIONAL_COMMANDS

    @classmethod
    def from_message(cls, msg: mavlink.MAVLink_message) -> MissionItem:
        """From MISSION_ITEM_INT, or from the legacy float MISSION_ITEM (degrees scaled to degE7)."""
        x, y = msg.x, msg.y
        if msg.get_type() == "MISSION_ITEM":
            scale = 1e7 if msg.command in _POSITIONAL_COMMANDS and msg.frame in _GLOBAL_FRAMES else 1.0
            x, y = round(x * scale), round(y * scale)
        return cls(msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1, msg.param2, msg.param3,
                   msg.param4, int(x), int(y), float(msg.z))

    def stored(self, flavour: str) -> MissionItem:
        """The item as ``flavour`` keeps it (see the module docstring); ``current`` is not stored."""
        frame, p = self.frame, [self.param1, self.param2, self.param3, self.param4]
        if flavour == "ardupilot":
            frame = _FLOAT_TWIN.get(frame, frame) if self.is_positional else mavlink.MAV_FRAME_GLOBAL
            if self.command == mavlink.MAV_CMD_NAV_LOITER_TIME and p[2] == 0:
                p[2] = 1.0
            if self.command == mavlink.MAV_CMD_NAV_WAYPOINT:
                p[1] = p[2] = 0.0  # Copter keeps neither the acceptance nor the pass radius
        else:
            if self.command == mavlink.MAV_CMD_NAV_TAKEOFF:
                p[0] = p[1] = p[2] = 0.0
            elif self.command == mavlink.MAV_CMD_NAV_WAYPOINT:
                p[2] = 0.0
        return MissionItem(frame, self.command, 0, self.autocontinue, p[0], p[1], p[2], p[3], self.x, self.y, self.z)

    def to_message(self, mav: mavlink.MAVLink, seq: int, target: tuple[int, int], as_int: bool,
                   current: bool = False, flavour: str = "ardupilot") -> mavlink.MAVLink_message:
        flag = 1 if current else 0
        if as_int:
            return mav.mission_item_int_encode(target[0], target[1], seq, self.frame, self.command, flag,
                                               self.autocontinue, self.param1, self.param2, self.param3,
                                               self.param4, self.x, self.y, self.z, mavlink.MAV_MISSION_TYPE_MISSION)
        positional = self.is_positional and self.is_global
        scale = 1e-7 if positional else 1.0
        frame = self.frame
        if flavour == "px4" and positional:
            frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT  # PX4's legacy answer (seen on the real firmware)
        return mav.mission_item_encode(target[0], target[1], seq, frame, self.command, flag,
                                       self.autocontinue, self.param1, self.param2, self.param3, self.param4,
                                       self.x * scale, self.y * scale, self.z, mavlink.MAV_MISSION_TYPE_MISSION)


PLACEHOLDER = MissionItem(mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 0, 0, 0)


class MissionStore:
    """The vehicle's mission. On ArduPilot index 0 always exists and stands for home."""

    def __init__(self, home_item: bool) -> None:
        self.home_item = home_item
        self.items: list[MissionItem] = [PLACEHOLDER] if home_item else []
        self.version = 0
        """Incremented on every change (the autopilot's mission-change detector reads it)."""

    def __len__(self) -> int:
        return len(self.items)

    @property
    def first_index(self) -> int:
        return 1 if self.home_item else 0

    @property
    def has_mission(self) -> bool:
        return len(self.items) > self.first_index

    def truncate(self, count: int) -> None:
        count = max(count, self.first_index)
        if count < len(self.items):
            del self.items[count:]
            self.version += 1

    def write(self, seq: int, item: MissionItem) -> None:
        if self.home_item and seq == 0:
            return
        if seq < len(self.items):
            self.items[seq] = item
        else:
            self.items.append(item)
        self.version += 1

    def replace(self, items: list[MissionItem]) -> None:
        self.items = ([PLACEHOLDER] if self.home_item else []) + items[self.first_index:]
        self.version += 1

    def clear(self) -> None:
        self.replace([])


@dataclass
class _Upload:
    partner: tuple[int, int]
    next_seq: int
    last_seq: int
    buffer: list[MissionItem] | None
    """PX4 collects the items here; ``None`` when they are written live (ArduPilot)."""
    last_request_s: float
    last_item_s: float
    marked: list[bool] = field(default_factory=list)
    """PX4: which buffered items came flagged ``current``."""
    cut: bool = False
    """The link was cut in this upload (:meth:`~sitl.faults.Faults.cut_next_upload`): its later items are lost."""


class MissionServer:
    """Answers the mission protocol for one vehicle. ``send`` transmits a message; callbacks tell the autopilot."""

    def __init__(self, flavour: Flavour, store: MissionStore, mav: mavlink.MAVLink,
                 send: Callable[[mavlink.MAVLink_message], None], faults: Faults,
                 home_item: Callable[[], MissionItem], statustext: Callable[[int, str], None],
                 on_replaced: Callable[[int | None], None], may_clear: Callable[[], bool],
                 on_cleared: Callable[[], None], current: Callable[[], int] = lambda: -1) -> None:
        self.flavour = flavour
        self.store = store
        self._mav = mav
        self._send = send
        self._faults = faults
        self._home_item = home_item
        self._statustext = statustext
        self._on_replaced = on_replaced
        self._may_clear = may_clear
        self._on_cleared = on_cleared
        self._current = current
        self._upload: _Upload | None = None
        self.uploads_completed = 0

    @property
    def receiving(self) -> bool:
        return self._upload is not None

    def handle(self, msg: mavlink.MAVLink_message, t_s: float) -> None:
        kind = msg.get_type()
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = getattr(msg, "mission_type", 0)
        if kind in ("MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_WRITE_PARTIAL_LIST", "MISSION_REQUEST_LIST"):
            log.info("sitl: received %s", msg)
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._other_type(kind, partner, mission_type)
        elif kind == "MISSION_COUNT":
            self._begin_upload(partner, msg.count, t_s)
        elif kind == "MISSION_WRITE_PARTIAL_LIST":
            self._begin_partial(partner, msg.start_index, msg.end_index, t_s)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(partner, msg, t_s)
        elif kind == "MISSION_REQUEST_LIST":
            if self._faults.download_request_lost(t_s):
                return
            if self._upload is not None:
                self._ack(partner, mavlink.MAV_MISSION_DENIED)
            else:
                self._send(self._mav.mission_count_encode(partner[0], partner[1], len(self.store), 0))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._download_item(partner, msg.seq, as_int=kind == "MISSION_REQUEST_INT")
        elif kind == "MISSION_CLEAR_ALL":
            self._clear(partner)

    def update(self, t_s: float) -> None:
        """Re-request the awaited item, or give the upload up."""
        up = self._upload
        if up is None:
            return
        if t_s - up.last_item_s > self.flavour.upload_timeout_s:
            self._upload = None
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Mission upload timed out")
            if self.flavour.name != "px4":  # the real PX4 gives up silently (benchmarks/cut_upload_probe.py)
                self._ack(up.partner, mavlink.MAV_MISSION_OPERATION_CANCELLED)
        elif t_s - up.last_request_s >= self.flavour.retry_s:
            self._request(up, t_s)

    # -- upload ----------------------------------------------------------------------------------------------
    def _begin_upload(self, partner: tuple[int, int], count: int, t_s: float) -> None:
        if self._upload is not None and self._upload.partner != partner:
            self._ack(partner, mavlink.MAV_MISSION_DENIED)
            return
        self._upload = None
        if self._faults.take_reject_upload():
            log.info("sitl: fault: rejecting this upload")
            self._ack(partner, mavlink.MAV_MISSION_ERROR)
            return
        if count > MAX_ITEMS:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Only {MAX_ITEMS} items are supported")
            self._ack(partner, mavlink.MAV_MISSION_NO_SPACE)
            return
        if not self.flavour.atomic_upload:
            self.store.truncate(count)
        if count == 0:
            if self.flavour.atomic_upload:
                self.store.clear()
                self._on_replaced(None)
            self._complete(partner)
            return
        buffer: list[MissionItem] | None = [] if self.flavour.atomic_upload else None
        self._upload = _Upload(partner, 0, count - 1, buffer, t_s, t_s)
        self._request(self._upload, t_s)

    def _begin_partial(self, partner: tuple[int, int], start: int, end: int, t_s: float) -> None:
        if not self.flavour.partial_write:
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Partial mission write not supported")
            self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        n = len(self.store)
        if self._upload is not None or not (0 <= start <= end <= n):
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Flight plan update rejected")
            self._ack(partner, mavlink.MAV_MISSION_ERROR)
            return
        self._upload = _Upload(partner, start, end, None, t_s, t_s)
        self._request(self._upload, t_s)

    def _request(self, up: _Upload, t_s: float) -> None:
        up.last_request_s = t_s
        if self.flavour.request_int:
            msg = self._mav.mission_request_int_encode(up.partner[0], up.partner[1], up.next_seq, 0)
        else:
            msg = self._mav.mission_request_encode(up.partner[0], up.partner[1], up.next_seq, 0)
        self._send(msg)

    def _item(self, partner: tuple[int, int], msg: mavlink.MAVLink_message, t_s: float) -> None:
        up = self._upload
        if up is None:
            if self.flavour.name == "px4":
                self._statustext(mavlink.MAV_SEVERITY_WARNING, "IGN MISSION_ITEM: No transfer")
            return
        if partner != up.partner:
            self._ack(partner, mavlink.MAV_MISSION_DENIED)
            return
        if msg.seq != up.next_seq:
            if not self.flavour.recoverable_invalid_sequence and msg.seq == up.next_seq - 1:
                return  # PX4: a repeat of the item it already has
            self._ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            if not self.flavour.recoverable_invalid_sequence:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "WPM: Invalid sequence")
                self._upload = None
            return
        if up.cut or self._faults.take_upload_cut(msg.seq, t_s):
            up.cut = True  # lost with the link: the vehicle gives the upload up after its timeout
            return
        received = MissionItem.from_message(msg)
        item = received.stored(self.flavour.name)
        if up.buffer is not None:
            up.buffer.append(item)
            up.marked.append(bool(received.current))
        else:
            self.store.write(msg.seq, item)
        up.next_seq += 1
        up.last_item_s = t_s
        if up.next_seq > up.last_seq:
            self._upload = None
            if up.buffer is not None and up.buffer == self.store.items and not any(up.marked):
                self._complete(partner)  # PX4: the same mission (same CRC) is ignored, the vehicle flies on
                return
            if up.buffer is not None:
                self.store.replace(up.buffer)
                marked = next((i for i, it in enumerate(up.marked) if it), None)
                self._on_replaced(marked)
            self._complete(partner)
        else:
            self._request(up, t_s)

    def _complete(self, partner: tuple[int, int]) -> None:
        self.uploads_completed += 1
        if self._faults.take_lose_final_ack():
            log.info("sitl: fault: final MISSION_ACK swallowed")
            return
        self._ack(partner, mavlink.MAV_MISSION_ACCEPTED)

    # -- download, clear, other types -----------------------------------------------------------------------
    def _download_item(self, partner: tuple[int, int], seq: int, as_int: bool) -> None:
        if self._upload is not None:
            self._ack(partner, mavlink.MAV_MISSION_DENIED)
            return
        if not 0 <= seq < len(self.store):
            self._ack(partner, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        item = self._home_item() if (self.store.home_item and seq == 0) else self.store.items[seq]
        current = self.flavour.name == "px4" and seq == self._current()
        self._send(item.to_message(self._mav, seq, partner, as_int, current, self.flavour.name))

    def _clear(self, partner: tuple[int, int]) -> None:
        if self._upload is not None or not self._may_clear():
            self._ack(partner, mavlink.MAV_MISSION_ERROR)
            return
        self.store.clear()
        self._on_cleared()
        self._ack(partner, mavlink.MAV_MISSION_ACCEPTED)

    def _other_type(self, kind: str, partner: tuple[int, int], mission_type: int) -> None:
        if kind == "MISSION_REQUEST_LIST":
            self._send(self._mav.mission_count_encode(partner[0], partner[1], 0, mission_type))
        elif kind in ("MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_WRITE_PARTIAL_LIST"):
            self._ack(partner, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)

    def _ack(self, partner: tuple[int, int], result: int, mission_type: int = 0) -> None:
        self._send(self._mav.mission_ack_encode(partner[0], partner[1], result, mission_type))
