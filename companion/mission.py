"""The mission protocol, client side: upload and download state machines, and COMMAND_LONG with its ACK.

Each transfer is a small state machine driven by the service's loop: :meth:`start` sends the opening message,
:meth:`handle` takes every message from the vehicle, :meth:`poll` resends after ``timeout_s`` of silence; after
``retries`` resends (or whole-transfer restarts) it fails. The service never runs two transfers at once (the
vehicle's mission protocol has one state per link). All items go as ``MISSION_ITEM_INT``, mission type 0.

Upload (``MISSION_COUNT`` or ``MISSION_WRITE_PARTIAL_LIST`` first): the vehicle asks for items with
``MISSION_REQUEST_INT`` or the legacy ``MISSION_REQUEST`` (ArduPilot); either is answered, re-requests too.
``MISSION_ACK``:

- ``ACCEPTED`` after the last item → done;
- ``INVALID_SEQUENCE`` → recoverable (ArduPilot sends it for an item out of order): keep answering requests;
- any other error → the vehicle rejected the transfer: start it again (counts as a retry).

Burst (``burst=True``, ArduPilot): right after the opening message every item goes out in order, unrequested;
the vehicle takes items that arrive in the sequence it expects, so the whole transfer lands within one pass of
its receive loop, and ArduCopter's mission change detector (which restarts the current waypoint after *every*
write seen in AUTO, even an identical one: measured on the real firmware) fires once per upload instead of once
per item. The vehicle's requests for items already in flight are not answered again within ``timeout_s / 2``;
a request after that (an item was lost) is served, and the transfer goes on item by item as usual. No ACK
within ``timeout_s`` of a burst: the opening is sent again and the transfer goes on item by item (a burst on a
lossy link loses one of its many items more often than not).

When the final ACK does not come, the upload may still have worked (the ACK was lost): the machine downloads
the mission and compares; equal means done (``verified_by_download``), different means upload again.

Download: ``MISSION_REQUEST_LIST`` → ``MISSION_COUNT`` → ``MISSION_REQUEST_INT`` for each item in turn →
``MISSION_ITEM_INT`` → ``MISSION_ACK(ACCEPTED)``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from companion.geo import MissionItem
from companion.mav import (
    MAV_MISSION_ACCEPTED,
    MAV_MISSION_DENIED,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_OPERATION_CANCELLED,
    MAV_MISSION_TYPE_MISSION,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_IN_PROGRESS,
)

Send = Callable[[Any], bool]


class Outcome(enum.Enum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"


@dataclass
class TransferStats:
    resends: int = 0
    """Messages sent again after a timeout."""
    restarts: int = 0
    """Whole transfers started again (rejected upload, failed verification)."""
    items_sent: int = 0
    verified_by_download: bool = False
    started_s: float = 0.0
    finished_s: float = 0.0
    error: str | None = None
    cancelled: bool = False
    """Ended by this side (:meth:`_Transfer.cancel`), not by the vehicle or a timeout."""
    burst_fell_back: bool = False
    """A burst got no ACK and the transfer went on item by item."""

    @property
    def retries(self) -> int:
        return self.resends + self.restarts


def _item_from_msg(msg: Any) -> MissionItem:
    """A MISSION_ITEM_INT, or a legacy float MISSION_ITEM (PX4 answers a MISSION_REQUEST with one): its lat/lon
    are float32 degrees for positional commands, else params 5-6 as floats."""
    params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    if msg.get_type() == "MISSION_ITEM":
        probe = MissionItem(int(msg.command))
        scale = 1e7 if probe.positional else 1.0
        return MissionItem(int(msg.command), int(msg.frame), *params, round(msg.x * scale), round(msg.y * scale),
                           float(msg.z), int(msg.autocontinue), float_position=probe.positional)
    return MissionItem(int(msg.command), int(msg.frame), *params, int(msg.x), int(msg.y), float(msg.z),
                       int(msg.autocontinue))


class _Transfer:
    def __init__(self, mav: Any, send: Send, target: tuple[int, int], timeout_s: float, retries: int) -> None:
        self.mav = mav
        self.send = send
        self.target = target
        self.timeout_s = timeout_s
        self.retries = retries
        self.outcome = Outcome.RUNNING
        self.stats = TransferStats()
        self._deadline_s = 0.0
        self._tries_left = retries

    def _from_target(self, msg: Any) -> bool:
        return bool(msg.get_srcSystem() == self.target[0] and msg.get_srcComponent() == self.target[1]
                    and getattr(msg, "mission_type", MAV_MISSION_TYPE_MISSION) == MAV_MISSION_TYPE_MISSION)

    def _arm_timer(self, now_s: float) -> None:
        self._deadline_s = now_s + self.timeout_s

    def expire(self) -> None:
        """Treat what is awaited as lost now: the next :meth:`poll` acts as on a timeout (e.g. the connection was
        reopened, so what was in flight on the old one will not be answered)."""
        self._deadline_s = 0.0

    def _finish(self, outcome: Outcome, now_s: float, error: str | None = None) -> None:
        self.outcome = outcome
        self.stats.finished_s = now_s
        self.stats.error = error

    def cancel(self, now_s: float, why: str) -> None:
        """End a running transfer from this side: MISSION_ACK with MAV_MISSION_OPERATION_CANCELLED tells the
        vehicle (the mission protocol lets either side cancel), and nothing more is sent for it."""
        if self.outcome is not Outcome.RUNNING:
            return
        self.send(self.mav.mission_ack_encode(*self.target, MAV_MISSION_OPERATION_CANCELLED,
                                              MAV_MISSION_TYPE_MISSION))
        self.stats.cancelled = True
        self._finish(Outcome.FAILED, now_s, f"cancelled: {why}")

    def _use_retry(self, now_s: float, what: str) -> bool:
        if self._tries_left <= 0:
            self._finish(Outcome.FAILED, now_s, f"{what}: no answer after {self.retries} retries")
            return False
        self._tries_left -= 1
        return True


class MissionDownload(_Transfer):
    """Read the vehicle's mission."""

    def __init__(self, mav: Any, send: Send, target: tuple[int, int], timeout_s: float = 1.5,
                 retries: int = 5) -> None:
        super().__init__(mav, send, target, timeout_s, retries)
        self.count: int | None = None
        self.items: list[MissionItem] = []

    def start(self, now_s: float) -> None:
        self.stats.started_s = now_s
        self._request_list(now_s)

    def _request_list(self, now_s: float) -> None:
        self.send(self.mav.mission_request_list_encode(*self.target, MAV_MISSION_TYPE_MISSION))
        self._arm_timer(now_s)

    def _request_item(self, now_s: float) -> None:
        self.send(self.mav.mission_request_int_encode(*self.target, len(self.items), MAV_MISSION_TYPE_MISSION))
        self._arm_timer(now_s)

    def handle(self, msg: Any, now_s: float) -> None:
        if self.outcome is not Outcome.RUNNING or not self._from_target(msg):
            return
        kind = msg.get_type()
        if kind == "MISSION_COUNT" and self.count is None:
            self.count = int(msg.count)
            self._tries_left = self.retries
            self._next(now_s)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.count is not None:
            if int(msg.seq) != len(self.items):
                return  # a duplicate or an answer to an old request
            self.items.append(_item_from_msg(msg))
            self._tries_left = self.retries
            self._next(now_s)
        elif kind == "MISSION_ACK" and int(msg.type) != MAV_MISSION_ACCEPTED:
            self._finish(Outcome.FAILED, now_s, f"download refused (MISSION_ACK type {int(msg.type)})")

    def _next(self, now_s: float) -> None:
        assert self.count is not None
        if len(self.items) < self.count:
            self._request_item(now_s)
            return
        self.send(self.mav.mission_ack_encode(*self.target, MAV_MISSION_ACCEPTED, MAV_MISSION_TYPE_MISSION))
        self._finish(Outcome.DONE, now_s)

    def poll(self, now_s: float) -> None:
        if self.outcome is not Outcome.RUNNING or now_s < self._deadline_s:
            return
        if not self._use_retry(now_s, "download"):
            return
        self.stats.resends += 1
        if self.count is None:
            self._request_list(now_s)
        else:
            self._request_item(now_s)


