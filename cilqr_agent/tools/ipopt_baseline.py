"""IPOPT (through CasADi) on the identical problem: the baseline the CILQR solver is benchmarked against.

The formulation mirrors :class:`cilqr_agent.core.problem.Problem` term by term, but with the constraints
*hard* (no barrier):

    minimise    sum_{k<N} [l_track(x_k) + l_ctrl(u_k)] + w_terminal l_track(x_N)   (costs.py, same weights,
                                                                                 rate terms at k = 0)
    subject to  x_{k+1} = f(x_k, u_k)                  k = 0..N-1  (the model of dynamics.step_state)
                u_min <= u_k <= u_max                   k = 0..N-1
                road corners inside the edges  <= 0     k = 1..N    (constraints.road_constraints)
                1 - q(circle m, obstacle j)    <= 0     k = 1..N    (constraints.ellipse_constraint)

Multiple shooting: the decision vector holds ``u_k`` and ``x_{k+1}`` for every step, ordered step by step
(``[u_0, x_1, u_1, x_2, ...]``), and the constraint vector is ordered step by step as well (dynamics
defect, road corners, ellipses of step ``k``), so that shifting a solution by one step for a warm start
is a slice. The reference must be a straight line (``d = (p - p_r) . n`` and ``theta_r`` constant),
which is what the benchmark's road uses; :class:`IpoptBaseline` checks it.

The CasADi graph depends only on the problem's *structure* (horizon, obstacle count, ego circles,
model, which road edges exist); everything else (start state, previous control, weights, reference
line, road edges, obstacle ellipses, control bounds) is a parameter. Build one :class:`IpoptBaseline`
per structure and call :meth:`IpoptBaseline.solve` for each problem: the measured time is the solve,
not the graph construction.

``casadi`` is imported lazily, so that the rest of the package does not need it.

Example (``problem`` and ``next_problem`` built with :meth:`Problem.build`, same structure)::

    baseline = IpoptBaseline(problem)                    # builds the graph once
    result = baseline.solve(problem)                     # cold: zero controls, states rolled out
    guess = baseline.shifted_guess(result, problem.model)
    result2 = baseline.solve(next_problem, guess)        # warm: the shifted solution
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..core.costs import V_DES, W_ACC, W_DACC, W_DSTEER, W_OFF, W_POINT, W_STEER, W_TERMINAL, W_VEL
from ..errors import ProblemError
from ..core.dynamics import N_CONTROL, N_STATE, P_A, P_B, P_DT, P_HALF_LENGTH, P_SUBSTEPS, P_V_MAX, P_V_MIN
from ..core.problem import Problem
from ..planning.behaviour import shift_controls

LEVEL_MODELS = ("bicycle", "paper", "linear")  # the models this baseline writes in CasADi
N_STEP = N_CONTROL + N_STATE   # decision variables per step: u_k, x_{k+1}
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

DEFAULT_OPTIONS = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",                 # no banner
    "ipopt.tol": 1e-6,
    "ipopt.max_iter": 500,
    "print_time": False,
}


def casadi_available() -> bool:
    """Whether casadi can be imported (the IPOPT baseline needs it)."""
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


def casadi_version() -> str | None:
    """casadi's version string, or None when it is not installed."""
    try:
        import casadi
    except ImportError:
        return None
    return str(casadi.__version__)


@dataclass(frozen=True)
class IpoptGuess:
    """An initial point for IPOPT.

    Attributes:
        controls: ``(N, 2)``; states: ``(N+1, 4)`` (``states[0]`` is ignored: the start is a parameter).
        lam_g: ``(n_g,)`` constraint multipliers, or None; lam_x: ``(6N,)`` bound multipliers, or None.
    """

    controls: np.ndarray
    states: np.ndarray
    lam_g: np.ndarray | None = None
    lam_x: np.ndarray | None = None


