"""The vehicles of the conformance suite: the built-in SITL stand-in (both flavours) and, when their start
scripts are named, the real ArduCopter SITL and PX4 SITL.

``ARDUPILOT_SITL`` and ``PX4_SITL`` name start scripts like ``../shared/ardupilot/start-sitl`` and
``../shared/px4/start-sitl`` (.ci/run sets them when those exist); without one, its vehicle's tests skip with a
one-line reason. ``REAL_SITL_INSTANCE`` picks the real SITLs' instance number (default 0), so that a second
checkout can run the suite beside the first. Every test here is marked ``real_autopilot`` and runs with
``pytest -m real_autopilot``.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from companion.commands.dryrun import vehicle_home

SPEEDUP = {"builtin-ardupilot": 10.0, "builtin-px4": 10.0, "ardupilot": 10.0, "px4": 4.0}
"""ArduCopter runs at 10× here; PX4 at 4× (one instance at 10× takes a whole core and its timing drifts)."""
VEHICLES = tuple(SPEEDUP)


@dataclass
class Vehicle:
    name: str
    flavour: str
    connection: str
    operator: str
    speedup: float
    home: tuple[float, float]


def _builtin(flavour: str, tmp_path: Path,
             endpoint: str = "udpin:127.0.0.1:0") -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "sitl", "--flavour", flavour, "--endpoint",
                             endpoint, "--speedup", f"{SPEEDUP['builtin-' + flavour]:g}", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    found = re.search(r"SITL READY (\S+)", line)
    if found is None:
        proc.kill()
        raise RuntimeError(f"companion sitl did not start: {line!r}")
    return proc, found.group(1)


@pytest.fixture(params=VEHICLES)
def vehicle(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Vehicle]:
    name: str = request.param
    if name.startswith("builtin-"):
        flavour = name.removeprefix("builtin-")
        tcp = flavour == "ardupilot" and request.node.get_closest_marker("builtin_tcp") is not None
        proc, endpoint = _builtin(flavour, tmp_path, "tcpin:127.0.0.1:0" if tcp else "udpin:127.0.0.1:0")
        try:
            # The stand-in's server answers every peer (UDP) or client (TCP): the operator shares its endpoint.
            yield Vehicle(name, flavour, endpoint, endpoint, SPEEDUP[name], vehicle_home(endpoint, 30.0))
        finally:
            proc.terminate()
            proc.wait(10)
        return
    variable = "ARDUPILOT_SITL" if name == "ardupilot" else "PX4_SITL"
    script = os.environ.get(variable)
    if not script:
        pytest.skip(f"{variable} is not set: no real {name} SITL to fly against (set it to its start-sitl script)")
    if not Path(script).is_file():
        pytest.skip(f"{variable}={script} is not a file")
    from sitl.real import start

    instance = int(os.environ.get("REAL_SITL_INSTANCE", "0"))
    real = start(name, script, instance, tmp_path / "autopilot", SPEEDUP[name])
    try:
        time.sleep(1.0)
        yield Vehicle(name, name, real.connection, real.operator, SPEEDUP[name], vehicle_home(real.connection, 90.0))
    finally:
        real.stop()
