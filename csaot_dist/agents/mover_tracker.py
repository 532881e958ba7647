"""The nearest moving obstacle from the LIDAR scans, with nothing learned: a detector of moving points and a
one-object tracker, one step at a time.

Why geometric: every learned estimator of the mover's state from the scans (an MLP, a convolution over the rays, a
scan history) learned the training maps' obstacles and was off by 1.2-1.8 m on unseen maps exactly at the evasion
steps (docs/results.md, the generalist, sessions 35-36); a static world explains every hit of a static obstacle from
the earlier scans, so what it cannot explain moved.

Detection. A hit of this scan is a *moving point* if it lies in the free space of one of the last ``scans`` scans
(that scan's ray through the point, and its ``neighbours`` on each side, passed beyond it by ``margin``: seen from
that scan's pose, the place was empty), or if it lies within ``vanish_link`` of a hit of the last scan that this
scan now sees through (a point that *vanished*: a mover walking away along a ray leaves no point in old free space,
but its old points are gone). Points within ``target_radius`` of the target's centre are dropped (the target car
moves too). The moving points are clustered (single linkage along the ring, ``cluster_link``); the nearest cluster
of at least ``min_points`` within ``near`` is the detection.

Tracking. One object, carried into each frame by the pose change and its velocity. A detection within ``gate`` of
the prediction updates it (velocity: its displacement over the step); a nearer new one replaces it (velocity from
the points it vanished from, else 0); a miss coasts for up to ``coast`` steps.

Poses come from ``odometry``: the cars are kinematic, so the car's observed speed, acceleration and steering give the
pose change of a decision step exactly (tested against the env). Positions are metres in the car's frame (x ahead,
y left), velocities the mover's world velocity in that frame (m/s), as ``env.truth``'s mover state before scaling.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MoverTrackerParams:
    """The detector's and the tracker's settings (measured on 300 generated maps at 180 rays, session 37)."""

    scans: int = 8  # old scans whose free space marks a hit as moving (more than 8: no gain)
    neighbours: int = 1  # rays on each side that must be free too: a corner grazed by an old ray is no evidence
    margin: float = 0.6  # m an old ray must have passed beyond a point
    vanish_link: float = 1.5  # m from a vanished point of the last scan (0: no vanish rule)
    cluster_link: float = 1.0  # m between neighbouring points of one cluster
    min_points: int = 1
    near: float = 12.0  # m: farther detections and tracks are not reported
    gate: float = 2.0  # m from the prediction for a detection to continue the track
    coast: int = 3  # steps a track is carried without a detection
    previous_link: float = 2.5  # m from a new detection to the vanished points that give its first velocity
    target_radius: float = 2.7  # m around the target's centre dropped (its heading unknown: a disk)


def odometry(
    speed: float,
    accel: float,
    steering: float,
    *,
    control_period: float,
    physics_hz: int,
    max_speed: float,
    wheelbase: float,
) -> np.ndarray:
    """The pose change of one decision step, (dx, dy, dyaw) of the new pose in the old pose's frame.

    ``speed``: the car's speed observed before the step; ``accel``, ``steering``: the command observed after it (the
    observation's steering is + = right; the bicycle model's front-wheel angle + = left). The substep loop of
    ``env.kinematic``: v = clip(v + a·dt), then x, y, yaw integrate v (semi-implicit Euler)."""
    dt = 1.0 / physics_hz
    substeps = round(control_period * physics_hz)
    x = y = yaw = 0.0
    v, k = float(speed), math.tan(-float(steering)) / wheelbase
    for _ in range(substeps):
        v = min(max(v + accel * dt, -max_speed), max_speed)
        x, y, yaw = x + v * math.cos(yaw) * dt, y + v * math.sin(yaw) * dt, yaw + v * k * dt
    return np.array([x, y, yaw])


def compose(pose: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``delta`` (a pose in ``pose``'s frame) in the frame ``pose`` is given in."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([pose[0] + c * delta[0] - s * delta[1], pose[1] + s * delta[0] + c * delta[1], pose[2] + delta[2]])


def relative(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """``p1`` in ``p0``'s frame."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    c, s = math.cos(p0[2]), math.sin(p0[2])
    return np.array([c * dx + s * dy, -s * dx + c * dy, p1[2] - p0[2]])


