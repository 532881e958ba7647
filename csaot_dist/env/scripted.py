"""A scripted "follow the target" tracker that uses privileged ground truth (the target's pose).

It drives along the trail of positions the target has been seen at (not straight at the target,
which would cut corners into buildings), with pure pursuit at one decision step's lookahead, and
holds ``distance`` metres behind it with a proportional speed law. It proves each map solvable and
is the reference driver for benchmarks and recordings. With the defaults (6 m) it tracks SingleTurn,
SimpleLoop and Complex for their whole maximum EL; on SharpLoop's 120-degree corners a 6 m gap is too
short to turn behind the target without meeting it (``distance=7`` tracks the whole 45 steps). It reads ``info["tracker_pose"]``,
``info["target_pose"]`` and ``obs["speed"]``, so it works with ``TrackingEnv`` and the parallel env.

``RouteFollower`` drives the target's route an arc-length gap behind it (the route teacher).
``CornerFollower``, a model-predictive follower that also knows the obstacles and tracks all four paper
maps, lives in ``env.corner_follower`` (importable from here too).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from csaot_dist.env.paths import Polyline
from csaot_dist.env.planar import segment_point_distance
from csaot_dist.env.spaces import NAV_BOUND
from csaot_dist.env.vehicles import WHEELBASE


class FollowTarget:
    """Privileged follower. ``act`` tries ``STEER_CANDIDATES`` wheel angles, predicts where each
    leaves the tracker after one decision step and where the target will be (extrapolating its last
    step's speed and turn rate), and picks the one that best keeps the target centred ahead while
    staying near the target's trail (the road it drove, which avoids corners and buildings)."""

    STEER_CANDIDATES = np.linspace(-NAV_BOUND, NAV_BOUND, 21)
    TRAIL_WEIGHT = 0.15  # rad of bearing error traded for one metre off the trail
    MARGIN = 1.5  # brake when the predicted gap falls this far below ``distance``

    def __init__(self, control_period: float = 1.0, distance: float = 6.0, gain: float = 0.5) -> None:
        self.period, self.distance, self.gain = control_period, distance, gain
        self.trail: list[tuple[float, float]] = []
        self._last: tuple[float, float, float] | None = None

    def reset(self) -> None:
        self.trail.clear()
        self._last = None

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
        """The navigation action (acceleration, steering; paper convention, + = right) for this step."""
        x, y, yaw = (float(v) for v in info["tracker_pose"])
        tx, ty, tyaw = (float(v) for v in info["target_pose"])
        speed, T = float(obs["speed"][0]), self.period
        v_t = w_t = 0.0
        if self._last is not None:
            lx, ly, lyaw = self._last
            v_t = math.hypot(tx - lx, ty - ly) / T
            w_t = math.remainder(tyaw - lyaw, math.tau) / T
        self._last = (tx, ty, tyaw)
        if not self.trail or math.hypot(tx - self.trail[-1][0], ty - self.trail[-1][1]) > 0.25:
            self.trail.append((tx, ty))
        del self.trail[:-12]  # the last dozen steps are all the road that matters

        # Where the target will be after this step (constant speed and turn rate).
        if abs(w_t) > 1e-3:
            px = tx + v_t / w_t * (math.sin(tyaw + w_t * T) - math.sin(tyaw))
            py = ty - v_t / w_t * (math.cos(tyaw + w_t * T) - math.cos(tyaw))
        else:
            px, py = tx + v_t * T * math.cos(tyaw), ty + v_t * T * math.sin(tyaw)

        gap = math.hypot(tx - x, ty - y)
        want = max(v_t + self.gain * (gap - self.distance), 0.0)
        accel = min(max((want - speed) / T, -NAV_BOUND), NAV_BOUND)

        road = np.array([*self.trail, (px, py)])
        steer_left, (ex, ey) = self._best_steer(road, (px, py), (x, y, yaw), speed, accel)
        if math.hypot(px - ex, py - ey) < self.distance - self.MARGIN:
            # The target is turning back across our way (a sharp corner): brake, and re-aim.
            accel = -NAV_BOUND
            steer_left, _ = self._best_steer(road, (px, py), (x, y, yaw), speed, accel)
        return np.array([accel, -steer_left], dtype=np.float32)

    def _best_steer(
        self,
        road: np.ndarray,
        target: tuple[float, float],
        pose: tuple[float, float, float],
        speed: float,
        accel: float,
    ) -> tuple[float, tuple[float, float]]:
        """(wheel angle, + = left; the tracker's position after the step) of the best candidate."""
        best, best_cost, best_end = 0.0, math.inf, (pose[0], pose[1])
        for steer_left in self.STEER_CANDIDATES:
            ex, ey, eyaw = _drive(*pose, speed, accel, float(steer_left), self.period)
            bearing = abs(math.remainder(math.atan2(target[1] - ey, target[0] - ex) - eyaw, math.tau))
            cost = bearing + self.TRAIL_WEIGHT * _distance_to_polyline(road, ex, ey)
            if cost < best_cost:
                best, best_cost, best_end = float(steer_left), cost, (ex, ey)
        return best, best_end


class RouteFollower:
    """Privileged follower that drives the target's own route, ``distance`` metres of arc behind it.

    It knows the route (the map spec's) and both poses: its speed law holds the gap along the route
    (not the straight-line gap, which shrinks on every bend), and each step it picks the wheel angle
    whose predicted pose after the step lies closest to the route point it should reach, heads along
    the route, and keeps the target's predicted position within ``fov`` rad of straight ahead. Made as
    a teacher for ``agents.teacher.kind: route``: under the evaluation randomisation it tracks
    SimpleLoop in 20 of 20 test episodes where ``FollowTarget`` tracks 15 (its straight-line speed law
    closes the gap on the loop's lobes and meets the target); on SharpLoop's 120-degree corners, which
    the target turns tighter than the tracker can, it loses the target (use ``FollowTarget`` there).
    """

    STEER_CANDIDATES = np.linspace(-NAV_BOUND, NAV_BOUND, 41)
    HEADING_LOOKAHEAD = 3.0  # metres of route ahead of the aim point that the heading term looks at

    def __init__(
        self,
        route: Polyline,
        control_period: float = 1.0,
        distance: float = 6.0,
        gain: float = 0.5,
        heading_weight: float = 1.0,
        bearing_weight: float = 2.0,
        fov: float = 0.45,
    ) -> None:
        self.route, self.period, self.distance, self.gain = route, control_period, distance, gain
        self.heading_weight, self.bearing_weight, self.fov = heading_weight, bearing_weight, fov
        self.reset()

    def reset(self) -> None:
        self._seg_tracker: int | None = None
        self._seg_target: int | None = None
        self._s_target: float | None = None

    def _gap(self, s_target: float, s_tracker: float, x: float, y: float) -> float:
        r = self.route
        if r.loop:
            return (s_target - s_tracker) % r.length
        if s_tracker <= 0.0:  # behind an open route's start: add the way along the first segment's extension
            h, (x0, y0) = r.heading_at(0.0), r.points[0]
            return s_target + max(0.0, -((x - x0) * math.cos(h) + (y - y0) * math.sin(h)))
        return s_target - s_tracker

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
        r, T = self.route, self.period
        x, y, yaw = (float(v) for v in info["tracker_pose"])
        tx, ty = (float(v) for v in info["target_pose"][:2])
        speed = float(obs["speed"][0])
        if self._seg_target is None:  # an episode's first step (it may start along the route): the nearest
            self._seg_target, self._seg_tracker = r.nearest_segment(tx, ty), r.nearest_segment(x, y)
        self._seg_target, s_target = r.advance(self._seg_target, tx, ty)  # then forward only
        assert self._seg_tracker is not None  # set together with _seg_target
        self._seg_tracker, s_tracker = r.advance(self._seg_tracker, x, y)
        v_target = speed
        if self._s_target is not None:
            d = s_target - self._s_target
            v_target = (d % r.length if r.loop else d) / T
        self._s_target = s_target
        want = max(v_target + self.gain * (self._gap(s_target, s_tracker, x, y) - self.distance), 0.0)
        accel = min(max((want - speed) / T, -NAV_BOUND), NAV_BOUND)

        s_aim = s_tracker + 0.5 * (2 * speed + accel * T) * T  # where the route says we will be
        ax, ay = r.point_at(s_aim) if (r.loop or s_aim >= 0.0) else (None, None)
        hx, hy = r.point_at(s_aim + self.HEADING_LOOKAHEAD)
        px, py = r.point_at(s_target + v_target * T)  # the target after this step
        best, best_cost = 0.0, math.inf
        for steer_left in self.STEER_CANDIDATES:
            ex, ey, eyaw = _drive(x, y, yaw, speed, accel, float(steer_left), T)
            off_route = 0.0 if ax is None or ay is None else math.hypot(ax - ex, ay - ey)  # both None or neither
            heading = abs(math.remainder(math.atan2(hy - ey, hx - ex) - eyaw, math.tau))
            bearing = abs(math.remainder(math.atan2(py - ey, px - ex) - eyaw, math.tau))
            cost = off_route + self.heading_weight * heading + self.bearing_weight * max(0.0, bearing - self.fov)
            if cost < best_cost:
                best, best_cost = float(steer_left), cost
        return np.array([accel, -best], dtype=np.float32)


def _drive(
    x: float, y: float, yaw: float, v: float, a: float, steer_left: float, T: float, n: int = 8
) -> tuple[float, float, float]:
    """The tracker's pose after ``T`` s of the env's bicycle model (see ``vehicles``)."""
    dt = T / n
    k = math.tan(steer_left) / WHEELBASE
    for _ in range(n):
        v += a * dt
        yaw += v * k * dt
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
    return x, y, yaw


def _distance_to_polyline(points: np.ndarray, x: float, y: float) -> float:
    if len(points) == 1:
        return math.hypot(points[0, 0] - x, points[0, 1] - y)
    a, b = points[:-1], points[1:]
    return float(np.min(segment_point_distance(a[:, 0], a[:, 1], b[:, 0], b[:, 1], x, y, min_l2=1e-9)))


# CornerFollower's home is env.corner_follower; importable from here, as it was, for users' code.
from csaot_dist.env.corner_follower import MOVER_KNOWLEDGE, CornerFollower  # noqa: E402

__all__ = ["MOVER_KNOWLEDGE", "CornerFollower", "FollowTarget", "RouteFollower"]
