"""The planning problem (paper §III, DESIGN §3): action lattice, flight-time cost, budget, state and reward.

Positions are ``(x_m, y_m, z_m)`` in the map's local frame (:mod:`mapping.grid`): ``x`` east, ``y`` north from
the map's south-west corner, ``z`` altitude above the map plane.

- **Lattice** ``A``: every cell centre at each altitude level, ``A = L · N`` actions (``L`` levels, ``N`` cells),
  index ``a = level · N + cell`` (altitude-major, cells in the grid's flat order).
- **Cost** of a move of length ``d`` (3-D Euclidean, vertical moves included): flight time with the trapezoidal
  speed profile (accelerate at ``a`` up to ``v``, cruise, brake at ``a``), plus a fixed per-measurement time
  ``t_m`` (capture / hover)::

      d_acc = min(d / 2, v² / (2a)),   t(d) = (d − 2 d_acc) / v + 2 √(2 d_acc / a),   c = t(d) + t_m

  At the defaults (``a = 2 m/s²``, ``v = 2 m/s``, ``t_m = 0``): 1 m → 1.414 s, 5 m → 3.5 s, 11 m → 6.5 s.
  Optionally (:class:`FlightModel`) the profile is jerk-limited (an S-curve, as autopilots fly: ArduCopter's
  WP_JERK, PX4's MPC_JERK_AUTO) and every leg pays an affine overhead ``c0 + c1·d`` (the correction the companion
  learns in flight, :mod:`companion.legtime`); the defaults are the trapezoid above, exactly.
- **Valid next actions**: lattice points with ``0 < d ≤ radius_m`` and ``c ≤`` the remaining budget (seconds
  compared with seconds). A zero-length move is not an action: it would re-measure the same footprint for free.
- **Reward** of measuring at ``a`` from position ``p`` (paper eq. 5, with a deliberate denominator)::

      r = (Tr_ROI(P⁻) − Tr_ROI(P⁺)) / (c(p, a) + c₀)

  ``ROI = {i : μ_i + β P⁻_ii ≥ μ_th}`` (eq. 4) is taken from the belief *before* the step and held fixed for
  the step. ``c₀ = reward_cost_offset_s`` (default 1 s, the offset the authors' code uses) stands for the
  per-measurement overhead a real mission pays on top of the flight (image capture, settling, replanning
  latency); it keeps the ratio finite for very short moves without changing which long moves are preferred.
  Set it to 0 for eq. 5 exactly (costs are then > 0 because zero-length moves are excluded).

Everything here is pure: no clocks, no I/O; randomness is a ``numpy.random.Generator`` passed in by the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from mapping import Belief, CameraModel, GPParams, Grid, MeasurementModel, RefitConfig, roi_mask, trace_reduction
from mapping.grid import FloatArray
from planning.config import ConfigError, check_fields, setting
from planning.prediction import ImageRows

Position = tuple[float, float, float]
"""``(x_m, y_m, z_m)`` in the map's local frame."""

IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

HISTORY_DEPTH = 2
"""How many previous ``(belief, position)`` steps a :class:`PlanningState` keeps (the paper's input history)."""

_ZERO_MOVE_M = 1e-6
_MOVES_CACHE = 128
"""Positions whose move costs :meth:`PlanningProblem.moves` keeps."""


