"""The SITL stand-in as one object: configuration, the simulation clock, and the link pump.

Clock. The simulation advances in fixed steps of ``step_s`` (default 20 ms) on its own clock, ``speedup`` times
faster than the wall clock. The loop sleeps (``select`` on the socket) until the next step is due or a message
arrives, so it does not spin. Received messages are handled at the simulation time of the step they arrive
after; events inside a step (a waypoint reached) carry their exact times. If the machine cannot keep up, the
simulation runs as fast as it can (the achieved real-time factor is then below ``speedup``). If the process is
not run at all for more than ``_MAX_LAG_S`` (a stalled machine), the simulated world waits for it, as the real
SITLs' lock-stepped physics does: the missed time is not flown in one burst.

Determinism. Ground truth, camera noise and fault decisions come from one ``seed`` (independent streams), and
nothing in the simulation reads the wall clock except to pace the steps: for the same sequence of received
messages at the same steps, every reply, telemetry value, camera frame and fault is identical.
``epoch_unix_s`` (default: the wall clock at start) anchors the Unix timestamps; pin it to make them repeat.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mapping import CameraModel, GeoFrame, Grid, gaussian_random_field, load_raster
from sitl import telemetry
from sitl.autopilot import Autopilot, Settings
from sitl.camera import Camera, Capture
from sitl.commands import COMPONENT_ID, SYSTEM_ID, Dispatcher
from sitl.faults import FaultConfig, Faults
from sitl.flavours import flavour as flavour_named
from sitl.link import Link, parse_endpoint
from sitl.telemetry import Streams, VehicleState

log = logging.getLogger("sitl")

_MIN_SLEEP_S = 0.002
"""Shortest wait between loop iterations: at high speed-ups several steps run per wake-up."""
_MAX_LAG_S = 0.25
"""Wall-clock lag after which the pacing is re-anchored instead of catching up: a shorter stall is caught up (the
pace stays ``speedup``), a longer one pauses the simulation (below the 0.3 s a 10x dry run's heartbeat timeout is
in wall time, so a stall that loses the link never also flies the vehicle on while it is lost)."""
_SIGNING_EPOCH_UNIX_S = 1420070400.0


@dataclass(frozen=True)
class SitlConfig:
    """Everything that defines one simulated vehicle and its world."""

    flavour: str = "ardupilot"
    """``ardupilot`` (ArduCopter 4.5) or ``px4`` (PX4 1.15)."""
    endpoint: str = "udpin:127.0.0.1:0"
    """The vehicle's end of the link (see :mod:`sitl.link`); port 0 picks a free port."""
    speedup: float = 1.0
    """Simulation seconds per wall-clock second."""
    seed: int = 0
    """Seeds the ground truth, camera noise and fault decisions."""
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    """Home latitude, longitude (degrees) and altitude AMSL (metres); the vehicle boots there."""
    map_origin: tuple[float, float] | None = None
    """The map's south-west corner (latitude, longitude); ``None`` puts it at home."""
    map_rotation_deg: float = 0.0
    """The map's x axis, counter-clockwise from east."""
    grid_rows: int = 15
    grid_cols: int = 15
    resolution_m: float = 2.5
    """Default: the ``benchmark`` preset, 15 × 15 cells of 2.5 m."""
    field_path: str | None = None
    """A raster (``.npy``, grayscale ``.png``, GeoTIFF) as ground truth; else a seeded Gaussian random field."""
    field_alpha: float = 2.5
    frames_dir: str | None = None
    """Where the camera writes ``IMG_<seq>.npy`` + ``IMG_<seq>.json``; ``None``: messages only, no files."""
    image_px: int = 64
    """Width and height of a frame in pixels."""
    camera: CameraModel = field(default_factory=CameraModel)
    speed_m_s: float = 2.0
    acceleration_m_s2: float = 2.0
    jerk_m_s3: float | None = None
    """The legs' jerk limit (S-curves; the WP_JERK / MPC_JERK_AUTO parameter); ``None``: trapezoids (it reads 0)."""
    gps_fix_delay_s: float = 2.0
    """No position estimate (and no arming) before this simulation time."""
    auto_disarm_s: float = 10.0
    """Armed on the ground and idle this long → disarm (0 never)."""
    epoch_unix_s: float | None = None
    step_s: float = 0.02
    faults: FaultConfig = field(default_factory=FaultConfig)
    signing_key: bytes | None = None
    """MAVLink 2 signing (32-byte key): outgoing messages are signed, incoming ones without a valid signature are
    dropped (RADIO_STATUS excepted, as ArduPilot does). ``None``: no signing, signed messages are accepted."""

    def __post_init__(self) -> None:
        flavour_named(self.flavour)
        parse_endpoint(self.endpoint)
        checks = {
            "speedup": (self.speedup, 0.0), "speed_m_s": (self.speed_m_s, 0.0),
            "acceleration_m_s2": (self.acceleration_m_s2, 0.0), "step_s": (self.step_s, 0.0),
        }
        for name, (value, floor) in checks.items():
            if not (math.isfinite(value) and value > floor):
                raise ValueError(f"sitl: {name} must be a positive number, got {value!r}")
        if self.jerk_m_s3 is not None and not (math.isfinite(self.jerk_m_s3) and self.jerk_m_s3 > 0):
            raise ValueError(f"sitl: jerk_m_s3 must be a positive number or None, got {self.jerk_m_s3!r}")
        if not self.step_s <= 0.1:
            raise ValueError(f"sitl: step_s must be ≤ 0.1 s, got {self.step_s!r}")
        for name in ("gps_fix_delay_s", "auto_disarm_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"sitl: {name} must be ≥ 0 seconds, got {value!r}")
        if len(self.home) != 3 or not all(math.isfinite(v) for v in self.home):
            raise ValueError(f"sitl: home must be (lat_deg, lon_deg, alt_m), got {self.home!r}")
        GeoFrame(self.home[0], self.home[1])
        if self.image_px < 1:
            raise ValueError(f"sitl: image_px must be ≥ 1, got {self.image_px!r}")
        Grid(self.grid_rows, self.grid_cols, self.resolution_m)
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"sitl: signing_key must be 32 bytes, got {len(self.signing_key)}")


