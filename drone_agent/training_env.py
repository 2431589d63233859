"""A batched training environment for the viewpoint policy (paper section 5.2).

``E`` independent environments step at once in numpy.  Each is the training arena of
the related work (Serra-Gomez et al. 2023, paper sec. 5.2):

* a rectangle (default 50 m x 50 m), persons spawned at least 1.38 m apart, each walking
  at constant velocity (speed ~ N(1, 0.2) m/s clipped to [0, 1.5], 25 % standing still,
  direction uniform), bouncing off the walls, heading = direction of motion (a standing
  person faces a random fixed direction), logo class uniform over G;
* 1 or more drones at a fixed height, each with the site's drone camera (pitched 45
  degrees down, 90-degree horizontal field of view, 1440 x 900: ``sim_bridge.site``'s
  drone defaults, so training sees the images the simulator will give); an action is a
  recommended viewpoint up to 10 m away (:func:`drone_agent.policy.action_to_viewpoint`,
  the same reading as in the system, where the MPC flies there), and each step of
  tau_h = 0.25 s the drone flies straight towards it by up to 0.5 m and turns towards
  its yaw by up to 15 degrees (the related work's 2 m/s and 60 deg/s); drones may fly up to 5 m
  beyond the walls (a camera 10 m up sees people from about 2.3 m
  ahead, so without it a person standing at a wall and facing it could never be seen);
* each step, every drone's image gives the classifier output of
  :mod:`sim_bridge.classifier` for every person in it, from the logo's depth (that of the
  person's foot point, as in :mod:`sim_bridge.sensor`), the person's facing and its
  visible fraction (below), and the shared beliefs are conflated (eq. 10) with every
  drone's outputs while their largest entry is below 0.95 (the related work's rule);
* reward per drone (the related work's, paper sec. 5.2): -0.01 ||a_xy|| - 0.01 |a_yaw|
  for its own motion, with a_xy
  and a_yaw its displacement and turn over one step's limits (the related work's action units,
  where an action was one step's motion; a far viewpoint costs no more than a near one
  that the drone cannot reach in one step either), plus the
  team's +5 per newly classified person, and +100 with the episode's end when all are
  classified, otherwise -0.3 plus the decrease of the summed belief entropy in bits;
  the episode also ends after ``horizon`` (400) steps.  Environments reset themselves.

Visible fraction (a simple occlusion rule, chosen here): the share of the person's
foot-to-head segment inside the image rows (0 when its foot point's column is outside
the image or it is behind the camera), times the share of the person's width left
uncovered by the blocking person that covers most of it.  Person j blocks person i for a drone when j is
between the drone and i on the ground, the line of sight to i's logo (at 1.3 m) passes
j lower than j's head, and j's disc (radius 0.3 m) is within 2 radii of that line; the
uncovered share is then perpendicular distance / (2 radii).

The drones see what the network's trackers would give them: true positions and
velocities, headings only from velocity (so a standing person's heading is unknown to
the policy, and to the greedy baseline); the classifier uses the true headings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from camera_agent.geometry import focal_from_fov
from drone_agent.beliefs import CLASSIFIED_THRESHOLD, conflate
from drone_agent.greedy import GREEDY_STANDOFF_M, greedy_viewpoints
from drone_agent.policy import (
    STEP_S,
    YAW_STEP_RAD,
    EncodedObservation,
    action_to_viewpoint,
    encode_observation,
    entropy_bits,
    move_towards,
    viewpoint_to_action,
    wrap_angle,
)
from sim_bridge.classifier import ClassifierParams, class_probabilities, facing_cosine, logo_pixels


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines the training task; defaults from the related work
    (paper sec. 5.2) and the site."""

    arena_m: tuple[float, float] = (50.0, 50.0)
    persons: tuple[int, int] = (1, 12)          # count drawn uniformly at each reset
    drones: int = 2
    horizon: int = 400
    static_fraction: float = 0.25
    speed_mean_m_s: float = 1.0
    speed_std_m_s: float = 0.2
    speed_max_m_s: float = 1.5
    min_spacing_m: float = 1.38
    person_height_m: float = 1.7
    person_radius_m: float = 0.3
    logo_height_m: float = 1.3
    drone_height_m: float = 10.0
    drone_margin_m: float = 5.0                 # how far beyond the walls drones may fly
    camera_pitch_deg: float = 45.0
    image_size: tuple[int, int] = (1440, 900)
    hfov_deg: float = 90.0
    step_s: float = STEP_S
    move_m: float = 2.0 * STEP_S                # the related work's: up to 2 m/s
    turn_rad: float = YAW_STEP_RAD              # the related work: up to 60 deg/s
    move_cost: float = 0.01
    classified_bonus: float = 5.0
    all_classified_bonus: float = 100.0
    step_cost: float = 0.3
    classifier: ClassifierParams = field(default_factory=ClassifierParams)

    def __post_init__(self):
        if not 1 <= self.persons[0] <= self.persons[1]:
            raise ValueError(f"need 1 <= persons[0] <= persons[1], got {self.persons}")
        if self.drones < 1:
            raise ValueError(f"need at least one drone, got {self.drones}")

    @property
    def focal_px(self) -> float:
        return focal_from_fov(self.image_size[0], self.hfov_deg)


