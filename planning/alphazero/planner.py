"""The learned planner at mission time: PUCT search with the trained network (paper §IV-G).

No root noise, no forced playouts, a small number of simulations, the most visited action (PUCT root) or the
Gumbel root's pick (``root: gumbel``, no Gumbel noise at mission time). The plan is that action and the
most-visited chain below it (at most ``horizon`` waypoints, each within the budget left after the ones
before it). The search is deterministic: ``rng`` is not used.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from mapping import GPParams
from planning.alphazero.features import FeatureEncoder, encoder_for, noise_shares, reach_cells
from planning.alphazero.inference import Engine, Evaluator, make_evaluator, resolve_engine
from planning.alphazero.onnxmodel import ModelInfo, read_sidecar, sidecar_path
from planning.alphazero.search import RootRule, SearchConfig, TreeSearch, principal_variation
from planning.alphazero.spec import DEFAULT_MODEL
from planning.config import ConfigError, check_fields, setting
from planning.problem import Plan, PlanningProblem, PlanningState

if TYPE_CHECKING:
    from planning.alphazero.model import Model


@functools.lru_cache(maxsize=8)
def _cached_model(path: str, mtime_ns: int) -> Model:
    from planning.alphazero.model import load_model

    del mtime_ns  # part of the cache key only: a rewritten file is read again
    return load_model(path)


@functools.lru_cache(maxsize=8)
def _cached_evaluator(path: str, mtime_ns: int, shape: tuple[int, int, int], engine: str) -> Evaluator:
    return make_evaluator(_cached_model(path, mtime_ns).net, shape, engine)  # type: ignore[arg-type]


@functools.lru_cache(maxsize=8)
def _cached_graph(path: str, mtime_ns: int, graph_mtime_ns: int) -> tuple[ModelInfo, Evaluator] | None:
    """The exported graph beside the model file, when it matches it (:mod:`planning.alphazero.onnxmodel`)."""
    del mtime_ns, graph_mtime_ns  # cache key only
    return read_sidecar(path)


GreedyPriorRule = Literal["fixed", "noise_share"]


def noise_share(problem: PlanningProblem) -> float:
    """``σ_n²(h₁) / (σ_n²(h₁) + σ²)``: the share of noise in a single-cell image at the lattice's lowest
    altitude ``h₁`` under the problem's prior variance ``σ²`` (0.02 on the paper's prior, 0.2 on the calibrated
    random fields, 0.5–0.7 on the grid's short-length-scale DEMs)."""
    return float(noise_shares(problem)[int(np.argmin(problem.config.altitudes_m))])


def greedy_share(problem: PlanningProblem, config: AlphaZeroPlanner.Config) -> float:
    """The root prior's greedy share ``λ`` the planner flies with (``Config.greedy_prior_rule``)."""
    if config.greedy_prior_rule == "fixed":
        return config.greedy_prior
    return max(config.greedy_prior, noise_share(problem))


def _mtime_ns(path: Path) -> int:
    return path.stat().st_mtime_ns if path.is_file() else 0


def _encoder(problem: PlanningProblem, model: Model | ModelInfo, window: int) -> FeatureEncoder:
    """The network's input encoder with the window of the ``window`` setting (see ``Config.window``)."""
    encoding = model.config.architecture.encoding
    if encoding != "spatial":
        if window:
            raise ConfigError("planner.alphazero.window", f"needs a 'spatial' model, this one is '{encoding}'; "
                                                          "use 0")
        return FeatureEncoder(problem, encoding)
    arch = model.config.architecture
    if arch.window:  # trained on a fixed window (``summary`` models: any map size)
        try:
            return encoder_for(problem, arch, window)
        except ValueError as exc:
            raise ConfigError("planner.alphazero.window", f"is {window or arch.window} cells: "
                                                          f"{str(exc).split('; ', 1)[-1]}") from None
    if window == 0:  # the map the model was trained on, at least what one move can reach
        side = 2 * reach_cells(problem) + 1
        return FeatureEncoder(problem, encoding, (max(model.geometry.rows, side), max(model.geometry.cols, side)),
                              prior=arch.prior_planes)
    try:
        return FeatureEncoder(problem, encoding, (window, window), prior=arch.prior_planes)
    except ValueError as exc:
        raise ConfigError("planner.alphazero.window", f"is {window} cells: {str(exc).split('; ', 1)[1]}") from None


