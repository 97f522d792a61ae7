"""``companion sitl``: run the built-in MAVLink SITL stand-in (a simulated ArduPilot or PX4 multicopter).

Example::

    companion sitl --flavour px4 --endpoint udpout:127.0.0.1:14550 --speedup 10 --seed 3 \\
        --frames-dir /tmp/frames --fault loss=10 --fault mode-change=60

Every received command is logged at info level. The process prints ``SITL READY <client endpoint>`` on stdout
once the link is bound, then runs until interrupted (or for ``--duration`` simulation seconds).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from dataclasses import replace
from types import FrameType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sitl import SitlConfig


def _floats(text: str, count: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise ValueError(f"sitl: {what} must be {count} comma-separated numbers, got {text!r}")
    return values


def _grid(text: str) -> tuple[int, int]:
    rows, sep, cols = text.lower().partition("x")
    if not sep or not rows.isdigit() or not cols.isdigit():
        raise ValueError(f"sitl: --grid must look like ROWSxCOLS (e.g. 15x15), got {text!r}")
    return int(rows), int(cols)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--flavour", choices=("ardupilot", "px4"), default="ardupilot",
                        help="autopilot to imitate (default: ardupilot)")
    parser.add_argument("--endpoint", default="udpout:127.0.0.1:14550",
                        help="vehicle end of the link: udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT "
                             "(default: udpout:127.0.0.1:14550, like ArduPilot's SITL towards a GCS)")
    parser.add_argument("--speedup", type=float, default=1.0, help="simulation speed relative to real time")
    parser.add_argument("--seed", type=int, default=0, help="seed of the ground truth, camera noise and faults")
    parser.add_argument("--home", default=None, metavar="LAT,LON,ALT",
                        help="home position (degrees, degrees, metres AMSL)")
    parser.add_argument("--origin", default=None, metavar="LAT,LON",
                        help="south-west corner of the map (default: home)")
    parser.add_argument("--rotation", type=float, default=0.0, metavar="DEG",
                        help="map x axis, degrees counter-clockwise from east")
    parser.add_argument("--grid", default="15x15", metavar="ROWSxCOLS", help="map cells (default 15x15)")
    parser.add_argument("--resolution", type=float, default=2.5, metavar="M", help="cell side in metres")
    parser.add_argument("--field", default=None, metavar="FILE",
                        help="ground-truth raster (.npy, .png, .tif); default: a seeded random field")
    parser.add_argument("--frames-dir", default=None, metavar="DIR", help="write camera frames here")
    parser.add_argument("--image-px", type=int, default=64, metavar="N", help="frame width and height in pixels")
    parser.add_argument("--speed", type=float, default=2.0, metavar="M_S", help="top speed of a leg")
    parser.add_argument("--accel", type=float, default=2.0, metavar="M_S2", help="acceleration of a leg")
    parser.add_argument("--jerk", type=float, default=None, metavar="M_S3",
                        help="jerk limit of a leg (S-curves, as ArduCopter's WP_JERK); default: none (trapezoids)")
    parser.add_argument("--gps-delay", type=float, default=2.0, metavar="S",
                        help="simulation seconds before the position estimate is valid")
    parser.add_argument("--epoch-unix", type=float, default=None, metavar="S",
                        help="Unix time at boot (default: now); pin it for repeatable timestamps")
    parser.add_argument("--fault", action="append", default=[], metavar="SPEC",
                        help="loss=PCT, latency=S, duplicate=PCT, drop=AT:DURATION, mode-change=AT, "
                             "reject-upload[=N], lose-final-ack[=N], gps-glitch=AT:DURATION:NORTH:EAST, "
                             "unknown-param=NAME (repeatable; times in simulation seconds)")
    parser.add_argument("--signing-key", default=None, metavar="FILE",
                        help="MAVLink 2 signing: a file with the 32-byte key as 64 hex digits, or a passphrase "
                             "(its SHA-256 is the key, as MAVProxy's); unsigned incoming messages are dropped")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after this many simulation seconds")
    parser.add_argument("--quiet", action="store_true", help="log warnings only")


def config_from_args(args: argparse.Namespace) -> SitlConfig:
    """The :class:`sitl.SitlConfig` for parsed arguments (raises ``ValueError`` with a one-line message)."""
    from sitl import FaultConfig, SitlConfig

    rows, cols = _grid(args.grid)
    config = SitlConfig(flavour=args.flavour, endpoint=args.endpoint, speedup=args.speedup, seed=args.seed,
                        map_rotation_deg=args.rotation, grid_rows=rows, grid_cols=cols,
                        resolution_m=args.resolution, field_path=args.field, frames_dir=args.frames_dir,
                        image_px=args.image_px, speed_m_s=args.speed, acceleration_m_s2=args.accel,
                        jerk_m_s3=args.jerk,
                        gps_fix_delay_s=args.gps_delay, epoch_unix_s=args.epoch_unix,
                        faults=FaultConfig.parse(args.fault))
    if args.home is not None:
        lat, lon, alt = _floats(args.home, 3, "--home")
        config = replace(config, home=(lat, lon, alt))
    if args.signing_key is not None:
        from companion.link import load_signing_key

        try:
            key = load_signing_key(args.signing_key)
        except OSError as exc:
            raise ValueError(f"--signing-key {args.signing_key}: cannot be read ({exc.strerror})") from None
        config = replace(config, signing_key=key)
    if args.origin is not None:
        lat, lon = _floats(args.origin, 2, "--origin")
        config = replace(config, map_origin=(lat, lon))
    return config


def run(args: argparse.Namespace) -> int:
    from sitl import Sitl

    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(levelname)s %(message)s")
    try:
        sim = Sitl(config_from_args(args))
        endpoint = sim.open()
    except (ValueError, OSError) as exc:
        print(f"companion sitl: {str(exc).removeprefix('sitl: ')}", file=sys.stderr)
        return 2
    print(f"SITL READY {endpoint}", flush=True)
    done = threading.Event()

    def _stop(_signum: int, _frame: FrameType | None) -> None:
        done.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    sim.start()
    try:
        while not done.wait(0.05):
            if args.duration is not None and sim.time_s >= args.duration:
                break
    finally:
        sim.stop()
        logging.getLogger("sitl").info("sitl: stopped at t=%.1f s after %d steps", sim.time_s, sim.steps)
    return 0
