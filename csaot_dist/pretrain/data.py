"""Ground-truth frame data for encoder pretraining: seeded, perturbed scripted-follower episodes.

Each episode drives the privileged ``FollowTarget`` on one map with a perturbation drawn from the
episode's seed: a follow distance (4-14 m), Gaussian noise of varying size on its actions, random
action segments, and sometimes a late start, so the frames cover a tracked, a partly lost and a lost
target. Every frame (from reset on) is labelled from the same step's ``info``:

    box (x_l, y_l, x_r, y_r; zeros when not visible), centre (2; zeros when not visible),
    visible (0/1), nearest obstacle distance / lidar_range (clipped to [0, 1]), the box around
    the moving obstacles' pixels (4; zeros when none shows) with its visibility (0/1), and the road
    ahead: sine and cosine of the target route's heading 8 m and 16 m further along it than the point
    nearest the tracker, relative to the tracker's heading (4; how the road bends ahead).

Episode i runs on map ``i mod len(maps)`` with reset seed ``cfg.seed + i`` (``DATA_SEED_OFFSET``);
generation stops at the frames budget, cutting the last episode, so the data set depends on the
config only, not on the number of worker processes.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
from collections import deque
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from csaot_dist.env.maps import MapSpec
from csaot_dist.pretrain.config import PretrainConfig

log = logging.getLogger(__name__)

LABELS = (
    "x_l",
    "y_l",
    "x_r",
    "y_r",
    "centre_x",
    "centre_y",
    "visible",
    "distance",
    "mover_x_l",
    "mover_y_l",
    "mover_x_r",
    "mover_y_r",
    "mover_visible",
    "road_sin_8",
    "road_cos_8",
    "road_sin_16",
    "road_cos_16",
)
BOX, CENTRE, VISIBLE, DISTANCE = slice(0, 4), slice(4, 6), 6, 7
MOVER_BOX, MOVER_VISIBLE = slice(8, 12), 12
ROAD = slice(13, 17)
ROAD_AHEAD = (8.0, 16.0)  # metres along the route beyond the tracker's nearest point


@dataclass
class Dataset:
    frames: np.ndarray  # uint8 [N, H, W, 3]
    labels: np.ndarray  # float32 [N, len(LABELS)], columns LABELS
    episode: np.ndarray  # int32 [N], index into ``seeds``
    seeds: list[int] = field(default_factory=list)  # env reset seed of each episode
    episode_maps: list[str] = field(default_factory=list)  # map name of each episode
    map_seeds: dict[str, int] = field(default_factory=dict)  # procedural map name -> generator seed

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def visible(self) -> np.ndarray:
        return self.labels[:, VISIBLE] > 0.5


def map_sources(cfg: PretrainConfig) -> tuple[list[MapSpec], dict[str, int]]:
    """The maps of ``cfg.maps`` (loaded here, so a bad name fails before any work) plus
    ``cfg.n_procedural`` generated ones, and the generated maps' seeds. Raises ``MapError``."""
    from csaot_dist.env.maps import load_map
    from csaot_dist.env.procedural import generate_map

    sources: list[MapSpec] = [load_map(m) for m in cfg.maps]
    lo, hi = cfg.procedural_difficulty
    seeds: dict[str, int] = {}
    for k in range(cfg.n_procedural):
        difficulty = lo if cfg.n_procedural == 1 else lo + (hi - lo) * k / (cfg.n_procedural - 1)
        spec = generate_map(cfg.seed + k, round(difficulty, 3))
        sources.append(spec)
        seeds[spec.name] = cfg.seed + k
    return sources, seeds


def env_options(cfg: PretrainConfig) -> dict[str, Any]:
    from csaot_dist.config import RewardConfig

    # Rewards do not matter for the data; lost_end 0 keeps any patience within RewardConfig's crash rule.
    reward = RewardConfig(lost_patience=cfg.lost_patience, lost_end=0.0)
    return {"frame_size": tuple(cfg.frame_size), "start_jitter": cfg.start_jitter, "reward": reward.model_dump()}


