"""Central differences shared by the derivative tests."""

from __future__ import annotations

import numpy as np


def central_differences(f, x, eps=1e-6):
    """Central differences of ``f: (n,) -> (m,)`` (or scalar) at ``x``, shape ``(m, n)`` (or ``(n,)``); the step
    relative to each entry."""
    cols = []
    for j in range(len(x)):
        h = eps * max(1.0, abs(x[j]))
        e = np.zeros(len(x))
        e[j] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def cost_gradient(solver, problem, U, h=1e-6, **barrier):
    """Central differences of the solver's own cost of ``problem`` by each control of ``U: (N, 2)``, at the problem's
    barrier or at ``barrier`` (``q1``, ``q2``: :meth:`CILQRSolver.evaluate`'s)."""
    g = np.zeros_like(U)
    for k in range(U.shape[0]):
        for i in range(2):
            e = np.zeros_like(U)
            e[k, i] = h
            g[k, i] = (solver.evaluate(problem, U + e, **barrier).cost
                       - solver.evaluate(problem, U - e, **barrier).cost) / (2 * h)
    return g
