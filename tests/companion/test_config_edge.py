"""Config checks at the edge: connection strings, the frames directory, keys that do not apply to the source."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import yaml

from companion.config import CONNECTION_FORMS, LinkConfig, config_from_mapping, config_warnings
from planning.config import ConfigError

AREA = {"origin_lat_deg": 47.39, "origin_lon_deg": 8.54}


@pytest.mark.parametrize("connection", [
    "/dev/ttyAMA0:921600", "/dev/ttyUSB0,57600", "/dev/serial/by-id/usb-Hex_ProfiCNC_CubeOrange-if00:115200",
    "udpin:0.0.0.0:14550", "udpout:192.168.1.10:14550", "udp:127.0.0.1:1", "tcp:localhost:5760",
    "tcpin:0.0.0.0:65535",
])
def test_accepted_connection_strings(connection: str) -> None:
    assert LinkConfig(connection=connection).connection == connection


@pytest.mark.parametrize(("connection", "problem"), [
    ("foo", "is not a connection string"),
    ("", "is not a connection string"),
    ("ttyAMA0:921600", "is not a connection string"),  # a serial device is an absolute path
    ("/dev/ttyAMA0", "is not a connection string"),  # no baud rate
    ("udp:14550", "is not a connection string"),  # no host
    ("udpin:0.0.0.0:0", "has port 0, which must be 1-65535"),
    ("tcp:127.0.0.1:65536", "has port 65536, which must be 1-65535"),
    ("udpbcast:0.0.0.0:14550", "is not a connection string"),
    ("/dev/ttyAMA0:0", "has baud rate 0"),
])
def test_rejected_connection_strings_name_the_value_and_the_forms(connection: str, problem: str) -> None:
    with pytest.raises(ConfigError) as err:
        config_from_mapping({"area": AREA, "link": {"connection": connection}}, build_planner=False)
    message = str(err.value)
    assert message == (f"config: link.connection {problem}, got {connection!r}; accepted: "
                       + ", ".join(CONNECTION_FORMS))
    assert "\n" not in message


def test_frames_dir_must_be_an_existing_readable_directory(tmp_path) -> None:
    frames = tmp_path / "frames"
    mapping = {"area": AREA, "sensing": {"source": "frames", "frames_dir": str(frames)}}
    with pytest.raises(ConfigError, match=r"^config: sensing.frames_dir names the frames directory .*which does "
                                          r"not exist; accepted: an existing, readable directory$"):
        config_from_mapping(mapping, build_planner=False)
    frames.write_text("not a directory")
    with pytest.raises(ConfigError, match="which is not a directory"):
        config_from_mapping(mapping, build_planner=False)
    frames.unlink()
    frames.mkdir()
    assert config_from_mapping(mapping, build_planner=False).sensing.frames_dir == str(frames)
    # check_files=False (the dry run's own checks aside) does not look at the disk
    missing = {"area": AREA, "sensing": {"source": "frames", "frames_dir": str(tmp_path / "gone")}}
    assert config_from_mapping(missing, check_files=False, build_planner=False).sensing.source == "frames"


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any directory")
def test_unreadable_frames_dir_is_rejected(tmp_path) -> None:
    frames = tmp_path / "frames"
    frames.mkdir()
    frames.chmod(0)
    try:
        with pytest.raises(ConfigError, match="which cannot be read; accepted: an existing, readable directory"):
            config_from_mapping({"area": AREA, "sensing": {"source": "frames", "frames_dir": str(frames)}},
                                build_planner=False)
    finally:
        frames.chmod(0o700)


def test_keys_of_the_other_source_are_warned_about_not_rejected(tmp_path) -> None:
    simulated = config_from_mapping({"area": AREA, "sensing": {"source": "simulated", "frames_dir": str(tmp_path),
                                                               "frame_timeout_s": 2.0}}, build_planner=False)
    assert simulated.sensing.unused_keys() == ["frames_dir"]  # (frame_timeout_s also times late images)
    assert config_warnings(simulated)[0] == (f"config: warning: sensing.frames_dir = {str(tmp_path)!r} has no effect "
                                             f"with sensing.source 'simulated' (it applies to 'frames'); ignored")
    frames = config_from_mapping({"area": AREA, "sensing": {"source": "frames", "frames_dir": str(tmp_path),
                                                            "field_seed": 7, "field": "x.npy"}}, build_planner=False)
    assert frames.sensing.unused_keys() == ["field", "field_seed"]  # (the missing raster is not even opened)
    # keys left at their defaults, or set for the source in use, say nothing
    plain = config_from_mapping({"area": AREA, "sensing": {"source": "simulated", "field_seed": 3}},
                                build_planner=False)
    assert config_warnings(plain) == []


def test_a_hold_shorter_than_the_heartbeat_timeout_is_warned_about() -> None:
    """With ``resume_after_end_action`` off, the vehicle's own end action ends the mission: a hold shorter than
    the time the companion takes to count the link lost cannot ride out an outage."""
    short = config_from_mapping({"area": AREA, "mission": {"hold_s": 0.0}}, build_planner=False)
    assert config_warnings(short) == [
        "config: warning: mission.hold_s = 0 is shorter than link.heartbeat_timeout_s (3 s): a link outage, or one "
        "late upload, lets the vehicle begin its end action, and that ends the mission "
        "(mission.resume_after_end_action is off); a hold of 10 s or more rides them out"]
    resumed = config_from_mapping({"area": AREA, "mission": {"hold_s": 0.0, "resume_after_end_action": True}},
                                  build_planner=False)
    assert config_warnings(resumed) == []
    assert config_warnings(config_from_mapping({"area": AREA}, build_planner=False)) == []  # the 10 s default


def test_check_config_prints_the_warnings_and_accepts_the_file(tmp_path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"area": AREA, "planner": {"name": "greedy"},
                                    "sensing": {"source": "frames", "frames_dir": str(tmp_path), "field_seed": 7}}))
    result = subprocess.run([sys.executable, "-m", "companion.cli", "check-config", str(path)], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stderr.splitlines() == ["config: warning: sensing.field_seed = 7 has no effect with sensing.source "
                                          "'frames' (it applies to 'simulated'); ignored"]
