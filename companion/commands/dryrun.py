"""``companion --sitl``: a whole mission against the built-in SITL stand-in, over real MAVLink on loopback.

The SITL runs in-process on a free loopback UDP port; the companion service connects to it exactly as it would
to a vehicle; a scripted operator (:mod:`companion.operator`, a GCS on a second connection) arms and starts the
mission once the companion has uploaded it, as a person with QGroundControl would. The map is the preset's grid
anchored at the SITL's default location, with home at the preset's start position; the camera model and the
flight profile are the planning problem's. Measurements come from the SITL camera's frames (``--sensing
frames``, default) or from the ground truth through the sensor model (``--sensing simulated``); the summary's
errors are against the SITL's ground truth.

``--config FILE`` dry-runs the user's own config instead of a preset: its area, problem, planner, mission,
hand-over and sensing, against the built-in SITL with the vehicle's home at the config's start (the map's centre,
where the planning problem starts before a hand-over); what cannot be dry-run is replaced, one line each on
stderr (:func:`build_from_config`). ``--status HOST:PORT`` serves the operator's status page during the flight.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

_MAP_ORIGIN = (47.397742, 8.545594)
_HOME_ALT_M = 488.0
SUMMARY_KEYS = ("planner", "flavour", "waypoints", "measurements", "budget_s", "mission_time_s", "hover_wait_s",
                "initial_roi_trace", "final_roi_trace", "final_roi_rmse", "replan_ms_p50", "replan_ms_p95",
                "uploads", "upload_retries", "upload_failures", "log_dir")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument("--config", metavar="FILE",
                        help="dry-run this companion config (area, problem, planner, mission, sensing) instead of "
                             "a preset, home at its start; what cannot be dry-run is replaced and said so")
    parser.add_argument("--planner", default=None,
                        help="planner name (default auto: alphazero when installed, else greedy; with --config, "
                             "the config's)")
    parser.add_argument("--preset", default=None,
                        help="planning problem preset (benchmark, ablation; default benchmark)")
    parser.add_argument("--speedup", type=float, default=None,
                        help="simulation speed-up (default 10; with --connect, the vehicle's own, default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the ground truth, noise and planner")
    parser.add_argument("--field", help="ground-truth raster (.npy, .png, .tif) instead of a random field")
    parser.add_argument("--sensing", choices=("frames", "simulated"), default=None,
                        help="measurements from the SITL camera's frames (default; with --config, the config's "
                             "source) or the sensor model")
    parser.add_argument("--summary-json", help="also write the summary to this JSON file")
    parser.add_argument("--log-dir", help="state directory for the mission log (default: a new temp dir)")
    parser.add_argument("--fault", action="append", default=[],
                        help="a SITL fault spec (see docs/sitl.md), repeatable")
    parser.add_argument("--timeout", type=float, default=None,
                        help="give up after this many wall seconds (default: 3 × budget / speedup + 60)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--connect", metavar="URL",
                        help="fly against a vehicle you run (ArduPilot sim_vehicle.py, PX4 SITL) at this pymavlink "
                             "connection string instead of the built-in SITL; measurements are simulated from a "
                             "ground truth (--field or a random field of --seed); --speedup is the vehicle's")
    parser.add_argument("--operator", metavar="URL",
                        help="with --connect: the built-in operator starts the mission over this second "
                             "connection (ArduPilot: its second serial port, PX4: its GCS link); without it, "
                             "start the mission from your own ground station")
    parser.add_argument("--status", metavar="HOST:PORT",
                        help="serve the operator's status page here during the dry run (port 0: a free port; "
                             "the address is printed); an address other than loopback needs --status-token-file")
    parser.add_argument("--status-token-file", metavar="FILE",
                        help="the status page's token (status.token_file)")


def build(flavour: str, preset_name: str, planner: str, speedup: float, seed: int, field: str | None,
          sensing: str, log_dir: Path, faults: list[str] | None = None,
          overrides: dict[str, Any] | None = None) -> tuple[Any, Any]:
    """The SITL's config and the companion's config (as a mapping, before validation) for one dry run."""
    from mapping import GeoFrame
    from planning.config import to_mapping
    from planning.problem import preset
    from sitl import FaultConfig, SitlConfig

    problem = preset(preset_name)
    frame = GeoFrame(*_MAP_ORIGIN)
    home_lat, home_lon = frame.to_geodetic(problem.start_m[0], problem.start_m[1])
    log_dir.mkdir(parents=True, exist_ok=True)
    frames_dir = Path(tempfile.mkdtemp(prefix="frames-", dir=log_dir))
    sitl_config = SitlConfig(
        flavour=flavour, speedup=speedup, seed=seed, home=(home_lat, home_lon, _HOME_ALT_M),
        map_origin=_MAP_ORIGIN, grid_rows=problem.grid.rows, grid_cols=problem.grid.cols,
        resolution_m=problem.grid.resolution_m, field_path=field,
        frames_dir=str(frames_dir) if sensing == "frames" else None, camera=problem.camera,
        speed_m_s=problem.flight.max_speed_m_s, acceleration_m_s2=problem.flight.acceleration_m_s2,
        jerk_m_s3=problem.flight.jerk_m_s3,
        faults=FaultConfig.parse(faults or []))
    problem_map = {k: v for k, v in to_mapping(problem).items() if k not in ("grid", "start_m")}
    # The companion's time constants are real-time seconds; the simulated world runs `speedup` times faster,
    # so every one of them shrinks by the same factor (a 3 s heartbeat timeout is 3 simulated seconds).
    s = 1.0 / speedup
    config: dict[str, Any] = {
        "area": {"origin_lat_deg": _MAP_ORIGIN[0], "origin_lon_deg": _MAP_ORIGIN[1], "rows": problem.grid.rows,
                 "cols": problem.grid.cols, "resolution_m": problem.grid.resolution_m,
                 "min_altitude_m": min(problem.altitudes_m), "max_altitude_m": max(problem.altitudes_m)},
        "problem": problem_map,
        "planner": {"name": planner, "seed": seed},
        "link": {"connection": "udpout:127.0.0.1:1", "heartbeat_timeout_s": 3.0 * s, "mission_timeout_s": 1.5 * s,
                 "command_timeout_s": 1.5 * s, "reconnect_interval_s": 1.0 * s},
        "mission": {"end_timeout_s": 5.0 * s},
        # Only the keys the source reads (the others would be warned about).
        "sensing": {"source": sensing, "frame_timeout_s": 5.0 * s,
                    **({"frames_dir": str(frames_dir)} if sensing == "frames" else {"field": field,
                                                                                    "noise_seed": seed + 1})},
        "log": {"state_dir": str(log_dir), "resume": False, "statustext_interval_s": 1.0 * s},
        "status": {"listen": None},  # served only when asked (--status): tests fly many missions at once
    }
    for section, values in (overrides or {}).items():
        config[section] = {**config.get(section, {}), **values}
    return sitl_config, config

_SCALED = {"link": ("heartbeat_timeout_s", "mission_timeout_s", "command_timeout_s", "reconnect_interval_s"),
           "mission": ("end_timeout_s",), "sensing": ("frame_timeout_s",), "log": ("statustext_interval_s",)}
"""The companion's real-time constants, divided by the speed-up in a dry run (see :func:`build`)."""


