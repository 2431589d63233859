"""Site files: built-ins load, inheritance merges, and every user error is reported as
``file: key.path: reason``."""

from dataclasses import replace
from pathlib import Path

import pytest

from camera_agent.measurement import SensorNoise
from sim_bridge.site import SensorModel, SiteError, builtin_sites, load_site

from site_files import assert_site_error, street_variant


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_every_builtin_loads():
    names = [n for n in builtin_sites() if not n.startswith("plaza")]
    assert len(names) == 8
    expected = {"street-sparse": 5, "street-medium": 10, "street-busy": 15, "street-crowd": 60,
                "font-sparse": 5, "font-medium": 10, "font-busy": 15,
                "street-busy-mismatched": 15}
    for name in names + ["street", "font"]:
        site = load_site(name)
        assert [c.id for c in site.cameras] == ["cam1", "cam2", "cam3"]
        assert [d.id for d in site.drones] == ["drone1", "drone2"]
        assert site.source is not None and site.source.suffix == ".toml"
        assert len(site.camera_models()) == 3
        if name in expected:
            assert site.name == name and site.pedestrians.count == expected[name]


def test_the_mismatched_scene_has_a_worse_detector_than_its_trackers_assume():
    busy, mismatched = load_site("street-busy"), load_site("street-busy-mismatched")
    assert mismatched.sensor == SensorModel(box_noise_frac=0.075,
                                            p_detect_full=0.8, false_positive_rate=1.0)
    assert mismatched.tracker_noise() == busy.tracker_noise() == SensorNoise()
    same = mismatched.model_dump() | {"name": busy.name, "sensor": busy.sensor.model_dump()}
    assert same == busy.model_dump()


def test_chain_graph_and_dimensions():
    street, font = load_site("street"), load_site("font")
    assert (street.bounds.x_max, street.bounds.y_max) == (97.0, 27.0)
    assert (font.bounds.x_max, font.bounds.y_max) == (97.0, 50.0)
    for site in (street, font):
        assert site.neighbours_of("cam1") == ["cam2"]
        assert sorted(site.neighbours_of("cam2")) == ["cam1", "cam3"]
        assert site.neighbours_of("cam3") == ["cam2"]
        cam = site.camera_models()["cam1"]
        assert (cam.width, cam.height) == (1440, 900)
        assert cam.focal == pytest.approx(720.0)


def test_base_inheritance_merges_tables_and_replaces_lists(tmp_path):
    path = write(tmp_path, "mine.toml", """
base = "street"
name = "mine"
graph = [["cam1", "cam3"]]
[sensor]
p_detect_full = 0.8
[pedestrians]
count = 3
""")
    site = load_site(path)
    street = load_site("street")
    assert site.name == "mine" and site.pedestrians.count == 3
    assert site.sensor.p_detect_full == 0.8
    assert site.sensor.max_range_m == SensorModel().max_range_m
    assert site.pedestrians.speed_mean == 1.3
    assert site.graph == [("cam1", "cam3")]
    assert site.cameras == street.cameras
    assert site.source == path.resolve()


def test_the_trackers_noise_is_their_own_not_the_worlds(tmp_path):
    noisy_world = load_site(write(tmp_path, "world.toml", 'base = "street"\n[sensor]\n'
                                  'box_noise_frac = 0.2\ndepth_noise_rel = 0.1\n'
                                  'depth_noise_abs = 0.3\n'))
    assert noisy_world.sensor.box_noise_frac == 0.2
    assert noisy_world.tracker_noise() == SensorNoise()
    assumed = load_site(write(tmp_path, "assumed.toml", 'base = "street"\n'
                              '[measurement_noise]\nbox_noise_frac = 0.08\n'))
    assert assumed.tracker_noise() == SensorNoise(box_noise_frac=0.08)
    assert assumed.sensor == SensorModel()


