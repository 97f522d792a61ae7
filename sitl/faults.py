"""Fault injection for reliability tests: link faults, a pilot taking over, mission-protocol faults, GPS glitches.

All times are on the simulation clock (seconds since boot), so a fault happens at the same point of a mission
whatever the speed-up. Link faults act on whole MAVLink messages in both directions: a lost message is never
delivered, a duplicated one is delivered twice, latency delays every delivered copy by ``latency_s``.
Random decisions come from the simulation's seeded generator, so a run is reproducible.

CLI syntax (``--fault SPEC``, repeatable), each also a method of :class:`Faults`:

============================  =======================================================================
``loss=PCT``                  drop each message with probability PCT %            (``set_packet_loss``)
``latency=S``                 add S seconds of one-way latency                    (``set_latency``)
``duplicate=PCT``             deliver each message twice with probability PCT %   (``set_duplication``)
``drop=AT:DURATION``          no traffic either way from AT for DURATION seconds  (``drop_link``)
``mode-change=AT``            the pilot switches to LOITER / Position at AT       (``pilot_mode_change``)
``reject-upload[=N]``         refuse the next N mission uploads (MAV_MISSION_ERROR) (``reject_next_upload``)
``lose-final-ack[=N]``        swallow the final MISSION_ACK of the next N uploads (``lose_final_ack``)
``gps-glitch=AT:DURATION:NORTH:EAST``  reported position jumps by (NORTH, EAST) m  (``gps_glitch``)
``lose-downloads=AT:DURATION``  every MISSION_REQUEST_LIST from AT for DURATION s is lost (``lose_download_requests``)
``unknown-param=NAME``        the vehicle has no parameter NAME (an older firmware): reads of it get no answer
============================  =======================================================================
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class GpsGlitch:
    """The reported (estimated) position is offset by ``(north_m, east_m)`` during ``[at_s, at_s + duration_s)``.

    The vehicle itself does not move: telemetry and camera poses carry the offset, the camera still images the
    true ground below the vehicle.
    """

    at_s: float
    duration_s: float
    north_m: float
    east_m: float


@dataclass(frozen=True)
class FaultConfig:
    """Faults switched on from the start of the simulation."""

    packet_loss_pct: float = 0.0
    """Probability (%) that a message, either direction, is lost."""
    latency_s: float = 0.0
    """Added one-way latency, seconds of simulation time."""
    duplicate_pct: float = 0.0
    """Probability (%) that a message, either direction, is delivered twice."""
    link_drops: tuple[tuple[float, float], ...] = ()
    """``(at_s, duration_s)`` windows without any traffic."""
    download_losses: tuple[tuple[float, float], ...] = ()
    """``(at_s, duration_s)`` windows in which every MISSION_REQUEST_LIST to the vehicle is lost."""
    mode_changes_s: tuple[float, ...] = ()
    """Times at which the pilot takes over (LOITER on ArduPilot, Position on PX4)."""
    reject_uploads: int = 0
    """Number of upcoming mission uploads refused at MISSION_COUNT with MAV_MISSION_ERROR."""
    lose_final_acks: int = 0
    """Number of upcoming uploads whose final MISSION_ACK is not sent (the mission is accepted)."""
    gps_glitches: tuple[GpsGlitch, ...] = ()
    unknown_params: tuple[str, ...] = ()
    """Parameters the vehicle does not have (as an older firmware): PARAM_REQUEST_READ of them gets no answer."""

    def __post_init__(self) -> None:
        for name in ("packet_loss_pct", "duplicate_pct"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 100.0):
                raise ValueError(f"fault: {name} must be a percentage in [0, 100], got {value!r}")
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0.0):
            raise ValueError(f"fault: latency must be ≥ 0 seconds, got {self.latency_s!r}")
        for at_s, duration_s in self.link_drops:
            _check_window("drop", at_s, duration_s)
        for at_s, duration_s in self.download_losses:
            _check_window("lose-downloads", at_s, duration_s)
        for at_s in self.mode_changes_s:
            _check_window("mode-change", at_s, 0.0)
        for g in self.gps_glitches:
            _check_window("gps-glitch", g.at_s, g.duration_s)
        if self.reject_uploads < 0 or self.lose_final_acks < 0:
            raise ValueError("fault: reject-upload and lose-final-ack counts must be ≥ 0")

    @classmethod
    def parse(cls, specs: list[str] | tuple[str, ...]) -> FaultConfig:
        """Build a config from CLI specs such as ``["loss=20", "drop=30:5"]`` (see the module docstring)."""
        config = cls()
        for spec in specs:
            config = _apply_spec(config, spec)
        return config


def _check_window(name: str, at_s: float, duration_s: float) -> None:
    if not (math.isfinite(at_s) and at_s >= 0.0 and math.isfinite(duration_s) and duration_s >= 0.0):
        raise ValueError(f"fault: {name} needs a start time and duration ≥ 0 seconds, got {at_s!r}, {duration_s!r}")


_SPEC_HELP = ("loss=PCT, latency=S, duplicate=PCT, drop=AT:DURATION, lose-downloads=AT:DURATION, mode-change=AT, "
              "reject-upload[=N], lose-final-ack[=N], gps-glitch=AT:DURATION:NORTH:EAST, unknown-param=NAME")


def _numbers(spec: str, value: str, count: int) -> list[float]:
    parts = value.split(":")
    try:
        numbers = [float(p) for p in parts]
    except ValueError:
        numbers = []
    if len(numbers) != count:
        raise ValueError(f"fault: cannot read {spec!r}; accepted: {_SPEC_HELP}")
    return numbers


def _apply_spec(config: FaultConfig, spec: str) -> FaultConfig:
    name, _, value = spec.partition("=")
    name = name.strip().lower()
    if name == "loss":
        return replace(config, packet_loss_pct=_numbers(spec, value, 1)[0])
    if name == "latency":
        return replace(config, latency_s=_numbers(spec, value, 1)[0])
    if name == "duplicate":
        return replace(config, duplicate_pct=_numbers(spec, value, 1)[0])
    if name == "drop":
        at_s, duration_s = _numbers(spec, value, 2)
        return replace(config, link_drops=(*config.link_drops, (at_s, duration_s)))
    if name == "lose-downloads":
        at_s, duration_s = _numbers(spec, value, 2)
        return replace(config, download_losses=(*config.download_losses, (at_s, duration_s)))
    if name == "mode-change":
        return replace(config, mode_changes_s=(*config.mode_changes_s, _numbers(spec, value, 1)[0]))
    if name in ("reject-upload", "lose-final-ack"):
        n = int(_numbers(spec, value, 1)[0]) if value else 1
        if name == "reject-upload":
            return replace(config, reject_uploads=config.reject_uploads + n)
        return replace(config, lose_final_acks=config.lose_final_acks + n)
    if name == "gps-glitch":
        at_s, duration_s, north_m, east_m = _numbers(spec, value, 4)
        return replace(config, gps_glitches=(*config.gps_glitches, GpsGlitch(at_s, duration_s, north_m, east_m)))
    if name == "unknown-param":
        if not value.strip():
            raise ValueError(f"fault: cannot read {spec!r}; accepted: {_SPEC_HELP}")
        return replace(config, unknown_params=(*config.unknown_params, value.strip()))
    raise ValueError(f"fault: unknown fault {name!r}; accepted: {_SPEC_HELP}")


@dataclass
class _State:
    packet_loss_pct: float
    latency_s: float
    duplicate_pct: float
    link_drops: list[tuple[float, float]]
    mode_changes_s: list[float]
    reject_uploads: int
    lose_final_acks: int
    gps_glitches: list[GpsGlitch]
    download_losses: list[tuple[float, float]] = field(default_factory=list)
    upload_cut: tuple[int, float] | None = None
    now_s: float = 0.0
    dropped: int = 0
    duplicated: int = 0


class Faults:
    """The live fault switches of one simulation; the setters are safe to call from any thread.

    A setter's ``at_s=None`` means "now" on the simulation clock.
    """

    def __init__(self, config: FaultConfig, rng: np.random.Generator) -> None:
        self.unknown_params = frozenset(config.unknown_params)
        """Parameters the vehicle does not have (fixed for the simulation)."""
        self._rng = rng
        self._lock = threading.Lock()
        self._s = _State(config.packet_loss_pct, config.latency_s, config.duplicate_pct, list(config.link_drops),
                         sorted(config.mode_changes_s), config.reject_uploads, config.lose_final_acks,
                         list(config.gps_glitches), list(config.download_losses))

    # -- switches (any thread) --------------------------------------------------------------------------------
    def set_packet_loss(self, pct: float) -> None:
        self._update(packet_loss_pct=pct)

    def set_latency(self, latency_s: float) -> None:
        self._update(latency_s=latency_s)

    def set_duplication(self, pct: float) -> None:
        self._update(duplicate_pct=pct)

    def drop_link(self, duration_s: float, at_s: float | None = None) -> None:
        with self._lock:
            start = self._s.now_s if at_s is None else at_s
            _check_window("drop", start, duration_s)
            self._s.link_drops.append((start, duration_s))

    def pilot_mode_change(self, at_s: float | None = None) -> None:
        with self._lock:
            start = self._s.now_s if at_s is None else at_s
            _check_window("mode-change", start, 0.0)
            self._s.mode_changes_s = sorted([*self._s.mode_changes_s, start])

    def reject_next_upload(self, count: int = 1) -> None:
        with self._lock:
            self._s.reject_uploads += max(0, int(count))

    def lose_final_ack(self, count: int = 1) -> None:
        with self._lock:
            self._s.lose_final_acks += max(0, int(count))

    def lose_download_requests(self, duration_s: float, at_s: float | None = None) -> None:
        """Every MISSION_REQUEST_LIST sent to the vehicle in this window is lost (the rest of the link works):
        each mission download the companion begins then fails, as on a lossy link, without losing the link."""
        with self._lock:
            start = self._s.now_s if at_s is None else at_s
            _check_window("lose-downloads", start, duration_s)
            self._s.download_losses.append((start, duration_s))

    def cut_next_upload(self, at_seq: int, drop_s: float) -> None:
        """The link drops for ``drop_s`` seconds as the next upload's item ``at_seq`` (or a later one) arrives:
        that item and the rest of the upload are lost, the items before it are written (ArduPilot writes an
        upload's items as they come, so its mission is left half-written until the vehicle gives the upload up)."""
        _check_window("cut-upload", 0.0, drop_s)
        with self._lock:
            self._s.upload_cut = (max(0, int(at_seq)), drop_s)

    def gps_glitch(self, north_m: float, east_m: float, duration_s: float, at_s: float | None = None) -> None:
        with self._lock:
            start = self._s.now_s if at_s is None else at_s
            _check_window("gps-glitch", start, duration_s)
            self._s.gps_glitches.append(GpsGlitch(start, duration_s, north_m, east_m))

    def _update(self, **values: float) -> None:
        with self._lock:
            probe = FaultConfig(packet_loss_pct=values.get("packet_loss_pct", self._s.packet_loss_pct),
                                latency_s=values.get("latency_s", self._s.latency_s),
                                duplicate_pct=values.get("duplicate_pct", self._s.duplicate_pct))
            self._s.packet_loss_pct = probe.packet_loss_pct
            self._s.latency_s = probe.latency_s
            self._s.duplicate_pct = probe.duplicate_pct

    # -- queries (simulation thread) --------------------------------------------------------------------------
    def advance(self, now_s: float) -> None:
        with self._lock:
            self._s.now_s = now_s

    def deliveries(self, t_s: float) -> list[float]:
        """Due times of the copies of one message sent at ``t_s``: none (lost), one, or two (duplicated)."""
        with self._lock:
            s = self._s
            if any(at <= t_s < at + d for at, d in s.link_drops):
                s.dropped += 1
                return []
            if s.packet_loss_pct > 0 and self._rng.random() * 100.0 < s.packet_loss_pct:
                s.dropped += 1
                return []
            copies = 1
            if s.duplicate_pct > 0 and self._rng.random() * 100.0 < s.duplicate_pct:
                s.duplicated += 1
                copies = 2
            return [t_s + s.latency_s] * copies

    def take_upload_cut(self, seq: int, t_s: float) -> bool:
        """Whether the upload item ``seq`` arriving at ``t_s`` is where :meth:`cut_next_upload` cuts the link
        (the drop then begins at ``t_s``)."""
        with self._lock:
            cut = self._s.upload_cut
            if cut is None or seq < cut[0]:
                return False
            self._s.upload_cut = None
            self._s.link_drops.append((t_s, cut[1]))
            self._s.dropped += 1
            return True

    def download_request_lost(self, t_s: float) -> bool:
        """Whether a MISSION_REQUEST_LIST received at ``t_s`` is lost (:meth:`lose_download_requests`)."""
        with self._lock:
            lost = any(at <= t_s < at + d for at, d in self._s.download_losses)
            self._s.dropped += lost
            return lost

    def due_mode_changes(self, t_s: float) -> int:
        """How many pilot mode changes fall due by ``t_s`` (each is reported once)."""
        with self._lock:
            due = [t for t in self._s.mode_changes_s if t <= t_s]
            self._s.mode_changes_s = [t for t in self._s.mode_changes_s if t > t_s]
            return len(due)

    def take_reject_upload(self) -> bool:
        with self._lock:
            if self._s.reject_uploads > 0:
                self._s.reject_uploads -= 1
                return True
            return False

    def take_lose_final_ack(self) -> bool:
        with self._lock:
            if self._s.lose_final_acks > 0:
                self._s.lose_final_acks -= 1
                return True
            return False

    def gps_offset_m(self, t_s: float) -> tuple[float, float]:
        """``(north_m, east_m)`` added to the reported position at ``t_s``."""
        with self._lock:
            north = sum(g.north_m for g in self._s.gps_glitches if g.at_s <= t_s < g.at_s + g.duration_s)
            east = sum(g.east_m for g in self._s.gps_glitches if g.at_s <= t_s < g.at_s + g.duration_s)
            return north, east

    @property
    def messages_dropped(self) -> int:
        with self._lock:
            return self._s.dropped

    @property
    def messages_duplicated(self) -> int:
        with self._lock:
            return self._s.duplicated
