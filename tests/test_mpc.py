"""Eq. (13): the drone's low-level MPC, in closed loop with a velocity-tracking vehicle."""

import math

import numpy as np
import pytest

from drone_agent.bench_mpc import TrackingVehicle, closed_loop_benchmark, fly_to
from drone_agent.mpc import (ACCEL, POSITION, SOLVERS, VELOCITY, YAW, YAW_RATE, LowLevelMpc,
                             MpcConfig, braking_input, clip_goal_to_fence, rollout,
                             transition_matrices, unwrap_goal_yaw, wrap_angle)

FENCE = {"fence_x": (-20.0, 20.0), "fence_y": (-15.0, 15.0), "altitude": (2.0, 15.0)}
CONFIG = MpcConfig(**FENCE)
START = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0])
# Solver tolerance on constraints.  The vehicle reaches the commanded velocity sooner than
# the plan's constant acceleration would, which at the fence overshoots by up to 0.1 mm.
PLAN_TOL = 1e-6
VEHICLE_TOL = 1e-3


def goal(x, y, z, yaw_deg):
    return np.array([x, y, z, math.radians(yaw_deg)])


def assert_plan_within_bounds(result, config):
    lower, upper = config.position_bounds
    planned = result.positions[1:]
    assert np.all(planned >= lower - PLAN_TOL) and np.all(planned <= upper + PLAN_TOL)
    assert np.all(np.linalg.norm(result.velocities[1:], axis=1)
                  <= config.max_speed + PLAN_TOL)
    assert np.all(np.linalg.norm(result.inputs[:, ACCEL], axis=1)
                  <= config.max_accel + PLAN_TOL)
    assert np.all(np.abs(result.inputs[:, YAW_RATE]) <= config.max_yaw_rate + PLAN_TOL)
    # the plan obeys f: the states are the rollout of the inputs
    np.testing.assert_allclose(rollout(result.states[0], result.inputs, config),
                               result.states, atol=1e-6)


def fly(config, start, target, max_steps=300):
    """Closed loop; checks every plan and every 100 Hz vehicle state against the bounds."""
    mpc = LowLevelMpc(config)
    vehicle = TrackingVehicle.from_config(start, config)
    lower, upper = config.position_bounds
    last = [np.asarray(start, dtype=float)]

    def check(result, history):
        assert result.ok, result.status
        assert_plan_within_bounds(result, config)
        states = np.vstack([last[-1], history])  # the substeps and the state before them
        last.append(states[-1])
        assert np.all(states[:, POSITION] >= lower - VEHICLE_TOL)
        assert np.all(states[:, POSITION] <= upper + VEHICLE_TOL)
        assert np.all(np.linalg.norm(states[:, VELOCITY], axis=1)
                      <= config.max_speed + PLAN_TOL)
        rate_hz = len(history) / config.dt
        accels = np.diff(states[:, VELOCITY], axis=0) * rate_hz
        assert np.all(np.linalg.norm(accels, axis=1) <= config.max_accel + PLAN_TOL)
        yaw_rates = wrap_angle(np.diff(states[:, YAW])) * rate_hz
        assert np.all(np.abs(yaw_rates) <= config.max_yaw_rate + PLAN_TOL)

    results, reached = fly_to(mpc, vehicle, target, max_steps, check)
    return mpc, vehicle, results, reached


def test_dynamics_are_exact_for_constant_acceleration():
    A, B = transition_matrices(0.5)
    y = np.array([1.0, 2.0, 3.0, 1.0, 0.0, -1.0, 0.2])
    rho = np.array([2.0, 0.0, 0.0, 0.4])
    # x + v t + a t^2 / 2, v + a t, yaw + r t with t = 0.5
    np.testing.assert_allclose(A @ y + B @ rho, [1.75, 2.0, 2.5, 2.0, 0.0, -1.0, 0.4])


def test_reaches_goal_in_closed_loop_within_bounds():
    target = goal(15.0, 8.0, 10.0, 120.0)
    _, vehicle, results, reached = fly(CONFIG, START, target)
    assert reached
    assert np.linalg.norm(vehicle.state[POSITION] - target[0:3]) <= 0.5
    assert abs(wrap_angle(vehicle.state[YAW] - target[3])) <= math.radians(5.0)
    assert not any(r.fallback for r in results)
    # about 18 m at up to 5 m/s: no dawdling
    assert len(results) * CONFIG.dt < 8.0


def test_goal_outside_fence_stops_at_fence():
    target = goal(35.0, -30.0, 25.0, 0.0)  # beyond x max, y min and the ceiling
    clipped = clip_goal_to_fence(target, CONFIG)
    np.testing.assert_allclose(clipped, [20.0, -15.0, 15.0, 0.0])
    _, vehicle, _, reached = fly(CONFIG, START, target, max_steps=400)
    # fly() checked that no plan and no vehicle state ever left the fence
    assert reached
    assert np.linalg.norm(vehicle.state[POSITION] - clipped[0:3]) <= 0.5


