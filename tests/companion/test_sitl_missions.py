"""Whole missions against the SITL stand-in over real loopback MAVLink, clean and with each fault."""

from __future__ import annotations

import os
import socket
import time
from typing import Any

import numpy as np
import pytest

from companion.mav import MAV_CMD_NAV_WAYPOINT
from companion.missionlog import read_log
from tests.companion.sitl_helpers import check_complete_log, mission, records, uploaded_missions


def _drop_link_after(images: int, seconds: float, dropped: dict[str, bool]) -> Any:
    """A ``during`` hook: once the companion is active with ``images`` fused, the stand-in's link is dropped for
    ``seconds`` simulated seconds, once (``dropped["done"]`` then)."""
    def during(service, sim, operator) -> None:
        if not dropped["done"] and service.state == "active" and service.record.measurements >= images:
            sim.faults.drop_link(seconds)
            dropped["done"] = True

    return during


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_full_mission_reduces_roi_uncertainty_within_budget(tmp_path, flavour) -> None:
    summary, service = mission(tmp_path, flavour)
    assert summary["state"] == "done", summary
    assert summary["flavour"] == flavour and summary["planner"] == "greedy"
    assert summary["final_roi_trace"] < 0.7 * summary["initial_roi_trace"]
    # The budget runs out between two loop passes: at speed-up 10 a pass 100 ms late on a loaded machine is 1 s.
    assert 0 < summary["mission_time_s"] <= summary["budget_s"] + 0.5 + 10 * 0.1
    assert summary["measurements"] >= 5 and summary["upload_failures"] == 0
    # The vehicle waits only while the companion plans or uploads (speed-up 10): on a busy machine, longer.
    busy_wall_s = sum(r["latency_ms"] for r in records(service, "plan")) / 1e3 + \
        sum(r["duration_ms"] for r in records(service, "upload")) / 1e3
    assert summary["hover_wait_s"] <= max(0.2 * summary["mission_time_s"], 10.0 * busy_wall_s), busy_wall_s
    states = [r["state"] for r in records(service, "state")]
    assert states == ["syncing", "passive", "active", "ending", "done"]
    assert len(records(service, "preflight")) == 1  # logged once, not on every pass while the worker starts
    assert "end action confirmed" in records(service, "end")[-1]["reason"]
    check_complete_log(service, summary)


def test_pilot_takeover_makes_the_companion_passive_and_silent(tmp_path) -> None:
    """The takeover comes while an upload is in flight (the race CI once hit): that upload is cancelled at once,
    and after the takeover nothing is uploaded, planned or commanded."""
    from companion.mission import MissionUpload

    taken: dict[str, float] = {}

    def during(service, sim, operator) -> None:
        if not taken and service.record.measurements >= 3 and isinstance(service.protocol.transfer, MissionUpload):
            sim.faults.pilot_mode_change()
            taken["at"] = time.monotonic()

    summary, service = mission(tmp_path, "ardupilot", budget_s=80.0, during=during,
                               stop=lambda: bool(taken) and time.monotonic() - taken["at"] > 1.5)
    assert service.state == "passive"
    log = records(service)
    passive = next(i for i, r in enumerate(log) if r["kind"] == "state" and r["state"] == "passive"
                   and "pilot took over" in r["reason"])
    after = log[passive + 1:]
    assert not [r for r in after if r["kind"] in ("upload", "plan", "command")], "no commands after a takeover"
    assert "LOITER" in log[passive]["reason"]
    # When the takeover is *seen* (next HEARTBEAT) before that upload ended, it was cancelled, not finished.
    last_upload = [r for r in log[:passive] if r["kind"] == "upload"][-1]
    assert last_upload["ok"] or last_upload["error"].startswith("cancelled: pilot took over"), last_upload
    assert summary["upload_failures"] == 0  # cancelling is not failing


def test_link_drop_goes_passive_then_resumes_cleanly(tmp_path) -> None:
    # 5 simulated seconds of silence mid-flight (after the second image, however long the planner took to start
    # on a busy machine); speed-up 5 so the drop lasts a wall second.
    dropped: dict[str, bool] = {"done": False}
    drop_mid_flight = _drop_link_after(2, 5.0, dropped)

    summary, service = mission(tmp_path, "px4", speedup=5.0, budget_s=40.0, during=drop_mid_flight,
                               timeout_s=120.0)
    assert dropped["done"]
    assert summary["state"] == "done", summary
    states = [(r["state"], r["reason"]) for r in records(service, "state")]
    lost = next(i for i, (s, why) in enumerate(states) if s == "connecting" and "link lost" in why)
    assert [s for s, _ in states[lost:]][:4] == ["connecting", "syncing", "passive", "active"]
    synced = records(service, "synced")
    assert len(synced) == 2 and synced[1]["companion_mission"] is True  # re-learnt by download first
    # ... and handed over on that download: three in all (the first sync, the first hand-over check, the
    # resync), not a fourth for a second hand-over check after the resync.
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(service.log_dir / "traffic.tlog"))
    downloads = 0
    while (m := tlog.recv_match(type="MISSION_REQUEST_LIST")) is not None:
        downloads += m.get_srcComponent() == 191
    assert downloads == 3, downloads
    measured_after = [r for r in records(service, "measurement")
                      if r["seq"] > records(service, "synced")[1]["seq"]]
    assert measured_after and summary["upload_failures"] == 0


