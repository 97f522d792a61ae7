"""The test suite N times in a row with a CPU hog on the second core: the record that timing tests do not flake.

A hog process (``while True: pass``) is pinned with ``os.sched_setaffinity`` to the last CPU for the whole run;
pytest runs ``--runs`` times with the arguments given after ``--`` (default: the suite as README runs it). Each
run's exit status, counts and wall time are printed as it ends and written to ``--json``; failures are listed
with their test ids and messages, and a failing run's whole pytest output is kept beside ``--json``
(``FILE.runK.txt``: the tracebacks); ``--json`` is rewritten after every run (with the commit), so a record cut
short keeps the runs it made. The machine's load average before and after is printed too (a shared machine: say
what else was running).

``--resume`` carries on a record cut short (the ``--json`` of the same commit, no local changes): its runs
count, and the next run is numbered after them, up to ``--runs`` in all.

Run: ``python benchmarks/suite_under_load.py --runs 20 [--json FILE] [--resume] [-- tests/sitl -x]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

_SUMMARY = re.compile(r"(\d+) (passed|failed|skipped|deselected|error|errors)")


def _hog(cpu: int) -> subprocess.Popen[bytes]:
    code = f"import os\nos.sched_setaffinity(0, {{{cpu}}})\nwhile True:\n    pass\n"
    return subprocess.Popen([sys.executable, "-c", code])


def main() -> None:
    argv = sys.argv[1:]
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-hog", action="store_true", help="the same runs without the hog (the baseline)")
    ap.add_argument("--resume", action="store_true", help="carry on the --json record of this commit")
    args = ap.parse_args(argv)
    if args.resume and not (args.json and args.json.is_file()):
        ap.error(f"--resume needs --json naming an existing record, got {args.json}")
    root = Path(__file__).resolve().parents[1]
    cpus = sorted(os.sched_getaffinity(0))
    hog = None if args.no_hog else _hog(cpus[-1])
    results: list[dict[str, object]] = []
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                            text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                capture_output=True, text=True).stdout.strip())
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if args.resume:
        old = json.loads(args.json.read_text())
        if old.get("commit") != commit or old.get("dirty") or dirty or old.get("pytest_args") != extra \
                or old.get("hog") != (hog is not None):
            if hog is not None:
                hog.kill()
            ap.error(f"--resume: {args.json} is a record of commit {old.get('commit')} (changes: "
                     f"{old.get('dirty')}, args {old.get('pytest_args')}, hog {old.get('hog')}); this is {commit} "
                     f"(changes: {dirty}, args {extra}, hog {hog is not None}): start a new record")
        results, started = list(old["runs"]), f"{old['started']} (resumed {started})"

    def write() -> None:
        if args.json:
            args.json.write_text(json.dumps({"commit": commit, "dirty": dirty, "started": started,
                                             "cpus": len(cpus), "hog": hog is not None, "pytest_args": extra,
                                             "runs": results}, indent=1))
    print(f"load average before: {os.getloadavg()}; hog on CPU {None if hog is None else cpus[-1]}", flush=True)
    try:
        for k in range(len(results), args.runs):
            t0 = time.monotonic()
            p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra], cwd=root,
                               capture_output=True, text=True)
            wall = time.monotonic() - t0
            tail = p.stdout.strip().splitlines()[-1] if p.stdout.strip() else ""
            counts = {kind: int(n) for n, kind in _SUMMARY.findall(tail)}
            lines = [line for line in p.stdout.splitlines() if line.startswith(("FAILED ", "ERROR "))]
            failed = [line.split(" ")[1] for line in lines]
            results.append({"run": k + 1, "rc": p.returncode, "wall_s": round(wall, 1), "counts": counts,
                            "failed": failed, "failures": lines})
            if p.returncode != 0 and args.json:
                args.json.with_name(f"{args.json.name}.run{k + 1}.txt").write_text(p.stdout + p.stderr)
            write()
            print(f"run {k + 1}/{args.runs}: rc {p.returncode}, {tail} ({wall:.0f} s)", flush=True)
            for line in lines:
                print(f"    {line}", flush=True)
    finally:
        if hog is not None:
            hog.kill()
    green = sum(1 for r in results if r["rc"] == 0)
    walls = [float(r["wall_s"]) for r in results]  # type: ignore[arg-type]
    median = statistics.median(walls) if walls else float("nan")
    print(f"{green} of {len(results)} runs green (commit {commit}{' + changes' if dirty else ''}); median wall "
          f"{median:.0f} s; load average after: {os.getloadavg()}")
    write()


if __name__ == "__main__":
    main()
