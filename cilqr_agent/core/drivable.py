"""The drivable area as an occupancy grid, and the road edges it gives along a reference curve.

Where lanes of different shapes meet (a roundabout's entry joining the ring at its outer edge, a junction's
turns) the road is not a strip of constant width around any one lane: its edges, as offsets from the
reference, change along the way. The grid holds the union of the lanes (cells of ``cell`` metres, grouped in
square tiles so that a long road stores only the tiles it covers); :func:`road_profile` walks out from the
reference along its normal, every ``spacing`` metres of arc length, to where the road ends on either side.
The solver reads the result as a :class:`RoadProfile`, the edges at each arc length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._jit import njit
from .reference import ReferenceCurve, _eval

TILE = 256                # cells per side of a tile
PROFILE_SPACING = 1.0     # [m] arc length between the profile's samples
COARSE_STEP = 0.2         # [m] the walk along the normal, first in these steps ...
FINE_STEP = 0.02          # [m] ... then in these, back from the first miss
MAX_GAP = 0.3             # [m] a gap in the road narrower than this (where lanes meet imperfectly) is crossed
MAX_OFFSET = 20.0         # [m] the walk stops this far from the reference on either side
MIN_WIDTH = 1.0           # [m] a sample where less road than this is found across the reference is not trusted


@dataclass(frozen=True)
class DrivableGrid:
    """The drivable cells around the ego, as tiles.

    Attributes:
        tiles: ``(T, TILE, TILE)`` bool, a cell ``[row, col]`` of a tile is drivable when its centre is on a lane.
        index: ``(rows, cols)`` int64, the slot in ``tiles`` of the window's tile at ``[row, col]``; -1: no road.
        origin: ``(x, y)`` of the corner of the window's tile ``[0, 0]`` [m]; rows go along y, columns along x.
        cell: the cells' size [m].
    """

    tiles: np.ndarray
    index: np.ndarray
    origin: tuple[float, float]
    cell: float

    def drivable(self, points) -> np.ndarray:
        """Whether each of ``points: (M, 2)`` [m] lies in a drivable cell."""
        P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.empty(P.shape[0], dtype=np.bool_)
        for i in range(P.shape[0]):
            out[i] = _drivable(self.tiles, self.index, self.origin[0], self.origin[1], self.cell, P[i, 0], P[i, 1])
        return out


@dataclass(frozen=True)
class RoadProfile:
    """The road's edges as lateral offsets from a reference curve, at arc lengths ``s0 + i h``; linear between
    samples and held beyond the ends. ``right < left`` at every sample (``-inf, inf``: no edge)."""

    s0: float
    h: float
    right: np.ndarray
    left: np.ndarray

    @classmethod
    def constant(cls, right: float, left: float) -> "RoadProfile":
        """The same edges everywhere."""
        return cls(0.0, 1.0, np.array([float(right)] * 2), np.array([float(left)] * 2))

    def at(self, s: float) -> tuple[float, float]:
        """``(right, left)`` at arc length ``s`` [m]."""
        r, left, _, _ = edges_at(self.s0, self.h, self.right, self.left, float(s))
        return r, left

    def shrunk(self, margin: float) -> "RoadProfile":
        """The profile with both edges moved ``margin`` metres inwards."""
        return RoadProfile(self.s0, self.h, self.right + margin, self.left - margin)


@njit
def edges_at(s0, h, right, left, s):
    """``(right, left, d right / ds, d left / ds)`` of a profile at ``s``: linear between its samples, held
    (slope 0) beyond them; an infinite edge has slope 0."""
    M = right.shape[0]
    u = (s - s0) / h
    if not u > 0.0:  # before the first sample (or a NaN s)
        return right[0], left[0], 0.0, 0.0
    i = int(u)
    if i >= M - 1:
        return right[M - 1], left[M - 1], 0.0, 0.0
    t = u - i
    r0, r1, l0, l1 = right[i], right[i + 1], left[i], left[i + 1]
    if np.isfinite(r0) and np.isfinite(r1):
        r, dr = r0 + t * (r1 - r0), (r1 - r0) / h
    else:
        r, dr = r0, 0.0
    if np.isfinite(l0) and np.isfinite(l1):
        lv, dl = l0 + t * (l1 - l0), (l1 - l0) / h
    else:
        lv, dl = l0, 0.0
    return r, lv, dr, dl


@njit
def _drivable(tiles, index, ox, oy, cell, x, y):
    """Whether the point ``(x, y)`` lies in a drivable cell of the window (outside the window: not)."""
    u = (x - ox) / cell
    v = (y - oy) / cell
    if not (u >= 0.0 and v >= 0.0):
        return False
    col, row = int(u), int(v)
    tr, tc = row // TILE, col // TILE
    if tr >= index.shape[0] or tc >= index.shape[1]:
        return False
    slot = index[tr, tc]
    if slot < 0:
        return False
    return tiles[slot, row - tr * TILE, col - tc * TILE]


@njit
def _walk(tiles, index, ox, oy, cell, px, py, nx, ny, sign):
    """How far the road goes from ``(px, py)`` along ``sign * (nx, ny)`` [m]: coarse steps until a gap wider than
    ``MAX_GAP`` (or ``MAX_OFFSET``), then back from the first miss of that gap in fine steps to its last hit."""
    last = 0.0   # the farthest offset known to be drivable
    o = 0.0
    while True:
        o += COARSE_STEP
        if o > MAX_OFFSET:
            return last
        if _drivable(tiles, index, ox, oy, cell, px + sign * o * nx, py + sign * o * ny):
            last = o
        elif o - last > MAX_GAP:
            break
    # The edge lies between last and last + COARSE_STEP.
    o = last
    while o + FINE_STEP < last + COARSE_STEP:
        if not _drivable(tiles, index, ox, oy, cell, px + sign * (o + FINE_STEP) * nx,
                         py + sign * (o + FINE_STEP) * ny):
            break
        o += FINE_STEP
    return o


@njit
def _profile(tiles, index, ox, oy, cell, ref_s0, ref_h, coef, s_from, spacing, count, right, left):
    """Fill ``right, left: (count,)`` at ``s_from + i spacing``; NaN where the reference point is not drivable."""
    for i in range(count):
        px, py, dx, dy, _, _ = _eval(ref_s0, ref_h, coef, s_from + i * spacing)
        norm = np.sqrt(dx * dx + dy * dy)
        nx, ny = -dy / norm, dx / norm  # the left normal
        if not _drivable(tiles, index, ox, oy, cell, px, py):
            right[i] = left[i] = np.nan
            continue
        # Half a cell in from the last drivable point: a cell is drivable when its centre is on a lane.
        left[i] = _walk(tiles, index, ox, oy, cell, px, py, nx, ny, 1.0) - 0.5 * cell
        right[i] = -(_walk(tiles, index, ox, oy, cell, px, py, nx, ny, -1.0) - 0.5 * cell)


def road_profile(grid: DrivableGrid, reference: ReferenceCurve, fallback: tuple[float, float],
                 spacing: float = PROFILE_SPACING) -> RoadProfile:
    """The road's edges along ``reference`` (over its whole length), from ``grid``.

    Where the reference itself leaves the drivable cells (a curve fitted across a gap between lanes), or runs
    along their very edge (less than ``MIN_WIDTH`` across), the edges there are ``fallback`` ``(right, left)`` [m]: the road as the lanes beside the ego give it."""
    count = max(2, int(np.ceil((reference.s_end - reference.s0) / spacing)) + 1)
    right, left = np.empty(count), np.empty(count)
    _profile(grid.tiles, grid.index, float(grid.origin[0]), float(grid.origin[1]), float(grid.cell),
             reference.s0, reference.h, reference.coef, reference.s0, spacing, count, right, left)
    missing = np.isnan(right) | (left - right < MIN_WIDTH)
    right[missing], left[missing] = fallback
    return RoadProfile(reference.s0, spacing, right, left)
