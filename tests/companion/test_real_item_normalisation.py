"""Mission identity across a real autopilot's round trip.

The fixtures in tests/fixtures/real_missions/ were recorded against the real firmware in ../shared (how: the
``how`` key of each file): the companion's mission as uploaded, and as the vehicle returned it to
MISSION_REQUEST_INT and to the legacy MISSION_REQUEST. Each normalisation the firmware applies has its own test
here, on the real items, and a test that a real change is still seen through the tolerance.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from companion.geo import MissionItem
from companion.link import mavlink
from companion.mission import _item_from_msg
from companion.missionplan import CompanionMission
from companion.profiles import ARDUPILOT, PX4

FIXTURES = Path(__file__).parent.parent / "fixtures" / "real_missions"
ARDU = json.loads((FIXTURES / "arducopter-4.8.0-dev.json").read_text())
PX4_FIX = json.loads((FIXTURES / "px4-main-2025-02.json").read_text())

WAYPOINT, LOITER_TIME, TAKEOFF, DIGICAM, RTL = 16, 19, 22, 203, 20


def _int_items(rows: list[dict[str, Any]]) -> list[MissionItem]:
    fields = ("command", "frame", "param1", "param2", "param3", "param4", "x", "y", "z", "autocontinue")
    return [MissionItem(**{k: r[k] for k in fields}) for r in rows]


def _legacy_items(rows: list[dict[str, Any]]) -> list[MissionItem]:
    """Through the companion's own parser, from real pymavlink MISSION_ITEM messages."""
    out = []
    for seq, r in enumerate(rows):
        msg = mavlink.MAVLink_mission_item_message(1, 1, seq, r["frame"], r["command"], r["current"],
                                                   r["autocontinue"], r["param1"], r["param2"], r["param3"],
                                                   r["param4"], r["x"], r["y"], r["z"], 0)
        out.append(_item_from_msg(msg))
    return out


def _pairs(fixture: dict[str, Any], key: str, skip: int) -> list[tuple[MissionItem, MissionItem]]:
    sent = _int_items(fixture["uploaded"])
    got = _int_items(fixture[key]) if key == "downloaded_int" else _legacy_items(fixture[key])
    assert len(sent) == len(got)
    return list(zip(sent[skip:], got[skip:], strict=True))


@pytest.mark.parametrize(("fixture", "skip"), [(ARDU, 1), (PX4_FIX, 0)], ids=["arducopter", "px4"])
@pytest.mark.parametrize("key", ["downloaded_int", "downloaded_legacy"])
def test_every_real_item_is_recognised_after_the_round_trip(fixture: dict[str, Any], skip: int, key: str) -> None:
    for sent, got in _pairs(fixture, key, skip):
        assert sent.same_as(got) and got.same_as(sent), (sent, got)


def test_arducopter_returns_relative_alt_int_items_in_frame_3() -> None:
    pairs = [(a, b) for a, b in _pairs(ARDU, "downloaded_int", 1) if a.command in (WAYPOINT, TAKEOFF)]
    assert pairs and all(a.frame == 6 and b.frame == 3 for a, b in pairs)
    assert all(a.same_as(b) for a, b in pairs)
    # A different altitude reference is a different item: AMSL (frame 0) is not "above home".
    a, b = pairs[0]
    assert not a.same_as(dataclasses.replace(b, frame=0))


def test_arducopter_returns_mission_frame_do_items_in_frame_0() -> None:
    pairs = [(a, b) for a, b in _pairs(ARDU, "downloaded_int", 1) if a.command in (DIGICAM, RTL)]
    assert pairs and all(a.frame == 2 and b.frame == 0 for a, b in pairs)
    assert all(a.same_as(b) for a, b in pairs)
    cam = next(b for a, b in pairs if a.command == DIGICAM)
    assert not cam.same_as(dataclasses.replace(cam, x=0))  # shoot = 0 does not fire the camera


def test_arducopter_turns_loiter_time_param3_0_into_1_and_the_hold_still_counts() -> None:
    (sent, got), = [(a, b) for a, b in _pairs(ARDU, "downloaded_int", 1) if a.command == LOITER_TIME]
    assert (sent.param3, got.param3) == (0.0, 1.0)
    assert sent.same_as(got)
    assert not sent.same_as(dataclasses.replace(got, param1=5.0))  # a shorter hold is a change


