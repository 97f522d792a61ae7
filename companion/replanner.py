"""The replanner: asks the planner (in its worker, :class:`companion.planner_host.PlannerHost`) for the next
waypoint and commits its answer.

The plan starts from the last committed waypoint (where the vehicle will be when the plan is ready) on the map
with the images of the committed, unmeasured waypoints predicted (covariance only), with what the budget leaves
(:meth:`companion.budget.Budget.planning_s`), costing legs with the planning model
(:attr:`companion.flightparams.FlightSource.planning`; planning waits until the vehicle's profile is known). An
answer that comes back after the mission moved on, or after the pilot took over, is stale and dropped. A committed
waypoint is clipped to the area and logged (``plan``); in flight it is queued for upload, before flight the queue
is planned to its depth and uploaded once.
"""

from __future__ import annotations

import time
from collections import deque
from typing import TYPE_CHECKING

from companion.planner_host import PlannerError
from mapping import Belief, predict_covariance
from planning.problem import PlanningState, Position

if TYPE_CHECKING:
    from companion.service import Service


class Replanner:
    """One plan at a time from the service's mission state."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self.history: deque[tuple[Belief, Position]] = deque(maxlen=2)
        """The last beliefs planned from and their origins (the learned planner's input features)."""
        self._plan_for = 0

    def reset(self) -> None:
        """A new mission."""
        self.history = deque(maxlen=2)

    def ready(self) -> bool:
        """Whether the planner worker is up (a failure to start it is fatal for the service)."""
        svc = self.svc
        if svc.fatal_error is not None:
            return False
        try:
            ready = svc.planner.poll_ready()
        except PlannerError as exc:
            svc.fatal_error = str(exc)
            svc.event("planner_error", error=svc.fatal_error)
            return False
        if ready and svc.planner.name != svc.planner_name:
            svc.event("planner", name=svc.planner.name, configured=svc.planner_name)
            svc.planner_name = svc.planner.name
        return ready

    def preflight(self) -> None:
        """Passive on the ground with nothing planned: plan the first mission from where the vehicle stands (once
        the worker is ready: the plan, and its log record, wait for it)."""
        svc, r = self.svc, self.svc.record
        start = svc.mission.start_position()
        if start is None or svc.planner.busy or not svc.flight.settled or not self.ready():
            return
        r.start_m = start
        r.takeoff_m = start if svc.config.mission.takeoff else None
        svc.event("preflight", start_m=list(start), takeoff_m=None if r.takeoff_m is None else list(start))
        self.plan_next()

    def _predicted(self, belief: Belief, ahead: list[Position]) -> Belief:
        """``belief`` with the images at the committed, unmeasured waypoints ``ahead`` predicted (covariance)."""
        cov = belief.cov
        for p in ahead:
            cov = predict_covariance(cov, self.svc.problem.measurement_model(p))
        return belief if cov is belief.cov else Belief(belief.mean, cov)

    def plan_next(self) -> None:
        """Ask for the next waypoint (not while an image is being fused: the plan must see it)."""
        svc, r = self.svc, self.svc.record
        origin = r.waypoints[-1] if r.waypoints else r.start_m
        if origin is None or svc.planner.busy or svc.fusion.busy or not svc.flight.settled or not self.ready():
            return
        spent, remaining = svc.budget.planning_s()
        belief, ahead = r.belief, list(r.waypoints[r.next_waypoint:])
        history = tuple(self.history)

        def make() -> PlanningState:
            # On the planner's sender thread: one covariance prediction per queued image (O(N²k) each).
            return PlanningState(self._predicted(belief, ahead), origin, remaining, spent, history)

        self._plan_for = len(r.waypoints)
        svc.planner.submit(make, (svc.config.planner.seed, len(r.waypoints)), svc.flight.planning, svc.fusion.prior)

    def _failed(self, why: str) -> None:
        svc, r = self.svc, self.svc.record
        svc.event("planner_error", error=why)
        if not r.planning_done:
            svc.announce("planner failed: ending the mission", "warning")
            self.end_planning(0.0)

    def end_planning(self, planning_ms: float, latency_ms: float | None = None) -> None:
        """Nothing more is planned in this mission (logged as a ``plan`` without a waypoint)."""
        svc = self.svc
        svc.record.planning_done = True
        extra = {} if latency_ms is None else {"latency_ms": latency_ms}
        svc.event("plan", chosen_m=None, planning_ms=planning_ms, **extra, budget_left_s=svc.budget.left_s())

    def poll(self) -> None:
        svc = self.svc
        try:
            answer = svc.planner.poll()
        except PlannerError as exc:
            self._failed(str(exc))
            return
        if answer is None:
            return
        plan, planning_ms, seen = answer
        r = svc.record
        self.history.appendleft((seen.belief, seen.position_m))  # what the plan saw: the next plan's history
        latency_ms = (time.perf_counter() - svc.planner.submitted_s) * 1e3
        if self._plan_for != len(r.waypoints) or svc.state not in ("passive", "active") or (
                svc.state == "passive" and (svc.mission.flying() or r.budget_start_s is not None)):
            return  # stale: the mission moved on, or the pilot took over while it was planning
        r.replan_ms.append(planning_ms)
        if plan.done:
            self.end_planning(planning_ms, latency_ms)
            return
        raw = plan.waypoints_m[0]
        wp = svc.area.clip(raw)
        r.waypoints.append(wp)
        svc.event("plan", index=len(r.waypoints) - 1, chosen_m=list(wp), clipped=wp != raw,
                  horizon_m=[list(p) for p in plan.waypoints_m], planning_ms=planning_ms,
                  latency_ms=latency_ms, budget_left_s=svc.budget.left_s())
        if svc.state == "active":
            svc.announce(f"replanned, {svc.mission.queued_ahead() + 1} wp queued, {svc.budget.left_s():.0f} s left",
                         replan_note=True)
            svc.uploads.wanted = True
        elif len(r.waypoints) <= svc.mission.queue_depth:
            self.plan_next()  # pre-flight: the first waypoint and the queue behind it, then one upload
        else:
            svc.uploads.upload()
