"""Map specs: the YAML schema of a tracking scenario, its validation, and the shipped paper maps.

A map spec (docs/design.md, "Map spec") names the target's route, the tracker's start, and the static and
dynamic obstacles. Coordinates are metres in the world frame (x east, y north, yaw counter-clockwise
from +x, radians). The four paper maps ship as package data in ``csaot_dist/env/map_files/`` (so they
load from an installed wheel too); ``configs/maps`` in the repository is a link to that folder, one copy
for people to read and edit.

``load_map`` takes a shipped name (case-sensitive), a path to any YAML spec, or a ``MapSpec``.
Every error names the field: ``invalid map spec foo.yaml: target.path: List should have at least 2
items``.
"""

from __future__ import annotations

import difflib
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from csaot_dist.config import format_validation_error
from csaot_dist.env.paths import Polyline

MAP_DIR = Path(__file__).with_name("map_files")
PAPER_MAPS: tuple[str, ...] = ("SingleTurn", "SimpleLoop", "SharpLoop", "Complex")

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


def shipped_maps() -> tuple[str, ...]:
    """Names of the maps that ship with the package."""
    return tuple(sorted(p.stem for p in MAP_DIR.glob("*.yaml")))


def _read(path: Path) -> MapSpec:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise MapError(f"map file {path} is not valid YAML: {e}") from e
    return parse_map(data, str(path))


PROCEDURAL_REF = "procedural:"  # "procedural:SEED" or "procedural:SEED:DIFFICULTY": a generated map, by reference


def _procedural(ref: str) -> MapSpec:
    from csaot_dist.env.procedural import generate_map  # it imports this module

    parts = ref[len(PROCEDURAL_REF) :].split(":")
    try:
        if len(parts) > 2:
            raise ValueError
        seed, difficulty = int(parts[0]), float(parts[1]) if len(parts) == 2 else 0.5
        if seed < 0:
            raise ValueError
        return generate_map(seed, difficulty)
    except ValueError:
        raise MapError(
            f"procedural map reference {ref!r}: write procedural:SEED or procedural:SEED:DIFFICULTY "
            "(a seed >= 0, a difficulty in [0, 1]), e.g. procedural:5000:0.8"
        ) from None


def load_map(map: str | Path | MapSpec) -> MapSpec:
    """A ``MapSpec`` from a shipped map name, a YAML path, a generated map's reference
    (``procedural:SEED[:DIFFICULTY]``, the map ``procedural.generate_map`` makes), or a spec (returned as is)."""
    if isinstance(map, MapSpec):
        return map
    text = str(map)
    if isinstance(map, str) and text.startswith(PROCEDURAL_REF):
        return _procedural(text)
    names = shipped_maps()
    if isinstance(map, str) and text in names:
        return _read(MAP_DIR / f"{text}.yaml")
    path = Path(text).expanduser()
    looks_like_path = isinstance(map, Path) or path.suffix in (".yaml", ".yml") or "/" in text or "\\" in text
    if looks_like_path:
        if not path.is_file():
            raise MapError(f"map file not found: {path}")
        return _read(path)
    close = difflib.get_close_matches(text, names, n=1, cutoff=0.5)
    close = close or [n for n in names if n.lower() == text.lower()]
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise MapError(
        f"unknown map {text!r}{hint}. Shipped maps: {', '.join(names)}; or give a path to a map-spec YAML "
        "or a generated map as procedural:SEED[:DIFFICULTY]"
    )


def write_map(spec: MapSpec, path: str | Path) -> Path:
    """Write ``spec`` as YAML (loadable again with ``load_map(path)``)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(spec.to_yaml())
    return out
