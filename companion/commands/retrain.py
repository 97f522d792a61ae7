"""``companion retrain``: fine-tune the learned planner on worlds made from mission logs.

    companion retrain --logs DIR [DIR ...] [--model IN] --out OUT [--iterations N] [--holdout K]
                      [--worlds W] [--mix F] [--episodes E] [--config FILE] [--force]
                      [--backend local|ray] [--address ADDR] [--workers N]

Each ``DIR`` is a mission directory or a state directory (all its missions are used); all logs must map the
same grid and altitudes. For each mission: an ML-II refit of the GP hyperparameters on its images (printed and
reported), ``W`` training worlds (its posterior mean and perturbations) and ``K`` held-out worlds. ``N``
iterations of self-play on a mix of log worlds (share ``F``) and random fields, then the paired comparison of
the network before and after on the held-out worlds (see :mod:`planning.alphazero.logworlds`).

``OUT`` receives ``report.json`` and ``report.png`` always, and ``model.pt`` only if the fine-tuned network is
not worse (mean final ROI uncertainty over the held-out worlds did not grow), or with ``--force``. ``--model``
defaults to the shipped model. ``--config FILE`` (YAML) holds :class:`planning.alphazero.train.TrainConfig`
keys (``simulations``, ``learning_rate``, ``episode: {max_steps: …}``, …); ``--workers`` and ``--seed`` override it.
``--backend ray`` plays the episodes and flies the comparison as Ray tasks (see ``companion train``); model
files named there must be readable on every node.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.commands.train import add_backend_arguments, backend_problem


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--logs", nargs="+", required=True, type=Path, help="mission or state directories")
    parser.add_argument("--model", type=Path, help="model to fine-tune (default: the shipped model)")
    parser.add_argument("--out", type=Path, required=True, help="directory for model.pt, report.json, report.png")
    parser.add_argument("--iterations", type=int, default=24, help="fine-tuning iterations (default 24)")
    parser.add_argument("--holdout", type=int, default=4, help="held-out worlds per mission (default 4)")
    parser.add_argument("--worlds", type=int, default=8,
                        help="training worlds per mission: its posterior mean and perturbations (default 8)")
    parser.add_argument("--mix", type=float, default=1.0,
                        help="share of self-play episodes on log worlds, the rest on random fields (default 1: all "
                             "on log worlds)")
    parser.add_argument("--episodes", type=int, default=48, help="self-play episodes per iteration (default 48)")
    parser.add_argument("--perturbation-scale", type=float, default=1.0,
                        help="perturbations in posterior standard deviations (default 1)")
    parser.add_argument("--prior", choices=("site", "logged", "generic"), default="site",
                        help="prior of the fine-tuning: site (ML-II fit to all the logs' images, default), logged "
                             "(the prior the missions flew with, each mission's own worlds) or generic (the "
                             "control: the random-field generator's calibrated prior and fields, no log worlds)")
    parser.add_argument("--random-worlds", choices=("prior", "generic"), default="prior",
                        help="the episodes not on log worlds fly draws of the fine-tuning prior (default) or the "
                             "random-field generator's fields")
    parser.add_argument("--mission-start", type=float, default=0.5,
                        help="share of episodes starting where the missions started (default 0.5), the rest at "
                             "random lattice points")
    parser.add_argument("--teacher", type=float, default=0.25,
                        help="share of episodes that are greedy demonstrations instead of self-play (default 0.25)")
    parser.add_argument("--eval-simulations", type=int,
                        help="search simulations per step in the comparison (default: the missions' setting)")
    parser.add_argument("--config", type=Path, help="YAML with TrainConfig keys")
    parser.add_argument("--workers", type=int,
                        help="self-play processes (overrides the config); with --backend ray and --address, "
                             "tasks in flight (default: the cluster's CPUs)")
    add_backend_arguments(parser)
    parser.add_argument("--seed", type=int, help="seed (overrides the config)")
    parser.add_argument("--force", action="store_true", help="write the model even if it is worse")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def _fail(message: str) -> int:
    print(f"companion retrain: {message}", file=sys.stderr)
    return 2


def _recipe(args: argparse.Namespace) -> Any:
    import yaml

    from planning.alphazero.train import TrainConfig
    from planning.config import ConfigError, replace_from_mapping

    data: Any = {}
    if args.config is not None:
        try:
            data = yaml.safe_load(args.config.read_text(encoding="utf-8")) or {}
        except OSError as exc:
            raise ValueError(f"config file {args.config}: cannot be read ({exc.strerror})") from None
        except yaml.YAMLError as exc:
            raise ValueError(f"config file {args.config}: not valid YAML ({str(exc).splitlines()[0]})") from None
        if not isinstance(data, dict):
            raise ValueError(f"config file {args.config}: must be a mapping of TrainConfig keys")
    overrides = {k: v for k, v in (("workers", args.workers), ("seed", args.seed)) if v is not None}
    episode = {**RECIPE["episode"], **(data.get("episode") or {})} if isinstance(data.get("episode") or {}, dict) \
        else data.get("episode")
    recipe = replace_from_mapping(TrainConfig(), {**RECIPE, **data, "episode": episode, **overrides}, path="train")
    if recipe.altitudes_m:
        raise ConfigError("train.altitudes_m", f"is {list(recipe.altitudes_m)}, but retraining plays each logged "
                                               "mission on its own lattice; accepted: no altitudes_m key")
    return recipe


RECIPE: dict[str, Any] = {"root": "gumbel", "episode": {"prior_perturbation": 0.5, "empty_roi": "policy"}}
"""Where retraining's recipe differs from ``companion train``'s defaults (a ``--config`` file overrides it):
the Gumbel root's improved-policy targets move a trained network within a few hundred episodes, where visit
counts of 16 simulations mostly echo its prior (docs/logs.md: held-out 0.67 → 0.62 with ``puct``, → 0.51 with
``gumbel``); priors drawn ±50 % around the site's fit, since a fit to a few missions' images is loose (ℓ 8.9 m
from the logs of a site whose raster fits 5.7 m); at roots with an empty planning ROI the network's own policy
is played and not trained on (``EpisodeConfig.empty_roi``)."""


def run(args: argparse.Namespace) -> int:
    from companion.missionlog import LogError
    from companion.replayreport import json_safe
    from companion.retrain import RetrainError, report_figure, retrain
    from planning.alphazero.logworlds import FinetuneConfig, WorldConfig
    from planning.backends import BackendError
    from planning.config import ConfigError, to_mapping

    if args.eval_simulations is not None and args.eval_simulations < 1:
        return _fail(f"--eval-simulations must be ≥ 1, got {args.eval_simulations}")
    if (why := backend_problem(args)) is not None:
        return _fail(why)
    try:
        recipe = _recipe(args)
        finetune = FinetuneConfig(iterations=args.iterations, episodes=args.episodes,
                                  log_share=0.0 if args.prior == "generic" else args.mix, prior=args.prior,
                                  random_worlds="generic" if args.prior == "generic" else args.random_worlds,
                                  mission_start=args.mission_start, teacher_share=args.teacher)
        worlds = WorldConfig(worlds=args.worlds, holdout=args.holdout, perturbation_scale=args.perturbation_scale)
    except ConfigError as exc:
        # Flags map onto config keys: name the flag the user typed.
        flags = {"iterations": "--iterations", "episodes": "--episodes", "log_share": "--mix",
                 "mission_start": "--mission-start", "teacher_share": "--teacher",
                 "worlds": "--worlds", "holdout": "--holdout", "perturbation_scale": "--perturbation-scale"}
        return _fail(f"{flags[exc.key]} {exc.problem}" if exc.key in flags else str(exc))
    except ValueError as exc:
        return _fail(str(exc))
    say = (lambda _line: None) if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    try:
        outcome = retrain(args.logs, args.out, model_path=args.model, recipe=recipe, finetune=finetune,
                          world_config=worlds, eval_simulations=args.eval_simulations, force=args.force, log=say,
                          backend=args.backend, address=args.address, workers=args.workers,
                          progress_bar=not args.quiet)
    except (LogError, RetrainError, ConfigError, BackendError) as exc:
        return _fail(str(exc))
    except OSError as exc:
        return _fail(f"--out {args.out}: {exc.strerror}")
    report = outcome.report
    report["command"] = {"argv": sys.argv[1:], "train_config": to_mapping(recipe)}
    (args.out / "report.json").write_text(json.dumps(json_safe(report), indent=1, allow_nan=False) + "\n",
                                          encoding="utf-8")
    report_figure(outcome).savefig(args.out / "report.png", dpi=110)
    for warning in report["warnings"]:
        print(f"companion retrain: warning: {warning}", file=sys.stderr)
    paired = report["evaluation"]["paired"]
    t, e = paired["roi_trace"], paired["roi_rmse"]
    print(f"held-out worlds: {t['worlds']} (paired)")
    print(f"{'':<22}{'before':>10}{'after':>10}{'after − before':>18}")
    print(f"{'final ROI uncertainty':<22}{t['before']:>10.2f}{t['after']:>10.2f}"
          f"{t['difference_mean']:>+12.2f} ± {t['difference_std']:.2f}")
    print(f"{'final ROI RMSE':<22}{e['before']:>10.4f}{e['after']:>10.4f}"
          f"{e['difference_mean']:>+12.4f} ± {e['difference_std']:.4f}")
    print(f"model: {report['decision']}" + (f" → {report['model_out']}" if report["model_out"] else ""))
    print(f"wrote {args.out}/report.json, report.png")
    return 0