@dataclass(frozen=True)
class IpoptResult:
    """What :meth:`IpoptBaseline.solve` returns.

    Attributes:
        states: ``(N+1, 4)`` IPOPT's state variables (``states[0] = x0``); controls: ``(N, 2)``.
        objective: IPOPT's objective value (for information; the benchmark re-evaluates it with the
            package's own kernels on the rollout of ``controls``).
        status: IPOPT's return status, e.g. ``"Solve_Succeeded"``; success: whether it is a success status.
        iterations: IPOPT iterations.
        solve_time_s: wall-clock time of the solver call [s] (CasADi's argument handling included).
        lam_g, lam_x: multipliers at the solution (for warm starts).
    """

    states: np.ndarray
    controls: np.ndarray
    objective: float
    status: str
    success: bool
    iterations: int
    solve_time_s: float
    lam_g: np.ndarray
    lam_x: np.ndarray


def straight_reference(problem: Problem, tol: float = 1e-6) -> tuple[np.ndarray, float]:
    """Point [m] and heading [rad] of the problem's reference, which must be a straight line (with road edges
    that do not change along it).

    Raises:
        ValueError: if the reference curve deviates from the line through its start by more than ``tol`` [m], or
            the road's edges change along it.
    """
    ref = problem.reference
    p0 = ref.position(ref.s0)
    heading = ref.heading(ref.s0)
    normal = np.array([-np.sin(heading), np.cos(heading)])
    for s in np.linspace(ref.s0, ref.s_end, 9):
        off = float((ref.position(s) - p0) @ normal)
        if abs(off) > tol or abs(ref.heading(s) - heading) > tol:
            raise ValueError(f"the IPOPT baseline needs a straight reference; the curve leaves the line "
                             f"through its start by {off:.3g} m at s={s:.1f} m")
    profile = problem.road_profile
    if not (np.all(profile.right == profile.right[0]) and np.all(profile.left == profile.left[0])):
        raise ValueError("the IPOPT baseline needs road edges that are the same all along (Problem.road); this "
                         "problem's road_profile changes along the reference")
    if np.any(problem.road_relief > 0.0):
        raise ValueError("the IPOPT baseline keeps the corners inside the road's edges at every step; this problem "
                         "starts beyond them (its road_relief is not zero)")
    return p0, heading


def structure_key(problem: Problem) -> tuple:
    """What the CasADi graph depends on; problems with equal keys share one :class:`IpoptBaseline`."""
    d_right, d_left = problem.road
    return (problem.horizon, problem.obstacles.count, tuple(np.round(problem.circle_offsets, 12)),
            tuple(problem.ego_half_size), problem.model.kind, tuple(problem.model.params),
            bool(np.isfinite(d_right)), bool(np.isfinite(d_left)))