def test_arducopter_does_not_keep_the_acceptance_radius() -> None:
    # ArduCopter returns NAV_WAYPOINT param2 as 0 whatever was sent (seen with 0.5 and 1.0 m on the real
    # firmware): before this rule a companion run with an acceptance radius refused the hand-over of its own
    # mission. PX4 keeps it, and there a different radius is a different item.
    wp = next(a for a, _ in _pairs(ARDU, "downloaded_int", 1) if a.command == WAYPOINT)
    sent, back = dataclasses.replace(wp, param2=1.0), dataclasses.replace(wp, param2=0.0)
    assert sent.same_as(back) and back.same_as(sent)
    assert not dataclasses.replace(wp, param2=2.0).same_as(sent)


def test_arducopter_item_0_is_its_home_and_the_mission_is_still_the_companions() -> None:
    home = _int_items(ARDU["downloaded_int"])[0]
    assert home.frame == 0 and home.z == pytest.approx(584.09, abs=0.01)
    assert not _int_items(ARDU["uploaded"])[0].same_as(home)
    _assert_accepts(ARDU, ARDUPILOT)


def test_px4_legacy_download_has_float32_positions_within_their_resolution() -> None:
    pairs = [(a, b) for a, b in _pairs(PX4_FIX, "downloaded_legacy", 0) if a.positional]
    assert pairs and all(b.frame == 3 and b.float_position for _, b in pairs)
    assert any((a.x, a.y) != (b.x, b.y) for a, b in pairs)  # float32 did round them
    assert all(a.same_as(b) for a, b in pairs)
    # ... but a real move, 2 m north (≈ 180 degE7), is seen through that tolerance.
    a, b = pairs[1]
    assert not a.same_as(dataclasses.replace(b, x=b.x + 180))
    # and an exact (MISSION_ITEM_INT) comparison has no tolerance at all
    assert not a.same_as(dataclasses.replace(a, x=a.x + 2))


def test_px4_zeroes_takeoff_params_1_to_3_and_waypoint_param3() -> None:
    takeoff = _int_items(PX4_FIX["uploaded"])[0]
    assert takeoff.command == TAKEOFF
    assert dataclasses.replace(takeoff, param1=15.0, param2=1.0, param3=2.0).same_as(takeoff)
    assert not dataclasses.replace(takeoff, param4=90.0).same_as(takeoff)  # yaw matters
    wp = _int_items(PX4_FIX["uploaded"])[1]
    assert dataclasses.replace(wp, param3=3.0).same_as(wp)
    assert not dataclasses.replace(wp, param1=2.0).same_as(wp)  # a hold at the waypoint matters
    assert not dataclasses.replace(wp, z=wp.z + 1.0).same_as(wp)


def test_px4_mission_is_recognised_from_both_downloads() -> None:
    _assert_accepts(PX4_FIX, PX4)


def _assert_accepts(fixture: dict[str, Any], profile: Any) -> None:
    from companion.geo import MissionArea
    from mapping import GeoFrame, Grid

    home = fixture["home"]
    area = MissionArea.with_geofence(Grid(15, 15, 2.5), GeoFrame(home[0] - 0.0001, home[1] - 0.0001), 5.0, 30.0,
                                     [])
    mine = CompanionMission(((5.0, 5.0, 8.0), (10.0, 12.0, 14.0), (20.0, 7.5, 8.0)), "RTL", (11.0, 11.0, 14.0),
                            10.0)
    assert [it.as_dict() for it in mine.items(area, profile)] == fixture["uploaded"]
    for got in (_int_items(fixture["downloaded_int"]), _legacy_items(fixture["downloaded_legacy"])):
        assert mine.accepts(got, area, profile)
        assert mine.matches(got, area, profile)
        moved = CompanionMission(((5.0, 5.0, 8.0), (10.0, 15.0, 14.0), (20.0, 7.5, 8.0)), "RTL",
                                 (11.0, 11.0, 14.0), 10.0)
        assert not moved.accepts(got, area, profile)
