"""Reference curves: a lane centreline as a smooth curve, and the distance and tangent the paper uses.

The paper fits the reference as a polynomial so that the distance to it is continuously
differentiable. A single polynomial cannot follow a lane that turns by more than a few tens of
degrees over the horizon (racetrack bends, roundabouts), so we fit a cubic spline in arc length
``s`` with uniform knots instead: C2 like a polynomial, accurate on straight lines, circular arcs and
sine ramps alike, and cheap to evaluate (the segment of ``s`` is found in O(1)).

Fitting (:meth:`ReferenceCurve.fit`): the centre polyline is cut to the window of arc length that
the horizon can reach, interpolated by a chord-length cubic spline through its vertices, and
resampled at uniform arc length; a second spline through those samples is the curve ``c(s)``.
Beyond its ends the curve continues as straight lines along the end tangents.

Projection (:func:`project`): the closest point ``s*`` of ``p`` is found by Newton's method on
``g(s) = (c(s) - p) . c'(s) = 0`` from a guess (the previous stage's ``s*`` along a trajectory), so
a whole rollout costs O(N). The results are

    d       signed distance, positive to the left of the tangent: ``d = (p - c(s*)) . n``  [m]
    theta_r tangent heading at ``s*``  [rad]
    dtheta_r / dp = kappa |c'| c'^T / g'(s*)  (implicit function theorem), and ``dd/dp = n``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from ._jit import njit, njit_inline
from ..errors import ProblemError


MAX_KNOTS = 4096  # knots of one fitted curve at the most
MIN_SEGMENT = 1e-9  # [m] polyline segments shorter than this are repeated points, dropped
CHORD_TOLERANCE = 1e-5  # [-] relative chord-versus-arc error below which a polyline's vertices are the knots
NEWTON_STEPS = 20  # Newton steps of a projection at the most
NEWTON_STEP_TOLERANCE = 1e-10  # [m] a projection's Newton iteration stops at a step shorter than this
MIN_SLOPE = 1e-6  # [-] g'(s) below this (past a centre of curvature): the Gauss-Newton slope |c'|^2 instead


@njit_inline
def _eval(s0, h, coef, s):
    """Point, first and second derivative of the curve at ``s``; straight extensions beyond the ends."""
    K = coef.shape[0]
    s_end = s0 + K * h
    if not np.isfinite(s):
        s = s0  # never index with a NaN (a non-finite rollout): its cost is NaN anyway
    if s < s0:
        i, t, ext = 0, 0.0, s - s0
    elif s >= s_end:
        i, t, ext = K - 1, h, s - s_end
    else:
        i = min(int((s - s0) / h), K - 1)
        t, ext = s - (s0 + i * h), 0.0
    c = coef[i]  # (2, 4): ascending powers of t
    x = c[0, 0] + t * (c[0, 1] + t * (c[0, 2] + t * c[0, 3]))
    y = c[1, 0] + t * (c[1, 1] + t * (c[1, 2] + t * c[1, 3]))
    dx = c[0, 1] + t * (2.0 * c[0, 2] + 3.0 * t * c[0, 3])
    dy = c[1, 1] + t * (2.0 * c[1, 2] + 3.0 * t * c[1, 3])
    if ext != 0.0:
        return x + ext * dx, y + ext * dy, dx, dy, 0.0, 0.0
    ddx = 2.0 * c[0, 2] + 6.0 * t * c[0, 3]
    ddy = 2.0 * c[1, 2] + 6.0 * t * c[1, 3]
    return x, y, dx, dy, ddx, ddy


@njit_inline
def project(s0, h, coef, px, py, s_guess):
    """Closest point of the curve to ``(px, py)``, starting Newton's method at ``s_guess``.

    ``s_guess = nan`` starts from the nearest knot (a global search, O(K)).
    Returns ``(s, d, theta_r, dth_dpx, dth_dpy)``; see the module docstring.
    """
    K = coef.shape[0]
    s = s_guess
    if not np.isfinite(s):
        best = np.inf
        for i in range(K + 1):
            j = min(i, K - 1)
            t = h if i == K else 0.0
            cx = coef[j, 0, 0] + t * (coef[j, 0, 1] + t * (coef[j, 0, 2] + t * coef[j, 0, 3]))
            cy = coef[j, 1, 0] + t * (coef[j, 1, 1] + t * (coef[j, 1, 2] + t * coef[j, 1, 3]))
            dist = (cx - px) ** 2 + (cy - py) ** 2
            if dist < best:
                best = dist
                s = s0 + i * h
    x, y, dx, dy, ddx, ddy = _eval(s0, h, coef, s)
    gp = 1.0
    for _ in range(NEWTON_STEPS):
        ex, ey = x - px, y - py
        g = ex * dx + ey * dy
        gp = dx * dx + dy * dy + ex * ddx + ey * ddy
        if gp < MIN_SLOPE:  # past a centre of curvature: fall back to the Gauss-Newton step
            gp = dx * dx + dy * dy
        step = -g / gp
        if s0 <= s <= s0 + K * h:  # on the spline, steps of at most one knot; beyond, the line is exact
            if step > h:
                step = h
            elif step < -h:
                step = -h
        s += step
        x, y, dx, dy, ddx, ddy = _eval(s0, h, coef, s)
        if abs(step) < NEWTON_STEP_TOLERANCE:
            break
    ex, ey = x - px, y - py
    gp = dx * dx + dy * dy + ex * ddx + ey * ddy
    if gp < MIN_SLOPE:
        gp = dx * dx + dy * dy
    speed = np.sqrt(dx * dx + dy * dy)
    tx, ty = dx / speed, dy / speed
    d = -(px - x) * ty + (py - y) * tx
    theta_r = np.arctan2(dy, dx)
    # d theta_r / ds = (x' y'' - y' x'') / |c'|^2 ; ds*/dp = c'^T / g'(s*)
    dth_ds = (dx * ddy - dy * ddx) / (speed * speed)
    return s, d, theta_r, dth_ds * dx / gp, dth_ds * dy / gp


@njit
def _natural_spline(points, h):
    """Coefficients ``(K, 2, 4)`` (ascending powers) of the natural cubic spline through ``points``
    ``(K+1, 2)`` at uniform knot spacing ``h`` (tridiagonal solve for the second derivatives)."""
    n = points.shape[0] - 1
    coef = np.zeros((n, 2, 4))
    M = np.zeros(n + 1)
    cp = np.zeros(n + 1)
    dp = np.zeros(n + 1)
    for dim in range(2):
        y = points[:, dim]
        # M[i-1] + 4 M[i] + M[i+1] = 6 (y[i+1] - 2 y[i] + y[i-1]) / h^2, M[0] = M[n] = 0 (Thomas algorithm)
        for i in range(1, n):
            rhs = 6.0 * (y[i + 1] - 2.0 * y[i] + y[i - 1]) / (h * h)
            denom = 4.0 - (cp[i - 1] if i > 1 else 0.0)
            cp[i] = 1.0 / denom
            dp[i] = (rhs - (dp[i - 1] if i > 1 else 0.0)) / denom
        M[n] = 0.0
        for i in range(n - 1, 0, -1):
            M[i] = dp[i] - cp[i] * M[i + 1]
        M[0] = 0.0
        for i in range(n):
            coef[i, dim, 0] = y[i]
            coef[i, dim, 1] = (y[i + 1] - y[i]) / h - h * (2.0 * M[i] + M[i + 1]) / 6.0
            coef[i, dim, 2] = 0.5 * M[i]
            coef[i, dim, 3] = (M[i + 1] - M[i]) / (6.0 * h)
    return coef


def _max_curvature(coef, h, i0, i1) -> float:
    """Largest ``|x' y'' - y' x''| / |c'|^3`` at 5 evenly spaced points of each of the segments ``i0..i1-1`` (both
    ends included; NaN if any is)."""
    cross, speed = _curvature_terms(coef, h, i0, i1)
    # numpy's power, not the kernel's: numba's x ** 3.0 rounds differently in the last bit now and then
    return float(np.max(cross / np.maximum(speed, 1e-9) ** 3))


@njit
def _curvature_terms(coef, h, i0, i1):
    """``|x' y'' - y' x''|`` and ``|c'|`` at those points (flat, 5 per segment)."""
    cross, speed = np.empty(5 * (i1 - i0)), np.empty(5 * (i1 - i0))
    step = h / 4.0
    for i in range(i0, i1):
        for k in range(5):
            t = h if k == 4 else k * step
            d1x = coef[i, 0, 1] + 2.0 * coef[i, 0, 2] * t + 3.0 * coef[i, 0, 3] * (t * t)
            d1y = coef[i, 1, 1] + 2.0 * coef[i, 1, 2] * t + 3.0 * coef[i, 1, 3] * (t * t)
            d2x = 2.0 * coef[i, 0, 2] + 6.0 * coef[i, 0, 3] * t
            d2y = 2.0 * coef[i, 1, 2] + 6.0 * coef[i, 1, 3] * t
            j = 5 * (i - i0) + k
            cross[j] = abs(d1x * d2y - d1y * d2x)
            speed[j] = np.hypot(d1x, d1y)
    return cross, speed

