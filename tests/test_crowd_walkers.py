"""Crowd behaviour of the simulated walkers (the [pedestrians] crowd keys): groups walk
side by side and keep together, people and groups stop and stand, turn on the spot and
turn back; the defaults leave every site's walkers exactly as they were; bad keys are
one clear error line."""

import hashlib
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.site import load_site
from sim_bridge.walkers import TURN_RATE_RAD_S, Walkers

from site_files import assert_site_error, street_variant

STILL_M_S = 0.1  # slower than this counts as standing


def crowd_site(tmp_path: Path, base: str = "street", **keys):
    """The base scene with these [pedestrians] keys, loaded (and so validated) from a file."""
    body = "".join(f"{k} = {v}\n" for k, v in keys.items())
    path = tmp_path / "crowd.toml"
    path.write_text(f'base = "{base}"\n[pedestrians]\n{body}')
    return load_site(path)


def run(site, seed=0, frames=300):
    walkers = Walkers(site, np.random.default_rng(seed))
    truths = [walkers.step() for _ in range(frames)]
    pos = np.stack([t.positions[:, :2] for t in truths])
    vel = np.stack([t.velocities for t in truths])
    heading = np.stack([t.headings for t in truths])
    return walkers, pos, vel, heading


def run_with_stands(site, seed=0, frames=480):
    """Walkers, speeds, headings and who stands (by the walkers' own state) per frame."""
    walkers = Walkers(site, np.random.default_rng(seed))
    truths, standing = [], []
    for _ in range(frames):
        truths.append(walkers.step())
        standing.append(walkers.standing[walkers.unit].copy())
    speed = np.stack([np.linalg.norm(t.velocities, axis=1) for t in truths])
    return walkers, speed, np.stack([t.headings for t in truths]), np.stack(standing)


def stands(standing: np.ndarray):
    """(person, first frame, end frame) of each whole stand (not cut by the run's ends)."""
    out = []
    for j in range(standing.shape[1]):
        edges = np.diff(np.concatenate([[0], standing[:, j].astype(int), [0]]))
        out += [(j, a, b) for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))
                if a > 0 and b < len(standing)]
    return out


def still_runs(speed: np.ndarray, frame_dt: float):
    """(person, first frame, end frame) of each stand: speed below STILL_M_S, gaps of up
    to a second (a bump by a passer-by) bridged, at least 2 s long (longer than a
    walker's hold-ups), inside the run (not cut by its first or last frame)."""
    runs = []
    for j in range(speed.shape[1]):
        still = speed[:, j] < STILL_M_S
        edges = np.diff(np.concatenate([[0], still.astype(int), [0]]))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        merged: list[list[int]] = []
        for a, b in zip(starts, ends):
            if merged and a - merged[-1][1] <= 4:
                merged[-1][1] = b
            else:
                merged.append([a, b])
        runs += [(j, a, b) for a, b in merged
                 if (b - a) * frame_dt >= 2.0 and a > 0 and b < len(speed)]
    return runs


def digest(walkers: Walkers, frames: int) -> str:
    """sha256 (16 hex digits) of the ground truth of the first frames, micrometres and
    microradians as integers, so the last bits of floating-point arithmetic on
    another machine cannot change it."""
    h = hashlib.sha256()
    for _ in range(frames):
        t = walkers.step()
        for a in (t.positions[:, :2], t.velocities, t.headings, t.heights, t.classes):
            h.update(np.round(np.asarray(a, float) * 1e6).astype(np.int64).tobytes())
    return h.hexdigest()[:16]


# Digests of 120 frames computed with this same function by the walkers as they were
# before the crowd keys existed (commit ada1190), so any change to the default walkers'
# random draws or dynamics shows here.
BEFORE_CROWD_KEYS = {("street-busy", 0): "6376bb2ad1b2ff66",
                     ("font-busy", 1): "55fe7aa8d0580464",
                     ("street-crowd", 2): "3056082891576b05"}


@pytest.mark.parametrize("name, seed", list(BEFORE_CROWD_KEYS))
def test_default_sites_walk_exactly_as_before(name, seed):
    walkers = Walkers(load_site(name), np.random.default_rng(seed))
    assert digest(walkers, 120) == BEFORE_CROWD_KEYS[(name, seed)]


def test_crowd_keys_at_their_defaults_change_nothing(tmp_path):
    site = crowd_site(tmp_path, "street-busy", group_fraction=0.0, group_size_min=2,
                      group_size_max=4, group_spacing_m=0.8, stop_rate_per_min=0.0,
                      stand_time_min_s=5.0, stand_time_max_s=30.0,
                      turn_back_probability=0.0, standing_fraction=0.0)
    walkers = Walkers(site, np.random.default_rng(0))
    assert digest(walkers, 120) == BEFORE_CROWD_KEYS[("street-busy", 0)]