@pytest.mark.slow  # ~10 s: a whole stand-in mission; CI runs it in its slow step
def test_after_a_link_loss_only_a_fresh_heartbeat_brings_the_link_back(tmp_path) -> None:
    """CI (and the suite under load, once) saw connecting, syncing, connecting, syncing after a 5 s drop: the
    outage ended with the last HEARTBEAT 5-6 s old, positions alone began the resync, and when the next
    HEARTBEAT came a moment late the 6 s HEARTBEAT limit lost the link again in the middle of the resync. Here
    that HEARTBEAT is lost for sure: the drops are placed on the HEARTBEAT's phase (1 Hz on the simulation
    clock, read off its arrival): 5.1 s of silence, 0.4 s of positions with the HEARTBEAT 5.4-5.8 s old, then
    0.6 s more that swallow the next one. The resync waits for the HEARTBEAT after it and runs once."""
    plan: dict[str, float] = {}

    def drops_on_the_heartbeat_phase(service, sim, operator) -> None:
        heard = service.vehicle.heartbeat_local_s
        if "h" in plan or service.state != "active" or service.record.measurements < 2:
            plan["seen"] = heard if heard is not None else -1.0
            return
        if heard != plan.get("seen"):  # a HEARTBEAT arrived in this pass: it was sent a moment ago
            h = plan["h"] = sim.time_s
            sim.faults.drop_link(5.1, at_s=h + 0.3)
            sim.faults.drop_link(0.6, at_s=h + 5.8)

    summary, service = mission(tmp_path, "px4", speedup=5.0, budget_s=40.0, during=drops_on_the_heartbeat_phase,
                               timeout_s=120.0)
    assert "h" in plan
    assert summary["state"] == "done", summary
    states = [(r["state"], r["reason"]) for r in records(service, "state")]
    lost = next(i for i, (s, why) in enumerate(states) if s == "connecting" and "link lost" in why)
    assert [s for s, _ in states].count("connecting") == 1, states  # one loss, one resync
    assert [s for s, _ in states[lost:]][:4] == ["connecting", "syncing", "passive", "active"], states[lost:]
    assert len(records(service, "synced")) == 2


def test_an_image_heard_while_the_link_comes_back_is_fused_after_the_resync(tmp_path) -> None:
    """Just after an image, on a leg of 5-7.5 s (read off the stand-in's flight), the link drops for 3.5 s and
    comes back slow (0.25 s latency each way), so the resync's download is still running when the vehicle takes
    its next image: the companion hears that camera event while connecting or syncing. It used to be logged
    ``capture_ignored`` (its waypoint then missed); it is held until the hand-over check of the next passes
    finds the vehicle still on the companion's mission, then fused. The latency ends once the image is heard,
    so the uploads after the resync are quick and the vehicle never runs out of waypoints."""
    plan: dict[str, float] = {}

    def slow_comeback(service, sim, operator) -> None:
        now = sim.time_s
        if "drop" not in plan:
            images = len(sim.captures)
            if images != plan.get("images") and service.state == "active" and service.record.measurements >= 1:
                leg_s = sim.autopilot.segment.t_end_s - now  # to the next waypoint, whose image comes on arrival
                if 5.0 <= leg_s <= 7.5:
                    sim.faults.drop_link(3.5)
                    sim.faults.set_latency(0.25)
                    plan.update(drop=now, image_s=now + leg_s)
            plan["images"] = images
        elif "fast" not in plan and len(sim.captures) > plan["images"] and now > plan["image_s"] + 0.5:
            sim.faults.set_latency(0.0)
            plan["fast"] = now

    def image_settled() -> bool:  # 3 s of the vehicle's time after the image: fused (or ignored) by then
        return "fast" in plan and plan["now"] > plan["image_s"] + 3.0

    def watch(service, sim, operator) -> None:
        plan["now"] = sim.time_s
        slow_comeback(service, sim, operator)

    summary, service = mission(tmp_path, "px4", speedup=5.0, budget_s=80.0, during=watch, stop=image_settled,
                               timeout_s=150.0)
    assert "fast" in plan, ("no leg of 5-7.5 s after the first image", plan)
    assert service.state == "active", summary
    log = records(service)
    image = int(plan["images"])  # the vehicle's index of the image taken on arrival
    lost = next(r for r in log if r["kind"] == "state" and r["state"] == "connecting" and "link lost" in r["reason"])
    settled = next(r for r in log if r["kind"] == "state" and r["seq"] > lost["seq"] and r["state"] == "passive")
    assert settled["autopilot_time_s"] > plan["image_s"] + 0.25, (settled, plan)  # heard before the resync ended
    assert [r for r in log if r["kind"] == "capture_ignored"] == []
    fused = [r for r in log if r["kind"] == "measurement" and r["image_index"] == image]
    assert fused and fused[0]["seq"] > settled["seq"], (fused, plan)
    assert np.array_equal(read_log(service.log_dir).rebuild_belief().mean, service.record.belief.mean)


