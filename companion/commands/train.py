"""``companion train``: train the learned planner by self-play (paper §IV-F).

    companion train --preset benchmark --iterations 40 --out DIR [--resume] [--config FILE]
                    [--backend local|ray] [--address ADDR] [--workers N]

``--config FILE`` (YAML) holds any keys of :class:`planning.alphazero.train.TrainConfig` (nested ``network:``
and ``episode:`` sections change only the keys they name). ``--workers`` and ``--seed`` override the file.
``--resume`` continues after the newest checkpoint in ``DIR``. ``--backend ray`` plays the episodes as Ray
tasks (``--address auto`` joins a cluster started with ``ray start --head``), with the same results as the
default ``local`` worker processes (:mod:`planning.backends`). What ``DIR`` holds, and the loop itself:
:mod:`planning.alphazero.loop`; this module only parses.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="benchmark", help="problem preset: ablation or benchmark (default)")
    parser.add_argument("--iterations", type=int, required=True, help="total training iterations")
    parser.add_argument("--out", type=Path, required=True, help="run directory (checkpoints, metrics, model)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out after its last checkpoint")
    parser.add_argument("--config", type=Path, help="YAML with TrainConfig keys")
    parser.add_argument("--workers", type=int,
                        help="self-play processes (overrides the config); with --backend ray and --address, "
                             "tasks in flight (default: the cluster's CPUs)")
    add_backend_arguments(parser)
    parser.add_argument("--seed", type=int, help="seed (overrides the config)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """``--backend`` and ``--address``, shared by ``train``, ``evaluate`` and ``retrain``."""
    parser.add_argument("--backend", default="local", choices=("local", "ray"),
                        help="where the work runs: worker processes here (default) or Ray tasks "
                             "(pip install -e '.[ray]')")
    parser.add_argument("--address", help="with --backend ray: the cluster to join (auto, or HOST:PORT of "
                                          "`ray start --head`); default: a private Ray instance on this machine")


def check_backend(args: argparse.Namespace) -> None:
    """Refuse, before any work, an ``--address`` without Ray and ``--backend ray`` without the extra."""
    from planning.backends import BackendError, import_ray

    if args.address is not None and args.backend != "ray":
        raise BackendError(f"--address {args.address} needs --backend ray")
    if args.backend == "ray":
        import_ray()


def backend_problem(args: argparse.Namespace) -> str | None:
    """Why ``--workers``, ``--backend`` and ``--address`` cannot run (``None``: they can), before any work."""
    from planning.backends import BackendError

    if args.workers is not None and args.workers < 1:
        return f"--workers must be ≥ 1, got {args.workers}"
    try:
        check_backend(args)
    except BackendError as exc:
        return str(exc)
    return None


def _fail(message: str) -> int:
    print(f"companion train: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from planning.alphazero.loop import RunDir, run_settings, train
    from planning.backends import BackendError
    from planning.config import ConfigError

    if args.iterations < 1:
        return _fail(f"--iterations must be ≥ 1, got {args.iterations}")
    if (why := backend_problem(args)) is not None:
        return _fail(why)
    overrides = {k: v for k, v in (("workers", args.workers), ("seed", args.seed)) if v is not None}
    try:
        preset_name, config = run_settings(args.out, args.preset, args.config, overrides, args.resume)
    except (ConfigError, ValueError) as exc:
        return _fail(str(exc))
    # A kill (SIGTERM) unwinds like Ctrl-C, so the workers are stopped instead of left orphaned.
    signal.signal(signal.SIGTERM, _interrupt)
    # What the model files record: the recipe, not where it was written or which machines played it.
    command = f"companion train --preset {preset_name} --iterations {args.iterations}"
    try:
        ran = train(args.out, preset_name, config, args.iterations, command, backend=args.backend,
                    address=args.address, workers=args.workers, progress=not args.no_progress)
    except BackendError as exc:
        return _fail(str(exc))
    except KeyboardInterrupt:
        print(f"companion train: stopped; continue with --resume (finished iterations are kept in {args.out})",
              file=sys.stderr)
        return 130
    if ran == 0:
        done = (RunDir(args.out).last_checkpoint() or 0) + 1
        print(f"companion train: {args.out} already has {done} iteration(s); nothing to do")
    return 0


def _interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt
