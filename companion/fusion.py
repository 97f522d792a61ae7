"""Capture association and fusion: each camera event becomes one Kalman update of the mission's map.

A capture (CAMERA_FEEDBACK on ArduPilot, CAMERA_TRIGGER then CAMERA_IMAGE_CAPTURED on PX4,
:class:`companion.vehicle.Capture`) is

1. given a moment for its measured pose when it was first announced without one (:data:`POSE_WAIT` of the
   heartbeat timeout);
2. associated with the nearest of the next :data:`ASSOCIATE_AHEAD` committed waypoints not measured yet, from the
   waypoint before the one the vehicle flew to (MISSION_CURRENT) as the event arrived at the earliest (the
   waypoints it passed without an image are missed); farther than ``mission.max_pose_error_m`` from all of them
   it is skipped (logged, announced);
3. measured by the sensing source at its pose (a frame may come later than the event: wait up to
   ``sensing.frame_timeout_s``);
4. fused (:func:`mapping.update`) on the fusion thread — at 3,000 cells one update is O(N²k) on a 72 MB
   covariance, a few hundred milliseconds the loop must not wait for (numpy releases the interpreter lock while it
   computes) — one image at a time, and logged once fused with the exact update (``measurement``: cells, H, z, R),
   so a replay rebuilds the map bit for bit; every ``log.checkpoint_every`` measurements the whole map is
   checkpointed. The association of later images goes on meanwhile (the waypoint counts as measured at once); a
   plan waits for the fusion, so it always sees every image taken.

Waypoints passed without an image are logged as ``waypoint_missed``; the leg into the measured waypoint is timed
(:meth:`companion.budget.Budget.time_leg`).

An image whose camera event was never heard (the link was down, or the message was lost) shows as a gap in the
image indices. When the next heard image has passed waypoints, each index of the gap is offered to the sensing
source (:meth:`companion.sensing.SensingSource.recover`): a geotagged frame on disk is measured at its own pose,
associated with the nearest of the waypoints passed (within ``mission.max_pose_error_m``) and fused first, logged
as a ``measurement`` with ``recovered: true``; an index it cannot give is logged once as ``image_lost``. A gap is
looked for from the highest index dealt with this mission (a resumed one: from its log), at most
:data:`MAX_RECOVER_GAP` indices back.
"""

from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

from companion import readout
from companion.missionlog import MissionLog
from companion.replay import REFIT_KIND
from companion.vehicle import Capture
from mapping import Belief, GPParams, MeasurementModel, evaluate_map, roi_trace, update
from mapping.refit import PriorRefit, Refit

if TYPE_CHECKING:
    from companion.service import Service

POSE_WAIT = 0.1
"""Wait this fraction of ``link.heartbeat_timeout_s`` (0.3 s by default) for the measured pose of an image
first announced without one (PX4 sends CAMERA_TRIGGER, then CAMERA_IMAGE_CAPTURED)."""
ASSOCIATE_AHEAD = 4
"""Images are matched to one of this many committed waypoints from the first one not measured yet."""
MAX_RECOVER_GAP = 64
"""At most this many image indices before a heard image are looked for as lost (a counter that restarted, or a
vehicle's image count far ahead of the mission's, is not searched from its start)."""


