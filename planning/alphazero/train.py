"""Self-play training: schedules, the replay window and the network update (paper §IV-E, §IV-F).

Iteration ``i = 0, 1, …`` plays ``episodes`` self-play episodes with the latest network, then trains on the
episodes of the last ``w(i)`` iterations:

- exploration schedules: ``c1(i) = max(c1_start · λ_c1^i, c1_min)`` and ``δ(i) = max(δ_start · λ_δ^i, δ_min)``
  (15 → 4 and 1.0 → 0.3, both λ = 0.8);
- replay window ``w(i) = min(⌊w_start + i / w_step⌋, w_max)`` iterations (1, 2, 10);
- loss per sample ``α (V − v)² / s² − β πᵀ log p`` plus ``λ ‖θ‖²`` as weight decay (the value error is
  measured in units of the network's ``value_scale`` ``s``, so α does not depend on the reward's scale);
- SGD with momentum, mini-batches of 96, a one-cycle learning rate over ``epochs`` (3) epochs per iteration.
  An epoch here is as many samples as the *newest* iteration added, drawn without replacement from the whole
  window (reshuffled when it is used up). The paper passes over the window; with ``w_max = 10`` that costs
  ten times more network updates per self-play sample, which on two CPU cores would take three quarters of
  the training time. This way every sample is seen ``epochs`` times on average, whatever the window.
  A new optimiser per iteration: the one-cycle schedule restarts, and nothing but the weights carries over.

``augment`` (``spatial`` on square maps only) trains on a random one of the map's eight symmetries (rotations,
reflections) per mini-batch: the planes, the valid mask and the policy target transform together.

Everything here is pure computation on arrays; files, processes and clocks belong to ``companion train``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray

from planning.alphazero.network import Architecture, PolicyValueNet, masked_log_softmax
from planning.alphazero.search import RootRule, SearchConfig
from planning.alphazero.selfplay import EpisodeConfig
from planning.config import ConfigError, check_fields, setting
from planning.problem import ProblemConfig


@dataclass(frozen=True)
class TrainConfig:
    """The whole training recipe (the YAML file of ``companion train --config``); defaults are the shipped one."""

    seed: int = 0
    """Seeds network initialisation, every episode and every shuffle."""
    episodes: int = setting(144, ge=1)
    """Self-play episodes per iteration. The schedules and the window count iterations, so this sets how much
    data each exploration level sees (the paper: 280; 48 collapsed exploration before the value had learned)."""
    workers: int = setting(2, ge=1)
    """Processes playing episodes in parallel (results do not depend on it)."""
    engine: Literal["auto", "torch", "torchscript", "onnx"] = "auto"
    """Network runtime inside the workers."""
    simulations: int = setting(16, ge=1)
    """Tree-search simulations per self-play step."""
    leaf_batch: int = setting(1, ge=1)
    """Leaves per network call in self-play (virtual loss)."""
    max_depth: int = setting(8, ge=1)
    c2: float = setting(10000.0, gt=0.0)
    c1_start: float = setting(15.0, gt=0.0)
    c1_decay: float = setting(0.8, gt=0.0, le=1.0)
    c1_min: float = setting(4.0, gt=0.0)
    dirichlet_epsilon: float = setting(0.25, ge=0.0, le=1.0)
    delta_start: float = setting(1.0, gt=0.0)
    delta_decay: float = setting(0.8, gt=0.0, le=1.0)
    delta_min: float = setting(0.3, gt=0.0)
    forced_playouts: bool = True
    """Forced playouts and policy-target pruning at the root."""
    forced_k: float = setting(2.0, gt=0.0)
    root: RootRule = "puct"
    """Self-play root: ``gumbel`` trains on the improved policy and plays the search's Gumbel pick (no
    Dirichlet noise, forced playouts or τ then); see :mod:`planning.alphazero.gumbel`."""
    window_start: int = setting(1, ge=1)
    window_step: int = setting(2, ge=1)
    window_max: int = setting(10, ge=1)
    batch_size: int = setting(96, ge=1)
    epochs: int = setting(3, ge=1)
    learning_rate: float = setting(0.05, gt=0.0)
    """Peak learning rate of the one-cycle schedule."""
    momentum: float = setting(0.9, ge=0.0, lt=1.0)
    weight_decay: float = setting(1e-4, ge=0.0)
    """``λ`` of the loss (applied as SGD weight decay ``2λθ``)."""
    value_weight: float = setting(2.0, ge=0.0)
    """``α`` of the loss (the value error in units of ``value_scale`` is ~0.1, the learnable part of the
    policy loss of the same order; the search leans on the value, so it weighs double)."""
    policy_weight: float = setting(1.0, ge=0.0)
    """``β`` of the loss."""
    augment: bool = True
    """Train on random map symmetries (``spatial`` encoding, square maps)."""
    train_threads: int = setting(1, ge=1)
    """Torch threads for the network update (two measured slower than one on the shared 2-core machine)."""
    network: Architecture = field(default_factory=Architecture)
    """The network architecture."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    """How episodes are drawn and played."""
    altitudes_m: tuple[float, ...] = ()
    """The lattice's altitudes to train on instead of the preset's (m; empty: the preset's, 8 and 14 m). The
    network has one policy plane per level, so a model flies missions with as many levels as it was trained on.
    On the short-length-scale DEMs a lower level at the camera's highest full-resolution altitude (10 m) is what
    the 8 m lattice lacks (docs/evaluation.md, "The short-length-scale DEMs without the lattice and without the
    clock"): ``[10, 14]``."""
    init_model: str = ""
    """Start iteration 0 from this model file's weights instead of a random initialisation: every tensor of
    the same shape is copied; the first convolution's weights for input planes the old network lacks (e.g.
    ``summary`` planes) start at zero, so the new network first plays as the old one. Its SHA-256 goes in
    the provenance."""

    def __post_init__(self) -> None:
        check_fields(self)
        mix = self.episode.mix
        if mix is not None and not self.network.summary and mix.cells[0] != mix.cells[1]:
            raise ConfigError("episode.mix", f"draws maps of {mix.cells[0]}-{mix.cells[1]} cells a side; that "
                                             "needs a network with 'summary: true' and a 'window' (e.g. 15), or "
                                             "one map size (cells: [n, n])")


def training_problem(preset: ProblemConfig, config: TrainConfig) -> ProblemConfig:
    """The problem the episodes are drawn from: the preset's, on ``config.altitudes_m`` when given. Raises
    :class:`ConfigError` naming ``train.altitudes_m`` for levels the problem does not accept."""
    if not config.altitudes_m:
        return preset
    try:
        return replace(preset, altitudes_m=config.altitudes_m)
    except ConfigError as exc:  # the problem's own check: ``altitudes_m ...``
        raise exc.within("train") from None


def c1_at(config: TrainConfig, iteration: int) -> float:
    """``c1(i) = max(c1_start · λ^i, c1_min)``."""
    return max(config.c1_start * config.c1_decay ** iteration, config.c1_min)


def delta_at(config: TrainConfig, iteration: int) -> float:
    """``δ(i) = max(δ_start · λ^i, δ_min)``."""
    return max(config.delta_start * config.delta_decay ** iteration, config.delta_min)


def window_at(config: TrainConfig, iteration: int) -> int:
    """``w(i) = min(⌊w_start + i / w_step⌋, w_max)``."""
    return min(math.floor(config.window_start + iteration / config.window_step), config.window_max)


def search_config(config: TrainConfig, iteration: int) -> SearchConfig:
    """The self-play search of iteration ``i``."""
    return SearchConfig(simulations=config.simulations, batch_size=config.leaf_batch, c1=c1_at(config, iteration),
                        c2=config.c2, max_depth=config.max_depth, training=True,
                        dirichlet_epsilon=config.dirichlet_epsilon, dirichlet_alpha=delta_at(config, iteration),
                        forced_playouts=config.forced_playouts, forced_k=config.forced_k, root=config.root)


@dataclass(frozen=True)
class Samples:
    """Training samples, ``S`` of them."""

    features: NDArray[np.float16]
    """``[S, C, H, W]``"""
    valid: NDArray[np.bool_]
    """``[S, A]``"""
    policy: NDArray[np.float32]
    """``[S, A]``"""
    value: NDArray[np.float32]
    """``[S]``"""

    @classmethod
    def concat(cls, parts: Sequence[Samples]) -> Samples:
        return cls(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("features", "valid", "policy",
                                                                               "value")))

    def __len__(self) -> int:
        return int(self.value.shape[0])


@dataclass(frozen=True)
class Losses:
    """Means over one iteration's mini-batches."""

    total: float
    value: float
    """``(V − v)² / s²``"""
    policy: float
    """``−πᵀ log p``"""
    batches: int


def _symmetry(x: torch.Tensor, k: int) -> torch.Tensor:
    """Symmetry ``k ∈ 0…7`` of the dihedral group on the last two axes: ``k mod 4`` quarter turns, then a
    transpose when ``k ≥ 4``."""
    x = torch.rot90(x, k % 4, dims=(-2, -1))
    return x.transpose(-2, -1) if k >= 4 else x


def _batches(n: int, newest: int, config: TrainConfig, rng: np.random.Generator) -> list[NDArray[np.intp]]:
    """Index batches for one iteration: ``epochs · newest`` draws from ``n`` samples, without replacement
    within each pass over them; batches of fewer than two samples are dropped (batch norm)."""
    draws = config.epochs * min(newest, n)
    order = np.concatenate([rng.permutation(n) for _ in range(math.ceil(draws / n))])[:draws]
    return [np.sort(order[s:s + config.batch_size]) for s in range(0, draws, config.batch_size)
            if min(s + config.batch_size, draws) - s >= 2]


def fit(net: PolicyValueNet, samples: Samples, config: TrainConfig, rng: np.random.Generator, newest: int,
        progress: Callable[[int, int], None] | None = None) -> Losses:
    """Train ``net`` in place on the window ``samples`` of which ``newest`` came from the latest iteration
    (see the module docstring); ``progress(done, total)`` after every batch."""
    torch.set_num_threads(config.train_threads)
    torch.manual_seed(int(rng.integers(2**31)))
    batches = _batches(len(samples), newest, config, rng)
    total_steps = max(1, len(batches))
    optimiser = torch.optim.SGD(net.parameters(), lr=config.learning_rate, momentum=config.momentum,
                                weight_decay=2.0 * config.weight_decay)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.learning_rate, total_steps=total_steps,
                                                   cycle_momentum=False)
    cfg = net.config
    spatial = cfg.architecture.encoding == "spatial"
    rows, cols = samples.features.shape[-2:]
    symmetries = 8 if spatial and config.augment and rows == cols else 1
    scale = cfg.architecture.value_scale
    sums = np.zeros(3)
    step = 0
    net.train()
    for idx in batches:
        x = torch.from_numpy(samples.features[idx].astype(np.float32))
        valid = torch.from_numpy(samples.valid[idx])
        pi = torch.from_numpy(samples.policy[idx])
        v = torch.from_numpy(samples.value[idx])
        k = int(rng.integers(symmetries))
        if k:
            x = _symmetry(x, k)
            shape = (len(idx), cfg.levels, rows, cols)
            valid = _symmetry(valid.view(shape), k).reshape(len(idx), -1)
            pi = _symmetry(pi.view(shape), k).reshape(len(idx), -1)
        logits, value = net(x)
        value_loss = ((value - v) / scale).pow(2).mean()
        policy_loss = -(pi * masked_log_softmax(logits, valid)).sum(dim=1).mean()
        loss = config.value_weight * value_loss + config.policy_weight * policy_loss
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        schedule.step()
        sums += (loss.item(), value_loss.item(), policy_loss.item())
        step += 1
        if progress is not None:
            progress(step, total_steps)
    net.eval()
    mean = sums / max(step, 1)
    return Losses(float(mean[0]), float(mean[1]), float(mean[2]), step)
