"""Cars as PyBullet rigid bodies, driven through their velocities (never teleported).

The world is flat, so gravity is off and there is no ground contact to simulate: a car is a box of
mass ``MASS`` that the physics engine integrates and that collides with everything else. Each
substep :meth:`Car.drive` sets the body's velocity from a kinematic bicycle model (no tyre slip):
forward speed ``v`` along the current heading and yaw rate ``v·tan(δ)/WHEELBASE`` for a front-wheel
angle ``δ`` (positive = left, counter-clockwise). The body's pose comes from the engine, so
contacts push it and the next command starts from wherever it ended up.

:class:`PathDriver` is the target's scripted controller: pure pursuit of a point ``LOOKAHEAD``
metres ahead on the route, at the route's cruise speed, braking to a stop at the end of an open route.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pybullet as p

from csaot_dist.env.paths import Polyline

LENGTH, WIDTH, HEIGHT = 3.6, 1.8, 1.4  # body box, metres
RADIUS = math.hypot(LENGTH / 2, WIDTH / 2)  # centre to a corner in the ground plane: how far a turn moves a point
CLEARANCE = 0.1  # gap between body and ground, so the box never touches the (visual) ground
WHEELBASE = 2.5
MASS = 1200.0


def yaw_of(quaternion: tuple[float, float, float, float]) -> float:
    x, y, z, w = quaternion
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@dataclass
class Pose:
    x: float
    y: float
    yaw: float


class Car:
    """One car body on a physics client, with the speed and steering it is driven at."""

    def __init__(self, client: int, rgba: tuple[float, float, float, float]) -> None:
        self.client = client
        half = [LENGTH / 2, WIDTH / 2, HEIGHT / 2]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
        # A darker cabin on the body makes the car's heading readable in the frames.
        cabin = [c * 0.55 for c in rgba[:3]] + [1.0]
        vis = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX, p.GEOM_BOX],
            halfExtents=[[LENGTH / 2, WIDTH / 2, HEIGHT * 0.3], [LENGTH * 0.28, WIDTH * 0.45, HEIGHT * 0.2]],
            rgbaColors=[list(rgba), cabin],
            visualFramePositions=[[0, 0, -HEIGHT * 0.2], [-LENGTH * 0.08, 0, HEIGHT * 0.3]],
            physicsClientId=client,
        )
        self.body = p.createMultiBody(MASS, col, vis, [0, 0, self.z], physicsClientId=client)
        # No damping: the commanded velocity is the velocity until something is hit.
        p.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
        self.speed = 0.0
        self.steer = 0.0

    @property
    def z(self) -> float:
        return CLEARANCE + HEIGHT / 2

    def reset(self, x: float, y: float, yaw: float, speed: float) -> None:
        orn = p.getQuaternionFromEuler([0.0, 0.0, yaw])
        p.resetBasePositionAndOrientation(self.body, [x, y, self.z], orn, physicsClientId=self.client)
        self.drive(speed, 0.0, Pose(x, y, yaw))

    def place(self, x: float, y: float, yaw: float) -> None:
        """Move the body to a pose without touching its commanded speed and steering."""
        orn = p.getQuaternionFromEuler([0.0, 0.0, yaw])
        p.resetBasePositionAndOrientation(self.body, [x, y, self.z], orn, physicsClientId=self.client)

    def pose(self) -> Pose:
        pos, orn = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        return Pose(pos[0], pos[1], yaw_of(orn))

    def drive(self, speed: float, steer: float, pose: Pose) -> None:
        """Set the body, now at ``pose``, moving at ``speed`` (m/s, signed) with wheel angle ``steer`` (rad, + = left)."""
        self.speed, self.steer = speed, steer
        p.resetBaseVelocity(
            self.body,
            linearVelocity=[speed * math.cos(pose.yaw), speed * math.sin(pose.yaw), 0.0],
            angularVelocity=[0.0, 0.0, speed * math.tan(steer) / WHEELBASE],
            physicsClientId=self.client,
        )


class PathDriver:
    """Scripted target: pure pursuit along a route at constant speed."""

    LOOKAHEAD = 3.0  # metres; about one car length keeps sharp corners tight without oscillation
    MAX_STEER = 0.9  # rad; the target turns tighter than the tracker (0.5 rad), as a lead car may
    BRAKE = 0.4  # m/s² to stop at the end of an open route: gentler than the tracker can brake (0.5)

    def __init__(self, car: Car, route: Polyline, speed: float) -> None:
        self.car, self.route, self.cruise = car, route, speed
        self.segment, self.progress = 0, 0.0

    def reset(self, speed: float | None = None, start: float = 0.0) -> None:
        """To arc length ``start`` of the route (0: its start), cruising at ``speed`` m/s from now on
        (None: the speed it has)."""
        if speed is not None:
            self.cruise = speed
        self.progress = self.route.wrap(start)
        self.segment = self.route.segment_at(self.progress)
        x, y = self.route.point_at(self.progress)
        self.car.reset(x, y, self.route.heading_at(self.progress), self.cruise)

    def drive(self) -> None:
        pose = self.car.pose()
        self.car.drive(*self.command(pose.x, pose.y, pose.yaw), pose)

    def command(self, x: float, y: float, yaw: float) -> tuple[float, float]:
        """(speed m/s, wheel angle rad) for the target now at (x, y, yaw); advances its route progress."""
        route = self.route
        self.segment, self.progress = route.advance(self.segment, x, y)
        speed = self.cruise
        if not route.loop:
            # v² = 2·a·d: the speed from which the car stops exactly at the route's end.
            remaining = route.length - self.progress
            speed = min(speed, math.sqrt(2.0 * self.BRAKE * max(remaining - 0.5, 0.0)))
        cx, cy = route.point_at(self.progress + self.LOOKAHEAD)
        dx, dy = cx - x, cy - y
        steer = math.atan2(2.0 * WHEELBASE * math.sin(math.atan2(dy, dx) - yaw), max(math.hypot(dx, dy), 1e-6))
        m = self.MAX_STEER
        return speed, (-m if steer < -m else (m if steer > m else steer))