def test_only_a_drones_tracker_assumes_pose_uncertainty(tmp_path):
    busy = load_site("street-busy")
    drone, camera = busy.drones[0].id, busy.cameras[0].id
    assert busy.tracker_noise(camera) == busy.tracker_noise() == SensorNoise()
    assumed = busy.tracker_noise(drone)
    assert (assumed.pose_position_std_m, assumed.pose_yaw_std_deg) == (0.5, 2.0)
    assert replace(assumed, pose_position_std_m=0.0, pose_yaw_std_deg=0.0) == SensorNoise()
    rtk = load_site(write(tmp_path, "rtk.toml", 'base = "street-busy"\n[measurement_noise]\n'
                          'drone_position_std_m = 0.02\ndrone_yaw_std_deg = 0.5\n'))
    assert rtk.tracker_noise(drone) == SensorNoise(pose_position_std_m=0.02,
                                                   pose_yaw_std_deg=0.5)
    with pytest.raises(SiteError, match="drone_yaw_std_deg"):
        load_site(write(tmp_path, "bad.toml", 'base = "street-busy"\n[measurement_noise]\n'
                        'drone_yaw_std_deg = -1\n'))


def test_relative_base_and_trajectory_file(tmp_path):
    sub = tmp_path / "scenes"
    sub.mkdir()
    (sub / "walks.csv").write_text("frame,id,x,y\n0,1,10,2\n4,1,14,2\n")
    write(sub, "parent.toml", 'base = "street"\nname = "parent"\n'
                              '[pedestrians]\ntrajectory_file = "walks.csv"\n')
    child = write(tmp_path, "child.toml", 'base = "scenes/parent.toml"\nname = "child"\n')
    site = load_site(child)
    assert site.pedestrians.count is None
    assert site.trajectory_path() == (sub / "walks.csv").resolve()


@pytest.mark.parametrize("body, key, reason", [
    ('[[cameras]]\nid = "a"\nposition = [0, 0, 5]\nyaw_deg = 0\npitch_deg = 10\n'
     '[[cameras]]\nid = "b"\nposition = [0, 0, 5]\nyaw_deg = 0\npitch_deg = "steep"\n',
     "cameras[1].pitch_deg", "Input should be a valid number"),
    ('[sensor]\np_detct_full = 0.5\n', "sensor.p_detct_full",
     "not a key here; did you mean `p_detect_full`?"),
    ('graph = [["cam1", "cam9"]]\n', "graph", "unknown camera id 'cam9'"),
    ('graph = [["cam1", "cam1"]]\n', "graph", "self loop"),
    ('edges = [[0, 7]]\n', "edges", "leaves the walkable area"),
    ('edges = [[0, 99]]\n', "edges", "out of range"),
    ('bounds = { x_min = 5.0, x_max = 1.0, y_min = 0.0, y_max = 27.0 }\n', "bounds",
     "x_min < x_max"),
    ('[pedestrians]\ntrajectory_file = "nowhere.csv"\n', "pedestrians", "not found"),
    ('[[drones]]\nid = "cam1"\nstart = [0, 0, 10]\n', "drones", "duplicate"),
    ('[tracker]\nmax_mises = 3\n', "tracker", "unknown tracker setting 'max_mises'"),
    ('[sensor]\nbox_noise_frac = 0\n', "sensor.box_noise_frac", "greater than 0"),
    ('[measurement_noise]\ndepth_noise_rel = 0\n', "measurement_noise.depth_noise_rel",
     "greater than 0"),
    ('[measurement_noise]\nbox_noise_frac = -0.1\n', "measurement_noise.box_noise_frac",
     "greater than 0"),
    ('[measurement_noise]\nbox_noise = 0.1\n', "measurement_noise.box_noise",
     "not a key here; did you mean `box_noise_frac`?"),
    ('[tracker]\nmax_misses = -3\n', "tracker", "must be >= 0"),
    ('[tracker]\nmax_misses = 2.7\n', "tracker",
     "tracker setting 'max_misses' must be a whole number, got 2.7"),
    ('[tracker]\nannounce_tentative = 1\n', "tracker",
     "'announce_tentative' must be true or false, got 1"),
    ('[tracker]\nmax_misses = true\n', "tracker", "'max_misses' must be a number, got True"),
    ('[[drones]]\nid = "c50"\nstart = [0, 0, 10]\n[[drones]]\nid = "c60200"\nstart = [0, 0, 10]\n',
     "drones", "hash alike"),
])
def test_errors_name_file_key_and_reason(tmp_path, body, key, reason):
    path = write(tmp_path, "bad.toml", 'base = "street"\n' + body)
    with pytest.raises(SiteError) as info:
        load_site(path)
    message = str(info.value)
    assert message.startswith(f"{path}: {key}")
    assert reason in message


