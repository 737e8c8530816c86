"""Vehicle models of the planner, each with analytic Jacobians.

Notation (shared by the whole solver):
    motion state  x = [px, py, v, theta]   position [m], speed [m/s], heading [rad] (world frame)
    control       u = [a, u2]              acceleration [m/s^2] and either the front steering angle
                                           delta [rad] (bicycle) or the yaw rate omega [rad/s] (paper)
    one planner step lasts ``dt`` [s]; the control is held over it (zero-order hold).

The rates model extends the state by the acceleration and steering being applied and makes their
rates the controls:
    state         x = [px, py, v, theta, a, delta]
    control       u = [jerk, steering rate]  [m/s^3], [rad/s]

Four models sit behind one interface (:class:`VehicleModel`):

* ``"bicycle"`` -- the model that highway-env 1.12 integrates for its ego under ``ContinuousAction``
  (``Vehicle.step``): a kinematic bicycle with slip angle ``beta = atan(tan(delta) / 2)``, integrated by
  explicit Euler over ``substeps`` sub-steps of ``dt / substeps`` with the old heading and speed, and with
  the simulator's soft speed limits (acceleration clipped once the speed leaves ``[v_min, v_max]``).
  It reproduces the simulator's ego step to rounding error, so a plan's first step is what happens.
* ``"linear"`` -- ``x' = A x + B u`` with given matrices: the linear-quadratic test bed of the solver.
* ``"paper"`` -- the model of Chen et al. (ITSC 2017), ``u = [a, omega]``, discretised for a held control:
  ``px' = px + cos(theta) (v dt + a dt^2 / 2)``, likewise ``py``, ``v' = v + a dt``, ``theta' = theta + omega dt``.

* ``"bicycle_rates"`` -- the bicycle above driven through its rates: over a step the applied levels move
  to ``a' = a + jerk dt`` and ``delta' = delta + steering_rate dt``, and the bicycle integrates the step
  with ``[a', delta']`` held, exactly as the simulator does with that action. A plan's first step is then
  what the simulator does when sent ``x_1[4:6]``, and whatever a solve chooses, the action sent changes from
  the last one by a bounded rate, never by a jump.

The kernels are numba-compiled; :class:`VehicleModel` wraps them for Python callers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._jit import njit, njit_inline
from ..errors import ConfigError

N_STATE = 4          # the motion state [px, py, v, theta]: every model's first four state entries
N_RATES_STATE = 6    # the rates model's state: the motion state, then the applied [a, delta]
N_CONTROL = 2
PX, PY, V, THETA = 0, 1, 2, 3
ACC_LEVEL, STEER_LEVEL = 4, 5   # the rates model's applied acceleration and steering in its state
ACC, STEER = 0, 1

MODEL_BICYCLE = 0
MODEL_PAPER = 1
MODEL_LINEAR = 2
MODEL_RATES = 3
MODEL_IDS = {"bicycle": MODEL_BICYCLE, "paper": MODEL_PAPER, "linear": MODEL_LINEAR, "bicycle_rates": MODEL_RATES}
STATE_SIZES = {"bicycle": N_STATE, "paper": N_STATE, "linear": N_STATE, "bicycle_rates": N_RATES_STATE}

# Layout of the float64 parameter vector the kernels read: five scalars, then (linear model only)
# the matrices A (4x4) and B (4x2), row-major.
P_DT, P_SUBSTEPS, P_HALF_LENGTH, P_V_MIN, P_V_MAX = 0, 1, 2, 3, 4
P_A = 5
P_B = P_A + N_STATE * N_STATE
N_MODEL_PARAMS = P_B + N_STATE * N_CONTROL


@njit_inline
def _clipped_acceleration(v, acc, v_min, v_max):
    """highway-env's ``clip_actions``: outside the speed range the acceleration is pulled back into it.

    The simulator overwrites its held action with the clipped value, so the clip persists over the
    remaining sub-steps of the step; the callers carry the returned value forward for that reason.
    Returns ``(acceleration, clipped)``.
    """
    if v > v_max and v_max - v < acc:
        return v_max - v, True
    if v < v_min and v_min - v > acc:
        return v_min - v, True
    return acc, False


def held_acceleration(v: float, acc: float, v_min: float, v_max: float) -> float:
    """The acceleration [m/s^2] highway-env holds when ``acc`` is asked for at speed ``v`` [m/s]: outside
    ``[v_min, v_max]``, the one that brings the speed back into the range, where ``acc`` would not."""
    return float(_clipped_acceleration(float(v), float(acc), float(v_min), float(v_max))[0])


@njit_inline
def step_state(model_id, params, px, py, v, th, acc, u2):
    """x_{k+1} = f(x_k, u_k) on scalars, without allocating: returns ``(px, py, v, theta)``."""
    if model_id == MODEL_PAPER:
        dt = params[P_DT]
        dist = v * dt + 0.5 * acc * dt * dt
        return px + np.cos(th) * dist, py + np.sin(th) * dist, v + acc * dt, th + u2 * dt
    if model_id == MODEL_LINEAR:
        x = (px, py, v, th)
        y = [0.0, 0.0, 0.0, 0.0]
        for i in range(N_STATE):
            acc_i = params[P_B + N_CONTROL * i] * acc + params[P_B + N_CONTROL * i + 1] * u2
            for j in range(N_STATE):
                acc_i += params[P_A + N_STATE * i + j] * x[j]
            y[i] = acc_i
        return y[0], y[1], y[2], y[3]
    substeps = int(params[P_SUBSTEPS])
    h = params[P_DT] / substeps
    half_length = params[P_HALF_LENGTH]
    beta = np.arctan(0.5 * np.tan(u2))
    sb = np.sin(beta)
    for _ in range(substeps):
        acc, _ = _clipped_acceleration(v, acc, params[P_V_MIN], params[P_V_MAX])
        # Explicit Euler with the old heading and speed, in highway-env's order.
        px, py, th, v = (px + v * np.cos(th + beta) * h, py + v * np.sin(th + beta) * h,
                         th + v * sb / half_length * h, v + acc * h)
    return px, py, v, th


@njit_inline
def step_jacobians(model_id, params, x, u, A, B):
    """A = df/dx (4x4) and B = df/du (4x2) at ``(x, u)``, written into the first ``N_STATE`` rows (and columns of
    ``A``) of the given arrays, which may be larger (the rates model's: no views, which cost reference counts)."""
    for i in range(N_STATE):
        for j in range(N_STATE):
            A[i, j] = 1.0 if i == j else 0.0
        B[i, 0] = 0.0
        B[i, 1] = 0.0
    px, py, v, th = x[0], x[1], x[2], x[3]
    acc, u2 = u[0], u[1]
    if model_id == MODEL_LINEAR:
        for i in range(N_STATE):
            for j in range(N_STATE):
                A[i, j] = params[P_A + N_STATE * i + j]
            B[i, 0] = params[P_B + N_CONTROL * i]
            B[i, 1] = params[P_B + N_CONTROL * i + 1]
        return
    if model_id == MODEL_PAPER:
        dt = params[P_DT]
        c = np.cos(th)
        s = np.sin(th)
        dist = v * dt + 0.5 * acc * dt * dt
        A[0, 2] = c * dt
        A[0, 3] = -s * dist
        A[1, 2] = s * dt
        A[1, 3] = c * dist
        B[0, 0] = 0.5 * c * dt * dt
        B[1, 0] = 0.5 * s * dt * dt
        B[2, 0] = dt
        B[3, 1] = dt
        return
    substeps = int(params[P_SUBSTEPS])
    h = params[P_DT] / substeps
    half_length = params[P_HALF_LENGTH]
    tan_d = np.tan(u2)
    beta = np.arctan(0.5 * tan_d)
    sb = np.sin(beta)
    cb = np.cos(beta)
    dbeta = 0.5 * (1.0 + tan_d * tan_d) / (1.0 + 0.25 * tan_d * tan_d)  # d beta / d delta
    # Gradient of the held (possibly clipped) acceleration by x0 (ga*) and by u (gb*).
    ga0 = ga1 = ga2 = ga3 = 0.0
    gb0, gb1 = 1.0, 0.0
    for _ in range(substeps):
        acc, clipped = _clipped_acceleration(v, acc, params[P_V_MIN], params[P_V_MAX])
        if clipped:  # acc = v_limit - v: its gradient is minus the speed's
            ga0, ga1, ga2, ga3 = -A[2, 0], -A[2, 1], -A[2, 2], -A[2, 3]
            gb0, gb1 = -B[2, 0], -B[2, 1]
        c = np.cos(th + beta)
        s = np.sin(th + beta)
        # Sub-step Jacobian Ai = I + sparse terms; chain rule A <- Ai A, B <- Ai B + Bi, in place:
        # rows 0, 1 and 3 read the old rows 2 and 3, so they are updated before those rows change.
        a02, a03 = c * h, -v * s * h
        a12, a13 = s * h, v * c * h
        a32 = sb / half_length * h
        for j in range(N_STATE):
            r2, r3 = A[2, j], A[3, j]
            A[0, j] += a02 * r2 + a03 * r3
            A[1, j] += a12 * r2 + a13 * r3
            A[3, j] += a32 * r2
        for j in range(N_CONTROL):
            r2, r3 = B[2, j], B[3, j]
            B[0, j] += a02 * r2 + a03 * r3
            B[1, j] += a12 * r2 + a13 * r3
            B[3, j] += a32 * r2
        A[2, 0] += ga0 * h
        A[2, 1] += ga1 * h
        A[2, 2] += ga2 * h
        A[2, 3] += ga3 * h
        B[2, 0] += gb0 * h
        B[2, 1] += gb1 * h
        B[0, 1] += -v * s * h * dbeta
        B[1, 1] += v * c * h * dbeta
        B[3, 1] += v * cb / half_length * h * dbeta
        px, py, th, v = (px + v * c * h, py + v * s * h, th + v * sb / half_length * h, v + acc * h)


@njit_inline
def step(model_id, params, x, u, out):
    """``out = f(x, u)``: the next state of any model, written into ``out`` (the size of ``x``)."""
    if model_id == MODEL_RATES:
        dt = params[P_DT]
        acc, steer = x[ACC_LEVEL] + u[0] * dt, x[STEER_LEVEL] + u[1] * dt
        out[0], out[1], out[2], out[3] = step_state(MODEL_BICYCLE, params, x[0], x[1], x[2], x[3], acc, steer)
        out[ACC_LEVEL], out[STEER_LEVEL] = acc, steer
        return
    out[0], out[1], out[2], out[3] = step_state(model_id, params, x[0], x[1], x[2], x[3], u[0], u[1])


@njit_inline
def jacobians(model_id, params, x, u, A, B):
    """``A = df/dx: (n, n)`` and ``B = df/du: (n, 2)`` of any model at ``(x, u)``, written into the arrays.

    The rates model chains the bicycle's Jacobians ``(A_b, B_b)``, taken at the new levels
    ``w = x[4:6] + u dt``: ``df/dx = [[A_b, B_b], [0, I]]`` and ``df/du = [[B_b dt], [I dt]]``.
    """
    if model_id != MODEL_RATES:
        step_jacobians(model_id, params, x, u, A, B)
        return
    dt = params[P_DT]
    w = (x[ACC_LEVEL] + u[0] * dt, x[STEER_LEVEL] + u[1] * dt)  # a tuple: no allocation per stage
    A[:, :] = 0.0
    step_jacobians(MODEL_BICYCLE, params, x, w, A, B)  # into the first N_STATE rows and columns; B_b scaled below
    for i in range(N_STATE):
        for j in range(N_CONTROL):
            A[i, N_STATE + j] = B[i, j]
            B[i, j] = B[i, j] * dt
    for j in range(N_CONTROL):
        for i in range(N_CONTROL):
            B[N_STATE + i, j] = dt if i == j else 0.0
        A[N_STATE + j, N_STATE + j] = 1.0


@njit
def rollout(model_id, params, x0, U, X):
    """Roll the controls ``U: (N, 2)`` from ``x0: (n,)`` into ``X: (N+1, n)``."""
    X[0, :] = x0
    for k in range(U.shape[0]):
        step(model_id, params, X[k], U[k], X[k + 1])


@njit
def follow_levels(levels, applied, lo, hi, dt, U):
    """The rates model's controls ``U: (N, 2)`` that follow ``levels: (N, 2)`` ([a, delta] over each step)
    from the levels ``applied: (2,)`` (updated in place) as fast as the rate bounds ``[lo, hi]`` allow."""
    for k in range(levels.shape[0]):
        for i in range(N_CONTROL):
            U[k, i] = min(max((levels[k, i] - applied[i]) / dt, lo[i]), hi[i])
            applied[i] += U[k, i] * dt


@njit
def _follow_levels_each(levels, start, lo, hi, dt, U):
    """:func:`follow_levels` of each of ``levels: (G, N, 2)`` from the same ``start: (2,)``, into ``U``."""
    for g in range(levels.shape[0]):
        follow_levels(levels[g], start.copy(), lo, hi, dt, U[g])


def rates_for_levels(levels: np.ndarray, start: np.ndarray, dt: float, lo=None, hi=None) -> np.ndarray:
    """The rates model's controls ``(N, 2)`` that apply the levels ``levels: (N, 2)`` starting from the applied
    levels ``start: (2,)``, ``(levels[k] - levels[k-1]) / dt``, or as close as the rate bounds ``lo, hi:
    (2,)`` allow (None: unbounded). ``levels: (G, N, 2)`` gives the controls of each, ``(G, N, 2)``."""
    levels = np.ascontiguousarray(levels, dtype=np.float64)
    lo = np.full(N_CONTROL, -np.inf) if lo is None else np.asarray(lo, dtype=np.float64)
    hi = np.full(N_CONTROL, np.inf) if hi is None else np.asarray(hi, dtype=np.float64)
    U = np.empty_like(levels)
    start = np.array(start, dtype=np.float64)
    if levels.ndim == 3:
        _follow_levels_each(levels, start, lo, hi, dt, U)
    else:
        follow_levels(levels, start, lo, hi, dt, U)
    return U


@dataclass(frozen=True)
class VehicleModel:
    """A discrete-time vehicle model ``x_{k+1} = f(x_k, u_k)`` over one planner step of ``dt`` [s].

    Attributes:
        kind: ``"bicycle"`` (highway-env's ego, ``u = [a, delta]``), ``"bicycle_rates"`` (the same car,
            ``x = [px, py, v, theta, a, delta]``, ``u = [jerk, steering rate]``), ``"paper"``
            (``u = [a, omega]``) or ``"linear"`` (``x' = A x + B u`` with ``A: (4, 4)`` and ``B: (4, 2)`` given).
        dt: planner step [s].
        substeps: explicit-Euler sub-steps per planner step (bicycle only; highway-env's ``frames``).
        length: vehicle length [m]; the bicycle's wheelbase term is ``length / 2`` as in highway-env.
        v_min, v_max: the simulator's soft speed limits [m/s] (bicycle only).
    """

    kind: str = "bicycle"
    dt: float = 0.2
    substeps: int = 3
    length: float = 5.0
    v_min: float = -40.0
    v_max: float = 40.0
    A: tuple | None = None
    B: tuple | None = None

    def __post_init__(self) -> None:
        if self.kind == "linear":
            a_shape, b_shape = (N_STATE, N_STATE), (N_STATE, N_CONTROL)
            if self.A is None or np.shape(self.A) != a_shape or self.B is None or np.shape(self.B) != b_shape:
                raise ConfigError(f"a linear model needs A of shape {a_shape} and B of shape {b_shape}; got "
                                  f"{None if self.A is None else np.shape(self.A)} and "
                                  f"{None if self.B is None else np.shape(self.B)}")
            # Stored as nested tuples so that the frozen model stays hashable and immutable.
            object.__setattr__(self, "A", tuple(map(tuple, np.asarray(self.A, dtype=float))))
            object.__setattr__(self, "B", tuple(map(tuple, np.asarray(self.B, dtype=float))))
        if self.kind not in MODEL_IDS:
            raise ConfigError(f"model kind {self.kind!r} is unknown; allowed: {sorted(MODEL_IDS)}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"model dt={self.dt!r} must be a positive number of seconds")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ConfigError(f"model substeps={self.substeps!r} must be a positive integer")
        if not self.length > 0:
            raise ConfigError(f"model length={self.length!r} must be positive [m]")
        if not self.v_min < self.v_max:
            raise ConfigError(f"model speed range [{self.v_min}, {self.v_max}] must have v_min < v_max")

    @property
    def model_id(self) -> int:
        return MODEL_IDS[self.kind]

    @property
    def n_state(self) -> int:
        """The state's size: 4, or 6 for the rates model."""
        return STATE_SIZES[self.kind]

    @property
    def params(self) -> np.ndarray:
        p = np.empty(N_MODEL_PARAMS)
        p[P_DT] = self.dt
        p[P_SUBSTEPS] = self.substeps
        p[P_HALF_LENGTH] = self.length / 2.0
        p[P_V_MIN] = self.v_min
        p[P_V_MAX] = self.v_max
        if self.kind == "linear":
            p[P_A:P_B] = np.ravel(self.A)
            p[P_B:] = np.ravel(self.B)
        else:
            p[P_A:] = 0.0
        return p

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state, ``(n,)``, from state ``x: (n,)`` and control ``u: (2,)``."""
        x = _vec(x, self.n_state, "x")
        out = np.empty(self.n_state)
        step(self.model_id, self.params, x, _vec(u, N_CONTROL, "u"), out)
        return out

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)`` with ``A = df/dx: (n, n)`` and ``B = df/du: (n, 2)`` at ``(x, u)``."""
        n = self.n_state
        A = np.empty((n, n))
        B = np.empty((n, N_CONTROL))
        jacobians(self.model_id, self.params, _vec(x, n, "x"), _vec(u, N_CONTROL, "u"), A, B)
        return A, B

    def rollout(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """States ``X: (N+1, n)`` from ``x0: (n,)`` under controls ``U: (N, 2)``."""
        U = np.ascontiguousarray(U, dtype=np.float64)
        if U.ndim != 2 or U.shape[1] != N_CONTROL:
            raise ValueError(f"U has shape {U.shape}; expected (N, {N_CONTROL})")
        X = np.empty((U.shape[0] + 1, self.n_state))
        rollout(self.model_id, self.params, _vec(x0, self.n_state, "x0"), U, X)
        return X

    def yaw_rate(self, x: np.ndarray, u: np.ndarray) -> float:
        """Yaw rate [rad/s] that control ``u`` gives at state ``x`` (at the start of the step)."""
        if self.kind == "bicycle_rates":
            return float(bicycle_yaw_rate(x[V], x[STEER_LEVEL] + u[1] * self.dt, self.length))
        if self.kind != "bicycle":
            return float(u[1])
        return float(bicycle_yaw_rate(x[V], u[1], self.length))


def bicycle_yaw_rate(speed, steering, length: float = 5.0):
    """Yaw rate [rad/s] of highway-env's bicycle: ``v sin(beta) / (L/2)``, ``beta = atan(tan(delta) / 2)``
    (scalars or arrays)."""
    return speed * np.sin(np.arctan(0.5 * np.tan(steering))) / (length / 2.0)


def bicycle_steering(yaw_rate, speed, length: float = 5.0):
    """Steering [rad] that gives ``yaw_rate`` [rad/s] at ``speed`` [m/s] (scalars or arrays, speed > 0):
    ``sin(beta) = yaw_rate (L/2) / v`` clipped to [-1, 1] (unreachable beyond), ``delta = atan(2 tan(beta))``."""
    sin_beta = np.clip(yaw_rate * (length / 2.0) / speed, -1.0, 1.0)
    return np.arctan(2.0 * np.tan(np.arcsin(sin_beta)))


def steering_from_yaw_rate(yaw_rate: float, speed: float, length: float = 5.0) -> float:
    """Steering angle [rad] that gives ``yaw_rate`` [rad/s] at ``speed`` [m/s] in highway-env's bicycle;
    needs ``speed > 0`` (see :func:`bicycle_steering`)."""
    if not speed > 0:
        raise ValueError(f"speed={speed!r} must be positive to convert a yaw rate into a steering angle")
    return float(bicycle_steering(yaw_rate, speed, length))


def _vec(a, n: int, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} has shape {arr.shape}; expected ({n},)")
    return arr
