"""The one planner interface, and planners by name.

Every planner (baselines, the learned planner, anything registered later) is a class with

- ``Config``: a frozen dataclass of its settings (see :mod:`planning.config`), defaults = the paper's settings;
- ``action_space``: ``"lattice"`` (first waypoint is a valid lattice action: within the radius and the budget)
  or ``"continuous"`` (waypoints anywhere in :attr:`PlanningProblem.bounds_m`, first one within the budget);
- ``__init__(problem, config)``;
- ``plan(state, rng) -> Plan``: the next measurement position first, then the rest of its horizon. A pure
  function of ``(state, rng)`` and the planner's settings: same inputs, same plan. It never returns a first
  waypoint that costs more than ``state.budget_s``, and an empty plan when nothing is reachable;
- optionally ``with_prior(prior) -> Planner``: the planner for a map whose prior is now ``prior`` (after an
  onboard refit, ``problem.gp.fit``), for planners whose decisions read the configured prior and not only the
  map (:func:`for_prior`).

Evaluation, the companion service and training all call planners only through :func:`make_planner` and
:meth:`Planner.plan`. The registry maps names to ``"module:Class"`` and imports a module only when its planner
is asked for, so the baselines never import torch, and ``alphazero`` (in ``planning/alphazero/planner.py``) is
found as soon as that module exists.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Mapping
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from mapping import GPParams
from planning.config import ConfigError, from_mapping
from planning.problem import Plan, PlanningProblem, PlanningState


@runtime_checkable
class Planner(Protocol):
    """What every planner provides."""

    name: ClassVar[str]
    action_space: ClassVar[str]
    """``"lattice"``: every waypoint is a valid lattice action; ``"continuous"``: any point in the box bounds."""

    def plan(self, state: PlanningState, rng: np.random.Generator) -> Plan:
        """The next measurement position and the rest of the planned horizon, within ``state.budget_s``."""
        ...


_REGISTRY: dict[str, str] = {
    "random": "planning.baselines.simple:RandomPlanner",
    "lawnmower": "planning.baselines.simple:LawnmowerPlanner",
    "greedy": "planning.baselines.simple:GreedyPlanner",
    "cmaes": "planning.baselines.cmaes:CmaesPlanner",
    "mcts": "planning.baselines.mcts:MctsPlanner",
    "alphazero": "planning.alphazero.planner:AlphaZeroPlanner",
}


def register_planner(name: str, target: str) -> None:
    """Make ``name`` resolve to ``"package.module:Class"`` (imported on first use)."""
    if ":" not in target:
        raise ValueError(f"planner registry: target must look like 'package.module:Class', got {target!r}")
    _REGISTRY[name] = target


def _module_exists(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def available_planners() -> list[str]:
    """Registered names whose module is installed (found without importing it)."""
    return [name for name, target in _REGISTRY.items() if _module_exists(target.split(":")[0])]


def planner_class(name: str) -> type[Any]:
    """The class registered as ``name``."""
    if name not in _REGISTRY or not _module_exists(_REGISTRY[name].split(":")[0]):
        raise ConfigError("planner", f"must be one of {', '.join(available_planners())}, got {name!r}")
    module, attr = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), attr)


def planner_config(name: str, settings: Mapping[str, Any] | None = None) -> Any:
    """The validated ``Config`` of planner ``name`` from a mapping (errors name ``planner.<name>.<key>``)."""
    return from_mapping(planner_class(name).Config, settings, path=f"planner.{name}")


def make_planner(name: str, problem: PlanningProblem, settings: Mapping[str, Any] | Any | None = None) -> Planner:
    """A ready planner: ``settings`` is a mapping (validated) or an instance of the planner's ``Config``."""
    cls = planner_class(name)
    config = settings if isinstance(settings, cls.Config) else planner_config(name, settings)
    planner: Planner = cls(problem, config)
    return planner


def for_prior(planner: Planner, prior: GPParams) -> Planner:
    """``planner`` for a map whose prior is now ``prior``: after an onboard refit (``problem.gp.fit``) the map is
    rebuilt under the refitted ``σ², ℓ``, and a planner that reads the prior (the learned planner scales its input
    planes and rewards by ``σ²`` and takes its greedy share and planning ROI from it) is rebuilt for it by its
    ``with_prior`` (the learned planner only with ``follow_refit``). The baselines decide from the map alone and
    come back as they are."""
    rebuild = getattr(planner, "with_prior", None)
    return planner if rebuild is None else rebuild(prior)
