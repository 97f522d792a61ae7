"""``companion replay``: rebuild a mission from its log alone and render it for the field.

    companion replay LOG_DIR [--out DIR]

``LOG_DIR`` is a mission directory (``…/missions/<time>-<id>/``), its ``mission.log``, or a state directory
(``--log-dir`` of ``companion --sitl``) whose newest mission is replayed. ``DIR`` (default ``LOG_DIR/replay``)
receives ``map.png``, ``path.png``, ``metrics.png``, ``replanning.png``, ``budget.png``, ``report.json`` (the
summary keys of ``companion --sitl`` and the replay checks) and ``report.md`` (see :mod:`companion.replayreport`).
A log cut off mid-write is replayed up to its last whole record, with a warning on stderr.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, help="mission directory, mission.log, or a state dir (newest mission)")
    parser.add_argument("--out", type=Path, help="output directory (default: LOG_DIR/replay)")


def run(args: argparse.Namespace) -> int:
    from companion.missionlog import LogError, read_log
    from companion.replay import mission_dirs, replay
    from companion.replayreport import write_report

    try:
        found = mission_dirs(args.log)
        if len(found) > 1:
            print(f"companion replay: {args.log} holds {len(found)} missions; replaying the newest, {found[-1]}",
                  file=sys.stderr)
        rebuilt = replay(read_log(found[-1]))
    except LogError as exc:
        print(f"companion replay: {exc}", file=sys.stderr)
        return 2
    for warning in rebuilt.warnings:
        print(f"companion replay: warning: {warning}", file=sys.stderr)
    out: Path = args.out if args.out is not None else rebuilt.directory / "replay"
    try:
        report = write_report(rebuilt, out)
    except OSError as exc:
        print(f"companion replay: --out {out}: cannot write the report ({exc.strerror})", file=sys.stderr)
        return 2
    r = report["replay"]
    exact = "bit for bit" if r["checkpoint_difference"] == 0.0 else f"to {r['checkpoint_difference']:.2g} relative"
    print(f"{report['measurements']} images, ROI uncertainty {report['initial_roi_trace']} → "
          f"{report['final_roi_trace']}; map reproduced {exact} ({r['checkpoints_compared']} checkpoint(s))")
    print(f"wrote {out}/report.md, report.json and {len(r['figures'])} figures")
    return 0
