"""A scripted operator for dry runs and tests: a ground station that arms the vehicle and starts the mission.

The service itself never arms or takes off. In ``companion --sitl`` (and in the tests) this operator does what a
person with QGroundControl would do once the companion has uploaded its first mission: over its own MAVLink
connection, as a GCS (system 255, component 190), it arms and switches to AUTO —

- ArduPilot: GUIDED, arm (retried while the autopilot says "Need Position Estimate"), AUTO, then
  ``MAV_CMD_MISSION_START`` as QGroundControl does: armed in AUTO on the ground without RC throttle, the real
  ArduCopter sits at its NAV_TAKEOFF ("Mission: 1 Takeoff") until that command;
- PX4: AUTO.MISSION, arm (arming in AUTO.MISSION starts the mission).

Like a person it watches the vehicle's HEARTBEAT rather than trusting its own clicks: until the vehicle is armed
in AUTO it does the next step that is missing. So a command lost on a lossy link is sent again, and a vehicle
that disarmed itself on the ground (DISARM_DELAY / COM_DISARM_PRFLT) while a mode change was lost is armed again.

It can also take control back (``take_over``: LOITER / POSCTL, the pilot's switch) or hand over by
``MAV_CMD_USER_1``.
"""

from __future__ import annotations

import time
from typing import Any

from companion.link import Link
from companion.mav import (
    MAV_AUTOPILOT_INVALID,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_MISSION_START,
    MAV_CMD_USER_1,
    MAV_COMP_ID_AUTOPILOT1,
    MAV_COMP_ID_MISSIONPLANNER,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_STATE_ACTIVE,
    MAV_TYPE_GCS,
)
from companion.mission import CommandLong, Outcome
from companion.profiles import AutopilotProfile, profile_for


