"""PUCT tree search guided by the policy-value network (paper §IV-D, eq. 7; DESIGN §5), with a PUCT or Gumbel root.

A node is a state reached inside the tree: its covariance ``P`` (the only part of the belief that evolves:
a predicted measurement changes ``P`` but not the mean), position, remaining budget and the snapshots of the
path it was reached by (its input history). ``P`` is held in low-rank form, ``P = P₀ − FᵀF`` with ``P₀`` the
root's covariance and ``F`` the stacked whitened gains of the images along the path
(:class:`~planning.prediction.PredictedCovariance`): a node costs ``O(depth · m · N)`` memory, not ``N²``
(20 MB at 40 × 40 cells), and nodes point only down, so a finished tree is freed at once, without waiting
for the cycle collector. Its children are explicit :class:`Node` objects, one slot per valid action;
per-action statistics live in small arrays on the parent (``child_n``, ``child_w``, ``child_r``). The planning
ROI is fixed from the root's belief.

Selection at a node with visits ``N(s) = Σ_a N(s, a)``::

    PUCT(s, a) = Q̃(s, a) + P_a(s) · √N(s) / (1 + N(s, a)) · (c1 + log((N(s) + c2 + 1) / c2))

``Q(s, a) = r(s, a) + γ V(s')`` averaged over the simulations through ``a`` (γ = 1, paper §IV-A), min-max
normalised to ``Q̃ ∈ [0, 1]`` over the node's visited actions. An unvisited action takes the node's mean value
``V̄(s) = (v(s) + Σ_a W(s, a)) / (1 + N(s))`` (the network's estimate counted as one sample, then every return
backed up through ``s``) as its ``Q``, normalised on the same scale and clipped to [0, 1] (first-play value).
While fewer than two visited actions differ, every ``Q̃`` is 0.5: with one visited action the min-max range
would be set by ``V̄`` itself, which trails that action's ``Q`` by construction and would rank it 1 and every
other 0 forever. At ``N(s) = 0`` every ``U`` is 0 and eq. 7 ties; the tie goes to the highest prior.

Rewards (:func:`step_reward`): ``gain`` — the ROI trace reduction ``ΔTr_ROI / σ²`` of the image (in units of
the prior variance σ², so one fully resolved cell ≈ 1); its sum over a mission is the total reduction, which is
what the paper's eq. 1 maximises once the budget is used up (``I/C`` with ``C = B``). ``ratio`` — the paper's
eq. 5 per step, ``ΔTr_ROI / (c + c₀)`` (:meth:`PlanningProblem.reward`). The sum of per-step ratios is not the
ratio of sums: it pays for many cheap images, and a network trained on it learned exactly that (docs/alphazero.md:
higher return than greedy, worse final ROI uncertainty), so ``gain`` is the default.

An edge is valid when the move is at most ``radius`` long and its flight cost (s) fits in the node's
remaining budget (s): :meth:`PlanningProblem.valid_mask`. A node with no valid action is terminal (value 0).
A node at ``max_depth`` is evaluated but never expanded, so later simulations end there too.

Training only (``SearchConfig.training``): Dirichlet noise on the root prior, ``P ← (1 − ε) p + ε η``,
``η ~ Dir(δ)`` (eq. 9); forced playouts at the root, ``n_forced(a) = √(k P_a N(s))`` for actions that already
have a visit (Wu 2019); and the pruned policy target (:func:`pruned_visits`). At mission time none of them
run, whatever the other settings say.

Root rule (``SearchConfig.root``): ``puct`` selects at the root by eq. 7 like everywhere else; ``gumbel``
schedules the root's actions by Gumbel-top-k and sequential halving and plays the best finalist
(:mod:`planning.alphazero.gumbel`), with PUCT below the root.

Batched leaf evaluation: up to ``batch_size`` leaves are selected one after another with a *virtual loss* (each
edge on a pending path counts one extra visit that returned 0, so the next selection prefers other paths), then
evaluated by one network call, then backed up. ``batch_size = 1`` is the plain sequential search.

Deferred final leaves (``SearchConfig.defer_final_leaves``, mission time with the PUCT root): once the last
batch is selected every visit count is final, and the plan (the most visited root action, then the most visited
child at each step below it) reads values only to break a tie in visits. So the last batch is evaluated only
when a tie along that chain involves an action a pending leaf lies below (:func:`plan_is_settled`); otherwise
its leaves are left unevaluated and the plan is the one the full search gives (their visits count, their returns
are missing from ``Q``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from mapping.grid import FloatArray
from mapping.kalman import Belief
from planning.alphazero import gumbel
from planning.alphazero.features import FeatureEncoder, Snapshot, state_snapshots
from planning.alphazero.inference import Evaluator
from planning.alphazero.spec import Reward
from planning.config import check_fields, setting
from planning.prediction import PredictedCovariance
from planning.problem import HISTORY_DEPTH, BoolArray, IntArray, PlanningProblem, PlanningState

RootRule = Literal["puct", "gumbel"]


def step_reward(problem: PlanningProblem, kind: Reward, gain: float, cost_s: float) -> float:
    """The reward of one image with ROI trace reduction ``gain`` and cost ``cost_s`` (see the module docstring)."""
    if kind == "gain":
        return gain / problem.config.gp.variance
    return float(problem.reward(gain, cost_s))


@dataclass(frozen=True)
class SearchConfig:
    """Settings of one tree search. Defaults are the mission-time settings."""

    simulations: int = setting(16, ge=1)
    """Simulations per search (each adds one leaf or re-reaches a terminal one)."""
    batch_size: int = setting(4, ge=1)
    """Leaves evaluated per network call (virtual loss); 1 = sequential search."""
    c1: float = setting(4.0, gt=0.0)
    """Exploration constant ``c1`` of eq. 7 (training schedules it from 15 down to 4)."""
    c2: float = setting(10000.0, gt=0.0)
    """Exploration constant ``c2`` of eq. 7 (paper: 10000)."""
    max_depth: int = setting(8, ge=1)
    """Nodes this deep below the root are never expanded."""
    training: bool = False
    """Self-play: root noise, forced playouts and pruned targets on. Never at mission time."""
    dirichlet_epsilon: float = setting(0.25, ge=0.0, le=1.0)
    """``ε`` of eq. 9 (training only)."""
    dirichlet_alpha: float = setting(1.0, gt=0.0)
    """Concentration ``δ`` of the root noise (training only; scheduled 1.0 → 0.3)."""
    forced_playouts: bool = True
    """Forced playouts and target pruning at the root (training only)."""
    forced_k: float = setting(2.0, gt=0.0)
    """``k`` in ``n_forced = √(k P N)`` (KataGo: 2)."""
    root: RootRule = "puct"
    """Root action selection: ``puct`` (eq. 7, as below it) or ``gumbel`` (:mod:`planning.alphazero.gumbel`:
    Gumbel-top-k and sequential halving; in training it replaces root noise and forced playouts)."""
    gumbel_considered: int = setting(8, ge=1)
    """``m``: actions the Gumbel root considers (sequential halving starts with them)."""
    gumbel_c_visit: float = setting(50.0, ge=0.0)
    """``c_visit`` of ``σ(q̂) = (c_visit + max N) · c_scale · q̂``."""
    gumbel_c_scale: float = setting(0.1, gt=0.0)
    """``c_scale`` of ``σ(q̂)``."""
    greedy_prior: float = setting(0.0, ge=0.0, le=1.0)
    """``λ``: the root prior becomes ``(1 − λ) p + λ g``, ``g`` one-hot on the action of highest one-step
    reward (the greedy planner's choice), so the search always weighs that action against the network's; not
    applied while every reward is 0 (empty planning ROI)."""
    unmeasured_in_roi: bool = False
    """Where the prior mean ``μ₀`` is below the ROI threshold ``μ_th``, plan for the ROI of
    ``β = max(β, 2 (μ_th − μ₀) / σ²)``, which keeps a cell in it until it is measured (:func:`planning_roi`)."""
    defer_final_leaves: bool = True
    """PUCT root at mission time: evaluate the last batch's leaves only when their values can change the plan
    (:meth:`TreeSearch.run`); the plan is the same either way. Ignored in training and with the Gumbel root,
    whose targets and finalists read every value."""

    def __post_init__(self) -> None:
        check_fields(self)


def planning_roi(problem: PlanningProblem, belief: Belief, unmeasured_in_roi: bool) -> BoolArray:
    """``[N]`` the ROI a search plans for: the problem's (eq. 4), or with ``unmeasured_in_roi`` and a prior mean
    ``μ₀`` below the threshold ``μ_th``, the confidence-based level set ``μ_i + β P_ii ≥ μ_th`` with
    ``β = 2 (μ_th − μ₀) / σ²``: a cell at the prior mean stays in it until its variance has halved, i.e. until
    it is measured (a far image's correlation tail does not remove it, as it would at exactly
    ``μ₀ + β σ² = μ_th``), and a cell measured high stays in it.

    With ``β = 0`` and ``μ₀ < μ_th`` (a calibrated prior on a field mostly below the threshold, e.g. the
    Jacksboro DEM, ``μ₀`` 0.34–0.39 against 0.4) no unmeasured cell is in the ROI: at the start of a mission the
    ROI is empty, every reward is 0, and the network, trained where ``μ₀ = 0.5`` puts every unmeasured cell in
    it, sees empty ROI planes. Nothing then draws the vehicle to an unvisited part of the map, and the missions
    that start far from the high ground end with most of it unseen. With this ``β`` an unmeasured cell counts
    until it is measured, as in training; on a prior whose mean is at or above the threshold (the paper's, the
    random fields') nothing changes."""
    c = problem.config
    beta = c.roi_beta
    if unmeasured_in_roi and c.gp.mean < c.roi_threshold:
        beta = max(beta, 2.0 * (c.roi_threshold - c.gp.mean) / c.gp.variance)
    return problem.roi_of(belief.mean, belief.variance, beta)


class Node:
    """A state inside the tree; see the module docstring."""

    __slots__ = ("_cov", "position_m", "budget_s", "depth", "actions", "costs_s", "prior", "value",
                 "child_n", "child_w", "child_r", "children", "features", "history", "logit_index", "moves")

    def __init__(self, cov: PredictedCovariance | None, position_m: FloatArray, budget_s: float, depth: int,
                 history: tuple[Snapshot, ...], actions: IntArray, costs_s: FloatArray) -> None:
        self._cov = cov                     # P = P₀ − FᵀF, F [M, N]: nothing N×N is held per node
        self.position_m = position_m        # [3]
        self.budget_s = budget_s
        self.depth = depth
        self.history = history              # up to HISTORY_DEPTH earlier snapshots, newest first
        self.actions = actions              # [K] valid lattice actions, ascending
        self.costs_s = costs_s              # [K] cost of each from here, s
        k = len(actions)
        self.prior: FloatArray = np.full(k, 1.0 / max(k, 1))  # [K], set by the network
        self.value: float | None = 0.0 if k == 0 else None     # network value; None until evaluated
        self.child_n = np.zeros(k)          # [K] visits (virtual ones included while pending)
        self.child_w = np.zeros(k)          # [K] summed returns r + γ G through each action
        self.child_r = np.full(k, np.nan)   # [K] reward of each action, known once the child exists
        self.children: list[Node | None] = [None] * k
        self.features: NDArray[np.float32] | None = None
        self.logit_index: IntArray = actions  # [K] where each action's logit is in the network's output
        self.moves: tuple[BoolArray, FloatArray] | None = None  # (valid [A], cost [A]) until the leaf is made

    @property
    def cov(self) -> PredictedCovariance:
        """``P`` at this node; a leaf's is predicted when it is made, i.e. evaluated (:meth:`TreeSearch._make`)."""
        if self._cov is None:
            raise RuntimeError("alphazero: a leaf's covariance is predicted when it is evaluated, not before")
        return self._cov

    @property
    def made(self) -> bool:
        """Whether the covariance (and, for a non-terminal node, the input planes) exist."""
        return self._cov is not None

    @property
    def terminal(self) -> bool:
        return len(self.actions) == 0

    @property
    def visits(self) -> float:
        return float(self.child_n.sum())

    def snapshot(self) -> Snapshot:
        return Snapshot(self.cov, self.position_m, self.budget_s)

    def snapshots(self) -> list[Snapshot]:
        """``[this, previous, ...]``: this node and the history it was reached through."""
        return [self.snapshot(), *self.history]

    def mean_value(self) -> float:
        """``V̄(s) = (v(s) + Σ_a W(s, a)) / (1 + N(s))``."""
        v = self.value if self.value is not None else 0.0
        return float((v + self.child_w.sum()) / (1.0 + self.child_n.sum()))

    def q_values(self, visits: FloatArray | None = None) -> FloatArray:
        """``[K]`` mean ``Q(s, a)``; unvisited actions take :meth:`mean_value`. ``visits``: counts to divide by
        instead of ``child_n`` (the evaluated simulations only, :meth:`TreeSearch.run`)."""
        n = self.child_n if visits is None else visits
        v = self.value if self.value is not None else 0.0
        q = np.full(len(self.actions), float((v + self.child_w.sum()) / (1.0 + n.sum())))
        seen = n > 0
        q[seen] = self.child_w[seen] / n[seen]
        return q


@dataclass(frozen=True)
class SearchResult:
    """What a search found at its root."""

    actions: IntArray
    """``[K]`` the root's valid lattice actions."""
    visits: FloatArray
    """``[K]`` root visit counts ``N(s, a)``."""
    target: FloatArray
    """``[K]`` policy target, sums to 1: PUCT root — visits with forced playouts pruned (training), else the
    visits; Gumbel root — the improved policy ``softmax(ℓ + σ(q̂))``."""
    q: FloatArray
    """``[K]`` mean action values at the root."""
    prior: FloatArray
    """``[K]`` the root prior the search used (noise included in training)."""
    value: float
    """Network value of the root."""
    action_slot: int
    """The root slot the search chose: the most visited (PUCT; :func:`best_slot`), or the Gumbel root's pick."""
    deferred: int = 0
    """Simulations whose leaf was never evaluated (``SearchConfig.defer_final_leaves``): their visits are in
    ``visits``, their returns are not in ``q``."""


def _normalised_q(node: Node, total: float) -> FloatArray | None:
    """:func:`normalised_q` for a node with ``total`` visits, or ``None`` where it is 0.5 everywhere."""
    n = node.child_n
    seen = np.flatnonzero(n)
    if seen.size < 2:
        return None
    seen_q = node.child_w[seen] / n[seen]
    lo, hi = float(seen_q.min()), float(seen_q.max())
    if hi - lo <= 1e-12:
        return None
    v = node.value if node.value is not None else 0.0
    fill = ((v + float(node.child_w.sum())) / (1.0 + total) - lo) / (hi - lo)  # unvisited: V̄(s), clipped
    q = np.full(len(n), min(max(fill, 0.0), 1.0))
    q[seen] = (seen_q - lo) / (hi - lo)  # already in [0, 1]: lo ≤ Q ≤ hi
    return q


def normalised_q(node: Node) -> FloatArray:
    """``Q̃ [K]``: min-max over the visited actions' ``Q`` (unvisited: ``V̄(s)`` on the same scale, clipped to
    [0, 1]); 0.5 everywhere while fewer than two visited actions differ."""
    q = _normalised_q(node, node.visits)
    return np.full(len(node.actions), 0.5) if q is None else q


def exploration_factor(total_visits: float, c1: float, c2: float) -> float:
    """``√N(s) · (c1 + log((N(s) + c2 + 1) / c2))``."""
    return math.sqrt(total_visits) * (c1 + math.log((total_visits + c2 + 1.0) / c2))


def puct_scores(node: Node, c1: float, c2: float, total: float | None = None) -> FloatArray:
    """``PUCT(s, a) [K]`` of eq. 7 (this runs at every step of every simulation: the visit total is summed once,
    or passed in as ``total``)."""
    if total is None:
        total = float(node.child_n.sum())
    explore = node.prior * exploration_factor(total, c1, c2) / (1.0 + node.child_n)
    q = _normalised_q(node, total)
    if q is None:
        explore += 0.5
        return explore
    q += explore
    return q


def pruned_visits(node: Node, c1: float, c2: float, k: float) -> FloatArray:
    """Root visits with forced playouts taken out of the policy target (Wu 2019, §3.1).

    For every action ``a`` other than the most visited ``a*``, subtract up to ``n_forced(a) = √(k P_a N)``
    visits, but only as many as keep ``PUCT(a) ≤ PUCT(a*)`` (``Q̃`` held fixed); an action left with at most one
    visit is pruned to 0. ``a*`` keeps its visits.
    """
    n = node.child_n.copy()
    if n.sum() <= 0:
        return n
    total = float(n.sum())
    factor = exploration_factor(total, c1, c2)
    q = normalised_q(node)
    best = int(np.argmax(n))
    best_puct = q[best] + node.prior[best] * factor / (1.0 + n[best])
    for a in np.flatnonzero(n > 0):
        if a == best:
            continue
        forced = math.sqrt(k * node.prior[a] * total)
        room = best_puct - q[a]
        # PUCT(a) with n' visits is q + P·factor/(1 + n'); it stays ≤ best_puct while n' ≥ P·factor/room − 1.
        floor = node.prior[a] * factor / room - 1.0 if room > 0 else n[a]
        reduced = min(n[a], max(n[a] - forced, floor, 0.0))
        n[a] = 0.0 if reduced <= 1.0 else reduced
    return n


class TreeSearch:
    """PUCT search over one problem with one network evaluator (pure: randomness comes in as ``rng``)."""

    def __init__(self, problem: PlanningProblem, encoder: FeatureEncoder, evaluator: Evaluator,
                 config: SearchConfig, reward: Reward = "gain") -> None:
        self.problem = problem
        self.encoder = encoder
        self.evaluator = evaluator
        self.config = config
        self.reward: Reward = reward
        """The network's reward (``Architecture.reward``): what its values are sums of."""
        self._positions = problem.lattice.positions
        self._mean: FloatArray = np.zeros(0)
        self._roi: BoolArray = np.zeros(0, dtype=bool)

    # --- nodes ----------------------------------------------------------------------------------------------
    def _node(self, cov: PredictedCovariance | None, position_m: FloatArray, budget_s: float, depth: int,
              history: tuple[Snapshot, ...]) -> Node:
        """A node with its valid actions and their costs; the input planes come later (:meth:`_inputs`)."""
        valid, cost_all = self.problem.moves(position_m, budget_s)
        actions = np.flatnonzero(valid)
        node = Node(cov, position_m, budget_s, depth, history, actions, cost_all[actions])
        node.moves = valid, cost_all
        return node

    def _inputs(self, node: Node) -> None:
        """The input planes of a node whose covariance is known (none for a terminal one)."""
        valid, cost_all = node.moves  # type: ignore[misc]
        node.moves = None
        if not node.terminal:
            node.features = self.encoder.encode(self._mean, self._roi, node.snapshots(), valid, cost_s=cost_all)
            node.logit_index = self.encoder.logit_index(node.position_m, node.actions)

    def root(self, state: PlanningState) -> Node:
        """A fresh root for ``state``; fixes the planning ROI from its belief for this search."""
        self._mean = state.belief.mean
        self._roi = planning_roi(self.problem, state.belief, self.config.unmeasured_in_roi)
        snapshots = state_snapshots(self.problem, state)
        now = snapshots[0]
        root = self._node(now.cov, now.position_m, now.budget_s, 0, tuple(snapshots[1:HISTORY_DEPTH + 1]))
        self._inputs(root)
        return root

    def _expand(self, node: Node, k: int) -> Node:
        """Create the child of action slot ``k`` with its valid actions. A terminal child is made at once (its
        reward is backed up now); any other is made when it is evaluated (:meth:`_make`), so a leaf that is
        never evaluated (:attr:`SearchConfig.defer_final_leaves`) costs no predicted covariance or planes."""
        history = (node.snapshot(), *node.history)[:HISTORY_DEPTH]
        child = self._node(None, self._positions[int(node.actions[k])], node.budget_s - float(node.costs_s[k]),
                           node.depth + 1, history)
        node.children[k] = child
        if child.terminal:
            self._make(node, k, child)
        return child

    def _make(self, parent: Node, k: int, child: Node) -> None:
        """The child of ``parent``'s slot ``k``: predicted covariance (one more low-rank factor), the edge's
        reward, and the input planes of a non-terminal child."""
        cov, gain = parent.cov.after(self.problem.action_model(int(parent.actions[k])), self._roi)
        parent.child_r[k] = step_reward(self.problem, self.reward, gain, float(parent.costs_s[k]))
        child._cov = cov
        self._inputs(child)

    def _evaluate(self, nodes: list[Node]) -> None:
        batch = np.stack([n.features for n in nodes])  # type: ignore[misc]
        logits, values = self.evaluator(batch)
        for node, row, v in zip(nodes, logits, values, strict=True):
            z = row.take(node.logit_index).astype(np.float64)
            z -= z.max()
            np.exp(z, out=z)
            z /= z.sum()
            node.prior = z
            node.value = float(v)

    # --- one search -----------------------------------------------------------------------------------------
    def _select(self, node: Node, is_root: bool) -> int:
        cfg = self.config
        total = float(node.child_n.sum())
        if total == 0:
            return int(np.argmax(node.prior))
        scores = puct_scores(node, cfg.c1, cfg.c2, total)
        if is_root and cfg.training and cfg.forced_playouts:
            forced = np.sqrt(cfg.forced_k * node.prior * total)
            under = (node.child_n > 0) & (node.child_n < forced)
            if under.any():
                scores = np.where(under, scores + 1e9, scores)
        return int(np.argmax(scores))

    def _descend(self, root: Node, first: int | None = None) -> tuple[list[tuple[Node, int]], Node]:
        """Path of ``(node, slot)`` edges from the root down to a new, terminal, unevaluated or deepest node;
        ``first``: the root slot to take (the Gumbel root's schedule), else PUCT everywhere."""
        path: list[tuple[Node, int]] = []
        node = root
        while not node.terminal and node.value is not None and node.depth < self.config.max_depth:
            k = first if node is root and first is not None else self._select(node, node is root)
            path.append((node, k))
            child = node.children[k]
            if child is None:
                return path, self._expand(node, k)
            node = child
        return path, node

    @staticmethod
    def _backup(path: list[tuple[Node, int]], value: float) -> None:
        g = value
        for node, k in reversed(path):
            g = node.child_r[k] + g
            node.child_n[k] += 1.0
            node.child_w[k] += g

    def _simulate(self, root: Node, count: int, firsts: list[int] | None = None,
                  defer_last: bool = False) -> list[tuple[list[tuple[Node, int]], Node]]:
        """``count`` simulations from ``root`` (the ``i``-th through root slot ``firsts[i]`` when given), in
        batches of up to ``batch_size`` leaves under virtual loss. Every batch is evaluated and backed up before
        returning, except with ``defer_last`` the last one: it is returned as ``(path, leaf)`` pairs, its
        virtual losses in place (:meth:`_finish` evaluates it)."""
        done = 0
        while done < count:
            pending: list[tuple[list[tuple[Node, int]], Node]] = []
            while done < count and len(pending) < self.config.batch_size:
                path, leaf = self._descend(root, None if firsts is None else firsts[done])
                if leaf.value is not None:
                    self._backup(path, leaf.value)
                    done += 1
                    continue
                if any(leaf is other for _, other in pending):
                    break  # two paths to one pending leaf: evaluate what we have first
                for node, k in path:
                    node.child_n[k] += 1.0  # virtual loss: one more visit that returned 0
                pending.append((path, leaf))
                done += 1
            if pending and defer_last and done >= count:
                return pending
            self._finish(pending)
        return []

    def _finish(self, pending: list[tuple[list[tuple[Node, int]], Node]]) -> None:
        """Evaluate the pending leaves in one network call, lift their virtual losses and back them up."""
        if not pending:
            return
        for path, leaf in pending:
            self._make(*path[-1], leaf)
        self._evaluate([leaf for _, leaf in pending])
        for path, leaf in pending:
            for node, k in path:
                node.child_n[k] -= 1.0
            self._backup(path, leaf.value)  # type: ignore[arg-type]

    def run(self, root: Node, rng: np.random.Generator) -> SearchResult:
        """``simulations`` simulations from ``root``; ``rng`` draws the root noise (training only)."""
        cfg = self.config
        if root.terminal:
            raise ValueError("alphazero: the root has no valid action to search")
        if root.value is None:
            self._evaluate([root])
            slot = self._greedy_slot(root) if cfg.greedy_prior > 0 else None
            if slot is not None:
                g = np.zeros(len(root.actions))
                g[slot] = 1.0
                root.prior = (1.0 - cfg.greedy_prior) * root.prior + cfg.greedy_prior * g
        if cfg.root == "gumbel":
            return self._run_gumbel(root, rng)
        if cfg.training and cfg.dirichlet_epsilon > 0:
            eta = rng.dirichlet(np.full(len(root.actions), cfg.dirichlet_alpha))
            root.prior = (1.0 - cfg.dirichlet_epsilon) * root.prior + cfg.dirichlet_epsilon * eta
        deferred = self._simulate(root, cfg.simulations, defer_last=cfg.defer_final_leaves and not cfg.training)
        if deferred and not plan_is_settled(root, deferred):
            self._finish(deferred)
            deferred = []
        visits = root.child_n.copy()
        if cfg.training and cfg.forced_playouts:
            target = pruned_visits(root, cfg.c1, cfg.c2, cfg.forced_k)
            if target.sum() <= 0:
                target = visits
        else:
            target = visits
        evaluated = root.child_n.copy()  # the deferred simulations' visits taken out of Q
        for path, _ in deferred:
            evaluated[path[0][1]] -= 1.0
        q = root.q_values(evaluated)
        return SearchResult(root.actions, visits, target / target.sum(), q, root.prior.copy(),
                            float(root.value), best_slot(root), len(deferred))  # type: ignore[arg-type]

    def _greedy_slot(self, node: Node) -> int | None:
        """The slot of the greedy planner's choice at ``node``: the highest one-step reward ``ΔTr / (c + c₀)``;
        ``None`` when every reward is 0 (an empty planning ROI: greedy's choice would be arbitrary)."""
        if not self._roi.any():
            return None
        gains = node.cov.action_gains(self.problem.images, node.actions, self._roi)
        rewards = self.problem.reward(gains, node.costs_s)
        return int(np.argmax(rewards)) if float(rewards.max()) > 0 else None

    def _gumbel_scores(self, root: Node, noise: FloatArray, logits: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(g + ℓ + σ(q̂), σ(q̂))`` at the root (:mod:`planning.alphazero.gumbel`)."""
        cfg = self.config
        completed = gumbel.completed_q(root.q_values(), root.child_n, root.prior, float(root.value))  # type: ignore[arg-type]
        sig = gumbel.sigma(completed, root.child_n, cfg.gumbel_c_visit, cfg.gumbel_c_scale)
        return noise + logits + sig, sig

    def _run_gumbel(self, root: Node, rng: np.random.Generator) -> SearchResult:
        """Gumbel-top-k at the root, sequential halving over the simulations, the improved policy as target."""
        cfg = self.config
        k = len(root.actions)
        logits = gumbel.log_policy(root.prior)
        noise = rng.gumbel(size=k) if cfg.training else np.zeros(k)
        in_play = [int(i) for i in np.argsort(-(noise + logits), kind="stable")[:min(cfg.gumbel_considered, k)]]
        left = cfg.simulations
        for size, rounds in gumbel.halving_phases(len(in_play), cfg.simulations):
            in_play = in_play[:size]
            order = gumbel.phase_order(in_play, rounds, left)
            self._simulate(root, len(order), order)
            left -= len(order)
            scores, _ = self._gumbel_scores(root, noise, logits)
            in_play.sort(key=lambda i: (-root.child_n[i], -scores[i]))  # the most visited first, then the best
        _, sig = self._gumbel_scores(root, noise, logits)
        target = gumbel.improved_policy(logits, sig)
        return SearchResult(root.actions, root.child_n.copy(), target, root.q_values(), root.prior.copy(),
                            float(root.value), in_play[0])  # type: ignore[arg-type]


def plan_is_settled(root: Node, pending: list[tuple[list[tuple[Node, int]], Node]]) -> bool:
    """Whether the plan is the same whatever values the ``pending`` leaves (under virtual loss) turn out to have.

    The plan is the chain :func:`principal_variation` walks from ``root`` by :func:`best_slot`: the most visited
    action, ties broken by ``Q``, then by the prior. Visit counts are final once the last batch is selected, so
    a node's choice can change only where its most visited actions tie and a pending path runs through one of
    them (the tied actions are visited, so their ``Q`` is their own returns' mean). The check walks the whole
    chain, so it holds for any ``horizon``."""
    through = {(id(node), k) for path, _ in pending for node, k in path}
    node: Node | None = root
    while node is not None and not node.terminal and node.visits > 0:
        n = node.child_n
        tied = np.flatnonzero(n == n.max())
        if len(tied) > 1 and any((id(node), int(k)) in through for k in tied):
            return False
        node = node.children[best_slot(node)]
    return True


def best_slot(root: Node) -> int:
    """The most visited root action; ties go to the higher mean ``Q``, then the higher prior."""
    order = np.lexsort((root.prior, root.q_values(), root.child_n))
    return int(order[-1])


def principal_variation(root: Node, slot: int, max_length: int) -> list[int]:
    """Lattice actions along the most-visited chain starting with ``slot`` (at most ``max_length``)."""
    out = [int(root.actions[slot])]
    node = root.children[slot]
    while node is not None and len(out) < max_length and not node.terminal and node.visits > 0:
        k = best_slot(node)
        out.append(int(node.actions[k]))
        node = node.children[k]
    return out
