"""Class beliefs: conflation (eq. (10)) by hand and its algebra, and drones sharing
evidence so that they agree on the global belief without counting anything twice."""

import numpy as np
import pytest

from drone_agent.beliefs import BeliefTable, belief_from_log, conflate, conflate_all

G = 6


def random_probs(rng, *shape):
    return rng.dirichlet(np.ones(G), size=shape)


def test_conflation_hand_worked():
    # (0.5, 0.3, 0.2) o (0.2, 0.2, 0.6) = (0.1, 0.06, 0.12), b . p = 0.28.
    b = np.array([0.5, 0.3, 0.2])
    p = np.array([0.2, 0.2, 0.6])
    assert conflate(b, p) == pytest.approx([0.1 / 0.28, 0.06 / 0.28, 0.12 / 0.28])
    assert conflate_all(np.stack([b, p])) == pytest.approx(conflate(b, p))


def test_uniform_prior_is_the_identity():
    p = random_probs(np.random.default_rng(0), 4)
    assert conflate(np.full(G, 1 / G), p) == pytest.approx(p)
    assert conflate_all(p[None]) == pytest.approx(p)
    assert conflate_all(np.zeros((0, 4, G))) == pytest.approx(np.full((4, G), 1 / G))


def test_associative_and_commutative():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b, c = random_probs(rng, 3, 5)
        assert conflate(a, b) == pytest.approx(conflate(b, a))
        assert conflate(conflate(a, b), c) == pytest.approx(conflate(a, conflate(b, c)))
        order = rng.permutation(3)
        assert conflate_all(np.stack([a, b, c])[order]) == pytest.approx(
            conflate(conflate(a, b), c))


def test_conflate_all_does_not_underflow():
    # 400 observations of 1e-3 for every class but one: the linear product is 0 in
    # float64, the log-space product is exact.
    p = np.full((400, G), 1e-3)
    p[:, 2] = 1 - 5e-3
    belief = conflate_all(p)
    assert belief[2] == pytest.approx(1.0) and np.isfinite(belief).all()


def test_conflation_errors():
    with pytest.raises(ValueError, match="b . p = 0"):
        conflate(np.array([1.0, 0.0]), np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="classes"):
        conflate(np.full(3, 1 / 3), np.full(4, 0.25))
    with pytest.raises(ValueError, match=">= 0"):
        conflate(np.array([1.5, -0.5]), np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match="no class"):
        conflate_all(np.array([[1.0, 0.0], [0.0, 1.0]]))


def test_unseen_ids_are_uniform_and_own_observations_fuse():
    table = BeliefTable("drone1", G)
    assert table.belief(np.array([7, 9])) == pytest.approx(np.full((2, G), 1 / G))
    assert table.belief(np.zeros(0, np.int64)).shape == (0, G)
    rng = np.random.default_rng(2)
    p = random_probs(rng, 3)
    # Id 5 twice in one frame, id 8 once; the unobserved row of id 9 changes nothing.
    table.observe(np.array([5, 8, 5, 9]), np.vstack([p, random_probs(rng, 1)]),
                  np.array([True, True, True, False]))
    got = table.belief(np.array([8, 5, 9]))
    assert got[0] == pytest.approx(p[1])
    assert got[1] == pytest.approx(conflate(p[0], p[2]))
    assert got[2] == pytest.approx(np.full(G, 1 / G))
    assert table.local_belief(np.array([5])) == pytest.approx(got[1:2])


def test_two_drones_agree_exactly_and_count_each_observation_once():
    rng = np.random.default_rng(3)
    ids = np.array([10, 11, 12, 13])
    a, b = BeliefTable("drone1", G), BeliefTable("drone2", G)
    history = {i: [] for i in ids.tolist()}
    for step in range(12):
        for table in (a, b):
            probs = random_probs(rng, 4)
            observed = rng.random(4) < 0.6
            table.observe(ids, probs, observed)
            for i, p in zip(ids[observed].tolist(), probs[observed]):
                history[i].append(p)
        # Exchange every other step; receiving the same evidence again changes nothing.
        if step % 2:
            for sender, receiver in ((a, b), (b, a)):
                receiver.receive(sender.drone_id, *sender.own_evidence())
                receiver.receive(sender.drone_id, *sender.own_evidence())
    a.receive("drone2", *b.own_evidence())
    b.receive("drone1", *a.own_evidence())
    assert (a.belief(ids) == b.belief(ids)).all()
    expected = np.stack([conflate_all(np.array(history[i])) for i in ids.tolist()])
    assert a.belief(ids) == pytest.approx(expected)
    # Local beliefs are each drone's own share only.
    assert not np.allclose(a.local_belief(ids), b.local_belief(ids))


