"""The drone's low-level MPC (paper sec. 5.2.2, eq. 13): a pure controller, no I/O.

Every dt (tau_l = 0.05 s, 20 Hz) :meth:`LowLevelMpc.solve` takes the drone's state and the
viewpoint a_t = (x, y, z, yaw) chosen by the high-level policy and returns a plan over N
stages; the drone agent streams :meth:`MpcResult.next_setpoint` (position, velocity,
acceleration feed-forward and yaw at k = 1) to a velocity-tracking autopilot.

State and input, in the site's ground frame (x, y on the ground, z up, metres; yaw in rad,
counter-clockwise from +x)::

    y   = (x, y, z, vx, vy, vz, yaw)        STATE_SIZE = 7
    rho = (ax, ay, az, yaw_rate)            INPUT_SIZE = 4

Model f (:func:`transition_matrices`): a double integrator with zero-order-hold input,
exact for a vehicle that follows the commanded acceleration.  All bounds are hard:

* acceleration ``||a|| <= max_accel``, the Euclidean norm rather than per axis: a command
  inside the ball is inside any per-axis box too, so it is feasible whichever way the
  simulator or autopilot limits acceleration;
* speed ``||v_k|| <= max_speed`` for k = 1..N (y_0 is measured, not planned);
* ``|yaw_rate| <= max_yaw_rate``;
* the box geofence ``fence_x``, ``fence_y`` and the altitude band ``altitude`` on every
  planned position, and a terminal braking margin (:func:`terminal_braking_margin`) so
  that the plan can still stop inside them after its last stage.  With it the shifted
  plan is feasible for the next problem and the fallback plan never leaves the fence.
  A start outside the fence widens it on that axis to include the start
  (:meth:`LowLevelMpc._bounds`); a start that cannot stop before the fence is
  infeasible, and the controller falls back (below).

The cost (:func:`low_level_mpc_cost`) is eq. (13) with smoothed norms (:func:`smooth_norm`)
and the terminal state compared with *hovering* at a_t (:func:`goal_error`).  The problem
is convex: convex cost, linear dynamics, norm-ball and box constraints.

Solver, by measurement: ``python -m drone_agent.bench_mpc``, solve time = wall time of
the solver call, on a shared 2-core Xeon VM.  (a) 11 closed-loop flights, the fixed 6
viewpoints and 10 random sets of 6, 10-30 m apart with random yaws, 7391 MPC steps;
(b) 50 goals drawn around a 30 x 20 x 10 m fence, most outside it, 5178 steps.  Every
solver reached every goal (worst final error 0.035 m) and no plan left the fence::

    MpcConfig.solver    (a) median / p95 / max ms, failed   (b) median / p95 / max, failed
    sqpmethod + qrqp      1.10 / 2.01 / 15.2, 0               1.14 / 2.15 / 39.2, 0
    fatrop                1.52 / 1.91 / 17.0, 3 (status 1)    1.82 / 2.48 / 19.1, 2
    ipopt                 4.33 / 5.29 /  9.5, 0               4.93 / 6.52 / 12.9, 0

Median ratios 1 : 1.4 : 3.9 (run to run the figures move by about 10 %).  sqpmethod +
qrqp has the lowest median and never failed here; its tail is the longest (a few solves
in a thousand over 10 ms, when qrqp needs many active-set changes); fatrop's p95 is as
good but it failed 5 of 12569 steps.  (c) The greedy viewpoint policy's flight (a new
viewpoint 3 m in front of a walking person every 0.25 s, often 1-3 m from a drone
still moving at 2-3 m/s; `ommatidia run street-busy --drones 2 --seed 1 --frames 60`,
434 solves, alone on the machine): sqpmethod + qrqp cycled through active sets and hit
max_iter on 5 solves, 26-38 s each (capping qrqp at 50 or 200 iterations still left 5
failed solves and a 21 ms p95); fatrop solved all, median 6.1 / p95 10.3 ms; ipopt
15 / 28 ms with another run beside it.  A drone cannot wait seconds for a setpoint,
so fatrop is the default.  The benchmark vehicle overshot the fence
by at most 0.1 mm (it reaches the commanded velocity sooner than the plan).  What did not
work, measured on earlier variants of this problem:

* eps = 1e-2 in both norms: near-linear cost, sqpmethod took seconds and mostly failed;
  eps = 1e-2 in the goal norm only: 18 % of cold solves failed (see :func:`smooth_norm`);
* sqpmethod without second-order corrections: it stalled at a 2e-3 violation of the
  speed sphere (Maratos effect), 0.4 % of steps failed, some taking 0.2-0.4 s;
* redundant per-axis boxes (1.25 x the limits) to bound the first QP steps: degenerate
  active sets, qrqp stalled for seconds;
* a braking last stage in the warm start (as in the fallback): 3-6 SQP iterations
  instead of 2;
* other QP solvers under sqpmethod: qpoases 37 ms median, osqp 3.9 ms with 2 % failures
  (inexact), hpipm ("speed" mode) 2.3 ms with 0.1 % failures, proxqp 17 ms and daqp
  failing on a hard step.

Warm start: the previous plan shifted by one stage (its last input repeated) and the
solver's multipliers shifted the same way.  If a solve fails (status not success, or NaN)
the controller returns the previous plan shifted by one stage with a braking last stage,
so the command never jumps; with no previous plan it brakes (:func:`braking_input`).
``MpcResult.fallback`` reports it.  Solver output is silenced.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

STATE_SIZE = 7
INPUT_SIZE = 4
POSITION = slice(0, 3)
VELOCITY = slice(3, 6)
YAW = 6
ACCEL = slice(0, 3)
YAW_RATE = 3
SOLVERS = ("sqpmethod", "fatrop", "ipopt")


def _is_number(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _is_integer(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class MpcConfig:
    """Limits, weights and solver of the low-level MPC; validated on construction.

    Units: metres, seconds, radians.  ``fence_x``, ``fence_y`` and ``altitude`` are
    (min, max) pairs, to be set from the site.  The limits default to the simulator
    vehicle's (5 m/s, 4 m/s^2, 90 deg/s); the weights and smoothings were tuned with the
    closed-loop benchmark (see :func:`smooth_norm` for the two eps).
    """

    horizon: int = 20                      # N stages
    dt: float = 0.05                       # tau_l, s
    max_speed: float = 5.0                 # m/s, norm of the velocity
    max_accel: float = 4.0                 # m/s^2, norm of the commanded acceleration
    max_yaw_rate: float = math.radians(90.0)
    fence_x: tuple[float, float] = (-500.0, 500.0)
    fence_y: tuple[float, float] = (-500.0, 500.0)
    altitude: tuple[float, float] = (1.0, 120.0)
    input_weight: float = 3e-3             # w_rho
    goal_weight: float = 1.0               # w_g
    yaw_error_scale: float = 2.0           # m of goal error per rad of yaw error
    hover_velocity_scale: float = 0.5      # m of goal error per m/s of velocity
    input_smoothing: float = 16.0          # eps of ||rho||, (m/s^2)^2
    goal_smoothing: float = 1.0            # eps of ||y_N - a_t||, m^2
    goal_distance_floor: float = 0.1       # m, floor of ||y_0 - a_t||
    solver: str = "fatrop"                 # one of SOLVERS (see the module doc)
    max_iter: int = 100

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, reason: str) -> None:
            if not ok:
                raise ValueError(f"MpcConfig.{name}: {reason} (got {getattr(self, name)!r})")

        need(_is_integer(self.horizon) and self.horizon >= 1, "horizon",
             "must be an integer >= 1")
        need(_is_integer(self.max_iter) and self.max_iter >= 0, "max_iter",
             "must be an integer >= 0")
        for name in ("dt", "max_speed", "max_accel", "max_yaw_rate", "goal_weight",
                     "yaw_error_scale", "input_smoothing", "goal_smoothing",
                     "goal_distance_floor"):
            need(_is_number(getattr(self, name)) and getattr(self, name) > 0, name,
                 "must be a finite number > 0")
        for name in ("input_weight", "hover_velocity_scale"):
            need(_is_number(getattr(self, name)) and getattr(self, name) >= 0, name,
                 "must be a finite number >= 0")
        for name in ("fence_x", "fence_y", "altitude"):
            value = getattr(self, name)
            need(isinstance(value, tuple) and len(value) == 2
                 and all(_is_number(v) for v in value) and value[0] < value[1], name,
                 "must be a (min, max) pair of finite numbers with min < max")
        need(self.solver in SOLVERS, "solver", f"must be one of {', '.join(SOLVERS)}")

    @property
    def position_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) corners of the allowed box of positions, (3,) each."""
        lower, upper = np.array([self.fence_x, self.fence_y, self.altitude]).T
        return lower, upper


