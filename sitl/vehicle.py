"""Kinematics of the simulated multicopter: stop-and-go straight legs with a trapezoidal or S-curve speed profile.

Every move is a straight 3-D segment flown from rest to rest with acceleration ``≤ a`` and top speed ``v`` (the
planner's flight-time cost model, :class:`planning.problem.FlightModel`):

    d_acc = min(d / 2, v² / (2a)),   t(d) = (d − 2 d_acc) / v + 2 √(2 d_acc / a);

with a jerk limit ``j`` (ArduCopter's WP_JERK, PX4's MPC_JERK_AUTO) the acceleration ramps at ``±j`` (seven
constant-jerk phases; ``FlightModel(jerk_m_s3=j)`` is the time of that profile).

A move that is interrupted (new target, pilot mode change) first brakes to rest along its line at ``−a``
(distance ``v₀² / (2a)``, time ``v₀ / a``) and then starts the next leg from rest, so every leg keeps the
profile above. Positions are evaluated in closed form at any time, so the reach time of a leg is exact and does
not depend on the simulation step.

Frame: local east-north-up metres around the home position (``x`` east, ``y`` north, ``z`` up = height above
home, the ground is ``z = 0``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mapping.grid import FloatArray

_ZERO_M = 1e-6


def leg_time_s(distance_m: float, speed_m_s: float, acceleration_m_s2: float) -> float:
    """``t(d)`` of a rest-to-rest leg (see the module docstring)."""
    d_acc = min(distance_m / 2.0, speed_m_s * speed_m_s / (2.0 * acceleration_m_s2))
    return (distance_m - 2.0 * d_acc) / speed_m_s + 2.0 * math.sqrt(2.0 * d_acc / acceleration_m_s2)


@dataclass(frozen=True)
class Phase:
    """A piece of constant jerk along the segment: ``s(τ) = s0 + v0 δ + ½ a δ² + ⅙ j δ³`` with ``δ = τ − t0``."""

    t0_s: float
    s0_m: float
    v0_m_s: float
    a_m_s2: float
    """Acceleration at ``t0``."""
    j_m_s3: float = 0.0


@dataclass(frozen=True)
class Segment:
    """A straight move from ``start_m`` along the unit vector ``direction`` that begins at ``t_start_s``."""

    start_m: FloatArray
    """``[3]`` position at ``t_start_s``."""
    direction: FloatArray
    """``[3]`` unit vector of travel (zero for a hover)."""
    t_start_s: float
    duration_s: float
    length_m: float
    phases: tuple[Phase, ...]

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.duration_s

    @property
    def end_m(self) -> FloatArray:
        return self.start_m + self.direction * self.length_m

    def _along(self, t_s: float) -> tuple[float, float, float]:
        """Distance, speed and acceleration along the segment at time ``t_s`` (clamped to the segment)."""
        if t_s >= self.t_end_s:
            return self.length_m, 0.0, 0.0
        tau = max(t_s - self.t_start_s, 0.0)
        phase = self.phases[0]
        for p in self.phases[1:]:
            if tau >= p.t0_s:
                phase = p
        dt = tau - phase.t0_s
        a, j = phase.a_m_s2, phase.j_m_s3
        return (phase.s0_m + phase.v0_m_s * dt + 0.5 * a * dt * dt + j * dt ** 3 / 6.0,
                phase.v0_m_s + a * dt + 0.5 * j * dt * dt, a + j * dt)

    def position_m(self, t_s: float) -> FloatArray:
        s, _, _ = self._along(t_s)
        return self.start_m + self.direction * s

    def velocity_m_s(self, t_s: float) -> FloatArray:
        _, v, _ = self._along(t_s)
        return self.direction * v

    def acceleration_m_s2(self, t_s: float) -> FloatArray:
        _, _, a = self._along(t_s)
        return self.direction * a


def hover(position_m: FloatArray, t_s: float, duration_s: float = 0.0) -> Segment:
    """A segment that stays at ``position_m`` for ``duration_s``."""
    return Segment(np.asarray(position_m, dtype=np.float64).copy(), np.zeros(3), t_s, duration_s, 0.0,
                   (Phase(0.0, 0.0, 0.0, 0.0),))


def leg(start_m: FloatArray, end_m: FloatArray, t_s: float, speed_m_s: float, acceleration_m_s2: float,
        jerk_m_s3: float | None = None) -> Segment:
    """A rest-to-rest leg from ``start_m`` to ``end_m`` starting at ``t_s``: trapezoidal, or an S-curve with
    ``jerk_m_s3``."""
    start = np.asarray(start_m, dtype=np.float64).copy()
    delta = np.asarray(end_m, dtype=np.float64) - start
    d = float(np.linalg.norm(delta))
    if d < _ZERO_M:
        return hover(end_m, t_s)
    if jerk_m_s3 is not None:
        return _s_curve(start, delta / d, d, t_s, speed_m_s, acceleration_m_s2, jerk_m_s3)
    a, v = acceleration_m_s2, speed_m_s
    d_acc = min(d / 2.0, v * v / (2.0 * a))
    t_acc = math.sqrt(2.0 * d_acc / a)
    v_peak = a * t_acc
    t_cruise = (d - 2.0 * d_acc) / v
    phases = (
        Phase(0.0, 0.0, 0.0, a),
        Phase(t_acc, d_acc, v_peak, 0.0),
        Phase(t_acc + t_cruise, d - d_acc, v_peak, -a),
    )
    return Segment(start, delta / d, t_s, 2.0 * t_acc + t_cruise, d, phases)


def _ramp(u: float, a: float, j: float) -> tuple[float, float]:
    """Jerk time and constant-acceleration time of accelerating from rest to ``u``."""
    t_j = min(a / j, math.sqrt(u / j))
    return t_j, max(0.0, u / (j * t_j) - t_j)


def _s_curve(start: FloatArray, direction: FloatArray, d: float, t_s: float, v: float, a: float,
             j: float) -> Segment:
    """The jerk-limited rest-to-rest leg: the peak speed ``u`` is ``v`` when the ramps fit, else the one whose
    ramps cover ``d`` (:class:`planning.problem.FlightModel`'s closed form)."""
    def ramp_m(u: float) -> float:
        t_j, t_a = _ramp(u, a, j)
        return u * (2.0 * t_j + t_a) / 2.0  # the speed profile of a ramp is point-symmetric

    u = v
    if 2.0 * ramp_m(v) > d:
        if d <= 2.0 * a ** 3 / (j * j):
            u = (d * math.sqrt(j) / 2.0) ** (2.0 / 3.0)
        else:
            u = 0.5 * a * (math.sqrt((a / j) ** 2 + 4.0 * d / a) - a / j)
    t_j, t_a = _ramp(u, a, j)
    cruise = max(0.0, (d - 2.0 * ramp_m(u)) / u)
    pieces = [(t_j, j), (t_a, 0.0), (t_j, -j), (cruise, 0.0), (t_j, -j), (t_a, 0.0), (t_j, j)]
    phases: list[Phase] = []
    t = pos = vel = acc = 0.0
    for duration, jerk in pieces:
        phases.append(Phase(t, pos, vel, acc, jerk))
        pos += vel * duration + 0.5 * acc * duration ** 2 + jerk * duration ** 3 / 6.0
        vel += acc * duration + 0.5 * jerk * duration ** 2
        acc += jerk * duration
        t += duration
    return Segment(start, direction, t_s, t, d, tuple(phases))


def brake(segment: Segment, t_s: float, acceleration_m_s2: float) -> Segment:
    """Stop the move ``segment`` at time ``t_s``: decelerate at ``a`` along its line until at rest."""
    position = segment.position_m(t_s)
    speed = float(np.dot(segment.velocity_m_s(t_s), segment.direction)) if segment.length_m > 0 else 0.0
    if speed <= _ZERO_M:
        return hover(position, t_s)
    a = acceleration_m_s2
    duration = speed / a
    return Segment(position, segment.direction.copy(), t_s, duration, speed * speed / (2.0 * a),
                   (Phase(0.0, 0.0, speed, -a),))