def test_fast_approach_towards_fence_brakes_in_time():
    # full speed at the fence, 8 m away: the terminal braking margin must slow it down
    start = np.array([12.0, 0.0, 8.0, 5.0, 0.0, 0.0, 0.0])
    _, vehicle, _, reached = fly(CONFIG, start, goal(50.0, 0.0, 8.0, 0.0), max_steps=400)
    assert reached
    assert vehicle.state[0] == pytest.approx(20.0, abs=0.5)


def test_start_below_minimum_altitude_climbs_into_the_fence():
    # on the ground after take-off was handed over, 1.5 m below the 2 m floor
    floor = CONFIG.altitude[0]
    mpc = LowLevelMpc(CONFIG)
    vehicle = TrackingVehicle.from_config(np.array([0.0, 0.0, 0.5, 0, 0, 0, 0]), CONFIG)
    for _ in range(60):
        altitude = vehicle.state[2]
        result = mpc.solve(vehicle.state, goal(5.0, 0.0, 6.0, 0.0))
        assert result.ok, result.status
        # the floor is widened down to the start, no further: it never plans lower
        assert np.all(result.positions[1:, 2] >= min(floor, altitude) - PLAN_TOL)
        vehicle.follow(result.next_setpoint(), CONFIG.dt)
        assert vehicle.state[2] >= min(floor, altitude) - VEHICLE_TOL
    assert vehicle.state[2] > floor


def test_yaw_turns_the_short_way_across_180_degrees():
    start = START.copy()
    start[YAW] = math.radians(170.0)
    target = goal(0.0, 0.0, 5.0, -170.0)
    np.testing.assert_allclose(unwrap_goal_yaw(target, start[YAW])[3], math.radians(190.0))
    mpc = LowLevelMpc(CONFIG)
    first = mpc.solve(start, target)
    assert first.yaw_rate > 0  # counter-clockwise, through 180 deg
    assert first.yaws[-1] - first.yaws[0] == pytest.approx(math.radians(20.0), abs=0.05)
    _, vehicle, results, reached = fly(CONFIG, start, target)
    assert reached
    assert all(r.yaw_rate >= -1e-6 for r in results)  # never back the long way round
    turned = sum(r.yaw_rate * CONFIG.dt for r in results)
    left = wrap_angle(target[3] - vehicle.state[YAW])
    assert turned + left == pytest.approx(math.radians(20.0), abs=1e-3)


def test_goal_at_start_gives_zero_command():
    state = np.array([3.0, -2.0, 6.0, 0.0, 0.0, 0.0, 0.5])
    result = LowLevelMpc(CONFIG).solve(state, np.array([3.0, -2.0, 6.0, 0.5]))
    assert result.ok
    assert np.all(np.isfinite(result.states)) and np.all(np.isfinite(result.inputs))
    np.testing.assert_allclose(result.inputs, 0.0, atol=1e-4)
    np.testing.assert_allclose(result.positions - state[POSITION], 0.0, atol=1e-5)


@pytest.mark.parametrize("solver", SOLVERS)
def test_warm_start_reduces_iterations(solver):
    # iteration counts are deterministic; the active-set SQP gains most (about a third
    # of the iterations), the interior-point solvers 10-20 %
    config = MpcConfig(**FENCE, solver=solver)
    mpc, cold = LowLevelMpc(config), LowLevelMpc(config)
    vehicle = TrackingVehicle.from_config(START, config)
    target = goal(15.0, 5.0, 8.0, 60.0)
    warm_iterations = cold_iterations = 0
    for _ in range(40):
        result = mpc.solve(vehicle.state, target)
        cold_iterations += cold.solve(vehicle.state, target).iterations
        cold.reset()
        warm_iterations += result.iterations
        vehicle.follow(result.next_setpoint(), config.dt)
    assert warm_iterations < 0.9 * cold_iterations


def force_failure(mpc, monkeypatch):
    """Make the solver return NaN, as a crashed solve would."""
    solver = mpc._solver

    def failing(**kwargs):
        solution = solver(**kwargs)
        solution["x"] = solution["x"] * np.nan
        return solution

    monkeypatch.setattr(mpc, "_solver", failing)
    monkeypatch.setattr(failing, "stats", solver.stats, raising=False)


