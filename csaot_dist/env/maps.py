"""The maps: the shipped paper maps, and ``load_map`` by name, path or procedural reference.

The four paper maps ship as package data in ``csaot_dist/env/map_files/`` (so they load from an installed
wheel too); ``configs/maps`` in the repository is a link to that folder, one copy for people to read and
edit. The schema itself (``MapSpec`` and its parts, ``parse_map``, ``write_map``) is ``map_spec``, re-exported here.
"""

from __future__ import annotations

import difflib
from pathlib import Path

import yaml

from csaot_dist.env.map_spec import (
    DynamicObstacleSpec,
    MapError,
    MapSpec,
    StaticObstacleSpec,
    TargetSpec,
    TrackerSpec,
    parse_map,
    path_clearance,
    write_map,
)
from csaot_dist.env.procedural import generate_map

__all__ = [
    "MAP_DIR",
    "PAPER_MAPS",
    "PROCEDURAL_REF",
    "DynamicObstacleSpec",
    "MapError",
    "MapSpec",
    "StaticObstacleSpec",
    "TargetSpec",
    "TrackerSpec",
    "load_map",
    "parse_map",
    "path_clearance",
    "shipped_maps",
    "write_map",
]

MAP_DIR = Path(__file__).with_name("map_files")
PAPER_MAPS: tuple[str, ...] = ("SingleTurn", "SimpleLoop", "SharpLoop", "Complex")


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