class Fusion:
    """The captures waiting to be fused, and the fusion itself."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self.pending: list[tuple[Capture, float, int]] = []
        """Captures seen and not fused or given up yet: each with the local time it was first seen and the waypoint
        the vehicle flew to then."""
        self._executor: ThreadPoolExecutor | None = None
        self._inflight: tuple[Future[tuple[Belief, float, Refit | None]], dict[str, Any]] | None = None
        self.refit: PriorRefit | None = None
        """``problem.gp.fit``: the onboard refit of σ² and ℓ (:mod:`mapping.refit`), run on the fusion thread."""
        self.last_image: int | None = None
        """The highest image index this mission has dealt with (fused, skipped, ignored, recovered or lost)."""

    def start_mission(self, record_log: MissionLog | None = None) -> None:
        """A new (or resumed, with its log) mission: the refit starts from the configured prior or, resuming,
        from the last logged refit, with the images fused so far."""
        svc = self.svc
        gp = svc.config.problem.gp
        self.refit = None
        self.last_image = None
        if record_log is not None:
            seen = [int(r["image_index"]) for kind in ("measurement", "capture_skipped", "capture_ignored",
                                                       "image_lost")
                    for r in record_log.of_kind(kind) if r.get("image_index") is not None]
            self.last_image = max(seen, default=None)
        if gp.fit is None:
            return
        prior = GPParams(gp.variance, gp.lengthscale_m, gp.mean)
        images: list[tuple[MeasurementModel, Any]] = []
        if record_log is not None:
            done = [Refit.from_record(r) for r in record_log.of_kind(REFIT_KIND)]
            good = [r for r in done if r.error is None]
            if good:
                prior = good[-1].prior
            images = [(m, z) for m, z, _ in record_log.measurements()]
        self.refit = PriorRefit(svc.problem.grid, gp.fit, prior, images)

    @property
    def prior(self) -> GPParams | None:
        """The map's prior after the last successful refit (the configured one before the first), ``None``
        without ``problem.gp.fit``: what the planner plans with, read only while no image is being fused."""
        return None if self.refit is None else self.refit.prior

    @property
    def busy(self) -> bool:
        """An image is being fused."""
        return self._inflight is not None

    def _fuse(self, belief: Belief, model: MeasurementModel, z: Any) -> tuple[Belief, float, Refit | None]:
        fused = update(belief, model, z)
        refitter = self.refit
        refit = None if refitter is None else refitter.add(model, z)
        if refitter is not None and refit is not None and refit.error is None:
            fused = refitter.belief()  # every image again, under the new prior
        return fused, self.roi_trace(fused), refit

    def collect(self, wait: bool = False) -> None:
        """Take the fused map when the fusion is done (``wait``: wait for it), and log the measurement."""
        if self._inflight is None or (not wait and not self._inflight[0].done()):
            return
        future, record = self._inflight
        self._inflight = None
        svc, r = self.svc, self.svc.record
        r.belief, trace, refit = future.result()
        r.measurements += 1
        svc.event("measurement", **record, elapsed_s=svc.budget.elapsed_s(), roi_trace=trace,
                  leg_overhead_s=r.leg_overhead_s, leg_profile_overhead_s=r.leg_profile_overhead_s,
                  legs_timed=r.legs_timed)
        if refit is not None:
            # The refitted map is checkpointed at once: a resume or a rebuild starts from it, not from the prior.
            svc.event(REFIT_KIND, **refit.record())
            if refit.error is None:
                svc.announce(f"prior refit: var {refit.prior.variance:.3g}, l {refit.prior.lengthscale_m:.3g} m")
        if (refit is not None and refit.error is None) or r.measurements % svc.config.log.checkpoint_every == 0:
            self.checkpoint()
        if svc.on_progress is not None:
            svc.on_progress(readout.progress(svc))

    def close(self) -> None:
        self.collect(wait=True)
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def add(self, capture: Capture, now: float) -> None:
        # The waypoint the vehicle flies to as the event arrives (MISSION_CURRENT comes in order with it): the
        # earliest the image may belong to, however long it then waits for its pose, its frame or the fusion.
        self.pending.append((capture, now, self.svc.mission.flying_to()))

    def clear(self) -> None:
        """Forget the captures not fused yet (the mission is over); one being fused is still logged."""
        self.pending.clear()
        self.collect(wait=True)

    def poll(self, now: float) -> None:
        self.collect()
        keep = []
        pose_wait_s = POSE_WAIT * self.svc.config.link.heartbeat_timeout_s
        for capture, seen, flying_to in self.pending:
            best = self.svc.vehicle.best_capture(capture.image_index) or capture
            if self.busy or (not best.pose_measured and now - seen < pose_wait_s) or \
                    not self._measure(best, now, seen, flying_to):
                keep.append((capture, seen, flying_to))
            elif self.last_image is None or best.image_index > self.last_image:
                self.last_image = best.image_index
        self.pending = keep

    def _measure(self, capture: Capture, now: float, seen: float, flying_to: int) -> bool:
        """Fuse one image; ``False`` to try again later (its frame is not there yet)."""
        svc, r = self.svc, self.svc.record
        event = svc.event
        if svc.state not in ("active", "ending") or r.budget_start_s is None:
            if self._reconnecting(now):
                return False  # held: fused if the companion has the vehicle again once the reconnect settles
            event("capture_ignored", image_index=capture.image_index, state=svc.state)
            return True
        pose = svc.area.to_local(capture.lat_deg, capture.lon_deg, capture.relative_alt_m)
        # From the first waypoint not measured yet, but never from before the one the vehicle just reached: a
        # run of lost camera events (or a late hand-over, the first images ignored while passive) would otherwise
        # leave every later image beyond the window, skipped to the end of the mission.
        start = max(r.next_waypoint, flying_to - 1)
        ahead = range(start, min(len(r.waypoints), start + ASSOCIATE_AHEAD))
        k = min(ahead, key=lambda j: math.dist(pose, r.waypoints[j]), default=None)
        distance = math.inf if k is None else math.dist(pose, r.waypoints[k])
        if k is None or distance > svc.config.mission.max_pose_error_m:
            r.skipped_captures += 1
            event("capture_skipped", image_index=capture.image_index, pose_m=list(pose), distance_m=distance,
                  reason="no queued waypoint within mission.max_pose_error_m")
            svc.announce(f"image {capture.image_index} off its waypoint: skipped", "warning")
            return True
        if k > r.next_waypoint and self._recover(capture, k):
            return False  # an image lost before this one is being fused first; this one comes next
        m = svc.sensing.measure(capture.image_index, pose, capture.yaw_deg, capture.time_s)
        if m is None and now - seen < svc.config.sensing.frame_timeout_s:
            return False
        for missed in range(r.next_waypoint, k):
            event("waypoint_missed", index=missed)
        svc.budget.time_leg(k, capture.time_s)
        if m is None:
            r.skipped_captures += 1
            event("capture_skipped", image_index=capture.image_index, reason="no frame for the image")
            event("waypoint_missed", index=k)
            return True
        if r.next_waypoint >= r.uploaded_waypoints and not r.planning_done:
            svc.budget.hover_start(capture.time_s)
        record = {"index": k, "image_index": capture.image_index, "capture_time_s": capture.time_s,
                  "pose_m": list(m.pose_m), "pose_measured": capture.pose_measured, "message": capture.message,
                  "lat_deg": capture.lat_deg, "lon_deg": capture.lon_deg, "relative_alt_m": capture.relative_alt_m,
                  "cells": m.model.cells, "h": m.model.h, "z": m.z, "noise_variance": m.model.noise_variance,
                  "altitude_m": m.model.altitude_m}
        self._submit(m, record)
        return True

    def _recover(self, capture: Capture, k: int) -> bool:
        """Look for the images between the last one dealt with and ``capture`` (associated with waypoint ``k``,
        past waypoints not measured): the first the sensing source can give at a waypoint passed is submitted for
        fusion (``True``); the others are logged as lost."""
        svc, r = self.svc, self.svc.record
        heard = capture.image_index
        if self.last_image is None or heard <= self.last_image + 1:
            return False
        waiting = {c.image_index for c, _, _ in self.pending}
        for i in range(max(self.last_image + 1, heard - MAX_RECOVER_GAP), heard):
            if i in waiting:
                continue  # heard, still waiting for its pose or frame: not lost
            self.last_image = i
            got = svc.sensing.recover(i)
            if got is None:
                svc.event("image_lost", image_index=i, reason="camera event not heard; no geotagged frame for it")
                r.lost_images += 1
                continue
            m = got.measurement
            passed = range(r.next_waypoint, k)
            j = min(passed, key=lambda w: math.dist(m.pose_m, r.waypoints[w]))
            distance = math.dist(m.pose_m, r.waypoints[j])
            if distance > svc.config.mission.max_pose_error_m:
                svc.event("image_lost", image_index=i, pose_m=list(m.pose_m), distance_m=distance,
                          reason="its frame is off the waypoints passed")
                r.lost_images += 1
                continue
            for missed in range(r.next_waypoint, j):
                svc.event("waypoint_missed", index=missed)
            earliest = svc.budget.last_capture_s
            if got.time_s is not None and math.isfinite(got.time_s) and got.time_s <= capture.time_s and \
                    (earliest is None or got.time_s >= earliest):
                svc.budget.time_leg(j, got.time_s)
            else:  # no time on the vehicle's clock: the waypoint is measured, the legs either side are not timed
                r.next_waypoint = j + 1
                svc.budget.last_capture_s = None
            r.recovered_images += 1
            lat, lon, alt = svc.area.to_geodetic(m.pose_m)
            record = {"index": j, "image_index": i, "capture_time_s": got.time_s, "pose_m": list(m.pose_m),
                      "pose_measured": True, "message": "frame", "recovered": True,
                      "lat_deg": lat, "lon_deg": lon, "relative_alt_m": alt,
                      "cells": m.model.cells, "h": m.model.h, "z": m.z, "noise_variance": m.model.noise_variance,
                      "altitude_m": m.model.altitude_m}
            svc.announce(f"image {i} recovered from its frame (wp {j})")  # its camera event was lost
            self._submit(m, record)
            return True
        return False

    def _submit(self, m: Any, record: dict[str, Any]) -> None:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fusion")
        self._inflight = (self._executor.submit(self._fuse, self.svc.record.belief, m.model, m.z), record)

    def _reconnecting(self, now: float) -> bool:
        """The link to a vehicle flying this mission was lost and is coming back: connecting or syncing again, or
        passive for at most ``link.heartbeat_timeout_s`` after the resync (the hand-over check of the next passes
        makes it active again when the vehicle still flies the companion's mission in the hand-over mode). An
        image the vehicle took meanwhile (its camera event heard as the link returned) is held until then, not
        lost; a takeover during the outage leaves the companion passive, and the image is ignored as before."""
        svc, r = self.svc, self.svc.record
        if r.budget_start_s is None or r.finished:
            return False
        if svc.state in ("connecting", "syncing"):
            return True
        return svc.state == "passive" and svc.previous_state == "syncing" and \
            now - svc.state_since_s <= svc.config.link.heartbeat_timeout_s

    def roi_trace(self, belief: Belief) -> float:
        """Uncertainty over the ROI: the ground truth's (≥ 0.4) when known, else the belief's planning ROI."""
        svc = self.svc
        if svc.sensing.truth is not None:
            return evaluate_map(belief.mean, belief.variance, svc.sensing.truth).roi_trace
        return roi_trace(belief.variance, svc.problem.roi(belief))

    def checkpoint(self) -> None:
        """The whole map in the log. The belief's arrays are read-only (every update makes new ones), so the log
        writer encodes them on its own thread while the loop goes on (:class:`~companion.missionlog.MissionLogWriter`).
        """
        r = self.svc.record
        self.svc.event("checkpoint", measurements=r.measurements, mean=r.belief.mean, cov=r.belief.cov)
