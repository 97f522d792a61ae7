"""The service's configuration: one YAML file, validated into frozen records with one-line errors.

Every key, its default and its meaning is documented on the records below and, for operators, in
``systemd/companion.example.yaml``. :func:`load_config` reads a file; :func:`config_from_mapping` checks a parsed
mapping. Both raise :class:`planning.config.ConfigError` whose message names the key
(``config: area.rows must be ≥ 1, got 0``). Beyond types and bounds they check what only the whole file can
tell: files that must exist (ground-truth raster, signing key, planner model), the lattice altitudes against the
altitude limits, the geofence, and whether the map's dense covariance fits in the memory limit.

The planning problem (``problem``) takes every key of :class:`planning.problem.ProblemConfig` except ``grid`` and
``start_m``: the grid comes from ``area`` and the start is wherever the vehicle is when it is handed over.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from companion.mav import MAV_COMP_ID_ONBOARD_COMPUTER
from companion.profiles import ARDUPILOT, PX4
from companion.status.address import parse_listen, read_token
from mapping import GeoFrame, Grid, load_raster
from planning.config import ConfigError, check_fields, from_mapping, setting, to_mapping
from planning.planner import available_planners, make_planner, planner_config
from planning.problem import PlanningProblem, ProblemConfig

CONNECTION_FORMS = ("DEVICE:BAUD", "DEVICE,BAUD", "udpin:HOST:PORT", "udpout:HOST:PORT", "udp:HOST:PORT",
                    "tcp:HOST:PORT", "tcpin:HOST:PORT")
"""The accepted ``link.connection`` forms (``DEVICE`` an absolute path such as ``/dev/ttyAMA0``, ``PORT``
1-65535)."""
_NETWORK = re.compile(r"(udpin|udpout|udp|tcp|tcpin):([^:\s]+):(\d+)")
_SERIAL = re.compile(r"(/\S+)[:,](\d+)")

COVARIANCE_COPIES = 4
"""Dense ``N × N`` float64 arrays alive at once in the worst case: the belief, the planner's predicted copy, the
update's temporary and a checkpoint being encoded. Used for the memory check."""


@dataclass(frozen=True)
class LinkConfig:
    """The MAVLink connection to the autopilot."""

    connection: str = "/dev/ttyAMA0:921600"
    """pymavlink connection string: serial ``DEVICE:BAUD``, ``udpin:HOST:PORT`` (listen), ``udpout:HOST:PORT``,
    ``tcp:HOST:PORT`` (connect) or ``tcpin:HOST:PORT`` (listen)."""
    system_id: int | None = setting(None, ge=1, le=255)
    """The companion's system id; ``null``: the vehicle's own (what the MAVLink spec asks of an onboard
    computer)."""
    component_id: int = setting(MAV_COMP_ID_ONBOARD_COMPUTER, ge=1, le=255)
    """The companion's component id; 191 = ``MAV_COMP_ID_ONBOARD_COMPUTER``."""
    vehicle_system_id: int | None = setting(None, ge=1, le=255)
    """The system id of the vehicle to fly; ``null``: the only autopilot heard for ``heartbeat_timeout_s`` (with
    two on the link, e.g. behind a shared mavlink-router, the companion names both and waits for this key).
    Nothing from another system changes what the companion does."""
    gcs_system_ids: tuple[int, ...] = setting((), ge=1, le=255)
    """The ground stations whose MAV_CMD_USER_1 hands the vehicle over; empty: any system whose HEARTBEAT says
    MAV_TYPE_GCS (never another vehicle)."""
    heartbeat_timeout_s: float = setting(3.0, gt=0.0)
    """The autopilot counts as lost when its HEARTBEAT is older than this, seconds."""
    position_rate_hz: float = setting(10.0, gt=0.0, le=50.0)
    """Requested rate of GLOBAL_POSITION_INT, Hz."""
    reconnect_interval_s: float = setting(1.0, gt=0.0)
    """Pause between attempts to reopen a broken connection, seconds."""
    mission_timeout_s: float = setting(1.5, gt=0.0)
    """Mission protocol: wait this long for the next message before resending, seconds."""
    mission_retries: int = setting(5, ge=0)
    """Mission protocol: resends (and whole-transfer restarts) before a transfer fails."""
    command_timeout_s: float = setting(1.5, gt=0.0)
    """COMMAND_LONG: wait this long for COMMAND_ACK before resending, seconds."""
    command_retries: int = setting(3, ge=0)
    """COMMAND_LONG resends before a command counts as failed."""
    signing_key_file: str | None = None
    """MAVLink 2 signing: a file holding the 32-byte key as 64 hex digits, or a passphrase (its SHA-256 is the
    key, as MAVProxy's ``signing setup``). When set, outgoing messages are signed and unsigned incoming commands
    are ignored. ``null``: no signing."""
    tlog: bool = True
    """Write all MAVLink traffic, both directions, as ``traffic.tlog`` next to the mission log."""

    def __post_init__(self) -> None:
        check_fields(self)
        why = connection_problem(self.connection)
        if why is not None:
            raise ConfigError("connection", f"{why}, got {self.connection!r}; accepted: {', '.join(CONNECTION_FORMS)}")


