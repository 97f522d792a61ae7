"""A geotagging camera beside the companion: it writes a frame for every image the vehicle reports, whether or not
the companion hears the report.

In the field the camera has its own trigger line and position source, so an outage of the companion's MAVLink
link does not stop it writing geotagged frames. Here it reads the vehicle's CAMERA_IMAGE_CAPTURED (PX4) from
every datagram the vehicle sends (:class:`tests.conformance.relay.UdpRelay`'s ``tap``, which sees them even while
the relay keeps them from the companion) and renders the frame of a known field at the reported pose with the
built-in SITL's camera (:class:`sitl.camera.Camera`): the frame files and metadata the ``frames`` source reads.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from mapping import CameraModel, GeoFrame, Grid, gaussian_random_field
from sitl.camera import Camera, Capture
from sitl.flavours import FLAVOURS


class GeotaggingCamera:
    """Frames of ``gaussian_random_field(grid, seed)`` into ``frames_dir``, one per reported image."""

    def __init__(self, frames_dir: Path, grid: Grid, frame: GeoFrame, seed: int, flavour: str = "px4") -> None:
        self.frames_dir = frames_dir
        self.frame = frame
        self.truth = gaussian_random_field(grid, np.random.default_rng(seed))
        self._camera = Camera(grid, frame, self.truth, CameraModel(), 64, 64, frames_dir,
                              np.random.default_rng(seed + 1))
        self._flavour = FLAVOURS[flavour]
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._lock = threading.Lock()
        self.written: list[int] = []
        """Image indices written, in order."""

    def tap(self, data: bytes) -> None:
        with self._lock:
            try:
                messages = self._parser.parse_buffer(data) or []
            except mavlink.MAVError:
                return
            for m in messages:
                if m.get_type() == "CAMERA_IMAGE_CAPTURED" and m.image_index not in self.written:
                    self._write(m)

    def _write(self, m: mavlink.MAVLink_camera_image_captured_message) -> None:
        lat, lon, alt = m.lat / 1e7, m.lon / 1e7, m.relative_alt / 1e3
        x, y = self.frame.to_local(lat, lon)
        cap = Capture(int(m.image_index), int(m.image_index), int(m.time_boot_ms) * 1000, int(m.time_utc), lat, lon,
                      m.alt / 1e3, alt, 0.0, 0.0, 0.0, self._camera.yaw_deg)
        image, variance, f = self._camera.render(x, y, alt)
        self._camera._write(cap, image, variance, f, self._flavour)
        self.written.append(int(m.image_index))