@pytest.mark.slow  # ~8 s: a whole stand-in mission; CI runs it in its slow step
def test_a_mission_whose_budget_ran_out_during_a_link_loss_is_finished_after_the_reconnect(tmp_path) -> None:
    """Seen in the suite-under-load record: a heartbeat gap on a starved machine lost the link near the end of a
    mission; the budget ran out and the vehicle flew its end action (RTL, an item of the mission, in AUTO) while
    the link was down. After the reconnect the companion learnt the vehicle's state and stayed passive: the
    mission never finished, and ``--until-done`` would never have exited. Here the link drops for 45 simulated
    seconds after the second image of a 40 s mission."""
    dropped: dict[str, bool] = {"done": False}
    drop_mid_flight = _drop_link_after(2, 45.0, dropped)

    summary, service = mission(tmp_path, "ardupilot", budget_s=40.0, during=drop_mid_flight, timeout_s=60.0)
    assert dropped["done"]
    assert summary["state"] == "done", summary
    assert summary["mission_time_s"] <= summary["budget_s"]
    states = [(r["state"], r["reason"]) for r in records(service, "state")]
    lost = next(i for i, (s, why) in enumerate(states) if s == "connecting" and "link lost" in why)
    assert [s for s, _ in states[lost:]][:4] == ["connecting", "syncing", "ending", "done"], states[lost:]
    assert states[lost + 2][1] == "budget spent while the link was lost"
    log = read_log(service.log_dir)
    assert log.finished and log.of_kind("end")[-1]["summary"]["state"] == "done"


@pytest.mark.slow  # ~8 s: a whole stand-in mission; CI runs it in its slow step
def test_a_vehicle_that_lands_by_itself_while_the_hand_over_check_fails_finishes_the_mission(tmp_path) -> None:
    """CI (stop 34) saw a 20 %-loss mission end its 150 s wall limit passive, with 7 images. After a reconnect
    the companion is passive until a download shows its mission again, and on a lossy link that took 8-40 s of
    the vehicle's time (measured); meanwhile the hold runs out and the vehicle flies home. Once it is down the
    hand-over check is never made (nothing to hand over on the ground), so the mission was never finished. Here
    every mission download fails after a 6 s outage (the stand-in loses each MISSION_REQUEST_LIST for 200 s),
    the hold is 3 s: the vehicle flies its RTL item, lands and disarms while the companion cannot check. The
    passive pass after the resync sees the vehicle down at its end item and finishes the mission."""
    plan: dict[str, bool] = {"done": False}

    def cut_then_no_downloads(service, sim, operator) -> None:
        if not plan["done"] and service.state == "active" and service.record.measurements >= 2:
            sim.faults.drop_link(6.0)
            sim.faults.lose_download_requests(200.0)
            plan["done"] = True

    summary, service = mission(tmp_path, "ardupilot", budget_s=150.0, during=cut_then_no_downloads,
                               timeout_s=60.0, overrides={"mission": {"hold_s": 3.0}})
    assert plan["done"]
    states = [(r["state"], r["reason"]) for r in records(service, "state")]
    assert summary["state"] == "done", (summary, states)
    lost = next(i for i, (s, why) in enumerate(states) if s == "connecting" and "link lost" in why)
    assert [s for s, _ in states[lost:]] == ["connecting", "syncing", "passive", "ending", "done"], states[lost:]
    assert states[-2][1] == "the vehicle began the end action by itself since the resync", states
    assert states[-1][1] == "the vehicle landed since the resync", states
    assert records(service, "synced")[-1]["items"] is None  # the resync's download failed too
    assert records(service, "handover_check_failed")  # and so did the hand-over checks
    assert summary["mission_time_s"] < summary["budget_s"], summary  # the landing ended it, not the budget
    check_complete_log(service, summary)


@pytest.mark.slow  # ~8 s: a whole stand-in mission; CI runs it in its slow step
def test_a_mission_left_without_its_end_by_a_cut_upload_is_taken_back_and_completed(tmp_path) -> None:
    """ArduPilot writes an upload's items as they arrive. A link loss in the middle of one that grows the
    mission leaves the vehicle the new mission's first items and nothing after them: no hold, no end action.
    That is still the companion's mission, half-written, but the hand-over check refused it ("not the
    companion's": the tail had to end with the end action), so after the reconnect the companion stayed passive
    while the vehicle hovered at the end of what it had (seen in 2 of 21 reconnects on a 20 %-loss link, 72 and
    102 s passive). Here the link is cut for 10 s as the first item past the old end arrives."""
    plan: dict[str, Any] = {}

    def cut_the_growing_upload(service, sim, operator) -> None:
        items = service.uploads.vehicle_items
        if "at" not in plan and service.state == "active" and service.record.measurements >= 2 and \
                service.protocol.transfer is None and items:
            plan["at"] = len(items)
            sim.faults.cut_next_upload(len(items), 10.0)  # past the vehicle's 8 s upload timeout

    summary, service = mission(tmp_path, "ardupilot", budget_s=80.0, during=cut_the_growing_upload,
                               timeout_s=60.0)
    states = [(r["state"], r["reason"]) for r in records(service, "state")]
    assert summary["state"] == "done", (summary, states)
    lost = next(i for i, (s, why) in enumerate(states) if s == "connecting" and "link lost" in why)
    assert [s for s, _ in states[lost:]][:4] == ["connecting", "syncing", "passive", "active"], states[lost:]
    synced = records(service, "synced")[-1]
    assert synced["items"] == plan["at"] and synced["companion_mission"] is True, (synced, plan)
    log = records(service)
    back = next(r for r in log if r["kind"] == "state" and r["state"] == "active" and r["seq"] > synced["seq"])
    assert [r for r in log if r["kind"] == "handover_refused"] == []
    after = [r for r in log if r["seq"] > back["seq"]]
    assert any(r["kind"] == "upload" and r["ok"] for r in after)  # the half-written mission completed
    assert any(r["kind"] == "measurement" for r in after)
    assert summary["upload_failures"] == 0
    check_complete_log(service, summary)


