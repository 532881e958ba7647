"""A horizontal ring of LIDAR rays (``rayTestBatch``) on the tracker: the nearest-obstacle distance, and
every ray's range (``Lidar.ranges``)."""

from __future__ import annotations

import numpy as np
import pybullet as p


class Lidar:
    HEIGHT = 0.8  # metres above ground: below every obstacle's top, above the (visual-only) ground

    def __init__(self, client: int, n_rays: int, max_range: float) -> None:
        self.client, self.range = client, max_range
        self._angles = np.linspace(0.0, 2 * np.pi, n_rays, endpoint=False)
        self._buf_from = np.zeros((n_rays, 3))
        self._buf_to = np.zeros((n_rays, 3))
        # The last scan per ray, as a fraction of the range (1: no hit), ray 0 straight ahead, then
        # counter-clockwise: the tracker's own sensor, observed when EnvConfig.lidar_observation is on.
        self.ranges = np.ones(n_rays, np.float32)

    def scan(self, x: float, y: float, yaw: float) -> float:
        """Nearest hit (m, from the tracker's centre); ``range`` if none.

        The rays start inside the tracker's own box, which Bullet does not report as a hit.
        """
        a = self._angles + yaw
        self._buf_from[:] = (x, y, self.HEIGHT)
        self._buf_to[:, 0] = x + self.range * np.cos(a)
        self._buf_to[:, 1] = y + self.range * np.sin(a)
        self._buf_to[:, 2] = self.HEIGHT
        hits = p.rayTestBatch(self._buf_from, self._buf_to, physicsClientId=self.client)
        nearest = 1.0
        for i, (uid, _, fraction, _, _) in enumerate(hits):
            f = fraction if uid >= 0 else 1.0
            self.ranges[i] = f
            if f < nearest:
                nearest = f
        return nearest * self.range
