"""The service's loop pass at a large map: how long one ``Service.step`` takes while a mission is flown.

A whole dry run (built-in ArduPilot SITL stand-in, scripted operator, in this process) on a map of ``--rows`` ×
``--cols`` cells (default 50 × 60 = 3,000: a 72 MB covariance), with a checkpoint every ``--checkpoint-every``
images. Every pass of the companion's loop is timed (``time.perf_counter`` around ``Service.step``); the script
prints the p50, p99 and max of the passes, split into passes that fused an image, passes that wrote a checkpoint,
and the rest. A pass that fuses an image does the Kalman update of the whole covariance (O(N² k)); a checkpoint
pass only hands the map to the log's writer thread (:mod:`companion.missionlog`).

``--ref REV`` measures the same mission with the code of git revision ``REV`` too (checked out in a temporary
worktree, run in a subprocess), in the same run, so before/after are side by side on the same machine.

Run: ``python benchmarks/loop_pass.py [--rows 50 --cols 60] [--budget 120] [--speedup 5] [--ref e2ce799]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# The planner worker is spawned: it re-imports this file as __mp_main__ with _common's pruned sys.path.
sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402, F401, I001  (first: pins BLAS threads, un-shadows the packages)


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, round(q * len(s)) - 1))] if s else float("nan")


def measure(rows: int, cols: int, budget_s: float, speedup: float, checkpoint_every: int, seed: int) -> dict:
    from companion.commands.dryrun import build, fly
    from companion.service import Service

    with tempfile.TemporaryDirectory(prefix="loop-pass-") as tmp:
        sitl_config, config = build("ardupilot", "benchmark", "lawnmower", speedup, seed, None, "simulated",
                                    Path(tmp), [], {"problem": {"budget_s": budget_s},
                                                    "log": {"checkpoint_every": checkpoint_every},
                                                    "limits": {"memory_mb": 4 * rows * cols * rows * cols * 8 / 1e6
                                                               + 10}})
        sitl_config = dataclasses.replace(sitl_config, grid_rows=rows, grid_cols=cols)
        config["area"] = {**config["area"], "rows": rows, "cols": cols}
        passes: list[tuple[float, int, int]] = []  # (ms, images fused, checkpoints written)
        real_step = Service.step

        def timed(self: Service, timeout_s: float) -> None:
            m0 = self.record.measurements
            t0 = time.perf_counter()
            real_step(self, timeout_s)
            dt = (time.perf_counter() - t0) * 1e3
            m1 = self.record.measurements
            checkpoints = sum(1 for m in range(m0 + 1, m1 + 1) if m % checkpoint_every == 0)
            passes.append((dt, m1 - m0, checkpoints))

        Service.step = timed  # type: ignore[method-assign]
        try:
            summary, _ = fly(sitl_config, config)
        finally:
            Service.step = real_step  # type: ignore[method-assign]
    fused = [p[0] for p in passes if p[1] and not p[2]]
    ckpt = [p[0] for p in passes if p[2]]
    rest = [p[0] for p in passes if not p[1]]
    every = [p[0] for p in passes]
    return {"cells": rows * cols, "passes": len(passes), "measurements": summary["measurements"],
            "state": summary["state"],
            "all": {"p50_ms": _pct(every, 0.5), "p99_ms": _pct(every, 0.99), "max_ms": max(every)},
            "idle": {"n": len(rest), "p50_ms": _pct(rest, 0.5), "p99_ms": _pct(rest, 0.99),
                     "max_ms": max(rest, default=float("nan"))},
            "fusing": {"n": len(fused), "median_ms": statistics.median(fused) if fused else float("nan"),
                       "max_ms": max(fused, default=float("nan"))},
            "checkpoint": {"n": len(ckpt), "median_ms": statistics.median(ckpt) if ckpt else float("nan"),
                           "max_ms": max(ckpt, default=float("nan"))}}


def _run_ref(rev: str, argv: list[str]) -> dict:
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="loop-pass-ref-") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(root), "worktree", "add", "--detach", "-q", str(tree), rev], check=True)
        try:
            out = subprocess.run([sys.executable, str(Path(__file__).resolve()), *argv, "--json-only"],
                                 env={**os.environ, "PYTHONPATH": str(tree)}, cwd=str(tree), check=True,
                                 capture_output=True, text=True)
            return dict(json.loads(out.stdout.strip().splitlines()[-1]))
        finally:
            subprocess.run(["git", "-C", str(root), "worktree", "remove", "--force", str(tree)], check=False)


def _show(label: str, r: dict) -> None:
    a, i, f, c = r["all"], r["idle"], r["fusing"], r["checkpoint"]
    print(f"{label:>10}: {r['cells']} cells, {r['measurements']} images, {r['passes']} passes ({r['state']}); "
          f"all passes p50 {a['p50_ms']:.2f} ms, p99 {a['p99_ms']:.1f} ms, max {a['max_ms']:.0f} ms; "
          f"passes without an image p99 {i['p99_ms']:.1f} ms (max {i['max_ms']:.0f}); "
          f"fusing an image median {f['median_ms']:.0f} ms (n {f['n']}); "
          f"with a checkpoint median {c['median_ms']:.0f} ms, max {c['max_ms']:.0f} ms (n {c['n']})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=50)
    ap.add_argument("--cols", type=int, default=60)
    ap.add_argument("--budget", type=float, default=120.0)
    ap.add_argument("--speedup", type=float, default=5.0)
    ap.add_argument("--checkpoint-every", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ref", help="also measure git revision REV (before/after, side by side)")
    ap.add_argument("--json-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    argv = ["--rows", str(args.rows), "--cols", str(args.cols), "--budget", str(args.budget), "--speedup",
            str(args.speedup), "--checkpoint-every", str(args.checkpoint_every), "--seed", str(args.seed)]
    here = measure(args.rows, args.cols, args.budget, args.speedup, args.checkpoint_every, args.seed)
    if args.json_only:
        print(json.dumps(here))
        return
    results = {"this tree": here}
    if args.ref:
        results[args.ref] = _run_ref(args.ref, argv)
    for label, r in results.items():
        _show(label, r)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