def build_from_config(path: str, flavour: str, speedup: float, seed: int, log_dir: Path, *,
                      planner: str | None = None, sensing: str | None = None, field: str | None = None,
                      faults: list[str] | None = None, status_listen: str | None = None,
                      status_token_file: str | None = None) -> tuple[Any, dict[str, Any], list[str]]:
    """The SITL's config, the companion's config (a mapping) and one line per replaced key, for a dry run of the
    config file at ``path`` against the built-in SITL.

    Flown as written: ``area`` (its origin, rotation, grid, altitude limits, geofence), ``problem`` (budget,
    lattice, camera, GP, flight profile: the SITL flies and images with the same), ``planner``, ``mission``,
    ``handover``, ``limits``, the sensing source. The vehicle's home is the config's start, the map's centre.
    Replaced, and said so: the link (a serial port or the vehicle's address: the SITL on UDP loopback), the
    camera's frames directory (the SITL camera writes its own), the state directory (the dry run's own, never
    resumed), a signing key that cannot be read here, a hand-over the built-in operator cannot give (it starts
    the mission in AUTO), the status page (served at ``status_listen`` when given, with ``status_token_file`` or
    else the config's token file; not at all without it); the real-time constants are divided by the speed-up.
    ``planner``, ``sensing``, ``field``: the command line's overrides.
    """
    from companion.config import connection_problem, load_config
    from companion.link import load_signing_key
    from sitl import FaultConfig, SitlConfig

    config = load_config(path, check_files=False, build_planner=False)  # types and bounds; files once replaced
    data = config.as_mapping()
    notes: list[str] = []
    link, sens, log, handover = data["link"], data["sensing"], data["log"], data["handover"]
    kind = "a serial port" if connection_problem(link["connection"]) is None and \
        link["connection"].startswith("/") else "the vehicle's link"
    notes.append(f"link.connection {link['connection']}: {kind} cannot be dry-run; the built-in {flavour} SITL on "
                 f"UDP loopback instead")
    key = None
    if link["signing_key_file"] is not None:
        try:
            key = load_signing_key(link["signing_key_file"])
        except (OSError, ValueError) as exc:
            notes.append(f"link.signing_key_file {link['signing_key_file']}: cannot be read here "
                         f"({getattr(exc, 'strerror', None) or exc}); the dry run is unsigned")
            link["signing_key_file"] = None
    if planner is not None:
        data["planner"]["name"] = planner
    if sensing is not None:
        sens["source"] = sensing
    if field is not None:
        sens["field"] = field
    log_dir.mkdir(parents=True, exist_ok=True)
    frames_dir = None
    if sens["source"] == "frames":
        frames_dir = Path(tempfile.mkdtemp(prefix="frames-", dir=log_dir))
        notes.append(f"sensing.frames_dir {sens['frames_dir']}: frames from a real camera cannot be dry-run; the "
                     f"SITL camera's frames in {frames_dir} instead")
        sens["frames_dir"] = str(frames_dir)
    else:
        sens["frames_dir"] = None
    notes.append(f"log.state_dir {log['state_dir']}: the dry run logs to {log_dir} instead and never resumes")
    log.update({"state_dir": str(log_dir), "resume": False})
    if handover["trigger"] == "user_command" or handover["mode"] != "AUTO":
        notes.append(f"handover.trigger {handover['trigger']}, mode {handover['mode']}: the built-in operator "
                     f"starts the mission in AUTO; the dry run hands over in AUTO (trigger either)")
        handover.update({"trigger": "either", "mode": "AUTO"})
    if status_listen is None and data["status"]["listen"] is not None:
        notes.append(f"status.listen {data['status']['listen']}: the dry run serves the status page only with "
                     f"--status HOST:PORT")
    data["status"] = {"listen": status_listen, "token_file": status_token_file or data["status"]["token_file"]}
    for section, keys in _SCALED.items():
        for k in keys:
            data[section][k] = data[section][k] / speedup
    if speedup != 1.0:
        notes.append(f"{', '.join(f'{s}.{k}' for s, ks in _SCALED.items() for k in ks)}: divided by the "
                     f"speed-up ({speedup:g}), as simulated time runs {speedup:g}x faster")
    area, problem = config.area, config.problem
    home_lat, home_lon = area.frame.to_geodetic(problem.start_m[0], problem.start_m[1])
    sitl_config = SitlConfig(
        flavour=flavour, speedup=speedup, seed=seed, home=(home_lat, home_lon, _HOME_ALT_M),
        map_origin=(area.origin_lat_deg, area.origin_lon_deg), map_rotation_deg=area.rotation_deg,
        grid_rows=area.rows, grid_cols=area.cols, resolution_m=area.resolution_m, field_path=sens["field"],
        frames_dir=str(frames_dir) if frames_dir is not None else None, camera=problem.camera,
        speed_m_s=problem.flight.max_speed_m_s, acceleration_m_s2=problem.flight.acceleration_m_s2,
        jerk_m_s3=problem.flight.jerk_m_s3,
        faults=FaultConfig.parse(faults or []), signing_key=key)
    return sitl_config, data, notes


