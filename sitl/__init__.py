"""A simulated multicopter that speaks MAVLink like ArduPilot and PX4 (the SITL stand-in).

Quick start (in-process, a background thread)::

    from sitl import Sitl, SitlConfig
    with Sitl(SitlConfig(flavour="px4", speedup=10, frames_dir="frames")) as sim:
        connect_to(sim.endpoint)          # e.g. "udpout:127.0.0.1:40123" for pymavlink
        sim.faults.set_packet_loss(20)    # every fault is a Python call too

See ``docs/sitl.md`` for the behaviour, the frames format and the faults.
"""

import os

# MAVLink 2 before pymavlink is imported anywhere, or mission_type and other extension fields are dropped.
os.environ["MAVLINK20"] = "1"

from sitl.faults import FaultConfig, Faults, GpsGlitch  # noqa: E402
from sitl.sim import Sitl, SitlConfig  # noqa: E402
from sitl.telemetry import VehicleState  # noqa: E402

__all__ = ["FaultConfig", "Faults", "GpsGlitch", "Sitl", "SitlConfig", "VehicleState"]