class IpoptBaseline:
    """The CasADi/IPOPT problem for one problem structure, built once and solved many times.

    Args:
        problem: a problem of the structure to build for (see :func:`structure_key`).
        options: CasADi ``nlpsol`` options, merged over :data:`DEFAULT_OPTIONS` (keys like ``"ipopt.tol"``).

    Attributes:
        build_time_s: time spent building the graph and the solver [s].
    """

    def __init__(self, problem: Problem, options: dict | None = None) -> None:
        import casadi as ca

        t0 = time.perf_counter()
        straight_reference(problem)
        self.key = structure_key(problem)
        self.horizon = problem.horizon
        self.n_obstacles = problem.obstacles.count
        self.n_circles = len(problem.circle_offsets)
        self.road_sides = (bool(np.isfinite(problem.road[0])), bool(np.isfinite(problem.road[1])))
        self.options = {**DEFAULT_OPTIONS, **(options or {})}
        nlp, self.n_g_step = _build_nlp(ca, problem, self.road_sides)
        self._solver = ca.nlpsol("cilqr_ipopt_baseline", "ipopt", nlp, self.options)
        self.n_x = N_STEP * self.horizon
        self.n_g = self.n_g_step * self.horizon
        self._lbg, self._ubg = self._constraint_bounds()
        self.build_time_s = time.perf_counter() - t0

    # -- public -------------------------------------------------------------------------------

    def solve(self, problem: Problem, guess: IpoptGuess | None = None) -> IpoptResult:
        """Solve ``problem`` from ``guess`` (None: a cold start from zero controls and their rollout).

        A guess with multipliers is passed on to IPOPT as its initial multipliers (they take effect
        when the options ask for ``ipopt.warm_start_init_point = "yes"``).
        """
        if structure_key(problem) != self.key:
            raise ValueError(f"problem structure {structure_key(problem)} differs from the one built "
                             f"for {self.key}; build another IpoptBaseline")
        if guess is None:
            U = np.zeros((self.horizon, N_CONTROL))
            guess = IpoptGuess(U, problem.model.rollout(problem.x0, U))
        N = self.horizon
        lbx = np.tile(np.concatenate([problem.u_min, np.full(N_STATE, -np.inf)]), N)
        ubx = np.tile(np.concatenate([problem.u_max, np.full(N_STATE, np.inf)]), N)
        args = dict(x0=_pack(guess.controls, guess.states), p=_parameters(problem), lbx=lbx, ubx=ubx,
                    lbg=self._lbg, ubg=self._ubg)
        if guess.lam_g is not None:
            args["lam_g0"] = guess.lam_g
        if guess.lam_x is not None:
            args["lam_x0"] = guess.lam_x
        t0 = time.perf_counter()
        sol = self._solver(**args)
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        U, X = _unpack(np.asarray(sol["x"]).ravel(), problem.x0, N)
        status = str(stats.get("return_status", "unknown"))
        return IpoptResult(
            states=X, controls=U, objective=float(sol["f"]), status=status,
            success=status in SUCCESS_STATUSES, iterations=int(stats.get("iter_count", -1)),
            solve_time_s=elapsed,
            lam_g=np.asarray(sol["lam_g"]).ravel().copy(), lam_x=np.asarray(sol["lam_x"]).ravel().copy())

    def shifted_guess(self, result: IpoptResult, model, with_multipliers: bool = False) -> IpoptGuess:
        """The receding-horizon warm start: ``result`` shifted by one step, the last step repeated.

        Controls: ``u_0..u_{N-2}`` <- ``u_1..u_{N-1}``, the last one kept; states likewise, the new
        last state is the old last one stepped through ``model`` with the repeated control.
        Multipliers (optional) are shifted by one step block the same way.
        """
        U = shift_controls(result.controls)
        X_tail = model.step(result.states[-1], result.controls[-1])
        X = np.vstack([result.states[1:], X_tail[None, :]])
        if not with_multipliers:
            return IpoptGuess(U, X)
        lam_g = _shift_blocks(result.lam_g, self.n_g_step)
        lam_x = _shift_blocks(result.lam_x, N_STEP)
        return IpoptGuess(U, X, lam_g, lam_x)

    # -- internals ----------------------------------------------------------------------------

    def _constraint_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Per step: dynamics defects ``= 0``, then road and ellipse constraints ``<= 0``."""
        n_ineq = self.n_g_step - N_STATE
        lbg = np.tile(np.concatenate([np.zeros(N_STATE), np.full(n_ineq, -np.inf)]), self.horizon)
        ubg = np.zeros(self.n_g)
        return lbg, ubg


# ---------------------------------------------------------------------------------------------
# Graph construction


def _build_nlp(ca, problem: Problem, road_sides: tuple[bool, bool]) -> tuple[dict, int]:
    """``{"x", "p", "f", "g"}`` of the multiple-shooting NLP, and the number of constraints per step."""
    N = problem.horizon
    J = problem.obstacles.count
    offsets = [float(o) for o in problem.circle_offsets]
    half_length, half_width = (float(v) for v in problem.ego_half_size)
    w = ca.SX.sym("w", N_STEP * N)
    layout = _ParameterLayout(N, J)
    p = ca.SX.sym("p", layout.size)
    P = layout.unpack(p)
    step = _model_function(ca, problem.model)

    objective = 0
    g = []
    x = P["x0"]
    for k in range(N + 1):
        scale = P["w"][W_TERMINAL] if k == N else 1.0
        objective += scale * _tracking(ca, x, P)
        if k == N:
            break
        u = w[N_STEP * k:N_STEP * k + N_CONTROL]
        objective += _control(u, P, first=(k == 0))
        x_next = w[N_STEP * k + N_CONTROL:N_STEP * (k + 1)]
        g.append(x_next - step(x, u))
        g.extend(_road(ca, x_next, P, half_length, half_width, road_sides))
        for j in range(J):
            for off in offsets:
                g.append(_ellipse(ca, x_next, off, P["obs"][k + 1][j]))
        x = x_next
    g = ca.vertcat(*g)
    return {"x": w, "p": p, "f": objective, "g": g}, g.shape[0] // N


class _ParameterLayout:
    """Where each problem datum sits in the parameter vector ``p``.

    ``x0 (4) | u_prev (2) | weights (8, all but W_POINT) | ref point (2), cos, sin of ref heading (2) | road (2) |
    per step k = 0..N, per obstacle: ox, oy, cos h, sin h, 1/a^2, 1/b^2 (6)``.
    """

    OBS = 6

    def __init__(self, N: int, J: int) -> None:
        self.N, self.J = N, J
        self.base = 4 + 2 + 8 + 4 + 2
        self.size = self.base + (N + 1) * J * self.OBS

    def unpack(self, p) -> dict:
        obs = []
        for k in range(self.N + 1):
            row = []
            for j in range(self.J):
                i = self.base + (k * self.J + j) * self.OBS
                row.append(p[i:i + self.OBS])
            obs.append(row)
        return {"x0": p[0:4], "u_prev": p[4:6], "w": p[6:14], "ref": p[14:18], "road": p[18:20], "obs": obs}


def _parameters(problem: Problem) -> np.ndarray:
    """The parameter vector of ``problem`` in :class:`_ParameterLayout`'s order."""
    if problem.weights[W_POINT] != 0.0:
        raise ProblemError("the IPOPT baseline has no time-indexed reference points: set the W_POINT weight to 0")
    if problem.model.kind not in LEVEL_MODELS:
        raise ProblemError(f"the IPOPT baseline models the controls as levels ({', '.join(LEVEL_MODELS)}); the "
                           f"problem's model is {problem.model.kind!r}: build it with model='bicycle' to compare")
    p0, heading = straight_reference(problem)
    road = [0.0 if not np.isfinite(r) else float(r) for r in problem.road]
    obs = problem.obstacles
    per_obstacle = np.stack([obs.centers[..., 0], obs.centers[..., 1], np.cos(obs.headings),
                             np.sin(obs.headings), 1.0 / obs.half_axes[..., 0] ** 2,
                             1.0 / obs.half_axes[..., 1] ** 2], axis=-1)   # (N+1, J, 6)
    return np.concatenate([problem.x0, problem.u_prev, problem.weights[:W_POINT], p0, [np.cos(heading), np.sin(heading)],
                           road, per_obstacle.ravel()])