def fly(sitl_config: Any, config_map: dict[str, Any], *, progress: bool = False,
        timeout_s: float | None = None, during: Any = None, stop: Any = None,
        notifier: Any = None, until_landed: bool = False) -> tuple[dict[str, Any], Any]:
    """Run the SITL, the companion and the operator until the mission is done; ``(summary, service)``.

    ``during(service, sim, operator)`` is called every loop pass (tests inject faults there); ``stop()`` ends
    the run early when it returns true.
    """
    import numpy as np

    from companion.config import config_from_mapping
    from companion.operator import Operator
    from companion.sensing import FramesSource, SimulatedSource
    from companion.service import Service
    from sitl import Sitl

    sim = Sitl(sitl_config)
    endpoint = sim.start()
    operator = None
    bar = None
    status = None
    try:
        config_map = {**config_map, "link": {**config_map.get("link", {}), "connection": endpoint}}
        config = config_from_mapping(config_map, build_planner=False)  # the planner worker builds it
        status = _open_status(config)
        grid, camera = config.area.grid, config.problem.camera
        truth = np.asarray(sim.truth, dtype=np.float64)
        if config.sensing.source == "frames":
            assert config.sensing.frames_dir is not None
            source: Any = FramesSource(config.sensing.frames_dir, grid, config.area.frame, camera)
            source.truth = truth.ravel()
        else:
            source = SimulatedSource(grid, camera, truth, config.sensing.noise_seed)
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=round(config.problem.budget_s), unit="s", desc=f"{sitl_config.flavour} mission",
                       file=sys.stderr, leave=True, mininterval=0.5)

        def show(p: dict[str, Any]) -> None:
            if bar is not None:
                bar.n = min(bar.total, round(p["elapsed_s"]))
                bar.set_postfix(images=p["measurements"], roi=f"{p['roi_trace']:.1f}")
                bar.refresh()

        service = Service(config, source, on_progress=show, notifier=notifier,
                          header_extra={"sitl": {"flavour": sitl_config.flavour, "seed": sitl_config.seed,
                                                 "speedup": sitl_config.speedup}})
        if status is not None:
            status.attach(service.status_page)
        operator = Operator(endpoint, sitl_config.speedup)
        started = False
        limit = timeout_s if timeout_s is not None else 3 * config.problem.budget_s / sitl_config.speedup + 60

        def step() -> None:
            nonlocal started
            operator.step()
            if not started and service.state == "passive" and service.record.uploaded_waypoints > 0 \
                    and operator.profile is not None:
                operator.start_mission()
                started = True
            if during is not None:
                during(service, sim, operator)

        summary = service.run(until_done=True, max_wall_s=limit, on_step=step, stop=stop, until_landed=until_landed)
        if service.fatal_error is not None:
            raise ValueError(service.fatal_error)
        if service.stop_reason is not None:
            summary["error"] = service.stop_reason
        return summary, service
    finally:
        if bar is not None:
            bar.close()
        if operator is not None:
            operator.close()
        if status is not None:
            status.close()
        sim.stop()