class MissionRangeRead(_Transfer):
    """Read items ``first..last`` with MISSION_REQUEST_INT alone, no MISSION_REQUEST_LIST first.

    ArduPilot answers such a request whenever it is not receiving an upload, and answers MISSION_ACK DENIED while
    it is (``MissionItemProtocol::handle_mission_request_int``): so this reads back what a partial write left, and
    tells "still receiving" (``denied``) from "done" without a download of the whole mission.
    """

    def __init__(self, mav: Any, send: Send, target: tuple[int, int], first: int, last: int,
                 timeout_s: float = 1.5, retries: int = 5) -> None:
        super().__init__(mav, send, target, timeout_s, retries)
        self.first, self.last = first, last
        self.items: list[MissionItem] = []
        self.denied = False

    def start(self, now_s: float) -> None:
        self.stats.started_s = now_s
        self._request(now_s)

    def _request(self, now_s: float) -> None:
        seq = self.first + len(self.items)
        self.send(self.mav.mission_request_int_encode(*self.target, seq, MAV_MISSION_TYPE_MISSION))
        self._arm_timer(now_s)

    def handle(self, msg: Any, now_s: float) -> None:
        if self.outcome is not Outcome.RUNNING or not self._from_target(msg):
            return
        kind = msg.get_type()
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and int(msg.seq) == self.first + len(self.items):
            self.items.append(_item_from_msg(msg))
            self._tries_left = self.retries
            if self.first + len(self.items) > self.last:
                self._finish(Outcome.DONE, now_s)
            else:
                self._request(now_s)
        elif kind == "MISSION_ACK" and int(msg.type) == MAV_MISSION_DENIED:
            self.denied = True
            self._finish(Outcome.FAILED, now_s, "the vehicle is still receiving")
        elif kind == "MISSION_ACK" and int(msg.type) != MAV_MISSION_ACCEPTED:
            self._finish(Outcome.FAILED, now_s, f"read refused (MISSION_ACK type {int(msg.type)})")

    def poll(self, now_s: float) -> None:
        if self.outcome is not Outcome.RUNNING or now_s < self._deadline_s:
            return
        if self._use_retry(now_s, "range read"):
            self.stats.resends += 1
            self._request(now_s)


