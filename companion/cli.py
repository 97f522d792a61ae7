"""The ``companion`` command line.

Each sub-command lives in its own module under :mod:`companion.commands`, imported only when it runs (start-up
stays fast and a broken optional part cannot stop the others). A command module provides
``add_arguments(parser)`` and ``run(args) -> int`` (the exit status). ``companion --sitl ...`` is the dry-run
mission (module ``companion.commands.dryrun``).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

# Planners and the Kalman map are single-threaded by design; two BLAS threads on two cores were measured
# 5–40× slower here. Set before numpy is imported by any command.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from companion import __version__  # noqa: E402

# name → (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("companion.commands.service", "run the onboard service from a YAML config"),
    "check-config": ("companion.commands.check_config", "validate a config file and explain it"),
    "sitl": ("companion.commands.sitl", "run the built-in MAVLink SITL stand-in"),
    "evaluate": ("companion.commands.evaluate", "compare planners in simulated missions"),
    "train": ("companion.commands.train", "train the learned planner by self-play"),
    "replay": ("companion.commands.replay", "render a mission log as figures and a report"),
    "retrain": ("companion.commands.retrain", "fine-tune the planner from mission logs"),
}
DRYRUN_MODULE = "companion.commands.dryrun"


def build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Adaptive informative path planning companion for MAVLink drones.",
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    parser.add_argument("--sitl", action="store_true",
                        help="fly a whole simulated mission against the built-in SITL stand-in")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Only the command being run is imported; the others are listed by name.
    chosen = next((a for a in argv if a in COMMANDS), None)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--sitl" in argv and not any(a in COMMANDS for a in argv):
        mod = importlib.import_module(DRYRUN_MODULE)
        parser = argparse.ArgumentParser(prog="companion --sitl", description="dry-run a mission against SITL")
        parser.add_argument("--sitl", action="store_true", help=argparse.SUPPRESS)
        mod.add_arguments(parser)
        return int(mod.run(parser.parse_args(argv)))
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    module, _ = COMMANDS[args.command]
    return int(importlib.import_module(module).run(args))


if __name__ == "__main__":
    sys.exit(main())
