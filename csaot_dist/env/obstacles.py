"""Static and dynamic obstacles from the map spec.

Obstacles are static bodies (mass 0): nothing pushes them, and the tracker colliding with one is
detected by the engine. A dynamic obstacle is moved kinematically along its own path at its speed
(:meth:`DynamicObstacle.move`): it is scenery that moves, not a vehicle, so placing it each
substep is the honest model of a body whose motion nothing can disturb.
"""

from __future__ import annotations

import math

import pybullet as p

from csaot_dist.env.map_spec import DynamicObstacleSpec, StaticObstacleSpec
from csaot_dist.env.paths import Polyline

STATIC_RGBA = (0.55, 0.55, 0.6, 1.0)
DYNAMIC_RGBA = (0.95, 0.65, 0.1, 1.0)


def _shapes(client: int, shape: str, size: list[float], rgba: tuple[float, ...]) -> tuple[int, int, float]:
    """(collision shape, visual shape, height) for a box [l, w, h] or a cylinder [r, h]."""
    if shape == "box":
        half = [size[0] / 2, size[1] / 2, size[2] / 2]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client)
        return col, vis, size[2]
    radius, height = size
    col = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=client)
    vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=rgba, physicsClientId=client)
    return col, vis, height


def create_static(client: int, spec: StaticObstacleSpec) -> int:
    col, vis, height = _shapes(client, spec.shape, spec.size, STATIC_RGBA)
    orn = p.getQuaternionFromEuler([0.0, 0.0, spec.yaw])
    return p.createMultiBody(0.0, col, vis, [*spec.position, height / 2], orn, physicsClientId=client)


class DynamicObstacle:
    def __init__(self, client: int, spec: DynamicObstacleSpec) -> None:
        self.client = client
        self.route = Polyline(spec.path, spec.loop)
        self.speed = spec.speed
        col, vis, height = _shapes(client, spec.shape, spec.size, DYNAMIC_RGBA)
        self.z = height / 2
        # Centre to the farthest point in the ground plane: bounds how far a turn of the body moves any point.
        self.radius = math.hypot(spec.size[0] / 2, spec.size[1] / 2) if spec.shape == "box" else spec.size[0]
        self.body = p.createMultiBody(0.0, col, vis, [0, 0, self.z], physicsClientId=client)
        self.distance = 0.0

    def reset(self, distance: float = 0.0) -> None:
        """Place the obstacle ``distance`` metres along its path (its phase)."""
        self.distance = distance
        self.move(0.0)

    def move(self, dt: float) -> None:
        """Advance ``dt`` seconds along the path (stopping at the end of an open one), facing along it."""
        self.distance += self.speed * dt
        self.place()

    def pose(self) -> tuple[float, float, float]:
        """(x, y, heading) at the current distance along the path."""
        x, y = self.route.point_at(self.distance)
        return x, y, self.route.heading_at(self.distance)

    def place(self) -> None:
        """Put the body where its distance along the path says."""
        x, y, heading = self.pose()
        orn = p.getQuaternionFromEuler([0.0, 0.0, heading])
        p.resetBasePositionAndOrientation(self.body, [x, y, self.z], orn, physicsClientId=self.client)
