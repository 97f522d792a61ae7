"""Model files: a trained network with what it was trained for, and the check that it fits a problem.

A model file is a ``torch.save`` of plain data (loaded with ``weights_only=True``, so a file cannot run code)::

    {"format": "ipp-alphazero-model/1", "network": {...NetworkConfig...}, "geometry": {...ModelGeometry...},
     "state_dict": {...}, "provenance": {...free-form: command, seed, iterations, wall time...}}

This module and :func:`mapping.fields.load_raster` are the pure core's only file access: the planner has to
find its shipped default model (``models/default.pt`` next to this file) by itself.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from planning.alphazero.features import budget_channel, in_channels
from planning.alphazero.network import Architecture, NetworkConfig, PolicyValueNet
from planning.alphazero.spec import DEFAULT_MODEL, ModelGeometry, ModelMismatch, check_fits
from planning.config import from_mapping, to_mapping
from planning.problem import PlanningProblem

__all__ = ["DEFAULT_MODEL", "FORMAT", "Model", "ModelGeometry", "ModelMismatch", "load_model", "model_from_payload",
           "model_payload", "network_config", "new_model", "save_model", "warm_start"]

FORMAT = "ipp-alphazero-model/1"


@dataclass(frozen=True)
class Model:
    """A network with its configuration, geometry and provenance."""

    net: PolicyValueNet
    geometry: ModelGeometry
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def config(self) -> NetworkConfig:
        return self.net.config

    def check_fits(self, problem: PlanningProblem, source: str = "model") -> None:
        """Raise :class:`ModelMismatch` unless this network can plan on ``problem`` (:func:`spec.check_fits`)."""
        check_fits(self.config, self.geometry, problem, source)


def network_config(problem: PlanningProblem, architecture: Architecture) -> NetworkConfig:
    """``architecture`` bound to ``problem``'s input planes and actions."""
    levels = len(problem.config.altitudes_m)
    a = architecture
    return NetworkConfig(a, in_channels(a.encoding, levels, a.summary, a.prior_planes), levels,
                         problem.lattice.size, budget_channel(a.encoding, levels, a.summary))


def new_model(problem: PlanningProblem, architecture: Architecture, seed: int) -> Model:
    """A freshly initialised network for ``problem`` (initialisation seeded by ``seed``)."""
    torch.manual_seed(seed)
    return Model(PolicyValueNet(network_config(problem, architecture)), ModelGeometry.of(problem))


def warm_start(model: Model, source: Model) -> int:
    """Copy ``source``'s weights into ``model`` where they fit (see ``TrainConfig.init_model``); returns how
    many tensors were copied. The first convolution of a network with more input planes gets the old
    weights for the old planes and zeros for the new ones."""
    target = model.net.state_dict()
    copied = 0
    with torch.no_grad():
        for key, old in source.net.state_dict().items():
            new = target.get(key)
            if new is None:
                continue
            if new.shape == old.shape:
                new.copy_(old)
                copied += 1
            elif key == "stem.0.weight" and new.shape[0] == old.shape[0] and new.shape[2:] == old.shape[2:] \
                    and new.shape[1] > old.shape[1]:
                new.zero_()
                new[:, :old.shape[1]] = old
                copied += 1
    model.net.load_state_dict(target)
    return copied


def model_payload(model: Model) -> dict[str, Any]:
    """The plain-data form of a model file."""
    return {"format": FORMAT, "network": to_mapping(model.config), "geometry": to_mapping(model.geometry),
            "state_dict": model.net.state_dict(), "provenance": dict(model.provenance)}


def model_from_payload(payload: Any, source: str = "model") -> Model:
    """The inverse of :func:`model_payload`."""
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ModelMismatch(f"alphazero: {source} is not a model file of format {FORMAT} (found {found!r})")
    config = from_mapping(NetworkConfig, payload["network"], path="network")
    net = PolicyValueNet(config)
    try:
        net.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ModelMismatch(f"alphazero: {source} has weights that do not match its network ({first})") from None
    net.eval()
    return Model(net, from_mapping(ModelGeometry, payload["geometry"], path="geometry"),
                 dict(payload.get("provenance", {})))


def save_model(model: Model, path: str | os.PathLike[str]) -> None:
    """Write a model file atomically (a temporary file in the same folder, then a rename)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    torch.save(model_payload(model), tmp)
    os.replace(tmp, target)


def load_model(path: str | os.PathLike[str] | None = None) -> Model:
    """Read a model file (the shipped default when ``path`` is ``None`` or empty)."""
    target = Path(path) if path else DEFAULT_MODEL
    if not target.is_file():
        raise ModelMismatch(f"alphazero: model file {target} does not exist")
    try:
        payload = torch.load(target, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 — any unreadable file is the same user error
        raise ModelMismatch(f"alphazero: cannot read model file {target} ({type(exc).__name__})") from None
    return model_from_payload(payload, source=f"model file {target}")
