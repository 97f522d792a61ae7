"""``companion run --config FILE``: the onboard service (what the systemd unit starts).

It validates the config (exit 2 with a one-line message naming the key on bad input), resumes an unfinished
mission found in the state directory, tells systemd it is ready once the link is up (``Type=notify``) and feeds
the watchdog from its loop. It serves the operator's status page (``status.listen``, :mod:`companion.status`),
bound before the service starts so that a taken port is an error on the ground. SIGTERM or SIGINT stop it
cleanly (exit 0): the planner worker is stopped, the mission log and the ``.tlog`` are closed; the mission stays
resumable.
"""

from __future__ import annotations

import argparse
import signal
import sys
from types import FrameType


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="the YAML config file (see systemd/companion.example.yaml)")
    parser.add_argument("--until-done", action="store_true",
                        help="exit once the mission is done and the vehicle has landed after its end action, "
                             "instead of waiting for the next flight")


def run(args: argparse.Namespace) -> int:
    from companion.config import config_warnings, load_config
    from companion.sensing import FramesSource, SimulatedSource
    from companion.service import Service
    from planning.config import ConfigError

    try:
        config = load_config(args.config, build_planner=False)  # the planner worker builds it
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    for warning in config_warnings(config):
        print(warning, file=sys.stderr)
    s = config.sensing
    grid, camera = config.area.grid, config.problem.camera
    source: SimulatedSource | FramesSource
    if s.source == "simulated":
        source = SimulatedSource.from_settings(grid, camera, s.field, s.field_seed, s.noise_seed)
    else:
        assert s.frames_dir is not None
        source = FramesSource(s.frames_dir, grid, config.area.frame, camera)
    status = None
    try:
        if config.status.listen is not None:  # bound first: a taken port is an error on the ground
            from companion.status.server import StatusServer

            status = StatusServer(config.status.listen, config.status.token_file)
        service = Service(config, source)
    except (OSError, ValueError) as exc:
        if status is not None:
            status.close()
        print(f"companion run: {exc}", file=sys.stderr)
        return 2
    if status is not None:
        status.attach(service.status_page)
        print(f"companion: status page at {status.url}", file=sys.stderr, flush=True)
    stopping = {"now": False}

    def stop(signum: int, _frame: FrameType | None) -> None:
        stopping["now"] = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    print(f"companion: mission log {service.log_dir}", file=sys.stderr, flush=True)
    try:
        summary = service.run(until_done=args.until_done, until_landed=True, stop=lambda: stopping["now"])
    finally:
        if status is not None:
            status.close()
    if service.fatal_error is not None:
        print(f"companion run: {service.fatal_error}", file=sys.stderr)
        return 2
    print(f"companion: {service.state}, {summary['measurements']} measurements, log {summary['log_dir']}",
          file=sys.stderr)
    return 0
