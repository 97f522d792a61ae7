"""A field test on the bench: ``companion run`` against a vehicle, with a ground-station operator beside it.

This is what the conformance suite (tests/conformance/) and ``benchmarks/real_autopilot.py`` do to a vehicle, the
built-in SITL or a real autopilot's SITL alike: write a config (the example config's defaults, the vehicle's
connection, the map placed at the vehicle's home, simulated sensing), start ``companion run --config C
--until-done`` as its own process, and on a second connection act as the person at QGroundControl: start the
mission once the companion has uploaded it, optionally take over with a mode switch, then read the outcome from
the companion's mission log and ``.tlog``. Starting and stopping the vehicle is the caller's job.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from companion.mav import MAV_COMP_ID_AUTOPILOT1, MAV_COMP_ID_ONBOARD_COMPUTER, MAV_MODE_FLAG_SAFETY_ARMED
from companion.missionlog import LogError, read_log
from companion.operator import Operator

EXAMPLE_CONFIG = Path(__file__).resolve().parent.parent / "systemd" / "companion.example.yaml"
_SENT_AFTER_TAKEOVER = ("MISSION_COUNT", "MISSION_WRITE_PARTIAL_LIST", "MISSION_ITEM_INT", "MISSION_ITEM",
                        "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "COMMAND_LONG", "COMMAND_INT",
                        "SET_POSITION_TARGET_GLOBAL_INT", "SET_POSITION_TARGET_LOCAL_NED")
"""What a passive companion must never send: mission writes and commands."""


@dataclass
class FieldTest:
    """One mission: its config, the companion's process, the operator, and what came of it."""

    connection: str
    """The companion's connection to the vehicle."""
    operator_connection: str
    """The operator's (a ground station's) connection to the vehicle."""
    work_dir: Path
    home: tuple[float, float]
    """The vehicle's home (lat, lon): the map is placed with its start cell there."""
    seed: int = 0
    overrides: dict[str, Any] = field(default_factory=dict)
    config_path: Path = field(init=False)
    state_dir: Path = field(init=False)

    def __post_init__(self) -> None:
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.state_dir = self.work_dir / "state"
        self.config_path = self.work_dir / "companion.yaml"
        self.config_path.write_text(yaml.safe_dump(self.config()))

    def config(self) -> dict[str, Any]:
        """The example config's defaults with the vehicle, the map at its home, simulated sensing, and the status page
        on any free loopback port."""
        from mapping import GeoFrame

        config = yaml.safe_load(EXAMPLE_CONFIG.read_text())
        area = config["area"]
        # The start cell (the benchmark's south-west start) sits 2 m north-east of the map's corner.
        lat, lon = GeoFrame(*self.home).to_geodetic(-2.0, -2.0)
        area.update(origin_lat_deg=lat, origin_lon_deg=lon)
        config["link"].update(connection=self.connection)
        config["sensing"].update(source="simulated", field_seed=self.seed, noise_seed=self.seed + 1,
                                 frames_dir=None)
        config["planner"].update(seed=self.seed)
        config["log"].update(state_dir=str(self.state_dir), fsync=False)
        # Any free loopback port: the example's fixed one would clash with a second field test (or a companion)
        # running beside this one.
        config.setdefault("status", {})["listen"] = "127.0.0.1:0"
        for section, values in self.overrides.items():
            config.setdefault(section, {}).update(values)
        return config

    # ------------------------------------------------------------------------------------------------------
    def fly(self, *, timeout_s: float, take_over_after_images: int | None = None,
            during: Callable[[Any], None] | None = None, kill_after_images: int | None = None,
            dead_s: float = 0.0) -> FieldTestResult:
        """Run the mission: the companion until it exits (``--until-done``) or, after a takeover, until it has
        gone passive; the operator starts the mission once the first upload landed. ``during(log)`` is called
        with the mission log as read every 0.2 s (a test freezes the vehicle there). ``kill_after_images``: once
        that many images are fused the companion is killed (SIGKILL, as a crash or a power cut would) and
        started again ``dead_s`` wall seconds later with the same config; the vehicle flies on meanwhile
        (:attr:`FieldTestResult.killed_at` says when)."""
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        stderr = open(self.work_dir / "companion.stderr", "w")  # noqa: SIM115 - closed below
        command = [sys.executable, "-m", "companion.cli", "run", "--config", str(self.config_path), "--until-done"]
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, env=env)
        killed_at: float | None = None
        operator = Operator(self.operator_connection)
        started = took_over = False
        took_over_at: float | None = None
        deadline = time.monotonic() + timeout_s
        next_look = 0.0
        try:
            while proc.poll() is None and time.monotonic() < deadline:
                operator.step(0.01)
                if time.monotonic() < next_look:
                    continue
                next_look = time.monotonic() + 0.2
                log = self._log()
                if log is None:
                    continue
                if not started and operator.profile is not None and any(r["ok"] for r in log.of_kind("upload")):
                    operator.start_mission()
                    started = True
                if during is not None:
                    during(log)
                images = len(log.of_kind("measurement"))
                if kill_after_images is not None and killed_at is None and images >= kill_after_images:
                    proc.kill()
                    proc.wait()
                    killed_at = time.time()
                    restart_at = time.monotonic() + dead_s
                    while time.monotonic() < restart_at:
                        operator.step(0.01)
                    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, env=env)
                if take_over_after_images is not None and not took_over and images >= take_over_after_images:
                    operator.take_over()
                    took_over, took_over_at = True, time.monotonic()
                if took_over and any(r["state"] == "passive" and r["previous"] == "active"
                                     for r in log.of_kind("state")):
                    # Passive: watch a little longer that nothing more is sent, then stop it as systemd would.
                    if took_over_at is not None and time.monotonic() - took_over_at > 3.0:
                        break
        finally:
            timed_out = proc.poll() is None and not took_over
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            operator_log = list(operator.log)
            if took_over:
                operator.land()
                end = time.monotonic() + 5.0
                while time.monotonic() < end:
                    operator.step(0.05)
            operator.close()
            stderr.close()
        log = self._log()
        return FieldTestResult(proc.returncode, timed_out, log, self._tlog_path(), took_over, operator_log,
                               (self.work_dir / "companion.stderr").read_text(), killed_at)

    def _mission_dir(self) -> Path | None:
        root = self.state_dir / "missions"
        dirs = sorted(root.iterdir()) if root.is_dir() else []
        return dirs[0] if dirs else None

    def _log(self) -> Any:
        d = self._mission_dir()
        if d is None:
            return None
        try:
            return read_log(d)
        except (LogError, OSError):
            return None

    def _tlog_path(self) -> Path | None:
        d = self._mission_dir()
        return None if d is None else d / "traffic.tlog"


