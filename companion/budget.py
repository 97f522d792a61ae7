"""The mission's flight-time budget, on the autopilot's clock.

The budget clock starts when the vehicle leaves the take-off item of the companion's mission (or at hand-over
without one) and runs on autopilot time (:class:`companion.announcer.AutopilotClock`). What is left for planning
is ``B − reserve − (elapsed + flight time of the queued legs + the leg correction)``:

- the queued legs are costed with the flight model (:class:`planning.problem.PlanningProblem`) from where the
  vehicle is now;
- every leg is also charged the correction learnt on the legs flown so far (:mod:`companion.legtime`): legs take
  longer than the model when the vehicle restarts a command, yaws, fights wind or is jerk-limited, shorter when it
  blends through waypoints;
- hover wait is the autopilot time during which the vehicle had reached its last queued waypoint and the next
  one was not uploaded yet.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from planning.problem import Position

if TYPE_CHECKING:
    from companion.service import Service


class Budget:
    """Elapsed and remaining mission time, leg timing and hover wait of the service's current mission."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self.last_capture_s: float | None = None
        """Autopilot time of the last image fused (the end of the last leg timed)."""

    def start_when_due(self) -> None:
        """Active, each pass: start the budget clock once the vehicle has left the take-off item of the
        companion's mission (at once when it has none)."""
        svc, r = self.svc, self.svc.record
        mission = svc.mission.mine()
        if r.budget_start_s is None and mission is not None:
            current = svc.vehicle.mission_current
            if mission.takeoff_m is None or (current is not None and current > svc.profile.first_seq):
                r.budget_start_s = svc.autopilot_clock.now()
                svc.event("budget_start", budget_start_s=r.budget_start_s)

    def elapsed_s(self) -> float:
        """Effective mission time spent: autopilot seconds since the budget clock started."""
        now = self.svc.autopilot_clock.now()
        start = self.svc.record.budget_start_s
        if start is None or now is None:
            return 0.0
        return max(0.0, now - start)

    def left_s(self) -> float:
        return self.svc.config.problem.budget_s - self.elapsed_s()

    def planning_s(self) -> tuple[float, float]:
        """``(spent, remaining)`` for the next plan: spent = elapsed + queued legs + their correction."""
        svc = self.svc
        spent = self.elapsed_s() + self.queue_flight_s() + self.queued_charge_s()
        return spent, svc.config.problem.budget_s - svc.config.mission.reserve_s - spent

    def queue_flight_s(self) -> float:
        """Flight time from the vehicle through the committed waypoints it has not reached yet."""
        svc, r = self.svc, self.svc.record
        rest = r.waypoints[svc.mission.flying_to():]
        if not rest:
            return 0.0
        if r.budget_start_s is None and r.takeoff_m is not None:
            here: Position = r.takeoff_m
        else:
            p = svc.vehicle.position
            here = svc.area.to_local(p.lat_deg, p.lon_deg, p.relative_alt_m) if p is not None else rest[0]
        return svc.problem.path_cost_s(here, np.asarray(rest))

    # --- legs -----------------------------------------------------------------------------------------------
    def leg_charge_s(self, distance_m: float) -> float:
        """What a leg of ``distance_m`` is charged beyond the flight model: the correction learnt from the legs
        flown, never so negative that the leg would cost less than half its model."""
        model = float(self.svc.problem.flight.cost_s(distance_m))
        return max(-0.5 * model, self.svc.record.leg_model.correction_s(distance_m))

    def queued_charge_s(self) -> float:
        """The correction for the legs still ahead: into each queued waypoint, and the one being planned (at the
        mean length of the legs flown so far, or of the queued ones)."""
        r = self.svc.record
        wp = r.waypoints
        lengths = [math.dist(wp[j - 1], wp[j]) for j in range(max(self.svc.mission.flying_to(), 1), len(wp))]
        flown = r.leg_distance_sum_m / r.legs_timed if r.legs_timed else None
        typical = flown if flown is not None else (sum(lengths) / len(lengths) if lengths else 0.0)
        return sum(self.leg_charge_s(d) for d in lengths) + self.leg_charge_s(typical)

    def time_leg(self, k: int, capture_time_s: float) -> None:
        """Waypoint ``k`` was reached at ``capture_time_s``: update the measured per-leg overhead (against the
        flight model), the residual (against what the budget was charged for the leg: model + correction), and
        the correction itself."""
        r = self.svc.record
        if self.last_capture_s is not None and k >= 1 and r.next_waypoint == k:
            distance = math.dist(r.waypoints[k - 1], r.waypoints[k])
            predicted = float(self.svc.problem.flight.cost_s(distance))
            flown = capture_time_s - self.last_capture_s
            overhead = flown - predicted
            charged = self.leg_charge_s(distance)
            residual = overhead - charged
            r.leg_model.add(distance, overhead)
            r.leg_distance_sum_m += distance
            self.svc.event("leg", index=k, distance_m=distance, flown_s=flown, model_s=predicted,
                           charged_s=charged, residual_s=residual)
            r.legs_timed += 1
            r.leg_overhead_s += (overhead - r.leg_overhead_s) / r.legs_timed
            r.leg_residual_s += (residual - r.leg_residual_s) / r.legs_timed
        r.next_waypoint = k + 1
        self.last_capture_s = capture_time_s

    # --- hover wait -----------------------------------------------------------------------------------------
    def hover_start(self, since_s: float | None) -> None:
        """The vehicle has nothing queued beyond where it is (from ``since_s``, autopilot time)."""
        r = self.svc.record
        if since_s is not None and r.waiting_since_s is None:
            r.waiting_since_s = since_s
            self.svc.event("hover_start", since_s=since_s)

    def hover_end(self) -> None:
        """The vehicle holds new waypoints: a running hover wait ends."""
        r = self.svc.record
        now = self.svc.autopilot_clock.now()
        if r.waiting_since_s is not None and now is not None:
            wait = max(0.0, now - r.waiting_since_s)
            r.hover_wait_s += wait
            r.waiting_since_s = None
            self.svc.event("hover", wait_s=wait)

    def mission_time_at_end(self, at_last_image: bool) -> float:
        """The informative part's duration: up to the last image (capture time, autopilot clock) after the last
        waypoint, else up to now (out of time, nothing affordable)."""
        r, last = self.svc.record, self.last_capture_s
        if at_last_image and last is not None and r.budget_start_s is not None:
            return last - r.budget_start_s
        return self.elapsed_s()