@dataclass(frozen=True)
class Setpoint:
    """What the drone agent streams to a velocity-tracking autopilot: the plan at k = 1.

    ``acceleration`` is the feed-forward of the first stage, ``time_s`` how far ahead the
    target lies (dt).  ``yaw`` is wrapped to (-pi, pi].
    """

    position: np.ndarray       # (3,) m
    velocity: np.ndarray       # (3,) m/s
    acceleration: np.ndarray   # (3,) m/s^2
    yaw: float                 # rad
    yaw_rate: float            # rad/s
    time_s: float


@dataclass(frozen=True)
class MpcResult:
    """One MPC step: the first command and the whole plan.

    ``states`` is (N+1, 7), ``states[0]`` being the measured state (in a fallback, the
    previous plan's prediction of it); ``inputs`` is (N, 4).  Planned yaws are continuous
    (not wrapped), so the plan has no 2 pi jumps.  ``ok``: the solver succeeded;
    ``fallback``: the plan is the previous one shifted, or braking when there was none.
    ``status`` is the solver's return status.  The arrays are read-only.
    """

    states: np.ndarray
    inputs: np.ndarray
    ok: bool
    fallback: bool
    solve_time_s: float
    iterations: int
    status: str
    dt: float

    @property
    def acceleration(self) -> np.ndarray:
        """Commanded acceleration of the first stage, (3,) m/s^2."""
        return self.inputs[0, ACCEL]

    @property
    def yaw_rate(self) -> float:
        """Commanded yaw rate of the first stage, rad/s."""
        return float(self.inputs[0, YAW_RATE])

    @property
    def positions(self) -> np.ndarray:
        return self.states[:, POSITION]

    @property
    def velocities(self) -> np.ndarray:
        return self.states[:, VELOCITY]

    @property
    def yaws(self) -> np.ndarray:
        return self.states[:, YAW]

    def next_setpoint(self) -> Setpoint:
        """The target one step ahead (k = 1), to stream at 1/dt Hz."""
        return Setpoint(position=self.states[1, POSITION].copy(),
                        velocity=self.states[1, VELOCITY].copy(),
                        acceleration=self.inputs[0, ACCEL].copy(),
                        yaw=float(wrap_angle(self.states[1, YAW])),
                        yaw_rate=self.yaw_rate, time_s=self.dt)


