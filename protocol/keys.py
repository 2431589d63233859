"""Zenoh key expressions of the mesh: the one place that says what is published where.

=====================================  ===============================================
key                                    what
=====================================  ===============================================
``ommatidia/<site>/sensor/<cam>``      the simulator's sensor frame for one camera
``ommatidia/<site>/tracks/<cam>``      a camera's TrackerMessage for its neighbours
``ommatidia/<site>/estimates/<cam>``   what a camera reports this frame (evaluator)
``ommatidia/<site>/truth``             ground truth per frame (evaluator only)
``ommatidia/<site>/control``           start / end of a sequence (simulator)
``ommatidia/<site>/agents/<id>``       liveliness token and status queryable per agent
``ommatidia/<site>/pose/<drone>``      where a drone is (every agent: the graph)
``ommatidia/<site>/viewpoint/<drone>`` the next viewpoint recommended to a drone
``ommatidia/<site>/belief/<cam>``      a classifying camera's own class evidence (its
                                       peers: the other drones, or its ring neighbours)
=====================================  ===============================================

Agents subscribe to concrete keys only (their own sensor, their neighbours' tracks, each
drone's pose by the id the site file gives); only services (evaluator, status, the
simulator's pacing) use the wildcards.
"""

from __future__ import annotations

import re

ROOT = "ommatidia"
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _checked(name: str, what: str) -> str:
    """Ids become key chunks: no '/', no wildcard or reserved characters."""
    if not _NAME.match(name):
        raise ValueError(f"{what} {name!r} cannot be part of a key: use letters, digits, "
                         "'_', '-' and '.'")
    return name


def _key(site: str, *chunks: str) -> str:
    return "/".join((ROOT, _checked(site, "site name"), *chunks))


def sensor(site: str, camera: str) -> str:
    return _key(site, "sensor", _checked(camera, "camera id"))


def tracks(site: str, camera: str) -> str:
    return _key(site, "tracks", _checked(camera, "camera id"))


def estimates(site: str, camera: str) -> str:
    return _key(site, "estimates", _checked(camera, "camera id"))


def truth(site: str) -> str:
    return _key(site, "truth")


def control(site: str) -> str:
    return _key(site, "control")


def agent(site: str, agent_id: str) -> str:
    return _key(site, "agents", _checked(agent_id, "agent id"))


def pose(site: str, drone: str) -> str:
    return _key(site, "pose", _checked(drone, "drone id"))


def viewpoint(site: str, drone: str) -> str:
    return _key(site, "viewpoint", _checked(drone, "drone id"))


def belief(site: str, camera: str) -> str:
    return _key(site, "belief", _checked(camera, "camera id"))


def all_estimates(site: str) -> str:
    return _key(site, "estimates", "*")


def all_sensors(site: str) -> str:
    return _key(site, "sensor", "*")


def all_tracks(site: str) -> str:
    return _key(site, "tracks", "*")


def all_agents(site: str | None = None) -> str:
    """Every agent of a site, or of every site when ``site`` is None."""
    return "/".join((ROOT, "*" if site is None else _checked(site, "site name"), "agents", "*"))


def everything(site: str) -> str:
    """Every key of a site (the recorder's subscription)."""
    return _key(site, "**")


def kind_of(key: str) -> str:
    """What a concrete key carries: the chunk after the site ("sensor", "tracks",
    "estimates", "truth", "control", ...); "" for a key outside the mesh's space."""
    parts = str(key).split("/")
    return parts[2] if len(parts) >= 3 and parts[0] == ROOT else ""


def last_chunk(key: str) -> str:
    """The id at the end of a concrete key."""
    return str(key).rsplit("/", 1)[-1]
