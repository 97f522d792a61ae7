"""The self-play training loop of ``companion train``: one run directory, iteration after iteration.

``DIR`` after iteration ``i`` (every file written atomically, so a kill at any moment loses at most the
iteration in progress)::

    run.yaml                  the preset and the full resolved recipe (a resumed run reads it back)
    episodes/iter_000i.npz    the iteration's self-play samples (kept for the replay window)
    timing/iter_000i.json     the iteration's wall-clock figures, backend and workers
    checkpoints/iter_000i.pt  the network after training on iteration i (a model file), with the metric rows
    model.pt                  the latest network: pass it to the planner (``planner: {alphazero: {model: …}}``)
    metrics.csv, metrics.json losses, mean return, final ROI trace, episodes/s, … per iteration
    curves.png                the training curves

A resumed run continues after the newest checkpoint; a finished iteration's episodes are reused, not replayed.
Resuming needs only ``run.yaml`` and the newest checkpoint: episode files of the replay window that are missing
(a run copied without them) are left out of the window, with one line saying so.
Results do not depend on the backend or on ``workers``: episode ``i`` of iteration ``k`` draws its randomness
from ``(seed, k, i)`` and results are kept in episode order (:mod:`planning.backends`). The model files hold
only what is so determined (no wall-clock figure, no output path), so the same arguments give the same
``model.pt``, byte for byte, on either backend; timings live in ``timing/`` and the metrics files.

The numerics (schedules, window, loss, SGD) are :mod:`planning.alphazero.train`; the episodes are
:mod:`planning.alphazero.selfplay`. This module owns the files, the worker processes and the clocks.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from planning.alphazero.train import TrainConfig, training_problem

EPISODE_KEYS = ("features", "valid", "policy", "value")
TIMING_KEYS = ("selfplay_s", "train_s", "episodes_per_s", "wall_s", "backend", "workers")
"""Metric columns that depend on the machine, not on the arguments: kept out of the model files."""


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


def _atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """``write(tmp_path)``, then rename over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    write(tmp)
    os.replace(tmp, path)


def _write_text(path: Path, text: str) -> None:
    _atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def _load_yaml(path: Path) -> Any:
    import yaml

    try:
        return yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except OSError as exc:
        raise ValueError(f"config file {path}: cannot be read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"config file {path}: not valid YAML ({str(exc).splitlines()[0]})") from None


class RunDir:
    """One training run directory."""

    def __init__(self, out: Path) -> None:
        self.out = out

    def episodes_path(self, i: int) -> Path:
        return self.out / "episodes" / f"iter_{i:04d}.npz"

    def checkpoint_path(self, i: int) -> Path:
        return self.out / "checkpoints" / f"iter_{i:04d}.pt"

    def timing_path(self, i: int) -> Path:
        return self.out / "timing" / f"iter_{i:04d}.json"

    def timing(self, i: int) -> dict[str, Any]:
        """Iteration ``i``'s wall-clock figures (empty when not recorded)."""
        path = self.timing_path(i)
        return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}

    def last_checkpoint(self) -> int | None:
        folder = self.out / "checkpoints"
        found = sorted(int(p.stem.split("_")[1]) for p in folder.glob("iter_*.pt")) if folder.is_dir() else []
        return found[-1] if found else None


def save_episodes(path: Path, episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Write one iteration's episodes as one ``.npz``; returns the arrays written."""
    import numpy as np

    arrays = {k: np.concatenate([e[k] for e in episodes]) for k in EPISODE_KEYS}
    arrays["lengths"] = np.array([len(e["value"]) for e in episodes], dtype=np.int64)
    arrays["initial_roi_trace"] = np.array([e["initial_roi_trace"] for e in episodes])
    arrays["final_roi_trace"] = np.array([e["final_roi_trace"] for e in episodes])

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)  # type: ignore[arg-type]  # numpy stubs: ** may reach allow_pickle

    _atomic_write(path, write)
    return arrays


def load_episodes(path: Path) -> dict[str, Any]:
    import numpy as np

    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] for r in rows]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), constrained_layout=True)
    axes[0, 0].plot(it, [r["loss_value"] for r in rows], label="value (V − v)²/s²")
    axes[0, 0].plot(it, [r["loss_policy"] for r in rows], label="policy −πᵀ log p")
    axes[0, 0].set_title("training losses")
    axes[0, 0].legend()
    axes[0, 1].plot(it, [r["mean_return"] for r in rows])
    axes[0, 1].set_title("mean self-play return V(s₀)")
    axes[1, 0].plot(it, [r["mean_final_roi_trace"] for r in rows])
    axes[1, 0].set_title("mean final Tr over the true ROI (self-play)")
    axes[1, 1].plot(it, [r["episodes_per_s"] for r in rows])
    axes[1, 1].set_title("self-play episodes / s")
    for ax in axes.flat:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    _atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    plt.close(fig)


