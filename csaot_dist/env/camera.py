"""The tracker's forward camera (RGB + segmentation) and the target's bounding box from the mask.

TinyRenderer (CPU) works everywhere. The EGL plugin renders on a GPU through OpenGL when it loads;
``renderer="auto"`` uses it if it does and falls back to TinyRenderer with a warning otherwise.
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Sequence

import numpy as np
import pybullet as p

log = logging.getLogger(__name__)

NEAR, FAR = 0.1, 150.0


def load_egl(client: int) -> int | None:
    """Load the EGL renderer plugin into ``client``; its plugin id, or None where it cannot load."""
    spec = importlib.util.find_spec("eglRenderer")
    if spec is None or spec.origin is None:
        return None
    plugin = p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=client)
    return plugin if plugin >= 0 else None


def choose_renderer(client: int, renderer: str) -> tuple[int, int | None]:
    """(PyBullet renderer flag, EGL plugin id or None) for ``renderer`` in tiny | egl | auto."""
    if renderer == "tiny":
        return p.ER_TINY_RENDERER, None
    plugin = load_egl(client)
    if plugin is not None:
        return p.ER_BULLET_HARDWARE_OPENGL, plugin
    if renderer == "egl":
        raise RuntimeError(
            "renderer='egl': the PyBullet EGL plugin (eglRenderer) did not load; use renderer='tiny' or 'auto'"
        )
    log.warning("renderer='auto': EGL plugin did not load, using TinyRenderer")
    return p.ER_TINY_RENDERER, None


class Camera:
    """A pinhole camera rendering (rgb uint8 H×W×3, segmentation int32 H×W) from a given eye pose."""

    def __init__(self, client: int, frame_size: tuple[int, int], fov_deg: float, renderer: int) -> None:
        self.client, self.renderer = client, renderer
        self.height, self.width = frame_size
        self.projection = p.computeProjectionMatrixFOV(fov_deg, self.width / self.height, NEAR, FAR)

    def capture(
        self, eye: Sequence[float], look: Sequence[float], segmentation: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Render from ``eye`` towards the point ``look`` (z up); the mask holds body ids, -1 for sky."""
        view = p.computeViewMatrix(eye, look, (0.0, 0.0, 1.0))
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, _, seg = p.getCameraImage(
            self.width, self.height, view, self.projection,
            renderer=self.renderer, shadow=0, flags=flags, physicsClientId=self.client,
        )  # fmt: skip
        rgb = np.ascontiguousarray(np.reshape(rgba, (self.height, self.width, 4))[:, :, :3], dtype=np.uint8)
        return rgb, (np.reshape(seg, (self.height, self.width)) if segmentation else None)


def bbox_from_mask(mask: np.ndarray) -> np.ndarray | None:
    """Normalised (x_l, y_l, x_r, y_r) of the True pixels of ``mask`` (pixel edges, so a full-frame
    mask gives (0, 0, 1, 1)); None if there are none."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return np.array([cols[0] / w, rows[0] / h, (cols[-1] + 1) / w, (rows[-1] + 1) / h], dtype=np.float32)
