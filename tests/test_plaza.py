"""The plaza crowd scenes: layout, the recorded crowd, monocular cameras, shared-data
names in site files, and the distributed tracker on a short crowd run."""

from pathlib import Path

import numpy as np
import pytest

from services.pipeline import run_scene
from shared_data import builtin_site, shared
from sim_bridge.site import PLAZA_SEQUENCES, SiteError, load_site, unseen_people
from sim_bridge.walkers import make_pedestrians


def test_the_ring_is_not_complete_and_the_complete_variant_is():
    ring, complete = load_site("plaza-50"), load_site("plaza-50-complete")
    cams = [c.id for c in ring.cameras]
    assert len(cams) == 6
    assert all(len(ring.neighbours_of(c)) == 2 for c in cams)
    assert all(sorted(complete.neighbours_of(c)) == sorted(set(cams) - {c}) for c in cams)
    assert complete.pedestrians == ring.pedestrians


def test_every_plaza_sequence_has_a_monocular_twin_with_the_same_people():
    for name in PLAZA_SEQUENCES:
        if name.endswith(("-monocular", "-complete", "-clean")):
            continue
        twin = builtin_site(f"{name}-monocular")
        site = builtin_site(name)
        assert site.sensor.depth and not twin.sensor.depth
        assert twin.pedestrians == site.pedestrians and twin.cameras == site.cameras


def test_a_graph_is_edges_or_complete(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('base = "plaza"\ngraph = "ring"\n')
    with pytest.raises(SiteError, match=r"bad.toml: graph: .*\"complete\""):
        load_site(path)


def test_shared_data_names_resolve_under_the_data_folder(tmp_path, monkeypatch):
    data = tmp_path / "data"
    (data / "walks").mkdir(parents=True)
    (data / "walks" / "two.csv").write_text("frame,id,x,y\n0,1,15,15\n1,1,15.5,15\n")
    site_file = tmp_path / "site.toml"
    site_file.write_text('base = "plaza"\nname = "mine"\n[pedestrians]\n'
                         'trajectory_file = "data:walks/two.csv"\n')
    monkeypatch.setenv("OMMATIDIA_DATA", str(data))
    assert load_site(site_file).trajectory_path() == data / "walks" / "two.csv"
    monkeypatch.setenv("OMMATIDIA_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(SiteError) as info:
        load_site(site_file)
    message = str(info.value)
    assert message.startswith(f"{site_file}: pedestrians.trajectory_file: ")
    assert "OMMATIDIA_DATA" in message and "\n" not in message


@pytest.mark.shared_data("trajectories/students01/obsmat.txt")
def test_the_recorded_crowd_is_placed_where_the_cameras_look():
    site = load_site("plaza-students01")
    people = make_pedestrians(site, np.random.default_rng(0))
    rows = []
    for _ in range(site.frames):
        truth = people.step()
        rows += [(truth.frame, i, x, y) for i, (x, y) in zip(truth.ids, truth.positions[:, :2])]
    rows = np.array(rows)
    unseen = unseen_people(site, rows[:, 0], rows[:, 1], rows[:, 2:])
    assert unseen["people"] > 350
    assert unseen["never_seen"] == 0 and unseen["unseen_person_frames"] == 0
    per_frame = np.bincount(rows[:, 0].astype(int))
    assert per_frame.max() >= 60 and np.median(per_frame) >= 40  # a dense crowd


@pytest.mark.parametrize("name", ["plaza-20", "plaza-20-monocular"])
def test_the_network_tracks_a_small_plaza_crowd(name):
    """60 frames (15 s) of 20 walkers in groups, six cameras in a ring: the network is
    close to the centralized filter on the same detections, with depth or without
    (monocular: every measurement placed on the ground plane)."""
    site = load_site(name)
    collab = run_scene(site, "collaborative", seed=3, frames=60).metrics["ground_plane"]
    central = run_scene(site, "centralized", seed=3, frames=60).metrics["ground_plane"]
    assert central["mota"] > 85
    assert collab["mota"] > 0.8 * central["mota"]
    assert collab["far_fp_fraction"] < 0.02