def wrap_angle(angle):
    """Angle(s) wrapped to (-pi, pi] via atan2(sin, cos)."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def transition_matrices(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Dynamics f of eq. (13): y_{k+1} = A y_k + B rho_k, exact zero-order-hold
    discretisation of a double integrator in position and an integrator in yaw."""
    eye = np.eye(3)
    A = np.eye(STATE_SIZE)
    A[POSITION, VELOCITY] = dt * eye
    B = np.zeros((STATE_SIZE, INPUT_SIZE))
    B[POSITION, ACCEL] = 0.5 * dt ** 2 * eye
    B[VELOCITY, ACCEL] = dt * eye
    B[YAW, YAW_RATE] = dt
    return A, B


def smooth_norm(vector, eps: float):
    """sqrt(||vector||^2 + eps): the smoothed norm used for both norms of eq. (13).

    The plain norm has no derivative at 0 (zero input, the goal reached), which SQP and
    interior-point solvers need; sqrt(d^2 + eps) is smooth, quadratic for d below about
    sqrt(eps) and within sqrt(eps) of d above.  Newton steps on it overshoot for
    d >> sqrt(eps), so eps sets how curved the problem is, measured with sqpmethod:

    * inputs, eps = 16 (m/s^2)^2 = max_accel^2 (``input_smoothing``): curved over the
      whole input range; with 1e-2 the cost is nearly linear in the inputs, the problem
      is LP-like and the SQP steps jump between constraint vertices;
    * goal, eps = 1 m^2 (``goal_smoothing``): with 1e-2, 18 % of cold solves near the goal
      cycled until the iteration limit.  The minimum stays exactly at the goal, and the
      1/||y_0 - a_t|| normalisation restores the pull within the last metre, so the
      drone still arrives within a few cm (benchmark).
    """
    return ca.sqrt(ca.sumsqr(vector) + eps)


