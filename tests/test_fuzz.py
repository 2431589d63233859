"""Every wire decoder answers hostile bytes with a message or one ProtocolError, never
anything else; absurd but well-formed content is refused by name; what a
decoder lets through cannot break a tracker."""

from functools import cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from camera_agent.manager import CameraTracker
from protocol import (EstimatesMessage, ProtocolError, TrackerMessage, decode,
                      decode_estimates, encode, encode_estimates)
from services.fuzz import DECODERS, answer, hostile, oversized, run_fuzz, seed_messages
from sim_bridge.site import load_site
from sim_bridge.world import World


@cache
def _seeds() -> dict[str, list[bytes]]:
    return seed_messages()


@pytest.fixture
def seeds():
    return _seeds()


def test_every_decoder_survives_a_thousand_and_more_hostile_messages():
    tally = run_fuzz(1800, seed=3)
    assert tally.crashes == []
    assert tally.cases >= 1800
    for kind in DECODERS:  # the damage reaches every decoder, and some of it decodes
        assert tally.rejected[kind] > 50 and tally.accepted.get(kind, 0) > 0


@pytest.mark.parametrize("kind", sorted(DECODERS))
def test_oversized_and_empty_input_is_refused_before_parsing(kind):
    for data in (oversized(), b"", b"\xc1", bytes(50)):
        assert answer(DECODERS[kind], data) is False


def test_seeds_are_real_messages_of_every_kind(seeds):
    for kind, messages in seeds.items():
        assert messages, kind
        assert all(answer(DECODERS[kind], m) for m in messages)


def _tracker(seeds) -> TrackerMessage:
    return next(m for m in map(decode, seeds["tracker"]) if len(m) >= 2)


def test_an_information_matrix_with_a_negative_eigenvalue_is_refused(seeds):
    msg = _tracker(seeds)
    bad = msg.info_matrices.copy()
    bad[1, 0, 0] = -abs(bad[1].max()) - 1.0
    with pytest.raises(ProtocolError, match="info_matrices: matrix 1 is not positive semi"):
        decode(encode(msg.model_copy(update={"info_matrices": bad})))
    with pytest.raises(ValueError, match="not positive semi-definite"):
        TrackerMessage(**{**dict(msg), "info_matrices": bad})


def test_a_covariance_that_is_not_positive_definite_is_refused(seeds):
    msg = next(m for m in map(decode_estimates, seeds["estimates"]) if len(m))
    singular = msg.P.copy()
    singular[0, 6, :] = singular[0, :, 6] = 0.0
    data = encode_estimates(msg.model_copy(update={"P": singular}))
    with pytest.raises(ProtocolError, match="P: matrix 0 is not positive definite"):
        decode_estimates(data)
    with pytest.raises(ValueError, match="not positive definite"):
        EstimatesMessage(**{**dict(msg), "P": singular})


def test_colliding_ids_nan_and_frames_past_int64_are_refused(seeds):
    msg = _tracker(seeds)
    wire = dict(msg)
    with pytest.raises(ValueError, match="local tracker ids must be unique"):
        TrackerMessage(**{**wire, "ids": np.full(len(msg), msg.ids[0])})
    predictions = msg.predictions.copy()
    predictions[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        TrackerMessage(**{**wire, "predictions": predictions})
    with pytest.raises(ValueError, match="does not fit in int64"):
        TrackerMessage(**{**wire, "frame": 2**63})


@seed(11)
@settings(max_examples=150, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
@given(st.data())
def test_what_a_decoder_lets_through_leaves_a_tracker_finite(data):
    """A neighbour's message that decodes, however absurd, never makes the receiving
    camera's filter raise or go non-finite."""
    site = load_site("street-busy")
    real = _seeds()["tracker"]
    bytes_ = data.draw(st.integers(0, len(real) - 1).flatmap(lambda i: hostile(real[i])))
    try:
        msg = decode(bytes_)
    except ProtocolError:
        return
    tracker = CameraTracker("cam2", site.tracker_config(), site.tracker_noise(),
                            site.sensor.appearance_dim)
    world = World(site, 0, 2)
    for _ in range(2):
        truth, sensed = world.step()
        s = sensed["cam2"]
        tracker.observe(truth.frame, truth.time, s.camera, s.boxes, s.depth, s.features)
        tracker.outgoing()
        tracker.fuse([msg])
        est = tracker.estimates()
        assert np.isfinite(est.x).all() and np.isfinite(est.P).all()

