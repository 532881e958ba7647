"""The map spec: the YAML schema of a tracking scenario (pydantic), its validation and writing.

A map spec (docs/design.md, "Map spec") names the target's route, the tracker's start, and the static and
dynamic obstacles. Coordinates are metres in the world frame (x east, y north, yaw counter-clockwise
from +x, radians). Every error names the field: ``invalid map spec foo.yaml: target.path: List should
have at least 2 items``. Loading by name, path or procedural reference is ``maps.load_map``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from csaot_dist.config import format_validation_error
from csaot_dist.env.paths import Polyline

Point = tuple[float, float]
Path2D = Annotated[list[Point], Field(min_length=2)]


class MapError(ValueError):
    """A map that cannot be loaded; the message names the map and the offending field."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _check_path(points: list[Point], loop: bool, where: str) -> None:
    line = Polyline(points, loop)
    if line.n_segments < 1 or line.length <= 0:
        raise ValueError(f"{where} needs at least two distinct points")


def _check_size(shape: str, size: list[float]) -> None:
    want = 3 if shape == "box" else 2
    meaning = "[length, width, height]" if shape == "box" else "[radius, height]"
    if len(size) != want:
        raise ValueError(f"size of a {shape} is {meaning} ({want} numbers), got {len(size)}")
    if any(v <= 0 for v in size):
        raise ValueError(f"size entries must be > 0, got {size}")


class TargetSpec(_Spec):
    """The target car: it drives ``path`` at a constant ``speed`` (m/s), closed if ``loop``."""

    path: Path2D = Field(description="Waypoints [[x, y], ...] the target drives through, metres.")
    speed: float = Field(gt=0, le=20, description="Cruise speed, m/s.")
    loop: bool = Field(False, description="True: back to the first waypoint and round again; False: stop at the end.")

    @model_validator(mode="after")
    def _drivable(self) -> TargetSpec:
        _check_path(self.path, self.loop, "path")
        return self


class TrackerSpec(_Spec):
    start: tuple[float, float, float] = Field(description="Start pose [x, y, yaw], metres and radians.")
    speed: float = Field(0.0, ge=0, le=20, description="Initial forward speed, m/s (a chase already under way).")


class StaticObstacleSpec(_Spec):
    shape: Literal["box", "cylinder"]
    position: Point = Field(description="Centre [x, y] on the ground, metres.")
    size: list[float] = Field(description="box: [length, width, height]; cylinder: [radius, height]; metres.")
    yaw: float = Field(0.0, description="Rotation about the vertical axis, radians (boxes).")

    @model_validator(mode="after")
    def _size(self) -> StaticObstacleSpec:
        _check_size(self.shape, self.size)
        return self


class DynamicObstacleSpec(_Spec):
    """An obstacle moving along ``path`` at ``speed``; ``loop`` with two points is a back-and-forth beat."""

    shape: Literal["box", "cylinder"]
    size: list[float] = Field(description="box: [length, width, height]; cylinder: [radius, height]; metres.")
    path: Path2D
    speed: float = Field(gt=0, le=20, description="m/s.")
    loop: bool = True

    @model_validator(mode="after")
    def _valid(self) -> DynamicObstacleSpec:
        _check_size(self.shape, self.size)
        _check_path(self.path, self.loop, "path")
        return self


class MapSpec(_Spec):
    name: str = Field(min_length=1)
    description: str = ""
    max_episode_length: int = Field(ge=1, description="Decision steps before the episode is truncated.")
    min_cumulative_reward: float = Field(
        lt=0, description="The episode terminates once the cumulative reward is <= this."
    )
    target: TargetSpec
    tracker: TrackerSpec
    static_obstacles: list[StaticObstacleSpec] = Field(default_factory=list)
    dynamic_obstacles: list[DynamicObstacleSpec] = Field(default_factory=list)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False, default_flow_style=None)

    def target_path(self) -> Polyline:
        return Polyline(self.target.path, self.target.loop)


def path_clearance(spec: MapSpec, step: float = 0.25) -> float:
    """Smallest distance (m) from the target's route (its centre line) to a static obstacle's footprint."""
    line = spec.target_path()
    s = np.arange(0.0, line.length + step, step)
    pts = np.array([line.point_at(v) for v in s])
    best = math.inf
    for o in spec.static_obstacles:
        rel = pts - np.asarray(o.position)
        if o.shape == "cylinder":
            d = np.hypot(rel[:, 0], rel[:, 1]) - o.size[0]
        else:  # distance to a rotated rectangle, in the box's own frame
            c, sn = math.cos(o.yaw), math.sin(o.yaw)
            lx, ly = np.abs(c * rel[:, 0] + sn * rel[:, 1]), np.abs(-sn * rel[:, 0] + c * rel[:, 1])
            d = np.hypot(np.maximum(lx - o.size[0] / 2, 0), np.maximum(ly - o.size[1] / 2, 0))
        best = min(best, float(d.min()))
    return best


def _format(err: ValidationError, source: str) -> str:
    return format_validation_error(err, f"invalid map spec {source}:")


def parse_map(data: Any, source: str = "<dict>") -> MapSpec:
    """Validate a parsed YAML mapping into a ``MapSpec``."""
    if not isinstance(data, dict):
        raise MapError(f"invalid map spec {source}: the top level must be a mapping, got {type(data).__name__}")
    try:
        return MapSpec.model_validate(data)
    except ValidationError as e:
        raise MapError(_format(e, source)) from None


def write_map(spec: MapSpec, path: str | Path) -> Path:
    """Write ``spec`` as YAML (loadable again with ``load_map(path)``)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(spec.to_yaml())
    return out
