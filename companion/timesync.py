"""The autopilot's clock seen from the companion: a linear map fitted to TIMESYNC round trips.

Each TIMESYNC exchange gives one sample: the companion sends ``ts1 = t_send`` (local, ns), the autopilot answers
with its own time ``tc1`` (ns since boot) and echoes ``ts1``; the answer arrives at ``t_recv``. With a symmetric
link the autopilot read its clock at local time ``(t_send + t_recv) / 2``. The autopilot's clock may run at a
different rate (a simulator at ``--speedup N`` runs N× faster), so the map is affine,

    remote_s ≈ a + b · local_s,

fitted by least squares over the most recent samples whose round trip is within twice the shortest one seen
(slow round trips carry asymmetric delays). With one sample the rate is taken as 1.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ClockMap:
    """Maps local monotonic seconds to autopilot seconds since boot."""

    def __init__(self, window: int = 16) -> None:
        self._samples: deque[tuple[float, float, float]] = deque(maxlen=window)  # (local_mid_s, remote_s, rtt_s)
        self._fit: tuple[float, float] | None = None

    @property
    def fitted(self) -> bool:
        """Whether offset and rate come from at least 4 samples spanning ≥ 0.1 s (local)."""
        if self._fit is None or len(self._samples) < 4:
            return False
        return self._samples[-1][0] - self._samples[0][0] >= 0.1

    def reset(self) -> None:
        """Forget every sample (the autopilot rebooted or a new link came up)."""
        self._samples.clear()
        self._fit = None

    def add_round_trip(self, sent_s: float, received_s: float, remote_s: float) -> None:
        """One TIMESYNC round trip: local send and receive times, autopilot time in between."""
        rtt = received_s - sent_s
        if rtt < 0:
            return
        if self._samples and remote_s < self._samples[-1][1] - 1.0:
            self.reset()  # the autopilot's clock went backwards: it rebooted
        self._samples.append(((sent_s + received_s) / 2.0, remote_s, rtt))
        self._refit()

    def _refit(self) -> None:
        best = min(s[2] for s in self._samples)
        good = [s for s in self._samples if s[2] <= 2.0 * best + 1e-3]
        local = np.array([s[0] for s in good])
        remote = np.array([s[1] for s in good])
        if len(good) >= 2 and float(local.max() - local.min()) > 1e-3:
            b, a = np.polyfit(local - local[0], remote, 1)
            self._fit = (float(a - b * local[0]), float(b))
        else:
            self._fit = (float(remote[-1] - local[-1]), 1.0)

    @property
    def rate(self) -> float:
        """``b``: autopilot seconds per local second (1 until fitted)."""
        return 1.0 if self._fit is None else self._fit[1]

    def remote_s(self, local_s: float) -> float | None:
        """Autopilot time at local time ``local_s``, ``None`` before the first sample."""
        if self._fit is None:
            return None
        a, b = self._fit
        return a + b * local_s

    def local_s(self, remote_s: float) -> float | None:
        """Inverse map: local time at autopilot time ``remote_s``."""
        if self._fit is None:
            return None
        a, b = self._fit
        return (remote_s - a) / b
