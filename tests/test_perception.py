"""Active perception in `ommatidia run`: drones classify the people their trackers
follow, share beliefs as BeliefMessage bytes, fly the greedy or learned policy, and the
run reports TC / P."""

import json

import numpy as np
import pytest
import torch

from drone_agent.policy import ViewpointPolicy
from drone_agent.viewpoints import PolicyError, ViewpointChooser
from services.cli import main
from services.pipeline import run_scene
from sim_bridge.site import load_site

SITE = load_site("street-busy")


def test_greedy_drones_classify_more_people_than_hovering_ones():
    hover = run_scene(SITE, "collaborative", 0, 120, drones=2, policy="hover")
    greedy = run_scene(SITE, "collaborative", 0, 120, drones=2, policy="greedy")
    for rec in (hover, greedy):
        c = rec.classification
        assert set(c) >= {"tc", "p", "time_to_all_s", "per_camera", "policy"}
        assert set(c["per_camera"]) == {"drone1", "drone2"}
        assert 0 <= c["p"] <= c["tc"] <= 100
    assert greedy.classification["tc"] > hover.classification["tc"] + 10
    assert greedy.classification["p"] > hover.classification["p"] + 10
    # still flying within the rules while chasing people
    assert greedy.drones["geofence_breaches"] == 0 and greedy.drones["mpc_fallbacks"] == 0


def test_learned_policy_flies_from_a_weights_file(tmp_path):
    torch.manual_seed(0)
    weights = tmp_path / "policy.pt"
    torch.save(ViewpointPolicy(width=16, heads=2).state_dict(), weights)
    rec = run_scene(SITE, "collaborative", 0, 12, drones=2, policy="learned", weights=weights)
    assert rec.classification["policy"] == "learned"
    # an untrained network still sends each drone somewhere within reach of where it is
    assert max(rec.drones["distance_to_viewpoint_m"].values()) < 10.0


def test_learned_policy_defaults_to_the_shipped_weights():
    from drone_agent.policy import DEFAULT_WEIGHTS
    assert DEFAULT_WEIGHTS.stat().st_size < 1_000_000
    chooser = ViewpointChooser(SITE, "drone1", ["drone1", "drone2"], "learned")
    assert (chooser.actor.heads, chooser.actor.d_head) == (4, 32)  # width 128
    poses = {"drone1": np.array([10.0, 5.0, 0.0]), "drone2": np.array([80.0, 20.0, 0.0])}
    people = np.array([[14.0, 2.5], [60.0, 24.0]])
    view = chooser.choose(poses, people, np.array([[-1.0, 0.0], [1.0, 0.0]]),
                          np.full((2, 6), 1 / 6), np.full((2, 6), 1 / 6))
    # Within reach of the drone (the 10 m box) and at its flight height.
    assert np.abs(view[:2] - poses["drone1"][:2]).max() <= 10.0 + 1e-9
    assert view[2] == chooser.height


@pytest.mark.parametrize("policy", ["greedy", "learned"])
def test_a_lone_drone_with_no_people_yet_still_chooses(policy):
    # a mesh drone's first estimates: no tracker confirmed, its team mate not yet flying
    chooser = ViewpointChooser(SITE, "drone1", ["drone1", "drone2"], policy)
    pose = np.array([10.0, 5.0, 0.0])
    view = chooser.choose({"drone1": pose}, np.zeros((0, 2)), np.zeros((0, 2)),
                          np.zeros((0, 6)), np.zeros((0, 6)))
    assert np.isfinite(view).all() and view[2] == chooser.height
    assert np.abs(view[:2] - pose[:2]).max() <= 10.0 + 1e-9


def test_bad_policy_arguments_are_clear_errors(tmp_path, capsys):
    with pytest.raises(PolicyError, match="one of hover, greedy, learned"):
        ViewpointChooser(SITE, "drone1", ["drone1"], "random")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a state dict")
    assert main(["run", "street-busy", "--drones", "2", "--policy", "learned", "--weights",
                 str(bad), "--frames", "2", "--quiet"]) == 2
    assert f"policy weights {bad}: not a viewpoint policy's state_dict" in capsys.readouterr().err
    assert main(["report", "--seeds", "1", "--scenes", "street-busy", "--drones", "2",
                 "--policy", "greedy,random"]) == 2
    assert "random is not a policy" in capsys.readouterr().err
    # a drone or up refuses bad weights on the ground, before anything starts
    assert main(["up", "street-busy", "--drones", "2", "--policy", "learned", "--weights",
                 str(bad)]) == 2
    assert f"policy weights {bad}" in capsys.readouterr().err


def test_run_json_has_the_classification(tmp_path):
    out = tmp_path / "run.json"
    assert main(["run", "street-busy", "--drones", "2", "--frames", "8", "--quiet",
                 "--json", str(out), "--plot", "none"]) == 0
    c = json.loads(out.read_text())["classification"]
    assert c["policy"] == "learned" and {"tc", "p", "time_to_all_s"} <= set(c)
    # a static-only run classifies nothing and says nothing about it
    assert main(["run", "street-busy", "--frames", "2", "--quiet", "--json", str(out),
                 "--plot", "none"]) == 0
    assert "classification" not in json.loads(out.read_text())


def test_static_baseline_cameras_all_classify_and_share_with_their_ring():
    rec = run_scene(SITE, "collaborative", 0, 60, static_baseline=True)
    c = rec.classification
    assert c["policy"] == "static" and not rec.drones
    assert set(c["per_camera"]) == {"cam1", "cam2", "cam3", "cam4", "cam5"}
    assert set(rec.metrics["image_plane"]["per_camera"]) == set(c["per_camera"])
    assert 0 <= c["p"] <= c["tc"] <= 100
    assert c["tc"] > 0  # five cameras see some fronts within 15 s
    # single view (no tracking messages and no evidence shared) classifies less
    alone = run_scene(SITE, "single-view", 0, 60, static_baseline=True).classification
    assert alone["tc"] < c["tc"]


def test_drones_hold_the_same_global_belief_to_the_bit(monkeypatch):
    from services import pipeline
    made = []

    class Watched(pipeline.InProcessPerception):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(pipeline, "InProcessPerception", Watched)
    run_scene(SITE, "collaborative", 2, 40, drones=2)
    beliefs = {d: shared.table for d, shared in made[0].beliefs.items()}
    ids = np.union1d(beliefs["drone1"].own_evidence()[0], beliefs["drone2"].own_evidence()[0])
    assert len(ids) > 0
    assert np.array_equal(beliefs["drone1"].belief(ids), beliefs["drone2"].belief(ids))
    # each drone's own evidence differs (they saw different things); the sum is shared
    assert not np.array_equal(beliefs["drone1"].local_belief(ids),
                              beliefs["drone2"].local_belief(ids))
    assert made[0].belief_bytes > 0