class Operator:
    """A GCS on its own link to the vehicle, driven step by step from the caller's loop."""

    def __init__(self, connection: str, speedup: float = 1.0) -> None:
        self.link = Link(connection, component_id=MAV_COMP_ID_MISSIONPLANNER, system_id=255)
        self.timeout_s = 0.5 / speedup
        """Resend an unanswered command after this long: half a simulated second (a vehicle sped up 10× would
        otherwise wait 5 simulated s per lost command, and ArduPilot disarms 10 s after arming on the ground)."""
        self.profile: AutopilotProfile | None = None
        self.target: tuple[int, int] | None = None
        self._plan: list[tuple[int, tuple[float, ...]]] = []
        self._command: CommandLong | None = None
        self._next_heartbeat_s = 0.0
        self._next_try_s = 0.0
        self._unanswered = 0
        self.max_unanswered = 10
        """Unanswered tries of one command (each already resent 5 times) before the operator gives it up."""
        self.log: list[str] = []
        self.armed: bool | None = None
        self.mode: str | None = None
        """The vehicle's state from its last HEARTBEAT."""
        self._heartbeat_s = 0.0
        self._settled_s = 0.0
        self._starting = False
        self._mission_started = False
        """ArduPilot: MISSION_START was accepted since the last start_mission()."""

    def step(self, timeout_s: float = 0.0) -> None:
        now = time.monotonic()
        for msg in self.link.poll(timeout_s):
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1:
                if self.profile is None:
                    self.profile = profile_for(int(msg.autopilot))
                    if self.profile is not None:
                        self.target = (msg.get_srcSystem(), MAV_COMP_ID_AUTOPILOT1)
                if self.profile is not None and msg.get_srcSystem() == (self.target or (0,))[0]:
                    self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                    self.mode = self.profile.mode_name(int(msg.custom_mode))
                    self._heartbeat_s = now
            if self._command is not None:
                self._command.handle(msg, now)
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + 1.0
            self.link.send(self.link.mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE))
        if self._command is not None:
            self._command.poll(now)
            if self._command.outcome is Outcome.RUNNING:
                return
            done = self._command
            command, ok, answered = done.command, done.outcome is Outcome.DONE, done.result is not None
            self._command = None
            self.log.append(f"command {command}: {'ok' if ok else 'refused' if answered else 'no answer'}")
            if command == MAV_CMD_MISSION_START and ok:
                self._mission_started = True
            # A person at a ground station presses again when the vehicle is not ready to arm yet, or when a
            # command went unanswered on a lossy link (a lost COMMAND_LONG or a lost ACK; both are idempotent).
            unanswered = not ok and not answered and self._unanswered < self.max_unanswered
            if unanswered or (not ok and answered and command == MAV_CMD_COMPONENT_ARM_DISARM):
                self._unanswered += int(unanswered)
                self._plan.insert(0, (command, done.params))
                self._next_try_s = now + 0.4 * self.timeout_s
                return
            self._unanswered = 0
            self._settled_s = now  # decide the next step on a HEARTBEAT sent after this command
        if self._starting and not self._plan and self._command is None and self._heartbeat_s > self._settled_s:
            self._plan_start()
        if self._plan and self.target is not None and now >= self._next_try_s:
            command, params = self._plan.pop(0)
            self._command = CommandLong(self.link.mav, self.link.send, self.target, command, params,
                                        self.timeout_s, 5)
            self._command.start(now)

    @property
    def busy(self) -> bool:
        return bool(self._plan) or self._command is not None or self._starting

    def _mode(self, mode: str) -> tuple[int, tuple[float, ...]]:
        assert self.profile is not None
        return (MAV_CMD_DO_SET_MODE, self.profile.mode_params(mode))

    def start_mission(self) -> None:
        """Arm and switch to AUTO, the flavour's way, until the vehicle's HEARTBEAT says it is armed in AUTO."""
        if self.profile is None:
            raise RuntimeError("operator: no autopilot heard yet")
        self._starting = True
        self._mission_started = False

    def _plan_start(self) -> None:
        assert self.profile is not None
        arm = (MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        ardupilot = self.profile.name == "ardupilot"
        if self.armed and self.mode == "AUTO" and (self._mission_started or not ardupilot):
            self._starting = False
            self.log.append("mission started")
        elif ardupilot and self.armed and self.mode == "AUTO":
            self._plan.append((MAV_CMD_MISSION_START, (0.0, 0.0)))
        elif ardupilot:
            self._plan.append(self._mode("AUTO") if self.armed else
                              arm if self.mode == "GUIDED" else self._mode("GUIDED"))
        else:
            self._plan.append(arm if self.mode == "AUTO" else self._mode("AUTO"))

    def take_over(self, mode: str = "LOITER") -> None:
        """The pilot's mode switch: LOITER (ArduPilot LOITER, PX4 AUTO.LOITER, QGroundControl's "Hold"; PX4
        refuses POSCTL without a manual control source, as the real SIH vehicle here has none)."""
        if self.profile is None:
            raise RuntimeError("operator: no autopilot heard yet")
        self._plan.append(self._mode(mode))

    def land(self) -> None:
        """Bring the vehicle home: RTL (ArduPilot RTL, PX4 AUTO.RTL)."""
        if self.profile is None:
            raise RuntimeError("operator: no autopilot heard yet")
        self._plan.append(self._mode("RTL"))

    def resume_auto(self) -> None:
        self._plan.append(self._mode("AUTO"))

    def hand_over_by_command(self, companion: tuple[int, int]) -> None:
        """``MAV_CMD_USER_1`` (param1 = 1) to the companion."""
        self.link.send(self.link.mav.command_long_encode(*companion, MAV_CMD_USER_1, 0, 1, 0, 0, 0, 0, 0, 0))

    def close(self) -> None:
        self.link.close()


def wait_for(condition: Any, step: Any, timeout_s: float) -> bool:
    """Call ``step()`` until ``condition()`` holds or ``timeout_s`` (wall) passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        step()
    return bool(condition())