@dataclass(frozen=True)
class StepResult:
    """What :meth:`TrainingEnv.step` returns: the next observations (already of the new
    episode where one ended), rewards (E, D), ``done`` (E,), and for the episodes that
    ended: their return (summed team reward, movement averaged over drones), length and
    the fraction of persons classified."""

    observation: EncodedObservation
    reward: np.ndarray
    done: np.ndarray
    episode_return: np.ndarray
    episode_length: np.ndarray
    episode_classified: np.ndarray


def camera_view(drone_pose: np.ndarray, points: np.ndarray, height_m: float, pitch_rad: float,
                focal: float, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray,
                                                                     np.ndarray]:
    """Pixels (u, v) and depth of world points (..., K, 3) in the pitched-down cameras of
    drones at poses (..., 3) (x, y, yaw) and height ``height_m``: the project's camera
    convention (``camera_agent.geometry``: x forward, y right, z down) vectorised."""
    yaw = drone_pose[..., 2][..., None]
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), math.cos(pitch_rad), math.sin(pitch_rad)
    rel = points - np.concatenate([drone_pose[..., :2], np.full(drone_pose.shape[:-1] + (1,),
                                                                height_m)], axis=-1)[..., None, :]
    depth = cp * cy * rel[..., 0] + cp * sy * rel[..., 1] - sp * rel[..., 2]
    right = sy * rel[..., 0] - cy * rel[..., 1]
    down = -sp * cy * rel[..., 0] - sp * sy * rel[..., 1] - cp * rel[..., 2]
    safe = np.where(depth > 1e-6, depth, 1.0)
    return (image_size[0] / 2.0 + focal * right / safe,
            image_size[1] / 2.0 + focal * down / safe, depth)