def connection_problem(connection: str) -> str | None:
    """Why ``connection`` is not one of :data:`CONNECTION_FORMS`, or ``None``.

    pymavlink takes almost any string as a serial device, so a typo (``foo``, ``udp:14550``) would only show as
    a link that never comes up; parsing it here makes it a one-line error at start instead.
    """
    network, serial = _NETWORK.fullmatch(connection), _SERIAL.fullmatch(connection)
    if network is not None:
        port = int(network.group(3))
        return None if 1 <= port <= 65535 else f"has port {port}, which must be 1-65535"
    if serial is not None:
        return None if int(serial.group(2)) > 0 else "has baud rate 0"
    return "is not a connection string"


@dataclass(frozen=True)
class AreaConfig:
    """The map: its south-west corner on the Earth, its grid, altitude limits and an optional geofence."""

    origin_lat_deg: float = setting(ge=-90.0, le=90.0)
    """Latitude of the map's south-west corner, degrees."""
    origin_lon_deg: float = setting(ge=-180.0, le=180.0)
    """Longitude of the map's south-west corner, degrees."""
    rotation_deg: float = 0.0
    """The map's x axis, degrees counter-clockwise from east."""
    rows: int = setting(15, ge=1)
    """Cells along north."""
    cols: int = setting(15, ge=1)
    """Cells along east."""
    resolution_m: float = setting(2.5, gt=0.0)
    """Cell side, metres."""
    min_altitude_m: float = setting(5.0, gt=0.0)
    """No waypoint below this height above home, metres."""
    max_altitude_m: float = setting(30.0, gt=0.0)
    """No waypoint above this height above home, metres."""
    geofence: tuple[tuple[float, float], ...] = ()
    """Optional polygon ``[[lat_deg, lon_deg], ...]`` (≥ 3 vertices) that every waypoint must stay inside."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.max_altitude_m < self.min_altitude_m:
            raise ConfigError("max_altitude_m",
                              f"must be ≥ min_altitude_m ({self.min_altitude_m}), got {self.max_altitude_m}")
        if self.geofence and len(self.geofence) < 3:
            raise ConfigError("geofence", f"needs at least 3 [lat, lon] vertices, got {len(self.geofence)}")
        for i, (lat, lon) in enumerate(self.geofence):
            if not (-90 < lat < 90 and -180 <= lon <= 180):
                raise ConfigError(f"geofence[{i}]", f"must be [lat_deg, lon_deg], got {[lat, lon]}")

    @property
    def grid(self) -> Grid:
        return Grid(self.rows, self.cols, self.resolution_m)

    @property
    def frame(self) -> GeoFrame:
        return GeoFrame(self.origin_lat_deg, self.origin_lon_deg, self.rotation_deg)


@dataclass(frozen=True)
class PlannerConfig:
    """Which planner chooses the next measurement, and how far ahead waypoints are queued."""

    name: str = "auto"
    """A registered planner (``random``, ``lawnmower``, ``greedy``, ``cmaes``, ``mcts``, ``alphazero``) or
    ``auto``: the learned ``alphazero`` planner when it is installed and its model fits the map, else ``greedy``
    (resolved when the file is validated)."""
    settings: Any = None
    """The planner's own keys (see ``companion evaluate``'s planner settings); ``null``: its defaults."""
    seed: int = 0
    """Seed of the planner's random generator."""
    isolation: Literal["process", "thread"] = "process"
    """Run the planner in a worker process (default: it never slows the MAVLink loop down, see
    :mod:`companion.planner_host`) or in a thread of the service."""
    queue_depth: int = setting(1, ge=1, le=5)
    """Waypoints kept queued beyond the one being flown to (at least 2 on ArduPilot, see
    :mod:`companion.profiles`). Planning runs while the vehicle flies them, so the vehicle only waits when
    planning takes longer than the queued legs."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.settings is not None and not isinstance(self.settings, Mapping):
            raise ConfigError("settings", f"must be a mapping of the planner's keys, got {self.settings!r}")


def resolve_auto(problem: ProblemConfig, settings: Any) -> str:
    """``auto``: ``alphazero`` when it is installed and its model loads for this problem, else ``greedy``.

    When no model file is there at all (the shipped ``models/default.pt`` next to the ``planning.alphazero``
    package) the answer is ``greedy`` without importing the learned planner (and torch); so it is when the
    shipped model does not fit the map (e.g. another number of altitude levels). A model named in
    ``settings.model`` must load and fit: otherwise this is a :class:`ConfigError` naming the file and why,
    not a silent switch to another planner.
    """
    given = settings.get("model") if isinstance(settings, Mapping) else None
    spec = importlib.util.find_spec("planning.alphazero") if "alphazero" in available_planners() else None
    if spec is None or not spec.submodule_search_locations:
        if given:
            raise ConfigError("planner.settings.model", f"names {given!r}, but the learned planner is not installed")
        return "greedy"
    model = Path(given) if given else Path(list(spec.submodule_search_locations)[0]) / "models" / "default.pt"
    if not model.is_file():
        if given:
            raise ConfigError("planner.settings.model", f"must be an existing model file, got {given!r}")
        return "greedy"
    try:
        make_planner("alphazero", PlanningProblem(problem), settings)
        return "alphazero"
    except Exception as exc:  # noqa: BLE001 - the shipped model not fitting (wrong geometry, bad file) means greedy
        if given:
            raise ConfigError("planner.settings.model", str(exc)) from None
        return "greedy"


@dataclass(frozen=True)
class MissionConfig:
    """How the companion's missions end and how measurements are checked."""

    end_action: Literal["RTL", "LAND", "LOITER"] = "RTL"
    """The last item of every uploaded mission, and the command sent when the budget is spent."""
    hold_s: float = setting(10.0, ge=0.0, le=600.0)
    """Every mission ends with a NAV_LOITER_TIME of this long at its last waypoint before the end action: a
    vehicle whose next waypoint is late waits there instead of starting the end action; a vehicle whose
    companion is gone longer carries on with the end action by itself, and that ends the mission (unless
    ``resume_after_end_action``). 0: no hold, so the first upload to come late ends it (seconds)."""
    keep_hold: bool = True
    """On ArduPilot, while the companion is active and has more of the mission to send, it restarts the hold
    (``DO_SET_MISSION_CURRENT`` to the hold item) every ``hold_s`` / 2 the vehicle waits there, so that the hold
    runs out only when the companion is gone (its link cut, or itself), not when an upload is slow. PX4 cannot
    restart a hold (it answers UNSUPPORTED); there the hold is as uploaded. Off: the hold runs out ``hold_s``
    after the vehicle reached it, whatever the companion is doing."""
    resume_after_end_action: bool = False
    """Off (the default): once the vehicle has begun its mission's end-action item by itself (the hold ran out
    before the next upload landed, or while the link was down), the mission is over and the vehicle is left to
    fly it home: on ArduPilot, which flies a mission's RTL item in AUTO, as on PX4, which switches to AUTO.RTL
    for it. On: a late upload, or the hand-over after a reconnect, sends an ArduPilot vehicle back to the
    mission from its end action while budget is left (PX4 still ends the mission)."""
    reserve_s: float = setting(0.0, ge=0.0)
    """Seconds of ``problem.budget_s`` held back from planning (e.g. to fly home when the budget is the
    vehicle's whole endurance)."""
    takeoff: bool = True
    """Start a mission uploaded on the ground with NAV_TAKEOFF (needed to start AUTO on the ground)."""
    set_speed: bool = True
    """Put a DO_CHANGE_SPEED to ``problem.flight.max_speed_m_s`` before the first waypoint, so the vehicle flies
    at the speed the planner costs legs with (ArduCopter's WP_SPD defaults to 10 m/s, PX4's MPC_XY_CRUISE to
    5 m/s). Off: the vehicle flies at its own speed, and ``problem.flight`` must describe it."""
    flight_model: Literal["vehicle", "configured"] = "vehicle"
    """``vehicle``: before the hand-over, read the autopilot's acceleration and jerk limits (and its cruise speed
    when ``set_speed`` is off) with PARAM_REQUEST_READ (ArduCopter WP_ACC, WP_JERK, WP_SPD; PX4 MPC_ACC_HOR,
    MPC_JERK_AUTO, MPC_XY_CRUISE) and plan with the S-curve they give, ``problem.flight`` for a limit that does
    not come (one warning); ``configured``: plan with ``problem.flight`` as it is."""
    learn_leg_time: bool = True
    """Plan with the leg-time correction learnt in flight (``flown − profile ≈ c0 + c1·d``, companion.legtime)
    on top of the flight profile, for the planner's costs and the budget alike; off: the profile alone."""
    acceptance_radius_m: float = setting(1.0, ge=0.0, le=10.0)
    """Each waypoint's acceptance radius (NAV_WAYPOINT param2): the camera fires once the vehicle is this close.
    PX4 uses it (its default NAV_ACC_RAD of 2 m makes the images land metres short of where they were planned,
    and the legs shorter than costed); ArduCopter ignores it and uses its own WP_RADIUS_M. 0: the autopilot's
    default (metres)."""
    max_pose_error_m: float = setting(5.0, gt=0.0)
    """A capture further than this from its waypoint (e.g. a GPS glitch) is logged and not fused, metres."""
    end_timeout_s: float = setting(5.0, gt=0.0)
    """Wait this long for the end action's COMMAND_ACK or mode change before repeating it, seconds."""