@dataclass(frozen=True)
class FlightModel:
    """The speed profile of the multicopter between measurement positions: how long a leg of ``d`` metres takes.

    **Profile** ``p(d)``, a rest-to-rest move with speed ≤ ``v``, acceleration ≤ ``a`` and (optionally) jerk ≤ ``j``.
    Accelerating from rest to a peak speed ``u`` takes ``T(u) = u / a`` without a jerk limit; with one,
    ``T(u) = u / a + a / j`` when ``u ≥ a² / j`` (the acceleration reaches ``a``), else ``2 √(u / j)`` (a triangle of
    acceleration). Braking mirrors it, and the speed profile of either phase is point-symmetric, so each covers
    ``u · T(u) / 2``. Hence::

        d ≥ v · T(v):   p(d) = d / v + T(v)                      (cruise at v in between)
        d <  v · T(v):  p(d) = 2 T(u) with d = u · T(u), u < v:
                        d ≤ 2 a³ / j²:  p(d) = 4 ∛(d / (2 j))
                        else:           u = (a / 2) (√(a² / j² + 4 d / a) − a / j),  p(d) = 2 (u / a + a / j)

    Without a jerk limit this is the trapezoid of the module docstring (``T(u) = u / a``), computed by the same
    expression as before the jerk limit existed, bit for bit. (ArduCopter's S-curves also limit snap, raised-cosine
    jerk ramps of ~0.2 s at its defaults; this profile has constant-jerk ramps.)

    **Leg overhead**: ``t(d) = max(p(d) / 2, p(d) + c0 + c1 · d)`` for ``d > 0`` (``t(0) = 0``), with ``c0``
    = ``overhead_s`` and ``c1`` = ``overhead_s_per_m``: what a real vehicle adds to (or saves on) its profile per leg
    (blending through waypoints, restarts, acceptance radius; :mod:`companion.legtime` learns it in flight). The
    floor keeps a leg at no less than half its profile. ``c1 > −1/v`` keeps ``t`` increasing, so
    :meth:`max_distance_m` is its inverse.
    """

    acceleration_m_s2: float = setting(2.0, gt=0.0)
    """``a``: largest acceleration and deceleration, m/s²."""
    max_speed_m_s: float = setting(2.0, gt=0.0)
    """``v``: top speed, m/s."""
    measurement_time_s: float = setting(0.0, ge=0.0)
    """``t_m``: fixed time charged per measurement (capture, hover), seconds."""
    jerk_m_s3: float | None = setting(None, gt=0.0)
    """``j``: largest jerk, m/s³; ``null``: no limit (the trapezoid)."""
    overhead_s: float = 0.0
    """``c0``: time every leg takes beyond its profile (negative: less), seconds."""
    overhead_s_per_m: float = 0.0
    """``c1``: time per metre of leg beyond the profile, s/m; must be above ``−1 / max_speed_m_s``."""

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("overhead_s", "overhead_s_per_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ConfigError(name, f"must be a finite number, got {value!r}")
        floor = -1.0 / self.max_speed_m_s
        if self.overhead_s_per_m <= floor:
            raise ConfigError("overhead_s_per_m", f"must be > −1/max_speed_m_s = {floor:g} s/m (a longer leg "
                                                  f"must not take less time), got {self.overhead_s_per_m:g}")

    @property
    def has_overhead(self) -> bool:
        return self.overhead_s != 0.0 or self.overhead_s_per_m != 0.0

    def _ramp_s(self, speed_m_s: float) -> float:
        """``T(u)``: time to accelerate from rest to ``u`` (or to brake from it)."""
        a, j = self.acceleration_m_s2, self.jerk_m_s3
        if j is None:
            return speed_m_s / a
        if speed_m_s >= a * a / j:
            return speed_m_s / a + a / j
        return 2.0 * math.sqrt(speed_m_s / j)

    def profile_s(self, distance_m: NDArray[np.floating] | float) -> FloatArray:
        """``p(d)``: the rest-to-rest profile alone, for distances of any shape."""
        d = np.asarray(distance_m, dtype=np.float64)
        a, v, j = self.acceleration_m_s2, self.max_speed_m_s, self.jerk_m_s3
        if j is None:
            d_acc = np.minimum(d / 2.0, v * v / (2.0 * a))
            return (d - 2.0 * d_acc) / v + 2.0 * np.sqrt(2.0 * d_acc / a)
        ramp = self._ramp_s(v)
        d = np.maximum(d, 0.0)
        cruise = d / v + ramp
        knee_m = 2.0 * a ** 3 / (j * j)
        triangle = 4.0 * np.cbrt(d / (2.0 * j))
        u = 0.5 * a * (np.sqrt((a / j) ** 2 + 4.0 * d / a) - a / j)
        trapezoid = 2.0 * (u / a + a / j)
        short = np.where(d <= knee_m, triangle, trapezoid)
        return np.where(d >= v * ramp, cruise, short)

    def _profile_distance_m(self, time_s: float) -> float:
        """The inverse of :meth:`profile_s` (closed form)."""
        a, v, j = self.acceleration_m_s2, self.max_speed_m_s, self.jerk_m_s3
        if time_s <= 0:
            return 0.0
        if j is None:
            t_ramp = 2.0 * v / a  # accelerate to v and brake again
            if time_s <= t_ramp:
                return a * time_s * time_s / 4.0
            return v * v / a + v * (time_s - t_ramp)
        ramp = self._ramp_s(v)
        if time_s >= 2.0 * ramp:
            return v * (time_s - ramp)
        half = time_s / 2.0  # T(u) of the peak speed u reached
        u = a * (half - a / j) if half >= 2.0 * a / j else j * half * half / 4.0
        return u * half

    def flight_time_s(self, distance_m: NDArray[np.floating] | float) -> FloatArray:
        """``t(d)`` for distances of any shape (no per-measurement time)."""
        p = self.profile_s(distance_m)
        if not self.has_overhead:
            return p
        d = np.asarray(distance_m, dtype=np.float64)
        t = np.maximum(0.5 * p, p + self.overhead_s + self.overhead_s_per_m * d)
        return np.where(d > 0.0, t, 0.0)

    def cost_s(self, distance_m: NDArray[np.floating] | float) -> FloatArray:
        """Budget charged for a measurement at the end of a move: ``t(d) + t_m``."""
        return self.flight_time_s(distance_m) + self.measurement_time_s

    def max_distance_m(self, time_s: float) -> float:
        """The longest move whose flight time fits in ``time_s`` (the inverse of ``t``: closed form without a leg
        overhead, else by bisection to machine precision)."""
        if not self.has_overhead:
            return self._profile_distance_m(time_s)
        if time_s <= 0 or float(self.flight_time_s(1e-12)) > time_s:
            return 0.0
        lo, hi = 0.0, max(1.0, self._profile_distance_m(2.0 * time_s))  # t(d) ≥ p(d)/2
        while float(self.flight_time_s(hi)) <= time_s:
            lo, hi = hi, 2.0 * hi
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):
                break
            if float(self.flight_time_s(mid)) <= time_s:
                lo = mid
            else:
                hi = mid
        return lo

    def with_overhead(self, overhead_s: float, overhead_s_per_m: float) -> FlightModel:
        """This profile with the leg overhead ``c0 + c1·d`` (``c1`` raised to ``−0.5/v`` if below: a learnt
        correction must not make long legs nearly free)."""
        return replace(self, overhead_s=float(overhead_s),
                       overhead_s_per_m=max(float(overhead_s_per_m), -0.5 / self.max_speed_m_s))


