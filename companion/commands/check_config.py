"""``companion check-config FILE``: validate a service config and explain what it will do.

Exit status 0 when the file is valid (a short explanation is printed, and a warning line on stderr for each key
that has no effect), 2 with a one-line error naming the key otherwise.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from companion.config import CompanionConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="the YAML config file")


def explain(config: CompanionConfig) -> list[str]:
    """What the service will do with this config, in a few lines."""
    a, p = config.area, config.problem
    n = a.rows * a.cols
    lines = [
        f"link: {config.link.connection}, component {config.link.component_id}, "
        f"signing {'on' if config.link.signing_key_file else 'off'}",
        f"area: {a.rows} × {a.cols} cells of {a.resolution_m} m ({a.rows * a.resolution_m:g} × "
        f"{a.cols * a.resolution_m:g} m) from ({a.origin_lat_deg:.7f}, {a.origin_lon_deg:.7f}), rotated "
        f"{a.rotation_deg:g}°, altitudes {a.min_altitude_m:g}..{a.max_altitude_m:g} m"
        + (f", geofence of {len(a.geofence)} vertices" if a.geofence else ""),
        f"map: dense covariance {n} × {n} ≈ {n * n * 8 / 1e6:.1f} MB per copy",
        f"planner: {config.planner.name}, {config.planner.queue_depth} waypoint(s) queued ahead, lattice altitudes "
          f"{', '.join(f'{h:g}' for h in p.altitudes_m)} m, radius {p.radius_m:g} m",
        f"budget: {p.budget_s:g} s ({config.mission.reserve_s:g} s reserve), then {config.mission.end_action}",
        f"hand-over: {config.handover.trigger} in {config.handover.mode}"
        + (", first mission uploaded before take-off" if config.handover.preflight_upload else ""),
        f"sensing: {config.sensing.source}"
        + (f" from {config.sensing.frames_dir}" if config.sensing.source == "frames" else
           f" over {config.sensing.field or f'a random field (seed {config.sensing.field_seed})'}"),
        f"logs: {config.log.state_dir}/missions/, checkpoint every {config.log.checkpoint_every} measurements",
    ]
    return lines


def run(args: argparse.Namespace) -> int:
    from companion.config import config_warnings, load_config
    from planning.config import ConfigError

    try:
        config = load_config(args.file)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    for warning in config_warnings(config):
        print(warning, file=sys.stderr)
    print(f"{args.file}: valid")
    for line in explain(config):
        print(f"  {line}")
    return 0
