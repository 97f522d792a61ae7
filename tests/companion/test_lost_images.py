"""Images whose camera events are never heard: fused from their geotagged frames, or counted as lost.

Against the real PX4 a 4 s link silence lost one CAMERA_IMAGE_CAPTURED per run, and PX4 answers a re-request by
index DENIED (docs/real-autopilot.md, "link loss on UDP"); a camera driver that writes geotagged frames keeps the
image. Here the stand-in's camera messages are silenced for a few waypoints while its camera goes on writing
frames (the ``frames`` source), or the source is the simulated field (no frames: the images are lost).
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from tests.companion.sitl_helpers import check_complete_log, mission, records

CAMERA_MESSAGES = {"px4": (112, 263), "ardupilot": (180,)}
"""CAMERA_TRIGGER and CAMERA_IMAGE_CAPTURED (PX4); CAMERA_FEEDBACK (ArduPilot)."""


def _silence_a_few_images(flavour: str, phase: dict[str, Any]) -> Any:
    def during(service: Any, sim: Any, operator: Any) -> None:
        r = service.record
        if phase["from"] is None and service.state == "active" and r.measurements >= 2:
            sim.autopilot.silenced.update(CAMERA_MESSAGES[flavour])
            phase["from"] = service.mission.flying_to()
        elif phase["from"] is not None and phase["released"] is None \
                and service.mission.flying_to() >= phase["from"] + 3:
            sim.autopilot.silenced.difference_update(CAMERA_MESSAGES[flavour])
            phase["released"] = service.mission.flying_to()

    return during


def _fly(tmp_path: Any, flavour: str, sensing: str) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    phase: dict[str, Any] = {"from": None, "released": None}
    summary, service = mission(tmp_path, flavour, sensing=sensing, budget_s=60.0,
                               during=_silence_a_few_images(flavour, phase), timeout_s=90.0)
    assert summary["state"] == "done", summary
    assert phase["released"] is not None, phase
    return summary, service, phase


def test_images_whose_camera_events_were_lost_are_fused_from_their_geotagged_frames(tmp_path) -> None:
    summary, service, phase = _fly(tmp_path, "px4", "frames")
    measured = records(service, "measurement")
    recovered = [m for m in measured if m.get("recovered")]
    assert len(recovered) >= 2, (phase, [(m["index"], m["image_index"]) for m in measured])
    assert summary["recovered_images"] == len(recovered)
    assert summary["lost_images"] == 0 and not records(service, "image_lost")
    # Every image the stand-in's camera took up to the last one fused is in the map: no gap in the indices.
    indices = sorted(m["image_index"] for m in measured)
    assert indices == list(range(indices[0], indices[-1] + 1)), indices
    # Each recovered image belongs to the waypoint it was taken at (its frame's own pose), and those waypoints
    # are not missed.
    waypoints = service.record.waypoints
    missed = {r["index"] for r in records(service, "waypoint_missed")}
    limit = service.config.mission.max_pose_error_m
    for m in recovered:
        assert m["index"] not in missed
        assert math.dist(m["pose_m"], waypoints[m["index"]]) <= limit, (m["pose_m"], waypoints[m["index"]])
    # The operator is told, in a STATUSTEXT that fits its 50 characters.
    from pymavlink import mavutil

    tlog = mavutil.mavlink_connection(str(service.log_dir / "traffic.tlog"))
    texts = []
    while (t := tlog.recv_match(type="STATUSTEXT")) is not None:
        if t.get_srcComponent() == 191 and "recovered from its frame" in t.text:
            texts.append(t.text)
    assert texts == [f"IPP: image {m['image_index']} recovered from its frame (wp {m['index']})" for m in recovered]
    # Fused in image order, each once, and the log rebuilds the live map bit for bit.
    assert [m["image_index"] for m in measured] == indices
    assert [m["index"] for m in measured] == sorted({m["index"] for m in measured})
    check_complete_log(service, summary)


@pytest.mark.slow  # ~8 s: a whole stand-in mission; CI runs it in its slow step
def test_without_frames_the_images_of_lost_camera_events_are_counted_as_lost(tmp_path) -> None:
    summary, service, phase = _fly(tmp_path, "ardupilot", "simulated")
    lost = records(service, "image_lost")
    assert len(lost) >= 2, phase
    assert summary["lost_images"] == len(lost) and summary["recovered_images"] == 0
    heard = {m["image_index"] for m in records(service, "measurement")}
    assert not heard & {r["image_index"] for r in lost}
    # The waypoints passed meanwhile are missed, as before.
    assert len({r["index"] for r in records(service, "waypoint_missed")}) >= len(lost)
