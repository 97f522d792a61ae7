"""The learned planner at scale: replanning time and peak memory on 15×15 / 150 s and 40×40 / 600 s maps.

Every (code version, map, planner) runs in a fresh Python process with BLAS, OpenMP and ONNX Runtime on one
thread, which flies ``--missions`` missions of the evaluation harness (:func:`planning.evaluation.run_mission`,
random fields of seed 1, the planner's wall-clock charged to the budget as in ``companion evaluate``) and
reports:

- ``p50_ms`` / ``p90_ms``: wall time per replanning call (every call of every mission);
- ``cpu_p50_ms``: the process CPU time per call (less inflated than the wall time when the machine is shared);
- ``peak_mb``: the process's peak resident memory (``ru_maxrss``): interpreter, libraries, the model, the
  beliefs the harness keeps and the planner's search trees, i.e. what the planner costs a process that flies;
- ``roi_trace``: the final ROI trace (mean over the missions), ``images``.

``--ref REV`` runs the same measurements on git revision ``REV`` (the "before") in a temporary worktree,
interleaved with this tree's, and prints both side by side.

``--variant LABEL=JSON`` (repeatable) adds a row per map for the learned planner with those settings (e.g. a
model being trained: ``mix='{"model": "runs/mix2/model.pt"}'``), measured in this tree only.

``--profile`` also prints, per run, the ``tracemalloc`` peak of one ``plan()`` on a mid-mission state and the
``cProfile`` top functions of 8 ``plan()`` calls (wall-clock based: on a shared machine, read the ratios).

Run: ``python benchmarks/planner_scale.py [--ref REV] [--missions N] [--maps 15,40] [--variant LABEL=JSON]
[--json FILE] [--profile]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import _common  # first: pins BLAS threads, un-shadows the packages

REPO = Path(__file__).resolve().parents[1]
MAPS = {15: 150.0, 40: 600.0}
"""Cells a side → budget, s (cells of 2.5 m, the benchmark preset otherwise)."""
PLANNERS = ("alphazero", "greedy")

# Runs in the child process against either code version: it uses only interfaces both have.
CHILD = r"""
import json, resource, sys, time
import numpy as np
from dataclasses import replace
from mapping.grid import Grid
from planning.evaluation import EvaluationSettings, repetitions, run_mission
from planning.planner import make_planner
from planning.problem import PlanningProblem, preset

args = json.loads(sys.argv[1])
problem = PlanningProblem(replace(preset("benchmark"), grid=Grid(args["cells"], args["cells"], 2.5),
                                  budget_s=args["budget_s"]))
inner = make_planner(args["planner"], problem, args.get("settings") or None)
cpu = []

class Timed:
    name, action_space = inner.name, getattr(inner, "action_space", "continuous")

    def plan(self, state, rng):
        t0 = time.process_time()
        try:
            return inner.plan(state, rng)
        finally:
            cpu.append(time.process_time() - t0)

settings = EvaluationSettings()
missions = [run_mission(problem, Timed(), rep, settings, time.perf_counter)
            for rep in repetitions(problem, 1, args["missions"], settings)]
wall = np.array([t for m in missions for t in m.planning_s]) * 1e3
if args["profile"]:  # where one replanning step's memory and time go, on states of the first mission
    import cProfile, io, pstats, tracemalloc
    from mapping import update
    rng, truth = np.random.default_rng(0), next(repetitions(problem, 1, 1, settings)).truth.ravel()
    state, states = problem.initial_state(), []
    for _ in range(8):
        target = inner.plan(state, rng).waypoints_m[0]
        model = problem.measurement_model(target)
        state = state.advanced(update(state.belief, model, model.simulate(truth, rng)), target,
                               float(problem.cost_s(state.position_m, np.asarray(target))))
        states.append(state)
    tracemalloc.start()
    inner.plan(states[-1], rng)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    profile = cProfile.Profile()
    profile.enable()
    for s in states:
        inner.plan(s, rng)
    profile.disable()
    text = io.StringIO()
    pstats.Stats(profile, stream=text).sort_stats("tottime").print_stats(8)
    lines = [l for l in text.getvalue().splitlines() if l.strip()]
    start = next(i for i, l in enumerate(lines) if l.lstrip().startswith("ncalls"))
    print(f"tracemalloc peak of one plan(): {peak / 1e6:.1f} MB; cProfile of {len(states)} plan() calls:",
          file=sys.stderr)
    print("\n".join(lines[start:]), file=sys.stderr)