def run_episode(env: Any, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One perturbed follower episode: frames uint8 [T, H, W, 3] and labels float32 [T, len(LABELS)]."""
    from csaot_dist.env.rewards import centre
    from csaot_dist.env.scripted import FollowTarget

    rng = np.random.default_rng([seed, 0x5EED])
    follower = FollowTarget(env.config.control_period, distance=float(rng.uniform(4.0, 14.0)))
    noise = float(rng.choice([0.0, 0.1, 0.2, 0.35]))  # std of the Gaussian on each action
    p_random = float(rng.choice([0.0, 0.08, 0.2]))  # chance per step that a random segment starts
    wait = int(rng.integers(1, 6)) if rng.random() < 0.25 else 0  # steps standing still at the start
    lidar_range = env.config.lidar_range
    route = env.map_spec.target_path()
    segment: list[int | None] = [None]  # the tracker's progress along the route, advanced like a follower's
    frames, labels = [], []

    def road_ahead(info: dict[str, Any]) -> list[float]:
        x, y, yaw = (float(v) for v in info["tracker_pose"])
        if segment[0] is None:
            segment[0] = route.nearest_segment(x, y)
        segment[0], s = route.advance(segment[0], x, y)
        out = []
        for ahead in ROAD_AHEAD:
            d = math.remainder(route.heading_at(s + ahead) - yaw, math.tau)
            out += [math.sin(d), math.cos(d)]
        return out

    def record(obs: dict[str, np.ndarray], info: dict[str, Any]) -> None:
        row = np.zeros(len(LABELS), np.float32)
        if info["target_visible"]:
            box = np.asarray(info["target_bbox"], np.float32)
            row[BOX], row[CENTRE], row[VISIBLE] = box, centre(box), 1.0
        row[DISTANCE] = min(float(info["obstacle_distance"]) / lidar_range, 1.0)
        if np.any(info["dynamic_obstacles_in_view"]):
            row[MOVER_BOX], row[MOVER_VISIBLE] = np.asarray(info["dynamic_obstacles_bbox"], np.float32), 1.0
        row[ROAD] = road_ahead(info)
        frames.append(np.asarray(obs["frame"], np.uint8))
        labels.append(row)

    follower.reset()
    obs, info = env.reset(seed=seed)
    record(obs, info)
    random_left, t = 0, 0
    while True:
        action = follower.act(obs, info)  # every step, so its estimate of the target's motion stays right
        if t < wait:
            action = np.zeros(2, np.float32)
        elif random_left or rng.random() < p_random:
            random_left = random_left - 1 if random_left else int(rng.integers(0, 6))
            action = rng.uniform(-0.5, 0.5, 2)
        elif noise:
            action = action + rng.normal(0.0, noise, 2)
        obs, _, terminated, truncated, info = env.step(np.clip(action, -0.5, 0.5).astype(np.float32))
        record(obs, info)
        t += 1
        if terminated or truncated:
            return np.stack(frames), np.stack(labels)


# ------------------------------------------------------------------------------ worker processes
_ENVS: dict[int, Any] = {}
_SOURCES: list[Any] = []
_OPTIONS: dict[str, Any] = {}


def _init_worker(sources: list[Any], options: dict[str, Any]) -> None:
    _close_envs()  # envs of an earlier data set in this process were built with its options
    _SOURCES[:] = [MapSpec.model_validate(s) if isinstance(s, dict) else s for s in sources]
    _OPTIONS.clear()
    _OPTIONS.update(options)


def _episode(task: tuple[int, int, int]) -> tuple[int, np.ndarray, np.ndarray, str]:
    from csaot_dist.env.tracking_env import TrackingEnv

    index, map_index, seed = task
    if map_index not in _ENVS:
        _ENVS[map_index] = TrackingEnv(map=_SOURCES[map_index], **_OPTIONS)
    env = _ENVS[map_index]
    frames, labels = run_episode(env, seed)
    return index, frames, labels, env.map_spec.name


def generate(
    cfg: PretrainConfig, show_progress: bool = False, maps: tuple[list[MapSpec], dict[str, int]] | None = None
) -> Dataset:
    """The data set of ``cfg`` (``cfg.frames`` frames, or fewer if ``cfg.episodes`` run out first);
    ``maps``: ``map_sources(cfg)`` if already made."""
    sources, map_seeds = maps or map_sources(cfg)
    options = env_options(cfg)
    tasks = [(i, i % len(sources), cfg.seed + i) for i in range(cfg.episodes)]
    frames: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    episode: list[np.ndarray] = []
    seeds: list[int] = []
    names: list[str] = []
    total = 0

    progress = None
    if show_progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        progress = Progress(
            TextColumn("frames"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[ep]} episodes"),
            TimeElapsedColumn(),
            transient=False,
        )
        bar = progress.add_task("frames", total=cfg.frames, ep=0)
        progress.start()

    def take(result: tuple[int, np.ndarray, np.ndarray, str]) -> bool:
        nonlocal total
        index, f, lab, name = result
        keep = min(len(f), cfg.frames - total)
        frames.append(f[:keep])
        labels.append(lab[:keep])
        episode.append(np.full(keep, len(seeds), np.int32))
        seeds.append(cfg.seed + index)
        names.append(name)
        total += keep
        if progress is not None:
            progress.update(bar, completed=total, ep=len(seeds))
        return total >= cfg.frames

    try:
        if cfg.workers == 1:
            _generate_here(sources, options, tasks, take)
        else:
            _generate_in_processes(cfg.workers, sources, options, tasks, take)
    finally:
        if progress is not None:
            progress.stop()
    return Dataset(
        frames=np.concatenate(frames),
        labels=np.concatenate(labels),
        episode=np.concatenate(episode),
        seeds=seeds,
        episode_maps=names,
        map_seeds=map_seeds,
    )


def _generate_in_processes(
    workers: int,
    sources: list[MapSpec],
    options: dict[str, Any],
    tasks: list[tuple[int, int, int]],
    take: Callable[[Any], bool],
) -> None:
    """Episodes in ``workers`` spawned processes, taken in task order (the same data for any count).

    Spawned, not forked: the parent may hold torch, MLflow and progress-bar threads. A child that
    cannot start (a ``__main__`` it cannot re-import, e.g. code piped to ``python -``) breaks the pool;
    then the episodes not taken yet run in this process instead."""
    payload = [s.model_dump(mode="json") for s in sources]
    done = 0
    try:
        with ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_init_worker, initargs=(payload, options)
        ) as pool:
            # A window of submitted episodes keeps every process busy without running far past the budget.
            window = deque(pool.submit(_episode, t) for t in tasks[: 4 * workers])
            try:
                while window:
                    result = window.popleft().result()
                    done += 1
                    if take(result):
                        return
                    if done + len(window) < len(tasks):
                        window.append(pool.submit(_episode, tasks[done + len(window)]))
                return
            finally:
                for f in window:
                    f.cancel()
    except BrokenProcessPool:
        log.warning("episode worker processes could not start; generating the remaining episodes in this process")
    _generate_here(sources, options, tasks[done:], take)


def _generate_here(
    sources: list[MapSpec], options: dict[str, Any], tasks: list[tuple[int, int, int]], take: Callable[[Any], bool]
) -> None:
    _init_worker(sources, options)
    try:
        for task in tasks:
            if take(_episode(task)):
                break
    finally:
        _close_envs()


def _close_envs() -> None:
    for env in _ENVS.values():
        env.close()
    _ENVS.clear()
