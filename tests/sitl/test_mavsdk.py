"""An independent client: MAVSDK (native 4.x, in-process) flies a mission against the SITL in both flavours."""

from __future__ import annotations

import math
import time

import pytest

from sitl import Sitl, SitlConfig
from tests.sitl.client import survey

mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK (the 'test' extra) is not installed")
from mavsdk.plugins.action import Action, ActionError  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem, MissionRaw  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402

POINTS = [(5.0, 5.0, 8.0), (10.0, 5.0, 8.0)]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_uploads_downloads_and_flies_a_mission(flavour: str) -> None:
    sim = Sitl(SitlConfig(flavour=flavour, speedup=20, gps_fix_delay_s=0.5))
    port = sim.start().rsplit(":", 1)[1]
    drone = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        assert drone.add_any_connection(f"udpout://127.0.0.1:{port}") == mavsdk.ConnectionResult.SUCCESS
        system = drone.first_autopilot(5.0)
        assert system is not None and system.is_connected()
        telemetry = Telemetry(system)
        telemetry.set_rate_position(5.0)  # ArduPilot streams nothing until asked
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not math.isfinite(telemetry.position().latitude_deg):
            time.sleep(0.05)
        position = telemetry.position()
        assert position.latitude_deg == pytest.approx(sim.config.home[0], abs=1e-6)
        assert position.longitude_deg == pytest.approx(sim.config.home[1], abs=1e-6)

        items = survey(flavour, sim.config.home, POINTS)
        raw = [MissionItem(seq=i, frame=it.frame, command=it.command, current=int(i == 0), autocontinue=1,
                           param1=it.params[0], x=it.x, y=it.y, z=it.z) for i, it in enumerate(items)]
        mission = MissionRaw(system)
        mission.upload_mission(raw)
        downloaded = mission.download_mission()
        assert len(downloaded) == len(items)
        first = 1 if flavour == "ardupilot" else 0  # ArduPilot returns home at 0
        assert [(d.command, d.x, d.y) for d in downloaded[first:]] == [(it.command, it.x, it.y)
                                                                       for it in items[first:]]

        action = Action(system)
        for _ in range(20):
            try:
                action.arm()
                break
            except ActionError:
                time.sleep(0.2)
        assert sim.state().armed
        mission.start_mission()
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not mission.is_mission_finished():
            time.sleep(0.1)
        assert mission.is_mission_finished()
        progress = mission.mission_progress()
        assert progress.total == len(items)
        assert len(sim.captures) == len(POINTS)
    finally:
        drone.destroy()
        sim.stop()