@pytest.mark.slow  # ~15 s: a whole mission at 20 % loss; CI runs it in its slow step
def test_packet_loss_20_percent_mission_still_flown(tmp_path) -> None:
    # 120 s, not 40: at 20 % loss each way an upload takes 5-40 simulated seconds, so hover eats 20-65 % of the
    # budget and a 40 s mission made 1-6 images (measured over 30 seeds); 80 s made 3-11 (docs/companion.md) on a
    # quiet machine, but 0-9 when two missions ran at once (CI once saw 1); 120 s made 10-15 with two at once.
    # A hold of 60 s covers those uploads: with the default 10 s one the vehicle begins its RTL item while one is
    # still in flight, and (mission.resume_after_end_action off) the mission ends there (seen: 1 image of 120 s).
    summary, service = mission(tmp_path, "ardupilot", faults=("loss=20",), sensing="simulated", budget_s=120.0,
                               timeout_s=150.0, overrides={"mission": {"hold_s": 60.0}})
    assert summary["state"] == "done", (summary, [(r["state"], r["reason"]) for r in records(service, "state")])
    assert summary["measurements"] >= 2
    assert summary["final_roi_trace"] < summary["initial_roi_trace"]
    assert summary["mission_time_s"] <= summary["budget_s"] + 1.0  # late uploads cost hover, never the budget
    # Lost items were sent again: on a timeout here (upload_retries), or when the vehicle asked again.
    ups = records(service, "upload")
    in_ranges = [sum(u["count"] if p is None else p[1] - p[0] + 1 for p in u["partial"]) for u in ups]
    assert summary["upload_retries"] > 0 or any(u["items_sent"] > n for u, n in zip(ups, in_ranges, strict=True))


@pytest.mark.slow  # ~9 s: a whole stand-in mission; CI runs it in its slow step
def test_a_lost_handover_download_is_tried_again(tmp_path) -> None:
    """CI once saw a 20 %-loss mission stay passive: the download that checks the vehicle's mission at the
    hand-over was lost, and the hand-over was refused for good. A lost download is no answer; it is retried."""
    from companion.mission import MissionDownload

    phase = {"n": 0}

    def during(service, sim, operator) -> None:
        # The hand-over check: armed in AUTO (ArduPilot waits on the ground for MISSION_START, so it may run there).
        if phase["n"] == 0 and service.state == "passive" and service.vehicle.armed \
                and isinstance(service.protocol.transfer, MissionDownload):
            sim.faults.set_packet_loss(100.0)  # this download is lost for good
            phase["n"] = 1
        elif phase["n"] == 1 and service.protocol.transfer is None:
            sim.faults.set_packet_loss(0.0)
            phase["n"] = 2

    summary, service = mission(tmp_path, "ardupilot", sensing="simulated", timeout_s=40.0, during=during,
                               overrides={"link": {"mission_timeout_s": 0.2, "mission_retries": 1,
                                                   "heartbeat_timeout_s": 3.0}})
    assert phase["n"] == 2
    assert records(service, "handover_check_failed") and not records(service, "handover_refused")
    assert summary["state"] == "done", summary
    assert summary["measurements"] >= 2


def test_the_operator_presses_again_when_a_command_goes_unanswered(tmp_path) -> None:
    """The dry-run's ground station resends an unanswered mode change or arm (lost both ways on a lossy link)."""
    from companion.operator import Operator, wait_for
    from sitl import Sitl, SitlConfig

    sim = Sitl(SitlConfig(flavour="px4", speedup=10.0, seed=1))
    operator = Operator(sim.start())
    try:
        assert wait_for(lambda: operator.profile is not None, lambda: operator.step(0.01), 10.0)
        sim.faults.set_packet_loss(100.0)
        operator.take_over("POSCTL")
        assert wait_for(lambda: "command 176: no answer" in operator.log, lambda: operator.step(0.01), 10.0)
        sim.faults.set_packet_loss(0.0)
        assert wait_for(lambda: not operator.busy, lambda: operator.step(0.01), 15.0)
        state = sim.state()
    finally:
        operator.close()
        sim.stop()
    assert operator.log[0] == "command 176: no answer" and operator.log[-1] == "command 176: ok", operator.log
    assert state.mode == "POSCTL", state.mode


@pytest.mark.slow  # ~8 s: a whole stand-in mission; CI runs it in its slow step
def test_the_operator_rearms_a_vehicle_that_disarmed_while_its_auto_was_lost(tmp_path) -> None:
    """The other way CI's 20 %-loss mission could stay passive: GUIDED and arm went through, every try of AUTO was
    lost, and ArduPilot disarmed itself on the ground (10 s idle). The operator starts again from what the
    vehicle's HEARTBEAT says, as a person would."""
    timeline: dict[str, float] = {}

    def during(service, sim, operator) -> None:
        c = operator._command
        if "lost" not in timeline and c is not None and c.command == 176 and c.params[1] == 3.0:  # AUTO
            sim.faults.set_packet_loss(100.0)
            timeline["lost"] = time.monotonic()
        elif "lost" in timeline and "back" not in timeline and not sim.state().armed:
            sim.faults.set_packet_loss(0.0)  # it disarmed itself meanwhile
            timeline["back"] = time.monotonic()

    summary, service = mission(tmp_path, "ardupilot", sensing="simulated", timeout_s=60.0, during=during)
    assert "back" in timeline
    assert summary["state"] == "done", summary
    assert summary["measurements"] >= 2


