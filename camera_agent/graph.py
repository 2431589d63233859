"""Who talks to whom: the communication graph with mobile cameras (sec. 6.1).

Static cameras keep the site's fixed graph.  Every drone talks to every other drone and
to the static camera closest to it at the time; that camera talks back (links are
undirected, so the Kalman-consensus exchange stays symmetric).  The graph therefore
changes as drones fly, and is recomputed from their positions each frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np


def closest_static(static_positions: Mapping[str, np.ndarray],
                   drone_positions: Mapping[str, np.ndarray]) -> dict[str, str]:
    """Each drone's closest static camera by 3-D distance between camera centres (the
    paper says only "closest"; the centres are what a drone knows of the cameras).  A
    tie goes to the camera listed first, so every agent computes the same graph."""
    if not static_positions:
        return {}
    ids = list(static_positions)
    cams = np.array([static_positions[c] for c in ids], dtype=float).reshape(-1, 3)
    out = {}
    for drone, position in drone_positions.items():
        dist = np.linalg.norm(cams - np.asarray(position, dtype=float), axis=1)
        out[drone] = ids[int(np.argmin(dist))]
    return out


def communication_graph(static_edges: Iterable[tuple[str, str]],
                        static_positions: Mapping[str, np.ndarray],
                        drone_positions: Mapping[str, np.ndarray]) -> dict[str, list[str]]:
    """Neighbours of every camera and drone, sorted, at the drones' current positions."""
    graph: dict[str, set[str]] = {c: set() for c in static_positions}
    graph.update({d: set() for d in drone_positions})
    links = [tuple(e) for e in static_edges]
    drones = list(drone_positions)
    links += [(a, b) for i, a in enumerate(drones) for b in drones[i + 1:]]
    links += list(closest_static(static_positions, drone_positions).items())
    for a, b in links:
        graph[a].add(b)
        graph[b].add(a)
    return {node: sorted(n) for node, n in graph.items()}
