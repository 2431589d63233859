"""The simulated world: pedestrians plus every camera's sensor, frame by frame.

A world is fully determined by its seed.  The seed's :class:`numpy.random.SeedSequence`
gives independent streams to the pedestrians, the appearance model and each camera's
sensor; a camera's stream is keyed by a hash of its id, so adding, removing or
reordering cameras (or flying drones) changes neither the walkers' paths nor the other
cameras' noise.  Drones' cameras see from wherever the caller says the drone is.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Iterator, Mapping

import numpy as np

from camera_agent.geometry import PinholeCamera

from .clocks import SAME_INSTANT_S
from .sensor import AppearanceModel, CameraSensor, SensorFrame
from .site import Site
from .walkers import GroundTruth, make_pedestrians

__all__ = ["GroundTruth", "World", "at_instant", "between"]


class World:
    """Steps a site's pedestrians and reports what each camera detects.

    ``frames`` (default: the site's) is how many frames iteration yields; ``drones``
    names the site's drones that fly (their cameras report when given a pose).
    """

    def __init__(self, site: Site, seed: int, frames: int | None = None,
                 drones: Iterable[str] = ()):
        self.site, self.seed = site, seed
        self.frames = site.frames if frames is None else frames
        root = np.random.SeedSequence(seed)
        walkers_seq, appearance_seq, sensors_seq = root.spawn(3)
        self.pedestrians = make_pedestrians(site, np.random.default_rng(walkers_seq))
        self.appearance = AppearanceModel(site.sensor, appearance_seq)
        self.cameras: dict[str, PinholeCamera] = site.camera_models()
        heights = (site.pedestrians.height_min, site.pedestrians.height_max)
        classifier = site.classifier_params()
        self.sensors = {
            cid: CameraSensor(cid, cam, site.sensor, self.appearance,
                              self.sensor_rng(sensors_seq, cid), heights, classifier)
            for cid, cam in self.cameras.items()}
        specs = {d.id: d for d in site.drones}
        unknown = sorted(set(drones) - set(specs))
        if unknown:
            raise KeyError(f"{site.name}: no drone {', '.join(unknown)} "
                           f"(drones: {', '.join(specs) or 'none'})")
        self.drones = {d: specs[d] for d in drones}
        self.drone_sensors = {
            d: CameraSensor(d, spec.model(), site.sensor, self.appearance,
                            self.sensor_rng(sensors_seq, d), heights, classifier)
            for d, spec in self.drones.items()}
        self.frame = 0

    @staticmethod
    def sensor_rng(parent: np.random.SeedSequence, camera_id: str) -> np.random.Generator:
        """A camera's own generator, keyed by its id rather than its list position."""
        key = zlib.crc32(camera_id.encode("utf-8"))
        return np.random.default_rng(np.random.SeedSequence(
            parent.entropy, spawn_key=tuple(parent.spawn_key) + (key,)))

    def step(self, drone_cameras: Mapping[str, PinholeCamera] | None = None
             ) -> tuple[GroundTruth, dict[str, SensorFrame]]:
        """Advance one frame: the ground truth and every static camera's detections,
        plus those of each drone in ``drone_cameras`` (its camera at its current pose)."""
        truth = self.advance()
        sensed = {cid: self.sense(cid, truth) for cid in self.sensors}
        for d, cam in (drone_cameras or {}).items():
            sensed[d] = self.sense(d, truth, cam)
        return truth, sensed

    def advance(self) -> GroundTruth:
        """Move the pedestrians on one frame, sensing nothing: for a caller that has
        each camera capture at instants of its own (:meth:`sense`)."""
        self.frame += 1
        return self.pedestrians.step()

    def sense(self, camera_id: str, truth: GroundTruth,
              camera: PinholeCamera | None = None) -> SensorFrame:
        """What static camera or flying drone ``camera_id`` detects of ``truth`` (one
        draw of its sensor's noise); a drone's from ``camera``, where it is."""
        if camera_id in self.sensors:
            return self.sensors[camera_id].observe(truth)
        return self.drone_sensors[camera_id].observe(truth, camera)

    def __iter__(self) -> Iterator[tuple[GroundTruth, dict[str, SensorFrame]]]:
        """The remaining frames up to ``frames``."""
        while self.frame < self.frames:
            yield self.step()


def between(a: GroundTruth, b: GroundTruth, f: float) -> GroundTruth:
    """The pedestrians a fraction ``f`` of the way from frame ``a`` to frame ``b``:
    those in both linearly interpolated, those in one only taken from the nearer."""
    if f <= SAME_INSTANT_S:
        return a
    both, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    near = a if f < 0.5 else b
    only = np.flatnonzero(~np.isin(near.ids, both))

    def mix(name: str) -> np.ndarray:
        va, vb = getattr(a, name), getattr(b, name)
        return np.concatenate([(1 - f) * va[ia] + f * vb[ib], getattr(near, name)[only]])

    def pick(name: str) -> np.ndarray:
        return np.concatenate([getattr(near, name)[ia if near is a else ib],
                               getattr(near, name)[only]])

    return GroundTruth(frame=a.frame, time=(1 - f) * a.time + f * b.time,
                       ids=np.concatenate([both, near.ids[only]]),
                       positions=mix("positions"), velocities=mix("velocities"),
                       headings=pick("headings"), radii=pick("radii"),
                       heights=pick("heights"), classes=pick("classes"))


def at_instant(earlier: GroundTruth, later: GroundTruth, true_time: float) -> GroundTruth:
    """The pedestrians at ``true_time``, between two consecutive frames of theirs (or
    at ``later``'s instant, the only frame there is at the start): ``later`` itself at
    its instant, else :func:`between` them."""
    if abs(true_time - later.time) <= SAME_INSTANT_S:
        return later
    return between(earlier, later, (true_time - earlier.time) / (later.time - earlier.time))