@dataclass
class _UploadPhase:
    requested: set[int] = field(default_factory=set)
    last_sent: int | None = None
    all_sent: bool = False
    opened: int = 0
    """How many times the opening message went out in this attempt."""
    refused_s: float | None = None
    """When an error ACK came while an earlier opening of this attempt may still be running on the vehicle."""


class MissionUpload(_Transfer):
    """Write ``items`` (the whole mission, or the range ``partial``) and make sure the vehicle has them.

    ``current``: PX4 atomic retarget, the item sent with ``current = 1`` (``None``: no item flagged).
    """

    def __init__(self, mav: Any, send: Send, target: tuple[int, int], items: list[MissionItem],
                 partial: tuple[int, int] | None = None, current: int | None = None, timeout_s: float = 1.5,
                 retries: int = 5, compare: Callable[[list[MissionItem]], bool] | None = None,
                 burst: bool = False, send_many: Callable[[list[Any]], bool] | None = None) -> None:
        super().__init__(mav, send, target, timeout_s, retries)
        self.items = items
        self.partial = partial
        self.current = current
        self.burst = burst
        self._send_many = send_many
        self._sent_s: dict[int, float] = {}
        self._compare = compare if compare is not None else (
            lambda got: len(got) == len(items) and all(a.same_as(b) for a, b in zip(got, items, strict=True)))
        self._phase = _UploadPhase()
        self._verify: MissionDownload | MissionRangeRead | None = None

    @property
    def _range(self) -> tuple[int, int]:
        return self.partial if self.partial is not None else (0, len(self.items) - 1)

    def start(self, now_s: float) -> None:
        self.stats.started_s = now_s
        self._open(now_s)

    def _open(self, now_s: float, again: bool = False) -> None:
        opened = self._phase.opened + 1 if again else 1
        self._phase = _UploadPhase() if not again else self._phase
        self._phase.opened = opened
        if self.partial is None:
            self.send(self.mav.mission_count_encode(*self.target, len(self.items), MAV_MISSION_TYPE_MISSION))
        else:
            self.send(self.mav.mission_write_partial_list_encode(*self.target, self.partial[0], self.partial[1],
                                                                 MAV_MISSION_TYPE_MISSION))
        self._arm_timer(now_s)
        if self.burst:
            msgs = [self._item_msg(seq, now_s) for seq in range(self._range[0], self._range[1] + 1)]
            if self._send_many is not None:
                self._send_many(msgs)
            else:
                for msg in msgs:
                    self.send(msg)

    def _send_item(self, seq: int, now_s: float) -> None:
        self.send(self._item_msg(seq, now_s))

    def _item_msg(self, seq: int, now_s: float) -> Any:
        """Item ``seq`` as a MISSION_ITEM_INT, counted as sent."""
        it = self.items[seq]
        msg = self.mav.mission_item_int_encode(
            *self.target, seq, it.frame, it.command, 1 if seq == self.current else 0, it.autocontinue,
            it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, MAV_MISSION_TYPE_MISSION)
        self.stats.items_sent += 1
        self._sent_s[seq] = now_s
        self._phase.last_sent = seq
        self._phase.requested.add(seq)
        self._phase.all_sent = self._phase.requested >= set(range(self._range[0], self._range[1] + 1))
        self._arm_timer(now_s)
        return msg

    def handle(self, msg: Any, now_s: float) -> None:
        if self.outcome is not Outcome.RUNNING:
            return
        kind = msg.get_type()
        if self._verify is not None:
            if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and self._from_target(msg) \
                    and self._range[0] <= int(msg.seq) <= self._range[1]:
                # The vehicle is still receiving (the last item was lost, not the final ACK): serve it.
                self._verify = None
            else:
                self._verify.handle(msg, now_s)
                self._check_verify(now_s)
                return
        if not self._from_target(msg):
            return
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = int(msg.seq)
            lo, hi = self._range
            if lo <= seq <= hi:
                self._tries_left = self.retries
                self._phase.refused_s = None
                if self.burst and now_s - self._sent_s.get(seq, -math.inf) < self.timeout_s / 2:
                    self._arm_timer(now_s)  # asked for while it is on its way: not twice
                    return
                self._send_item(seq, now_s)
        elif kind == "MISSION_ACK":
            result = int(msg.type)
            if result == MAV_MISSION_ACCEPTED:
                if self._phase.all_sent:
                    self._finish(Outcome.DONE, now_s)
            elif result == MAV_MISSION_INVALID_SEQUENCE:
                self._arm_timer(now_s)  # recoverable: the vehicle asks again for what it needs
            elif self._phase.opened > 1 or self._phase.requested:
                # The vehicle may be refusing the resent opening because it is still in the transfer the first
                # one started (ArduPilot refuses a partial write then): keep serving its requests for a while.
                self._phase.refused_s = now_s
                self._arm_timer(now_s)
            else:
                self._restart(now_s, f"upload rejected (MISSION_ACK type {result})")

    def _restart(self, now_s: float, why: str) -> None:
        if not self._use_retry(now_s, why):
            self.stats.error = why
            return
        self.stats.restarts += 1
        self._verify = None
        self._open(now_s)

    def _check_verify(self, now_s: float) -> None:
        assert self._verify is not None
        if self._verify.outcome is Outcome.RUNNING:
            return
        check = self._verify
        self._verify = None
        if isinstance(check, MissionRangeRead):
            if check.denied and self._phase.last_sent is not None:
                self._send_item(self._phase.last_sent, now_s)  # still receiving: the last item was lost
                return
            lo, hi = self._range
            if check.outcome is Outcome.DONE and all(a.same_as(b) for a, b in
                                                     zip(check.items, self.items[lo:hi + 1], strict=True)):
                self.stats.verified_by_download = True
                self._finish(Outcome.DONE, now_s)
            else:
                self._restart(now_s, "upload not confirmed and the items read back differ")
            return
        got = check.items if check.outcome is Outcome.DONE else None
        if got is not None and self._compare(got):
            self.stats.verified_by_download = True
            self._finish(Outcome.DONE, now_s)
        else:
            self._restart(now_s, "upload not confirmed and the downloaded mission differs")

    def expire(self) -> None:
        super().expire()
        if self._verify is not None:
            self._verify.expire()

    def poll(self, now_s: float) -> None:
        if self.outcome is not Outcome.RUNNING:
            return
        if self._verify is not None:
            self._verify.poll(now_s)
            self._check_verify(now_s)
            return
        if now_s < self._deadline_s:
            return
        if self._phase.refused_s is not None:
            self._restart(now_s, "upload refused by the vehicle")
            return
        if self.burst and self._phase.all_sent:
            # A burst that got no ACK: an item of it may have been lost (the vehicle then waits for it and turns
            # the later ones away) or only the ACK. Open the transfer again and go item by item, as requested.
            if not self._use_retry(now_s, "upload"):
                return
            self.stats.resends += 1
            self.burst = False
            self.stats.burst_fell_back = True
            self._phase = _UploadPhase(opened=self._phase.opened)  # nothing counts as sent any more
            self._open(now_s, again=True)
            return
        if self._phase.all_sent:
            # Every item went out but no ACK came: it may have been lost. Ask the vehicle what it has: the range
            # written, for a partial write (ArduPilot; see MissionRangeRead), else the whole mission.
            if self.partial is not None:
                self._verify = MissionRangeRead(self.mav, self.send, self.target, *self.partial, self.timeout_s,
                                                self.retries)
            else:
                self._verify = MissionDownload(self.mav, self.send, self.target, self.timeout_s, self.retries)
            self._verify.start(now_s)
            return
        if not self._use_retry(now_s, "upload"):
            return
        self.stats.resends += 1
        if self._phase.last_sent is None:
            self._open(now_s, again=True)
        else:
            self._send_item(self._phase.last_sent, now_s)