def goal_error(state, goal, config: MpcConfig):
    """y - a_t of eq. (13) as a vector in metres: position error, yaw error times
    ``yaw_error_scale`` and velocity times ``hover_velocity_scale``.

    a_t is a viewpoint to *hold*, so in state space it is hovering there: zero velocity
    is part of the target.  With the velocity term 0 this is the paper's terminal cost
    exactly, but the 1 s horizon is shorter than the 1.25 s needed to stop from 5 m/s at
    4 m/s^2, and the plan would reach y_N at speed and overshoot.  ``goal[3]`` must already
    be unwrapped next to the state's yaw (:func:`unwrap_goal_yaw`), so the yaw error is a
    plain difference: smooth, convex, and with a gradient even at 180 deg.
    """
    return ca.vertcat(state[POSITION] - goal[0:3],
                      config.yaw_error_scale * (state[YAW] - goal[3]),
                      config.hover_velocity_scale * state[VELOCITY])


def unwrap_goal_yaw(goal: np.ndarray, current_yaw: float) -> np.ndarray:
    """The goal with its yaw moved by a multiple of 2 pi to within pi of ``current_yaw``:
    the drone turns the short way (170 deg to -170 deg is +20 deg, not -340)."""
    unwrapped = goal.astype(float).copy()
    unwrapped[3] = current_yaw + wrap_angle(goal[3] - current_yaw)
    return unwrapped


def clip_goal_to_fence(goal: np.ndarray, config: MpcConfig) -> np.ndarray:
    """The viewpoint with its position clipped into the geofence and altitude band.

    A goal outside the fence cannot be reached; left as is, the terminal cost would keep
    the plan pressed against the fence with a residual pull, the solver would see a
    goal error that never vanishes, and the normalisation of eq. (13) would never reach
    its floor.  Clipped, the nearest admissible point is an ordinary goal: the drone
    flies to the fence and stops there.
    """
    lower, upper = config.position_bounds
    clipped = goal.astype(float).copy()
    clipped[0:3] = np.clip(goal[0:3], lower, upper)
    return clipped


def goal_distance_scale(state: np.ndarray, goal: np.ndarray, config: MpcConfig) -> float:
    """||y_0 - a_t||, the normaliser of eq. (13), floored at ``goal_distance_floor``.

    The normalisation makes the terminal cost 1 at the start whatever the distance, so
    w_rho/w_g keeps its meaning; at the goal the norm is ~0, and the floor keeps the
    terminal weight finite (a 0.1 m floor: the terminal cost is then at most 10 w_g per
    metre of error)."""
    error = goal_error(ca.DM(state), ca.DM(goal), config)
    return max(float(ca.norm_2(error)), config.goal_distance_floor)


def low_level_mpc_cost(states, inputs, goal, inverse_scale, config: MpcConfig):
    """Eq. (13), low-level MPC: sum_k w_rho ||rho_k|| + w_g ||y_N - a_t|| / ||y_0 - a_t||.

    ``states`` (7, N+1) and ``inputs`` (4, N) are CasADi matrices, ``inverse_scale`` is
    1 / :func:`goal_distance_scale`.  Both norms are smoothed (:func:`smooth_norm`).
    """
    input_cost = sum(smooth_norm(inputs[:, k], config.input_smoothing)
                     for k in range(config.horizon))
    terminal = smooth_norm(goal_error(states[:, -1], goal, config), config.goal_smoothing)
    return config.input_weight * input_cost + config.goal_weight * terminal * inverse_scale


def terminal_braking_margin(state, config: MpcConfig):
    """p + v * max_speed / max_accel per axis, constrained to the fence at y_N.

    Braking along -v at a_max stops within v_i ||v|| / (2 a_max) on each axis.  The
    linear bound v_i v_max / a_max is at least twice that and, unlike the exact one, stays
    satisfied stage after stage along a braking tail (that needs a coefficient of at
    least v_max / a_max - dt / 2 seconds).  So the shifted plan with a braking last stage
    is feasible for the next problem, and its braking tail never leaves the fence.  It
    is linear, so the problem stays convex; the price is a slower final approach to a
    goal on the fence.
    """
    return state[POSITION] + (config.max_speed / config.max_accel) * state[VELOCITY]


