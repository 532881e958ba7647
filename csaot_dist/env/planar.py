"""Planar geometry for the scripted planners (``env.corner_follower``): distances to segments and oriented
boxes, sight lines through boxes, a grid-sampled distance field, and the two obstacle costs the planner
scores its rollouts with. Pure numpy; every function broadcasts over arrays of points."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

Disc = tuple[float, float, float]  # x, y, radius
Box = tuple[float, float, float, float, float]  # x, y, yaw, half length, half width


def footprints(static_obstacles: Any) -> tuple[list[Disc], list[Box]]:
    """The static obstacles (map spec entries) as discs (x, y, r) and boxes (x, y, yaw, half length, half width)."""
    discs = [(o.position[0], o.position[1], o.size[0]) for o in static_obstacles if o.shape == "cylinder"]
    boxes = [
        (o.position[0], o.position[1], o.yaw, o.size[0] / 2, o.size[1] / 2)
        for o in static_obstacles
        if o.shape == "box"
    ]
    return discs, boxes


def norm(dx: Any, dy: Any) -> Any:
    """sqrt(dx² + dy²): np.hypot guards against overflow that metre-scale coordinates never reach, at ten
    times the cost on the rollouts' arrays."""
    return np.sqrt(dx * dx + dy * dy)


def segment_point_distance(ax: Any, ay: Any, bx: Any, by: Any, px: Any, py: Any, min_l2: float = 1e-12) -> np.ndarray:
    """Distance from points (px, py) to segments a-b (numpy broadcasting); ``min_l2`` floors a segment's
    squared length (a zero-length segment is its point)."""
    dx, dy = bx - ax, by - ay
    l2 = np.maximum(dx * dx + dy * dy, min_l2)
    f = np.clip(((px - ax) * dx + (py - ay) * dy) / l2, 0.0, 1.0)
    return norm(ax + f * dx - px, ay + f * dy - py)


def box_distance(px: Any, py: Any, ox: float, oy: float, oyaw: float, hl: float, hw: float) -> np.ndarray:
    """Distance from points to an oriented rectangle (centre, yaw, half length, half width); 0 inside."""
    c, s = math.cos(oyaw), math.sin(oyaw)
    dx, dy = px - ox, py - oy
    u, v = dx * c + dy * s, -dx * s + dy * c
    return norm(np.maximum(np.abs(u) - hl, 0.0), np.maximum(np.abs(v) - hw, 0.0))


def segment_hits_box(
    ax: Any, ay: Any, bx: Any, by: Any, ox: float, oy: float, oyaw: float, hl: float, hw: float
) -> np.ndarray:
    """Whether segments a-b cross an oriented rectangle (slab test in the rectangle's frame)."""
    c, s = math.cos(oyaw), math.sin(oyaw)
    au, av = (ax - ox) * c + (ay - oy) * s, -(ax - ox) * s + (ay - oy) * c
    bu, bv = (bx - ox) * c + (by - oy) * s, -(bx - ox) * s + (by - oy) * c
    lo, hi = np.zeros(np.broadcast(au, bu).shape), np.ones(np.broadcast(au, bu).shape)
    for p0, p1, h in ((au, bu, hl), (av, bv, hw)):
        d = p1 - p0
        small = np.abs(d) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (-h - p0) / d, (h - p0) / d
        tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
        inside = np.abs(p0) <= h
        tmin = np.where(small, np.where(inside, 0.0, 2.0), tmin)
        tmax = np.where(small, np.where(inside, 1.0, -1.0), tmax)
        lo, hi = np.maximum(lo, tmin), np.minimum(hi, tmax)
    return lo <= hi


class DistanceField:
    """A scalar function of the plane sampled on a grid, read back with bilinear interpolation (points
    outside the grid read its nearest edge): the per-sample distance lookups of the rollouts."""

    def __init__(self, fn: Any, lo: tuple[float, float], hi: tuple[float, float], cell: float) -> None:
        self.x0, self.y0, self.cell = lo[0], lo[1], cell
        nx, ny = int(math.ceil((hi[0] - lo[0]) / cell)) + 1, int(math.ceil((hi[1] - lo[1]) / cell)) + 1
        gx, gy = np.meshgrid(self.x0 + cell * np.arange(nx), self.y0 + cell * np.arange(ny))
        # (ny, nx); float32 halves what each map's teacher keeps (the generalist holds hundreds of maps)
        # and is far finer than the 0.6 m obstacle margin it is read against.
        self.values = fn(gx, gy).astype(np.float32)
        self.nx, self.ny = nx, ny

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        # np.minimum/np.maximum rather than np.clip: the same values, less call overhead (the rollouts' hot path).
        u = np.minimum(np.maximum((x - self.x0) / self.cell, 0.0), self.nx - 1.000001)
        v = np.minimum(np.maximum((y - self.y0) / self.cell, 0.0), self.ny - 1.000001)
        i, j = u.astype(np.intp), v.astype(np.intp)
        fu, fv = u - i, v - j
        gu = 1 - fu
        g, k = self.values.ravel(), j * self.nx + i  # flat indices: one gather per corner, no fancy 2-D indexing
        top = g.take(k) * gu + g.take(k + 1) * fu
        bottom = g.take(k + self.nx) * gu + g.take(k + self.nx + 1) * fu
        return top * (1 - fv) + bottom * fv