def _write_metrics(run: RunDir, rows: list[dict[str, Any]]) -> None:
    header = list(dict.fromkeys(k for r in rows for k in r))  # rows of a run begun by an earlier version lack some

    def write_csv(tmp: Path) -> None:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=header, restval="")
            w.writeheader()
            w.writerows(rows)

    _atomic_write(run.out / "metrics.csv", write_csv)
    _write_text(run.out / "metrics.json", json.dumps({"latest": rows[-1], "iterations": rows}, indent=1) + "\n")
    _plot(rows, run.out / "curves.png")


def run_settings(out: Path, preset_name: str, config_file: Path | None, overrides: dict[str, Any],
                 resume: bool) -> tuple[str, TrainConfig]:
    """``(preset, TrainConfig)`` of a new run in ``out``, or of the run there being resumed; ``overrides``:
    ``workers`` and ``seed`` over the config file. Raises ``ValueError`` (or ``ConfigError``) with a one-line
    message naming the bad value."""
    from planning.config import from_mapping, replace_from_mapping
    from planning.problem import preset as get_preset

    stored = out / "run.yaml"
    if resume:
        if not stored.is_file():
            raise ValueError(f"--resume: {stored} does not exist; start the run without --resume")
        saved = _load_yaml(stored)
        if config_file is not None:
            raise ValueError("--resume continues with the run's own run.yaml; drop --config")
        if preset_name != saved["preset"]:
            raise ValueError(f"--resume: the run in {out} uses preset {saved['preset']!r}, not {preset_name!r}")
        if "seed" in overrides and overrides["seed"] != saved["config"]["seed"]:
            raise ValueError(f"--resume: the run uses seed {saved['config']['seed']}; a new seed is a new run")
        config = replace_from_mapping(from_mapping(TrainConfig, saved["config"], path="train"),
                                      {k: v for k, v in overrides.items() if k == "workers"}, path="train")
        return saved["preset"], config
    if stored.is_file():
        raise ValueError(f"{out} already holds a training run; pass --resume to continue it or choose "
                         f"another --out")
    problem = get_preset(preset_name)
    data = _load_yaml(config_file) if config_file is not None else {}
    if not isinstance(data, dict):
        raise ValueError(f"config file {config_file}: must be a mapping of TrainConfig keys")
    config = replace_from_mapping(TrainConfig(), {**data, **overrides}, path="train")
    training_problem(problem, config)  # a lattice the problem refuses stops the run before it starts
    return preset_name, config


