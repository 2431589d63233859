"""Viewpoints for drones before there is a learned policy: hover over the scene centre.

The flight-stack issue asks for "a simple rule for now (hover over the scene centre)".
Read literally, two drones would meet at one point, so the rule spreads them: drone i of
n hovers on the scene's long axis through the centre, ``spacing_m`` apart from the next,
at its flight height (its start height), and looks outward along that axis, the first
half one way and the second half the other.  With the default 45-degree camera that
puts the whole length of a street like ours in some drone's view, back to back.
"""

from __future__ import annotations

import numpy as np

from sim_bridge.site import Site

#: Distance between neighbouring drones on the axis: well over any position error.
DEFAULT_SPACING_M = 6.0


def centre_viewpoints(site: Site, drone_ids: list[str], spacing_m: float = DEFAULT_SPACING_M
                      ) -> dict[str, np.ndarray]:
    """The hover viewpoint (x, y, z, yaw_deg) in the site frame of each drone."""
    b = site.bounds
    centre = np.array([(b.x_min + b.x_max) / 2, (b.y_min + b.y_max) / 2])
    along_x = (b.x_max - b.x_min) >= (b.y_max - b.y_min)
    axis = np.array([1.0, 0.0]) if along_x else np.array([0.0, 1.0])
    heading = 0.0 if along_x else 90.0
    height = {d.id: d.start[2] for d in site.drones}
    n = len(drone_ids)
    out = {}
    for i, drone in enumerate(drone_ids):
        offset = (i - (n - 1) / 2) * spacing_m
        xy = centre + offset * axis
        # Look away from the centre (a middle drone, at offset 0, looks forward).
        yaw = heading + (180.0 if offset < 0 else 0.0)
        out[drone] = np.array([xy[0], xy[1], height[drone], yaw])
    return out