def _within(distances_m: FloatArray, radius_m: float) -> BoolArray:
    """Moves that go somewhere and reach at most ``radius_m`` (the distance part of a valid action)."""
    return (distances_m > _ZERO_MOVE_M) & (distances_m <= radius_m + 1e-9)


def distances_m(origin_m: Position | NDArray[np.floating], points_m: NDArray[np.floating]) -> FloatArray:
    """3-D Euclidean distances ``[...]`` from one position to points ``[..., 3]``."""
    diff = np.asarray(points_m, dtype=np.float64) - np.asarray(origin_m, dtype=np.float64)
    return np.sqrt(np.einsum("...k,...k->...", diff, diff))


@dataclass(frozen=True)
class Lattice:
    """The discrete action set: every cell centre of ``grid`` at each altitude in ``altitudes_m``."""

    grid: Grid
    altitudes_m: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.altitudes_m or any(not (math.isfinite(h) and h > 0) for h in self.altitudes_m):
            raise ValueError(f"lattice: altitudes must be positive metres, got {self.altitudes_m!r}")
        if len(set(self.altitudes_m)) != len(self.altitudes_m):
            raise ValueError(f"lattice: altitudes must be distinct, got {self.altitudes_m!r}")

    @property
    def size(self) -> int:
        """``A = L · N``."""
        return len(self.altitudes_m) * self.grid.n_cells

    @cached_property
    def positions(self) -> FloatArray:
        """``[A, 3]`` positions in metres, read-only; row ``a = level · N + cell``."""
        xy = np.tile(self.grid.centres_m, (len(self.altitudes_m), 1))
        z = np.repeat(np.asarray(self.altitudes_m, dtype=np.float64), self.grid.n_cells)
        p = np.column_stack([xy, z])
        p.setflags(write=False)
        return p

    def position(self, index: int) -> Position:
        """The position of action ``index``."""
        if not 0 <= index < self.size:
            raise IndexError(f"lattice: action index {index} outside [0, {self.size})")
        x, y, z = self.positions[index]
        return (float(x), float(y), float(z))

    def index_of(self, position_m: Position | NDArray[np.floating], tolerance_m: float = 1e-6) -> int | None:
        """The action at ``position_m`` (within ``tolerance_m``), or ``None`` when it is not a lattice point."""
        d = distances_m(position_m, self.positions)
        a = int(np.argmin(d))
        return a if d[a] <= tolerance_m else None

    def cell_and_level(self, index: int | IntArray) -> tuple[IntArray, IntArray]:
        """``(cell, level)`` of action indices."""
        level, cell = np.divmod(np.asarray(index, dtype=np.intp), self.grid.n_cells)
        return cell, level


