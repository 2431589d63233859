"""Pedestrians: realistic speeds, stay on the walkable area, avoid each other, and are
reproducible by seed; trajectory replay interpolates a CSV or an ETH / UCY obsmat.txt."""

from pathlib import Path

import numpy as np
import pytest

from sim_bridge.site import SiteError, load_site
from sim_bridge.walkers import TrajectoryReplay, Walkers, make_pedestrians
from shared_data import shared


def with_count(name: str, count: int):
    site = load_site(name)
    return site.model_copy(update={"pedestrians": site.pedestrians.model_copy(
        update={"count": count})})


def run(site, seed=0, frames=400, **kw):
    walkers = Walkers(site, np.random.default_rng(seed), **kw)
    return [walkers.step() for _ in range(frames)]


def pair_distances(truths):
    pos = np.stack([t.positions[:, :2] for t in truths])
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    iu = np.triu_indices(pos.shape[1], 1)
    return d[:, iu[0], iu[1]]


@pytest.mark.parametrize("name", ["street-sparse", "font-sparse"])
def test_speeds_and_walkable(name):
    site = load_site(name)
    walkers = Walkers(site, np.random.default_rng(0))
    truths = [walkers.step() for _ in range(400)]
    speeds = np.stack([np.linalg.norm(t.velocities, axis=1) for t in truths])
    # everyone walks at about their desired speed (slowing only to turn) ...
    assert np.allclose(speeds.mean(axis=0), walkers.desired_speed, atol=0.1)
    pos = np.stack([t.positions for t in truths])
    assert site.is_walkable(pos[..., :2]).all()
    assert (pos[..., 2] == 0).all()
    # people actually travel the graph, not just oscillate
    assert np.ptp(pos[..., 0], axis=0).max() > 30


def test_start_and_attributes():
    site = with_count("street", 40)
    walkers = Walkers(site, np.random.default_rng(3))
    # ... and desired speeds are N(1.3, 0.15)
    assert walkers.desired_speed.mean() == pytest.approx(1.3, abs=0.07)
    assert walkers.desired_speed.std() == pytest.approx(0.15, abs=0.05)
    first = walkers.step()
    assert first.frame == 0 and first.time == 0.0
    assert pair_distances([first]).min() >= 1.0
    assert ((first.heights >= 1.6) & (first.heights <= 1.95)).all()
    assert set(first.classes.tolist()) <= set(range(6)) and first.classes.dtype == np.int64
    assert first.ids.tolist() == list(range(40))
    assert np.allclose(first.radii, 0.3)


def test_collision_avoidance():
    site = with_count("street", 40)
    with_forces = pair_distances(run(site, frames=300))
    without = pair_distances(run(site, frames=300, repulsion=False))
    contact = 2 * 0.3
    assert (with_forces < contact).mean() < 0.5 * (without < contact).mean()
    assert (with_forces < contact).mean() < 2e-3
    assert with_forces.min() > 0.3


def test_heading_follows_walking_direction():
    truths = run(load_site("street-sparse"), frames=60)
    t = truths[-1]
    moving = np.linalg.norm(t.velocities, axis=1) > 0.8
    walk = np.arctan2(t.velocities[moving, 1], t.velocities[moving, 0])
    diff = np.angle(np.exp(1j * (t.headings[moving] - walk)))
    assert np.median(np.abs(diff)) < 0.3


def test_deterministic_by_seed():
    site = load_site("street-busy")
    a, b, c = run(site, 7, 50), run(site, 7, 50), run(site, 8, 50)
    assert all(np.array_equal(x.positions, y.positions) for x, y in zip(a, b))
    assert not np.array_equal(a[-1].positions, c[-1].positions)



def test_trajectory_replay(tmp_path: Path):
    (tmp_path / "walks.csv").write_text(
        "frame,id,x,y\n0,5,10,2\n4,5,14,2\n2,9,30,3\n3,9,30,4\n")
    (tmp_path / "replay.toml").write_text(
        'base = "street"\n[pedestrians]\ntrajectory_file = "walks.csv"\n')
    site = load_site(tmp_path / "replay.toml")
    replay = make_pedestrians(site, np.random.default_rng(0))
    assert isinstance(replay, TrajectoryReplay)
    truths = [replay.step() for _ in range(6)]
    assert truths[0].ids.tolist() == [5]
    assert truths[2].ids.tolist() == [5, 9]
    assert truths[1].positions[0].tolist() == [11.0, 2.0, 0.0]
    assert np.allclose(truths[1].velocities[0], [4.0, 0.0])  # 1 m per frame at 4 Hz
    assert truths[1].headings[0] == pytest.approx(0.0)
    assert truths[3].headings[1] == pytest.approx(np.pi / 2)
    assert truths[5].ids.size == 0
    again = make_pedestrians(site, np.random.default_rng(0)).step()
    assert again.heights.tolist() == truths[0].heights.tolist()