def _model_function(ca, model):
    """A CasADi function ``f(x, u)`` equal to :func:`cilqr_agent.core.dynamics.step_state` for ``model``."""
    params = model.params
    x = ca.SX.sym("x", N_STATE)
    u = ca.SX.sym("u", N_CONTROL)
    px, py, v, th = x[0], x[1], x[2], x[3]
    acc, u2 = u[0], u[1]
    if model.kind == "paper":
        dt = params[P_DT]
        dist = v * dt + 0.5 * acc * dt * dt
        out = ca.vertcat(px + ca.cos(th) * dist, py + ca.sin(th) * dist, v + acc * dt, th + u2 * dt)
    elif model.kind == "linear":
        A = ca.DM(np.reshape(params[P_A:P_B], (4, 4)))
        B = ca.DM(np.reshape(params[P_B:P_B + 8], (4, 2)))
        out = ca.mtimes(A, x) + ca.mtimes(B, u)
    else:
        substeps = int(params[P_SUBSTEPS])
        h = params[P_DT] / substeps
        half_length = params[P_HALF_LENGTH]
        v_min, v_max = params[P_V_MIN], params[P_V_MAX]
        beta = ca.atan(0.5 * ca.tan(u2))
        sb = ca.sin(beta)
        for _ in range(substeps):
            # highway-env's clip_actions, carried over the remaining sub-steps (as the kernel does).
            acc = ca.if_else(ca.logic_and(v > v_max, v_max - v < acc), v_max - v, acc)
            acc = ca.if_else(ca.logic_and(v < v_min, v_min - v > acc), v_min - v, acc)
            px, py, th, v = (px + v * ca.cos(th + beta) * h, py + v * ca.sin(th + beta) * h,
                             th + v * sb / half_length * h, v + acc * h)
        out = ca.vertcat(px, py, v, th)
    return ca.Function("f", [x, u], [out])


