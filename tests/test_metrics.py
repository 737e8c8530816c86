"""Per-episode metrics on synthetic traces whose answers are worked out by hand (no simulator)."""

import json
import math

import numpy as np
import pytest

from cilqr_agent.evaluation.episode import Trace
from cilqr_agent.evaluation.metrics import (
    episode_metrics,
    lane_changes,
    lateral_acceleration,
    lead_gaps,
    longitudinal_jerk,
    path_length,
    time_to_collision,
    wilson_interval,
)

DT = 0.1  # [s]
SIZES = dict(ego_length=5.0, ego_width=2.0, other_length=5.0, other_width=2.0)


def make_trace(ego, others=None, *, lanes=None, on_road=None, modes=None, statuses=None,
               step_times=None, solve_times=None, iterations=None) -> Trace:
    """A Trace with ``len(ego)`` recorded times ``dt`` apart; per-step fields default to a planned step."""
    ego = [np.asarray(row, dtype=float) for row in ego]
    n_times, n_steps = len(ego), len(ego) - 1
    if others is None:
        others = [np.zeros((0, 3)) for _ in ego]
    return Trace(
        t=[DT * k for k in range(n_times)],
        ego=ego,
        controls=[np.zeros(2) for _ in range(n_steps)],
        others=[np.asarray(o, dtype=float).reshape(-1, 3) for o in others],
        on_road=list(on_road) if on_road is not None else [True] * n_times,
        lane=list(lanes) if lanes is not None else [("a", "b", 0)] * n_times,
        mode=list(modes) if modes is not None else ["planned"] * n_steps,
        status=list(statuses) if statuses is not None else ["converged"] * n_steps,
        step_time_s=list(step_times) if step_times is not None else [0.001] * n_steps,
        solve_time_s=list(solve_times) if solve_times is not None else [0.0005] * n_steps,
        iterations=list(iterations) if iterations is not None else [3] * n_steps,
    )


def straight(speeds, y=0.0):
    """Ego rows driving along +x with the given speed samples (positions by the trapezoid rule)."""
    speeds = np.asarray(speeds, dtype=float)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (speeds[1:] + speeds[:-1]) * DT)])
    return [[xi, y, v, 0.0] for xi, v in zip(x, speeds)]


# ---------------------------------------------------------------------------------------------- comfort


def test_constant_speed_has_zero_jerk_and_full_comfort():
    m = episode_metrics(make_trace(straight([20.0] * 31)), dt=DT)
    assert m["jerk_lon_max_abs_mps3"] == pytest.approx(0.0, abs=1e-9)
    assert m["a_lon_rms_mps2"] == pytest.approx(0.0, abs=1e-9)
    assert m["a_lat_max_abs_mps2"] == pytest.approx(0.0, abs=1e-12)
    for name in ("a_lon", "a_lat", "jerk_lon", "yaw_rate", "all"):
        assert m[f"share_comfort_{name}"] == 1.0
    assert m["distance_m"] == pytest.approx(20.0 * 3.0)
    assert m["mean_speed_mps"] == pytest.approx(20.0)
    assert m["duration_s"] == pytest.approx(3.0)
    assert m["survived_time_s"] == pytest.approx(3.0)
    assert m["steps"] == 30


def test_acceleration_steps_give_known_jerk_and_comfort_shares():
    # per-step accelerations: 4 x 0, 3 x +2 (comfortable), 3 x -5 (below -4.05)
    accel = [0.0] * 4 + [2.0] * 3 + [-5.0] * 3
    speeds = np.concatenate([[20.0], 20.0 + np.cumsum(accel) * DT])
    m = episode_metrics(make_trace(straight(speeds)), dt=DT)

    # jerk per step 1..9: 0, 0, 0, +20, 0, 0, -70, 0, 0 [m/s^3]
    np.testing.assert_allclose(longitudinal_jerk(speeds, DT), [0, 0, 0, 20, 0, 0, -70, 0, 0], atol=1e-9)
    assert m["jerk_lon_max_abs_mps3"] == pytest.approx(70.0)
    assert m["jerk_lon_rms_mps3"] == pytest.approx(math.sqrt((20**2 + 70**2) / 9))
    assert m["a_lon_max_abs_mps2"] == pytest.approx(5.0)
    assert m["a_lon_rms_mps2"] == pytest.approx(math.sqrt((3 * 4 + 3 * 25) / 10))
    assert m["share_comfort_a_lon"] == pytest.approx(7 / 10)
    assert m["share_comfort_jerk_lon"] == pytest.approx(7 / 9)
    # steps failing something: 4 (jerk), 7 (jerk and a_lon), 8, 9 (a_lon) -> 6 of 10 comfortable
    assert m["share_comfort_all"] == pytest.approx(6 / 10)
    assert m["share_comfort_a_lat"] == 1.0 and m["share_comfort_yaw_rate"] == 1.0


