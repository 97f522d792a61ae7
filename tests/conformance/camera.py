"""A geotagging camera beside the companion: it writes a frame for every image the vehicle reports, whether or not
the companion hears the report.

In the field the camera has its own trigger line and position source, so an outage of the companion's MAVLink
link does not stop it writing geotagged frames. Here it reads the vehicle's camera messages from a link the test
does not cut (:class:`tests.conformance.relay.UdpRelay`'s ``tap`` sees PX4's CAMERA_IMAGE_CAPTURED even while the
relay keeps them from the companion; a :class:`tests.conformance.relay.TcpRelay` in front of ArduCopter's
operator port taps its CAMERA_FEEDBACK, which ArduCopter pushes on every channel) and renders the frame of a
known field at the reported pose with the built-in SITL's camera (:meth:`sitl.camera.Camera.render`), written as
the ``frames`` source reads it: ``IMG_<index>.npy`` and its metadata ``IMG_<index>.json`` (``image_index``,
``image``, ``lat_deg``, ``lon_deg``, ``alt_rel_m``, ``yaw_deg``, ``fov_deg``, and ``time_usec`` on the vehicle's
boot clock when known), each written then renamed.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mapping import CameraModel, GeoFrame, Grid, gaussian_random_field
from sitl.camera import Camera, write_frame


class GeotaggingCamera:
    """Frames of ``gaussian_random_field(grid, seed)`` into ``frames_dir``, one per reported image."""

    def __init__(self, frames_dir: Path, grid: Grid, frame: GeoFrame, seed: int) -> None:
        self.frames_dir = frames_dir
        self.frame = frame
        self.truth = gaussian_random_field(grid, np.random.default_rng(seed))
        self._camera = Camera(grid, frame, self.truth, CameraModel(), 64, 64, None, np.random.default_rng(seed + 1))
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._lock = threading.Lock()
        self._unix_minus_boot_us: int | None = None
        self.written: list[int] = []
        """Image indices written, in order."""

    @classmethod
    def for_area(cls, frames_dir: Path, area: dict[str, Any], seed: int) -> GeotaggingCamera:
        """For a companion config's ``area`` section."""
        return cls(frames_dir, Grid(int(area["rows"]), int(area["cols"]), float(area["resolution_m"])),
                   GeoFrame(float(area["origin_lat_deg"]), float(area["origin_lon_deg"]),
                            float(area.get("rotation_deg", 0.0))), seed)

    def tap(self, data: bytes) -> None:
        """Every byte the vehicle sends on the tapped link (messages may be split across calls)."""
        with self._lock:
            try:
                messages = self._parser.parse_buffer(data) or []
            except mavlink.MAVError:
                return
            for m in messages:
                kind = m.get_type()
                if kind == "SYSTEM_TIME" and m.time_unix_usec > 0:
                    self._unix_minus_boot_us = int(m.time_unix_usec) - int(m.time_boot_ms) * 1000
                elif kind == "CAMERA_IMAGE_CAPTURED" and m.image_index not in self.written:  # PX4
                    self._write(int(m.image_index), m.lat / 1e7, m.lon / 1e7, m.relative_alt / 1e3,
                                int(m.time_boot_ms) * 1000)
                elif kind == "CAMERA_FEEDBACK" and m.img_idx not in self.written:  # ArduPilot: Unix time_usec
                    offset = self._unix_minus_boot_us
                    self._write(int(m.img_idx), m.lat / 1e7, m.lng / 1e7, float(m.alt_rel),
                                None if offset is None else int(m.time_usec) - offset)

    def _write(self, index: int, lat: float, lon: float, alt_rel_m: float, boot_us: int | None) -> None:
        x, y = self.frame.to_local(lat, lon)
        image, _, _ = self._camera.render(x, y, alt_rel_m)
        meta: dict[str, Any] = {"image_index": index, "lat_deg": lat, "lon_deg": lon, "alt_rel_m": alt_rel_m,
                                "yaw_deg": self._camera.yaw_deg, "fov_deg": self._camera.model.fov_deg}
        if boot_us is not None:
            meta["time_usec"] = boot_us
        write_frame(self.frames_dir, f"IMG_{index:05d}", image, meta)
        self.written.append(index)


def check_recovered(log: Any, summary: dict[str, Any], gaps: list[int], camera: GeotaggingCamera) -> list[int]:
    """The images missing from what the companion heard (``gaps``) were fused from the camera's frames, each at
    a waypoint it measured (not missed), and every image from the first fused to the last is in the map. Returns
    the waypoints the recovered images were fused at."""
    assert gaps, "no image fell into the outage"
    recovered = [m for m in log.of_kind("measurement") if m.get("recovered")]
    assert [m["image_index"] for m in recovered] == gaps, (gaps, [m["image_index"] for m in recovered])
    assert summary["recovered_images"] == len(gaps) and summary["lost_images"] == 0, summary
    assert set(gaps) <= set(camera.written)
    fused = sorted(m["image_index"] for m in log.of_kind("measurement"))
    assert fused == list(range(fused[0], fused[-1] + 1)), fused
    missed = {r["index"] for r in log.of_kind("waypoint_missed")}
    assert not missed & {m["index"] for m in recovered}
    return [m["index"] for m in recovered]