def test_three_drones_agree_bit_for_bit():
    rng = np.random.default_rng(4)
    ids = np.arange(5)
    tables = [BeliefTable(f"d{k}", G) for k in range(3)]
    for table in tables:
        for _ in range(6):
            table.observe(ids, random_probs(rng, 5), np.ones(5, bool))
    for receiver in tables:
        for sender in tables:
            if sender is not receiver:
                receiver.receive(sender.drone_id, *sender.own_evidence())
    beliefs = [t.belief(ids) for t in tables]
    assert (beliefs[0] == beliefs[1]).all() and (beliefs[1] == beliefs[2]).all()


def test_partial_messages_keep_earlier_rows():
    rng = np.random.default_rng(5)
    a, b = BeliefTable("a", G), BeliefTable("b", G)
    a.observe(np.array([1, 2]), random_probs(rng, 2), np.ones(2, bool))
    b.receive("a", *a.own_evidence())
    a.observe(np.array([2]), random_probs(rng, 1), np.ones(1, bool))
    ids, log = a.own_evidence()
    b.receive("a", ids[ids == 2], log[ids == 2])
    assert b.belief(np.array([1, 2])) == pytest.approx(a.belief(np.array([1, 2])))


def test_freeze_stops_own_updates_once_confident():
    sure = np.full((1, G), 0.02)
    sure[0, 0] = 0.9
    frozen, free = BeliefTable("a", G, freeze_at=0.95), BeliefTable("a", G)
    for table in (frozen, free):
        for _ in range(3):
            table.observe(np.array([4]), sure, np.array([True]))
    # One observation gives 0.9 (< 0.95, keep going), two 0.9^2 / (0.81 + 5 * 4e-4)
    # = 0.9975 (>= 0.95: the third is dropped).
    assert frozen.belief(np.array([4]))[0] == pytest.approx(conflate_all(np.repeat(sure, 2, 0)))
    assert free.belief(np.array([4]))[0] == pytest.approx(conflate_all(np.repeat(sure, 3, 0)))
    # Evidence from another drone still counts, so drones keep agreeing.
    other = BeliefTable("b", G)
    other.observe(np.array([4]), np.roll(sure, 1, axis=1), np.array([True]))
    frozen.receive("b", *other.own_evidence())
    other.receive("a", *frozen.own_evidence())
    assert (frozen.belief(np.array([4])) == other.belief(np.array([4]))).all()


def test_latest_observation_is_the_last_output_even_when_frozen():
    rng = np.random.default_rng(5)
    table = BeliefTable("a", G, freeze_at=0.95)
    sure = np.full((1, G), 0.001)
    sure[0, 2] = 1 - 5e-3
    table.observe(np.array([4]), sure, np.array([True]))  # classified: frozen from now on
    p = random_probs(rng, 3)
    table.observe(np.array([4, 7, 4]), p, np.array([True, True, False]))
    np.testing.assert_allclose(table.latest_observation(np.array([4, 7, 9])),
                               [p[0], p[1], np.full(G, 1 / G)])
    # the frozen belief did not take p[0]
    assert table.belief(np.array([4]))[0, 2] == pytest.approx(sure[0, 2])


@pytest.mark.parametrize("call, message", [
    (lambda t: t.receive("me", np.array([1]), np.zeros((1, G))), "count twice"),
    (lambda t: t.receive("b", np.array([1, 1]), np.zeros((2, G))), "unique"),
    (lambda t: t.receive("b", np.array([1]), np.full((1, G), np.nan)), "finite"),
    (lambda t: t.receive("b", np.array([1]), np.zeros((1, G - 1))), "shape"),
    (lambda t: t.observe(np.array([1.5]), np.full((1, G), 1 / G), [True]), "integer"),
    (lambda t: t.observe(np.array([1]), np.zeros((1, G)), [True]), "> 0"),
    (lambda t: t.observe(np.array([1]), np.full((1, G), 1 / G), [True, False]), "observed"),
])
def test_bad_input_names_what_is_wrong(call, message):
    with pytest.raises(ValueError, match=message):
        call(BeliefTable("me", G))
    with pytest.raises(ValueError, match="freeze_at"):
        BeliefTable("me", G, freeze_at=0.1)


def test_belief_from_log_is_the_softmax():
    got = belief_from_log(np.log(np.array([[1.0, 3.0]])))
    assert got == pytest.approx(np.array([[0.25, 0.75]]))
