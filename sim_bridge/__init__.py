"""Simulation bridge: site files, simulated pedestrians, the synthetic sensor and the
world that steps them together."""

from .sensor import CameraSensor, SensorFrame, truth_boxes
from .site import SensorModel, Site, SiteError, builtin_sites, coverage, load_site
from .walkers import GroundTruth, TrajectoryReplay, Walkers
from .world import World

__all__ = ["CameraSensor", "GroundTruth", "SensorFrame", "SensorModel", "Site", "SiteError",
           "TrajectoryReplay", "Walkers", "World", "builtin_sites", "coverage", "load_site",
           "truth_boxes"]