def circle(radius, speed, duration, centre=(0.0, 0.0)):
    """Ego rows on a counter-clockwise circle at constant speed; headings wrapped to (-pi, pi]."""
    omega = speed / radius
    t = np.arange(0.0, duration + DT / 2, DT)
    theta = omega * t
    heading = np.angle(np.exp(1j * (theta + np.pi / 2)))
    return [[centre[0] + radius * math.cos(th), centre[1] + radius * math.sin(th), speed, h]
            for th, h in zip(theta, heading)]


def test_circle_at_constant_speed_gives_v2_over_r_and_arc_length():
    radius, speed = 50.0, 10.0
    duration = 2.2 * 2 * math.pi * radius / speed  # more than two laps: headings wrap around
    ego = circle(radius, speed, duration)
    m = episode_metrics(make_trace(ego), dt=DT)

    rows = np.array(ego)
    np.testing.assert_allclose(lateral_acceleration(rows[:, 2], rows[:, 3], DT), speed**2 / radius, rtol=1e-9)
    assert m["a_lat_max_abs_mps2"] == pytest.approx(speed**2 / radius, rel=1e-9)
    assert m["a_lat_rms_mps2"] == pytest.approx(speed**2 / radius, rel=1e-9)
    assert m["yaw_rate_max_abs_radps"] == pytest.approx(speed / radius, rel=1e-9)
    arc = speed * (len(ego) - 1) * DT
    assert m["distance_m"] == pytest.approx(arc, rel=1e-4)  # chords of 0.02 rad arcs
    assert m["jerk_lon_max_abs_mps3"] == pytest.approx(0.0, abs=1e-9)
    assert m["share_comfort_all"] == 1.0


def test_tight_turn_breaks_the_lateral_and_yaw_limits():
    ego = circle(radius=10.0, speed=10.0, duration=1.0)  # a_lat = 10 m/s^2, yaw rate 1 rad/s
    m = episode_metrics(make_trace(ego), dt=DT)
    assert m["share_comfort_a_lat"] == 0.0
    assert m["share_comfort_yaw_rate"] == 0.0
    assert m["share_comfort_a_lon"] == 1.0
    assert m["share_comfort_all"] == 0.0


def test_mean_speed_is_over_the_samples_after_the_reset():
    m = episode_metrics(make_trace(straight([0.0, 10.0, 20.0])), dt=DT)
    assert m["mean_speed_mps"] == pytest.approx(15.0)
    assert m["distance_m"] == pytest.approx(0.5 + 1.5)


def test_path_length_follows_a_polyline():
    assert path_length(np.array([[0, 0], [3, 4], [3, 10]])) == pytest.approx(11.0)
    assert path_length(np.array([[1.0, 2.0]])) == 0.0


# ---------------------------------------------------------------------------------------- safety margin