def visible_fraction(drone_pose: np.ndarray, person_xy: np.ndarray, person_mask: np.ndarray,
                     config: EnvConfig) -> tuple[np.ndarray, np.ndarray]:
    """The visible fraction (..., D, N) of each person in each drone's image (the rule of
    the module doc) and the depth of its foot point; ``person_xy`` (..., 1, N, 2)."""
    n = person_xy.shape[-2]
    xy = np.broadcast_to(person_xy, drone_pose.shape[:-1] + (n, 2))
    foot = np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))], axis=-1)
    head = foot + np.array([0.0, 0.0, config.person_height_m])
    args = (config.drone_height_m, math.radians(config.camera_pitch_deg), config.focal_px,
            config.image_size)
    u_foot, v_foot, depth_foot = camera_view(drone_pose, foot, *args)
    _, v_head, depth_head = camera_view(drone_pose, head, *args)
    width, height = config.image_size
    in_front = (depth_foot > 0) & (depth_head > 0) & (u_foot >= 0) & (u_foot <= width)
    span = np.maximum(v_foot - v_head, 1e-9)
    rows = np.clip(np.minimum(v_foot, height) - np.maximum(v_head, 0.0), 0.0, None) / span
    in_image = np.where(in_front, np.clip(rows, 0.0, 1.0), 0.0) * person_mask

    # Occlusion in the ground plane: j's along-track distance t and offset from the line
    # drone -> i, for all pairs (..., D, i, j).
    to_person = xy - drone_pose[..., None, :2]
    distance = np.linalg.norm(to_person, axis=-1)
    direction = to_person / np.maximum(distance, 1e-9)[..., None]
    along = np.einsum("...ic,...jc->...ij", direction, to_person)
    cross = np.abs(direction[..., :, None, 0] * to_person[..., None, :, 1]
                   - direction[..., :, None, 1] * to_person[..., None, :, 0])
    fraction_along = along / np.maximum(distance, 1e-9)[..., :, None]
    sight_height = (config.drone_height_m
                    + (config.logo_height_m - config.drone_height_m) * fraction_along)
    blocks = ((along > 0) & (fraction_along < 1) & (sight_height < config.person_height_m)
              & person_mask[..., None, :] & ~np.eye(n, dtype=bool))
    uncovered = np.where(blocks, np.clip(cross / (2 * config.person_radius_m), 0.0, 1.0), 1.0)
    return in_image * uncovered.min(axis=-1, initial=1.0), depth_foot


