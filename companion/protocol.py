"""The protocol runner: the one place that talks the mission and command protocols with the vehicle.

It owns the mission transfer in progress (one at a time: an upload or a download) and the queue of
``COMMAND_LONG`` s, sent one after the other, each resent until its ``COMMAND_ACK`` (:mod:`companion.mission`).
:meth:`ProtocolRunner.cancel_all` ends all of it; the service calls it on every takeover, failsafe, link loss and
end, so that nothing the companion asked for before can reach the vehicle afterwards. Commands that steer the
vehicle (:data:`STEERING`) pass the safety gate *at every send* (first send and every resend), not only when they
were queued: the gate is asked through ``steering_refused``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

from companion.config import LinkConfig
from companion.geo import MissionItem
from companion.link import Link
from companion.mav import (
    MAV_CMD_DO_SET_MISSION_CURRENT,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_HOME_POSITION,
    MSG_MISSION_CURRENT,
    MSG_SYSTEM_TIME,
)
from companion.mission import CommandLong, MissionDownload, MissionUpload, Outcome

STEERING = frozenset({MAV_CMD_DO_SET_MODE, MAV_CMD_DO_SET_MISSION_CURRENT})
"""Commands that steer the vehicle: sent only while the safety gate is open, checked at every send."""
RATES_HZ: dict[int, float | None] = {MSG_GLOBAL_POSITION_INT: None, MSG_MISSION_CURRENT: 1.0,
                                     MSG_HOME_POSITION: 1.0, MSG_EXTENDED_SYS_STATE: 1.0, MSG_SYSTEM_TIME: 1.0}
"""Message rates requested after every (re)connection (rates are not persistent); ``None``: the configured
``link.position_rate_hz``."""

Done = Callable[[CommandLong], None]


class ProtocolRunner:
    """Mission transfers and the command queue on one link, to one vehicle."""

    def __init__(self, link: Link, config: LinkConfig, target: Callable[[], tuple[int, int]],
                 clock: Callable[[], float], event: Callable[..., None],
                 steering_refused: Callable[[CommandLong], str | None]) -> None:
        self.link = link
        self.config = config
        self._target = target
        self._clock = clock
        self._event = event
        self._steering_refused = steering_refused
        self._transfer: MissionUpload | MissionDownload | None = None
        self._transfer_done: Callable[[Any], None] | None = None
        self._commands: deque[tuple[CommandLong, Done | None]] = deque()
        self._command: tuple[CommandLong, Done | None] | None = None
        self._opens = link.opens

    # --- what is going on ---------------------------------------------------------------------------------------
    @property
    def transfer(self) -> MissionUpload | MissionDownload | None:
        """The mission transfer in progress, if any."""
        return self._transfer

    @property
    def command(self) -> CommandLong | None:
        """The command in flight, if any."""
        return None if self._command is None else self._command[0]

    @property
    def queued_commands(self) -> list[int]:
        """The commands waiting behind the one in flight."""
        return [c.command for c, _ in self._commands]

    # --- starting things ----------------------------------------------------------------------------------------
    def start_transfer(self, transfer: MissionUpload | MissionDownload, done: Callable[[Any], None]) -> None:
        """Start ``transfer``; ``done(transfer)`` is called once it has an outcome (or is cancelled)."""
        assert self._transfer is None, "one mission transfer at a time"
        self._transfer, self._transfer_done = transfer, done
        transfer.start(self._clock())

    def download(self, done: Callable[[list[MissionItem] | None], None]) -> None:
        """Download the vehicle's mission; ``done(items)``, ``None`` when it failed."""
        d = MissionDownload(self.link.mav, self.link.send, self._target(), self.config.mission_timeout_s,
                            self.config.mission_retries)
        self.start_transfer(d, lambda t: done(t.items if t.outcome is Outcome.DONE else None))

    def queue_command(self, command: int, params: tuple[float, ...], done: Done | None = None) -> None:
        """Queue a ``COMMAND_LONG``; ``done(command)`` once it is acknowledged, refused or given up."""
        c = CommandLong(self.link.mav, self.link.send, self._target(), command, params,
                        self.config.command_timeout_s, self.config.command_retries)
        self._commands.append((c, done))

    def request_rates(self, camera_messages: tuple[int, ...]) -> None:
        """Ask for every stream the companion needs (after each (re)connection: rates are not persistent), and
        for HOME_POSITION once. An unanswered request is asked again (a lossy link: the position stream might
        never start); a refusal is an answer and is not repeated."""
        def until_answered(c: CommandLong) -> None:
            if c.result is None:
                self.queue_command(c.command, c.params, until_answered)

        for msg_id, hz in RATES_HZ.items():
            rate = self.config.position_rate_hz if hz is None else hz
            self.queue_command(MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / rate), until_answered)
        for msg_id in camera_messages:  # events: 0 = at the autopilot's default (on capture)
            self.queue_command(MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 0.0), until_answered)
        self.queue_command(MAV_CMD_REQUEST_MESSAGE, (float(MSG_HOME_POSITION),), until_answered)

    # --- the loop -----------------------------------------------------------------------------------------------
    def handle(self, msg: Any, now: float) -> None:
        """Give one received message to the transfer and the command in flight."""
        if self._transfer is not None:
            self._transfer.handle(msg, now)
        if self._command is not None:
            self._command[0].handle(msg, now)

    def poll(self, now: float) -> None:
        """Timeouts and resends; finished work reports to its ``done``; the next command starts."""
        if self.link.opens != self._opens and self.link.is_open:
            # The connection was reopened (a TCP cut shorter than the heartbeat timeout): what was in flight on the
            # old one is gone, so resend now rather than after a timeout (at 1.5 s that doubled a short cut).
            self._opens = self.link.opens
            if self._transfer is not None:
                self._transfer.expire()
            if self._command is not None:
                self._command[0].expire()
        if self._transfer is not None:
            self._transfer.poll(now)
            if self._transfer.outcome is not Outcome.RUNNING:
                self._finish_transfer()
        if self._command is not None and self._command[0].outcome is Outcome.RUNNING:
            closed = self._steering_refused(self._command[0])
            if closed is not None:
                self.cancel_commands(closed)
        if self._command is not None:
            self._command[0].poll(now)
            if self._command[0].outcome is not Outcome.RUNNING:
                c, done = self._command
                self._command = None
                self._event("command", command=c.command, params=list(c.params), result=c.result,
                            ok=c.outcome is Outcome.DONE, sends=c.sends)
                if done is not None:
                    done(c)
        if self._command is None and self._commands and self.link.is_open:
            self._command = self._commands.popleft()
            closed = self._steering_refused(self._command[0])
            if closed is not None:
                self.cancel_commands(closed)
                return
            self._command[0].start(now)

    def _finish_transfer(self) -> None:
        transfer, done = self._transfer, self._transfer_done
        self._transfer = self._transfer_done = None
        assert transfer is not None and done is not None
        done(transfer)

    # --- stopping things ----------------------------------------------------------------------------------------
    def cancel_commands(self, reason: str) -> None:
        """Drop every queued command and stop the one in flight (logged as ``commands_cancelled``)."""
        dropped = [c.command for c, _ in self._commands]
        self._commands.clear()
        if self._command is not None:
            c, _ = self._command
            if c.outcome is Outcome.RUNNING:
                c.cancel()
                dropped.insert(0, c.command)
            self._command = None
        if dropped:
            self._event("commands_cancelled", commands=dropped, reason=reason)

    def cancel_transfer(self, reason: str, report: bool = True) -> None:
        """End the transfer in progress. An upload stops before its next item (the vehicle keeps the mission
        as far as it got; MISSION_ACK CANCELLED tells it so) and, with ``report``, its ``done`` sees the
        cancelled outcome; a download is dropped. Without ``report`` (the link is gone) nothing is called."""
        t = self._transfer
        if t is None:
            return
        if report and isinstance(t, MissionUpload) and t.outcome is Outcome.RUNNING:
            t.cancel(self._clock(), reason)
            self._finish_transfer()
            return
        self._transfer = self._transfer_done = None

    def cancel_all(self, reason: str, report: bool = True) -> None:
        """Nothing the companion queued or started goes out any more: the transfer and every command."""
        self.cancel_transfer(reason, report)
        self.cancel_commands(reason)