class CommandLong:
    """One ``COMMAND_LONG``, resent until its ``COMMAND_ACK`` (IN_PROGRESS waits for the final result)."""

    def __init__(self, mav: Any, send: Send, target: tuple[int, int], command: int,
                 params: tuple[float, ...] = (), timeout_s: float = 1.5, retries: int = 3) -> None:
        self.mav = mav
        self.send = send
        self.target = target
        self.command = command
        self.params = tuple(params) + (0.0,) * (7 - len(params))
        self.timeout_s = timeout_s
        self.retries = retries
        self.outcome = Outcome.RUNNING
        self.result: int | None = None
        self.sends = 0
        self.cancelled = False
        self._deadline_s = 0.0

    def start(self, now_s: float) -> None:
        self._send(now_s)

    def expire(self) -> None:
        """Treat the send in flight as lost: the next :meth:`poll` resends (if a retry is left)."""
        self._deadline_s = 0.0

    def cancel(self) -> None:
        """Stop: nothing more is sent for this command (its outcome is FAILED, its result stays unknown)."""
        if self.outcome is Outcome.RUNNING:
            self.outcome = Outcome.FAILED
            self.cancelled = True

    def _send(self, now_s: float) -> None:
        self.send(self.mav.command_long_encode(*self.target, self.command, min(self.sends, 255), *self.params))
        self.sends += 1
        self._deadline_s = now_s + self.timeout_s

    def handle(self, msg: Any, now_s: float) -> None:
        if self.outcome is not Outcome.RUNNING or msg.get_type() != "COMMAND_ACK" or msg.command != self.command:
            return
        if msg.get_srcSystem() != self.target[0]:
            return
        # An ACK for another sender of the same command (a GCS's mode change on a shared link) is not ours;
        # MAVLink 1 ACKs have no target and count as broadcast.
        if getattr(msg, "target_system", 0) not in (0, self.mav.srcSystem) or \
                getattr(msg, "target_component", 0) not in (0, self.mav.srcComponent):
            return
        self.result = int(msg.result)
        if self.result == MAV_RESULT_IN_PROGRESS:
            self._deadline_s = now_s + self.timeout_s
            return
        self.outcome = Outcome.DONE if self.result == MAV_RESULT_ACCEPTED else Outcome.FAILED

    def poll(self, now_s: float) -> None:
        if self.outcome is not Outcome.RUNNING or now_s < self._deadline_s:
            return
        if self.sends > self.retries:
            self.outcome = Outcome.FAILED
            return
        self._send(now_s)
