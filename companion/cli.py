"""The ``companion`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from companion import __version__

SUBCOMMANDS = {
    "run": "run the onboard service from a YAML config (not yet available)",
    "check-config": "validate a config file and explain it (not yet available)",
    "sitl": "run the built-in MAVLink SITL stand-in (not yet available)",
    "evaluate": "compare planners in simulated missions (not yet available)",
    "train": "train the learned planner by self-play (not yet available)",
    "replay": "render a mission log (not yet available)",
    "retrain": "fine-tune the planner from mission logs (not yet available)",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Adaptive informative path planning companion for MAVLink drones.",
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    print(f"companion: '{args.command}' is not available yet in {__version__}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
