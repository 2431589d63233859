"""Pedestrians: social-force walkers on the site's waypoint graph, or recorded trajectories.

Both sources have the same interface: ``step()`` returns the :class:`GroundTruth` of the
next frame (the first call gives frame 0).  People are vertical cylinders (base centre on
the ground, radius, height) with an identity and a shirt-logo attribute class.

The walkers follow a social-force model (Helbing & Molnar): each person is driven toward
the current target at its desired speed, repelled exponentially by other people (more
strongly by those ahead) and by the border of the walkable area, and integrated with
fixed substeps between frames.  Everything is vectorized over people, so a 60-person,
500-frame run costs a fraction of a second.
"""

from __future__ import annotations

import csv
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt

from .site import Site, SiteError

# Social-force parameters (accelerations in m/s^2, lengths in m, times in s).  Values are
# in the range fitted to real crowds by Helbing & Molnar / Moussaid et al.
RELAXATION_S = 0.5       # time to recover the desired velocity
PED_STRENGTH = 2.1       # exponential repulsion between people at contact
PED_RANGE_M = 0.3        # decay length of that repulsion
BODY_STIFFNESS = 60.0    # extra push per metre of body overlap, prevents interpenetration
ANISOTROPY = 0.3         # weight of repulsion from people behind (1 ahead)
WALL_STRENGTH = 5.0      # exponential repulsion from the walkable area's border
WALL_RANGE_M = 0.2
MAX_SPEED_FACTOR = 1.3   # speeds are capped at this multiple of the desired speed
MIN_DESIRED_SPEED = 0.3  # keeps the tails of N(mean, std) from producing standing people
ARRIVE_RADIUS_M = 0.6    # a target counts as reached within this distance
TARGET_JITTER_M = 1.0    # targets scatter this far around waypoints so people use the
                         # whole path width instead of one line
HEADING_TAU_S = 0.5      # time constant of the heading's smoothing of the velocity
START_SEPARATION_M = 1.0
# Crowd behaviour (the [pedestrians] crowd keys).  Groups walk abreast where they can
# and in single file where they must, as Moussaid et al. (2010) observed.
GROUP_GAIN_PER_S = 2.0   # how fast a member closes the gap to its place in the group;
                         # against the social forces it holds spacings near the asked one
STAND_TURN_INTERVAL_S = 4.0  # mean time between turns of a standing person (Poisson)
TURN_RATE_RAD_S = 2.0    # turning speed on the spot
SETTLED_M_S = 0.05       # a stopping person slower than this has come to rest ...
STAND_GAIN_PER_S = 1.0   # ... and steps back to that spot at this rate when pushed
RESUME_ALIGN_RAD = 0.3   # a stand ends once the whole unit faces its way within this
HELD_UP_PROGRESS = 0.5   # a group making less than this fraction of its speed ...
HELD_UP_S = 1.5          # ... for this long is held up and goes into single file
FILE_TIME_S = 1.0        # time to swing from abreast into single file
REFORM_TIME_S = 4.0      # time to swing back abreast once moving
WALL_GRID_M = 0.1        # resolution of the precomputed distance-to-border field


@dataclass
class GroundTruth:
    """Where everyone is at one frame (the simulator's ground truth)."""

    frame: int
    time: float
    ids: np.ndarray         # (m,) int64
    positions: np.ndarray   # (m, 3) base centres, z = 0
    velocities: np.ndarray  # (m, 2)
    headings: np.ndarray    # (m,) radians, CCW from world +x
    radii: np.ndarray       # (m,)
    heights: np.ndarray     # (m,)
    classes: np.ndarray     # (m,) int64 attribute class


def _ground(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.zeros(len(xy))])