@pytest.mark.slow  # ~7 s: a whole stand-in mission; CI runs it in its slow step
def test_an_unanswered_rate_request_is_sent_again(tmp_path, monkeypatch) -> None:
    """ArduPilot streams nothing on a fresh companion port: if every try of the GLOBAL_POSITION_INT rate request
    is lost, the position never comes and the companion would wait in syncing for good (seen at 20 % loss)."""
    from companion.link import Link

    lost = {"n": 0}
    send = Link.send

    def lossy(self, msg) -> bool:  # the companion's first two tries of that one request are lost on the way
        if self.component_id == 191 and msg.get_type() == "COMMAND_LONG" and msg.command == 511 \
                and msg.param1 == 33.0 and lost["n"] < 2:
            lost["n"] += 1
            return True
        return send(self, msg)

    monkeypatch.setattr(Link, "send", lossy)
    summary, service = mission(tmp_path, "ardupilot", sensing="simulated", timeout_s=40.0,
                               overrides={"link": {"command_timeout_s": 0.1, "command_retries": 1}})
    assert lost["n"] == 2
    tries = [r for r in records(service, "command") if r["command"] == 511 and r["params"][0] == 33.0]
    assert [r["ok"] for r in tries] == [False, True], tries
    assert summary["state"] == "done", summary


def _uploads_blocked_after_three_images(monkeypatch, blocked: dict[str, Any], for_s: float | None = None) -> Any:
    """Not a single upload message gets through from the third image on while the companion is active (or for
    ``for_s`` simulated seconds; ``blocked`` then also says from when, and after how many images); returns the
    ``during`` hook that switches the block."""
    from companion.link import Link

    send = Link.send

    def lossy(self, msg) -> bool:
        if self.component_id == 191 and blocked.get("on") \
                and msg.get_type() in ("MISSION_ITEM_INT", "MISSION_COUNT", "MISSION_WRITE_PARTIAL_LIST"):
            return True
        return send(self, msg)

    def during(service, sim, operator) -> None:
        if "on" not in blocked and service.state == "active" and service.record.measurements >= 3:
            blocked.update(on=True, from_s=sim.time_s, images=service.record.measurements)
        elif blocked.get("on") and (service.state != "active" if for_s is None
                                    else sim.time_s - blocked["from_s"] > for_s):
            blocked["on"] = False

    monkeypatch.setattr(Link, "send", lossy)
    return during


@pytest.mark.parametrize(("flavour", "resume"), [pytest.param("ardupilot", False, marks=pytest.mark.slow),
                                                pytest.param("ardupilot", True, marks=pytest.mark.slow),
                                                ("px4", False)])  # ardupilot ~10 s each
def test_a_vehicle_that_ends_the_mission_itself_after_late_uploads_finishes_it(tmp_path, monkeypatch,
                                                                             flavour, resume) -> None:
    """Uploads that do not land for longer than the hold (a slow, lossy link; seen as a rare 20 %-loss failure):
    the vehicle flies its mission's end action by itself. That is the mission's end, not a pilot takeover: the
    companion finishes it (state done, log closed) instead of waiting passive for good. PX4 switches to AUTO.RTL
    for its RTL item. ArduPilot flies it in AUTO: the mission ends when MISSION_CURRENT reaches it, and the
    vehicle, already on its way home, is commanded nothing (with ``mission.resume_after_end_action`` on, the
    companion waits to take it back until it has landed)."""
    from companion.ending import FLYING_ITS_END_ITEM
    from companion.mav import MAV_CMD_DO_SET_MODE

    during = _uploads_blocked_after_three_images(monkeypatch, {})
    # keep_hold off: the ArduPilot hold runs out while the companion is still there (on, it would be restarted
    # until the budget ran out; test_a_live_companion_keeps_the_hold_from_running_out_while_its_upload_is_late).
    summary, service = mission(tmp_path, flavour, sensing="simulated", budget_s=200.0, during=during,
                               overrides={"mission": {"resume_after_end_action": resume, "keep_hold": False}})
    assert summary["state"] == "done", summary
    assert summary["upload_failures"] >= 1
    log = records(service)
    ending = next(i for i, r in enumerate(log) if r["kind"] == "state" and r["state"] == "ending")
    assert "the vehicle began the end action by itself" in log[ending]["reason"]
    # (PX4 reports the RTL item in MISSION_CURRENT, then AUTO.RTL: whichever the companion reads first ends it.)
    assert records(service, "end")[-1]["reason"] in {
        ("ardupilot", False): {FLYING_ITS_END_ITEM},
        ("ardupilot", True): {"the vehicle landed after its own end action"},
        ("px4", False): {"end action confirmed by the mode change", FLYING_ITS_END_ITEM}}[flavour, resume]
    if flavour == "ardupilot":
        # No mode command: the vehicle flies its RTL item as it is.
        assert not [r for r in log[ending:] if r["kind"] == "command" and r["command"] == MAV_CMD_DO_SET_MODE]
    assert not [r for r in records(service, "state") if r["state"] == "passive" and r["previous"] == "active"]


