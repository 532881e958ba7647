"""Seeded procedural maps for unseen-map generalization, with a difficulty knob in [0, 1].

A route is built from moves, straights and circular arcs (:func:`route`), so every turn is one the
scripted target can drive. Difficulty raises the number of turns, their angle (30° up to 170°) and
tightness (radius down to 3.5 m), and the number of static and dynamic obstacles. Pieces that would
bring the route within ``SELF_GAP`` of itself are redrawn, so roads never overlap; obstacles keep
``CLEARANCE`` from the route's centre line and the tracker's start. The episode length is the time
the target needs for the route at the default control period (1 s), as for the paper maps.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import cast

import numpy as np

from csaot_dist.env.map_spec import (
    DynamicObstacleSpec,
    MapSpec,
    StaticObstacleSpec,
    TargetSpec,
    TrackerSpec,
    path_clearance,
    write_map,
)

Move = tuple[str, float] | tuple[str, float, float]  # ("S", length) or ("T", angle rad, + = left, radius)

SELF_GAP = 10.0  # metres between non-neighbouring parts of the route (two road widths and a margin)
CLEARANCE = 4.0  # metres from the route's centre line to any static obstacle
TRACKER_BEHIND = 6.0  # the tracker starts this far behind the target, on the route's first heading
SPEED = 3.0  # target cruise speed, m/s
CONTROL_PERIOD = 1.0  # the EnvConfig default the episode length is sized for
NAME_PREFIX = "Procedural-"  # generate_map's default names: Procedural-SEED-DIFFICULTY


def route(
    moves: Iterable[Move], start: tuple[float, float] = (0.0, 0.0), heading: float = 0.0, step: float = 2.0
) -> list[tuple[float, float]]:
    """Waypoints of a route of straights ("S", length) and arcs ("T", angle, radius), every ``step`` m on arcs."""
    x, y = start
    pts = [(x, y)]
    for move in moves:
        if move[0] == "S":
            x, y = x + move[1] * math.cos(heading), y + move[1] * math.sin(heading)
            pts.append((x, y))
            continue
        _, angle, radius = cast(tuple[str, float, float], move)  # not "S": an arc ("T", angle, radius)
        side = 1.0 if angle > 0 else -1.0
        cx, cy = x - side * radius * math.sin(heading), y + side * radius * math.cos(heading)
        n = max(2, math.ceil(abs(angle) * radius / step))
        for k in range(1, n + 1):
            h = heading + angle * k / n
            pts.append((cx + side * radius * math.sin(h), cy - side * radius * math.cos(h)))
        heading += angle
        x, y = pts[-1]
    return [(round(px, 2), round(py, 2)) for px, py in pts]


def _dense(points: list[tuple[float, float]], step: float = 1.0) -> np.ndarray:
    """Points every ``step`` metres along a polyline, with their arc length in column 2."""
    out, s = [], 0.0
    for (x0, y0), (x1, y1) in zip(points[:-1], points[1:]):
        seg = math.hypot(x1 - x0, y1 - y0)
        n = max(1, math.ceil(seg / step))
        for k in range(n):
            f = k / n
            out.append((x0 + f * (x1 - x0), y0 + f * (y1 - y0), s + f * seg))
        s += seg
    out.append((*points[-1], s))
    return np.array(out)


def _keeps_gap(points: list[tuple[float, float]], n_old: int) -> bool:
    """Whether the points from index ``n_old`` on stay ``SELF_GAP`` away from the route before them
    (ignoring the stretch just before, which they connect to)."""
    d = _dense(points)
    first_new = _dense(points[: n_old + 1])[-1, 2]
    new, old = d[d[:, 2] > first_new], d[d[:, 2] < first_new - 3 * SELF_GAP]
    if len(new) == 0 or len(old) == 0:
        return True
    gaps = np.hypot(new[:, None, 0] - old[None, :, 0], new[:, None, 1] - old[None, :, 1])
    return bool(gaps.min() >= SELF_GAP)


def _random_route(rng: np.random.Generator, difficulty: float) -> list[tuple[float, float]]:
    n_turns = 1 + round(difficulty * 7)
    max_angle = math.radians(60 + 110 * difficulty)
    min_radius = 12.0 - 8.5 * difficulty
    moves: list[Move] = [("S", float(rng.uniform(12, 22)))]
    for _ in range(n_turns):
        for _attempt in range(20):
            angle = float(rng.uniform(math.radians(30), max_angle)) * float(rng.choice([-1.0, 1.0]))
            radius = float(rng.uniform(min_radius, min_radius + 6.0))
            piece: list[Move] = [("T", angle, radius), ("S", float(rng.uniform(8, 20)))]
            before = route(moves)
            if _keeps_gap(route(moves + piece), len(before) - 1):
                moves += piece
                break
    return route(moves)


def _normal(points: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """(point, unit left normal) at arc length ``s`` of a dense polyline."""
    i = int(np.clip(np.searchsorted(points[:, 2], s), 1, len(points) - 1))
    d = points[i, :2] - points[i - 1, :2]
    d /= np.linalg.norm(d)
    return points[i, :2], np.array([-d[1], d[0]])


def generate_map(seed: int, difficulty: float = 0.5, name: str | None = None) -> MapSpec:
    """A random drivable map; the same ``seed`` and ``difficulty`` give the same map."""
    if not 0.0 <= difficulty <= 1.0:
        raise ValueError(f"difficulty must be in [0, 1], got {difficulty}")
    rng = np.random.default_rng([seed, round(difficulty * 1000)])
    path = _random_route(rng, difficulty)
    dense = _dense(path)
    length = float(dense[-1, 2])
    p0, p1 = np.array(path[0]), np.array(path[1])
    heading = math.atan2(*(p1 - p0)[::-1])
    start = p0 - TRACKER_BEHIND * np.array([math.cos(heading), math.sin(heading)])
    spec = MapSpec(
        name=name or f"{NAME_PREFIX}{seed}-{difficulty:.2f}",
        description=f"procedural map, seed {seed}, difficulty {difficulty:.2f}, route {length:.0f} m",
        max_episode_length=max(10, math.ceil(length / (SPEED * CONTROL_PERIOD))),
        min_cumulative_reward=-150,
        target=TargetSpec(path=path, speed=SPEED, loop=False),
        tracker=TrackerSpec(
            start=(round(float(start[0]), 2), round(float(start[1]), 2), round(heading, 4)), speed=SPEED
        ),
    )
    placed: list[tuple[np.ndarray, float]] = [(start, 6.0)]  # (centre, radius) kept apart
    for _ in range(round(difficulty * 8)):
        for _attempt in range(30):
            centre_line, normal = _normal(dense, float(rng.uniform(10, length)))
            if rng.random() < 0.5:
                shape, size = "box", [round(float(v), 1) for v in rng.uniform([2, 2, 2], [6, 6, 6])]
                radius = 0.5 * math.hypot(size[0], size[1])
            else:
                shape, size = "cylinder", [round(float(rng.uniform(0.5, 1.5)), 2), round(float(rng.uniform(2, 5)), 1)]
                radius = size[0]
            side = float(rng.choice([-1.0, 1.0]))
            pos = centre_line + normal * side * (CLEARANCE + radius + float(rng.uniform(0, 4)))
            obstacle = StaticObstacleSpec(
                shape=shape, position=(round(float(pos[0]), 2), round(float(pos[1]), 2)), size=size,
                yaw=round(float(rng.uniform(-math.pi, math.pi)), 3),
            )  # fmt: skip
            trial = spec.model_copy(update={"static_obstacles": [*spec.static_obstacles, obstacle]})
            apart = all(np.linalg.norm(pos - c) > r + radius + 1.0 for c, r in placed)
            if apart and path_clearance(trial) >= CLEARANCE:
                spec, placed = trial, [*placed, (pos, radius)]
                break
    dynamic = []
    for _ in range(round(difficulty * 3)):
        for _attempt in range(30):
            centre_line, normal = _normal(dense, float(rng.uniform(20, max(21.0, length - 10))))
            a, b = centre_line - 7 * normal, centre_line + 7 * normal
            if all(
                min(np.linalg.norm(a - c), np.linalg.norm(b - c), np.linalg.norm(centre_line - c)) > r + 2.0
                for c, r in placed
            ):
                dynamic.append(
                    DynamicObstacleSpec(
                        shape="box",
                        size=[0.8, 0.8, 1.8],
                        speed=round(float(rng.uniform(0.8, 1.6)), 2),
                        loop=True,
                        path=[
                            (round(float(a[0]), 2), round(float(a[1]), 2)),
                            (round(float(b[0]), 2), round(float(b[1]), 2)),
                        ],
                    )  # fmt: skip
                )
                placed.append((centre_line, 7.0))
                break
    return MapSpec.model_validate({**spec.model_dump(), "dynamic_obstacles": [d.model_dump() for d in dynamic]})


GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def procedural_pool(count: int, seed: int, difficulty: tuple[float, float]) -> list[str]:
    """References (``procedural:SEED:DIFFICULTY``, which ``maps.load_map`` generates) to ``count`` training
    maps of seeds ``seed .. seed + count - 1``, their difficulties spread evenly over the range (a
    golden-ratio sequence, so any first k of them cover it). References, not specs: a map costs ~0.1 s
    to generate, so a worker generates only the maps it draws."""
    lo, hi = difficulty
    return [f"procedural:{seed + k}:{lo + (hi - lo) * ((k * GOLDEN) % 1.0):.2f}" for k in range(count)]


def generate_maps(out_dir: str | Path, seeds: Iterable[int], difficulty: float) -> list[Path]:
    """Write one generated map per seed as ``{name}.yaml`` under ``out_dir``."""
    return [
        write_map(spec, Path(out_dir) / f"{spec.name}.yaml") for spec in (generate_map(s, difficulty) for s in seeds)
    ]
