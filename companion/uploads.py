"""The upload orchestrator: the companion's mission onto the vehicle, changing as little as the autopilot needs.

Each upload passes the safety gate with every position it sends, then :func:`companion.missionplan.plan_upload`
picks the cheapest transfer from what the vehicle holds (:attr:`Uploads.vehicle_items`, learnt by download and
kept up to date by every upload): nothing (the same mission), a partial write, or the whole mission; ArduPilot
takes it as one burst (every write restarts its current command, so one write is one restart). A burst that gets
no ACK (a lossy link) falls back to item by item and bursts stay off until the link reconnects (a lost link, or
the connection reopened: a TCP cut shorter than the heartbeat timeout loses a burst once, not for good). A failed upload
is retried on the next pass; one this side cancelled (a takeover) is neither a failure nor retried. When the
autopilot needs it (not atomic), the vehicle is pointed at the right item afterwards with
DO_SET_MISSION_CURRENT.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from companion.geo import MissionItem
from companion.mav import MAV_CMD_DO_SET_MISSION_CURRENT
from companion.mission import MissionUpload, Outcome
from companion.missionplan import plan_upload

if TYPE_CHECKING:
    from companion.service import Service


class Uploads:
    """What the vehicle holds, and the uploads that change it."""

    def __init__(self, service: Service) -> None:
        self.svc = service
        self.vehicle_items: list[MissionItem] | None = None
        """What the vehicle holds, as far as the companion knows (``None``: unknown)."""
        self.wanted = False
        """An upload is due (a new waypoint in flight, a failed upload to retry, a hand-over by command)."""
        self.bursts = True
        """ArduPilot uploads go as bursts (see :class:`MissionUpload`) until one is lost on this link."""
        self._bursts_off_opens = 0
        """:attr:`Link.opens` when bursts went off: a reopened connection turns them on again."""

    def sync(self) -> None:
        """After (re)connection: learn what the vehicle holds by download (a failed download: "not the
        companion's")."""
        svc = self.svc

        def synced(items: list[MissionItem] | None) -> None:
            same = svc.mission.is_mine(items)
            svc.event("synced", items=None if items is None else len(items), companion_mission=same)
            self.vehicle_items = [] if items is None else items

        svc.protocol.download(synced)

    def link_lost(self) -> None:
        self.vehicle_items = None
        self.wanted = False
        self.bursts = True

    def upload(self) -> None:
        svc = self.svc
        self.wanted = False
        mission = svc.mission.mine()
        if mission is None or svc.protocol.transfer is not None:
            return
        why = svc.safety.gate(list(mission.waypoints_m))
        if why is not None:
            svc.safety.refused("upload", why)
            return
        if not self.bursts and svc.link.opens != self._bursts_off_opens:
            self.bursts = True
            svc.event("bursts_on", reason="the connection was reopened")
        profile = svc.profile
        items = mission.items(svc.area, profile)
        up = plan_upload(profile, self.vehicle_items, items, svc.vehicle.mission_current, self.bursts)
        if up is None:
            svc.record.uploaded_waypoints = len(mission.waypoints_m)
            svc.budget.uploaded(len(mission.waypoints_m))
            return
        n_waypoints = len(mission.waypoints_m)
        skip = profile.first_seq if profile.home_is_item0 else 0
        totals: dict[str, Any] = {"items_sent": 0, "resends": 0, "restarts": 0, "verified": False,
                                  "started": svc.clock(), "opens": svc.link.opens}
        link, cfg = svc.link, svc.config.link

        def same(got: list[MissionItem], ref: tuple[MissionItem, ...]) -> bool:
            return len(got) == len(ref) and all(a.same_as(b) for a, b in zip(got[skip:], ref[skip:], strict=True))

        def start(i: int) -> None:
            step = up.steps[i]
            last = i == len(up.steps) - 1
            transfer = MissionUpload(link.mav, link.send, svc.target, list(step.items), step.partial,
                                     up.set_current if profile.atomic_upload and last else None,
                                     cfg.mission_timeout_s, cfg.mission_retries,
                                     compare=lambda got: same(got, step.items),
                                     burst=profile.burst_upload and self.bursts, send_many=link.send_many)
            svc.protocol.start_transfer(transfer, lambda t: done(i, t))

        def done(i: int, t: MissionUpload) -> None:
            ok = t.outcome is Outcome.DONE
            totals["items_sent"] += t.stats.items_sent
            totals["resends"] += t.stats.resends
            totals["restarts"] += t.stats.restarts
            totals["verified"] = bool(totals["verified"] or t.stats.verified_by_download)
            if t.stats.burst_fell_back and self.bursts:
                # A lossy link: a burst of many items rarely arrives whole. Item by item from now on (until the
                # link is reconnected): one restart per item on ArduCopter, but no hover.
                self.bursts = False
                self._bursts_off_opens = int(totals["opens"])  # (the connection the burst was lost on)
                svc.event("bursts_off", reason="a burst upload got no ACK")
            if ok:
                self.vehicle_items = list(up.steps[i].items)
                if i + 1 < len(up.steps):
                    start(i + 1)
                    return
            r = svc.record
            r.uploads += 1
            r.upload_retries += int(totals["resends"]) + int(totals["restarts"])
            r.items_sent += int(totals["items_sent"])
            svc.event("upload", ok=ok, waypoints=n_waypoints, count=len(up.items), steps=i + 1,
                      items_sent=totals["items_sent"], partial=[list(st.partial) if st.partial else None
                                                               for st in up.steps[:i + 1]],
                      first_changed=up.first_changed, set_current=up.set_current, resends=totals["resends"],
                      restarts=totals["restarts"], verified_by_download=totals["verified"], error=t.stats.error,
                      duration_ms=(svc.clock() - float(totals["started"])) * 1e3,
                      items=[it.as_dict() for it in up.items])
            if not ok:
                self.vehicle_items = None  # unknown now: the next upload sends everything
                if t.stats.cancelled:
                    return  # this side ended it (a takeover): not a failure, and nothing to retry
                r.upload_failures += 1
                svc.announce(f"upload failed: {t.stats.error}", "warning")
                self.wanted = svc.state == "active"
                return
            r.uploaded_waypoints = n_waypoints
            # A jump back from the end action (the hold ran out): the vehicle flies to the jump's waypoint from
            # wherever its end action took it, so that leg is not timed. (From the hold it starts at the last
            # waypoint, where the hold is: that leg is.)
            jumped_to = None if up.set_current is None or not svc.mission.at_end_item \
                else mission.waypoint_of_seq(up.set_current, profile)
            svc.budget.uploaded(n_waypoints, jumped_to)
            # Not from the end-action item the vehicle began while this upload was landing (by default it is
            # left to fly it: the next pass ends the mission, companion/ending.py).
            if up.set_current is not None and not profile.atomic_upload and svc.state == "active" \
                    and svc.safety.gate([]) is None and not svc.ending.flying_own_end_item():
                svc.protocol.queue_command(MAV_CMD_DO_SET_MISSION_CURRENT, (float(up.set_current),))

        start(0)