@pytest.mark.parametrize("flavour", ["ardupilot", pytest.param("px4", marks=pytest.mark.slow)])
def test_a_live_companion_keeps_the_hold_from_running_out_while_its_upload_is_late(tmp_path, monkeypatch,
                                                                                 flavour) -> None:
    """Uploads blocked from the third image for 3.5 holds of the vehicle's time (a slow, lossy link), the
    companion's link otherwise alive. On ArduPilot the companion restarts the hold every quarter hold
    (DO_SET_MISSION_CURRENT to the hold item), so the vehicle waits there, and when the uploads land again the
    mission goes on to its budget. PX4 cannot restart a hold (the stand-in answers UNSUPPORTED, as the real one
    does), so there the hold runs out and the vehicle flies its end action."""
    from companion.mav import MAV_CMD_DO_SET_MISSION_CURRENT

    hold_s = 6.0
    blocked: dict[str, Any] = {}
    during = _uploads_blocked_after_three_images(monkeypatch, blocked, for_s=3.5 * hold_s)
    summary, service = mission(tmp_path, flavour, sensing="simulated", budget_s=120.0, during=during,
                               timeout_s=60.0, overrides={"mission": {"hold_s": hold_s}})
    assert summary["state"] == "done", summary
    assert "from_s" in blocked, "the uploads were never blocked"
    restarts = records(service, "hold_restarted")
    ending = next(r for r in records(service, "state") if r["state"] == "ending")
    if flavour == "px4":
        assert restarts == []
        assert "the vehicle began the end action by itself" in ending["reason"], ending
        return
    # Restarted every quarter hold while blocked (fewer if the vehicle reached the hold late), each accepted.
    assert len(restarts) >= 4 and all(r["waited_s"] >= hold_s / 4 for r in restarts), restarts
    acks = [r for r in records(service, "command") if r["command"] == MAV_CMD_DO_SET_MISSION_CURRENT
            and r["params"][0] in {x["item"] for x in restarts}]
    assert acks and all(r["ok"] for r in acks), acks
    assert ending["reason"] == "budget spent", ending
    assert summary["measurements"] >= blocked["images"] + 5, (summary["measurements"], blocked)
    # One wait at the hold longer than the hold itself: without the restarts the vehicle would have left for home.
    assert max(r["wait_s"] for r in records(service, "hover")) > hold_s * 1.2, records(service, "hover")


@pytest.mark.slow  # ~11 s: a whole stand-in mission; CI runs it in its slow step
def test_a_disarm_seen_after_the_landing_still_ends_the_run_in_done(tmp_path, monkeypatch) -> None:
    """The suite under load once saw ``run(until_done=True)`` return a fresh mission's summary (state passive, 0
    images): ArduPilot flies the RTL item in AUTO, so its own end is seen only at the disarm, in the HEARTBEATs a
    pass reads before the state machine; that finished the mission, and when the landing was already known
    (EXTENDED_SYS_STATE on the ground, read first) the state machine went on to the next flight in the same
    pass. Here every disarmed HEARTBEAT after the hand-over comes 0.2 wall seconds late, so the landing is
    always known first."""
    from companion.link import Link
    from companion.mav import MAV_MODE_FLAG_SAFETY_ARMED

    blocked: dict[str, bool] = {}
    held: list[tuple[float, object]] = []
    poll = Link.poll
    during = _uploads_blocked_after_three_images(monkeypatch, blocked)

    def late_disarm(self, timeout_s: float) -> list:
        msgs = poll(self, timeout_s)
        if "on" not in blocked:
            return msgs
        now = time.monotonic()
        out = []
        for m in msgs:
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.get_srcComponent() == 1 \
                    and not m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED:
                held.append((now, m))
            else:
                out.append(m)
        while held and now - held[0][0] >= 0.2:
            out.append(held.pop(0)[1])
        return out

    monkeypatch.setattr(Link, "poll", late_disarm)
    # With resume_after_end_action on, the mission's end is seen only at the disarm (off, at the RTL item).
    summary, service = mission(tmp_path, "ardupilot", sensing="simulated", budget_s=200.0, during=during,
                               overrides={"mission": {"resume_after_end_action": True, "keep_hold": False}})
    assert summary["state"] == "done" and summary["measurements"] >= 3, summary
    assert records(service, "end")[-1]["reason"] == "the vehicle landed after its own end action"
    assert service.vehicle.landed_state == 1  # MAV_LANDED_STATE_ON_GROUND was known before the disarm


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_rejected_upload_and_lost_final_ack_are_recovered(tmp_path, flavour) -> None:
    summary, service = mission(tmp_path, flavour, faults=("reject-upload=1", "lose-final-ack=2"),
                               sensing="simulated")
    assert summary["state"] == "done", summary
    assert summary["upload_failures"] == 0
    ups = records(service, "upload")
    assert ups[0]["restarts"] >= 1  # the rejected first upload was started again
    assert any(u["verified_by_download"] for u in ups)  # a lost final ACK was checked by download


def test_gps_glitch_never_puts_a_waypoint_outside_the_area(tmp_path) -> None:
    # 25 m north for 8 simulated seconds, mid-mission (after the second image): reported positions and image poses
    # jump off the map.
    glitched = {"done": False}

    def glitch_mid_flight(service, sim, operator) -> None:
        if not glitched["done"] and service.state == "active" and service.record.measurements >= 2:
            sim.faults.gps_glitch(25.0, 0.0, 8.0)
            glitched["done"] = True

    summary, service = mission(tmp_path, "ardupilot", during=glitch_mid_flight, sensing="simulated")
    assert glitched["done"]
    assert summary["state"] == "done", summary
    for items in uploaded_missions(service):
        for item in items[1:]:
            if item.command == MAV_CMD_NAV_WAYPOINT:
                assert service.area.is_valid(service.area.position_of(item), tolerance_m=0.05)
    skipped = records(service, "capture_skipped")
    assert skipped and all(r["distance_m"] > 5.0 for r in skipped if "distance_m" in r)


