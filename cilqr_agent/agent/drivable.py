"""highway-env's drivable area: every lane of a road network rasterised into tiles, built as the ego reaches them.

A cell is drivable when its centre is on some lane in highway-env's own sense (``AbstractLane.on_lane``:
within half the lane's width of its centre, from one vehicle length before the lane's start to one after its
end), which is also what the evaluation calls being on the road. Straight, sine and circular lanes (every
built-in road but the random one) are rasterised in closed form; any other lane asks ``on_lane`` cell by cell.
"""

from __future__ import annotations

import numpy as np

from ..core.drivable import TILE, DrivableGrid
from .per_network import PerNetwork

CELL = 0.1                 # [m] the cells' size
WINDOW_MARGIN = 15.0       # [m] the window covers the lanes' polylines and this much around them
_EMPTY = -1                # a tile no lane reaches


class DrivableArea(PerNetwork):
    """The tiles of one road network, built on first use and kept for the network's life (one per network
    object: :meth:`of`)."""

    def __init__(self, network, cell: float = CELL) -> None:
        self.cell = float(cell)
        self.size = TILE * self.cell  # [m] a tile's side
        self._lanes = [lane for to_dict in network.graph.values() for road in to_dict.values() for lane in road]
        self._boxes = np.array([_lane_box(lane) for lane in self._lanes]).reshape(-1, 4)
        self._slots: dict[tuple[int, int], int] = {}
        self._tiles = np.zeros((8, TILE, TILE // 8), dtype=np.uint8)  # bits (see DrivableGrid)
        self._count = 0

    def window(self, x_lo: float, x_hi: float, y_lo: float, y_hi: float) -> DrivableGrid:
        """The tiles covering ``[x_lo, x_hi] x [y_lo, y_hi]`` [m] as a grid (the tiles' array is shared: later
        windows only append to it, so an earlier grid stays valid)."""
        c0, c1 = int(np.floor(x_lo / self.size)), int(np.floor(x_hi / self.size))
        r0, r1 = int(np.floor(y_lo / self.size)), int(np.floor(y_hi / self.size))
        index = np.empty((r1 - r0 + 1, c1 - c0 + 1), dtype=np.int64)
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                index[r - r0, c - c0] = self._slot(r, c)
        return DrivableGrid(tiles=self._tiles[:max(self._count, 1)], index=index,
                            origin=(c0 * self.size, r0 * self.size), cell=self.cell)

    def around(self, polylines, margin: float = WINDOW_MARGIN) -> DrivableGrid:
        """The window over the points of ``polylines`` (a list of ``(M, 2)``) and ``margin`` metres around them."""
        P = np.concatenate([np.asarray(p, dtype=float).reshape(-1, 2) for p in polylines])
        lo, hi = P.min(axis=0) - margin, P.max(axis=0) + margin
        return self.window(lo[0], hi[0], lo[1], hi[1])

    def _slot(self, row: int, col: int) -> int:
        key = (row, col)
        slot = self._slots.get(key)
        if slot is None:
            slot = self._slots[key] = self._build(row, col)
        return slot

    def _build(self, row: int, col: int) -> int:
        """Rasterise the tile at ``[row, col]``; its slot, or ``_EMPTY`` when no lane reaches it."""
        x0, y0 = col * self.size, row * self.size
        near = np.flatnonzero((self._boxes[:, 0] <= x0 + self.size) & (self._boxes[:, 1] >= x0)
                              & (self._boxes[:, 2] <= y0 + self.size) & (self._boxes[:, 3] >= y0))
        if near.size == 0:
            return _EMPTY
        centres = (np.arange(TILE) + 0.5) * self.cell
        tile = np.zeros((TILE, TILE), dtype=np.bool_)
        for i in near:
            # only the cells within the lane's box: a long straight lane crosses a tile as a strip
            x_lo, x_hi, y_lo, y_hi = self._boxes[i]
            c0, c1 = (int(np.clip(np.floor((v - x0) / self.cell), 0, TILE)) for v in (x_lo, x_hi + self.cell))
            r0, r1 = (int(np.clip(np.floor((v - y0) / self.cell), 0, TILE)) for v in (y_lo, y_hi + self.cell))
            if c1 > c0 and r1 > r0:
                X, Y = np.meshgrid(x0 + centres[c0:c1], y0 + centres[r0:r1])  # [row, col]: rows along y
                tile[r0:r1, c0:c1] |= on_lane(self._lanes[i], X, Y)
        if not tile.any():
            return _EMPTY
        if self._count == len(self._tiles):
            self._tiles = np.concatenate([self._tiles, np.zeros_like(self._tiles)])
        self._tiles[self._count] = np.packbits(tile, axis=-1, bitorder="little")
        self._count += 1
        return self._count - 1


def on_lane(lane, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """``lane.on_lane`` at every point ``(X, Y)`` (arrays of one shape), in closed form for highway-env's straight,
    sine and circular lanes."""
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    kind = type(lane)
    if kind is StraightLane or kind is SineLane:
        dx, dy = X - lane.start[0], Y - lane.start[1]
        lon = dx * lane.direction[0] + dy * lane.direction[1]
        lat = dx * lane.direction_lateral[0] + dy * lane.direction_lateral[1]
        if kind is SineLane:
            lat = lat - lane.amplitude * np.sin(lane.pulsation * lon + lane.phase)
        half = lane.width / 2
    elif kind is CircularLane:
        dx, dy = X - lane.center[0], Y - lane.center[1]
        phi = np.arctan2(dy, dx)
        phi = lane.start_phase + ((phi - lane.start_phase + np.pi) % (2 * np.pi) - np.pi)  # utils.wrap_to_pi
        lon = lane.direction * (phi - lane.start_phase) * lane.radius
        lat = lane.direction * (lane.radius - np.hypot(dx, dy))
        half = lane.width / 2
    else:  # any other lane: highway-env's own test, point by point
        flat = [lane.on_lane(np.array([x, y])) for x, y in zip(X.ravel(), Y.ravel())]
        return np.array(flat, dtype=np.bool_).reshape(X.shape)
    length = lane.VEHICLE_LENGTH
    return (np.abs(lat) <= half) & (lon >= -length) & (lon < lane.length + length)


def _lane_box(lane) -> tuple[float, float, float, float]:
    """``(x_lo, x_hi, y_lo, y_hi)`` around everything ``on_lane`` accepts [m]: its centre from one vehicle length
    before its start to one after its end (a straight lane's two ends; the others sampled every metre), widened
    by its half width and a metre."""
    from highway_env.road.lane import StraightLane

    length = lane.VEHICLE_LENGTH
    if type(lane) is StraightLane:
        s = np.array([-length, lane.length + length])
    else:
        s = np.linspace(-length, lane.length + length, max(2, int(np.ceil(lane.length + 2 * length)) + 1))
    P = np.array([lane.position(float(v), 0.0) for v in s])
    pad = max(lane.width_at(float(v)) for v in s[:: max(1, len(s) // 16)]) / 2 + 1.0
    return P[:, 0].min() - pad, P[:, 0].max() + pad, P[:, 1].min() - pad, P[:, 1].max() + pad