def train(out: Path, preset_name: str, config: TrainConfig, iterations: int, command: str, *,
          backend: str = "local", address: str | None = None, workers: int | None = None, progress: bool = True,
          log: Callable[[str], None] = _stderr) -> int:
    """Train the run in ``out`` up to ``iterations`` iterations (see the module docstring); returns how many
    this call ran (0: the run already had them).

    ``backend``, ``address``, ``workers``: where self-play runs (:func:`planning.backends.make_executor`;
    ``workers`` defaults to ``config.workers`` on this machine and to the cluster's CPUs with an ``address``).
    ``command`` is recorded in every model file; ``log`` gets one line per iteration. A ``KeyboardInterrupt``
    stops the workers and propagates; the finished iterations stay on disk. Raises
    :class:`planning.backends.BackendError` for a backend that cannot start."""
    import numpy as np
    import yaml
    from tqdm import tqdm

    from planning.alphazero.inference import onnx_available
    from planning.alphazero.model import load_model, new_model, save_model, warm_start
    from planning.alphazero.onnxmodel import write_sidecar
    from planning.alphazero.selfplay import EpisodeTask, generate_episodes, task_payload, weights_payload
    from planning.alphazero.train import Samples, c1_at, delta_at, fit, search_config, window_at
    from planning.backends import make_executor
    from planning.config import to_mapping
    from planning.problem import PlanningProblem, preset

    run_dir = RunDir(out)
    problem = PlanningProblem(training_problem(preset(preset_name), config))
    _write_text(out / "run.yaml", yaml.safe_dump({"preset": preset_name, "config": to_mapping(config)},
                                                 sort_keys=False))
    last = run_dir.last_checkpoint()
    # The recipe without ``workers``: results do not depend on it, and the same arguments give the same file.
    recipe: dict[str, Any] = {"train": {k: v for k, v in to_mapping(config).items() if k != "workers"}}
    if last is None:
        model, results, rows, wall_before = new_model(problem, config.network, config.seed), [], [], 0.0
        if config.init_model:
            source = load_model(config.init_model)
            copied = warm_start(model, source)
            recipe["init_model_sha256"] = hashlib.sha256(Path(config.init_model).read_bytes()).hexdigest()
            log(f"iteration 0 starts from {config.init_model}: {copied} weight tensors copied")
        start = 0
    else:
        model = load_model(run_dir.checkpoint_path(last))
        # Checkpoints of earlier versions held the timings in their rows; the timing files take precedence.
        stored = list(model.provenance.get("metrics", []))
        results = [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in stored]
        timings = [{**{k: r[k] for k in TIMING_KEYS if k in r}, **run_dir.timing(r["iteration"])} for r in stored]
        rows = [{**r, **t} for r, t in zip(results, timings, strict=True)]
        wall_before = float(timings[-1].get("wall_s", model.provenance.get("wall_s", 0.0))) if timings else 0.0
        start = last + 1
        if "init_model_sha256" in model.provenance:
            recipe["init_model_sha256"] = model.provenance["init_model_sha256"]
    if start >= iterations:
        return 0
    t_session = time.perf_counter()
    quiet = not progress
    if workers is None and not (backend == "ray" and address is not None):
        workers = config.workers
    executor = make_executor(backend, workers, address)
    finished = False
    try:
        for i in range(start, iterations):
            t0 = time.perf_counter()
            episodes_file = run_dir.episodes_path(i)
            if episodes_file.is_file():
                data = load_episodes(episodes_file)
            else:
                chunk = max(1, math.ceil(config.episodes / (4 * executor.workers)))
                tasks = [task_payload(EpisodeTask(problem.config, config.network, search_config(config, i),
                                                  config.episode, config.engine, config.seed, i,
                                                  tuple(range(s, min(s + chunk, config.episodes)))))
                         for s in range(0, config.episodes, chunk)]
                episodes: list[dict[str, Any]] = []
                with tqdm(total=config.episodes, desc=f"iter {i} self-play", unit="ep", disable=quiet,
                          leave=False) as bar:
                    for part in executor.map(generate_episodes, tasks, weights_payload(model.net.state_dict())):
                        episodes.extend(part)
                        bar.update(len(part))
                data = save_episodes(episodes_file, episodes)
            t_play = time.perf_counter() - t0
            window = window_at(config, i)
            earlier = [run_dir.episodes_path(j) for j in range(max(0, i - window + 1), i)]
            missing = [p.name for p in earlier if not p.is_file()]
            if missing:  # a run carried without its episodes (they are large): train on the window present
                log(f"iter {i}: {len(missing)} of the replay window's episode files are not in "
                    f"{run_dir.out / 'episodes'} ({', '.join(missing)}); training on the "
                    f"{len(earlier) - len(missing) + 1} iteration(s) present")
            parts = [data] + [load_episodes(p) for p in earlier if p.is_file()]
            samples = Samples.concat([Samples(*(p[k] for k in EPISODE_KEYS)) for p in parts])
            t1 = time.perf_counter()
            with tqdm(desc=f"iter {i} training", unit="batch", disable=quiet, leave=False) as bar:
                def fit_progress(done: int, total: int) -> None:
                    bar.total = total
                    bar.update(done - bar.n)

                losses = fit(model.net, samples, config, np.random.default_rng([config.seed, i, 1]),
                             newest=len(data["value"]), progress=fit_progress)
            t_fit = time.perf_counter() - t1
            lengths = data["lengths"]
            first = np.concatenate([[0], np.cumsum(lengths)[:-1]])
            returns = data["value"][first[lengths > 0]]
            wall = wall_before + time.perf_counter() - t_session
            results.append({
                "iteration": i, "c1": round(c1_at(config, i), 4), "delta": round(delta_at(config, i), 4),
                "window": window, "samples": len(samples), "episodes": int(len(lengths)),
                "mean_steps": float(lengths.mean()), "mean_return": float(returns.mean()) if returns.size else 0.0,
                "mean_initial_roi_trace": float(data["initial_roi_trace"].mean()),
                "mean_final_roi_trace": float(data["final_roi_trace"].mean()),
                "mean_roi_trace_ratio": float(np.mean(data["final_roi_trace"] /
                                                      np.maximum(data["initial_roi_trace"], 1e-12))),
                "loss": losses.total, "loss_value": losses.value, "loss_policy": losses.policy})
            timing = {"selfplay_s": round(t_play, 2), "train_s": round(t_fit, 2),
                      "episodes_per_s": round(len(lengths) / max(t_play, 1e-9), 3), "wall_s": round(wall, 1),
                      "backend": executor.backend, "workers": executor.workers}
            rows.append({**results[-1], **timing})
            # Through JSON: pickle writes a string once per object, so rows read back from a checkpoint would
            # be written differently from rows made here; after the round trip both are alike, byte for byte.
            model = type(model)(model.net, model.geometry, json.loads(json.dumps({
                "preset": preset_name, "iteration": i, "iterations_done": i + 1, "seed": config.seed,
                "metrics": results, "command": command, **recipe})))
            _write_text(run_dir.timing_path(i), json.dumps(timing) + "\n")
            save_model(model, run_dir.checkpoint_path(i))
            save_model(model, out / "model.pt")
            if onnx_available():
                write_sidecar(model, out / "model.pt")  # model.onnx: what the onboard planner runs
            _write_metrics(run_dir, rows)
            r = rows[-1]
            log(f"iter {i}: loss {r['loss']:.3f} (value {r['loss_value']:.3f}, policy {r['loss_policy']:.3f}), "
                f"return {r['mean_return']:.2f}, final ROI trace {r['mean_final_roi_trace']:.1f} "
                f"({r['mean_roi_trace_ratio']:.3f} of the prior's), "
                f"{r['episodes_per_s']:.2f} episodes/s, {r['wall_s']:.0f} s")
        finished = True
    finally:
        executor.close(abort=not finished)
    return iterations - start
