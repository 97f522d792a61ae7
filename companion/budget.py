"""The mission's flight-time budget, on the autopilot's clock.

The budget clock starts when the vehicle leaves the take-off item of the companion's mission (or at hand-over
without one) and runs on autopilot time (:class:`companion.announcer.AutopilotClock`). What is left for planning
is ``B − reserve − (elapsed + flight time of the queued legs)``:

- the queued legs are costed from where the vehicle is now with the planning model
  (:attr:`companion.flightparams.FlightSource.planning`): the vehicle's profile from its own limits plus the
  correction learnt on the legs flown so far (:mod:`companion.legtime`; legs take longer than the profile when the
  vehicle restarts a command, yaws or fights wind, shorter when it blends through waypoints). The planner costs
  the legs it plans with the same model, so the leg being planned needs no extra charge;
- every flown leg is compared with what the planning model said before it was flown (``leg_overhead_s``) and
  with the profile alone (``leg_profile_overhead_s``), then taught to the correction;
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
        self._available_s: list[float] = []
        """Per waypoint (index): autopilot time the first successful upload holding it completed."""
        self._hovers: list[tuple[float, float]] = []
        """Hover waits the companion saw end since the last leg was timed: ``(start, end)``, autopilot seconds."""
        self._untimed: set[int] = set()
        """Waypoints the vehicle was sent back to by a jump (``uploaded``): their legs did not start at the
        waypoint before them."""

    def reset(self) -> None:
        """A new mission: no leg begun, no waypoint uploaded, no hover wait seen."""
        self.last_capture_s = None
        self._available_s = []
        self._hovers = []
        self._untimed = set()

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
        """``(spent, remaining)`` for the next plan: spent = elapsed + the queued legs."""
        svc = self.svc
        spent = self.elapsed_s() + self.queue_flight_s()
        return spent, svc.config.problem.budget_s - svc.config.mission.reserve_s - spent

    def queue_flight_s(self) -> float:
        """Flight time (planning model) from the vehicle through the committed waypoints it has not reached yet."""
        svc, r = self.svc, self.svc.record
        rest = r.waypoints[svc.mission.flying_to():]
        if not rest:
            return 0.0
        if r.budget_start_s is None and r.takeoff_m is not None:
            here: Position = r.takeoff_m
        else:
            p = svc.vehicle.position
            here = svc.area.to_local(p.lat_deg, p.lon_deg, p.relative_alt_m) if p is not None else rest[0]
        points = np.vstack([np.asarray(here, dtype=np.float64)[None, :], np.asarray(rest, dtype=np.float64)])
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        return float(svc.flight.planning.cost_s(steps).sum())

    # --- legs -----------------------------------------------------------------------------------------------
    def time_leg(self, k: int, capture_time_s: float) -> None:
        """Waypoint ``k`` was reached at ``capture_time_s``: compare the leg with the planning model it was costed
        with (``leg_overhead_s``) and with the vehicle's profile (``leg_profile_overhead_s``), then teach the
        correction (which changes the planning model for the legs ahead)."""
        svc, r = self.svc, self.svc.record
        if self.last_capture_s is not None and k >= 1 and r.next_waypoint == k:
            # The leg begins when the vehicle has both reached waypoint k - 1 and been sent waypoint k. Until the
            # upload holding k landed (a late plan, a link loss) it held at k - 1: hover, not flight. (Timed from
            # image to image, one 43 s wait after a link loss on the real ArduCopter taught the correction +48 s
            # a leg, and the mission ended with 58 of its 150 s left.)
            available = self._available_s[k] if k < len(self._available_s) else None
            hover = 0.0 if available is None else \
                min(max(0.0, available - self.last_capture_s), capture_time_s - self.last_capture_s)
            flown = capture_time_s - self.last_capture_s - hover
            self._count_unseen_hover(self.last_capture_s, hover, k)
            if k in self._untimed:
                # Sent back to k from past its last waypoint (its hold ran out, its end action began): the
                # flight to k did not start at k - 1 (the real ArduCopter came back from its landing at home).
                svc.event("leg_not_timed", index=k, flown_s=flown, hover_s=hover,
                          reason="the vehicle was sent back to this waypoint from past its last one")
            else:
                self._learn_leg(k, flown, hover)
        r.next_waypoint = k + 1
        self.last_capture_s = capture_time_s
        self._hovers = [h for h in self._hovers if h[1] > capture_time_s]

    def _learn_leg(self, k: int, flown: float, hover: float) -> None:
        svc, r = self.svc, self.svc.record
        distance = math.dist(r.waypoints[k - 1], r.waypoints[k])
        planned = float(svc.flight.planning.cost_s(distance))
        profile = float(svc.flight.profile.cost_s(distance))
        r.leg_model.add(distance, flown - profile)
        r.leg_distance_sum_m += distance
        svc.event("leg", index=k, distance_m=distance, flown_s=flown, model_s=profile, planned_s=planned,
                  overhead_s=flown - planned, hover_s=hover)
        r.legs_timed += 1
        r.leg_overhead_s += (flown - planned - r.leg_overhead_s) / r.legs_timed
        r.leg_profile_overhead_s += (flown - profile - r.leg_profile_overhead_s) / r.legs_timed

    def _count_unseen_hover(self, start_s: float, hover_s: float, k: int) -> None:
        """The vehicle held from ``start_s`` for ``hover_s`` waiting for waypoint ``k``. The companion counts a
        hover wait when it sees one begin; one that began while it did not hear the vehicle (a link loss) is
        known only now, from the images' times: the part it did not count is added (a ``hover_unseen`` record)."""
        seen = sum(max(0.0, min(b, start_s + hover_s) - max(a, start_s)) for a, b in self._hovers)
        unseen = hover_s - seen
        if unseen > 0.5:  # the autopilot clock's estimate jitters by far less
            self.svc.record.hover_wait_s += unseen
            self.svc.event("hover_unseen", wait_s=unseen, waypoint=k, seen_s=seen, from_s=start_s,
                           to_s=start_s + hover_s)

    def uploaded(self, n_waypoints: int, jumped_to: int | None = None) -> None:
        """The vehicle holds the first ``n_waypoints`` waypoints now: those new to it can be flown from now.
        ``jumped_to``: the upload set the vehicle's current item back to that waypoint."""
        if jumped_to is not None:
            self._untimed.add(jumped_to)
        now = self.svc.autopilot_clock.now()
        if now is not None:
            self._available_s += [now] * (n_waypoints - len(self._available_s))
        self.hover_end(now)

    # --- hover wait -----------------------------------------------------------------------------------------
    def hover_start(self, since_s: float | None) -> None:
        """The vehicle has nothing queued beyond where it is (from ``since_s``, autopilot time)."""
        r = self.svc.record
        if since_s is not None and r.waiting_since_s is None:
            r.waiting_since_s = since_s
            self.svc.event("hover_start", since_s=since_s)

    def hover_end(self, now: float | None) -> None:
        """The vehicle holds new waypoints (at autopilot time ``now``): a running hover wait ends."""
        r = self.svc.record
        if r.waiting_since_s is not None and now is not None:
            wait = max(0.0, now - r.waiting_since_s)
            r.hover_wait_s += wait
            self._hovers.append((r.waiting_since_s, now))
            r.waiting_since_s = None
            self.svc.event("hover", wait_s=wait)

    def mission_time_at_end(self, at_last_image: bool) -> float:
        """The informative part's duration: up to the last image (capture time, autopilot clock) after the last
        waypoint, else up to now (out of time, nothing affordable)."""
        r, last = self.svc.record, self.last_capture_s
        if at_last_image and last is not None and r.budget_start_s is not None:
            return last - r.budget_start_s
        return self.elapsed_s()