@dataclass(frozen=True)
class HandoverConfig:
    """When the companion may start commanding the vehicle (it is passive until then)."""

    trigger: Literal["auto_mission", "user_command", "either"] = "either"
    """``auto_mission``: armed in ``mode`` (starting it on the ground, or airborne) with the companion's mission
    (checked by download);
    ``user_command``: MAV_CMD_USER_1 (param1 = 1) from the GCS while armed and airborne; ``either``."""
    mode: str = "AUTO"
    """The mode the vehicle is handed over in; leaving it is a pilot takeover."""
    preflight_upload: bool = True
    """Upload the first mission while the vehicle is disarmed on the ground, so the operator can arm and switch
    to ``mode`` to hand over."""
    airborne_altitude_m: float = setting(1.0, gt=0.0)
    """Airborne when EXTENDED_SYS_STATE says so, or (without it) above this height over home, metres."""

    def __post_init__(self) -> None:
        names = set()
        for profile in (ARDUPILOT, PX4):
            try:
                profile.mode_params(self.mode)
                names.add(profile.name)
            except ValueError:
                pass
        if names != {"ardupilot", "px4"}:
            raise ConfigError("mode", f"must be a mode both ArduPilot and PX4 have (AUTO, LOITER, RTL, LAND), "
                                      f"got {self.mode!r}")