def _open_status(config: Any) -> Any:
    """The status page's server when the config asks for one (``--status``), its address on stderr."""
    from companion.status.server import open_server

    status = open_server(config.status.listen, config.status.token_file)
    if status is not None:
        print(f"companion --sitl: status page at {status.url}", file=sys.stderr, flush=True)
    return status


def vehicle_home(connection: str, timeout_s: float = 60.0) -> tuple[float, float]:
    """The home (lat, lon) of the vehicle at ``connection``: its HOME_POSITION, asked for until it comes."""
    from companion.link import Link
    from companion.mav import MAV_CMD_REQUEST_MESSAGE, MAV_COMP_ID_AUTOPILOT1, MSG_HOME_POSITION
    from companion.profiles import profile_for

    link = Link(connection)
    target: tuple[int, int] | None = None
    next_ask = 0.0
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            for msg in link.poll(0.1):
                kind = msg.get_type()
                if kind == "HEARTBEAT" and target is None and msg.get_srcComponent() == MAV_COMP_ID_AUTOPILOT1 \
                        and profile_for(int(msg.autopilot)) is not None:
                    target = (msg.get_srcSystem(), MAV_COMP_ID_AUTOPILOT1)
                    link.set_system_id(target[0])
                elif kind == "HOME_POSITION" and target is not None and msg.get_srcSystem() == target[0] \
                        and (msg.latitude, msg.longitude) != (0, 0):
                    return msg.latitude / 1e7, msg.longitude / 1e7
            if time.monotonic() >= next_ask:
                next_ask = time.monotonic() + 1.0
                link.heartbeat()  # a UDP server (udpout: here) answers only peers it has heard
                if target is not None:
                    link.send(link.mav.command_long_encode(*target, MAV_CMD_REQUEST_MESSAGE, 0, MSG_HOME_POSITION,
                                                           0, 0, 0, 0, 0, 0))
    finally:
        link.close()
    heard = "no autopilot HEARTBEAT" if target is None else "no HOME_POSITION (no GPS fix yet?)"
    raise ValueError(f"--connect {connection}: {heard} in {timeout_s:g} s")


def build_external(connection: str, preset_name: str, planner: str, speedup: float, seed: int, field: str | None,
                   log_dir: Path, home: tuple[float, float]) -> dict[str, Any]:
    """The companion's config (as a mapping) for a dry run against an external vehicle whose home is ``home``:
    the preset's map placed so that home is its start position, simulated sensing."""
    from mapping import GeoFrame
    from planning.problem import preset

    problem = preset(preset_name)
    origin = GeoFrame(*home).to_geodetic(-problem.start_m[0], -problem.start_m[1])
    _, config = build("ardupilot", preset_name, planner, speedup, seed, field, "simulated", log_dir)
    config["area"] = {**config["area"], "origin_lat_deg": origin[0], "origin_lon_deg": origin[1]}
    config["link"] = {**config["link"], "connection": connection}
    config["sensing"] = {**config["sensing"], "field_seed": seed}
    return config


