"""Closed-loop benchmark of the low-level MPC (:mod:`drone_agent.mpc`).

The MPC runs every dt on the state of a small velocity-tracking vehicle integrated at
100 Hz (:class:`TrackingVehicle`, a stand-in for the simulator's vehicle with the same
limits) and flies it through lists of viewpoints.  ``python -m drone_agent.bench_mpc``
prints one row per solver for :func:`closed_loop_benchmark` and :func:`fence_benchmark`.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace

import numpy as np

from .mpc import (POSITION, SOLVERS, STATE_SIZE, VELOCITY, YAW, LowLevelMpc, MpcConfig,
                  Setpoint, clip_goal_to_fence, wrap_angle)

VEHICLE_RATE_HZ = 100.0
# Six viewpoints 10-30 m apart (x, y, z, yaw in degrees), with large yaw changes and one
# across the +-180 deg seam, inside a 100 x 60 m fence.
BENCHMARK_VIEWPOINTS = np.array([
    [20.0, 0.0, 10.0, 90.0],
    [20.0, 25.0, 15.0, 179.0],
    [0.0, 30.0, 8.0, -150.0],
    [-25.0, 15.0, 12.0, -60.0],
    [-10.0, -5.0, 20.0, 45.0],
    [5.0, -20.0, 10.0, 0.0],
])
BENCHMARK_START = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.0])
BENCHMARK_FENCE = {"fence_x": (-50.0, 50.0), "fence_y": (-30.0, 40.0),
                   "altitude": (2.0, 40.0)}


@dataclass
class TrackingVehicle:
    """A drone whose autopilot tracks a velocity setpoint as fast as its limits allow.

    Each 1/100 s substep the velocity moves towards the setpoint's velocity by at most
    ``max_accel`` * h (Euclidean norm), the speed is capped at ``max_speed`` and the yaw
    moves towards the setpoint's yaw at most ``max_yaw_rate`` * h.  ``state`` is the MPC
    state (x, y, z, vx, vy, vz, yaw).
    """

    state: np.ndarray
    max_speed: float
    max_accel: float
    max_yaw_rate: float

    @classmethod
    def from_config(cls, state: np.ndarray, config: MpcConfig) -> TrackingVehicle:
        return cls(np.asarray(state, dtype=float).copy(), config.max_speed,
                   config.max_accel, config.max_yaw_rate)

    def follow(self, setpoint: Setpoint, duration_s: float) -> list[np.ndarray]:
        """Track ``setpoint`` for ``duration_s``; returns the state after every substep."""
        h = 1.0 / VEHICLE_RATE_HZ
        history = []
        for _ in range(round(duration_s * VEHICLE_RATE_HZ)):
            velocity = self.state[VELOCITY].copy()
            change = setpoint.velocity - velocity
            largest = self.max_accel * h
            new_velocity = velocity + change * (largest / max(float(np.linalg.norm(change)),
                                                              largest))
            speed = float(np.linalg.norm(new_velocity))
            if speed > self.max_speed:
                new_velocity *= self.max_speed / speed
            yaw_step = np.clip(wrap_angle(setpoint.yaw - self.state[YAW]),
                               -self.max_yaw_rate * h, self.max_yaw_rate * h)
            self.state[POSITION] += 0.5 * (velocity + new_velocity) * h
            self.state[VELOCITY] = new_velocity
            self.state[YAW] = wrap_angle(self.state[YAW] + yaw_step)
            history.append(self.state.copy())
        return history


def goal_reached(state: np.ndarray, goal: np.ndarray, position_tol: float = 0.5,
                 yaw_tol: float = math.radians(5.0), speed_tol: float = 0.2) -> bool:
    """Within ``position_tol`` m and ``yaw_tol`` rad of the viewpoint, nearly hovering."""
    return (np.linalg.norm(state[POSITION] - goal[0:3]) <= position_tol
            and abs(wrap_angle(state[YAW] - goal[3])) <= yaw_tol
            and np.linalg.norm(state[VELOCITY]) <= speed_tol)


def fly_to(mpc: LowLevelMpc, vehicle: TrackingVehicle, goal: np.ndarray,
           max_steps: int, on_step=None) -> tuple[list, bool]:
    """Closed loop until the goal (clipped into the fence) is reached or ``max_steps``
    MPC steps; ``on_step`` (result, substep states) is called after each step.  Returns
    (results, reached)."""
    admissible = clip_goal_to_fence(goal, mpc.config)
    results = []
    for _ in range(max_steps):
        if goal_reached(vehicle.state, admissible):
            return results, True
        result = mpc.solve(vehicle.state, goal)
        history = vehicle.follow(result.next_setpoint(), mpc.config.dt)
        results.append(result)
        if on_step is not None:
            on_step(result, history)
    return results, goal_reached(vehicle.state, admissible)


def random_viewpoints(seed: int, count: int, start: np.ndarray, config: MpcConfig,
                      spacing: tuple[float, float] = (10.0, 30.0)) -> np.ndarray:
    """``count`` viewpoints (x, y, z, yaw deg), each 10-30 m from the one before (the
    first from ``start``) in a random direction, inside the fence, with random yaws."""
    rng = np.random.default_rng(seed)
    lower, upper = config.position_bounds
    viewpoints, position = [], start[POSITION]
    while len(viewpoints) < count:
        direction = rng.normal(size=3)
        candidate = position + rng.uniform(*spacing) * direction / np.linalg.norm(direction)
        if np.all(candidate > lower) and np.all(candidate < upper):
            viewpoints.append(np.append(candidate, rng.uniform(-180.0, 180.0)))
            position = candidate
    return np.array(viewpoints)


def fly_flights(config: MpcConfig, flights: list[np.ndarray], start: np.ndarray,
                max_steps_per_goal: int) -> dict:
    """Each flight (rows x, y, z, yaw deg) from ``start`` with a fresh controller and
    vehicle; returns the summary of :func:`closed_loop_benchmark`."""
    lower, upper = config.position_bounds
    times, successes, reached, goals = [], [], 0, 0
    position_errors, yaw_errors, excursions = [0.0], [0.0], [0.0]

    def record(result, history):
        times.append(result.solve_time_s)
        successes.append(result.ok)
        positions = np.array(history)[:, POSITION]
        excursions.append(float(np.max(np.maximum(lower - positions, positions - upper))))

    for flight in flights:
        mpc = LowLevelMpc(config)
        vehicle = TrackingVehicle.from_config(start, config)
        for viewpoint in flight:
            goal = np.append(viewpoint[0:3], math.radians(viewpoint[3]))
            _, arrived = fly_to(mpc, vehicle, goal, max_steps_per_goal, record)
            goals += 1
            reached += arrived
            if arrived:
                admissible = clip_goal_to_fence(goal, config)
                position_errors.append(np.linalg.norm(vehicle.state[POSITION]
                                                      - admissible[0:3]))
                yaw_errors.append(abs(wrap_angle(vehicle.state[YAW] - admissible[3])))
    times_ms = 1e3 * np.array(times)
    return {
        "solver": config.solver,
        "median_ms": float(np.median(times_ms)),
        "p95_ms": float(np.percentile(times_ms, 95)),
        "max_ms": float(np.max(times_ms)),
        "success_rate": float(np.mean(successes)),
        "steps": len(times),
        "fallbacks": int(len(successes) - np.sum(successes)),
        "goals_reached": f"{reached}/{goals}",
        "final_position_error_m": float(max(position_errors)),
        "final_yaw_error_deg": float(np.degrees(max(yaw_errors))),
        "fence_excursion_m": max(excursions),
    }


def closed_loop_benchmark(solver: str = "sqpmethod", viewpoints: np.ndarray | None = None,
                          start: np.ndarray | None = None, seeds: int = 0,
                          max_steps_per_goal: int = 400, **config_overrides) -> dict:
    """Closed-loop flights with the MPC: one through ``viewpoints`` (x, y, z, yaw deg;
    default :data:`BENCHMARK_VIEWPOINTS`) and one through 6 :func:`random_viewpoints`
    per seed in ``range(seeds)``, each from ``start`` with a fresh controller.

    Returns the solver, median, p95 and max solve time (ms, wall time of the solver
    call), success rate (share of steps the solver succeeded), steps, fallbacks, goals
    reached, the worst final position (m) and yaw (deg) error at the goals reached, and
    how far the vehicle ever went outside the fence (m, 0: never).
    """
    start = BENCHMARK_START if start is None else np.asarray(start, dtype=float)
    assert start.shape == (STATE_SIZE,)
    config = replace(MpcConfig(**{**BENCHMARK_FENCE, **config_overrides}), solver=solver)
    flights = [BENCHMARK_VIEWPOINTS if viewpoints is None else np.asarray(viewpoints)]
    flights += [random_viewpoints(seed, 6, start, config) for seed in range(seeds)]
    return fly_flights(config, flights, start, max_steps_per_goal)


def fence_benchmark(solver: str = "sqpmethod", seeds: int = 10, goals_per_seed: int = 5,
                    max_steps_per_goal: int = 400) -> dict:
    """Like :func:`closed_loop_benchmark`, in a 30 x 20 x 10 m fence with goals drawn in
    a box 1.6 times as large, so most lie outside it and the drone stops at the fence."""
    config = MpcConfig(fence_x=(-15.0, 15.0), fence_y=(-10.0, 10.0), altitude=(2.0, 12.0),
                       solver=solver)
    lower, upper = config.position_bounds
    flights = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        positions = rng.uniform(1.6 * lower, 1.6 * upper, size=(goals_per_seed, 3))
        yaws = rng.uniform(-180.0, 180.0, size=(goals_per_seed, 1))
        flights.append(np.hstack([positions, yaws]))
    start = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0])
    return fly_flights(config, flights, start, max_steps_per_goal)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solvers", default=",".join(SOLVERS),
                        help="comma-separated, from " + ", ".join(SOLVERS))
    parser.add_argument("--seeds", type=int, default=10,
                        help="random flights per benchmark (default 10)")
    args = parser.parse_args(argv)
    columns = ("solver", "median_ms", "p95_ms", "max_ms", "success_rate", "steps",
               "fallbacks", "goals_reached", "final_position_error_m", "final_yaw_error_deg",
               "fence_excursion_m")
    for title, benchmark in (("viewpoints 10-30 m apart", closed_loop_benchmark),
                             ("goals at and beyond the fence", fence_benchmark)):
        print(f"{title}:")
        print("  ".join(f"{c:>12}" for c in columns))
        for solver in args.solvers.split(","):
            row = benchmark(solver, seeds=args.seeds)
            print("  ".join(f"{row[c]:>12.4g}" if isinstance(row[c], float)
                            else f"{row[c]:>12}" for c in columns))


if __name__ == "__main__":
    main()
