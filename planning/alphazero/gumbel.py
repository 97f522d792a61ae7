"""The Gumbel root: Gumbel-top-k sampling, sequential halving and the improved policy (Danihelka et al., ICLR
2022, "Policy improvement by planning with Gumbel"; ``SearchConfig.root = "gumbel"``).

At the root, with ``ℓ(a)`` the network's log-probabilities over the ``K`` valid actions:

1. ``g(a) ~ Gumbel(0, 1)`` in training (self-play), ``g = 0`` at mission time (deterministic search);
2. the ``m = min(considered, K)`` actions of largest ``g(a) + ℓ(a)`` are considered (Gumbel-top-k: without
   replacement from the policy, in training);
3. sequential halving spends the ``n`` simulations in phases (:func:`halving_phases`): each phase gives every
   action still in play the same number of visits, then keeps the best half by ``g + ℓ + σ(q̂)``, until two
   are left (those two share what remains);
4. the action played is the best by ``g + ℓ + σ(q̂)`` among the most visited of the last phase.

Below the root the search is PUCT, as with the plain root.

Completed Q: a visited action's mean return ``Q(a)``; an unvisited one takes the mixed value (paper App. D)
``v_mix = (v̂ + N · Σ_{b visited} π(b) Q(b) / Σ_{b visited} π(b)) / (1 + N)`` with ``N = Σ_b N(b)``, ``v̂`` the
network value and ``π`` the network policy. ``q̂`` is the completed Q min-max rescaled to ``[0, 1]`` over the
valid actions, and ``σ(q̂) = (c_visit + max_b N(b)) · c_scale · q̂``.

Improved policy (the self-play policy target): ``π' = softmax(ℓ + σ(q̂))`` over the valid actions. Its
expected value under the completed Q is at least that of ``π`` (the paper's policy-improvement guarantee), even
with a handful of simulations, where a visit-count target is mostly noise.
"""

from __future__ import annotations

import math

import numpy as np

from mapping.grid import FloatArray

_TINY = np.finfo(np.float64).tiny


def halving_phases(considered: int, simulations: int) -> list[tuple[int, int]]:
    """``[(actions in play, rounds), ...]`` of sequential halving: in a round every action in play gets one
    visit; the last phase is cut where the ``simulations`` run out (:func:`phase_order`).

    ``R = ⌈log₂ m⌉`` phases are planned; a phase with ``k`` actions has ``max(1, ⌊n / (R k)⌋)`` rounds; ``k``
    halves (rounded down, at least 2) after each phase and stays at 2 while simulations remain. One considered
    action takes every simulation.
    """
    if considered < 1 or simulations < 1:
        raise ValueError(f"gumbel: need ≥ 1 considered action and simulation, got {considered}, {simulations}")
    if considered == 1:
        return [(1, simulations)]
    planned = math.ceil(math.log2(considered))
    out: list[tuple[int, int]] = []
    left, k = simulations, considered
    while left > 0:
        rounds = min(max(1, simulations // (planned * k)), -(-left // k))
        out.append((k, rounds))
        left -= min(rounds * k, left)
        k = max(2, k // 2)
    return out


def phase_order(slots: list[int], rounds: int, budget: int) -> list[int]:
    """Root slots of one phase in simulation order: every slot once per round, cut after ``budget``
    simulations (interleaved, so a leaf batch mixes actions)."""
    return (slots * rounds)[:budget]


def log_policy(prior: FloatArray) -> FloatArray:
    """``ℓ [K]``: log-probabilities of the network policy (floored, so an underflowed 0 stays finite)."""
    return np.log(np.maximum(prior, _TINY))


def completed_q(q: FloatArray, visits: FloatArray, prior: FloatArray, value: float) -> FloatArray:
    """``[K]`` ``Q(a)`` where visited, the mixed value ``v_mix`` elsewhere (module docstring).

    ``q [K]`` mean returns (read only where ``visits > 0``), ``visits [K]``, ``prior [K]`` the network policy,
    ``value`` the network value of the node."""
    seen = visits > 0
    total = float(visits.sum())
    if not seen.any():
        return np.full(len(q), value)
    p = np.maximum(prior[seen], _TINY)
    weighted = float((p * q[seen]).sum() / p.sum())
    out = np.full(len(q), (value + total * weighted) / (1.0 + total))
    out[seen] = q[seen]
    return out


def sigma(completed: FloatArray, visits: FloatArray, c_visit: float, c_scale: float) -> FloatArray:
    """``σ(q̂) [K] = (c_visit + max N) · c_scale · q̂`` with ``q̂`` the completed Q min-max rescaled to [0, 1]
    (0 everywhere when they are all equal)."""
    lo, hi = float(completed.min()), float(completed.max())
    q_hat = (completed - lo) / (hi - lo) if hi - lo > 1e-12 else np.zeros_like(completed)
    return (c_visit + float(visits.max())) * c_scale * q_hat


def improved_policy(logits: FloatArray, sigma_q: FloatArray) -> FloatArray:
    """``π' = softmax(ℓ + σ(q̂)) [K]``."""
    z = logits + sigma_q
    e = np.exp(z - z.max())
    return e / e.sum()
