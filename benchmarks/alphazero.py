"""Learned-planner speed: network inference per engine against the compute floor, and whole replanning steps.

One thread everywhere (BLAS, torch, ONNX Runtime). For each network (the shipped model's architecture with the
``spatial`` encoding, and the paper's ``covariance`` encoding on the same map):

- ``params``, ``MMAC`` per evaluation (convolutions and linear layers);
- median time per call at batch 1 and at the search's leaf batch, for torch eager, TorchScript (traced,
  frozen) and ONNX Runtime;
- ``floor``: ``2 · MACs / (this core's float32 GFLOP/s)``, the GFLOP/s measured here on a 512³ matrix product.

Then whole ``alphazero`` replanning steps (median over mission states, benchmark preset): simulations ×
leaf batch × engine, with the shipped model (or ``--model FILE``).
Run: ``python benchmarks/alphazero.py [--model FILE] [--json FILE] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import _common  # noqa: F401, I001  (first: pins BLAS threads, un-shadows the packages)
import numpy as np
import torch
from _common import median_ms

from mapping import update
from planning.alphazero.features import FeatureEncoder
from planning.alphazero.inference import make_evaluator
from planning.alphazero.model import DEFAULT_MODEL, load_model, new_model
from planning.alphazero.network import Architecture, count_macs, parameter_count
from planning.planner import make_planner
from planning.problem import PlanningProblem, PlanningState

ENGINES = ("torch", "torchscript", "onnx")


def gflops() -> float:
    """float32 GFLOP/s of one core on a 512³ matrix product (best of a few)."""
    a = torch.randn(512, 512)
    b = torch.randn(512, 512)
    ms = median_ms(lambda: a @ b, min_time_s=0.3)
    return 2 * 512**3 / (ms * 1e-3) / 1e9


def network_rows(problem: PlanningProblem, arch: Architecture, name: str, batch: int, peak: float,
                 net: torch.nn.Module | None = None) -> list[dict[str, object]]:
    model_net = net if net is not None else new_model(problem, arch, seed=0).net
    encoder = FeatureEncoder(problem, arch.encoding, prior=arch.prior_planes)
    x1 = encoder.encode_state(problem.initial_state())[None]
    macs = count_macs(model_net, torch.from_numpy(x1))
    rows = []
    for engine in ENGINES:
        evaluator = make_evaluator(model_net, encoder.shape, engine)  # type: ignore[arg-type]
        for b in sorted({1, batch}):
            xb = np.repeat(x1, b, axis=0)
            ms = median_ms(lambda xb=xb, ev=evaluator: ev(xb), min_time_s=0.3, min_repeats=5)  # type: ignore[misc]
            floor = 2 * macs * b / (peak * 1e9) * 1e3
            rows.append({"network": name, "encoding": arch.encoding, "input": "×".join(map(str, encoder.shape)),
                         "params": parameter_count(model_net), "mmac": round(macs / 1e6, 2), "engine": engine,
                         "batch": b, "ms_per_call": round(ms, 3), "ms_per_eval": round(ms / b, 3),
                         "floor_ms_per_eval": round(floor / b, 3), "x_floor": round(ms / floor, 2)})
    return rows


def mission_states(problem: PlanningProblem, count: int) -> list[PlanningState]:
    """States along a simulated lawnmower-like sweep: varied beliefs, positions and budgets."""
    rng = np.random.default_rng(0)
    truth = rng.uniform(0, 1, problem.grid.n_cells)
    state = problem.initial_state()
    out = [state]
    actions = rng.choice(problem.lattice.size, size=count - 1, replace=False)
    for a in actions:
        model = problem.action_model(int(a))
        belief = update(state.belief, model, model.simulate(truth, rng))
        state = state.advanced(belief, problem.lattice.position(int(a)), 3.0)
        out.append(state)
    return out


def replanning_rows(problem: PlanningProblem, settings: list[dict[str, object]]) -> list[dict[str, object]]:
    """Median plan() time per setting, and ``reuse``: the share of a search's simulations that went below the
    action it chose, i.e. the most a tree kept for the next step could have saved."""
    states = mission_states(problem, 12)
    rows = []
    for s in settings:
        planner = make_planner("alphazero", problem, s)
        planner.plan(states[0], np.random.default_rng(0))
        times = []
        for _ in range(3):
            for st in states:
                t0 = time.perf_counter()
                planner.plan(st, np.random.default_rng(0))
                times.append((time.perf_counter() - t0) * 1e3)
        shares = []
        for st in states:
            root = planner.search.root(st)  # type: ignore[attr-defined]
            planner.search.run(root, np.random.default_rng(0))  # type: ignore[attr-defined]
            shares.append(float(root.child_n.max() / root.child_n.sum()))
        rows.append({**{k: v for k, v in s.items() if k != "model"}, "p50_ms": round(statistics.median(times), 2),
                     "p95_ms": round(float(np.percentile(times, 95)), 2),
                     "reuse": round(float(np.mean(shares)), 3)})
    return rows


def _table(rows: list[dict[str, object]]) -> str:
    keys = list(rows[0])
    widths = [max(len(k), *(len(str(r[k])) for r in rows)) for k in keys]
    lines = ["  ".join(k.rjust(w) for k, w in zip(keys, widths, strict=True))]
    lines += ["  ".join(str(r[k]).rjust(w) for k, w in zip(keys, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="also write the rows as JSON to this file")
    parser.add_argument("--quick", action="store_true", help="skip the covariance network and most settings")
    parser.add_argument("--model", help="model file (default: the shipped one)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    problem = PlanningProblem.from_preset("benchmark")
    peak = gflops()
    print(f"one core: {peak:.1f} GFLOP/s float32 (512³ matmul), {platform.processor() or platform.machine()}")
    model_path = args.model or (str(DEFAULT_MODEL) if DEFAULT_MODEL.is_file() else None)
    shipped = load_model(model_path) if model_path else None
    arch = shipped.config.architecture if shipped else Architecture()
    nets = network_rows(problem, arch, "shipped" if shipped else "default", 4, peak,
                        shipped.net if shipped else None)
    if not args.quick:
        nets += network_rows(problem, Architecture(encoding="covariance", downsample=2, channels=8), "paper-input",
                             4, peak)
    print(_table(nets))
    replans: list[dict[str, object]] = []
    if shipped:
        grid = [{"model": model_path, "simulations": n, "batch_size": b, "engine": e} for n in (8, 16, 32)
                for b in (1, 4) for e in ENGINES]
        if args.quick:
            grid = [g for g in grid if g["simulations"] == 16]
        replans = replanning_rows(problem, grid)
        print()
        print(_table(replans))
    else:
        print(f"\nno shipped model at {DEFAULT_MODEL}: replanning steps not measured")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"gflops": peak, "networks": nets, "replanning": replans}, f, indent=1)


if __name__ == "__main__":
    main()
