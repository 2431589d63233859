"""The simulated cameras' clocks: when each captures in real time and what its clock
reads then (``[[cameras]] rate_hz``, ``phase_ms``, ``clock_offset_ms``,
``clock_drift_ppm``; docs/time.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .site import Site

#: Captures within this of a pedestrian frame are taken at it (float sums of periods).
SAME_INSTANT_S = 1e-9


@dataclass(frozen=True)
class CameraClock:
    """When a camera captures (true times) and what its clock reads then."""

    rate_hz: float
    phase_s: float = 0.0
    offset_s: float = 0.0
    drift: float = 0.0  # rate error, as a fraction (ppm * 1e-6)

    def captures(self, start: float, end: float) -> np.ndarray:
        """True capture times in [start, end]."""
        count = int(np.floor((end - start - self.phase_s) * self.rate_hz + SAME_INSTANT_S)) + 1
        return start + self.phase_s + np.arange(max(count, 0)) / self.rate_hz

    def read(self, true_time: float) -> float:
        """The camera's clock at ``true_time`` of the time base."""
        return true_time * (1.0 + self.drift) + self.offset_s


def camera_clocks(site: Site) -> dict[str, CameraClock]:
    """Every static camera's clock as the site file gives it (rate default: the site's
    frame rate)."""
    return {c.id: CameraClock(c.rate_hz or site.frame_rate_hz, c.phase_ms / 1e3,
                              c.clock_offset_ms / 1e3, c.clock_drift_ppm * 1e-6)
            for c in site.cameras}


def capture_schedule(clocks: dict[str, CameraClock], start: float, end: float
                     ) -> list[tuple[float, str]]:
    """Every camera's captures in [start, end] as (true time, camera id), in time order
    (cameras capturing at one instant in id order)."""
    return sorted((float(tau), cam) for cam, clock in clocks.items()
                  for tau in clock.captures(start, end))
