"""What a trained network is and what it was trained for, without torch (paper §IV-E, DESIGN §5).

The architecture choices, the network's binding to a problem, the map geometry a model was trained on and the
check that a model fits a problem. Everything here is plain data, so the mission-time planner can run an
exported ONNX model with ONNX Runtime alone (``planning.alphazero.model``: the ``.onnx`` file next to a
``.pt``) and the onboard worker never imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from planning.config import ConfigError, check_fields, setting

if TYPE_CHECKING:
    from planning.problem import PlanningProblem

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "default.pt"
"""The shipped model (its exported graph: ``models/default.onnx``)."""

Encoding = Literal["spatial", "covariance"]
Reward = Literal["gain", "ratio"]


@dataclass(frozen=True)
class Architecture:
    """The choices a user makes about the network (the rest follows from the problem)."""

    encoding: Encoding = "spatial"
    """Input encoding (see :mod:`planning.alphazero.features`)."""
    channels: int = setting(32, ge=4)
    """Encoder width ``C``."""
    blocks: int = setting(6, ge=1)
    """Non-bottleneck-1D residual blocks in the encoder (the paper: 10; 6 measured as good and faster here)."""
    pooling_every: int = setting(3, ge=0)
    """A global-pooling-bias block after every this many residual blocks; 0 removes them all (ablation)."""
    pooled_channels: int = setting(16, ge=1)
    """Channels pooled by each global-pooling-bias block."""
    head_channels: int = setting(16, ge=1)
    """Width of the three conv blocks in each head."""
    downsample: int = setting(0, ge=0)
    """ERFNet downsampler blocks after the stem (``covariance``: 2 turn 225² planes into 57²)."""
    value_scale: float = setting(30.0, gt=0.0)
    """``v = value_scale · softplus(z)``: returns are of order 10–150 (``gain``) or 1–50 (``ratio``), the
    pre-activation of order 1."""
    value_per_budget: bool = True
    """``v = (b / B) · value_scale · softplus(z)``: the value is proportional to the remaining budget fraction
    (read from the input's budget plane), the network learns the return *rate*. A sibling that costs more
    then loses value in proportion, which the plain head had to learn and under-learned."""
    reward: Reward = "gain"
    """The per-step reward the search adds up and whose sum (the return) the value head predicts; see
    :func:`planning.alphazero.search.step_reward`. A property of the trained network: a model is searched
    with the reward it was trained on."""
    summary: bool = False
    """``spatial`` only: five more planes after the paper's (:mod:`planning.alphazero.features`): which window
    cells are on the map, the whole map's ROI variance pooled onto the window's grid, the window's footprint
    on that coarse grid, the coarse grid's scale, and the remaining budget in seconds. With them one network
    sees a fixed ``window`` around the vehicle on any map size and still knows where the uncertainty is."""
    prior_planes: bool = False
    """``spatial`` only: ``L + 1`` constant planes at the end that say what the prior is against the camera
    (:mod:`planning.alphazero.features`): the noise share ``σ_n²(h_l) / (σ_n²(h_l) + σ²)`` of a single-cell
    image at each level, and ``log₂(ℓ / cell) / 4``. Without them the network sees the variance only as
    ``P_ii / σ²``, the same planes for a prior far above the camera's noise (each image nearly exact) and one
    below it (a cell known only after several images), where different missions are best."""
    window: int = setting(0, ge=0)
    """Cells a side of the map window the network is trained and run on (``summary`` models: required, and a
    map smaller than the window is padded into it); 0: the whole map (trained on one map size)."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.prior_planes and self.encoding != "spatial":
            raise ConfigError("network.prior_planes", f"needs the 'spatial' encoding, got {self.encoding!r}")
        if self.summary and (self.encoding != "spatial" or self.window == 0):
            raise ConfigError("network.summary", f"needs the 'spatial' encoding and a window > 0, got "
                                                 f"encoding {self.encoding!r}, window {self.window}")


@dataclass(frozen=True)
class NetworkConfig:
    """An architecture bound to a problem's input and action sizes; stored with every model file."""

    architecture: Architecture
    in_channels: int = setting(ge=1)
    """Input planes ``C_in`` (fixed by the encoding and the number of altitude levels)."""
    levels: int = setting(ge=1)
    """Altitude levels ``L`` of the lattice."""
    n_actions: int = setting(ge=1)
    """``A = L · N``; the ``covariance`` policy head is a linear layer onto exactly this many actions."""
    budget_channel: int = setting(ge=0)
    """Input plane holding the remaining budget fraction ``b / B`` (for ``value_per_budget``)."""

    def __post_init__(self) -> None:
        check_fields(self)


class ModelMismatch(ValueError):
    """A model file that cannot serve this problem (or is not a model file); ``str()`` is one line."""


@dataclass(frozen=True)
class ModelGeometry:
    """The problem a model was trained on."""

    rows: int
    cols: int
    resolution_m: float
    altitudes_m: tuple[float, ...]
    radius_m: float
    budget_s: float

    @classmethod
    def of(cls, problem: PlanningProblem) -> ModelGeometry:
        c = problem.config
        return cls(c.grid.rows, c.grid.cols, c.grid.resolution_m, tuple(c.altitudes_m), c.radius_m, c.budget_s)



def check_fits(config: NetworkConfig, geometry: ModelGeometry, problem: PlanningProblem,
               source: str = "model") -> None:
    """Raise :class:`ModelMismatch` unless this network can plan on ``problem``.

    ``spatial`` models run on any grid with the same number of altitude levels; ``covariance`` models only
    on the grid size (and so the action count) they were trained on.
    """
    from planning.alphazero.features import in_channels

    cfg, g = config, geometry
    levels = len(problem.config.altitudes_m)
    arch = cfg.architecture
    if cfg.levels != levels:
        raise ModelMismatch(f"alphazero: {source} was trained for {cfg.levels} altitude level(s) "
                            f"{list(g.altitudes_m)} m; this problem has {levels}: "
                            f"{list(problem.config.altitudes_m)} m")
    encoding = arch.encoding
    planes = in_channels(encoding, levels, arch.summary, arch.prior_planes)
    if cfg.in_channels != planes:
        raise ModelMismatch(f"alphazero: {source} expects {cfg.in_channels} input planes, but the "
                            f"'{encoding}' encoding gives {planes}")
    if encoding == "covariance" and cfg.n_actions != problem.lattice.size:
        grid = problem.grid
        raise ModelMismatch(f"alphazero: {source} uses the 'covariance' encoding for a {g.rows}×{g.cols} grid "
                            f"({cfg.n_actions} actions); this map is {grid.rows}×{grid.cols} "
                            f"({problem.lattice.size} actions): train one for it or use a 'spatial' model")