def test_garbage_and_malformed_bytes_on_the_link_are_ignored(tmp_path) -> None:
    rng = np.random.default_rng(0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    good = bytes.fromhex("fd09000001010000000000000000000000020303")  # a HEARTBEAT frame with a bad CRC
    sent = {"n": 0}

    def during(service, sim, operator) -> None:
        conn = service.link._conn
        if conn is None or sent["n"] > 400:
            return
        port = conn.port.getsockname()[1]
        junk = [rng.bytes(int(rng.integers(1, 300))), good, good[:7], b"\xfd\xff" + rng.bytes(40),
                b"\xfe" + rng.bytes(10), os.urandom(2048)]
        for j in junk:
            sock.sendto(j, ("127.0.0.1", port))
        sent["n"] += len(junk)

    summary, service = mission(tmp_path, "px4", during=during, sensing="simulated")
    sock.close()
    assert summary["state"] == "done", summary
    assert service.link.bad_packets > 50
    assert summary["measurements"] >= 5 and summary["upload_failures"] == 0


class SlowGreedy:
    """Greedy, but 0.8 s (wall) per plan: slower than the queued legs at speed-up 10."""

    name = "slow_greedy"

    from planning.baselines.simple import GreedyPlanner as _Greedy

    Config = _Greedy.Config

    def __init__(self, problem, config) -> None:
        self._inner = self._Greedy(problem, config)

    def plan(self, state, rng):
        time.sleep(0.8)
        return self._inner.plan(state, rng)


def test_slow_planning_shows_up_as_hover_wait_and_the_budget_still_holds(tmp_path) -> None:
    from companion.sdnotify import Notifier
    from planning.planner import register_planner

    register_planner("slow_greedy", f"{__name__}:SlowGreedy")
    path = str(tmp_path / "notify")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    server.setblocking(False)
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    summary, service = mission(tmp_path, "px4", planner="slow_greedy", sensing="simulated", notifier=notifier,
                               overrides={"planner": {"isolation": "thread"}})
    assert summary["state"] == "done", summary
    assert summary["hover_wait_s"] > 2.0  # the vehicle waited for plans, and the summary says so
    assert sum(r["wait_s"] for r in records(service, "hover")) == pytest.approx(summary["hover_wait_s"], abs=1e-3)
    assert summary["mission_time_s"] <= summary["budget_s"] + 1.0
    assert min(summary["replan_ms_p50"], summary["replan_ms_p95"]) >= 800.0
    notes = []
    while True:
        try:
            notes.append(server.recv(512))
        except BlockingIOError:
            break
    server.close()
    assert any(n.startswith(b"READY=1") for n in notes) and notes.count(b"WATCHDOG=1") >= 3


def test_problem_gp_fit_refits_the_prior_onboard_and_the_log_rebuilds_the_live_map(tmp_path) -> None:
    from companion.missionlog import read_log
    from companion.replay import replay

    summary, service = mission(tmp_path, "ardupilot", sensing="simulated", budget_s=60.0,
                               overrides={"problem": {"gp": {"fit": {"after_images": 3, "every_images": 3}}}})
    assert summary["state"] == "done", summary
    refits = records(service, "prior_refit")
    assert refits and all(r["error"] is None for r in refits)
    assert refits[0]["images"] == 3 and refits[0]["previous"]["variance"] == service.config.problem.gp.variance
    # Each refit is followed by a checkpoint of the refitted map, and a replay of the log gives the live map.
    kinds = [r["kind"] for r in records(service)]
    first = kinds.index("prior_refit")
    assert "checkpoint" in kinds[first:first + 3]
    again = replay(read_log(service.log_dir))
    assert np.array_equal(again.final.mean, service.record.belief.mean)
    assert np.array_equal(again.final.cov, service.record.belief.cov)


@pytest.mark.slow  # ~12 s: a whole stand-in mission; CI runs it in its slow step
def test_images_after_a_run_of_lost_camera_events_are_still_fused(tmp_path) -> None:
    """Found by the suite-under-load record (a 20 %-loss mission made 1 image in 120 s): the hand-over came late,
    the first waypoints' images were ignored while passive and two CAMERA_FEEDBACKs were lost, so every later
    image lay beyond the association window, which started at the first waypoint not measured yet, and was
    skipped to the end. The window now starts no earlier than the waypoint before the one the vehicle flies to."""
    phase: dict[str, Any] = {"from": None, "released": None}

    def during(service, sim, operator) -> None:
        r = service.record
        if phase["from"] is None and service.state == "active" and r.measurements >= 1:
            sim.autopilot.silenced.add(180)  # CAMERA_FEEDBACK: the next images' events are lost
            phase["from"] = r.next_waypoint
        elif phase["from"] is not None and phase["released"] is None \
                and service.mission.flying_to() >= phase["from"] + 5:
            sim.autopilot.silenced.discard(180)
            phase["released"] = r.measurements

    summary, service = mission(tmp_path, "ardupilot", sensing="simulated", budget_s=90.0, during=during,
                               timeout_s=90.0)
    assert summary["state"] == "done", summary
    assert phase["released"] is not None, phase
    fused_after = summary["measurements"] - phase["released"]
    missed = {r["index"] for r in records(service, "waypoint_missed") if "reason" not in r}
    assert len(missed) >= 5, missed  # the waypoints passed while the events were lost
    assert fused_after >= 3, (fused_after, summary["skipped_captures"])


@pytest.mark.slow  # ~15 s each: a whole stand-in mission with a link loss; CI runs it in its slow step
@pytest.mark.parametrize("hold_s", [200.0, 5.0])
def test_a_hover_wait_inside_a_leg_is_not_learnt_as_flight_time(tmp_path, hold_s: float) -> None:
    """Seen on the real ArduCopter (4 s TCP cut at 10×): the vehicle held at its last queued waypoint for 43 s
    of its time until the first upload after the reconnect, and that leg was timed from image to image, 52.7 s
    for 5 m. The leg correction learnt +48 s, the planner costed every leg at ~29 s and the mission ended with
    58 of its 150 s left. Here the stand-in's link is dropped for 40 simulated seconds (4 wall seconds at 10×,
    longer than the 3 s heartbeat timeout) after the third image. With a long hold the vehicle waits at its last
    waypoint and the leg from there is timed without the wait; with a 5 s hold it begins its RTL item (in AUTO)
    and the companion, with ``mission.resume_after_end_action`` on, sends it back (DO_SET_MISSION_CURRENT): that
    leg did not start at the waypoint before it and is not timed at all. (By default the mission ends there:
    the next test.)"""
    dropped: dict[str, bool] = {"done": False}
    drop_mid_flight = _drop_link_after(3, 40.0, dropped)

    summary, service = mission(tmp_path, "ardupilot", budget_s=120.0, during=drop_mid_flight, timeout_s=120.0,
                               overrides={"mission": {"hold_s": hold_s, "resume_after_end_action": True}})
    assert dropped["done"]
    assert summary["state"] == "done", summary
    legs = records(service, "leg")
    untimed = records(service, "leg_not_timed")
    described = [(leg["index"], leg["flown_s"], leg["model_s"], leg["hover_s"]) for leg in legs]
    if hold_s > 40.0:
        assert untimed == []
        assert [leg for leg in legs if leg["hover_s"] > 10.0], described  # the wait fell inside a leg
    else:
        assert len(untimed) == 1 and untimed[0]["index"] not in [leg["index"] for leg in legs], untimed
        jumps = [u["set_current"] for u in records(service, "upload") if u["set_current"] is not None]
        assert jumps, "no jump back from the end action"
    assert summary["hover_wait_s"] >= sum(leg["hover_s"] for leg in legs) - 1e-3  # (rounded to ms)
    # Every leg timed as flight alone: within a few seconds of the vehicle's profile (the stand-in flies it).
    assert all(abs(leg["flown_s"] - leg["model_s"]) < 5.0 for leg in legs), described
    # So the planner went on costing legs as they fly, and the mission used its budget.
    assert summary["mission_time_s"] >= 0.8 * summary["budget_s"], summary


@pytest.mark.slow  # ~15 s: a whole stand-in mission with a link loss; CI runs it in its slow step
def test_a_vehicle_that_began_its_rtl_item_during_a_link_loss_is_not_sent_back_out(tmp_path) -> None:
    """The same 40 s outage with a 5 s hold and the default ``mission.resume_after_end_action: false``: the
    vehicle begins its RTL item (ArduPilot: in AUTO) while the link is down. At the reconnect the mission is over
    and the vehicle is left to fly home: no upload, no DO_SET_MISSION_CURRENT, no mode command after the loss,
    and the companion, done, waits for the landing before the next mission."""
    from companion.ending import FLYING_ITS_END_ITEM
    from companion.mav import MAV_CMD_DO_SET_MISSION_CURRENT, MAV_CMD_DO_SET_MODE

    dropped: dict[str, bool] = {"done": False}
    drop_mid_flight = _drop_link_after(3, 40.0, dropped)

    summary, service = mission(tmp_path, "ardupilot", budget_s=120.0, during=drop_mid_flight, timeout_s=120.0,
                               overrides={"mission": {"hold_s": 5.0}})
    assert dropped["done"]
    assert summary["state"] == "done", summary
    log = records(service)
    lost = next(i for i, r in enumerate(log) if r["kind"] == "state" and r["state"] == "connecting"
                and r["previous"] == "active")
    after = log[lost + 1:]
    states = [(r["previous"], r["state"]) for r in after if r["kind"] == "state"]
    assert states[:3] == [("connecting", "syncing"), ("syncing", "ending"), ("ending", "done")], states
    ending = next(r for r in after if r["kind"] == "state" and r["state"] == "ending")
    assert ending["reason"] == "the vehicle began the end action by itself while the link was lost", ending
    assert records(service, "end")[-1]["reason"] == FLYING_ITS_END_ITEM
    steering = (MAV_CMD_DO_SET_MODE, MAV_CMD_DO_SET_MISSION_CURRENT)
    sent = [r for r in after if r["kind"] in ("upload", "plan") or r["kind"] == "command" and r["command"] in steering]
    assert not sent, sent
    assert summary["mission_time_s"] < summary["budget_s"], summary  # budget was left: not why it ended
    check_complete_log(service, summary)