def test_groups_walk_side_by_side_and_keep_together(tmp_path):
    site = crowd_site(tmp_path, count=15, group_fraction=0.6)
    walkers, pos, vel, _ = run(site)
    sizes = walkers.size[walkers.size > 1]
    # 0.6 of 15 is 9 people in groups of 2-4, but for one left alone by the draw
    assert sizes.sum() in (8, 9) and ((sizes >= 2) & (sizes <= 4)).all()
    grouped = np.flatnonzero(walkers.size[walkers.unit] > 1)
    mates = walkers.unit[grouped][:, None] == walkers.unit[grouped][None, :]
    np.fill_diagonal(mates, False)
    gaps = np.linalg.norm(pos[:, grouped, None] - pos[:, None, grouped], axis=-1)
    nearest_mate = np.where(mates, gaps, np.inf).min(axis=2)  # (frames, members)
    assert (nearest_mate < 2.0).mean() > 0.99
    assert 0.7 <= np.median(nearest_mate) <= 1.0  # group_spacing_m = 0.8 against the forces
    # across the group's walking direction, not along it
    unit = walkers.unit[grouped]
    centre = np.stack([np.stack([np.bincount(unit, p[grouped, k]) for k in (0, 1)], -1)
                       for p in pos])[:, unit] / walkers.size[unit][None, :, None]
    way = np.stack([np.stack([np.bincount(unit, v[grouped, k]) for k in (0, 1)], -1)
                    for v in vel])[:, unit]
    way /= np.maximum(np.linalg.norm(way, axis=-1, keepdims=True), 1e-9)
    offset = pos[:, grouped] - centre
    along = np.abs(np.einsum("fmi,fmi->fm", offset, way))
    across = np.abs(offset[..., 0] * way[..., 1] - offset[..., 1] * way[..., 0])
    assert across.mean() > 3 * along.mean()


def test_a_member_that_falls_behind_catches_up(tmp_path):
    site = crowd_site(tmp_path, count=2, group_fraction=1.0)
    walkers = Walkers(site, np.random.default_rng(4))
    walkers.step()
    way = walkers.target[0] - walkers.pos.mean(axis=0)
    behind = walkers.pos[1] - 2.5 * way / np.linalg.norm(way)
    assert site.is_walkable(behind[None])[0]
    walkers.pos[1] = behind
    truths = [walkers.step() for _ in range(24)]  # 6 s
    speed = np.stack([np.linalg.norm(t.velocities, axis=1) for t in truths])
    assert speed[:8, 1].mean() > speed[:8, 0].mean() + 0.2  # it hurries, the other waits
    assert np.linalg.norm(truths[-1].positions[0] - truths[-1].positions[1]) < 1.2


def test_people_and_groups_stop_and_stand(tmp_path):
    site = crowd_site(tmp_path, count=15, group_fraction=0.6, stop_rate_per_min=3.0,
                      stand_time_min_s=5.0, stand_time_max_s=10.0, standing_fraction=0.3)
    walkers, speed, _, standing = run_with_stands(site)
    assert (speed < STILL_M_S).mean() > 0.1
    _, _, plain_vel, _ = run(crowd_site(tmp_path, count=15, group_fraction=0.6), frames=480)
    assert (np.linalg.norm(plain_vel, axis=-1) < STILL_M_S).mean() < 0.03
    # stands last stand_time_min_s..max_s and then the time to turn to walk on (at most
    # pi / TURN_RATE_RAD_S); two of them merge when the walk between is under a frame
    dt = walkers.frame_dt
    seconds = np.array([(b - a) * dt for _, a, b in stands(standing)])
    assert len(seconds) >= 20
    assert np.mean((seconds >= 5.0 - dt) & (seconds <= 10.0 + np.pi / TURN_RATE_RAD_S + dt)) \
        > 0.95
    # and they stand still: after slowing down (about 1.3 s from walking pace to
    # STILL_M_S), below it but for a passer-by's bump
    settled = [speed[a + int(2 / dt):b, j] for j, a, b in stands(standing)]
    assert np.mean(np.concatenate(settled) < STILL_M_S) > 0.9
    # a group stands together: its members are still at the same frames
    for u in np.flatnonzero(walkers.size > 1):
        still = speed[:, walkers.unit == u] < STILL_M_S
        assert (still.all(axis=1) == still.any(axis=1)).mean() > 0.9


def test_standing_people_turn_on_the_spot(tmp_path):
    site = crowd_site(tmp_path, count=15, group_fraction=0.6, stop_rate_per_min=3.0,
                      stand_time_min_s=5.0, stand_time_max_s=10.0)
    walkers, _, heading, standing = run_with_stands(site)
    turned = [np.ptp(np.unwrap(heading[a:b, j])) for j, a, b in stands(standing)]
    # a new heading every STAND_TURN_INTERVAL_S or so: most stands see a turn
    assert len(turned) >= 20 and np.mean(np.array(turned) > 0.5) > 0.5
    # turning, not flipping: a standing person's heading moves at the turning speed
    both = standing[1:] & standing[:-1]
    step = np.abs(np.angle(np.exp(1j * np.diff(heading, axis=0))))
    assert step[both].max() <= TURN_RATE_RAD_S * walkers.frame_dt + 1e-9
    assert np.median(step[both]) < 0.01  # and stays put between turns