def test_car_ahead_closing_at_known_speed_gives_known_ttc_and_gap():
    ego_speed, lead_speed, n = 20.0, 15.0, 20
    ego = [[ego_speed * DT * k, 0.0, ego_speed, 0.0] for k in range(n + 1)]
    others = [[[50.0 + lead_speed * DT * k, 0.2, 0.0],  # the leader (slightly off centre)
               [10.0 + ego_speed * DT * k, 4.0, 0.0],   # closer, but in the next lane
               [-8.0 + ego_speed * DT * k, 0.0, 0.0]]   # a follower
              for k in range(n + 1)]
    m = episode_metrics(make_trace(ego, others), dt=DT)

    # gap = 50 - 5 t - 5 (bumper to bumper), closing 5 m/s; smallest at t = 2 s: 35 m, TTC 7 s
    assert m["min_gap_m"] == pytest.approx(35.0)
    assert m["min_ttc_s"] == pytest.approx(7.0)
    gap, closing = lead_gaps(np.array(ego), others, DT, corridor_margin=0.5, **SIZES)
    np.testing.assert_allclose(gap, 45.0 - 5.0 * DT * np.arange(n + 1))
    assert np.isnan(closing[0])
    np.testing.assert_allclose(closing[1:], 5.0)
    assert m["collision"] is False


def test_opening_gap_has_no_ttc_and_gap_at_start():
    ego = [[20.0 * DT * k, 0.0, 20.0, 0.0] for k in range(11)]
    others = [[[30.0 + 25.0 * DT * k, 0.0, 0.0]] for k in range(11)]
    m = episode_metrics(make_trace(ego, others), dt=DT)
    assert m["min_ttc_s"] is None
    assert m["min_gap_m"] == pytest.approx(25.0)


def test_nobody_ahead_leaves_gap_and_ttc_undefined():
    ego = [[20.0 * DT * k, 0.0, 20.0, 0.0] for k in range(11)]
    others = [[[20.0 * DT * k - 30.0, 0.0, 0.0], [20.0 * DT * k + 30.0, -4.0, 0.0]] for k in range(11)]
    m = episode_metrics(make_trace(ego, others), dt=DT)
    assert m["min_gap_m"] is None and m["min_ttc_s"] is None


def test_corridor_follows_the_ego_heading():
    # the ego drives along +y; a car 20 m up the y axis is ahead, one 20 m along +x is beside
    ego = np.array([[0.0, 0.0, 10.0, math.pi / 2], [0.0, 1.0, 10.0, math.pi / 2]])
    others = [np.array([[0.0, 20.0, math.pi / 2], [20.0, 0.0, 0.0]])] * 2
    gap, closing = lead_gaps(ego, others, DT, corridor_margin=0.5, **SIZES)
    np.testing.assert_allclose(gap, [15.0, 14.0])
    assert closing[1] == pytest.approx(10.0)


def test_ttc_is_zero_once_the_gap_is_gone_and_undefined_when_not_closing():
    ttc = time_to_collision(np.array([10.0, -1.0, 10.0, np.nan]), np.array([2.0, 3.0, -1.0, 5.0]))
    assert ttc[0] == pytest.approx(5.0) and ttc[1] == 0.0
    assert np.isnan(ttc[2]) and np.isnan(ttc[3])


# ------------------------------------------------------------------------------------------- collisions


def one_contact(other_row, ego_row=(0.0, 0.0, 10.0, 0.0), crashed=None):
    """Metrics of a two-time trace whose second recorded time has the given other vehicle."""
    ego = [[ego_row[0] - 1.0, ego_row[1], ego_row[2], ego_row[3]], list(ego_row)]
    far = [1000.0, 1000.0, 0.0]
    return episode_metrics(make_trace(ego, [[far], [other_row]]), dt=DT, crashed=crashed)


def test_overlap_is_a_collision_and_front_contact_is_at_fault():
    m = one_contact([4.0, 0.5, 0.0])  # into the car ahead
    assert m["collision"] is True and m["at_fault_collision"] is True
    assert m["first_contact_time_s"] == pytest.approx(DT)
    assert m["survived_time_s"] == pytest.approx(DT)


def test_rear_contact_is_a_collision_not_at_fault():
    m = one_contact([-4.0, 0.0, 0.0])  # hit from behind
    assert m["collision"] is True and m["at_fault_collision"] is False


def test_side_contact_at_fault_only_when_it_reaches_the_front_half():
    behind_centre = one_contact([-3.0, 1.9, 0.0])  # spans x in [-5.5, -0.5]: the rear half only
    assert behind_centre["collision"] is True and behind_centre["at_fault_collision"] is False
    ahead_of_centre = one_contact([2.0, 1.9, 0.0])  # spans x in [-0.5, 4.5]
    assert ahead_of_centre["collision"] is True and ahead_of_centre["at_fault_collision"] is True