def obsmat_site(tmp_path: Path, rows: str, placing: str = "") -> Path:
    (tmp_path / "obsmat.txt").write_text(rows)
    (tmp_path / "eth.toml").write_text(
        'base = "street"\n[pedestrians]\ntrajectory_file = "obsmat.txt"\n'
        'trajectory_format = "obsmat"\n' + placing)
    return tmp_path / "eth.toml"


def test_obsmat_is_resampled_to_the_site_rate_and_placed(tmp_path: Path):
    # id 1 annotated every 6 video frames (0.4 s at 2.5 Hz) walking +1 m per annotation;
    # id 2 appears one annotation later.  The street runs at 4 Hz: 0.25 s a frame.
    rows = ("0 1 0.0 0 0.0 2.5 0 0\n6 1 1.0 0 0.0 2.5 0 0\n12 1 2.0 0 0.0 2.5 0 0\n"
            "6 2 5.0 0 1.0 0 0 0\n12 2 5.0 0 2.0 0 0 0\n")
    site = load_site(obsmat_site(tmp_path, rows, "trajectory_offset = [40.0, 10.0]\n"
                                                 "trajectory_rotation_deg = 90.0\n"))
    replay = make_pedestrians(site, np.random.default_rng(0))
    truths = [replay.step() for _ in range(5)]
    assert truths[0].ids.tolist() == [1]
    assert truths[2].ids.tolist() == [1, 2]  # 0.5 s: after id 2's first annotation (0.4 s)
    # 0.25 s is 0.625 of the first 0.4 s step: x = 0.625 m, turned 90 degrees to +y
    assert np.allclose(truths[1].positions[0], [40.0, 10.625, 0.0])
    assert np.allclose(truths[1].velocities[0], [0.0, 2.5])  # 1 m per 0.4 s, along +y
    assert truths[1].headings[0] == pytest.approx(np.pi / 2)
    assert [len(t.ids) for t in truths[3:]] == [2, 0]  # the file ends at 0.8 s


def test_ucy_step_of_ten_frames_is_read_from_the_file(tmp_path: Path):
    rows = "100 3 0.0 0 0.0 0 0 0\n110 3 4.0 0 0.0 0 0 0\n"  # one step = 0.4 s
    replay = make_pedestrians(load_site(obsmat_site(tmp_path, rows)), np.random.default_rng(0))
    assert replay.pos.shape[0] == 2  # 0 and 0.25 s; the file ends at 0.4 s
    assert np.allclose(replay.vel[0, 0], [10.0, 0.0])


@pytest.mark.parametrize("rows, reason", [
    ("", "no rows"),
    ("1 2 3\n", "need 8 numbers"),
    ("0 1 a 0 0 0 0 0\n", "not an obsmat.txt of numbers"),
    ("-6 1 0 0 0 0 0 0\n", "non-negative"),
])
def test_a_bad_obsmat_names_the_file(tmp_path: Path, rows, reason):
    site = load_site(obsmat_site(tmp_path, rows))
    with pytest.raises(SiteError, match=reason) as info:
        make_pedestrians(site, np.random.default_rng(0))
    assert str(tmp_path / "obsmat.txt") in str(info.value)


def test_seq_eth_replays_in_the_street_end_to_end(tmp_path: Path):
    from services.pipeline import run_scene
    obsmat = shared("trajectories/seq_eth/obsmat.txt")
    (tmp_path / "eth.toml").write_text(
        f'base = "street"\n[pedestrians]\ntrajectory_file = "{obsmat}"\n'
        'trajectory_format = "obsmat"\ntrajectory_offset = [40.0, 6.0]\n')
    site = load_site(tmp_path / "eth.toml")
    record = run_scene(site, "collaborative", 0, 160)
    ground = record.metrics["ground_plane"]
    assert ground["num_gt"] > 100  # the people of its first 40 s, on the ground plane
    assert ground["mota"] > 30 and ground["idf1"] > 50
