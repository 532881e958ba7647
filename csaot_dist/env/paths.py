"""Polylines parametrised by arc length: the target's route and the dynamic obstacles' beats.

A path is a list of 2-D waypoints. ``loop=True`` closes it (last point back to the first), so a
two-point loop is a back-and-forth beat; ``loop=False`` ends at the last point.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

import numpy as np


class Polyline:
    """Waypoints with cumulative arc length, for point-at-distance and progress tracking."""

    def __init__(self, points: Sequence[Sequence[float]], loop: bool) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if loop:
            pts = np.vstack([pts, pts[:1]])
        seg = np.diff(pts, axis=0)
        keep = np.concatenate([[True], np.hypot(seg[:, 0], seg[:, 1]) > 1e-9])
        self.points = pts[keep]  # repeated waypoints would make zero-length segments
        self.loop = loop
        seg_len = np.hypot(*np.diff(self.points, axis=0).T)
        self.cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        self.length = float(self.cum[-1])
        # Python lists: the per-substep lookups are scalar work where numpy's call overhead dominates.
        self._pts: list[list[float]] = self.points.tolist()
        self._cum: list[float] = self.cum.tolist()
        self.n_segments = len(self._pts) - 1
        # Per segment (x0, y0, dx, dy, dx²+dy², length): what every projection and lookup reads.
        self._seg = [
            (x0, y0, x1 - x0, y1 - y0, (x1 - x0) ** 2 + (y1 - y0) ** 2, self._cum[i + 1] - self._cum[i])
            for i, ((x0, y0), (x1, y1)) in enumerate(zip(self._pts, self._pts[1:]))
        ]

    def wrap(self, s: float) -> float:
        """Arc length folded into the path: modulo the length on loops, clamped on open paths."""
        if self.loop:
            return s % self.length
        return min(max(s, 0.0), self.length)

    def _segment(self, s: float) -> int:
        i = bisect.bisect_right(self._cum, s) - 1
        return 0 if i < 0 else (i if i < self.n_segments else self.n_segments - 1)

    def nearest_segment(self, x: float, y: float) -> int:
        """Index of the segment closest to (x, y): where a follower joins the path (then :meth:`advance`)."""
        return min(range(self.n_segments), key=lambda i: self._project(i, x, y)[1])

    def segment_at(self, s: float) -> int:
        """Index of the segment under arc length ``s`` (wrapped or clamped), for :meth:`advance`."""
        return self._segment(self.wrap(s))

    def point_at(self, s: float) -> tuple[float, float]:
        """The point at arc length ``s`` (wrapped or clamped, see :meth:`wrap`)."""
        s = self.wrap(s)
        i = self._segment(s)
        x0, y0, dx, dy, _, length = self._seg[i]
        f = (s - self._cum[i]) / length
        return x0 + f * dx, y0 + f * dy

    def heading_at(self, s: float) -> float:
        """Direction (rad) of the segment under arc length ``s``."""
        i = self._segment(self.wrap(s))
        (x0, y0), (x1, y1) = self._pts[i], self._pts[i + 1]
        return math.atan2(y1 - y0, x1 - x0)

    def _project(self, segment: int, x: float, y: float) -> tuple[float, float]:
        """(Clamped fraction along ``segment``, squared distance) of the closest point to (x, y)."""
        x0, y0, dx, dy, len2, _ = self._seg[segment]
        f = ((x - x0) * dx + (y - y0) * dy) / len2
        f = 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)  # min/max, without their call overhead
        return f, (x0 + f * dx - x) ** 2 + (y0 + f * dy - y) ** 2

    def _next(self, segment: int) -> int | None:
        if segment + 1 < self.n_segments:
            return segment + 1
        return 0 if self.loop else None

    def advance(self, segment: int, x: float, y: float) -> tuple[int, float]:
        """Progress of a follower at (x, y) that was on ``segment``: (new segment, arc length).

        Progress moves forward segment by segment, to the next one as soon as that is the closer
        (a car cutting a sharp corner never reaches the end of the incoming segment), and never by
        a global nearest-point search, so a self-crossing figure-eight does not jump branches.
        """
        # _project and _next inlined: this runs once per physics substep for the target.
        seg, n, loop = self._seg, self.n_segments, self.loop
        x0, y0, dx, dy, len2, length = seg[segment]
        f = ((x - x0) * dx + (y - y0) * dy) / len2
        f = 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)
        d = (x0 + f * dx - x) ** 2 + (y0 + f * dy - y) ** 2
        for _ in range(n):  # bounded; a closed path cannot advance forever
            if segment + 1 < n:
                nxt = segment + 1
            elif loop:
                nxt = 0
            else:
                break
            x0, y0, dx, dy, len2, length1 = seg[nxt]
            f1 = ((x - x0) * dx + (y - y0) * dy) / len2
            f1 = 0.0 if f1 < 0.0 else (1.0 if f1 > 1.0 else f1)
            d1 = (x0 + f1 * dx - x) ** 2 + (y0 + f1 * dy - y) ** 2
            if d1 > d and f < 1.0:
                break
            segment, f, d, length = nxt, f1, d1, length1
        return segment, self._cum[segment] + f * length

    def min_distance(self, x: float, y: float) -> float:
        """Distance from (x, y) to the whole path (for clearance checks)."""
        a, b = self.points[:-1], self.points[1:]
        d = b - a
        f = np.clip(((np.array([x, y]) - a) * d).sum(axis=1) / (d**2).sum(axis=1), 0.0, 1.0)
        closest = a + f[:, None] * d
        return float(np.min(np.hypot(closest[:, 0] - x, closest[:, 1] - y)))

    def turn_angles(self) -> np.ndarray:
        """Absolute heading change (rad) at each interior vertex (and at the seam of a loop)."""
        seg = np.diff(self.points, axis=0)
        h = np.arctan2(seg[:, 1], seg[:, 0])
        if self.loop:
            h = np.concatenate([h, h[:1]])
        return np.abs((np.diff(h) + np.pi) % (2 * np.pi) - np.pi)


def crossings(a: Polyline, b: Polyline) -> list[tuple[float, float]]:
    """Every point where ``a`` and ``b`` cross, as (arc length along ``a``, arc length along ``b``),
    in ``a``'s order: where a dynamic obstacle's beat crosses the target's route (a two-point beat
    crosses twice per lap, once each way)."""
    out = []
    for i in range(a.n_segments):
        x0, y0, dx, dy, _, la = a._seg[i]
        for j in range(b.n_segments):
            u0, v0, du, dv, _, lb = b._seg[j]
            den = dx * dv - dy * du
            if abs(den) < 1e-12:  # parallel segments: no single crossing point
                continue
            t = ((u0 - x0) * dv - (v0 - y0) * du) / den  # fraction along a's segment
            w = ((u0 - x0) * dy - (v0 - y0) * dx) / den  # fraction along b's segment
            if 0.0 <= t < 1.0 and 0.0 <= w < 1.0:
                out.append((a._cum[i] + t * la, b._cum[j] + w * lb))
    return sorted(out)