def test_front_half_turns_with_the_ego_heading():
    heading_up = (0.0, 0.0, 10.0, math.pi / 2)
    assert one_contact([0.0, 4.0, math.pi / 2], ego_row=heading_up)["at_fault_collision"] is True
    assert one_contact([0.0, -4.0, math.pi / 2], ego_row=heading_up)["at_fault_collision"] is False


def test_clear_footprints_are_no_collision_unless_the_simulator_says_so():
    clear = one_contact([6.0, 0.0, 0.0])  # 1 m bumper to bumper
    assert clear["collision"] is False and clear["at_fault_collision"] is False
    assert clear["first_contact_time_s"] is None
    flagged = one_contact([6.0, 0.0, 0.0], crashed=True)  # contact between recorded times
    assert flagged["collision"] is True and flagged["at_fault_collision"] is True
    flagged_rear = one_contact([-6.0, 0.0, 0.0], crashed=True)
    assert flagged_rear["collision"] is True and flagged_rear["at_fault_collision"] is False


# ------------------------------------------------------------------------------------ road and lanes


def test_lane_changes_count_id_changes_on_the_same_road():
    lanes = [None, ("a", "b", 0), ("a", "b", 0), ("a", "b", 1), None, ("a", "b", 2),
             ("b", "c", 2), ("b", "c", 1), ("b", "c", 1)]
    assert lane_changes(lanes) == 3  # 0->1, 1->2 across the None, 2->1 on the next road
    assert lane_changes([("a", "b", 0)] * 4) == 0
    assert lane_changes([("a", "b", 1), ("b", "c", 0)]) == 0  # the next road segment, not a change
    m = episode_metrics(make_trace(straight([20.0] * 9), lanes=lanes), dt=DT)
    assert m["lane_changes"] == 3


def test_on_road_flags_give_off_road_and_its_step_count():
    on_road = [True, True, False, False, True, False]
    m = episode_metrics(make_trace(straight([20.0] * 6), on_road=on_road), dt=DT)
    assert m["off_road"] is True and m["off_road_steps"] == 3
    m = episode_metrics(make_trace(straight([20.0] * 6)), dt=DT)
    assert m["off_road"] is False and m["off_road_steps"] == 0
    # Where the env places the ego at the reset is not the driver's doing: only the steps after it count.
    m = episode_metrics(make_trace(straight([20.0] * 6), on_road=[False, True, True, True, True, True]), dt=DT)
    assert m["off_road"] is False and m["off_road_steps"] == 0


# ---------------------------------------------------------------------------------------------- planner


def test_planner_times_iterations_fallbacks_and_counts():
    modes = ["planned"] * 7 + ["fallback_shifted", "fallback_brake", "fallback_shifted"]
    statuses = ["converged"] * 6 + ["max_iterations"] * 3 + ["none"]
    m = episode_metrics(make_trace(straight([20.0] * 11), modes=modes, statuses=statuses,
                                   step_times=[0.001 * (k + 1) for k in range(10)],
                                   solve_times=[0.0005 * (k + 1) for k in range(10)],
                                   iterations=[1, 2, 3, 4, 5, 6, 7, 8, 9, 15]), dt=DT)
    # 1..10 ms, linear percentiles: p50 = 5.5, p95 = 9.55
    assert m["planning_ms_p50"] == pytest.approx(5.5)
    assert m["planning_ms_p95"] == pytest.approx(9.55)
    assert m["planning_ms_max"] == pytest.approx(10.0)
    assert m["solve_ms_p50"] == pytest.approx(2.75)
    assert m["solve_ms_p95"] == pytest.approx(4.775)
    assert m["iterations_mean"] == pytest.approx(6.0) and m["iterations_max"] == 15
    assert m["fallbacks"] == 3
    assert m["modes"] == {"fallback_brake": 1, "fallback_shifted": 2, "planned": 7}
    assert m["statuses"] == {"converged": 6, "max_iterations": 3, "none": 1}