@dataclass(frozen=True)
class GPConfig(GPParams):
    """The prior of the map belief (``problem.gp``) and whether a mission refits it from its own images."""

    fit: RefitConfig | None = None
    """``null``: the prior stays as configured for the whole mission; a mapping (``{}`` for the defaults of
    :class:`mapping.RefitConfig`): ``σ²`` and ``ℓ`` are refitted by ML-II from the images fused so far, within
    bounds, after a number of images (:mod:`mapping.refit`)."""

    @property
    def params(self) -> GPParams:
        """The prior alone (what a :class:`mapping.PriorRefit` starts from)."""
        return GPParams(self.variance, self.lengthscale_m, self.mean)


@dataclass(frozen=True)
class ProblemConfig:
    """Everything that defines a planning problem; the presets below are instances."""

    grid: Grid = Grid(15, 15, 2.5)
    """Map geometry: ``rows × cols`` cells of side ``resolution_m``."""
    camera: CameraModel = CameraModel()
    """Sensor footprint, noise and resolution."""
    gp: GPConfig = GPConfig()
    """Prior of the map belief (Matérn-3/2) and its onboard refit."""
    altitudes_m: tuple[float, ...] = setting((8.0, 14.0), gt=0.0, min_len=1)
    """Altitude levels of the lattice, metres."""
    flight: FlightModel = FlightModel()
    """Speed profile and per-measurement time."""
    budget_s: float = setting(150.0, gt=0.0)
    """Mission budget ``B`` in seconds of effective mission time (flight + measurement + planning)."""
    start_m: tuple[float, float, float] = (2.0, 2.0, 14.0)
    """Where the vehicle is when the mission starts (no measurement is taken there)."""
    radius_m: float = setting(11.0, gt=0.0)
    """Valid next actions lie within this 3-D distance of the vehicle, metres."""
    roi_threshold: float = 0.4
    """``μ_th`` of the planning ROI ``μ_i + β P_ii ≥ μ_th``."""
    roi_beta: float = setting(0.0, ge=0.0)
    """``β`` of the planning ROI."""
    reward_cost_offset_s: float = setting(1.0, ge=0.0)
    """``c₀`` in the reward's denominator ``c + c₀`` (see the module docstring), seconds."""

    def __post_init__(self) -> None:
        check_fields(self)
        if len(set(self.altitudes_m)) != len(self.altitudes_m):
            raise ConfigError("altitudes_m", f"must be distinct, got {list(self.altitudes_m)}")
        x, y, z = self.start_m
        if not (self.grid.contains(x, y) and math.isfinite(z) and z > 0):
            raise ConfigError(
                "start_m",
                f"must lie over the map (x in [0, {self.grid.width_m}], y in [0, {self.grid.height_m}] m) "
                f"at a positive altitude, got {list(self.start_m)}",
            )


PRESETS: dict[str, ProblemConfig] = {
    # Paper §V-B: 40 m square at 4 m, 200 actions.
    "ablation": ProblemConfig(grid=Grid(10, 10, 4.0)),
    # Paper §V-C: 37.5 m square at 2.5 m, 450 actions, ≈ 80–115 valid within 11 m.
    "benchmark": ProblemConfig(grid=Grid(15, 15, 2.5)),
}
"""Named problems; both: budget 150 s, start (2, 2, 14) m, altitudes (8, 14) m, radius 11 m."""