def braking_input(velocity: np.ndarray, config: MpcConfig) -> np.ndarray:
    """rho that decelerates along -v at up to ``max_accel``, stopping without reversing
    (at most |v|/dt), with zero yaw rate; the safe command when there is no plan."""
    speed = float(np.linalg.norm(velocity))
    accel = np.zeros(INPUT_SIZE)
    if speed > 0.0:
        accel[ACCEL] = -velocity / speed * min(config.max_accel, speed / config.dt)
    return accel


def rollout(state: np.ndarray, inputs: np.ndarray, config: MpcConfig) -> np.ndarray:
    """States (len(inputs)+1, 7) reached from ``state`` under ``inputs`` through f."""
    A, B = transition_matrices(config.dt)
    states = [state]
    for rho in inputs:
        states.append(A @ states[-1] + B @ rho)
    return np.array(states)


def shift_plan(states: np.ndarray, inputs: np.ndarray, tail_input: np.ndarray,
               config: MpcConfig) -> tuple[np.ndarray, np.ndarray]:
    """The plan one stage later: drop stage 0 and append ``tail_input`` as the last stage.

    The warm start repeats the last input (the optimum moves little, and a braking tail
    there costs fatrop and sqpmethod 20-60 % more iterations); the fallback appends
    :func:`braking_input`, which keeps the tail inside the speed and fence bounds."""
    tail_state = rollout(states[-1], tail_input[None], config)[1]
    return np.vstack([states[1:], tail_state]), np.vstack([inputs[1:], tail_input])


def align_yaw(states: np.ndarray, yaw: float) -> np.ndarray:
    """A copy of the plan ``states`` with its yaws moved by the multiple of 2 pi that puts
    the first one within pi of ``yaw``: the measured yaw is wrapped, the plan's is not."""
    aligned = states.copy()
    aligned[:, YAW] += 2 * np.pi * np.round((yaw - states[0, YAW]) / (2 * np.pi))
    return aligned


def braking_plan(state: np.ndarray, config: MpcConfig) -> tuple[np.ndarray, np.ndarray]:
    """A full-horizon plan that brakes from ``state`` to rest and hovers."""
    A, B = transition_matrices(config.dt)
    states, inputs = [state], []
    for _ in range(config.horizon):
        inputs.append(braking_input(states[-1][VELOCITY], config))
        states.append(A @ states[-1] + B @ inputs[-1])
    return np.array(states), np.array(inputs)