def body_violations(
    X: np.ndarray,
    Y: np.ndarray,
    YAW: np.ndarray,
    *,
    circles: Sequence[float],
    limit: float,
    origin: tuple[float, float],
    reach: float,
    static: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
    movers: list[tuple[np.ndarray, float]],
) -> tuple[np.ndarray, np.ndarray]:
    """Per rollout (row of the (N, S) poses): the summed metres by which the body's discs (centred
    ``circles`` metres along its axis) come within ``limit`` of an obstacle: the ``static`` distance field,
    and each mover's (S, 2) positions with its radius. ``reach`` bounds how far any rollout's body gets
    from ``origin`` (an obstacle beyond it is skipped). Returns (the static obstacles' share, the total):
    the first is, to the bit, the total without the movers (a mover-blind plan at no extra cost)."""
    N = X.shape[0]
    total = np.zeros(N)
    x0, y0 = origin
    # The centre disc at every sample; the other discs only where the centre is near an obstacle (they
    # lie ``|o|`` metres from it). Exact: a moving obstacle by the triangle inequality; the static field,
    # bilinear over a 1-Lipschitz distance, changes by at most sqrt(2) per metre.
    offsets = [o for o in circles if o != 0.0]
    far = max((abs(o) for o in offsets), default=0.0)

    def off_centre(near: np.ndarray, violation: Any) -> None:
        """Add the off-centre discs' violations at the samples ``near`` (N, S) marks; ``violation(cx,
        cy, samples)`` gets those discs' centres and each one's sample index (column)."""
        rows = np.flatnonzero(near.any(axis=1))
        if not len(rows):
            return
        sub = near[rows]
        samples = np.nonzero(sub)[1]  # in the order boolean indexing picks them
        xs, ys, yaws = X[rows][sub], Y[rows][sub], YAW[rows][sub]
        c, s = np.cos(yaws), np.sin(yaws)  # the costly part: only for the samples that need it
        for o in offsets:
            v = np.zeros(sub.shape)
            v[sub] = violation(xs + o * c, ys + o * s, samples)
            total[rows] += v.sum(axis=1)

    if static is not None and float(static(np.array(x0), np.array(y0))) < reach:
        centre = static(X, Y)
        total += np.maximum(limit - centre, 0.0).sum(axis=1)
        off_centre(
            centre < limit + math.sqrt(2.0) * far + 1e-3,
            lambda cx, cy, _samples: np.maximum(limit - static(cx, cy), 0.0),
        )
    static_only = total.copy()
    for pos, rad in movers:
        if float(np.min(norm(pos[:, 0] - x0, pos[:, 1] - y0))) - rad > reach:
            continue
        centre = norm(X - pos[None, :, 0], Y - pos[None, :, 1])
        total += np.maximum(limit + rad - centre, 0.0).sum(axis=1)

        def moving(cx: np.ndarray, cy: np.ndarray, samples: np.ndarray, rad: float = rad, pos=pos) -> np.ndarray:
            return np.maximum(limit + rad - norm(cx - pos[samples, 0], cy - pos[samples, 1]), 0.0)

        off_centre(centre < limit + rad + far, moving)
    return static_only, total


def sight_blocked(
    ex: np.ndarray,
    ey: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    *,
    discs: Sequence[Disc],
    boxes: Sequence[Box],
    origin: tuple[float, float],
    target: tuple[float, float],
    reach: float,
) -> np.ndarray:
    """1.0 where the sight line from an eye (ex, ey) to the target (gx, gy) crosses a static obstacle. Every
    sight line lies within ``reach`` of the segment from ``origin`` (the tracker now) to ``target`` (the
    target now): obstacles beyond it are skipped."""
    hit = np.zeros(np.broadcast(ex, gx).shape, dtype=bool)
    x0, y0 = origin
    lx, ly = target
    for ox, oy, rad in discs:
        if float(segment_point_distance(x0, y0, lx, ly, ox, oy)) - rad > reach:
            continue
        hit |= segment_point_distance(ex, ey, gx, gy, ox, oy) < rad
    for ox, oy, oyaw, hl, hw in boxes:
        if float(segment_point_distance(x0, y0, lx, ly, ox, oy)) - math.hypot(hl, hw) > reach:
            continue
        hit |= segment_hits_box(ex, ey, gx, gy, ox, oy, oyaw, hl, hw)
    return hit.astype(np.float64)
