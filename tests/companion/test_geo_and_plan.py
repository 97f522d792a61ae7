"""Mission area geometry, mission item layout per autopilot, and what a replan uploads."""

import dataclasses
import math

import pytest

from companion.geo import MissionArea, end_item
from companion.mav import (
    MAV_CMD_DO_DIGICAM_CONTROL,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    MAV_FRAME_MISSION,
)
from companion.missionplan import CompanionMission, plan_upload
from companion.profiles import ARDUPILOT, PX4, profile_for
from mapping import GeoFrame, Grid

AREA = MissionArea(Grid(15, 15, 2.5), GeoFrame(47.3977, 8.5456, 30.0), 5.0, 30.0)


def test_waypoint_items_round_trip_to_centimetres() -> None:
    for p in [(0.0, 0.0, 8.0), (37.5, 37.5, 14.0), (12.3, 30.1, 9.5)]:
        item = AREA.waypoint_item(p)
        assert item.command == MAV_CMD_NAV_WAYPOINT and item.frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        q = AREA.position_of(item)
        assert math.dist(p[:2], q[:2]) < 0.02 and q[2] == pytest.approx(p[2])


def test_clip_keeps_waypoints_in_the_map_altitudes_and_fence() -> None:
    fenced = MissionArea.with_geofence(AREA.grid, AREA.frame, 5.0, 30.0,
                                       [AREA.frame.to_geodetic(x, y) for x, y in [(0, 0), (20, 0), (0, 20)]])
    for p in [(-10.0, 50.0, 100.0), (30.0, 30.0, 1.0), (float("nan"), 5.0, 8.0), (19.0, 19.0, 8.0)]:
        for area in (AREA, fenced):
            q = area.clip(p)
            assert area.is_valid(q), (p, q)
    assert fenced.is_valid((2.0, 2.0, 8.0)) and not fenced.is_valid((15.0, 15.0, 8.0))
    assert not AREA.is_valid((10.0, 10.0, 31.0)) and not AREA.is_valid((38.0, 1.0, 10.0))


@pytest.mark.parametrize("profile", [ARDUPILOT, PX4])
def test_layout_puts_a_camera_item_after_every_waypoint_and_ends_with_the_end_action(profile) -> None:
    m = CompanionMission(((2.0, 2.0, 14.0), (6.0, 4.0, 8.0)), "RTL", takeoff_m=(1.0, 1.0, 14.0))
    items = m.items(AREA, profile)
    commands = [i.command for i in items]
    body = [MAV_CMD_NAV_TAKEOFF, MAV_CMD_NAV_WAYPOINT, MAV_CMD_DO_DIGICAM_CONTROL, MAV_CMD_NAV_WAYPOINT,
            MAV_CMD_DO_DIGICAM_CONTROL, MAV_CMD_NAV_RETURN_TO_LAUNCH]
    assert commands == ([MAV_CMD_NAV_WAYPOINT] if profile is ARDUPILOT else []) + body
    cam = items[m.seq_of_waypoint(1, profile) + 1]
    assert cam.frame == MAV_FRAME_MISSION and cam.x == 1  # param5 (shoot) travels in x
    assert m.end_seq(profile) == len(items) - 1
    assert m.waypoint_of_seq(m.seq_of_waypoint(1, profile) + 1, profile) == 1
    assert m.waypoint_of_seq(m.end_seq(profile), profile) is None
    assert m.matches(items, AREA, profile)


def test_end_items() -> None:
    assert end_item("LAND", AREA, (3.0, 3.0, 8.0)).command == 21
    assert end_item("LOITER", AREA, (3.0, 3.0, 8.0)).z == 8.0
    with pytest.raises(ValueError, match="end action"):
        end_item("HOVER", AREA, (3.0, 3.0, 8.0))


def _apply(old: list, up) -> list:
    """What an ArduPilot-like vehicle holds after the steps (partial writes may append one item each)."""
    live = list(old)
    for step in up.steps:
        if step.partial is None:
            live = list(step.items)
            continue
        lo, hi = step.partial
        assert 0 <= lo <= hi <= len(live), "ArduPilot accepts end_index ≤ count only"
        for seq in range(lo, hi + 1):
            if seq < len(live):
                live[seq] = step.items[seq]
            else:
                live.append(step.items[seq])
        assert live[-1].command == step.items[-1].command  # the live mission keeps ending with the end action
    return live


ARDUPILOT_ITEM_BY_ITEM = dataclasses.replace(ARDUPILOT, burst_upload=False)