def solver_options(config: MpcConfig) -> tuple[str, dict]:
    """nlpsol plugin name and options for ``config.solver``, with all printing off.

    The interior-point solvers start with a small barrier (mu_init 1e-4) and push the warm
    start only 1e-6 off its bounds: the shifted plan is already close to optimal, and the
    default barrier (0.1) would throw that away; tolerance 1e-6 (metres, m/s).
    """
    common = {"print_time": False, "error_on_fail": False}
    if config.solver == "ipopt":
        return "ipopt", {**common, "ipopt": {
            "print_level": 0, "sb": "yes", "max_iter": config.max_iter, "tol": 1e-6,
            "mu_init": 1e-4, "warm_start_init_point": "yes",
            "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6}}
    if config.solver == "fatrop":
        return "fatrop", {**common, "structure_detection": "auto", "expand": True,
                          "fatrop": {"print_level": 0, "max_iter": config.max_iter,
                                     "tol": 1e-6, "mu_init": 1e-4, "bound_push": 1e-6,
                                     "bound_frac": 1e-6}}
    # Second-order corrections: without them the l1 merit line search rejects steps
    # along the curved speed and acceleration spheres (Maratos effect) and SQP stalls.
    return "sqpmethod", {**common, "qpsol": "qrqp", "max_iter": config.max_iter,
                         "second_order_corrections": True, "print_header": False,
                         "print_iteration": False, "print_status": False,
                         "qpsol_options": {"print_iter": False, "print_header": False,
                                           "print_info": False, "error_on_fail": False}}


class LowLevelMpc:
    """Receding-horizon controller of eq. (13) with warm start and a safe fallback.

    Build once (the NLP is generated here, about 20 ms), then call :meth:`solve` every
    dt with the measured state (7,) and the viewpoint (4,).
    """

    def __init__(self, config: MpcConfig = MpcConfig()):
        self.config = config
        N = config.horizon
        stage = STATE_SIZE + INPUT_SIZE
        # Decision vector stage by stage, (y_0, rho_0, y_1, rho_1, ..., y_N): the layout
        # fatrop's structure detection needs; y_0 is pinned to the measurement by bounds.
        self._state_index = np.arange(N + 1)[:, None] * stage + np.arange(STATE_SIZE)
        self._input_index = (np.arange(N)[:, None] * stage + STATE_SIZE
                             + np.arange(INPUT_SIZE))
        size = self._state_index.size + self._input_index.size
        w = ca.SX.sym("w", size)
        states = ca.reshape(w[self._state_index.ravel().tolist()], STATE_SIZE, N + 1)
        inputs = ca.reshape(w[self._input_index.ravel().tolist()], INPUT_SIZE, N)
        params = ca.SX.sym("p", 5)  # goal (x, y, z, unwrapped yaw), 1/||y_0 - a_t||
        constraints, lower, upper, row_keys = self._constraints(states, inputs)
        cost = low_level_mpc_cost(states, inputs, params[0:4], params[4], config)
        self._lbg, self._ubg = np.array(lower), np.array(upper)
        plugin, options = solver_options(config)
        if plugin == "fatrop":
            options["equality"] = (self._lbg == self._ubg).tolist()
        self._solver = ca.nlpsol("low_level_mpc", plugin,
                                 {"x": w, "p": params, "g": constraints, "f": cost}, options)
        self._lbx, self._ubx = self._yaw_rate_bounds(size)
        self._braking_rows = np.array([row for row, key in enumerate(row_keys)
                                       if key[0] == "braking"])
        # Where each multiplier comes from when the plan is shifted by one stage: the same
        # constraint one stage later, the last stage repeating itself.
        later = np.arange(size) + stage
        self._shift_lam_x = np.where(later < size, later, np.arange(size))
        row_of = {key: row for row, key in enumerate(row_keys)}
        self._shift_lam_g = np.array([row_of.get((kind, k + 1, i), row)
                                      for row, (kind, k, i) in enumerate(row_keys)])
        self._plan: tuple[np.ndarray, np.ndarray] | None = None  # last (states, inputs)
        self._multipliers: tuple[np.ndarray, np.ndarray] | None = None

    def _constraints(self, states, inputs):
        """Dynamics and norm constraints, stage by stage: the gap y_{k+1} = f(y_k, rho_k)
        first, then ||a_k||^2 <= a_max^2 and ||v_k||^2 <= v_max^2 (fatrop's order), and
        the terminal braking margin.  Returns (g, lbg, ubg, (kind, stage, i) per row)."""
        c = self.config
        N = c.horizon
        A, B = (ca.DM(m) for m in transition_matrices(c.dt))
        rows, lower, upper, keys = [], [], [], []
        for k in range(N + 1):
            if k < N:
                rows += [states[:, k + 1] - (A @ states[:, k] + B @ inputs[:, k]),
                         ca.sumsqr(inputs[ACCEL, k])]
                lower += [0.0] * STATE_SIZE + [-np.inf]
                upper += [0.0] * STATE_SIZE + [c.max_accel ** 2]
                keys += [("gap", k, i) for i in range(STATE_SIZE)] + [("accel", k, 0)]
            if k >= 1:
                rows.append(ca.sumsqr(states[VELOCITY, k]))
                lower.append(-np.inf)
                upper.append(c.max_speed ** 2)
                keys.append(("speed", k, 0))
        fence_lower, fence_upper = c.position_bounds
        rows.append(terminal_braking_margin(states[:, N], c))
        lower += fence_lower.tolist()
        upper += fence_upper.tolist()
        keys += [("braking", N, i) for i in range(3)]
        return ca.vertcat(*rows), lower, upper, keys

    def _yaw_rate_bounds(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """Simple bounds on the yaw rates; the position bounds are set per solve."""
        lbx, ubx = np.full(size, -np.inf), np.full(size, np.inf)
        lbx[self._input_index[:, YAW_RATE]] = -self.config.max_yaw_rate
        ubx[self._input_index[:, YAW_RATE]] = self.config.max_yaw_rate
        return lbx, ubx

    def _bounds(self, state: np.ndarray) -> tuple[np.ndarray, ...]:
        """(lbx, ubx, lbg, ubg) for a solve from ``state``: y_0 pinned to it, and the
        fence widened on each axis to include it.  A start outside the fence (below the
        minimum altitude before take-off, or just over the fence after a gust) would
        make every stage infeasible; widened, the plan may stay level with the start on
        that axis or move inwards, never further out."""
        lower, upper = self.config.position_bounds
        lower = np.minimum(lower, state[POSITION])
        upper = np.maximum(upper, state[POSITION])
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[self._state_index[1:, POSITION]] = lower
        ubx[self._state_index[1:, POSITION]] = upper
        lbx[self._state_index[0]] = ubx[self._state_index[0]] = state
        lbg, ubg = self._lbg.copy(), self._ubg.copy()
        lbg[self._braking_rows] = lower
        ubg[self._braking_rows] = upper
        return lbx, ubx, lbg, ubg

    def reset(self) -> None:
        """Forget the previous plan (next solve is cold, a failure then brakes)."""
        self._plan = None
        self._multipliers = None

    def _initial_guess(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(w, lam_x, lam_g): the last plan and multipliers shifted by one stage and
        re-anchored at ``state``, or hovering at ``state`` with zero multipliers."""
        w = np.zeros(self._lbx.size)
        if self._plan is None:
            states = np.repeat(state[None], self.config.horizon + 1, axis=0)
            inputs = np.zeros((self.config.horizon, INPUT_SIZE))
        else:
            states, inputs = shift_plan(*self._plan, self._plan[1][-1], self.config)
            states = align_yaw(states, state[YAW])
            states[0] = state
        w[self._state_index] = states
        w[self._input_index] = inputs
        if self._multipliers is None:
            return w, np.zeros(w.size), np.zeros(self._lbg.size)
        lam_x, lam_g = self._multipliers
        return w, lam_x[self._shift_lam_x], lam_g[self._shift_lam_g]

    def solve(self, state: np.ndarray, goal: np.ndarray) -> MpcResult:
        """One MPC step from ``state`` (x, y, z, vx, vy, vz, yaw) towards the viewpoint
        ``goal`` (x, y, z, yaw); the goal is clipped into the fence first."""
        state = np.asarray(state, dtype=float)
        goal = np.asarray(goal, dtype=float)
        if state.shape != (STATE_SIZE,) or not np.all(np.isfinite(state)):
            raise ValueError(f"state must be 7 finite numbers, got {state!r}")
        if goal.shape != (4,) or not np.all(np.isfinite(goal)):
            raise ValueError(f"goal must be 4 finite numbers (x, y, z, yaw), got {goal!r}")
        c = self.config
        target = unwrap_goal_yaw(clip_goal_to_fence(goal, c), state[YAW])
        params = np.append(target, 1.0 / goal_distance_scale(state, target, c))
        lbx, ubx, lbg, ubg = self._bounds(state)
        w0, lam_x0, lam_g0 = self._initial_guess(state)
        started = time.perf_counter()
        solution = self._solver(x0=w0, p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg,
                                lam_x0=lam_x0, lam_g0=lam_g0)
        solve_time = time.perf_counter() - started
        stats = self._solver.stats()
        w = np.asarray(solution["x"]).ravel()
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(w)))
        iterations = int(stats.get("iter_count", -1))
        status = str(stats.get("return_status", ""))
        if ok:
            states, inputs = w[self._state_index], w[self._input_index]
            self._multipliers = (np.asarray(solution["lam_x"]).ravel(),
                                 np.asarray(solution["lam_g"]).ravel())
        else:
            self._multipliers = None
            if self._plan is None:
                states, inputs = braking_plan(state, c)
            else:
                states, inputs = shift_plan(*self._plan,
                                            braking_input(self._plan[0][-1, VELOCITY], c), c)
                states = align_yaw(states, state[YAW])
        states.setflags(write=False)
        inputs.setflags(write=False)
        self._plan = (states, inputs)
        return MpcResult(states=states, inputs=inputs, ok=ok, fallback=not ok,
                         solve_time_s=solve_time, iterations=iterations, status=status,
                         dt=c.dt)