def _offset_and_heading_error(ca, x, P):
    """Signed offset ``d`` [m] (left positive) to the straight reference, and ``theta - theta_r`` [rad]."""
    rx, ry, cr, sr = P["ref"][0], P["ref"][1], P["ref"][2], P["ref"][3]
    d = -(x[0] - rx) * sr + (x[1] - ry) * cr
    e = x[3] - ca.atan2(sr, cr)
    return d, e


def _tracking(ca, x, P):
    """``w_off d^2 + w_vel (v cos(theta - theta_r) - v_des)^2`` as in :func:`costs.tracking_cost`."""
    w = P["w"]
    d, e = _offset_and_heading_error(ca, x, P)
    r_vel = x[2] * ca.cos(e) - w[V_DES]
    return w[W_OFF] * d * d + w[W_VEL] * r_vel * r_vel


def _control(u, P, first: bool):
    """Comfort terms, plus the rate terms against ``u_prev`` at the first stage (:func:`costs.control_cost`)."""
    w = P["w"]
    cost = w[W_ACC] * u[0] * u[0] + w[W_STEER] * u[1] * u[1]
    if first:
        da = u[0] - P["u_prev"][0]
        ds = u[1] - P["u_prev"][1]
        cost += w[W_DACC] * da * da + w[W_DSTEER] * ds * ds
    return cost


def _road(ca, x, P, half_length: float, half_width: float, sides: tuple[bool, bool]) -> list:
    """Corner-inside-edge constraints (``<= 0``) as in :func:`constraints.road_constraints`."""
    d, e = _offset_and_heading_error(ca, x, P)
    se, ce = ca.sin(e), ca.cos(e)
    d_right, d_left = P["road"][0], P["road"][1]
    out = []
    for sigma in (1.0, -1.0):
        along = sigma * half_length * se
        if sides[1]:
            out.append(d + along + half_width * ce - d_left)
        if sides[0]:
            out.append(d_right - (d + along - half_width * ce))
    return out


def _ellipse(ca, x, offset: float, o):
    """``1 - q`` for the ego circle ``offset`` [m] ahead of the centre (:func:`constraints.ellipse_constraint`)."""
    ox, oy, ch, sh, ia2, ib2 = o[0], o[1], o[2], o[3], o[4], o[5]
    dx = x[0] + offset * ca.cos(x[3]) - ox
    dy = x[1] + offset * ca.sin(x[3]) - oy
    dl = ch * dx + sh * dy
    dt = -sh * dx + ch * dy
    return 1.0 - (dl * dl * ia2 + dt * dt * ib2)


# ---------------------------------------------------------------------------------------------
# Packing


def _pack(U: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``[u_0, x_1, u_1, x_2, ...]`` from ``U: (N, 2)`` and ``X: (N+1, 4)``."""
    return np.hstack([np.asarray(U, dtype=float), np.asarray(X, dtype=float)[1:]]).ravel()


def _unpack(w: np.ndarray, x0: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """``(U: (N, 2), X: (N+1, 4))`` from the decision vector; ``X[0] = x0``."""
    blocks = w.reshape(N, N_STEP)
    U = blocks[:, :N_CONTROL].copy()
    X = np.vstack([np.asarray(x0, dtype=float)[None, :], blocks[:, N_CONTROL:]])
    return U, X


def _shift_blocks(v: np.ndarray, block: int) -> np.ndarray:
    """Drop the first ``block`` entries and repeat the last ``block`` ones."""
    return np.concatenate([v[block:], v[-block:]])