class _Outbox:
    """The file pymavlink writes packed messages to; the pump takes them from here."""

    def __init__(self) -> None:
        self.buffers: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.buffers.append(bytes(data))


class Sitl:
    """A simulated multicopter at the far end of a real MAVLink link.

    Use ``endpoint = sitl.start()`` (a background thread) and ``sitl.stop()``, or ``with Sitl(config) as s:``
    (``s.endpoint``), or :meth:`serve` to run in the calling thread. The fault switches of :class:`Faults` are
    available as ``sitl.faults``.
    """

    def __init__(self, config: SitlConfig | None = None) -> None:
        self.config = config = config if config is not None else SitlConfig()
        self.flavour = flavour_named(config.flavour)
        field_seq, camera_seq, fault_seq = np.random.SeedSequence(config.seed).spawn(3)
        self.grid = Grid(config.grid_rows, config.grid_cols, config.resolution_m)
        origin = config.map_origin if config.map_origin is not None else config.home[:2]
        self.map_frame = GeoFrame(origin[0], origin[1], config.map_rotation_deg)
        if config.field_path is not None:
            self.truth = load_raster(config.field_path, self.grid)
        else:
            self.truth = gaussian_random_field(self.grid, np.random.default_rng(field_seq), config.field_alpha)
        self.faults = Faults(config.faults, np.random.default_rng(fault_seq))
        self._outbox = _Outbox()
        self.mav = mavlink.MAVLink(self._outbox, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        epoch = config.epoch_unix_s if config.epoch_unix_s is not None else float(round(time.time()))
        if config.signing_key is not None:
            self.mav.signing.secret_key = config.signing_key
            self.mav.signing.sign_outgoing = True
            # Signing timestamps count 10 µs units since 2015-01-01 and must grow per stream.
            self.mav.signing.timestamp = max(0, round((epoch - _SIGNING_EPOCH_UNIX_S) * 1e5))
        camera = Camera(self.grid, self.map_frame, self.truth, config.camera, config.image_px, config.image_px,
                        config.frames_dir, np.random.default_rng(camera_seq))
        settings = Settings(config.speed_m_s, config.acceleration_m_s2, self.flavour.rtl_altitude_m,
                            self.flavour.land_speed_m_s,
                            self.flavour.takeoff_altitude_m, config.auto_disarm_s, jerk_m_s3=config.jerk_m_s3)
        self.autopilot = Autopilot(self.flavour, config.home, settings, camera, self.faults, self.mav,
                                   self.mav.send, config.gps_fix_delay_s, epoch)
        self.streams = Streams(self.flavour, config.step_s)
        self._home_sent = False
        self._next_timesync_s = 0.0
        self.autopilot.silenced = self.streams.silenced
        self.dispatcher = Dispatcher(self.autopilot, self.streams)
        self._link: Link | None = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._counter = itertools.count()
        self._in_queue: list[tuple[float, int, mavlink.MAVLink_message]] = []
        self._out_queue: list[tuple[float, int, bytes]] = []
        self.steps = 0
        self.error: Exception | None = None
        self.messages_received = 0
        self.messages_sent = 0

    # -- life cycle ------------------------------------------------------------------------------------------
    def open(self) -> str:
        """Bind the link (once) and return the connection string a client uses."""
        if self._link is None:
            self._link = Link(self.config.endpoint, self.config.signing_key)
            self._link.deferred_ids = self.flavour.deferred
            log.info("sitl: %s vehicle on %s (clients: %s), speed-up %g", self.flavour.name, self.config.endpoint,
                     self._link.client_endpoint, self.config.speedup)
        return self._link.client_endpoint

    @property
    def endpoint(self) -> str:
        """The connection string for clients (after :meth:`open` / :meth:`start`)."""
        if self._link is None:
            raise RuntimeError("sitl: not started; call start() first")
        return self._link.client_endpoint

    def start(self) -> str:
        """Run the simulation in a daemon thread; returns the client connection string."""
        endpoint = self.open()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self.serve, name="sitl", daemon=True)
            self._thread.start()
        return endpoint

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._link is not None:
            self._link.close()
            self._link = None

    def __enter__(self) -> Sitl:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def serve(self) -> None:
        """Run the simulation loop in the calling thread until :meth:`stop` (or KeyboardInterrupt).

        An unexpected error ends the loop; it is logged and kept in :attr:`error`.
        """
        try:
            self._serve()
        except Exception as exc:  # noqa: BLE001 - reported, then the vehicle is gone like a crashed autopilot
            self.error = exc
            log.exception("sitl: the simulation stopped on an error")

    def _serve(self) -> None:
        self.open()
        link = self._link
        assert link is not None
        step_s, speedup = self.config.step_s, self.config.speedup
        wall0, sim0 = time.monotonic(), self.autopilot.t_s

        def lag_s(now: float) -> float:  # wall seconds the simulation is behind its pace
            return (now - wall0) - (self.autopilot.t_s - sim0) / speedup

        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                if lag_s(now) > _MAX_LAG_S:
                    # This process was not run for a while (a stalled machine): the vehicle's world waited with
                    # it, as a real SITL's lock-stepped physics does, instead of flying the missed time at once
                    # with its link deaf (at 10x a 1 s stall would be 10 s of flight no client could steer).
                    wall0, sim0 = now, self.autopilot.t_s
                target_s = sim0 + (now - wall0) * speedup
                while self.autopilot.t_s + step_s <= target_s + 1e-12:
                    self._step(self.autopilot.t_s + step_s)
                    if time.monotonic() - now > _MAX_LAG_S:
                        break
                if lag_s(time.monotonic()) > _MAX_LAG_S:
                    wall0, sim0 = time.monotonic(), self.autopilot.t_s
                next_wall = wall0 + (self.autopilot.t_s + step_s - sim0) / speedup
            messages = link.poll(max(next_wall - time.monotonic(), _MIN_SLEEP_S))
            if messages:
                with self._lock:
                    self._receive(messages)

    def advance(self, duration_s: float) -> None:
        """Run the simulation for ``duration_s`` simulation seconds at once, unpaced (not while started)."""
        if self._thread is not None:
            raise RuntimeError("sitl: advance() drives a stopped simulation; this one runs in its thread")
        self.open()
        with self._lock:
            end_s = self.autopilot.t_s + duration_s
            while self.autopilot.t_s + self.config.step_s <= end_s + 1e-9:
                self._step(self.autopilot.t_s + self.config.step_s)

    def receive(self, msg: mavlink.MAVLink_message) -> None:
        """Deliver ``msg`` as if it had just arrived on the link (for scripted, repeatable runs)."""
        self.open()
        with self._lock:
            self._receive([msg])

    # -- the pump --------------------------------------------------------------------------------------------
    def _receive(self, messages: list[mavlink.MAVLink_message]) -> None:
        t_s = self.autopilot.t_s
        self.messages_received += len(messages)
        for msg in messages:
            for due in self.faults.deliveries(t_s):
                heapq.heappush(self._in_queue, (due, next(self._counter), msg))
        self._deliver(t_s)
        self._flush(t_s)

    def _deliver(self, t_s: float) -> None:
        while self._in_queue and self._in_queue[0][0] <= t_s + 1e-12:
            _, _, msg = heapq.heappop(self._in_queue)
            self.dispatcher.handle(msg, t_s)

    def _flush(self, t_s: float) -> None:
        assert self._link is not None
        buffers, self._outbox.buffers = self._outbox.buffers, []
        for data in buffers:
            for due in self.faults.deliveries(t_s):
                heapq.heappush(self._out_queue, (due, next(self._counter), data))
        while self._out_queue and self._out_queue[0][0] <= t_s + 1e-12:
            _, _, data = heapq.heappop(self._out_queue)
            self._link.send(data)
            self.messages_sent += 1

    def _step(self, t_s: float) -> None:
        ap = self.autopilot
        ap.step(t_s)
        self._deliver(t_s)
        state: list[VehicleState] = []

        def emit(msg_id: int) -> None:
            if not state:
                state.append(ap.state())  # once per step, only when a stream is due
            msg = telemetry.build(msg_id, state[0], self.mav, self.flavour)
            if msg is not None:
                ap.send(msg)

        self.streams.due(t_s, emit)
        if self.flavour.name == "ardupilot":
            self._ardupilot_unrequested(t_s, emit)
        self._flush(t_s)
        self.steps += 1

    def _ardupilot_unrequested(self, t_s: float, emit: Callable[[int], None]) -> None:
        """What the real ArduCopter sends a client that asked for nothing, besides HEARTBEAT: HOME_POSITION once
        its home is set, and its own TIMESYNC request every 10 s."""
        if not self._home_sent and self.autopilot.gps_fix:
            self._home_sent = True
            emit(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        if t_s >= self._next_timesync_s:
            self._next_timesync_s = t_s + 10.0
            self.autopilot.send(self.mav.timesync_encode(0, round(t_s * 1e9)))

    # -- inspection (any thread) -----------------------------------------------------------------------------
    def state(self) -> VehicleState:
        """The reported state now (what telemetry would say)."""
        with self._lock:
            return self.autopilot.state()

    def true_position_m(self) -> tuple[float, float, float]:
        """The true position, local east-north-up metres from home (no GPS glitch)."""
        with self._lock:
            p = self.autopilot.position_m()
            return float(p[0]), float(p[1]), float(p[2])

    @property
    def time_s(self) -> float:
        with self._lock:
            return self.autopilot.t_s

    @property
    def captures(self) -> list[Capture]:
        with self._lock:
            return list(self.autopilot.captures)

    @property
    def reached(self) -> list[int]:
        with self._lock:
            return list(self.autopilot.mission.reached)

    @property
    def frames_dir(self) -> Path | None:
        return self.autopilot.camera.frames_dir