class _BorderField:
    """Distance to the walkable area's border and its outward-from-wall gradient on a
    grid, so wall repulsion from an arbitrary union of rectangles is one lookup."""

    def __init__(self, site: Site):
        b = site.bounds
        self.origin = np.array([b.x_min, b.y_min]) - WALL_GRID_M
        nx = int(np.ceil((b.x_max - b.x_min) / WALL_GRID_M)) + 2
        ny = int(np.ceil((b.y_max - b.y_min) / WALL_GRID_M)) + 2
        centres = self.origin + WALL_GRID_M * (np.stack(
            np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), axis=-1) + 0.5)
        walkable = site.is_walkable(centres)
        walkable[[0, -1], :] = walkable[:, [0, -1]] = False  # the bounds are walls too
        self.distance = distance_transform_edt(walkable) * WALL_GRID_M
        gx, gy = np.gradient(self.distance, WALL_GRID_M)
        norm = np.maximum(np.hypot(gx, gy), 1e-9)
        self.normal = np.stack([gx / norm, gy / norm], axis=-1)
        self.shape = np.array([nx, ny])

    def lookup(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.clip(((xy - self.origin) / WALL_GRID_M).astype(int), 0, self.shape - 1)
        return self.distance[idx[:, 0], idx[:, 1]], self.normal[idx[:, 0], idx[:, 1]]


class Walkers:
    """Simulated pedestrians doing random walks on the site's waypoint graph.

    On reaching a waypoint a walker picks a random neighbouring waypoint, avoiding the
    one it came from when it can; its desired speed is drawn once from
    N(speed_mean, speed_std).  ``repulsion=False`` switches off person-person forces
    (a reference for testing collision avoidance).

    Crowd behaviour (the [pedestrians] crowd keys, all off by default): people walk in
    *units*, a group of 2-4 or one person alone.  A unit shares its route on the graph
    and walks at its slowest member's pace; each member steers toward its place across
    the walking direction beside the unit's centre, so members walk side by side and
    one that falls behind catches up (at up to MAX_SPEED_FACTOR); a group held up, as
    when two wide groups meet on a path, swings into single file until it moves freely
    again.  Standing people report the heading they face.  A walking unit stops
    at a Poisson rate and stands for a uniform time: its members hold their spots and
    turn on the spot to random headings; at the end it may turn back toward the waypoint
    it came from, turns to face its way and walks on.  Social forces act throughout.
    """

    def __init__(self, site: Site, rng: np.random.Generator, substep: float = 0.05,
                 repulsion: bool = True):
        spec = site.pedestrians
        if spec.count is None:
            raise ValueError("site replays a trajectory file; use TrajectoryReplay")
        self.site, self.spec, self.rng, self.repulsion = site, spec, rng, repulsion
        self.frame_dt = 1.0 / site.frame_rate_hz
        self.substeps = max(1, int(round(self.frame_dt / substep)))
        self.dt = self.frame_dt / self.substeps
        self.rects = site.walkable_rects()
        self.border = _BorderField(site)
        self.waypoints = np.asarray(site.waypoints, dtype=float).reshape(-1, 2)
        self.edges = np.asarray(site.edges, dtype=int).reshape(-1, 2)
        self.neighbours = self._neighbour_table()
        n = spec.count
        self.ids = np.arange(n, dtype=np.int64)
        self.radii = np.full(n, spec.radius)
        self.heights = rng.uniform(spec.height_min, spec.height_max, n)
        self.classes = rng.integers(0, spec.classes, n).astype(np.int64)
        self.desired_speed = np.maximum(rng.normal(spec.speed_mean, spec.speed_std, n),
                                        MIN_DESIRED_SPEED)
        self._form_units(n)
        self.pos, self.prev_wp, self.target_wp = self._start_positions(n)
        self.target = self._jittered(self.target_wp, self.half_width)
        self._assign_places(np.ones(len(self.size), dtype=bool))
        self._start_stands_and_walks()
        self.vel = self._desired_velocity()
        self.vel[self.standing[self.unit]] = 0.0  # those standing at the start are at rest
        self.smoothed_vel = self.vel.copy()
        self.frame = 0

    # -- set-up ---------------------------------------------------------------------------
    def _neighbour_table(self) -> np.ndarray:
        """(waypoints, max degree) neighbour indices, -1 padded, for vectorized choice."""
        both = np.concatenate([self.edges, self.edges[:, ::-1]])
        both = both[np.lexsort((both[:, 1], both[:, 0]))]
        degree = np.bincount(both[:, 0], minlength=len(self.waypoints))
        table = np.full((len(self.waypoints), max(int(degree.max()), 1)), -1, dtype=int)
        slot = np.arange(len(both)) - np.repeat(np.cumsum(degree) - degree, degree)
        table[both[:, 0], slot] = both[:, 1]
        return table

    def _form_units(self, n: int) -> None:
        """People into units: groups of uniform size (widest first, so they are placed
        first) holding ``grouped_count`` people, then everyone else alone.  Members of a
        unit are consecutive people; ``unit`` is each person's unit."""
        spec, sizes = self.spec, []
        left = spec.grouped_count()
        while spec.group_fraction > 0 and left >= spec.group_size_min:  # once per group
            size = min(int(self.rng.integers(spec.group_size_min, spec.group_size_max + 1)),
                       left)
            sizes.append(size)
            left -= size
        sizes = sorted(sizes, reverse=True)
        self.size = np.array(sizes + [1] * (n - sum(sizes)), dtype=int)
        self.unit = np.repeat(np.arange(len(self.size)), self.size)
        self.first = np.cumsum(self.size) - self.size  # each unit's first person
        self.rank = np.arange(n) - self.first[self.unit]  # place within the unit
        self.half_width = 0.5 * (self.size - 1) * spec.group_spacing_m
        self.unit_speed = (np.minimum.reduceat(self.desired_speed, self.first)
                           if n else np.zeros(0))
        self.place = np.zeros(n)  # offset across the walking direction, m (left positive)
        self.grouped = bool((self.size > 1).any())
        # Abreast (0) to single file (pi/2, the left end last): how far each unit's line
        # has swung back because it is held up, and for how long it has been.
        self.file_angle = np.zeros(len(self.size))
        self.held_up_s = np.zeros(len(self.size))

    def _start_positions(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Random points on the graph's edges (length-weighted), one per unit, each
        heading to a random end of its edge; a group's members stand abreast across the
        edge.  Everyone is at least START_SEPARATION_M from other units' people, and a
        group's width (bodies included) is on the walkable area."""
        a, b = self.waypoints[self.edges[:, 0]], self.waypoints[self.edges[:, 1]]
        length = np.linalg.norm(b - a, axis=1)
        m = max(40 * n, 200)
        edge = self.rng.choice(len(self.edges), size=m, p=length / length.sum())
        t = self.rng.random(m)[:, None]
        candidates = a[edge] + t * (b[edge] - a[edge])
        across = self._left(self._unit(b - a))[edge]
        units, hw = len(self.size), self.half_width
        sides = np.array([-1.0, 1.0])  # the outer bodies' far sides
        chosen: list[int] = []
        for i in range(m):  # greedy thinning; runs once, over candidates
            u = len(chosen)
            if u == units:
                break
            if chosen and np.min(np.linalg.norm(candidates[chosen] - candidates[i], axis=1)
                                 - hw[:u]) < START_SEPARATION_M + hw[u]:
                continue
            if self.size[u] > 1:
                offsets = np.concatenate([(np.arange(self.size[u]) - 0.5 * (self.size[u] - 1))
                                          * self.spec.group_spacing_m,
                                          sides * (hw[u] + self.spec.radius)])
                if not self.site.is_walkable(candidates[i] + offsets[:, None]
                                             * across[i]).all():
                    continue
            chosen.append(i)
        if len(chosen) < units:
            raise SiteError(f"{self.site.name}: pedestrians.count: cannot place {n} people "
                            f"{START_SEPARATION_M:g} m apart on the waypoint graph")
        idx = np.asarray(chosen, dtype=int)
        forward = self.rng.random(units) < 0.5
        ends = self.edges[edge[idx]]
        target = np.where(forward, ends[:, 1], ends[:, 0])
        prev = np.where(forward, ends[:, 0], ends[:, 1])
        offset = (self.rank - 0.5 * (self.size[self.unit] - 1)) * self.spec.group_spacing_m
        pos = candidates[idx][self.unit] + offset[:, None] * across[idx][self.unit]
        return pos, prev, target

    def _start_stands_and_walks(self) -> None:
        """Stand and walk timers: standing_fraction of the units stand at the start
        (facing anywhere), the others walk for an exponential time before their first
        stop.  Random numbers are drawn only for features that are on."""
        spec, units, n = self.spec, len(self.size), len(self.unit)
        self.stops = spec.stop_rate_per_min > 0 or spec.standing_fraction > 0
        self.standing = np.zeros(units, dtype=bool)
        self.resuming = np.zeros(units, dtype=bool)  # stand over, turning to walk on
        self.stand_left = np.zeros(units)
        self.walk_left = self._walk_times(units)
        self.facing = np.zeros(n)
        self.facing_goal = np.zeros(n)
        self.turn_left = np.zeros(n)
        self.settled = np.zeros(n, dtype=bool)  # came to rest since the stand began ...
        self.spot = np.zeros((n, 2))            # ... here
        if spec.standing_fraction > 0:
            start = np.flatnonzero(self.rng.random(units) < spec.standing_fraction)
            members = np.isin(self.unit, start)
            self._start_stands(start, self.rng.uniform(-np.pi, np.pi, members.sum()))
            self.settled[members], self.spot[members] = True, self.pos[members]

    def _walk_times(self, k: int) -> np.ndarray:
        """Walking time until the next stop of ``k`` units: exponential (a Poisson stop
        rate), never when stop_rate_per_min is 0."""
        if self.spec.stop_rate_per_min == 0:
            return np.full(k, np.inf)
        return self.rng.exponential(60.0 / self.spec.stop_rate_per_min, k)

    # -- helpers --------------------------------------------------------------------------
    @staticmethod
    def _unit(v: np.ndarray) -> np.ndarray:
        return v / np.maximum(np.hypot(v[..., 0], v[..., 1]), 1e-9)[..., None]

    @staticmethod
    def _left(direction: np.ndarray) -> np.ndarray:
        """Unit directions turned 90 degrees counter-clockwise (across the walking way)."""
        return np.column_stack([-direction[:, 1], direction[:, 0]])

    @staticmethod
    def _wrapped(angle: np.ndarray) -> np.ndarray:
        return (angle + np.pi) % (2 * np.pi) - np.pi

    def _centres(self) -> np.ndarray:
        """(units, 2) mean position of each unit's members."""
        k = len(self.size)
        return np.column_stack([np.bincount(self.unit, self.pos[:, 0], k),
                                np.bincount(self.unit, self.pos[:, 1], k)]) / self.size[:, None]

    def _jittered(self, wp: np.ndarray, half_width: np.ndarray) -> np.ndarray:
        """Target points scattered around waypoints (less so for wide groups, whose
        outer members would otherwise brush the border), falling back to the waypoint
        itself where the scattered point is not walkable."""
        k = len(wp)
        r = np.maximum(TARGET_JITTER_M - half_width, 0.0) * np.sqrt(self.rng.random(k))
        a = self.rng.uniform(0, 2 * np.pi, k)
        point = self.waypoints[wp] + np.column_stack([r * np.cos(a), r * np.sin(a)])
        ok = self.site.is_walkable(point)
        return np.where(ok[:, None], point, self.waypoints[wp])

    def _assign_places(self, changed: np.ndarray) -> None:
        """Places across the new walking direction for the members of the ``changed``
        units (mask), in the order they already stand across it, so a group turning a
        corner or back never walks through itself."""
        if not (changed & (self.size > 1)).any():
            return
        centre = self._centres()
        left = self._left(self._unit(self.target - centre))
        side = np.einsum("ij,ij->i", self.pos - centre[self.unit], left[self.unit])
        order = np.lexsort((side, self.unit))
        rank = np.empty(len(order), dtype=int)
        rank[order] = np.arange(len(order)) - self.first[self.unit[order]]
        offset = (rank - 0.5 * (self.size[self.unit] - 1)) * self.spec.group_spacing_m
        members = changed[self.unit]
        self.place[members] = offset[members]

    def _arrive(self, among: np.ndarray) -> None:
        """The units ``among`` (mask) whose centre reached its target choose the next."""
        gap = self.target - self._centres()
        arrived = np.flatnonzero((np.hypot(gap[:, 0], gap[:, 1]) < ARRIVE_RADIUS_M) & among)
        if len(arrived):
            self._next_waypoints(arrived)

    def _next_waypoints(self, who: np.ndarray) -> None:
        """Random-walk choice for the units ``who`` that reached their targets."""
        current, prev = self.target_wp[who], self.prev_wp[who]
        candidates = self.neighbours[current]
        valid = candidates >= 0
        onward = valid & (candidates != prev[:, None])
        allowed = np.where(onward.any(axis=1, keepdims=True), onward, valid)
        draw = self.rng.random(len(who)) * allowed.sum(axis=1)
        pick = np.argmax(np.cumsum(allowed, axis=1) > draw[:, None], axis=1)
        self.prev_wp[who] = current
        self.target_wp[who] = candidates[np.arange(len(who)), pick]
        self._retarget(who)

    def _retarget(self, who: np.ndarray) -> None:
        self.target[who] = self._jittered(self.target_wp[who], self.half_width[who])
        changed = np.zeros(len(self.size), dtype=bool)
        changed[who] = True
        self._assign_places(changed)

    # -- crowd behaviour ------------------------------------------------------------------
    def _start_stands(self, who: np.ndarray, facing: np.ndarray) -> None:
        """Units ``who`` stop for a uniform time; their members (in order) face
        ``facing`` and start their turning timers."""
        self.standing[who] = True
        self.stand_left[who] = self.rng.uniform(self.spec.stand_time_min_s,
                                                self.spec.stand_time_max_s, len(who))
        members = np.isin(self.unit, who)
        self.facing[members] = self.facing_goal[members] = facing
        self.settled[members] = False
        self.turn_left[members] = self.rng.exponential(STAND_TURN_INTERVAL_S, members.sum())

    def _end_stands(self, who: np.ndarray) -> None:
        """Units ``who`` have stood long enough: some turn back toward the waypoint they
        came from; all turn to face their target before walking on.  A target reached
        while standing (people come to rest a little ahead) is passed first, so nobody
        turns to face a point they are standing on."""
        ending = np.zeros(len(self.size), dtype=bool)
        ending[who] = True
        self._arrive(ending)
        back = who[self.rng.random(len(who)) < self.spec.turn_back_probability]
        if len(back):
            self.prev_wp[back], self.target_wp[back] = \
                self.target_wp[back].copy(), self.prev_wp[back].copy()
            self._retarget(back)
            self._arrive(ending)
        self.resuming[who] = True
        way = self.target - self._centres()
        members = np.flatnonzero(np.isin(self.unit, who))
        unit = self.unit[members]
        self.facing_goal[members] = np.arctan2(way[unit, 1], way[unit, 0])

    def _update_stands(self) -> None:
        """One substep of the stop / stand / turn / walk-on cycle (vectorized; random
        numbers only when something happens)."""
        dt = self.dt
        self.walk_left[~self.standing] -= dt
        stopping = np.flatnonzero(~self.standing & (self.walk_left <= 0))
        if len(stopping):
            members = np.isin(self.unit, stopping)  # facing the way they walked
            self._start_stands(stopping, np.arctan2(self.smoothed_vel[members, 1],
                                                    self.smoothed_vel[members, 0]))
        idle = self.standing & ~self.resuming  # standing, not yet turning to walk on
        self.stand_left[idle] -= dt
        ending = np.flatnonzero(idle & (self.stand_left <= 0))
        if len(ending):
            self._end_stands(ending)
        idle_person = (self.standing & ~self.resuming)[self.unit]
        self.turn_left[idle_person] -= dt
        turning = np.flatnonzero(idle_person & (self.turn_left <= 0))
        if len(turning):
            self.facing_goal[turning] = self.rng.uniform(-np.pi, np.pi, len(turning))
            self.turn_left[turning] = self.rng.exponential(STAND_TURN_INTERVAL_S, len(turning))
        standing = self.standing[self.unit]
        resting = standing & ~self.settled & (np.hypot(self.vel[:, 0], self.vel[:, 1])
                                              < SETTLED_M_S)
        self.settled |= resting
        self.spot[resting] = self.pos[resting]
        error = self._wrapped(self.facing_goal - self.facing)
        turn = np.clip(error, -TURN_RATE_RAD_S * dt, TURN_RATE_RAD_S * dt)
        self.facing = np.where(standing, self._wrapped(self.facing + turn), self.facing)
        facing_away = self.resuming[self.unit] & (np.abs(error - turn) > RESUME_ALIGN_RAD)
        ready = self.resuming & (np.bincount(self.unit, facing_away, len(self.size)) == 0)
        if ready.any():
            self.standing[ready] = self.resuming[ready] = False
            self.walk_left[ready] = self._walk_times(int(ready.sum()))
            # the heading follows the walk from here, not the shuffle of the stand
            self.smoothed_vel[ready[self.unit]] = 0.0

    def _update_formations(self) -> None:
        """Groups held up (their centre making less than HELD_UP_PROGRESS of their speed
        toward the target for HELD_UP_S, as when two wide groups meet on a path) swing
        from abreast into single file within FILE_TIME_S, and back once moving."""
        k = len(self.size)
        centre_vel = np.column_stack([np.bincount(self.unit, self.vel[:, 0], k),
                                      np.bincount(self.unit, self.vel[:, 1], k)]) \
            / self.size[:, None]
        way = self._unit(self.target - self._centres())
        progress = np.einsum("ij,ij->i", centre_vel, way) / self.unit_speed
        held_up = (progress < HELD_UP_PROGRESS) & ~self.standing
        self.held_up_s = np.where(held_up, self.held_up_s + self.dt, 0.0)
        swing = np.where(self.held_up_s > HELD_UP_S, 1 / FILE_TIME_S, -1 / REFORM_TIME_S)
        self.file_angle = np.clip(self.file_angle + swing * (np.pi / 2) * self.dt,
                                  0.0, np.pi / 2)

    def _desired_velocity(self) -> np.ndarray:
        """Where each person wants to go: toward the unit's target at its speed (none
        while standing), corrected toward the person's place beside the unit's centre
        (for someone alone that is where they are).  A standing unit so comes to rest by
        relaxation alone, as one body, its members keeping their places, and then
        holds that spot against passers-by.  Capped at MAX_SPEED_FACTOR times the
        unit's speed."""
        centre = self._centres()
        way = self._unit(self.target - centre)[self.unit]
        speed = self.unit_speed[self.unit]
        pace = np.where(self.standing[self.unit], 0.0, speed)
        angle = self.file_angle[self.unit][:, None]
        across = np.cos(angle) * self._left(way) - np.sin(angle) * way
        place = centre[self.unit] + self.place[:, None] * across
        planted = self.standing[self.unit] & self.settled
        desired = (pace[:, None] * way + GROUP_GAIN_PER_S * (place - self.pos)
                   + STAND_GAIN_PER_S * planted[:, None] * (self.spot - self.pos))
        norm = np.hypot(desired[:, 0], desired[:, 1])
        return desired * np.minimum(1.0, MAX_SPEED_FACTOR * speed
                                    / np.maximum(norm, 1e-9))[:, None]

    # -- dynamics -------------------------------------------------------------------------
    def _acceleration(self) -> np.ndarray:
        accel = (self._desired_velocity() - self.vel) / RELAXATION_S
        wall_dist, wall_normal = self.border.lookup(self.pos)
        accel += (WALL_STRENGTH * np.exp((self.radii - wall_dist) / WALL_RANGE_M))[:, None] \
            * wall_normal
        if self.repulsion and len(self.pos) > 1:
            # Pairwise terms on (n, n) component arrays; row i collects forces on i.
            dx = self.pos[:, 0, None] - self.pos[None, :, 0]
            dy = self.pos[:, 1, None] - self.pos[None, :, 1]
            dist = np.sqrt(dx * dx + dy * dy)
            np.fill_diagonal(dist, np.inf)
            inv = 1.0 / dist
            gap = self.radii[:, None] + self.radii[None, :] - dist
            heading = self._unit(self.vel)
            # cos of the angle between my heading and the direction to the other person
            ahead = -(dx * heading[:, 0, None] + dy * heading[:, 1, None]) * inv
            weight = ANISOTROPY + (1 - ANISOTROPY) * 0.5 * (1 + ahead)
            magnitude = (PED_STRENGTH * weight * np.exp(gap / PED_RANGE_M)
                         + BODY_STIFFNESS * np.maximum(gap, 0.0)) * inv
            accel[:, 0] += (magnitude * dx).sum(axis=1)
            accel[:, 1] += (magnitude * dy).sum(axis=1)
        return accel

    def _substep(self) -> None:
        dt = self.dt
        if self.stops:
            self._update_stands()
        vel = self.vel + dt * self._acceleration()
        speed = np.hypot(vel[:, 0], vel[:, 1])
        cap = MAX_SPEED_FACTOR * self.desired_speed
        vel *= (np.minimum(speed, cap) / np.maximum(speed, 1e-9))[:, None]
        # Hard constraint: a move that would leave the walkable area slides along the
        # border (keep the axis that stays inside) or is cancelled.
        new = self.pos + dt * vel
        n = len(new)
        trial = np.empty((3, n, 2))
        trial[0], trial[1], trial[2] = new, self.pos, self.pos
        trial[1, :, 0], trial[2, :, 1] = new[:, 0], new[:, 1]
        ok, x_only, y_only = self.site.is_walkable(trial)
        keep_x = ok | x_only
        keep_y = ok | (~x_only & y_only)
        vel = vel * np.column_stack([keep_x, keep_y])
        self.pos = self.pos + dt * vel
        self.vel = vel
        self.smoothed_vel += (dt / HEADING_TAU_S) * (vel - self.smoothed_vel)
        if self.grouped:
            self._update_formations()
        self._arrive(~self.standing)

    def step(self) -> GroundTruth:
        """Ground truth of the next frame; the first call returns the initial state."""
        if self.frame > 0:
            for _ in range(self.substeps):
                self._substep()
        truth = GroundTruth(
            frame=self.frame, time=self.frame * self.frame_dt, ids=self.ids.copy(),
            positions=_ground(self.pos), velocities=self.vel.copy(),
            headings=np.where(self.standing[self.unit], self.facing,
                              np.arctan2(self.smoothed_vel[:, 1], self.smoothed_vel[:, 0])),
            radii=self.radii.copy(), heights=self.heights.copy(), classes=self.classes.copy())
        self.frame += 1
        return truth


class TrajectoryReplay:
    """Pedestrians replayed from recorded trajectories at the site's frame rate.

    Two formats (``[pedestrians] trajectory_format``): a CSV ``frame,id,x,y`` whose frames
    are the site's, or the ETH / UCY ``obsmat.txt`` (:func:`read_obsmat`), annotated at
    ``trajectory_rate_hz`` and resampled here.  Recorded positions are placed in the
    site by ``trajectory_rotation_deg`` and ``trajectory_offset``.  Positions are
    linearly interpolated between the rows of each id (a person exists from its first to
    its last row), velocities are central differences and headings follow the velocity
    (held while standing still).  Heights and classes are random by the generator, as
    the files only have positions.
    """

    HEADER = ["frame", "id", "x", "y"]

    def __init__(self, site: Site, rng: np.random.Generator):
        path = site.trajectory_path()
        if path is None:
            raise ValueError("site has simulated pedestrians; use Walkers")
        spec = site.pedestrians
        self.frame_dt = 1.0 / site.frame_rate_hz
        if spec.trajectory_format == "obsmat":
            seconds, ids, xy = read_obsmat(path, spec.trajectory_rate_hz)
            frames = seconds * site.frame_rate_hz
        else:
            frames, ids, xy = self._read(path)
        xy = placed(xy, spec.trajectory_rotation_deg, spec.trajectory_offset)
        self.person_ids, col = np.unique(ids, return_inverse=True)
        n, total = len(self.person_ids), int(np.floor(frames.max())) + 1
        self.pos = np.full((total, n, 2), np.nan)
        self.vel = np.zeros((total, n, 2))
        self.heading = np.zeros((total, n))
        grid = np.arange(total)
        for j in range(n):  # once per person at load time
            rows = np.flatnonzero(col == j)
            order = rows[np.argsort(frames[rows])]
            f, p = frames[order], xy[order]
            span = grid[int(np.ceil(f[0])):int(np.floor(f[-1])) + 1]
            if not len(span):  # seen only between two of the site's frames
                continue
            track = np.column_stack([np.interp(span, f, p[:, 0]), np.interp(span, f, p[:, 1])])
            self.pos[span, j] = track
            if len(span) > 1:
                v = np.gradient(track, axis=0) / self.frame_dt
                self.vel[span, j] = v
                moving = np.hypot(v[:, 0], v[:, 1]) > 0.05
                angle = np.arctan2(v[:, 1], v[:, 0])
                # hold the last heading while standing (first moving heading before that)
                last = np.maximum.accumulate(np.where(moving, np.arange(len(span)), -1))
                first = int(np.argmax(moving)) if moving.any() else 0
                self.heading[span, j] = angle[np.where(last >= 0, last, first)]
        self.radii = np.full(n, spec.radius)
        self.heights = rng.uniform(spec.height_min, spec.height_max, n)
        self.classes = rng.integers(0, spec.classes, n).astype(np.int64)
        self.frame = 0

    def _read(self, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
        if not rows or [c.strip() for c in rows[0]] != self.HEADER:
            raise SiteError(f"{path}: header should be {','.join(self.HEADER)}")
        try:
            table = np.asarray(rows[1:], dtype=float).reshape(-1, 4)
        except ValueError:
            raise SiteError(f"{path}: every row needs four numbers frame,id,x,y") from None
        if len(table) == 0 or (table[:, :2] < 0).any():
            raise SiteError(f"{path}: needs at least one row, non-negative frames and ids "
                            "(-1 marks false positives downstream)")
        return table[:, 0].astype(int), table[:, 1].astype(np.int64), table[:, 2:]

    def step(self) -> GroundTruth:
        """Ground truth of the next frame (nobody once the file has ended)."""
        f = self.frame
        if f < len(self.pos):
            here = ~np.isnan(self.pos[f, :, 0])
            xy, vel, heading = self.pos[f, here], self.vel[f, here], self.heading[f, here]
        else:
            here = np.zeros(len(self.person_ids), dtype=bool)
            xy, vel, heading = np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        self.frame += 1
        return GroundTruth(frame=f, time=f * self.frame_dt, ids=self.person_ids[here],
                           positions=_ground(xy), velocities=vel, headings=heading,
                           radii=self.radii[here], heights=self.heights[here],
                           classes=self.classes[here])


def read_obsmat(path: Path, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seconds since the first annotation, ids, ground xy) of an ETH / UCY ``obsmat.txt``.

    Rows are ``frame id pos_x pos_z pos_y v_x v_z v_y`` (z is up and always 0).  The frame
    numbers are the video's, one annotation every few of them (6 for ETH, 10 for UCY);
    that step is the smallest gap between two annotations of one person, and one step is
    ``1 / rate_hz`` seconds.  The file's velocities are dropped: the replay takes them
    from the resampled positions, like a CSV's."""
    try:
        with warnings.catch_warnings():  # an empty file is refused below, by name
            warnings.simplefilter("ignore", UserWarning)
            table = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as exc:
        raise SiteError(f"{path}: not an obsmat.txt of numbers ({exc})") from None
    if len(table) == 0:
        raise SiteError(f"{path}: no rows")
    if table.shape[1] != 8:
        raise SiteError(f"{path}: obsmat rows need 8 numbers (frame id x z y vx vz vy), "
                        f"got {table.shape[1]}")
    if not np.isfinite(table).all() or (table[:, :2] < 0).any():
        raise SiteError(f"{path}: frames and ids must be non-negative, positions finite")
    frames, ids = table[:, 0], table[:, 1].astype(np.int64)
    order = np.lexsort((frames, ids))
    gaps = np.diff(frames[order])[np.diff(ids[order]) == 0]
    gaps = gaps[gaps > 0]
    step = gaps.min() if len(gaps) else 1.0
    seconds = (frames - frames.min()) / step / rate_hz
    return seconds, ids, table[:, [2, 4]]


def placed(xy: np.ndarray, rotation_deg: float, offset) -> np.ndarray:
    """Recorded ground positions (n, 2) put into the site: rotated about the origin by
    ``rotation_deg`` (counter-clockwise), then moved by ``offset``."""
    a = np.radians(rotation_deg)
    turn = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return xy @ turn.T + np.asarray(offset, dtype=float)


def make_pedestrians(site: Site, rng: np.random.Generator) -> Walkers | TrajectoryReplay:
    """The pedestrian source the site asks for."""
    return TrajectoryReplay(site, rng) if site.pedestrians.trajectory_file else Walkers(site, rng)
