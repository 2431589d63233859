"""The greedy baseline's viewpoints (drone_agent.greedy), unbatched as a drone agent calls
it; the batched training environment's use of it is tested in test_training_env."""

import numpy as np

from drone_agent.greedy import GREEDY_STANDOFF_M, greedy_viewpoints


def test_drones_take_the_nearest_unclaimed_person_and_face_its_front():
    drones = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    people = np.array([[4.0, 0.0], [-6.0, 0.0], [20.0, 0.0]])
    velocity = np.array([[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])  # walking north, east, east
    viewpoints, found = greedy_viewpoints(drones, people, velocity, np.array([True, True, True]),
                                          lead_s=1.0, orbit_step_rad=0.1)
    assert found.all()
    # drone 0 claims person 0 (4 m, at (4, 1) in a second): 3 m north of it, facing south
    np.testing.assert_allclose(viewpoints[0], [4.0, 1.0 + GREEDY_STANDOFF_M, -np.pi / 2])
    # drone 1 is nearer person 0 too, but it is claimed: person 1 at (-5, 0), east of it
    np.testing.assert_allclose(viewpoints[1], [-5.0 + GREEDY_STANDOFF_M, 0.0, np.pi])


def test_standing_people_are_circled_and_classified_ones_left_alone():
    drones = np.array([[0.0, 0.0, 0.0]])
    people = np.array([[3.0, 0.0], [1.0, 0.0]])
    velocity = np.zeros((2, 2))
    viewpoints, found = greedy_viewpoints(drones, people, velocity, np.array([True, False]),
                                          lead_s=0.25, orbit_step_rad=0.5)
    # person 1 is nearer but classified; person 0's heading is unknown: step 0.5 rad
    # round the circle from the drone's bearing (pi) and look at the person
    side = np.pi + 0.5
    expect = [3.0 + GREEDY_STANDOFF_M * np.cos(side), GREEDY_STANDOFF_M * np.sin(side), side - np.pi]
    assert found[0]
    np.testing.assert_allclose(viewpoints[0], expect, atol=1e-12)
    # nobody left: the drone keeps its pose and says so
    held, found = greedy_viewpoints(drones + 1.0, people, velocity, np.array([False, False]),
                                    lead_s=0.25, orbit_step_rad=0.5)
    assert not found.any()
    np.testing.assert_array_equal(held, drones + 1.0)


def test_nobody_tracked_means_no_target():
    drones = np.array([[1.0, 2.0, 0.5]])
    held, found = greedy_viewpoints(drones, np.zeros((0, 2)), np.zeros((0, 2)),
                                    np.zeros(0, bool), lead_s=0.25, orbit_step_rad=0.5)
    assert not found.any()
    np.testing.assert_array_equal(held, drones)