def preset(name: str) -> ProblemConfig:
    """The named preset, or a one-line error listing the accepted names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError("preset", f"must be one of {', '.join(sorted(PRESETS))}, got {name!r}") from None


@dataclass(frozen=True)
class PlanningState:
    """What a planner sees; immutable (the belief's arrays are read-only)."""

    belief: Belief
    """Current map belief ``N(μ, P)``."""
    position_m: Position
    """Where the vehicle is (the last measurement, or the start)."""
    budget_s: float
    """Remaining budget, seconds of effective mission time."""
    elapsed_s: float = 0.0
    """Effective mission time spent so far, seconds."""
    history: tuple[tuple[Belief, Position], ...] = ()
    """Up to :data:`HISTORY_DEPTH` previous ``(belief, position)``, newest first."""

    def advanced(self, belief: Belief, position_m: Position, spent_s: float) -> PlanningState:
        """The state after moving to ``position_m``, fusing into ``belief`` and spending ``spent_s``."""
        history = ((self.belief, self.position_m), *self.history)[:HISTORY_DEPTH]
        return PlanningState(belief, tuple(float(v) for v in position_m),  # type: ignore[arg-type]
                             self.budget_s - spent_s, self.elapsed_s + spent_s, history)

    def charged(self, spent_s: float) -> PlanningState:
        """The same state with ``spent_s`` more of the budget spent (e.g. planning time) without moving."""
        return PlanningState(self.belief, self.position_m, self.budget_s - spent_s, self.elapsed_s + spent_s,
                             self.history)


@dataclass(frozen=True)
class Plan:
    """A planner's answer: the next measurement position and the rest of its horizon."""

    waypoints_m: tuple[Position, ...]
    """Planned measurement positions, first = next; empty when nothing is reachable (mission over)."""

    @property
    def next_m(self) -> Position | None:
        """The next measurement position, ``None`` when the plan is empty."""
        return self.waypoints_m[0] if self.waypoints_m else None

    @property
    def done(self) -> bool:
        return not self.waypoints_m

    @classmethod
    def of(cls, positions: NDArray[np.floating] | list[Position]) -> Plan:
        """A plan from an ``[n, 3]`` array or a list of positions."""
        return cls(tuple((float(p[0]), float(p[1]), float(p[2])) for p in np.asarray(positions).reshape(-1, 3)))


class PlanningProblem:
    """A :class:`ProblemConfig` with the derived lattice and per-action measurement models (cached).

    Immutable by convention; planners share one instance, one plan at a time: the caches it fills as it is used
    (measurement models, :attr:`images`, :meth:`moves`) are not guarded against two threads filling them at
    once. Nothing here plans concurrently on one problem (the companion's planner owns its problem in its own
    worker; parallel evaluation and self-play use processes).
    """

    def __init__(self, config: ProblemConfig) -> None:
        self.config = config
        self.grid = config.grid
        self.camera = config.camera
        self.flight = config.flight
        self.lattice = Lattice(config.grid, config.altitudes_m)
        self._models: list[MeasurementModel | None] = [None] * self.lattice.size
        self._footprints: dict[tuple[int, int, int, int, int], MeasurementModel] = {}
        self._prior: Belief | None = None
        self._images: ImageRows | None = None
        self._moves_slot: dict[bytes, int] = {}  # see moves(); np.empty: pages are touched only when used
        self._moves_keys: list[bytes] = [b""] * _MOVES_CACHE
        self._moves_next = 0
        self._moves_cost: FloatArray = np.empty((_MOVES_CACHE, self.lattice.size))
        self._moves_near: BoolArray = np.empty((_MOVES_CACHE, self.lattice.size), dtype=bool)

    @classmethod
    def from_preset(cls, name: str) -> PlanningProblem:
        return cls(preset(name))

    def variant(self, config: ProblemConfig) -> PlanningProblem:
        """A problem for ``config`` that shares this one's measurement models when its grid, camera and
        altitudes are this one's (self-play draws a prior, a budget and a start per episode)."""
        other = PlanningProblem(config)
        if (config.grid, config.camera, tuple(config.altitudes_m)) == (self.grid, self.camera,
                                                                       tuple(self.config.altitudes_m)):
            other._models, other._footprints = self._models, self._footprints
            other._images = self.images
        return other

    def with_prior(self, prior: GPParams) -> PlanningProblem:
        """This problem with the map's prior ``σ², ℓ, μ₀`` replaced by ``prior`` (an onboard refit's,
        ``problem.gp.fit``), its refit settings kept; ``self`` when it is already the prior."""
        gp = self.config.gp
        if (gp.variance, gp.lengthscale_m, gp.mean) == (prior.variance, prior.lengthscale_m, prior.mean):
            return self
        return self.variant(replace(self.config, gp=replace(gp, variance=prior.variance,
                                                               lengthscale_m=prior.lengthscale_m, mean=prior.mean)))

    # --- states ---------------------------------------------------------------------------------------------
    def prior_belief(self) -> Belief:
        """The prior map, built once (its arrays are read-only, so every caller shares it: at 3,000 cells the
        kernel matrix takes seconds)."""
        if self._prior is None:
            self._prior = Belief.prior(self.grid, self.config.gp)
        return self._prior

    def initial_state(self, belief: Belief | None = None) -> PlanningState:
        """The state at the start of a mission: prior (or the given) belief, start position, full budget."""
        x, y, z = self.config.start_m
        return PlanningState(belief if belief is not None else self.prior_belief(), (x, y, z),
                             self.config.budget_s)

    # --- bounds and validity --------------------------------------------------------------------------------
    @property
    def bounds_m(self) -> tuple[FloatArray, FloatArray]:
        """``(lower [3], upper [3])`` box of continuous measurement positions: the map and the altitude range."""
        lo = np.array([0.0, 0.0, min(self.config.altitudes_m)])
        hi = np.array([self.grid.width_m, self.grid.height_m, max(self.config.altitudes_m)])
        return lo, hi

    def in_bounds(self, position_m: Position | NDArray[np.floating], tolerance_m: float = 1e-9) -> bool:
        lo, hi = self.bounds_m
        p = np.asarray(position_m, dtype=np.float64)
        return bool(np.all(p >= lo - tolerance_m) and np.all(p <= hi + tolerance_m))

    def cost_s(self, origin_m: Position | NDArray[np.floating], points_m: NDArray[np.floating]) -> FloatArray:
        """Budget charged for measuring at each of ``points_m [..., 3]`` next, from ``origin_m``."""
        return self.flight.cost_s(distances_m(origin_m, points_m))

    def path_cost_s(self, origin_m: Position | NDArray[np.floating], path_m: NDArray[np.floating]) -> float:
        """Total cost of measuring at each point of ``path_m [n, 3]`` in turn (eq. 2 plus measurement times)."""
        pts = np.vstack([np.asarray(origin_m, dtype=np.float64)[None, :], np.asarray(path_m).reshape(-1, 3)])
        steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        return float(self.flight.cost_s(steps).sum())

    def valid_mask(self, position_m: Position | NDArray[np.floating], budget_s: float,
                   radius_m: float | None = None) -> BoolArray:
        """``[A]``: lattice actions with ``0 < d ≤ radius`` and cost ``≤ budget_s`` from ``position_m``."""
        r = self.config.radius_m if radius_m is None else radius_m
        d = distances_m(position_m, self.lattice.positions)
        return _within(d, r) & (self.flight.cost_s(d) <= budget_s)

    def moves(self, position_m: Position | NDArray[np.floating], budget_s: float) -> tuple[BoolArray, FloatArray]:
        """``(valid [A], cost_s [A])``: :meth:`valid_mask` and the cost of every lattice action from
        ``position_m``, from one set of distances. Both are kept for the last ``_MOVES_CACHE`` positions, in one
        preallocated block (a search meets the same lattice points again and again; ≈ 4 MB at 40 × 40 cells and
        two levels); the arrays returned are the caller's."""
        key = np.asarray(position_m, dtype=np.float64).tobytes()
        slot = self._moves_slot.get(key)
        if slot is None:
            slot = self._moves_next
            self._moves_next = (slot + 1) % _MOVES_CACHE
            self._moves_slot.pop(self._moves_keys[slot], None)
            d = distances_m(position_m, self.lattice.positions)
            self._moves_cost[slot] = self.flight.cost_s(d)
            self._moves_near[slot] = _within(d, self.config.radius_m)
            self._moves_keys[slot] = key
            self._moves_slot[key] = slot
        cost = self._moves_cost[slot].copy()
        return self._moves_near[slot] & (cost <= budget_s), cost

    def valid_actions(self, state: PlanningState, radius_m: float | None = None) -> IntArray:
        """Indices of the valid next actions from ``state`` (ascending)."""
        return np.flatnonzero(self.valid_mask(state.position_m, state.budget_s, radius_m))

    # --- sensing and reward ---------------------------------------------------------------------------------
    def action_model(self, index: int) -> MeasurementModel:
        """``H``, ``R`` of an image at lattice action ``index`` (computed once)."""
        model = self._models[index]
        if model is None:
            x, y, z = self.lattice.position(index)
            model = self.camera.measurement_model(self.grid, x, y, z)
            self._models[index] = model
        return model

    @property
    def images(self) -> ImageRows:
        """Every lattice action's image as rows over shared supports (filled as actions are asked for), for
        :meth:`PredictedCovariance.action_gains`."""
        if self._images is None:
            self._images = ImageRows(self.action_model, self.lattice.size)
        return self._images

    def measurement_model(self, position_m: Position | NDArray[np.floating]) -> MeasurementModel:
        """``H``, ``R`` of an image at any position, e.g. a continuous one of CMA-ES.

        ``H`` depends on the position only through the covered cell ranges and the block factor, so it is
        cached under that key; ``R`` is computed for the exact altitude.
        """
        x, y, z = (float(v) for v in position_m)
        rows, cols = self.camera.footprint_cells(self.grid, x, y, z)
        if rows.size == 0 or cols.size == 0 or not (math.isfinite(z) and z > 0):
            return self.camera.measurement_model(self.grid, x, y, z)
        key = (int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1]), self.camera.block_factor(z))
        template = self._footprints.get(key)
        if template is None:
            template = self.camera.measurement_model(self.grid, x, y, z)
            self._footprints[key] = template
        return MeasurementModel(template.cells, template.h, self.camera.noise_variance(z), z)

    def roi(self, belief: Belief) -> BoolArray:
        """``[N]`` planning ROI ``μ_i + β P_ii ≥ μ_th`` of a belief (eq. 4)."""
        return self.roi_of(belief.mean, belief.variance)

    def roi_of(self, mean: FloatArray, variance: FloatArray, beta: float | None = None) -> BoolArray:
        """``[N]`` planning ROI from a mean ``[N]`` and a variance ``[N]`` (e.g. one predicted in a search);
        ``beta`` instead of the configured ``β`` when given."""
        return roi_mask(mean, variance, self.config.roi_threshold, self.config.roi_beta if beta is None else beta)

    def reward(self, gain: float | FloatArray, cost_s: float | FloatArray) -> FloatArray:
        """``gain / (cost_s + c₀)``; see the module docstring for why ``c₀``."""
        denominator = np.asarray(cost_s, dtype=np.float64) + self.config.reward_cost_offset_s
        return np.asarray(gain, dtype=np.float64) / np.maximum(denominator, 1e-9)

    def gain(self, cov: FloatArray, model: MeasurementModel, roi: BoolArray) -> float:
        """``Tr_ROI(P⁻) − Tr_ROI(P⁺)`` of one image, without forming ``P⁺``."""
        return trace_reduction(cov, model, roi)

    def action_rewards(self, state: PlanningState, actions: IntArray, roi: BoolArray | None = None) -> FloatArray:
        """``[len(actions)]`` one-step rewards of lattice actions from ``state``."""
        roi = self.roi(state.belief) if roi is None else roi
        gains = np.array([self.gain(state.belief.cov, self.action_model(int(a)), roi) for a in actions])
        return self.reward(gains, self.cost_s(state.position_m, self.lattice.positions[actions]))
