"""The simulated black-box logo classifier (active perception, paper section 5).

Every person wears one of ``G`` logos on the front of the body.  The classes come in
look-alike pairs (0, 1), (2, 3), (4, 5), ...: seen obliquely, a logo is mistaken for its
partner.  For one observation of a person by a camera

* ``r = clip((logo_px - px_min) / (px_full - px_min), 0, 1)``, how well the logo is
  resolved, with ``logo_px = logo_width_m * focal / depth`` its projected width;
* ``v``, the visible fraction of the person's box;
* ``c``, the cosine of the angle between the person's heading and the direction from the
  person to the camera (1: seen head-on);

and, when ``c > 0`` and the person is in the image (``v > 0``),

    p = softmax(sharpness * r * v * (c * e_true + (1 - c) * e_lookalike + noise * n))

with ``n`` standard normal per class and observation.  Everything broadcasts over any
leading shape, so a vectorised training environment can call it on (envs, persons).

The classifier runs on every box the detector reports, false positives too, and knows
no more than its pixels: :func:`phantom_probabilities` gives a false positive the output
a real person's box there would give.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClassifierParams:
    """Constants of the simulated classifier (the site's ``[classifier]`` table).

    ``classes`` must be even (look-alike pairs); ``px_min`` < ``px_full`` are the logo
    widths in pixels at which the classifier starts to see anything and sees its best.
    """

    classes: int = 6
    logo_width_m: float = 0.3
    px_min: float = 16.0
    px_full: float = 40.0
    sharpness: float = 4.0
    noise: float = 0.35

    def __post_init__(self):
        if self.classes < 2 or self.classes % 2:
            raise ValueError(f"classes must be an even number >= 2 (look-alike pairs), "
                             f"got {self.classes}")
        if not self.logo_width_m > 0:
            raise ValueError(f"logo_width_m must be > 0, got {self.logo_width_m}")
        if not 0 <= self.px_min < self.px_full:
            raise ValueError(f"need 0 <= px_min < px_full, got px_min={self.px_min}, "
                             f"px_full={self.px_full}")
        if not self.sharpness > 0:
            raise ValueError(f"sharpness must be > 0, got {self.sharpness}")
        if not self.noise >= 0:
            raise ValueError(f"noise must be >= 0, got {self.noise}")


def lookalike_of(classes: np.ndarray) -> np.ndarray:
    """The look-alike partner of each class: 0 <-> 1, 2 <-> 3, 4 <-> 5, ...

    Pairs are (2k, 2k + 1), so the partner is ``class XOR 1``; this needs an even number
    of classes, which :class:`ClassifierParams` checks.
    """
    classes = np.asarray(classes)
    if not np.issubdtype(classes.dtype, np.integer):
        raise ValueError(f"classes must be integers, got dtype {classes.dtype}")
    if np.any(classes < 0):
        raise ValueError("classes must be >= 0")
    return classes ^ 1


def facing_cosine(person_xy: np.ndarray, heading: np.ndarray, camera_xy: np.ndarray
                  ) -> np.ndarray:
    """``c``: cosine of the angle between each person's heading (radians, shape (...,))
    and the ground-plane direction from the person (..., 2) to the camera (..., 2).

    A camera standing exactly on the person has no direction; it gets ``c = 0`` (not
    observed) rather than NaN, since it cannot see the logo either.
    """
    person_xy, camera_xy = np.asarray(person_xy, float), np.asarray(camera_xy, float)
    heading = np.asarray(heading, float)
    if person_xy.shape[-1:] != (2,) or camera_xy.shape[-1:] != (2,):
        raise ValueError(f"person_xy and camera_xy need a last axis of 2, got "
                         f"{person_xy.shape} and {camera_xy.shape}")
    to_camera = camera_xy - person_xy
    distance = np.linalg.norm(to_camera, axis=-1)
    along = np.cos(heading) * to_camera[..., 0] + np.sin(heading) * to_camera[..., 1]
    # Clipped: rounding can put a head-on view a hair above 1.
    cosine = np.clip(along / np.where(distance > 0, distance, 1.0), -1.0, 1.0)
    return np.where(distance > 0, cosine, 0.0)


def logo_pixels(focal: np.ndarray, depth: np.ndarray, params: ClassifierParams
                ) -> np.ndarray:
    """Projected logo width in pixels, ``logo_width_m * focal / depth`` (pinhole).

    A person at depth <= 0 is behind the camera and projects no logo: 0 px, so callers
    can pass every person without masking first.
    """
    focal, depth = np.asarray(focal, float), np.asarray(depth, float)
    if not np.all(np.isfinite(focal) & (focal > 0)):
        raise ValueError("focal must be finite and > 0 (pixels)")
    if not np.all(np.isfinite(depth)):
        raise ValueError("depth must be finite (metres)")
    in_front = depth > 0
    return np.where(in_front, params.logo_width_m * focal / np.where(in_front, depth, 1.0), 0.0)


def resolution(logo_px: np.ndarray, params: ClassifierParams) -> np.ndarray:
    """``r = clip((logo_px - px_min) / (px_full - px_min), 0, 1)``."""
    return np.clip((logo_px - params.px_min) / (params.px_full - params.px_min), 0.0, 1.0)


def softmax(logits: np.ndarray) -> np.ndarray:
    """Softmax over the last axis, shifted by the row maximum so exp cannot overflow."""
    shifted = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return shifted / shifted.sum(axis=-1, keepdims=True)


def class_probabilities(true_class: np.ndarray, logo_px: np.ndarray, visible: np.ndarray,
                        facing: np.ndarray, rng: np.random.Generator,
                        params: ClassifierParams = ClassifierParams()
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The classifier's output for each observation: probabilities (..., G) and a flag
    (...,) that the person was observed at all (``facing > 0`` and ``visible > 0``).

    Inputs broadcast against each other.  Rows not observed get the uniform vector, the
    identity of conflation, so fusing them changes nothing.  The noise is drawn for every
    row, observed or not, so how much of ``rng`` is used depends only on the shape: one
    person's visibility does not shift the noise of the others.
    """
    true_class = np.asarray(true_class)
    logo_px, visible, facing = (np.asarray(a, float) for a in (logo_px, visible, facing))
    try:
        shape = np.broadcast_shapes(true_class.shape, logo_px.shape, visible.shape,
                                    facing.shape)
    except ValueError:
        raise ValueError(f"shapes do not broadcast: true_class {true_class.shape}, logo_px "
                         f"{logo_px.shape}, visible {visible.shape}, facing "
                         f"{facing.shape}") from None
    g = params.classes
    if not np.issubdtype(true_class.dtype, np.integer) or np.any(
            (true_class < 0) | (true_class >= g)):
        raise ValueError(f"true_class must be integers in [0, {g})")
    if not np.all(np.isfinite(logo_px) & (logo_px >= 0)):
        raise ValueError("logo_px must be finite and >= 0")
    if not np.all((visible >= 0) & (visible <= 1)):
        raise ValueError("visible must lie in [0, 1]")
    if not np.all((facing >= -1) & (facing <= 1)):
        raise ValueError("facing must lie in [-1, 1]")

    true_class = np.broadcast_to(true_class, shape)
    facing_b = np.broadcast_to(facing, shape)
    observed = (facing_b > 0) & (np.broadcast_to(visible, shape) > 0)
    one_hot = np.eye(g)
    # The in-view mix: a head-on view shows the true logo, an oblique one its partner.
    c = facing_b[..., None]
    evidence = (c * one_hot[true_class] + (1 - c) * one_hot[lookalike_of(true_class)]
                + params.noise * rng.standard_normal(shape + (g,)))
    scale = params.sharpness * resolution(logo_px, params) * visible
    probs = softmax(np.broadcast_to(scale, shape)[..., None] * evidence)
    return np.where(observed[..., None], probs, 1.0 / g), observed


def phantom_probabilities(focal: float, depth: np.ndarray, rng: np.random.Generator,
                          params: ClassifierParams = ClassifierParams()
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The classifier's output for false positives at true foot-point ``depth`` (k,),
    drawn as for a real person: :func:`class_probabilities` on what the box's pixels
    would show.

    The choice (the paper says nothing of what a classifier makes of a detector's false
    positive): a phantom looks like a person, so it wears a logo class drawn uniformly
    (as the simulated people's are), faces a uniformly random direction (``c`` the cosine
    of a uniform angle, so about half of them show a logo), is fully visible (``v = 1``:
    a false positive is not a person partly hidden behind another) and its logo's width
    follows from its depth like anyone's.  Its output is therefore observed by the same
    rule as a real detection's, often with a confident class, and a tracker it feeds
    gathers evidence exactly as from a person: nothing marks it as false.
    """
    depth = np.asarray(depth, float)
    true_class = rng.integers(0, params.classes, depth.shape)
    facing = np.cos(rng.uniform(0.0, 2 * np.pi, depth.shape))
    return class_probabilities(true_class, logo_pixels(focal, depth, params),
                               np.ones(depth.shape), facing, rng, params)