@dataclass(frozen=True)
class SensingConfig:
    """Where measurements come from."""

    source: Literal["simulated", "frames"] = "simulated"
    """``simulated``: sample a ground-truth field through the sensor model at the capture pose (SITL and
    hardware-in-the-loop dry runs); ``frames``: read the images a camera driver writes to ``frames_dir``."""
    field: str | None = None
    """``simulated``: ground-truth raster (.npy, grayscale .png, GeoTIFF), resampled to the map; ``null``: a
    seeded Gaussian random field."""
    field_seed: int = 0
    """Seed of the random ground-truth field (``field: null``)."""
    noise_seed: int = 1
    """Seed of the simulated measurement noise."""
    frames_dir: str | None = None
    """``frames``: the directory the camera driver writes frames and their metadata into."""
    frame_timeout_s: float = setting(5.0, gt=0.0)
    """Wait this long for a frame after its capture message (``frames``), or for a late image after the last
    waypoint, seconds."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.source == "frames" and not self.frames_dir:
            raise ConfigError("frames_dir", "is required when source is 'frames'")

    def unused_keys(self) -> list[str]:
        """Keys set (to other than their defaults) that the chosen ``source`` does not read.

        A warning, not an error: switching ``source`` back and forth in a file that keeps both sets of keys is
        normal, but a key that silently does nothing (a ``field`` with ``source: frames``) is worth a line.
        """
        default = SensingConfig()
        return [name for name in _SOURCE_KEYS if self.source not in _SOURCE_KEYS[name]
                and getattr(self, name) != getattr(default, name)]


_SOURCE_KEYS = {"field": ("simulated",), "field_seed": ("simulated",), "noise_seed": ("simulated",),
                "frames_dir": ("frames",)}
"""The ``sensing`` keys that apply to one source only, and which (``frame_timeout_s`` applies to both: it is also
how long the service waits for a late image after the last waypoint)."""


@dataclass(frozen=True)
class LogConfig:
    """Mission logs, state and announcements."""

    state_dir: str = "/var/lib/companion"
    """Mission logs go to ``<state_dir>/missions/<mission id>/`` (systemd's ``StateDirectory=``)."""
    checkpoint_every: int = setting(10, ge=1)
    """Write a full map checkpoint every this many measurements (and at the end)."""
    fsync: bool = True
    """``fsync`` every record (crash-safe); off only for tests on slow disks."""
    resume: bool = True
    """On start, continue an unfinished mission of the same map found in ``state_dir``."""
    statustext_interval_s: float = setting(1.0, ge=0.0)
    """At most one STATUSTEXT to the GCS per this many seconds (state changes are never dropped, only
    replan notes), seconds."""


@dataclass(frozen=True)
class LimitsConfig:
    """Resource limits checked at start."""

    memory_mb: float = setting(300.0, gt=0.0)
    """The map's dense covariance (N² float64, ×4 copies at peak) must fit in this, MB."""


@dataclass(frozen=True)
class StatusConfig:
    """The operator's read-only status page (map, ROI, path, budget, state), served while the service runs."""

    listen: str | None = "127.0.0.1:8080"
    """``HOST:PORT`` (or ``[IPV6]:PORT``) to serve the page on; ``null``: no page. Loopback (the companion computer
    only) by default; any other address, e.g. ``0.0.0.0:8080`` for the vehicle's network, needs ``token_file``."""
    token_file: str | None = None
    """A file holding the token every request must carry (``?token=...`` or ``Authorization: Bearer ...``), read
    at start; required when ``listen`` is not a loopback address, and checked there too when set."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.listen is None:
            return
        try:
            address = parse_listen(self.listen)
        except ValueError as exc:
            raise ConfigError("listen", str(exc)) from None
        if not address.loopback and self.token_file is None:
            raise ConfigError("token_file", f"is required when listen ({self.listen}) is not a loopback address "
                                            f"(anyone on that network could read the page); accepted: a file "
                                            f"holding the token, or listen on 127.0.0.1:PORT")


@dataclass(frozen=True)
class CompanionConfig:
    """The whole configuration file."""

    area: AreaConfig
    link: LinkConfig = LinkConfig()
    problem: ProblemConfig = ProblemConfig()
    planner: PlannerConfig = PlannerConfig()
    mission: MissionConfig = MissionConfig()
    handover: HandoverConfig = HandoverConfig()
    sensing: SensingConfig = SensingConfig()
    log: LogConfig = LogConfig()
    limits: LimitsConfig = LimitsConfig()
    status: StatusConfig = StatusConfig()

    @property
    def planning_problem(self) -> PlanningProblem:
        return PlanningProblem(self.problem)

    def as_mapping(self) -> dict[str, Any]:
        """Plain data (what the mission log's header stores); ``problem`` without the derived grid/start."""
        data: dict[str, Any] = to_mapping(self)
        data["problem"] = {k: v for k, v in data["problem"].items() if k not in ("grid", "start_m")}
        return data


def _check_memory(area: AreaConfig, limits: LimitsConfig) -> None:
    n = area.rows * area.cols
    need_mb = COVARIANCE_COPIES * n * n * 8 / 1e6
    if need_mb > limits.memory_mb:
        max_cells = math.sqrt(limits.memory_mb * 1e6 / (COVARIANCE_COPIES * 8))
        side = int(math.sqrt(max_cells))
        raise ConfigError("area", f"of {area.rows} × {area.cols} = {n} cells needs ≈ {need_mb:.0f} MB for its "
                                  f"dense covariance, over limits.memory_mb = {limits.memory_mb:g}; use at most "
                                  f"≈ {side} × {side} cells (larger cells) or raise the limit")


def _check_file(key: str, path: str | None, what: str) -> None:
    if path is None:
        return
    p = Path(path)
    if not p.is_file():
        raise ConfigError(key, f"names {what} {path!r}, which does not exist")
    try:
        with p.open("rb") as f:
            f.read(1)
    except OSError as exc:
        raise ConfigError(key, f"names {what} {path!r}, which cannot be read ({exc.strerror})") from None


def _check_dir(key: str, path: str, what: str) -> None:
    p = Path(path)
    if not p.is_dir():
        which = "is not a directory" if p.exists() else "does not exist"
        raise ConfigError(key, f"names {what} {path!r}, which {which}; accepted: an existing, readable directory")
    if not os.access(p, os.R_OK | os.X_OK):
        raise ConfigError(key, f"names {what} {path!r}, which cannot be read; accepted: an existing, readable "
                               f"directory")


def config_warnings(config: CompanionConfig) -> list[str]:
    """One line per key that is valid but has no effect, or that makes the mission end on any outage
    (``check-config`` and ``companion run`` print them)."""
    s = config.sensing
    out = [f"config: warning: sensing.{key} = {getattr(s, key)!r} has no effect with sensing.source "
           f"{s.source!r} (it applies to {' / '.join(repr(x) for x in _SOURCE_KEYS[key])}); ignored"
           for key in s.unused_keys()]
    m, link = config.mission, config.link
    if m.hold_s < link.heartbeat_timeout_s and not m.resume_after_end_action:
        out.append(f"config: warning: mission.hold_s = {m.hold_s:g} is shorter than link.heartbeat_timeout_s "
                   f"({link.heartbeat_timeout_s:g} s): a link outage, or one late upload, lets the vehicle begin "
                   f"its end action, and that ends the mission (mission.resume_after_end_action is off); a hold of "
                   f"10 s or more rides them out")
    return out


def _planner_key(exc: ConfigError, name: str) -> ConfigError:
    """Planner errors under the keys of this file (``planner.name``, ``planner.settings.<key>``)."""
    if exc.key == "planner":
        return ConfigError("planner.name", exc.problem)
    prefix = f"planner.{name}"
    if exc.key == prefix or exc.key.startswith(prefix + "."):
        return ConfigError("planner.settings" + exc.key[len(prefix):], exc.problem)
    return exc


def config_from_mapping(data: Mapping[str, Any] | None, check_files: bool = True,
                        build_planner: bool = True) -> CompanionConfig:
    """Validate a parsed config file.

    ``check_files``: also open the files it names. ``build_planner``: also resolve ``planner.name: auto``,
    validate the planner's settings and build it (``check-config`` does; the service leaves that to its planner
    worker, so the service process never imports what only the planner needs, e.g. torch).
    """
    if not isinstance(data, Mapping):
        raise ConfigError("", f"the file must hold a mapping of sections (area, link, ...), got {data!r}")
    raw = dict(data)
    area_raw = raw.get("area")
    if area_raw is None:
        raise ConfigError("area", "is required (origin_lat_deg, origin_lon_deg, rows, cols, resolution_m, ...)")
    area = from_mapping(AreaConfig, area_raw, path="area")
    problem_raw = raw.get("problem") or {}
    if not isinstance(problem_raw, Mapping):
        raise ConfigError("problem", f"must be a mapping, got {problem_raw!r}")
    for key in ("grid", "start_m"):
        if key in problem_raw:
            where = "area (rows, cols, resolution_m)" if key == "grid" else "the vehicle's position at hand-over"
            raise ConfigError(f"problem.{key}", f"is not set here: it comes from {where}")
    limits = from_mapping(LimitsConfig, raw.get("limits"), path="limits")
    _check_memory(area, limits)
    grid = area.grid
    altitudes = problem_raw.get("altitudes_m", ProblemConfig().altitudes_m)
    top = max(altitudes) if isinstance(altitudes, list | tuple) and altitudes else 1.0
    problem = from_mapping(ProblemConfig, {
        **problem_raw,
        "grid": {"rows": grid.rows, "cols": grid.cols, "resolution_m": grid.resolution_m},
        "start_m": [grid.width_m / 2, grid.height_m / 2, top if isinstance(top, int | float) else 1.0],
    }, path="problem")
    for h in problem.altitudes_m:
        if not area.min_altitude_m <= h <= area.max_altitude_m:
            raise ConfigError("problem.altitudes_m", f"must lie within area.min_altitude_m..max_altitude_m "
                                                     f"({area.min_altitude_m}..{area.max_altitude_m}), got {h}")
    config = from_mapping(CompanionConfig, {**{k: v for k, v in raw.items() if k not in ("area", "problem")},
                                            "area": area, "problem": problem})
    if check_files:
        for key, value in (config.planner.settings or {}).items():
            if (key == "model" or key.endswith(("_file", "_path"))) and isinstance(value, str) and value:
                _check_file(f"planner.settings.{key}", value, "a model file" if key == "model" else "a file")
    if build_planner:
        if config.planner.name == "auto":
            config = dataclasses.replace(config, planner=dataclasses.replace(
                config.planner, name=resolve_auto(problem, config.planner.settings)))
        try:
            planner_config(config.planner.name, config.planner.settings)
        except ConfigError as exc:
            raise _planner_key(exc, config.planner.name) from None
    planner_name = config.planner.name
    if check_files:
        _check_file("link.signing_key_file", config.link.signing_key_file, "a key file")
        if config.status.listen is not None and config.status.token_file is not None:
            try:
                read_token(config.status.token_file)
            except ValueError as exc:
                raise ConfigError("status.token_file", str(exc)) from None
        if config.sensing.source == "frames":
            assert config.sensing.frames_dir is not None
            _check_dir("sensing.frames_dir", config.sensing.frames_dir, "the frames directory")
        elif config.sensing.field is not None:
            _check_file("sensing.field", config.sensing.field, "a raster file")
            try:
                load_raster(config.sensing.field, grid)
            except ValueError as exc:
                raise ConfigError("sensing.field", f"cannot be used: {exc}") from None
    if check_files and build_planner:
        try:
            make_planner(planner_name, config.planning_problem, config.planner.settings)
        except ConfigError as exc:
            raise _planner_key(exc, planner_name) from None
        except (OSError, ValueError, RuntimeError) as exc:
            raise ConfigError(f"planner.settings ({planner_name})", f"cannot be used: {exc}") from None
    return config


def load_config(path: str | Path, check_files: bool = True, build_planner: bool = True) -> CompanionConfig:
    """Read and validate a YAML config file (see :func:`config_from_mapping`)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError("", f"cannot read {p}: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError("", f"{p} is not valid YAML{where}: {problem}") from None
    return config_from_mapping(data, check_files=check_files, build_planner=build_planner)
