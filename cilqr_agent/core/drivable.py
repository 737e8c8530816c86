"""The drivable area as an occupancy grid, and the road edges it gives along a reference curve.

Where lanes of different shapes meet (a roundabout's entry joining the ring at its outer edge, a junction's
turns) the road is not a strip of constant width around any one lane: its edges, as offsets from the
reference, change along the way. The grid holds the union of the lanes (cells of ``cell`` metres, grouped in
square tiles so that a long road stores only the tiles it covers); :func:`road_profile` walks out from the
reference along its normal, every ``spacing`` metres of arc length, to where the road ends on either side,
but not much beyond the lanes beside the ego (a junction's whole area is road, not a lane to plan in).
The solver reads the result as a :class:`RoadProfile`, the edges at each arc length.
"""

from __future__ import annotations

import base64
import zlib
from dataclasses import dataclass

import numpy as np

from ._jit import njit, njit_inline
from .reference import ReferenceCurve, _eval

TILE_BITS = 8
TILE = 1 << TILE_BITS     # cells per side of a tile
PROFILE_SPACING = 2.0     # [m] arc length between the profile's samples (at the least: see road_profile)
STEP = 0.5                # [m] the walk along the normal goes in these steps; a miss whose next step misses too
                          # ends the road (so a gap under STEP where lanes meet imperfectly is crossed) ...
BISECTIONS = 5            # ... and the edge is then found to STEP / 2^BISECTIONS between the last hit and the miss
WIDEN = 1.0               # [m] the profile's edges stay within this of the edges of the lanes beside the ego, and go
NARROWING_REACH = 10.0    # [m] beyond them only this near a place where the other side is narrower than the lanes
SNAP_CELLS = 1.5          # an edge found within this many cells of the lanes' own is taken as theirs
FULL_WALK_EVERY = 8       # every this many samples the walk crosses the whole road, checking it has no gap
MIN_WIDTH = 1.0           # [m] a sample where less road than this is found across the reference is not trusted
MIN_SAG = 0.02            # [m] a bend's sag over the car's half length is taken into account from this on
CENTRE_CLEARANCE = 0.3    # [m] a reference is moved where the road leaves a car on it less than this either side
CENTRE_SPREAD = 6.0       # [m] ... the move eased in and out over this either way