def fly_external(config_map: dict[str, Any], operator_url: str | None, *, progress: bool = False,
                 timeout_s: float | None = None, speedup: float = 1.0) -> tuple[dict[str, Any], Any]:
    """Fly ``config_map`` against the vehicle it names; the built-in operator on ``operator_url`` (or a person at
    a ground station) starts the mission. ``(summary, service)``."""
    from companion.config import config_from_mapping
    from companion.operator import Operator
    from companion.sensing import SimulatedSource
    from companion.service import Service

    config = config_from_mapping(config_map, build_planner=False)
    s = config.sensing
    source = SimulatedSource.from_settings(config.area.grid, config.problem.camera, s.field, s.field_seed,
                                           s.noise_seed)
    status = _open_status(config)
    service = Service(config, source, header_extra={"sitl": {"external": config.link.connection,
                                                             "speedup": speedup}})
    if status is not None:
        status.attach(service.status_page)
    operator = Operator(operator_url, speedup) if operator_url is not None else None
    if operator is None:
        print("companion --sitl: start the mission from your ground station once the companion has uploaded it "
              "(ArduPilot: GUIDED, arm, AUTO, MISSION_START; PX4: AUTO.MISSION, arm)", file=sys.stderr)
    started = False

    def step() -> None:
        nonlocal started
        if operator is None:
            return
        operator.step()
        if not started and service.state == "passive" and service.record.uploaded_waypoints > 0 \
                and operator.profile is not None:
            operator.start_mission()
            started = True

    limit = timeout_s if timeout_s is not None else 3 * config.problem.budget_s / speedup + 120
    try:
        summary = service.run(until_done=True, max_wall_s=limit, on_step=step, until_landed=True)
    finally:
        if operator is not None:
            operator.close()
        if status is not None:
            status.close()
    if service.fatal_error is not None:
        raise ValueError(service.fatal_error)
    if service.stop_reason is not None:
        summary["error"] = service.stop_reason
    return summary, service


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def run(args: argparse.Namespace) -> int:
    from planning.config import ConfigError

    log_dir = Path(args.log_dir) if args.log_dir else Path(tempfile.mkdtemp(prefix="companion-sitl-"))
    # The built-in SITL runs 10× by default; an external vehicle at its own speed, 1× unless told.
    speedup = args.speedup if args.speedup is not None else (1.0 if args.connect is not None else 10.0)
    preset, planner = args.preset or "benchmark", args.planner or "auto"
    status = {"listen": args.status, "token_file": args.status_token_file}
    try:
        t0 = time.monotonic()
        if args.connect is not None:
            if args.config is not None:
                raise ValueError("--config goes with the built-in SITL, not --connect")
            config_map = build_external(args.connect, preset, planner, speedup, args.seed, args.field,
                                        log_dir, vehicle_home(args.connect))
            config_map["status"] = status
            summary, _ = fly_external(config_map, args.operator, timeout_s=args.timeout, speedup=speedup)
        else:
            if args.operator is not None:
                raise ValueError("--operator goes with --connect (the built-in SITL has its own operator)")
            if args.config is not None:
                if args.preset is not None:
                    raise ValueError("--preset and --config: the config's area and problem are flown, choose one")
                sitl_config, config_map, notes = build_from_config(
                    args.config, args.flavour, speedup, args.seed, log_dir, planner=args.planner,
                    sensing=args.sensing, field=args.field, faults=args.fault, status_listen=args.status,
                    status_token_file=args.status_token_file)
                for note in notes:
                    print(f"companion --sitl: {note}", file=sys.stderr)
            else:
                sitl_config, config_map = build(args.flavour, preset, planner, speedup, args.seed, args.field,
                                                args.sensing or "frames", log_dir, args.fault)
                config_map["status"] = status
            summary, _ = fly(sitl_config, config_map, progress=not args.quiet, timeout_s=args.timeout)
    except (ConfigError, ValueError) as exc:
        print(f"companion --sitl: {exc}", file=sys.stderr)
        return 2
    summary["wall_s"] = round(time.monotonic() - t0, 2)
    width = max(len(k) for k in summary)
    for key in (*SUMMARY_KEYS, *(k for k in summary if k not in SUMMARY_KEYS)):
        print(f"{key:<{width}}  {_fmt(summary.get(key))}")
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if summary.get("state") == "done" and "error" not in summary else 1
