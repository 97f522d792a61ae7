"""How long the vehicle really takes for a leg: its flight profile plus a correction learnt in flight.

The companion costs a leg of ``d`` metres with the vehicle's profile ``p(d)`` (a rest-to-rest S-curve from the
limits the autopilot reported, :mod:`companion.flightparams`). A real autopilot differs: ArduCopter blends through
waypoints whose successor it knows (its S-curves overlap one leg's braking with the next one's acceleration) and
restarts the leg it flies at every upload; PX4 reaches a waypoint within its acceptance radius and turns at speed.
Measured on the real firmware (docs/real-autopilot.md) the difference is close to affine in ``d``, so the
companion fits

    flown(d) − p(d) ≈ c0 + c1 · d

by ridge-regularised least squares over the legs flown so far (ridge ``λ`` pulls both towards 0 while few legs
are known) and plans the legs ahead with ``p(d) + c0 + c1 · d`` (the planning model, which the planner and the
budget share). A leg's overhead is its flown time minus what the planning model said before it was flown.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class LegTimeModel:
    """Online fit of the per-leg overhead ``c0 + c1 · d`` (seconds; ``d`` in metres)."""

    ridge: float = 0.5
    """``λ``: prior weight on ``c0 = c1 = 0``, in legs' worth of evidence."""
    scale_m: float = 5.0
    """Distances are divided by this before the fit, so that ``λ`` weighs both coefficients alike."""
    _gram: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    _moment: np.ndarray = field(default_factory=lambda: np.zeros(2))
    legs: int = 0

    def coefficients(self) -> tuple[float, float]:
        """``(c0 s, c1 s/m)``: ``(0, 0)`` before any leg."""
        a = self._gram + self.ridge * np.eye(2)
        c = np.linalg.solve(a, self._moment)
        return float(c[0]), float(c[1]) / self.scale_m

    def correction_s(self, distance_m: float) -> float:
        c0, c1 = self.coefficients()
        return c0 + c1 * distance_m

    def add_logged(self, leg: dict[str, Any]) -> None:
        """A ``leg`` log record (``distance_m``, ``flown_s``, ``model_s``: its overhead over the profile)."""
        self.add(float(leg["distance_m"]), float(leg["flown_s"]) - float(leg["model_s"]))

    def add(self, distance_m: float, overhead_s: float) -> None:
        """A leg of ``distance_m`` flew ``overhead_s`` longer than the flight model."""
        x = np.array([1.0, distance_m / self.scale_m])
        self._gram += np.outer(x, x)
        self._moment += x * overhead_s
        self.legs += 1