print(json.dumps({"p50_ms": float(np.percentile(wall, 50)), "p90_ms": float(np.percentile(wall, 90)),
                  "cpu_p50_ms": float(np.percentile(np.array(cpu) * 1e3, 50)),
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "roi_trace": float(np.mean([m.steps[-1].metrics.roi_trace for m in missions])),
                  "images": float(np.mean([m.waypoints for m in missions])), "calls": int(wall.size)}))
"""


def measure(tree: Path, cells: int, planner: str, missions: int, profile: bool,
            settings: dict[str, object] | None = None) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    payload = json.dumps({"cells": cells, "budget_s": MAPS[cells], "planner": planner, "missions": missions,
                          "profile": profile, **({"settings": settings} if settings else {})})
    done = subprocess.run([sys.executable, "-c", CHILD, payload], env=env, cwd=tree, capture_output=True, text=True,
                          check=False)
    if done.returncode != 0:
        raise SystemExit(f"planner_scale: {planner} at {cells}×{cells} in {tree} failed:\n{done.stderr[-2000:]}")
    if profile:
        print(f"--- {planner} {cells}×{cells}, {tree}:\n{done.stderr}", flush=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _revision(tree: Path) -> str:
    out = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                         check=False)
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True, check=False).stdout.strip()
    return out.stdout.strip() + ("+changes" if dirty else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ref", help="git revision to measure as 'before', side by side")
    parser.add_argument("--missions", type=int, default=2, help="missions per map and planner (default 2)")
    parser.add_argument("--maps", default="15,40", help="cells a side, comma-separated: 15 and/or 40")
    parser.add_argument("--variant", action="append", default=[], metavar="LABEL=JSON", type=_common.variant_arg,
                        help="also the learned planner with these settings, in this tree (repeatable)")
    parser.add_argument("--json", help="also write the rows as JSON to this file")
    parser.add_argument("--profile", action="store_true",
                        help="also print each run's tracemalloc peak of one plan() and a cProfile of 8 plan() calls")
    args = parser.parse_args()
    maps = [int(m) for m in args.maps.split(",")]
    bad = [m for m in maps if m not in MAPS]
    if bad or args.missions < 1:
        raise SystemExit(f"planner_scale: --maps takes {', '.join(map(str, MAPS))} (got {args.maps}); "
                         f"--missions must be ≥ 1 (got {args.missions})")
    variants: list[tuple[str, dict[str, object]]] = args.variant
    with tempfile.TemporaryDirectory(prefix="planner-scale-") as tmp:
        trees = [("this", REPO)]
        if args.ref:
            ref_tree = Path(tmp) / "ref"
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--quiet", str(ref_tree), args.ref],
                           check=True)
            trees.insert(0, ("ref", ref_tree))
        try:
            rows = []
            labels = {label: f"{label} {_revision(tree)}" for label, tree in trees}
            for cells in maps:
                for planner in PLANNERS:
                    for label, tree in trees:
                        r = measure(tree, cells, planner, args.missions, args.profile)
                        rows.append({"code": labels[label], "map": f"{cells}×{cells}/{MAPS[cells]:g}s",
                                     "planner": planner, **{k: round(v, 1) for k, v in r.items()}})
                        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
                for label, settings in variants:
                    r = measure(REPO, cells, "alphazero", args.missions, args.profile, settings)
                    rows.append({"code": labels["this"], "map": f"{cells}×{cells}/{MAPS[cells]:g}s",
                                 "planner": label, **{k: round(v, 1) for k, v in r.items()}})
                    print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        finally:
            if args.ref:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(ref_tree)], check=False)
    print(f"one thread (BLAS, OpenMP, ONNX Runtime); {args.missions} mission(s) per row, seed 1; "
          f"load average at the end {os.getloadavg()[0]:.1f}")
    keys = ["code", "map", "planner", "p50_ms", "p90_ms", "cpu_p50_ms", "peak_mb", "roi_trace", "images", "calls"]
    widths = [max(len(k), *(len(str(r[k])) for r in rows)) for k in keys]
    print("  ".join(k.rjust(w) for k, w in zip(keys, widths, strict=True)))
    for r in rows:
        print("  ".join(str(r[k]).rjust(w) for k, w in zip(keys, widths, strict=True)))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