def transform(dp: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points of a frame whose pose in another frame is ``dp``, in that other frame."""
    c, s = math.cos(dp[2]), math.sin(dp[2])
    return np.stack([dp[0] + c * pts[:, 0] - s * pts[:, 1], dp[1] + s * pts[:, 0] + c * pts[:, 1]], 1)


def clusters(pts: np.ndarray, link: float) -> list[np.ndarray]:
    """Single-linkage clusters of points in ring order (neighbouring bearings), the ring closed."""
    if len(pts) == 0:
        return []
    pts = pts[np.argsort(np.arctan2(pts[:, 1], pts[:, 0]))]
    gaps = np.hypot(*(pts[1:] - pts[:-1]).T) >= link
    groups = np.split(pts, np.flatnonzero(gaps) + 1)
    if len(groups) > 1 and np.hypot(*(groups[0][0] - groups[-1][-1])) < link:
        groups[0] = np.concatenate([groups.pop(), groups[0]])
    return groups


NO_HIT = 0.999  # a ray reading at or above this share of the range hit nothing (env.lidar returns 1.0)


def scan_points(scan: np.ndarray, lidar_range: float, angles: np.ndarray) -> np.ndarray:
    """The hits of a scan (ranges / lidar range at ``angles``, the car's frame) as points, in ray order."""
    hit = scan < NO_HIT
    r = scan[hit] * lidar_range
    return np.stack([r * np.cos(angles[hit]), r * np.sin(angles[hit])], 1)


def target_from_view(
    box: np.ndarray, scan: np.ndarray, lidar_range: float, *, fov_deg: float, aspect: float, eye_ahead: float
) -> np.ndarray | None:
    """The target car's centre in the car's frame from its image box and this scan, or None.

    ``box``: the normalised image box (x_l, y_l, x_r, y_r) of a camera ``eye_ahead`` m ahead of the car's centre
    looking along its heading (vertical field of view ``fov_deg``, width/height ``aspect``): what a first layer
    estimates. The box's columns give the bearings from the eye; the nearest hit of the scan between them is the
    target's near face, and its centre lies half a car length (1.8 m) farther, on the bearing of the box's centre."""
    half = math.tan(math.radians(fov_deg) / 2.0) * aspect
    lo, hi = sorted((math.atan(-(2.0 * box[0] - 1.0) * half), math.atan(-(2.0 * box[2] - 1.0) * half)))
    n = len(scan)
    pts = scan_points(scan, lidar_range, np.linspace(0.0, 2 * np.pi, n, endpoint=False))
    px, py = pts[:, 0], pts[:, 1]
    b = np.arctan2(py, px - eye_ahead)
    pad = np.pi / n  # half a ray: a narrow box may fall between two rays
    inside = (px > eye_ahead) & (b >= lo - pad) & (b <= hi + pad)
    if not inside.any():
        return None
    d = float(np.hypot(px[inside] - eye_ahead, py[inside]).min()) + 1.8
    bearing = math.atan(-(box[0] + box[2] - 1.0) * half)  # the box's centre column
    return np.array([eye_ahead + d * math.cos(bearing), d * math.sin(bearing)])


class MoverTracker:
    """The nearest mover, step by step (module docstring). ``reset`` at every episode start."""

    def __init__(
        self, rays: int, lidar_range: float, control_period: float, params: MoverTrackerParams | None = None
    ) -> None:
        self.n, self.range, self.dt = rays, float(lidar_range), float(control_period)
        self.p = params or MoverTrackerParams()
        self._angles = np.linspace(0.0, 2 * np.pi, rays, endpoint=False)
        self.reset()

    def reset(self) -> None:
        self._scans: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max(1, self.p.scans))  # (scan, pose)
        self._pose = np.zeros(3)  # in the episode's odometry frame
        self._track: tuple[np.ndarray, np.ndarray, int] | None = None  # position, velocity, steps coasted

    def _hits(self, scan: np.ndarray) -> np.ndarray:
        return scan_points(scan, self.range, self._angles)

    def _in_free(self, pts: np.ndarray, old: np.ndarray, dp: np.ndarray) -> np.ndarray:
        """Which of ``pts`` (this frame) lie in ``old``'s free space; ``dp``: this pose in ``old``'s frame."""
        q = transform(dp, pts)
        k = np.round(np.remainder(np.arctan2(q[:, 1], q[:, 0]), 2 * np.pi) / (2 * np.pi / self.n)).astype(int)
        w = self.p.neighbours
        free = np.min(np.stack([old[(k + o) % self.n] for o in range(-w, w + 1)]), 0) * self.range
        return free > np.hypot(q[:, 0], q[:, 1]) + self.p.margin

    def _not_target(self, pts: np.ndarray, target: np.ndarray | None) -> np.ndarray:
        if target is None:
            return np.ones(len(pts), bool)
        return np.hypot(pts[:, 0] - target[0], pts[:, 1] - target[1]) > self.p.target_radius

    def _detect(
        self, scan: np.ndarray, target: np.ndarray | None, back: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The nearest moving cluster's centre and, if any, the centre of the vanished points near it (``back``: the
        last scan's pose in this frame)."""
        pts = self._hits(scan)
        pts = pts[self._not_target(pts, target)]
        if not len(pts):
            return None, None
        moving = np.zeros(len(pts), bool)
        for old, pose in self._scans:
            moving |= self._in_free(pts, old, relative(pose, self._pose))
        gone = np.zeros((0, 2))
        if self.p.vanish_link > 0:
            old_pts = self._hits(self._scans[-1][0])
            if len(old_pts):
                vanished = self._in_free(old_pts, scan, back)
                gone = transform(back, old_pts[vanished])
                gone = gone[self._not_target(gone, target)]
            if len(gone):
                near_gone = np.hypot(pts[:, None, 0] - gone[None, :, 0], pts[:, None, 1] - gone[None, :, 1]).min(1)
                moving |= near_gone < self.p.vanish_link
        centres = [c.mean(0) for c in clusters(pts[moving], self.p.cluster_link) if len(c) >= self.p.min_points]
        centres = [c for c in centres if np.hypot(*c) < self.p.near]
        if not centres:
            return None, None
        det = min(centres, key=lambda c: float(np.hypot(*c)))
        previous = None
        if len(gone):
            close = np.hypot(*(gone - det).T) < self.p.previous_link
            if close.any():
                previous = gone[close].mean(0)
        return det, previous

    def step(self, scan: np.ndarray, delta: np.ndarray | None, target: np.ndarray | None) -> np.ndarray:
        """One decision step: this scan (ranges / lidar range), the pose change since the last step (``odometry``;
        None on an episode's first step), the target's centre in the car's frame (``target_from_view``; None if
        unknown). Returns float32[5]: x, y, vx, vy and 1 where a mover is reported, zeros where none."""
        scan = np.asarray(scan, np.float64).reshape(-1)
        if len(scan) != self.n:
            raise ValueError(f"MoverTracker: a scan of {len(scan)} rays, built for {self.n}")
        if delta is None:
            self.reset()
        else:
            self._pose = compose(self._pose, np.asarray(delta, np.float64))
        back = relative(self._pose, self._scans[-1][1]) if self._scans else None  # the last pose in this frame
        det, previous = (None, None) if back is None else self._detect(scan, target, back)
        dt = self.dt
        first_velocity = np.zeros(2) if det is None or previous is None else (det - previous) / dt
        track = self._track
        if track is not None and back is not None:  # a track lives only where a last scan does
            pos0 = transform(back, track[0][None])[0]
            vel0 = transform(np.array([0.0, 0.0, back[2]]), track[1][None])[0]  # a velocity only turns
            pred = pos0 + vel0 * dt
            if det is not None and np.hypot(*(det - pred)) < self.p.gate:
                track = (det, (det - pos0) / dt, 0)
            elif det is not None and np.hypot(*det) < np.hypot(*pred):
                track = (det, first_velocity, 0)
            elif track[2] < self.p.coast:
                track = (pred, vel0, track[2] + 1)
            else:
                track = (det, first_velocity, 0) if det is not None else None
        elif det is not None:
            track = (det, first_velocity, 0)
        self._track = track
        self._scans.append((scan, self._pose.copy()))
        if track is None or np.hypot(*track[0]) >= self.p.near:
            return np.zeros(5, np.float32)
        return np.array([*track[0], *track[1], 1.0], np.float32)
