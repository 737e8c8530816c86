"""A lane's leader and follower, and MOBIL's courtesy criterion, on hand-built lanes (no simulator)."""

import numpy as np
import pytest

from cilqr_agent.core.reference import frenet_on_polyline as frenet
from cilqr_agent.planning.traffic import courtesy, idm_acceleration, lane_traffic

LANE = np.array([[-100.0, 4.0], [500.0, 4.0]])   # a straight lane centred on y = 4
WIDTH = 4.0


def test_frenet_on_a_straight_and_a_bent_polyline():
    s, d = frenet(LANE, np.array([[0.0, 4.0], [10.0, 5.5], [20.0, 2.0]]))
    np.testing.assert_allclose(s, [100.0, 110.0, 120.0])
    np.testing.assert_allclose(d, [0.0, 1.5, -2.0])   # left of the direction of travel is positive
    bent = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s, d = frenet(bent, np.array([[5.0, 1.0], [9.0, 5.0]]))
    np.testing.assert_allclose(s, [5.0, 15.0])
    np.testing.assert_allclose(d, [1.0, 1.0])


def _still(points, steps=3):
    """Obstacles that stay where they are: ``(steps, J, 2)``."""
    return np.repeat(np.asarray(points, dtype=float)[None], steps, axis=0)


def test_leader_is_the_nearest_vehicle_ahead_in_the_lane_and_follower_the_nearest_behind():
    centers = _still([[40.0, 4.0], [20.0, 4.5], [-15.0, 3.0], [-40.0, 4.0], [10.0, 8.0]])
    t = lane_traffic(LANE, WIDTH, [0.0, 4.0], centers, 0.2)
    np.testing.assert_array_equal(t.leader, [1, 1, 1])
    assert t.follower == 2           # the one at -15 (the car at y = 8 is in the next lane)


def test_a_vehicle_that_cuts_in_becomes_the_leader_from_the_step_it_is_in_the_lane():
    centers = np.array([[[40.0, 4.0], [20.0, 8.0]],
                        [[42.0, 4.0], [22.0, 7.0]],
                        [[44.0, 4.0], [24.0, 5.0]]])
    t = lane_traffic(LANE, WIDTH, [0.0, 4.0], centers, 0.2)
    np.testing.assert_array_equal(t.leader, [0, 0, 1])
    assert lane_traffic(LANE, WIDTH, [0.0, 4.0], np.zeros((3, 0, 2)), 0.2).follower is None


def test_a_vehicle_leaving_the_lane_still_leads_it_for_a_second():
    # The car 20 m ahead moves out (y 4 -> 9 over 8 steps of 0.2 s); the one 60 m ahead stays in the lane.
    steps = 9
    leaving = np.column_stack([np.full(steps, 20.0), np.linspace(4.0, 9.0, steps)])
    staying = np.column_stack([np.full(steps, 60.0), np.full(steps, 4.0)])
    t = lane_traffic(LANE, WIDTH, [0.0, 4.0], np.stack([leaving, staying], axis=1), 0.2)
    # It is out of the lane (|d| >= 2.75 m) from step 3 on, but leads until 1 s = step 5.
    np.testing.assert_array_equal(t.leader, [0, 0, 0, 0, 0, 1, 1, 1, 1])


def test_idm_interaction_term_matches_highway_env_numbers():
    # v = 20, gap 40 m centre to centre, closing at 5 m/s: s* = 10 + 30 + 20 * 5 / (2 sqrt(15)) = 52.91
    s_star = 10.0 + 20.0 * 1.5 + 20.0 * 5.0 / (2.0 * np.sqrt(15.0))
    assert idm_acceleration(20.0, 40.0, 5.0) == pytest.approx(-3.0 * (s_star / 40.0) ** 2)


def _plan_into_lane(x0, speed, steps=16, dt=0.2):
    """A plan at constant ``speed`` that moves from y = 0 to the lane at y = 4 over the first 3 s."""
    t = dt * np.arange(steps)
    y = np.clip(4.0 * t / 3.0, 0.0, 4.0)
    return np.column_stack([x0 + speed * t, y]), np.full(steps, speed)


def test_entering_well_ahead_of_the_follower_is_courteous():
    xy, v = _plan_into_lane(0.0, 25.0)
    follower = np.column_stack([-60.0 + 25.0 * 0.2 * np.arange(16), np.full(16, 4.0)])[:, None, :]
    traffic = lane_traffic(LANE, WIDTH, xy[0], follower, 0.2)
    c = courtesy(LANE, WIDTH, xy, v, traffic, 25.0, ego_length=5.0, follower_length=5.0,
                 max_deceleration=2.0, min_headway=1.0)
    assert c.courteous and c.follower_deceleration < 2.0 and c.follower_headway > 2.0


def test_cutting_in_front_of_a_faster_close_follower_is_refused_with_the_reason():
    xy, v = _plan_into_lane(0.0, 20.0)
    follower = np.column_stack([-20.0 + 28.0 * 0.2 * np.arange(16), np.full(16, 4.0)])[:, None, :]
    traffic = lane_traffic(LANE, WIDTH, xy[0], follower, 0.2)
    c = courtesy(LANE, WIDTH, xy, v, traffic, 28.0, ego_length=5.0, follower_length=5.0,
                 max_deceleration=2.0, min_headway=1.0)
    assert not c.courteous and c.follower_deceleration > 2.0 and "gap" in c.reason


def test_a_plan_that_never_enters_the_lane_asks_nothing_of_its_follower():
    t = 0.2 * np.arange(16)
    xy, v = np.column_stack([20.0 * t, np.zeros(16)]), np.full(16, 20.0)
    follower = _still([[-8.0, 4.0]], 16)
    c = courtesy(LANE, WIDTH, xy, v, lane_traffic(LANE, WIDTH, xy[0], follower, 0.2), 30.0, ego_length=5.0,
                 follower_length=5.0, max_deceleration=2.0, min_headway=1.0)
    assert c.courteous and c.follower_deceleration == 0.0