def test_unknown_camera_key_is_caught(tmp_path):
    path = write(tmp_path, "typo.toml", """
name = "typo"
bounds = { x_min = 0.0, x_max = 10.0, y_min = 0.0, y_max = 10.0 }
[[cameras]]
id = "a"
position = [0, 0, 5]
yaw_deg = 0
pich_deg = 10
""")
    message = str(pytest.raises(SiteError, load_site, path).value)
    assert f"{path}: cameras[0].pitch_deg: Field required" in message
    assert f"{path}: cameras[0].pich_deg: not a key here; did you mean `pitch_deg`?" in message


def test_missing_file_and_bad_toml(tmp_path):
    missing = tmp_path / "absent.toml"
    assert str(pytest.raises(SiteError, load_site, missing).value) == f"{missing}: file not found"
    broken = write(tmp_path, "broken.toml", 'name = "x"\nbounds = {x_min = \n')
    message = str(pytest.raises(SiteError, load_site, broken).value)
    assert message.startswith(f"{broken}: invalid TOML:") and "line 2" in message
    nobase = write(tmp_path, "nobase.toml", 'base = "avenue"\n')
    assert "base: site 'avenue' not found" in str(pytest.raises(SiteError, load_site, nobase).value)


def test_minimal_user_site(tmp_path):
    path = write(tmp_path, "yard.toml", """
name = "yard"
bounds = { x_min = 0.0, x_max = 20.0, y_min = 0.0, y_max = 10.0 }
waypoints = [[2, 5], [18, 5]]
edges = [[0, 1]]
[[cameras]]
id = "c"
position = [-1, 5, 4]
yaw_deg = 0
pitch_deg = 15
[pedestrians]
count = 2
""")
    site = load_site(path)
    assert site.frames == 500 and site.frame_rate_hz == 4.0
    assert site.walkable_rects().tolist() == [[0.0, 0.0, 20.0, 10.0]]
    assert site.neighbours_of("c") == [] and site.drones == []


def test_tracker_overrides(tmp_path):
    path = write(tmp_path, "t.toml", 'base = "street"\n[tracker]\nmax_misses = 12\nlda_gate = 4.5\n'
                 'announce_tentative = true\ngallery_front_boxes = true\n')
    cfg = load_site(path).tracker_config()
    assert cfg.max_misses == 12 and isinstance(cfg.max_misses, int)
    assert cfg.lda_gate == 4.5 and cfg.announce_tentative is True
    assert cfg.gallery_front_boxes is True
    assert load_site("street").tracker_config().max_misses == 30


def test_static_baseline_is_a_ring_of_five_without_drones():
    for name in ("street-busy", "font-medium"):
        site = load_site(name)
        sc = site.static_baseline()
        ids = [c.id for c in sc.cameras]
        assert ids == ["cam1", "cam2", "cam3", "cam4", "cam5"] and sc.drones == []
        # a ring: every camera has exactly its two neighbours and one walk visits all
        assert all(len(sc.neighbours_of(c)) == 2 for c in ids)
        seen, here, previous = ["cam1"], "cam1", None
        for _ in range(4):
            here, previous = next(n for n in sc.neighbours_of(here) if n != previous), here
            seen.append(here)
        assert sorted(seen) == ids
        assert site.cameras == sc.cameras[:3]  # the site itself is untouched


def test_static_baseline_errors_name_the_site_and_the_key(tmp_path):
    path = street_variant(tmp_path, '[[baseline_cameras]]\nid = "cam2"\n'
                                    'position = [40.0, -2.0, 5.0]\nyaw_deg = 40.0\npitch_deg = 20.0\n')
    assert_site_error(path, "baseline_cameras", "camera/drone")
    with pytest.raises(SiteError, match="no baseline_cameras, so no static baseline"):
        load_site("street-busy").model_copy(update={"baseline_cameras": []}).static_baseline()


def test_placing_a_trajectory_needs_a_trajectory_file(tmp_path):
    path = street_variant(tmp_path, "[pedestrians]\ncount = 5\ntrajectory_offset = [1.0, 2.0]\n")
    assert_site_error(path, "pedestrians", "trajectory_offset need a trajectory_file")