@pytest.mark.parametrize("probability, reversed_share", [(1.0, (0.7, 1.0)), (0.0, (0.0, 0.3))])
def test_turning_back_after_a_stand(tmp_path, probability, reversed_share):
    site = crowd_site(tmp_path, count=10, stop_rate_per_min=4.0, stand_time_min_s=2.0,
                      stand_time_max_s=4.0, turn_back_probability=probability)
    walkers, pos, vel, _ = run(site, frames=480)
    cosines = []
    for j, a, b in still_runs(np.linalg.norm(vel, axis=-1), walkers.frame_dt):
        if a >= 8 and b + 8 < len(pos):  # 2 s walked before and after
            before, after = pos[a, j] - pos[a - 8, j], pos[b + 8, j] - pos[b, j]
            cosines.append(before @ after / (np.linalg.norm(before) * np.linalg.norm(after)))
    assert len(cosines) >= 10
    low, high = reversed_share
    assert low <= np.mean(np.array(cosines) < -0.5) <= high


@pytest.mark.parametrize("base, contacts", [("street", 2e-3), ("font", 3e-3)])
def test_crowds_stay_on_the_walkable_area_and_apart(tmp_path, base, contacts):
    site = crowd_site(tmp_path, base, count=40, group_fraction=0.6, stop_rate_per_min=2.0,
                      turn_back_probability=0.3, standing_fraction=0.2)
    _, pos, _, _ = run(site)
    assert site.is_walkable(pos).all()
    iu = np.triu_indices(pos.shape[1], 1)
    gaps = np.linalg.norm(pos[:, iu[0]] - pos[:, iu[1]], axis=-1)
    # Bodies touch as rarely as test_walkers' 40 people on the street; on the font's
    # 4 m paths a group abreast or standing leaves passers-by less room, and the share
    # of touching pairs (there about 1e-3 without the crowd keys) about doubles.
    assert (gaps < 2 * 0.3).mean() < contacts
    assert gaps.min() > 0.3


def test_some_stand_from_the_first_frame(tmp_path):
    site = crowd_site(tmp_path, count=40, group_fraction=0.5, standing_fraction=0.5)
    walkers = Walkers(site, np.random.default_rng(0))
    speed = np.linalg.norm(walkers.step().velocities, axis=1)
    assert 0.2 < walkers.standing.mean() < 0.8  # of the people and groups
    standing = walkers.standing[walkers.unit]
    assert (speed[standing] < STILL_M_S).all() and (speed[~standing] > 0.5).all()


@pytest.mark.parametrize("body, key, reason", [
    ("stand_time_min_s = -1.0\n", "pedestrians.stand_time_min_s", "greater than or equal to 0"),
    ("stand_time_max_s = -1.0\n", "pedestrians.stand_time_max_s", "greater than or equal to 0"),
    ("stop_rate_per_min = -0.5\n", "pedestrians.stop_rate_per_min",
     "greater than or equal to 0"),
    ("stand_time_min_s = 20.0\nstand_time_max_s = 10.0\n", "pedestrians",
     "need stand_time_min_s <= stand_time_max_s"),
    ("group_size_min = 4\ngroup_size_max = 3\n", "pedestrians",
     "need group_size_min <= group_size_max"),
    ("group_size_min = 1\n", "pedestrians.group_size_min", "greater than or equal to 2"),
    ("group_fraction = 1.5\n", "pedestrians.group_fraction", "less than or equal to 1"),
    ("turn_back_probability = 2.0\n", "pedestrians.turn_back_probability",
     "less than or equal to 1"),
    ("standing_fraction = -0.1\n", "pedestrians.standing_fraction",
     "greater than or equal to 0"),
    ("group_spacing_m = 0.0\n", "pedestrians.group_spacing_m", "greater than 0"),
    ("group_fraction = 0.5\ngroup_spacing_m = 0.4\n", "pedestrians",
     "group_spacing_m 0.4 is less than a body's width (2 * radius = 0.6 m)"),
    ("group_fraction = 0.5\ngroup_size_max = 8\ngroup_spacing_m = 0.9\n", "pedestrians",
     "group_size_max, group_spacing_m: a group of 8 is 6.9 m wide"),
    ("count = 5\ngroup_fraction = 0.1\n", "pedestrians",
     "group_fraction 0.1 of count 5 puts 1 in groups, fewer than group_size_min = 2"),
])
def test_bad_crowd_keys_name_the_key(tmp_path, body, key, reason):
    assert_site_error(street_variant(tmp_path, "[pedestrians]\n" + body), key, reason)


def test_crowd_keys_are_refused_with_a_trajectory_file(tmp_path):
    (tmp_path / "walks.csv").write_text("frame,id,x,y\n0,1,10,2\n4,1,14,2\n")
    path = street_variant(tmp_path, '[pedestrians]\ntrajectory_file = "walks.csv"\n'
                                    "stop_rate_per_min = 1.0\ngroup_fraction = 0.5\n")
    assert_site_error(path, "pedestrians", "group_fraction, stop_rate_per_min: only for "
                                           "simulated walkers (count), not with a "
                                           "trajectory_file")