class TrainingEnv:
    """``num_envs`` environments of :class:`EnvConfig` stepping together (module doc).

    State, numpy: ``person_xy`` (E, N, 2), ``person_velocity`` (E, N, 2),
    ``person_heading`` (E, N), ``person_class`` (E, N), ``person_mask`` (E, N) with N the
    largest person count, ``belief`` (E, N, G), ``local_probs`` (E, D, N, G) (each drone's
    last measurement), ``drone_pose`` (E, D, 3) and ``drone_velocity`` (E, D, 2).
    """

    def __init__(self, config: EnvConfig, num_envs: int, seed: int = 0):
        self.config, self.num_envs = config, num_envs
        self.rng = np.random.default_rng(seed)
        self.person_range = config.persons
        e, n, d, g = num_envs, config.persons[1], config.drones, config.classifier.classes
        self.person_xy = np.zeros((e, n, 2))
        self.person_velocity = np.zeros((e, n, 2))
        self.person_heading = np.zeros((e, n))
        self.person_class = np.zeros((e, n), dtype=int)
        self.person_mask = np.zeros((e, n), dtype=bool)
        self.belief = np.full((e, n, g), 1.0 / g)
        self.local_probs = np.full((e, d, n, g), 1.0 / g)
        self.drone_pose = np.zeros((e, d, 3))
        self.drone_velocity = np.zeros((e, d, 2))
        self.elapsed = np.zeros(e, dtype=int)
        self.episode_return = np.zeros(e)
        # For drone d, the indices of the other drones.
        self._others = np.array([[o for o in range(d) if o != q] for q in range(d)],
                                dtype=int).reshape(d, d - 1)

    def set_person_range(self, low: int, high: int) -> None:
        """Person counts for the episodes that start from now on (the curriculum)."""
        if not 1 <= low <= high <= self.config.persons[1]:
            raise ValueError(f"need 1 <= {low} <= {high} <= {self.config.persons[1]}")
        self.person_range = (low, high)

    # -- episodes -----------------------------------------------------------------------
    def _spawn_persons(self, count: int) -> np.ndarray:
        """``count`` positions at least min_spacing_m apart (rejection sampling)."""
        c, size = self.config, np.array(self.config.arena_m)
        points = np.empty((0, 2))
        while len(points) < count:
            candidate = self.rng.uniform(0.0, 1.0, 2) * size
            if np.all(np.linalg.norm(points - candidate, axis=-1) >= c.min_spacing_m):
                points = np.vstack([points, candidate])
        return points

    def _reset_env(self, i: int) -> None:
        c, rng = self.config, self.rng
        n = self.person_xy.shape[1]
        count = int(rng.integers(self.person_range[0], self.person_range[1] + 1))
        self.person_mask[i] = np.arange(n) < count
        self.person_xy[i] = 0.0
        self.person_xy[i, :count] = self._spawn_persons(count)
        speed = np.clip(rng.normal(c.speed_mean_m_s, c.speed_std_m_s, n), 0.0, c.speed_max_m_s)
        speed[rng.random(n) < c.static_fraction] = 0.0
        heading = rng.uniform(-math.pi, math.pi, n)
        self.person_heading[i] = heading
        self.person_velocity[i] = (speed * self.person_mask[i])[:, None] * np.stack(
            [np.cos(heading), np.sin(heading)], axis=-1)
        self.person_class[i] = rng.integers(0, c.classifier.classes, n)
        self.belief[i] = 1.0 / c.classifier.classes
        self.local_probs[i] = 1.0 / c.classifier.classes
        self.drone_pose[i, :, :2] = rng.uniform(0.0, 1.0, (c.drones, 2)) * np.array(c.arena_m)
        self.drone_pose[i, :, 2] = rng.uniform(-math.pi, math.pi, c.drones)
        self.drone_velocity[i] = 0.0
        self.elapsed[i] = 0
        self.episode_return[i] = 0.0

    def reset(self) -> EncodedObservation:
        for i in range(self.num_envs):
            self._reset_env(i)
        return self.observe()

    # -- dynamics -----------------------------------------------------------------------
    def _move_persons(self) -> None:
        """Constant velocity, reflected at the walls (the heading turns with it)."""
        size = np.array(self.config.arena_m)
        xy = self.person_xy + self.person_velocity * self.config.step_s
        low, high = xy < 0.0, xy > size
        xy = np.where(low, -xy, np.where(high, 2 * size - xy, xy))
        self.person_velocity = np.where(low | high, -self.person_velocity, self.person_velocity)
        self.person_xy = xy
        moving = np.linalg.norm(self.person_velocity, axis=-1) > 0
        self.person_heading = np.where(
            moving, np.arctan2(self.person_velocity[..., 1], self.person_velocity[..., 0]),
            self.person_heading)

    def classifier_outputs(self) -> tuple[np.ndarray, np.ndarray]:
        """Each drone's classifier output for each person now, (E, D, N, G), and whether
        it saw the person at all (E, D, N)."""
        c = self.config
        visible, depth = visible_fraction(self.drone_pose, self.person_xy[:, None],
                                          self.person_mask[:, None], c)
        facing = facing_cosine(self.person_xy[:, None], self.person_heading[:, None],
                               self.drone_pose[..., None, :2])
        logo_px = logo_pixels(c.focal_px, np.where(depth > 0, depth, 0.0), c.classifier)
        return class_probabilities(self.person_class[:, None], logo_px, visible, facing,
                                   self.rng, c.classifier)

    def _fuse(self, probs: np.ndarray) -> None:
        """Eq. (10) with each drone's outputs in turn, only while max(b) < 0.95."""
        for d in range(self.config.drones):
            open_ = self.belief.max(axis=-1, keepdims=True) <= CLASSIFIED_THRESHOLD
            self.belief = np.where(open_, conflate(self.belief, probs[:, d]), self.belief)

    def classified(self) -> np.ndarray:
        """(E, N): real persons whose belief's largest entry is above 0.95."""
        return (self.belief.max(axis=-1) > CLASSIFIED_THRESHOLD) & self.person_mask

    def summed_entropy_bits(self) -> np.ndarray:
        return (entropy_bits(self.belief) * self.person_mask).sum(axis=-1)

    def step(self, actions: np.ndarray) -> StepResult:
        """Apply actions (E, D, 3) (viewpoints, clipped to [-1, 1]) for one step of tau_h."""
        c = self.config
        entropy_before, classified_before = self.summed_entropy_bits(), self.classified()

        new_pose = move_towards(self.drone_pose, action_to_viewpoint(self.drone_pose, actions),
                                c.move_m, c.turn_rad)
        new_pose[..., :2] = np.clip(new_pose[..., :2], -c.drone_margin_m,
                                    np.array(c.arena_m) + c.drone_margin_m)
        displacement = new_pose[..., :2] - self.drone_pose[..., :2]
        turn = np.abs(wrap_angle(new_pose[..., 2] - self.drone_pose[..., 2]))
        self.drone_velocity = displacement / c.step_s
        self.drone_pose = new_pose
        self._move_persons()
        probs, _ = self.classifier_outputs()
        self.local_probs = probs
        self._fuse(probs)

        classified = self.classified()
        newly = (classified & ~classified_before).sum(axis=-1)
        all_done = classified.sum(axis=-1) == self.person_mask.sum(axis=-1)
        team = c.classified_bonus * newly + np.where(
            all_done, c.all_classified_bonus,
            -c.step_cost + (entropy_before - self.summed_entropy_bits()))
        movement = -c.move_cost * (np.linalg.norm(displacement, axis=-1) / c.move_m
                                   + turn / c.turn_rad)
        reward = team[:, None] + movement

        self.elapsed += 1
        self.episode_return += reward.mean(axis=-1)
        done = all_done | (self.elapsed >= c.horizon)
        ended = np.flatnonzero(done)
        episode_return = self.episode_return[ended].copy()
        episode_length = self.elapsed[ended].copy()
        episode_classified = (classified[ended].sum(axis=-1)
                              / self.person_mask[ended].sum(axis=-1))
        for i in ended:
            self._reset_env(i)
        return StepResult(self.observe(), reward, done, episode_return, episode_length,
                          episode_classified)

    def observe(self) -> EncodedObservation:
        """Every drone's observation set, (E, D, N + D - 1, ...) (see drone_agent.policy)."""
        d = self.config.drones
        lead = (self.num_envs, d)
        n = self.person_xy.shape[1]

        def per_drone(x):
            return np.broadcast_to(x[:, None], lead + x.shape[1:])

        return encode_observation(
            per_drone(self.person_xy), per_drone(self.person_velocity),
            per_drone(self.belief), self.local_probs, self.drone_pose,
            other_drone_poses=self.drone_pose[:, self._others].reshape(lead + (d - 1, 3)),
            other_drone_velocity=self.drone_velocity[:, self._others].reshape(lead + (d - 1, 2)),
            other_drone_first=self._others < np.arange(d)[:, None],
            person_mask=np.broadcast_to(self.person_mask[:, None], lead + (n,)))


def greedy_actions(env: TrainingEnv) -> np.ndarray:
    """The greedy baseline's actions (E, D, 3): :func:`drone_agent.greedy.greedy_viewpoints`
    on what the policy knows (positions, velocities, beliefs; the drones claim in index
    order, which the policy sees as ``claims_first``), each viewpoint read back as its
    action (:func:`drone_agent.policy.viewpoint_to_action`: exact
    within reach, shrunk along its direction beyond, so the training drone flies
    exactly as towards the greedy viewpoint itself); the imitation target of
    :mod:`drone_agent.imitation`.  A drone with nobody left to classify stays (action 0)."""
    c = env.config
    viewpoints, _ = greedy_viewpoints(
        env.drone_pose, env.person_xy, env.person_velocity,
        env.person_mask & ~env.classified(), lead_s=c.step_s,
        orbit_step_rad=c.move_m / GREEDY_STANDOFF_M)
    return viewpoint_to_action(env.drone_pose, viewpoints)