def test_reset_only_trace_is_json_with_undefined_values_as_none():
    m = episode_metrics(make_trace([[0.0, 0.0, 15.0, 0.0]]), dt=DT)
    json.dumps(m, allow_nan=False)
    assert m["steps"] == 0 and m["distance_m"] == 0.0 and m["mean_speed_mps"] == 15.0
    for key in ("a_lon_max_abs_mps2", "jerk_lon_rms_mps3", "share_comfort_all", "planning_ms_p50",
                "iterations_mean", "min_ttc_s", "min_gap_m"):
        assert m[key] is None, key


def test_full_metrics_are_strict_json_of_python_scalars():
    ego = [[20.0 * DT * k, 0.0, 20.0, 0.0] for k in range(11)]
    others = [[[40.0 + 15.0 * DT * k, 0.0, 0.0]] for k in range(11)]
    m = episode_metrics(make_trace(ego, others), dt=DT)
    json.dumps(m, allow_nan=False)
    for key, value in m.items():
        if isinstance(value, dict):
            assert all(type(v) is int for v in value.values()), key
        else:
            assert value is None or type(value) in (bool, int, float), (key, type(value))


# ---------------------------------------------------------------------------------------------- rates


@pytest.mark.parametrize("successes, n, low, high", [
    (0, 20, 0.0, 0.1611),
    (10, 20, 0.2993, 0.7007),
    (20, 20, 0.8389, 1.0),
    (1, 10, 0.0179, 0.4042),
])
def test_wilson_interval_known_values(successes, n, low, high):
    lo, hi = wilson_interval(successes, n)
    assert 0.0 <= lo <= successes / n <= hi <= 1.0
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_wilson_interval_edge_cases():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
    narrow = wilson_interval(50, 100, z=1.0)
    wide = wilson_interval(50, 100)
    assert wide[0] < narrow[0] < 0.5 < narrow[1] < wide[1]


# --------------------------------------------------------------------------------------------------
# nuPlan's comfort check, time headway, lane changes per km, emergencies

from cilqr_agent.evaluation.metrics import (  # noqa: E402
    NUPLAN_SIGNALS,
    emergencies,
    fallbacks,
    nuplan_comfortable,
    nuplan_signals,
    per_km,
    savgol_window,
    time_headway,
)


@pytest.mark.parametrize("seconds,dt,samples,window", [
    (0.8, 0.1, 100, 9),     # 8 samples -> the odd 9
    (0.8, 0.2, 100, 5),     # 4 -> 5
    (1.5, 0.2, 100, 9),     # 7.5 rounds to 8 -> 9
    (0.5, 0.2, 100, 3),     # 2.5 rounds to 2, but a quadratic needs 3
    (1.5, 0.2, 6, 5),       # no wider than the series (and odd)
    (1.5, 0.2, 2, None),    # too short for a quadratic
])
def test_savgol_window_in_seconds(seconds, dt, samples, window):
    assert savgol_window(seconds, dt, samples) == window


def test_constant_acceleration_on_a_circle_gives_exact_filtered_signals():
    # Speed grows linearly (a = 1.5), heading linearly (omega = 0.1): a quadratic Savitzky-Golay filter
    # reproduces polynomials of degree <= 2 exactly, so each signal is known in closed form everywhere.
    dt, n = 0.2, 60
    t = dt * np.arange(n)
    speed, heading = 10.0 + 1.5 * t, 0.3 + 0.1 * t
    s = nuplan_signals(speed, heading, dt)
    assert set(s) == set(NUPLAN_SIGNALS)
    np.testing.assert_allclose(s["a_lon"], 1.5, atol=1e-9)
    np.testing.assert_allclose(s["yaw_rate"], 0.1, atol=1e-9)
    np.testing.assert_allclose(s["jerk_lon"], 0.0, atol=1e-9)
    np.testing.assert_allclose(s["yaw_accel"], 0.0, atol=1e-9)
    # a_lat = v omega is linear in t: the smoothing filter leaves it as it is.
    np.testing.assert_allclose(s["a_lat"], 0.1 * speed, atol=1e-9)
    # |a| = hypot(1.5, 0.1 v) grows with v = 10 + 1.5 t: its derivative is 0.1 v * 0.15 / |a| (a curve, so
    # only inside the series, where the window is centred, is the filtered slope close to the true one).
    true = (0.1 * speed) * 0.15 / np.hypot(1.5, 0.1 * speed)
    np.testing.assert_allclose(s["jerk"][5:-5], true[5:-5], rtol=2e-3)
    # 2.4 m/s^2 is the upper limit: 1.5 passes, a_lat reaches 0.1 * 21.8 = 2.18 < 4.89, yaw rate 0.1 < 0.95.
    assert nuplan_comfortable(s) is True