@pytest.mark.parametrize("hold_s", [0.0, 10.0])
def test_replan_without_bursts_writes_only_the_changed_tail(hold_s) -> None:
    profile = ARDUPILOT_ITEM_BY_ITEM
    old = CompanionMission(((2.0, 2.0, 14.0), (6.0, 4.0, 8.0)), hold_s=hold_s)
    new = old.extended(((9.0, 9.0, 8.0),))
    o, n = old.items(AREA, profile), new.items(AREA, profile)
    up = plan_upload(profile, o, n, vehicle_current=old.seq_of_waypoint(1, profile))
    assert up is not None and up.set_current is None
    assert all(step.partial is not None for step in up.steps)
    assert up.first_changed == old.tail_seq(ARDUPILOT)
    assert [i.command for i in _apply(o, up)] == [i.command for i in n]
    assert all(a.same_as(b) for a, b in zip(_apply(o, up)[1:], n[1:], strict=True))
    assert up.items_sent == 2 + (3 if hold_s else 2)  # two appends, then waypoint + camera (+ hold)
    late = plan_upload(profile, o, n, vehicle_current=old.tail_seq(profile))
    assert late is not None and late.set_current == new.seq_of_waypoint(2, profile)
    assert plan_upload(profile, n, n, vehicle_current=3) is None
    unknown = plan_upload(profile, None, n, vehicle_current=None)
    assert unknown is not None and [s.partial for s in unknown.steps] == [None]
    # Same length, one waypoint moved: a single partial write of just that item.
    moved = CompanionMission(((2.0, 2.0, 14.0), (7.0, 4.0, 8.0)), hold_s=hold_s)
    part = plan_upload(profile, o, moved.items(AREA, profile), vehicle_current=1)
    assert part is not None and [s.partial for s in part.steps] == [(3, 5 if hold_s else 3)]  # the hold moves too


@pytest.mark.parametrize("hold_s", [0.0, 10.0])
def test_replan_on_ardupilot_is_one_transfer(hold_s) -> None:
    """ArduCopter restarts its current waypoint once per write it sees in AUTO: one burst transfer per upload."""
    old = CompanionMission(((2.0, 2.0, 14.0), (6.0, 4.0, 8.0)), hold_s=hold_s, speed_m_s=2.0)
    new = old.extended(((9.0, 9.0, 8.0),))
    o, n = old.items(AREA, ARDUPILOT), new.items(AREA, ARDUPILOT)
    up = plan_upload(ARDUPILOT, o, n, vehicle_current=old.seq_of_waypoint(1, ARDUPILOT))
    assert up is not None and [s.partial for s in up.steps] == [None] and up.set_current is None
    assert up.first_changed == old.tail_seq(ARDUPILOT)
    moved = CompanionMission(((2.0, 2.0, 14.0), (7.0, 4.0, 8.0)), hold_s=hold_s, speed_m_s=2.0)
    part = plan_upload(ARDUPILOT, o, moved.items(AREA, ARDUPILOT), vehicle_current=1)
    wp1 = old.seq_of_waypoint(1, ARDUPILOT)
    assert part is not None and [s.partial for s in part.steps] == [(wp1, wp1 + 2 if hold_s else wp1)]


def test_replan_on_px4_is_atomic_with_the_current_flag() -> None:
    old = CompanionMission(((2.0, 2.0, 14.0),), hold_s=10.0)
    new = old.extended(((9.0, 9.0, 8.0),))
    o, n = old.items(AREA, PX4), new.items(AREA, PX4)
    up = plan_upload(PX4, o, n, vehicle_current=old.tail_seq(PX4))
    assert up is not None and [s.partial for s in up.steps] == [None]
    assert up.set_current == new.seq_of_waypoint(1, PX4)
    assert n[new.tail_seq(PX4)].command == 19 and n[new.tail_seq(PX4)].param1 == 10.0  # the hold
    assert plan_upload(PX4, o, n, vehicle_current=0).set_current is None


def test_profiles_decode_and_encode_modes() -> None:
    assert profile_for(3) is ARDUPILOT and profile_for(12) is PX4 and profile_for(8) is None
    assert ARDUPILOT.mode_name(3) == "AUTO" and ARDUPILOT.mode_params("RTL") == (1.0, 6.0, 0.0)
    auto_mission = (4 << 24) | (4 << 16)
    assert PX4.mode_name(auto_mission) == "AUTO" and PX4.custom_mode("AUTO") == auto_mission
    assert PX4.mode_name(3 << 16) == "POSCTL" and PX4.mode_params("LOITER") == (1.0, 4.0, 3.0)
    with pytest.raises(ValueError):
        ARDUPILOT.mode_params("OFFBOARD")


@pytest.mark.parametrize("profile", [ARDUPILOT, PX4])
def test_accepts_earlier_and_half_written_versions_of_the_mission(profile) -> None:
    old = CompanionMission(((2.0, 2.0, 14.0), (6.0, 4.0, 8.0)), hold_s=10.0)
    new = old.extended(((9.0, 9.0, 8.0),))
    o, n = old.items(AREA, profile), new.items(AREA, profile)
    assert new.accepts(n, AREA, profile) and new.accepts(o, AREA, profile)
    half = o + [o[-1]]  # between the steps of a partial upload: the end action appended twice
    assert new.accepts(half, AREA, profile)
    other = CompanionMission(((20.0, 20.0, 14.0),), hold_s=10.0).items(AREA, profile)
    assert not new.accepts(other, AREA, profile)
    # No end action at the end: a whole upload cut by a link loss on ArduPilot, which writes items as they come
    # (then the first items of the new mission and nothing after them); never so on PX4 (atomic uploads).
    for cut in (n[:-1], n[:len(o)], n[:3]):
        assert new.accepts(cut, AREA, profile) is (not profile.atomic_upload), cut
    assert not new.accepts([], AREA, profile)
    assert not new.accepts(n[:len(o)] + other[1:], AREA, profile)  # nor followed by other waypoints
