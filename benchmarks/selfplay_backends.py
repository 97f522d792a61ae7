"""Self-play throughput, episodes/s, of the two backends of ``companion train`` on this machine, side by side.

The shipped recipe (``TrainConfig()`` defaults: 16 simulations, the 6-block network, benchmark preset) with a
freshly initialised network, ``--episodes`` episodes per iteration cut into tasks as ``companion train`` cuts
them (``ceil(episodes / (4 · workers))`` per task). Both executors are started first (their start-up is
reported apart: a run pays it once), then play one warm-up iteration each (workers import torch and build the
problem), then alternate: round ``j`` plays iteration ``j`` on ``local`` and then on ``ray`` (the very same
episodes: seeds come from (seed, iteration, index)), so load changes on the shared machine hit both alike. The
two results of every round are checked to be identical.

- ``local``: ``workers`` spawned processes (``multiprocessing``), as ``companion train --backend local``;
- ``ray``: a private ``ray.init(num_cpus=workers)``, one task per payload, the weights ``ray.put`` once per
  iteration, as ``companion train --backend ray``.

Ray's overhead = ``1 − median(ray / local episodes/s over rounds)``.
Run: ``python benchmarks/selfplay_backends.py [--episodes 24] [--rounds 4] [--workers 2] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

# The spawned local workers import this script again, with the sys.path that _common left: find it anyway.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: F401, E402, I001  (pins BLAS threads, un-shadows the packages)
import numpy as np  # noqa: E402

from planning.alphazero.model import new_model
from planning.alphazero.selfplay import EpisodeTask, generate_episodes, task_payload, weights_payload
from planning.alphazero.train import TrainConfig, search_config
from planning.backends import Executor, LocalExecutor, RayExecutor
from planning.problem import PlanningProblem


def _play(executor: Executor, problem: PlanningProblem, config: TrainConfig, weights: dict, iteration: int,
          episodes: int) -> tuple[float, list[dict]]:
    chunk = max(1, math.ceil(episodes / (4 * executor.workers)))
    tasks = [task_payload(EpisodeTask(problem.config, config.network, search_config(config, iteration),
                                      config.episode, config.engine, config.seed, iteration,
                                      tuple(range(s, min(s + chunk, episodes)))))
             for s in range(0, episodes, chunk)]
    t0 = time.perf_counter()
    out = [e for part in executor.map(generate_episodes, tasks, weights) for e in part]
    return time.perf_counter() - t0, out


def _same(a: list[dict], b: list[dict]) -> bool:
    return all(np.array_equal(x[k], y[k]) for x, y in zip(a, b, strict=True) for k in ("actions", "value"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", help="also write the figures here")
    args = parser.parse_args()

    config = TrainConfig()
    problem = PlanningProblem.from_preset("benchmark")
    weights = weights_payload(new_model(problem, config.network, config.seed).net.state_dict())
    t0 = time.perf_counter()
    local = LocalExecutor(args.workers)
    start_local = time.perf_counter() - t0
    t0 = time.perf_counter()
    ray = RayExecutor(workers=args.workers)
    start_ray = time.perf_counter() - t0
    executors: dict[str, Executor] = {"local": local, "ray": ray}
    warm = {name: _play(ex, problem, config, weights, 1000, args.episodes)[0] for name, ex in executors.items()}
    rounds: list[dict[str, float]] = []
    steps = 0
    try:
        for j in range(args.rounds):
            seconds, played = {}, {}
            for name, ex in executors.items():
                seconds[name], played[name] = _play(ex, problem, config, weights, j, args.episodes)
            if not _same(played["local"], played["ray"]):
                raise SystemExit(f"round {j}: the backends played different episodes")
            steps += sum(len(e["value"]) for e in played["local"])
            rounds.append({name: args.episodes / s for name, s in seconds.items()})
            print(f"round {j}: local {rounds[-1]['local']:.3f} episodes/s, ray {rounds[-1]['ray']:.3f} episodes/s",
                  flush=True)
    finally:
        local.close()
        ray.close()
    median = {name: statistics.median(r[name] for r in rounds) for name in executors}
    ratio = statistics.median(r["ray"] / r["local"] for r in rounds)
    result = {
        "episodes_per_round": args.episodes, "rounds": args.rounds, "workers": args.workers,
        "mean_steps_per_episode": steps / (args.episodes * args.rounds),
        "episodes_per_s": {name: [round(r[name], 3) for r in rounds] for name in executors},
        "median_episodes_per_s": {k: round(v, 3) for k, v in median.items()},
        "ray_over_local_median_ratio": round(ratio, 3), "ray_overhead": round(1.0 - ratio, 3),
        "startup_s": {"local": round(start_local, 2), "ray": round(start_ray, 2)},
        "warmup_iteration_s": {k: round(v, 2) for k, v in warm.items()},
        "python": platform.python_version(), "machine": platform.machine(),
    }
    print(f"\n{'backend':<8}{'episodes/s (median)':>21}{'start-up s':>12}{'warm-up iteration s':>21}")
    for name in executors:
        print(f"{name:<8}{median[name]:>21.3f}{result['startup_s'][name]:>12.2f}"
              f"{result['warmup_iteration_s'][name]:>21.2f}")
    print(f"ray / local, median over {args.rounds} paired rounds: {ratio:.3f} (Ray's overhead {1 - ratio:+.1%}); "
          f"identical episodes in every round")
    print(json.dumps(result))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