def test_failure_falls_back_to_the_shifted_previous_plan(monkeypatch):
    mpc = LowLevelMpc(CONFIG)
    vehicle = TrackingVehicle.from_config(START, CONFIG)
    target = goal(15.0, 5.0, 8.0, 60.0)
    for _ in range(10):
        previous = mpc.solve(vehicle.state, target)
        vehicle.follow(previous.next_setpoint(), CONFIG.dt)
    force_failure(mpc, monkeypatch)
    result = mpc.solve(vehicle.state, target)
    assert result.fallback and not result.ok
    # the command is the previous plan's second input: no jump
    np.testing.assert_allclose(result.inputs[:-1], previous.inputs[1:])
    np.testing.assert_allclose(result.states[:-1], previous.states[1:])
    assert_plan_within_bounds(result, CONFIG)
    # the appended last stage brakes
    assert (np.linalg.norm(result.velocities[-1])
            < np.linalg.norm(result.velocities[-2]))
    # and it keeps shifting while the solver keeps failing
    again = mpc.solve(vehicle.state, target)
    np.testing.assert_allclose(again.inputs[:-1], result.inputs[1:])


def test_failure_without_a_plan_brakes():
    # max_iter = 0: the solver stops before converging, and there is no previous plan
    config = MpcConfig(**FENCE, max_iter=0)
    state = np.array([0.0, 0.0, 5.0, 1.8, -2.4, 0.0, 0.0])  # 3 m/s
    result = LowLevelMpc(config).solve(state, goal(10.0, 0.0, 5.0, 0.0))
    assert result.fallback and not result.ok
    np.testing.assert_allclose(result.acceleration, -state[VELOCITY] / 3.0 * 4.0)
    assert result.yaw_rate == 0.0
    # 0.2 m/s less per 0.05 s stage, at rest after 15 stages and then hovering
    speeds = np.linalg.norm(result.velocities, axis=1)
    np.testing.assert_allclose(speeds, np.maximum(3.0 - 0.2 * np.arange(21), 0.0),
                               atol=1e-12)
    assert_plan_within_bounds(result, config)


def test_braking_input_stops_without_reversing():
    slow = np.array([0.1, 0.0, 0.0])
    np.testing.assert_allclose(braking_input(slow, CONFIG)[ACCEL], [-2.0, 0.0, 0.0])
    np.testing.assert_allclose(braking_input(np.zeros(3), CONFIG), 0.0)


def test_next_setpoint_is_the_plan_one_step_ahead():
    start = START.copy()
    start[YAW] = math.radians(179.0)
    result = LowLevelMpc(CONFIG).solve(start, goal(5.0, 0.0, 5.0, -175.0))
    setpoint = result.next_setpoint()
    np.testing.assert_allclose(setpoint.position, result.positions[1])
    np.testing.assert_allclose(setpoint.velocity, result.velocities[1])
    np.testing.assert_allclose(setpoint.acceleration, result.acceleration)
    assert -math.pi < setpoint.yaw <= math.pi  # wrapped, the plan's yaw is past 180 deg
    assert setpoint.yaw == pytest.approx(wrap_angle(result.yaws[1]))
    assert setpoint.time_s == CONFIG.dt


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_solver_gives_the_same_plan(solver):
    config = MpcConfig(**FENCE, solver=solver)
    result = LowLevelMpc(config).solve(START, goal(10.0, 5.0, 8.0, 90.0))
    assert result.ok, result.status
    reference = LowLevelMpc(CONFIG).solve(START, goal(10.0, 5.0, 8.0, 90.0))
    # the optimum is flat along some directions: compare the command, loosely the plan
    np.testing.assert_allclose(result.inputs[0], reference.inputs[0], atol=1e-3)
    np.testing.assert_allclose(result.inputs, reference.inputs, atol=2e-2)


@pytest.mark.parametrize("field, value", [
    ("horizon", 0), ("horizon", 2.5), ("dt", 0.0), ("max_speed", -1.0),
    ("max_accel", float("nan")), ("max_yaw_rate", float("inf")), ("input_weight", -1e-3),
    ("goal_smoothing", 0.0), ("fence_x", (5.0, -5.0)), ("altitude", (2.0,)),
    ("fence_y", (0.0, float("nan"))), ("solver", "snopt"), ("max_iter", -1),
])
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"MpcConfig\.{field}: "):
        MpcConfig(**{field: value})


def test_invalid_state_or_goal_raises():
    mpc = LowLevelMpc(CONFIG)
    with pytest.raises(ValueError, match="state"):
        mpc.solve(np.zeros(6), goal(0.0, 0.0, 5.0, 0.0))
    with pytest.raises(ValueError, match="goal"):
        mpc.solve(START, np.array([0.0, np.nan, 5.0, 0.0]))


def test_closed_loop_benchmark_reports():
    row = closed_loop_benchmark(viewpoints=[[10.0, 0.0, 10.0, 90.0]])
    assert row["goals_reached"] == "1/1" and row["success_rate"] == 1.0
    assert row["final_position_error_m"] <= 0.5 and row["final_yaw_error_deg"] <= 5.0
    assert 0 < row["median_ms"] <= row["p95_ms"] <= row["max_ms"]
    assert row["steps"] > 0 and row["fallbacks"] == 0