def test_comfort_check_fails_on_one_sample_and_is_strict_at_the_limit():
    dt, n = 0.2, 40
    t = dt * np.arange(n)
    heading = np.zeros(n)
    assert nuplan_comfortable(nuplan_signals(20.0 + 2.4 * t, heading, dt)) is False   # a_lon == 2.40: not inside
    assert nuplan_comfortable(nuplan_signals(20.0 + 2.39 * t, heading, dt)) is True
    speed = np.full(n, 20.0)
    speed[20:] -= 3.0  # one hard brake step: -15 m/s^2 between two samples, smoothed but far beyond -4.05
    signals = nuplan_signals(speed, heading, dt)
    assert signals["a_lon"].min() < -4.05 and nuplan_comfortable(signals) is False


def test_comfort_check_is_undefined_for_a_series_too_short_to_filter():
    assert nuplan_comfortable(nuplan_signals([20.0, 20.0], [0.0, 0.0], 0.2)) is None


def test_time_headway_is_gap_over_speed_where_someone_is_ahead_and_the_ego_moves():
    gap = np.array([np.nan, 30.0, 10.0, -1.0, 5.0])
    speed = np.array([20.0, 20.0, 20.0, 20.0, 0.5])
    np.testing.assert_allclose(time_headway(gap, speed), [np.nan, 1.5, 0.5, 0.0, np.nan])


def test_lane_changes_per_km_and_mode_counts():
    assert per_km(3, 1500.0) == pytest.approx(2.0)
    assert per_km(0, 0.0) is None
    modes = ["planned", "emergency", "fallback_brake", "planned", "error_brake", "emergency"]
    assert emergencies(modes) == 2
    assert fallbacks(modes) == 2  # an emergency plan is a plan: not a fallback


def test_episode_metrics_report_headway_share_and_nuplan_pass():
    # The ego at 20 m/s follows a car 15 m (bumper to bumper: 10 m, headway 0.5 s) ahead for the first
    # half of the episode; then the car is 45 m ahead (40 m, 2 s).
    n, v = 21, 20.0
    ego = [[v * DT * k, 0.0, v, 0.0] for k in range(n)]
    others = [[[v * DT * k + (15.0 if k <= 10 else 45.0), 0.0, 0.0]] for k in range(n)]
    m = episode_metrics(make_trace(ego, others), dt=DT, **SIZES)
    assert m["min_headway_s"] == pytest.approx(0.5)
    assert m["share_headway_below_1s"] == pytest.approx(10 / 20)  # times 1..10 of the 20 after the reset
    assert m["nuplan_comfortable"] is True
    assert m["nuplan_a_lon_max_mps2"] == pytest.approx(0.0, abs=1e-9)
    assert m["emergencies"] == 0 and m["lane_changes_per_km"] == pytest.approx(0.0)


def test_a_stall_is_standing_still_with_the_road_ahead_free():
    from cilqr_agent.evaluation.metrics import STALL_TIME, longest_stall

    dt = 0.2
    speed = np.array([10.0] * 5 + [0.2] * 20 + [10.0] * 5)       # 4 s nearly standing
    free = np.full(speed.shape, np.nan)                           # nobody ahead
    assert longest_stall(speed, free, dt) == pytest.approx(4.0) and 4.0 >= STALL_TIME
    queue = free.copy()
    queue[5:25] = 6.0                                             # a car 6 m ahead all along: queueing
    assert longest_stall(speed, queue, dt) == 0.0
    queue[15:25] = np.nan                                         # it drives off after 2 s: 2 s of stall
    assert longest_stall(speed, queue, dt) == pytest.approx(2.0)