def _uniformly_sampled(P: np.ndarray, seg: np.ndarray, spacing: float) -> bool:
    """Equal segments no longer than ``spacing``, on a polyline gentle enough that a chord is its arc
    to ``CHORD_TOLERANCE`` (relative chord error (h kappa)^2 / 24, with the turning angle per segment as h kappa)."""
    if len(seg) < 2 or seg.max() > 1.02 * seg.min() or seg.max() > 1.05 * spacing:
        return False
    d = np.diff(P, axis=0)
    turn = np.abs(np.arctan2(d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0], np.einsum("ij,ij->i", d[:-1], d[1:])))
    return bool(turn.max() ** 2 / 24.0 < CHORD_TOLERANCE)


@dataclass(frozen=True)
class ReferenceCurve:
    """A C2 cubic spline ``c(s)`` in arc length with uniform knots ``s0 + i h``.

    Attributes:
        s0: arc length of the first knot, measured along the source polyline [m].
        h: knot spacing [m].
        coef: ``(K, 2, 4)`` coefficients of x and y in ascending powers of ``s - s_i``.
    """

    s0: float
    h: float
    coef: np.ndarray

    @property
    def s_end(self) -> float:
        return self.s0 + self.coef.shape[0] * self.h

    @classmethod
    def fit(cls, polyline, s_from: float | None = None, s_to: float | None = None,
            spacing: float = 2.0) -> "ReferenceCurve":
        """Fit the curve to a centre polyline ``(M, 2)``, over arc lengths ``[s_from, s_to]`` of it [m].

        The window defaults to the whole polyline; it is clipped to the polyline's extent.
        ``spacing`` is the knot spacing [m] (finer where the lane curves sharply).
        """
        P = np.asarray(polyline, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 2 or P.shape[0] < 2:
            raise ProblemError(f"a centre polyline must have shape (M >= 2, 2); got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise ProblemError("a centre polyline has non-finite points; give finite [x, y] pairs [m]")
        if not spacing > 0:
            raise ProblemError(f"spacing={spacing!r} must be positive [m]")
        if s_from is not None and s_to is not None and s_to - s_from > MAX_KNOTS * spacing:
            spacing = (s_to - s_from) / MAX_KNOTS  # a very long window: coarser knots, bounded memory
        seg = np.hypot(*np.diff(P, axis=0).T)
        keep = np.concatenate([[True], seg > MIN_SEGMENT])
        P, seg = P[keep], seg[seg > MIN_SEGMENT]
        if len(P) < 2:
            raise ProblemError("a centre polyline has fewer than two distinct points")
        t = np.concatenate([[0.0], np.cumsum(seg)])
        end = float(t[-1])  # (Python's min and max on scalars: np.clip's result, a tenth of its time)
        lo = 0.0 if s_from is None else min(max(float(s_from), 0.0), end)
        hi = end if s_to is None else min(max(float(s_to), 0.0), end)
        if hi - lo < spacing:
            lo, hi = max(0.0, min(lo, t[-1] - spacing)), min(t[-1], max(hi, lo + spacing))
        if len(P) == 2:  # a straight line
            direction = (P[1] - P[0]) / seg[0]
            knots = np.linspace(lo, hi, max(1, int(np.ceil((hi - lo) / spacing))) + 1)
            pts = P[0] + knots[:, None] * direction
            return cls(s0=float(knots[0]), h=float(knots[1] - knots[0]), coef=_natural_spline(pts, knots[1] - knots[0]))
        inside = (t >= lo - spacing) & (t <= hi + spacing)
        if _uniformly_sampled(P, seg, spacing) and inside.sum() >= 3:
            # Fast path: a polyline sampled at uniform arc length (cilqr_agent.agent.road's lanes) whose
            # chords match the arc to 1e-5 already gives the knots.
            pts = P[inside]
            h = float(np.mean(seg[inside[1:] & inside[:-1]]))
            return cls(s0=float(t[inside][0]), h=h, coef=_natural_spline(pts, h))
        # Chord-length spline through the vertices.
        through = CubicSpline(t, P, bc_type="not-a-knot")
        # Arc length of the interpolating spline, measured on a fine grid, then uniform resampling.
        fine_t = np.linspace(0.0, t[-1], max(200, 20 * len(P)))
        fine_p = through(fine_t)
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(fine_p, axis=0).T))])
        # Map the window (given on the polyline's chord length) onto the spline's arc length.
        a_lo, a_hi = np.interp([lo, hi], fine_t, arc)
        if not a_hi > a_lo:
            # The window lies between two fine samples that coincide (the tip of a hairpin): no arc
            # length is measured there, so widen it to one knot spacing as the chord window above.
            a_lo, a_hi = max(0.0, min(a_lo, arc[-1] - spacing)), min(arc[-1], max(a_hi, a_lo + spacing))
        knots_arc = np.linspace(a_lo, a_hi, max(1, int(np.ceil((a_hi - a_lo) / spacing))) + 1)
        pts = through(np.interp(knots_arc, arc, fine_t))
        h = float(knots_arc[1] - knots_arc[0])
        return cls(s0=float(knots_arc[0]), h=h, coef=_natural_spline(pts, h))

    def position(self, s: float) -> np.ndarray:
        """Point ``c(s)`` [m]."""
        x, y, *_ = _eval(self.s0, self.h, self.coef, float(s))
        return np.array([x, y])

    def heading(self, s: float) -> float:
        """Tangent heading at ``s`` [rad]."""
        _, _, dx, dy, _, _ = _eval(self.s0, self.h, self.coef, float(s))
        return float(np.arctan2(dy, dx))

    def curvature(self, s: float) -> float:
        """Signed curvature ``kappa`` at ``s`` [1/m], positive where the curve turns left."""
        _, _, dx, dy, ddx, ddy = _eval(self.s0, self.h, self.coef, float(s))
        return float((dx * ddy - dy * ddx) / max(np.hypot(dx, dy), 1e-12) ** 3)

    def max_curvature(self, s_from: float | None = None, s_to: float | None = None) -> float:
        """Largest ``|kappa|`` [1/m] of the curve between two arc lengths (the whole curve by default)."""
        K = self.coef.shape[0]
        i0 = 0 if s_from is None else int(min(max((s_from - self.s0) // self.h, 0), K - 1))
        i1 = K if s_to is None else int(min(max((s_to - self.s0) // self.h + 1, i0 + 1), K))
        return _max_curvature(self.coef, self.h, i0, i1)

    def project(self, xy, s_guess: float = np.nan) -> tuple[float, float, float]:
        """``(s, d, theta_r)``: arc length, signed lateral offset (left positive) and tangent heading."""
        s, d, th, _, _ = project(self.s0, self.h, self.coef, float(xy[0]), float(xy[1]), float(s_guess))
        return s, d, th


def locate_on_polyline(polyline, xy) -> tuple[float, float]:
    """``(s, d)``: arc length along a polyline ``(M, 2)`` of the point closest to ``xy``, and the signed
    lateral offset (left positive) of ``xy`` from it [m]. Used to place windows, not inside the solver."""
    s, d, _ = project_on_polyline(polyline, xy)
    return s, d


def project_on_polyline(polyline, xy) -> tuple[float, float, np.ndarray]:
    """``(s, d, foot)``: as :func:`locate_on_polyline`, with the closest point itself ``(2,)`` [m] (NaNs for a
    non-finite ``xy``); the first of equally close segments wins."""
    P = np.ascontiguousarray(polyline, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] < 2 or P.shape[1] != 2:
        raise ValueError(f"a polyline has shape (M >= 2, 2); got {P.shape}")
    x, y = (float(v) for v in np.asarray(xy, dtype=np.float64))
    if not (np.isfinite(x) and np.isfinite(y)):
        return np.nan, np.nan, np.full(2, np.nan)
    s, d, fx, fy = _project_kernel(P, x, y)
    return s, d, np.array([fx, fy])


@njit
def _project_kernel(P, px, py):
    best, best_i, best_u = np.inf, 0, 0.0
    for i in range(P.shape[0] - 1):
        dist2, u, _ = _to_segment(P, i, px, py)
        if dist2 < best:
            best, best_i, best_u = dist2, i, u
    arc = 0.0  # the arc length to the segment's start, summed in order (as np.cumsum would)
    for i in range(best_i):
        arc += np.sqrt(_to_segment(P, i, px, py)[2])
    ax, ay = P[best_i, 0], P[best_i, 1]
    bx, by = P[best_i + 1, 0] - ax, P[best_i + 1, 1] - ay
    seg = np.sqrt(bx * bx + by * by)
    cross = (bx * (py - ay) - by * (px - ax)) / (seg if seg > 0.0 else 1.0)
    return arc + best_u * seg, cross, ax + best_u * bx, ay + best_u * by


def points_on_polyline(polyline, s) -> tuple[np.ndarray, np.ndarray]:
    """The points ``(..., 2)`` at arc lengths ``s`` along a polyline ``(M, 2)`` and the headings of their segments
    [rad]; beyond either end the end segment goes on straight."""
    P = np.ascontiguousarray(polyline, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] < 2 or P.shape[1] != 2:
        raise ValueError(f"a polyline has shape (M >= 2, 2); got {P.shape}")
    s = np.asarray(s, dtype=np.float64)
    xy, along = _points_on_polyline(P, np.ascontiguousarray(s.reshape(-1)))
    # The headings with numpy's arctan2 (numba's may round differently).
    return xy.reshape(s.shape + (2,)), np.arctan2(along[:, 1], along[:, 0]).reshape(s.shape)


@njit
def _points_on_polyline(P, s):
    """The points at arc lengths ``s`` and their segments' vectors (each ``(K, 2)``)."""
    n_seg = P.shape[0] - 1
    cum = np.zeros(n_seg + 1)  # np.cumsum of np.hypot of the segments, in order
    for i in range(n_seg):
        cum[i + 1] = cum[i] + np.hypot(P[i + 1, 0] - P[i, 0], P[i + 1, 1] - P[i, 1])
    xy, along = np.empty((s.shape[0], 2)), np.empty((s.shape[0], 2))
    for q in range(s.shape[0]):
        # np.searchsorted(cum, s, side="right"): the first knot beyond s (a NaN sorts after every knot)
        lo, hi = 0, n_seg + 1
        if s[q] != s[q]:
            lo = n_seg + 1
        while lo < hi:
            mid = (lo + hi) // 2
            if cum[mid] <= s[q]:
                lo = mid + 1
            else:
                hi = mid
        i = min(max(lo - 1, 0), n_seg - 1)
        bx, by = P[i + 1, 0] - P[i, 0], P[i + 1, 1] - P[i, 1]
        length = np.hypot(bx, by)
        u = (s[q] - cum[i]) / (length if length > 0 else 1.0)
        xy[q, 0], xy[q, 1] = P[i, 0] + u * bx, P[i, 1] + u * by
        along[q, 0], along[q, 1] = bx, by
    return xy, along


FRENET_BLOCK = 16  # polyline segments per bounding box of the nearest-segment search
# A block is skipped only when its box is farther than the bound by more than rounding could account for.
FRENET_SKIP_FACTOR = 1.0 + 1e-9
FRENET_SKIP_MARGIN = 1e-6  # [m^2]


@njit
def _frenet_kernel(P, points, s, d):
    """For each point, the first segment of ``P`` at the least distance (a scan of all segments in order),
    skipping blocks of ``FRENET_BLOCK`` segments whose bounding box lies farther than some segment already
    measured (those of the block whose box is nearest): such a block holds no nearest segment, so the result is
    the full scan's."""
    n_seg = P.shape[0] - 1
    cum = np.zeros(max(n_seg + 1, 1))  # arc length at each vertex: np.cumsum of np.hypot of the segments, in order
    for i in range(n_seg):
        cum[i + 1] = cum[i] + np.hypot(P[i + 1, 0] - P[i, 0], P[i + 1, 1] - P[i, 1])
    n_blocks = (n_seg + FRENET_BLOCK - 1) // FRENET_BLOCK
    box = np.empty((n_blocks, 4))  # x_min, x_max, y_min, y_max of each block's vertices
    for b in range(n_blocks):
        i0, i1 = b * FRENET_BLOCK, min((b + 1) * FRENET_BLOCK, n_seg)
        box[b, 0], box[b, 1] = P[i0, 0], P[i0, 0]
        box[b, 2], box[b, 3] = P[i0, 1], P[i0, 1]
        for i in range(i0 + 1, i1 + 1):
            box[b, 0], box[b, 1] = min(box[b, 0], P[i, 0]), max(box[b, 1], P[i, 0])
            box[b, 2], box[b, 3] = min(box[b, 2], P[i, 1]), max(box[b, 3], P[i, 1])
    to_box = np.empty(n_blocks)
    for q in range(points.shape[0]):
        px, py = points[q, 0], points[q, 1]
        nearest_box = 0
        for b in range(n_blocks):
            gx = max(box[b, 0] - px, px - box[b, 1], 0.0)
            gy = max(box[b, 2] - py, py - box[b, 3], 0.0)
            to_box[b] = gx * gx + gy * gy
            if to_box[b] < to_box[nearest_box]:
                nearest_box = b
        bound = np.inf
        for i in range(nearest_box * FRENET_BLOCK, min((nearest_box + 1) * FRENET_BLOCK, n_seg)):
            bound = min(bound, _to_segment(P, i, px, py)[0] * FRENET_SKIP_FACTOR + FRENET_SKIP_MARGIN)
        best, best_s, best_d = np.inf, 0.0, 0.0
        for b in range(n_blocks):
            if to_box[b] > bound:
                continue
            for i in range(b * FRENET_BLOCK, min((b + 1) * FRENET_BLOCK, n_seg)):
                dist2, u, length2 = _to_segment(P, i, px, py)
                if dist2 < best:
                    ax, ay = P[i, 0], P[i, 1]
                    bx, by = P[i + 1, 0] - ax, P[i + 1, 1] - ay
                    seg = np.sqrt(length2)
                    best = dist2
                    best_s = cum[i] + u * seg
                    best_d = (bx * (py - ay) - by * (px - ax)) / (seg if seg > 0.0 else 1.0)
        s[q], d[q] = best_s, best_d


@njit
def _to_segment(P, i, px, py):
    """``(dist2, u, length2)``: the squared distance of ``(px, py)`` from segment ``i`` of ``P``, the fraction
    along it of the nearest point, and the segment's squared length."""
    ax, ay = P[i, 0], P[i, 1]
    bx, by = P[i + 1, 0] - ax, P[i + 1, 1] - ay
    length2 = bx * bx + by * by
    u = ((px - ax) * bx + (py - ay) * by) / length2 if length2 > 0.0 else 0.0
    u = min(max(u, 0.0), 1.0)
    fx, fy = ax + u * bx - px, ay + u * by - py
    return fx * fx + fy * fy, u, length2


def frenet_on_polyline(polyline, points) -> tuple[np.ndarray, np.ndarray]:
    """``(s, d)`` of ``points: (..., 2)`` on ``polyline: (M, 2)``: the arc length of the nearest point [m] and
    the signed offset to the left of the line [m], each of shape ``points.shape[:-1]``."""
    P = np.ascontiguousarray(polyline, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    flat = np.ascontiguousarray(p.reshape(-1, 2))
    s, d = np.empty(len(flat)), np.empty(len(flat))
    _frenet_kernel(P, flat, s, d)
    return s.reshape(p.shape[:-1]), d.reshape(p.shape[:-1])
