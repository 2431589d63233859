"""The communication graph with mobile cameras (sec. 6.1) and drones' cameras in the world."""

import numpy as np
import pytest

from camera_agent.graph import closest_static, communication_graph
from sim_bridge.site import load_site
from sim_bridge.world import World

STATIC = {"a": np.array([0.0, 0.0, 5.0]), "b": np.array([50.0, 0.0, 5.0]),
          "c": np.array([100.0, 0.0, 5.0])}
EDGES = [("a", "b"), ("b", "c")]


def test_without_drones_the_static_graph_is_unchanged():
    assert communication_graph(EDGES, STATIC, {}) == {"a": ["b"], "b": ["a", "c"], "c": ["b"]}


def test_drones_talk_to_each_other_and_their_closest_camera_both_ways():
    drones = {"d1": np.array([10.0, 5.0, 10.0]), "d2": np.array([90.0, 5.0, 10.0]),
              "d3": np.array([55.0, 30.0, 10.0])}
    g = communication_graph(EDGES, STATIC, drones)
    assert g["d1"] == ["a", "d2", "d3"]
    assert g["d2"] == ["c", "d1", "d3"]
    assert g["d3"] == ["b", "d1", "d2"]
    assert g["a"] == ["b", "d1"] and g["b"] == ["a", "c", "d3"] and g["c"] == ["b", "d2"]
    for node, neighbours in g.items():  # undirected: the consensus exchange is symmetric
        assert all(node in g[n] for n in neighbours)


def test_the_graph_follows_a_flying_drone():
    before = communication_graph(EDGES, STATIC, {"d": np.array([5.0, 0.0, 10.0])})
    after = communication_graph(EDGES, STATIC, {"d": np.array([95.0, 0.0, 10.0])})
    assert before["d"] == ["a"] and after["d"] == ["c"]
    assert "d" not in after["a"] and after["c"] == ["b", "d"]


def test_a_tie_goes_to_the_camera_listed_first():
    assert closest_static(STATIC, {"d": np.array([25.0, 0.0, 5.0])}) == {"d": "a"}


def test_site_graph_with_the_street_drones_at_their_starts():
    site = load_site("street")
    g = site.neighbours_at({d.id: np.asarray(d.start) for d in site.drones})
    assert g["drone1"] == ["cam1", "drone2"] and g["drone2"] == ["cam3", "drone1"]
    assert g["cam2"] == ["cam1", "cam3"]


def test_flying_drones_leave_the_static_cameras_noise_alone():
    site = load_site("street-busy")
    plain, flying = World(site, 3, 6), World(site, 3, 6, drones=["drone1"])
    for _ in range(6):
        _, a = plain.step()
        _, b = flying.step({"drone1": site.drones[0].model()})
        for cam in a:
            np.testing.assert_array_equal(a[cam].boxes, b[cam].boxes)
        assert "drone1" in b and "drone1" not in a


def test_a_drone_sees_from_where_it_is():
    site = load_site("street-busy")
    truth, _ = World(site, 0, 1).step()  # where everyone will be at frame 0
    person = truth.positions[0]
    drone = site.drones[0]
    behind = drone.model(person + np.array([-10.0, 0.0, 10.0]), yaw_deg=0.0)
    away = drone.model(person + np.array([-10.0, 0.0, 10.0]), yaw_deg=180.0)
    _, seen = World(site, 0, 1, drones=["drone1"]).step({"drone1": behind})
    _, not_seen = World(site, 0, 1, drones=["drone1"]).step({"drone1": away})
    assert truth.ids[0] in seen["drone1"].truth_ids
    assert truth.ids[0] not in not_seen["drone1"].truth_ids
    assert seen["drone1"].camera is behind


def test_an_unknown_drone_is_named():
    with pytest.raises(KeyError, match="no drone drone9"):
        World(load_site("street"), 0, 1, drones=["drone9"])