class AlphaZeroPlanner:
    """``alphazero``: see the module docstring."""

    name = "alphazero"
    action_space = "lattice"

    @dataclass(frozen=True)
    class Config:
        """Mission-time settings of the learned planner."""

        model: str = ""
        """Model file; empty = the shipped default (``planning/alphazero/models/default.pt``)."""
        simulations: int = setting(8, ge=1)
        """Tree-search simulations per replanning step. 8: on the evaluation grid of docs/evaluation.md the
        missions with 8 ended level with 16 (lowest on 33 of the 48 read-outs against 32, the paired differences
        within 1.5 standard errors on 9 of the 12 cells) at a median 57 % of the replanning time; the sharp
        trained policy sends nearly every simulation below one root action either way (docs/evaluation.md,
        "Eight simulations")."""
        batch_size: int = setting(4, ge=1)
        """Leaves per network call (virtual loss); 1 = sequential search."""
        c1: float = setting(4.0, gt=0.0)
        """Exploration constant ``c1`` of eq. 7 (the end of the training schedule)."""
        c2: float = setting(10000.0, gt=0.0)
        """Exploration constant ``c2`` of eq. 7."""
        max_depth: int = setting(8, ge=1)
        """Deepest node the search expands."""
        horizon: int = setting(5, ge=1)
        """Waypoints returned (the first is flown; the rest is the search's best guess of what follows)."""
        root: RootRule = "puct"
        """Root action selection: ``puct`` or ``gumbel`` (sequential halving; :mod:`planning.alphazero.gumbel`)."""
        gumbel_considered: int = setting(8, ge=1)
        """Actions the Gumbel root considers (``root: gumbel``)."""
        gumbel_c_scale: float = setting(0.1, gt=0.0)
        """``c_scale`` of the Gumbel root's ``σ(q̂)`` (``root: gumbel``)."""
        greedy_prior: float = setting(0.25, ge=0.0, le=1.0)
        """Share ``λ`` of the root prior put on the greedy planner's choice (:class:`SearchConfig`); with
        ``greedy_prior_rule: noise_share`` (the default) the least share. 0.25 by default: on the evaluation grid
        of docs/evaluation.md it ends every cell with a lower ROI uncertainty than 0 (the network's prior alone),
        without following greedy into its local traps as 0.5 did; 0 (with ``greedy_prior_rule: fixed``) for the
        network alone."""
        greedy_prior_rule: GreedyPriorRule = "noise_share"
        """How ``λ`` is set: ``fixed`` = ``greedy_prior``; ``noise_share`` = ``max(greedy_prior, s)`` with ``s``
        the noise share of an image at the lowest altitude under the problem's prior, ``σ_n²(h₁) / (σ_n²(h₁) +
        σ²)`` (:func:`greedy_share`). The shipped model was trained on the paper's prior (``s`` ≈ 0.02); where
        the camera's noise is comparable to the prior's variance (short-length-scale terrain, ``s`` ≈ 0.5–0.7)
        its prior keeps low, full-resolution images where higher ones remove more variance per second, and
        greedy's exact one-step scores deserve the larger share (docs/alphazero.md, "The greedy share of the
        root prior")."""
        unmeasured_in_roi: bool = True
        """Where the prior mean is below the ROI threshold, plan for an ROI that keeps unmeasured cells in it
        until they are measured low (:func:`~planning.alphazero.search.planning_roi`); ``false``: the problem's
        ROI (eq. 4) as it is."""
        follow_refit: bool = False
        """With ``problem.gp.fit``: after each refit, plan with the refitted ``σ², ℓ`` (variance planes and rewards
        scaled by the new ``σ²``, ``λ`` and the planning ROI's ``β`` from it; :meth:`AlphaZeroPlanner.with_prior`).
        Off by default: the shipped model, trained on one prior, planned worse with it in the refit benchmark
        (docs/alphazero.md, "Planning with the refitted prior"), and keeps the configured prior's scales."""
        window: int = setting(0, ge=0)
        """Cells a side of the map window the network sees around each node (``spatial`` models; see
        :class:`~planning.alphazero.features.FeatureEncoder`). 0: the map size the model was trained on
        (15 × 15 for the shipped model), so on a larger map every evaluation costs what it cost in training and
        sees what training showed it; a window at least the map's size (e.g. 100000) is the whole map."""
        engine: Engine = "auto"
        """Network runtime: ``auto`` (ONNX Runtime when installed, else torch), ``torch``, ``torchscript``,
        ``onnx``."""

        def __post_init__(self) -> None:
            check_fields(self)

    def __init__(self, problem: PlanningProblem, config: Config | None = None) -> None:
        self.problem = problem
        self.config = config = config or self.Config()
        path = Path(config.model) if config.model else DEFAULT_MODEL
        mtime = _mtime_ns(path)
        engine = resolve_engine(config.engine)
        exported = _cached_graph(str(path), mtime, _mtime_ns(sidecar_path(path))) if engine == "onnx" else None
        model: Model | ModelInfo = exported[0] if exported else _cached_model(str(path), mtime)
        model.check_fits(problem, source=f"model file {path}")
        encoder = _encoder(problem, model, config.window)
        evaluator = exported[1] if exported else _cached_evaluator(str(path), mtime, encoder.shape, engine)
        self.model = model
        self.torch_free = exported is not None
        """True when the network runs from the exported graph beside the model file, without torch."""
        self.search = TreeSearch(problem, encoder, evaluator, SearchConfig(
            simulations=config.simulations, batch_size=config.batch_size, c1=config.c1, c2=config.c2,
            max_depth=config.max_depth, training=False, root=config.root, gumbel_considered=config.gumbel_considered,
            gumbel_c_scale=config.gumbel_c_scale, greedy_prior=greedy_share(problem, config),
            unmeasured_in_roi=config.unmeasured_in_roi),
            model.config.architecture.reward)

    def plan(self, state: PlanningState, rng: np.random.Generator) -> Plan:
        root = self.search.root(state)
        if root.terminal:
            return Plan(())
        result = self.search.run(root, rng)
        actions = principal_variation(root, result.action_slot, self.config.horizon)
        return Plan.of(self.problem.lattice.positions[actions])

    def with_prior(self, prior: GPParams) -> AlphaZeroPlanner:
        """With ``follow_refit``, this planner for a map whose prior is now ``prior`` (an onboard refit): its
        variance planes and rewards are scaled by the refitted ``σ²``, and ``λ`` and the planning ROI's ``β``
        follow it; the model and the settings stay. ``self`` without ``follow_refit`` or when the prior is
        unchanged."""
        problem = self.problem.with_prior(prior) if self.config.follow_refit else self.problem
        return self if problem is self.problem else AlphaZeroPlanner(problem, self.config)