@dataclass(frozen=True)
class DrivableGrid:
    """The drivable cells around the ego, as tiles.

    Attributes:
        tiles: ``(T, TILE, TILE // 8)`` uint8, the cells' bits: cell ``[row, col]`` of a tile is bit ``col % 8`` of
            byte ``[row, col // 8]`` (``np.packbits(..., axis=-1, bitorder="little")``), set when its centre is on a
            lane. (Bits, not bools: a window's tiles then stay in the cache, which a step's walks hit all over.)
        index: ``(rows, cols)`` int64, the slot in ``tiles`` of the window's tile at ``[row, col]``; -1: no road.
        origin: ``(x, y)`` of the corner of the window's tile ``[0, 0]`` [m]; rows go along y, columns along x.
        cell: the cells' size [m].
    """

    tiles: np.ndarray
    index: np.ndarray
    origin: tuple[float, float]
    cell: float

    def to_dict(self) -> dict:
        """The grid as JSON-able data: the cell size, the window's origin and shape, and each tile the window holds
        as ``[row, col, bits]`` (its cells packed 8 to a byte, zlib-compressed, base64)."""
        tiles = [[int(r), int(c), base64.b64encode(zlib.compress(self.tiles[slot].tobytes())).decode()]
                 for (r, c), slot in np.ndenumerate(self.index) if slot >= 0]
        return {"cell": self.cell, "origin": [float(v) for v in self.origin], "shape": list(self.index.shape),
                "tiles": tiles}

    @classmethod
    def from_dict(cls, d: dict) -> "DrivableGrid":
        """The grid :meth:`to_dict` wrote (``ValueError`` when the data are not such a grid)."""
        rows, cols = (int(v) for v in d["shape"])
        index = np.full((rows, cols), -1, dtype=np.int64)
        tiles = np.zeros((max(1, len(d["tiles"])), TILE, TILE // 8), dtype=np.uint8)
        for slot, (r, c, bits) in enumerate(d["tiles"]):
            packed = np.frombuffer(zlib.decompress(base64.b64decode(bits)), dtype=np.uint8)
            if packed.size != TILE * TILE // 8 or not (0 <= r < rows and 0 <= c < cols):
                raise ValueError(f"tile [{r}, {c}] is not a {TILE} x {TILE} tile inside the {rows} x {cols} window")
            tiles[slot] = packed.reshape(TILE, TILE // 8)
            index[r, c] = slot
        cell = float(d["cell"])
        if not cell > 0:
            raise ValueError(f"cell={cell!r} must be positive [m]")
        return cls(tiles=tiles, index=index, origin=(float(d["origin"][0]), float(d["origin"][1])), cell=cell)

    def drivable(self, points) -> np.ndarray:
        """Whether each of ``points: (M, 2)`` [m] lies in a drivable cell."""
        P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.empty(P.shape[0], dtype=np.bool_)
        for i in range(P.shape[0]):
            out[i] = _drivable(self.tiles, self.index, self.origin[0], self.origin[1], 1.0 / self.cell, P[i, 0],
                               P[i, 1])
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

    @property
    def bounded(self) -> bool:
        """Whether the road has an edge anywhere (the road constraints are skipped otherwise)."""
        return bool(np.isfinite(self.right).any() or np.isfinite(self.left).any())

    def at(self, s: float) -> tuple[float, float]:
        """``(right, left)`` at arc length ``s`` [m]."""
        r, left, _, _ = edges_at(self.s0, self.h, self.right, self.left, float(s))
        return r, left

    def shrunk(self, margin: float) -> "RoadProfile":
        """The profile with both edges moved ``margin`` metres inwards."""
        return RoadProfile(self.s0, self.h, self.right + margin, self.left - margin)


@njit_inline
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
def _drivable(tiles, index, ox, oy, inv_cell, x, y):
    """Whether the point ``(x, y)`` lies in a drivable cell of the window (outside the window: not); ``inv_cell`` is
    one over the cells' size."""
    u = (x - ox) * inv_cell
    v = (y - oy) * inv_cell
    if not (u >= 0.0 and v >= 0.0):
        return False
    col, row = int(u), int(v)
    tr, tc = row >> TILE_BITS, col >> TILE_BITS
    if tr >= index.shape[0] or tc >= index.shape[1]:
        return False
    slot = index[tr, tc]
    if slot < 0:
        return False
    col &= TILE - 1
    return (tiles[slot, row & (TILE - 1), col >> 3] >> (col & 7)) & 1 == 1


@njit
def _walk(tiles, index, ox, oy, inv_cell, px, py, nx, ny, guess, limit):
    """How far the road goes from ``(px, py)`` along ``(nx, ny)`` [m], ``limit`` at the most: steps of ``STEP``
    until two misses in a row, then bisection between the last hit and the first of them.

    ``guess`` (NaN: none) is where the road ended at the previous sample: when the road still ends within half a step
    of it (a hit just before, two misses just after) the bracket is taken from there, without walking the road's
    whole width again."""
    if np.isfinite(guess) and STEP < guess < limit:
        lo, hi = guess - 0.5 * STEP, guess + 0.5 * STEP
        if (_drivable(tiles, index, ox, oy, inv_cell, px + lo * nx, py + lo * ny)
                and not _drivable(tiles, index, ox, oy, inv_cell, px + hi * nx, py + hi * ny)
                and not _drivable(tiles, index, ox, oy, inv_cell, px + (hi + STEP) * nx, py + (hi + STEP) * ny)):
            return min(_bisect(tiles, index, ox, oy, inv_cell, px, py, nx, ny, lo, hi), limit)
    hit = 0.0
    o = STEP
    while True:
        if o > limit:  # the road reaches the limit, or ends between the last hit and it
            if _drivable(tiles, index, ox, oy, inv_cell, px + limit * nx, py + limit * ny):
                return limit
            return _bisect(tiles, index, ox, oy, inv_cell, px, py, nx, ny, hit, limit)
        if _drivable(tiles, index, ox, oy, inv_cell, px + o * nx, py + o * ny):
            hit = o
        elif o - hit > STEP:  # the second miss in a row
            break
        o += STEP
    return min(_bisect(tiles, index, ox, oy, inv_cell, px, py, nx, ny, hit, hit + STEP), limit)


@njit
def _bisect(tiles, index, ox, oy, inv_cell, px, py, nx, ny, lo, hi):
    """The edge between a hit at offset ``lo`` and a miss at ``hi``, to ``(hi - lo) / 2^BISECTIONS``: the last hit."""
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        if _drivable(tiles, index, ox, oy, inv_cell, px + mid * nx, py + mid * ny):
            lo = mid
        else:
            hi = mid
    return lo


@njit
def _profile(tiles, index, ox, oy, cell, ref_s0, ref_h, coef, s_from, spacing, lane_right, lane_left, widen,
             right, left, curvature):
    """Fill ``right, left: (count,)`` at ``s_from + i spacing`` (see :func:`road_profile`); NaN where the reference
    point is not drivable. Every ``FULL_WALK_EVERY``-th sample walks the road's whole width, checking it has no gap;
    the others start from their neighbour's edges (see :func:`_edge`)."""
    inv_cell = 1.0 / cell
    reach_left, reach_right = np.nan, np.nan
    left_limit, right_limit = max(lane_left + widen, 0.0), max(-lane_right + widen, 0.0)
    for i in range(right.shape[0]):
        px, py, dx, dy, ddx, ddy = _eval(ref_s0, ref_h, coef, s_from + i * spacing)
        norm = np.sqrt(dx * dx + dy * dy)
        nx, ny = -dy / norm, dx / norm  # the left normal
        curvature[i] = (dx * ddy - dy * ddx) / (norm * norm * norm)
        if not _drivable(tiles, index, ox, oy, inv_cell, px, py):
            right[i] = left[i] = reach_left = reach_right = np.nan
            continue
        full = i % FULL_WALK_EVERY == 0
        if full:
            reach_left = reach_right = np.nan
        # each side as a distance along its own normal: the right edge's offset is minus its distance
        left[i], reach_left = _edge(tiles, index, ox, oy, inv_cell, cell, px, py, nx, ny, lane_left, reach_left,
                                    left_limit, full)
        far, reach_right = _edge(tiles, index, ox, oy, inv_cell, cell, px, py, -nx, -ny, -lane_right, reach_right,
                                 right_limit, full)
        right[i] = -far


@njit
def _edge(tiles, index, ox, oy, inv_cell, cell, px, py, nx, ny, lane_edge, guess, limit, full):
    """``(edge, reach)``: how far the road goes from ``(px, py)`` along ``(nx, ny)`` [m] as the profile takes it, and
    where the walk ended (the next sample's guess). Where the road ends at the lane's edge ``lane_edge`` (drivable
    just inside it, not just outside nor a step further) that edge is taken at once, unless ``full``. Otherwise the
    walk's last drivable point, half a cell in (a cell is drivable when its centre is on a lane), unless the walk
    stopped at its ``limit``; and where that is the lane's own edge to within the grid's accuracy, the lane's edge."""
    snap = SNAP_CELLS * cell
    if not full and _ends_at(tiles, index, ox, oy, inv_cell, px, py, nx, ny, lane_edge, snap):
        return lane_edge, lane_edge
    reach = _walk(tiles, index, ox, oy, inv_cell, px, py, nx, ny, guess, limit)
    edge = limit if reach >= limit else reach - 0.5 * cell
    if abs(edge - lane_edge) <= snap:
        edge = lane_edge
    return edge, reach


@njit
def _ends_at(tiles, index, ox, oy, inv_cell, px, py, nx, ny, edge, snap):
    """Whether the road along ``(nx, ny)`` from ``(px, py)`` ends within ``snap`` of ``edge`` [m]: drivable
    ``snap`` inside it, not ``snap`` outside it nor a step further."""
    if edge <= snap:
        return False
    inside, outside = edge - snap, edge + snap
    return (_drivable(tiles, index, ox, oy, inv_cell, px + inside * nx, py + inside * ny)
            and not _drivable(tiles, index, ox, oy, inv_cell, px + outside * nx, py + outside * ny)
            and not _drivable(tiles, index, ox, oy, inv_cell, px + (outside + STEP) * nx, py + (outside + STEP) * ny))


def road_profile(grid: DrivableGrid, reference: ReferenceCurve, lanes: tuple[float, float], half_length: float = 0.0,
                 s_from: float | None = None, spacing: float = PROFILE_SPACING, widen: float = WIDEN) -> RoadProfile:
    """The road's edges along ``reference`` from ``s_from`` (None: its start) to its end, from ``grid``.

    ``lanes`` are the edges ``(right, left)`` [m] of the lanes beside the ego, as offsets from the reference: the
    profile narrows them where the road is narrower (where lanes of different shapes meet), and only near such a
    place (``NARROWING_REACH``) goes beyond them on the other side, by ``widen`` metres at the most (a junction's
    whole area is road, but not a road to plan across). Where the reference itself leaves the drivable cells (a
    curve fitted across a gap between lanes), or runs along their very edge (less than ``MIN_WIDTH`` across), the
    edges there are ``lanes``' own. Near a narrowing, in a bend, the outer edge comes in by the reference's sag over
    the car's ``half_length`` [m] (the corner constraints take the road as straight across the car's length)."""
    start = reference.s0 if s_from is None else min(max(float(s_from), reference.s0), reference.s_end)
    count = max(2, int(np.ceil((reference.s_end - start) / spacing)) + 1)
    right, left, curvature = np.empty(count), np.empty(count), np.empty(count)
    lane_right, lane_left = float(lanes[0]), float(lanes[1])
    _profile(grid.tiles, grid.index, float(grid.origin[0]), float(grid.origin[1]), float(grid.cell),
             reference.s0, reference.h, reference.coef, start, spacing, lane_right, lane_left, float(widen),
             right, left, curvature)
    missing = np.isnan(right) | (left - right < MIN_WIDTH)
    right[missing], left[missing] = lane_right, lane_left
    # The road beyond the lanes serves only to get around a place where the other side is narrower than they are.
    k = max(1, int(np.ceil(NARROWING_REACH / spacing)))
    narrower_left, narrower_right = _near(left < lane_left, k), _near(right > lane_right, k)
    right = np.where(narrower_left, right, np.maximum(right, lane_right))
    left = np.where(narrower_right, left, np.minimum(left, lane_left))
    # Near such a place, where the road's edge is no lane's, the car's corners come close to it: the corner
    # constraints take the road as straight across the car's length, and in a bend the reference falls away from a
    # corner's tangent line by kappa a^2 / 2 at a = half_length along it, on the bend's outer side. (Along the lanes
    # the car's room within its lane leaves more than that.)
    sag = np.where(narrower_left | narrower_right, 0.5 * curvature * half_length ** 2, 0.0)
    sag = np.where(np.abs(sag) >= MIN_SAG, sag, 0.0)
    return RoadProfile(start, spacing, right + np.maximum(sag, 0.0), left + np.minimum(sag, 0.0))


def _near(flags: np.ndarray, k: int) -> np.ndarray:
    """Whether any of ``flags`` within ``k`` samples either way is set."""
    if not flags.any():
        return flags
    return np.convolve(flags, np.ones(2 * k + 1), mode="same") > 0.5


def centred_reference(reference: ReferenceCurve, profile: RoadProfile, half_width: float, half_length: float,
                      clearance: float = CENTRE_CLEARANCE, spread: float = CENTRE_SPREAD,
                      spacing: float | None = None) -> tuple[ReferenceCurve, RoadProfile] | None:
    """The reference moved sideways into the road where the road leaves a car following it too little room, with
    the profile as offsets from it; None where the road leaves enough everywhere.

    A car of half width ``half_width`` and half length ``half_length`` [m] centred on the reference needs the
    edges ``half_width + clearance`` away from it over its whole length. Where they are not, the reference moves
    just far enough (or to the middle of a road narrower than that), the moves eased in and out over ``spread``
    metres either side. Where highway-env's lanes meet at an angle the curve that joins them runs close to the
    road's edge: a plan that follows it there has no room to move and stops rather than squeeze through."""
    need = half_width + clearance
    if profile.left.min() >= need and profile.right.max() <= -need:
        return None  # room everywhere (the common case, checked before any window is taken)
    h = profile.h
    # over the whole reference (the profile may start further on: it is held before its first sample)
    s = reference.s0 + h * np.arange(max(2, int(np.ceil((reference.s_end - reference.s0) / h)) + 1))
    given = profile.s0 + h * np.arange(profile.right.size)
    edge_right, edge_left = np.interp(s, given, profile.right), np.interp(s, given, profile.left)
    count = s.size
    w = int(np.ceil(half_length / h))
    # the edges the car meets over its length: the narrowest within half a length either way
    right = _windows(edge_right, w, -np.inf).max(axis=1)
    left = _windows(edge_left, w, np.inf).min(axis=1)
    lo, hi = right + need, left - need
    shift = np.where(lo <= hi, np.clip(0.0, lo, hi), 0.5 * (lo + hi))
    if not np.any(shift != 0.0):
        return None
    # ease in and out: the largest move nearby, then its average over the neighbourhood
    k = max(1, int(round(spread / h)))
    near = _windows(shift, k)
    widest = near[np.arange(count), np.argmax(np.abs(near), axis=1)]
    eased = _windows(widest, k).mean(axis=1)
    points = np.empty((count, 2))
    for i in range(count):
        x, y, dx, dy, _, _ = _eval(reference.s0, reference.h, reference.coef, s[i])
        norm = np.hypot(dx, dy)
        points[i] = x - eased[i] * dy / norm, y + eased[i] * dx / norm
    moved = ReferenceCurve.fit(points, spacing=reference.h if spacing is None else spacing)
    # the profile as offsets from the moved curve, resampled at its own arc lengths
    arc = moved.s0 + np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    uniform = moved.s0 + h * np.arange(max(2, int(np.ceil((moved.s_end - moved.s0) / h)) + 1))
    return moved, RoadProfile(moved.s0, h, np.interp(uniform, arc, edge_right - eased),
                              np.interp(uniform, arc, edge_left - eased))


def _windows(values: np.ndarray, k: int, fill: float | None = None) -> np.ndarray:
    """``(n, 2k + 1)``: each of ``values: (n,)`` with its ``k`` neighbours either way, padded beyond the ends with
    ``fill`` (None: the end values)."""
    before = np.full(k, values[0] if fill is None else fill)
    after = np.full(k, values[-1] if fill is None else fill)
    return np.lib.stride_tricks.sliding_window_view(np.concatenate([before, values, after]), 2 * k + 1)
