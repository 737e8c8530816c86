"""Vehicle footprints, the circles that cover the ego, and the obstacle ellipses.

How the ego's size enters the ellipses (the paper leaves it open):

1. The ego's footprint (length ``L``, width ``W``) is covered by ``n`` equal circles whose centres lie on
   its axis at the middles of ``n`` equal slices; each has radius ``r = hypot(L / (2n), W / 2)``.
2. A circle centre that stays outside the obstacle's rectangle grown by ``r`` on every side keeps the
   whole circle off the obstacle. That grown rectangle has half sizes ``A = l/2 + r``, ``B = w/2 + r``.
3. The ellipse that covers it is stretched laterally by ``k > 1`` (``lateral_factor``): half axes
   ``b0 = k B`` and ``a0 = A / sqrt(1 - 1/k^2)``, which passes exactly through the rectangle's corners.
   A small ``k`` keeps the ellipse narrow, so that a car in the next lane (4 m away) leaves the ego's
   own lane centre feasible, at the price of a longer ellipse.
4. The paper's growth with speed is then added on the half axes:
   ``a = a0 + v t_safe + s_safe`` and ``b = b0 + s_safe``  (``v``: the obstacle's speed).

So every axis here is a *half* axis, and a plan whose circle centres are all outside all ellipses has
a footprint that does not touch any obstacle's footprint at its predicted pose (pinned by a test).
"""

from __future__ import annotations

import numpy as np


def ego_circles(length: float, width: float, n: int) -> tuple[np.ndarray, float]:
    """Offsets along the heading of the ``n`` covering circles' centres [m], and their radius [m]."""
    if n < 1:
        raise ValueError(f"the ego needs at least one covering circle; got n={n}")
    piece = length / n
    offsets = -length / 2 + piece * (np.arange(n) + 0.5)
    return offsets, float(np.hypot(piece / 2, width / 2))


def ellipse_half_axes(length, width, speed, *, ego_radius: float, t_safe: float, s_safe: float,
                      lateral_factor: float) -> tuple[np.ndarray, np.ndarray]:
    """Half axes ``(a, b)`` [m] of obstacles' ellipses (arrays broadcast over obstacles and steps)."""
    if not lateral_factor > 1.0:
        raise ValueError(f"lateral_factor={lateral_factor!r} must exceed 1 for the ellipse to cover the corners")
    A = np.asarray(length, dtype=float) / 2 + ego_radius
    B = np.asarray(width, dtype=float) / 2 + ego_radius
    a = A / np.sqrt(1.0 - 1.0 / lateral_factor**2) + np.abs(np.asarray(speed, dtype=float)) * t_safe + s_safe
    b = lateral_factor * B + s_safe
    return a, b


def footprint(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    """The four corners ``(4, 2)`` of a vehicle's rectangle [m], counter-clockwise from front-left."""
    c, s = np.cos(heading), np.sin(heading)
    along = np.array([c, s]) * length / 2
    across = np.array([-s, c]) * width / 2
    centre = np.array([x, y])
    return np.array([centre + along + across, centre - along + across,
                     centre - along - across, centre + along - across])


def rectangles_overlap(corners_a: np.ndarray, corners_b: np.ndarray) -> bool:
    """Whether two convex quadrilaterals ``(4, 2)`` overlap (separating-axis test)."""
    for poly in (corners_a, corners_b):
        edges = np.roll(poly, -1, axis=0) - poly
        for ex, ey in edges:
            axis = np.array([-ey, ex])
            pa = corners_a @ axis
            pb = corners_b @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def footprint_distance(corners_a: np.ndarray, corners_b: np.ndarray) -> float:
    """Smallest distance between two rectangles ``(4, 2)`` [m]; 0 when they overlap or touch."""
    if rectangles_overlap(corners_a, corners_b):
        return 0.0
    best = np.inf
    for points, edges in ((corners_a, corners_b), (corners_b, corners_a)):
        for i in range(4):
            a, b = edges[i], edges[(i + 1) % 4]
            ab = b - a
            t = np.clip(((points - a) @ ab) / (ab @ ab), 0.0, 1.0)
            best = min(best, float(np.min(np.hypot(*(points - a - t[:, None] * ab).T))))
    return best