@dataclass
class FieldTestResult:
    returncode: int | None
    timed_out: bool
    log: Any
    tlog: Path | None
    took_over: bool
    operator_log: list[str]
    stderr: str
    killed_at: float | None = None
    """Unix time the companion was killed (``fly(kill_after_images=...)``); ``None``: it was not."""

    @property
    def summary(self) -> dict[str, Any]:
        ends = self.log.of_kind("end") if self.log is not None else []
        return ends[-1]["summary"] if ends else {}

    def sent_after_takeover(self) -> list[str]:
        """Mission writes and commands the companion sent after the first vehicle HEARTBEAT in the pilot's mode
        (the .tlog holds both directions, in order)."""
        return [kind for kind in self.companion_messages_after_takeover() if kind in _SENT_AFTER_TAKEOVER]

    def companion_messages_after_takeover(self) -> list[str]:
        """Every message type the companion sent after the first vehicle HEARTBEAT in the pilot's mode."""
        from pymavlink import mavutil

        from companion.profiles import profile_for

        assert self.tlog is not None
        tlog = mavutil.mavlink_connection(str(self.tlog))
        switched = False
        sent: list[str] = []
        while (m := tlog.recv_match()) is not None:
            kind = m.get_type()
            if kind == "HEARTBEAT" and m.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1 and not switched:
                profile = profile_for(int(m.autopilot))
                if profile is not None and bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED) and \
                        profile.mode_name(int(m.custom_mode)) in ("LOITER", "POSCTL"):
                    switched = True
            elif switched and m.get_srcComponent() == MAV_COMP_ID_ONBOARD_COMPUTER:
                sent.append(kind)
        assert switched, "the .tlog has no HEARTBEAT in the pilot's mode"
        return sent

    def autopilot_texts(self) -> list[str]:
        return [] if self.log is None else [r["text"] for r in self.log.of_kind("autopilot_statustext")]
