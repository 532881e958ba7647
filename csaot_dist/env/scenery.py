"""Visual-only scenery: the ground and the road along the target's route.

Neither has a collision shape (the world is flat and gravity is off, see ``vehicles``), so they
cost nothing in physics, are never hit by LIDAR rays and never count as a collision. The road
gives the camera the texture a driver sees: where the route goes and how fast the ground moves.
"""

from __future__ import annotations

import numpy as np
import pybullet as p

from csaot_dist.env.paths import Polyline

GROUND_RGBA = (0.42, 0.55, 0.35, 1.0)
ROAD_RGBA = (0.25, 0.25, 0.27, 1.0)
ROAD_WIDTH = 6.0
# The road's top sits this far above the ground's: enough depth separation for OpenGL (EGL) at range.
ROAD_HEIGHT, ROAD_THICKNESS = 0.02, 0.01


def create_ground(client: int, half_size: float) -> int:
    vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=[half_size, half_size, 0.01], rgbaColor=GROUND_RGBA, physicsClientId=client
    )
    return p.createMultiBody(0.0, -1, vis, [0, 0, -0.01], physicsClientId=client)


def create_road(client: int, route: Polyline, width: float = ROAD_WIDTH) -> int:
    """One body of flat boxes: one per route segment and a square of the road's width at every
    waypoint, turned to the corner's bisector, which fills the corner's joint (within ``width/2`` of
    the waypoint) and lines up with the road's edges on gentle bends. (Boxes, not a mesh: the EGL
    renderer cannot draw meshes given by vertices.)"""
    pts = route.points
    d = np.diff(pts, axis=0)
    seg_yaw = np.arctan2(d[:, 1], d[:, 0])
    incoming = np.concatenate([seg_yaw[:1], seg_yaw])  # the first waypoint's square follows the first segment
    outgoing = np.concatenate([seg_yaw, seg_yaw[-1:]])
    bisector = incoming + np.angle(np.exp(1j * (outgoing - incoming))) / 2
    half = [[np.hypot(*v) / 2, width / 2, ROAD_THICKNESS] for v in d] + [[width / 2, width / 2, ROAD_THICKNESS]] * len(
        pts
    )
    centres = [*((pts[:-1] + pts[1:]) / 2), *pts]
    vis = p.createVisualShapeArray(
        shapeTypes=[p.GEOM_BOX] * len(half),
        halfExtents=half,
        visualFramePositions=[[x, y, ROAD_HEIGHT] for x, y in centres],
        visualFrameOrientations=[p.getQuaternionFromEuler([0, 0, a]) for a in [*seg_yaw, *bisector]],
        physicsClientId=client,
    )
    body = p.createMultiBody(0.0, -1, vis, [0, 0, 0], physicsClientId=client)
    # Colour afterwards: createVisualShapeArray's rgbaColors crashes PyBullet 3.2.7 beyond a few shapes.
    p.changeVisualShape(body, -1, rgbaColor=ROAD_RGBA, physicsClientId=client)
    return body
