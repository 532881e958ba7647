"""Record the env's trajectories for seeded episodes and fixed action streams, the reference that
``tests/test_env_reference.py`` holds every later change of the simulation to (within 1 cm
and 0.01 rad per step, the same collisions and the same sensed target box).

The episodes cover what a faster physics path must not change: each shipped map and a hard
procedural one; randomised starts and the start-state curriculum; a driver that follows the target
closely (``FollowTarget`` with noise: near-contacts with the target, obstacles passed at a hand's
breadth) and random actions (collisions, reversing, spins). The actions are recorded too, so the
test replays them open-loop and never depends on a policy.

    python scripts/record_env_reference.py tests/data/env_reference.npz

``--frames`` adds to an existing reference the SHA-256 of every step's camera frame, replaying its
recorded actions on the default (kinematic) physics: what a faster renderer must leave pixel for pixel
the same (the frames are the policies' input, and the pre-trained encoders were fitted to them).
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import gymnasium as gym
import numpy as np

import csaot_dist  # noqa: F401  (registers csaot/Tracking-v0)
from csaot_dist.env.scripted import FollowTarget

MAPS = ["SingleTurn", "SimpleLoop", "SharpLoop", "Complex", "procedural:4242:0.8"]
# (name, env options, driver): the randomised test episodes, the curriculum's route starts, and both drivers.
CASES = [
    (
        "follow",
        {"randomize": {"target_speed": 0.2, "start_along": 2.0, "start_across": 0.5, "obstacle_phase": True}},
        "follow",
    ),
    (
        "route",
        {
            "randomize": {"target_speed": 0.2, "obstacle_phase": True},
            "route_start": {"probability": 1.0, "max_fraction": 0.9, "gap": 6.0},
        },
        "follow",
    ),
    (
        "random",
        {"randomize": {"target_speed": 0.2, "start_along": 2.0, "start_across": 0.5, "obstacle_phase": True}},
        "random",
    ),
]
EPISODES = 2  # per (map, case)


def observed(obs: dict, info: dict) -> dict:
    """What the reference records of one step (and the test compares)."""
    return {
        "tracker": info["tracker_pose"],
        "target": info["target_pose"],
        "speed": obs["speed"][0],
        "collision": info["collision"],
        "visible": info["target_visible"],
        "bbox": info["target_bbox"],
        "lidar": info["obstacle_distance"],
    }


def episode(map_ref: str, options: dict, driver: str, seed: int) -> dict[str, np.ndarray]:
    env = gym.make("csaot/Tracking-v0", map=map_ref, frame_size=(64, 64), **options)
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    follow = FollowTarget()
    follow.reset()
    rows: dict[str, list] = {
        k: [] for k in ("action", "tracker", "target", "speed", "collision", "visible", "bbox", "lidar")
    }
    done = False
    while not done:
        if driver == "follow":
            a = np.clip(follow.act(obs, info) + rng.normal(0.0, 0.1, 2), -0.5, 0.5)
        else:
            a = rng.uniform(-0.5, 0.5, 2)
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
        rows["action"].append(a)
        for k, v in observed(obs, info).items():
            rows[k].append(v)
    env.close()
    return {k: np.asarray(v) for k, v in rows.items()}


def frame_digest(frame: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(frame, dtype=np.uint8).tobytes()).hexdigest()


def case_options(case: str) -> dict:
    """The env options of a case of ``CASES`` by its name."""
    return {name: opts for name, opts, _ in CASES}[case]


def replay_frames(key: str, actions: np.ndarray) -> np.ndarray:
    """Each step's frame digest, the recorded actions replayed open-loop (kinematic physics)."""
    map_ref, case, seed = key.split("|")
    env = gym.make("csaot/Tracking-v0", map=map_ref, frame_size=(64, 64), **case_options(case))
    env.reset(seed=int(seed))
    out = [frame_digest(env.step(a)[0]["frame"]) for a in actions]
    env.close()
    return np.asarray(out)


def add_frames(path: Path) -> None:
    rec = dict(np.load(path))
    for key in sorted({k.rsplit("|", 1)[0] for k in rec}):
        rec[f"{key}|frame_sha"] = replay_frames(key, rec[f"{key}|action"])
        print(f"{key}: {len(rec[f'{key}|frame_sha'])} frame digests")
    np.savez_compressed(path, **rec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", action="store_true", help="add frame digests to the existing reference OUT")
    args = ap.parse_args()
    if args.frames:
        add_frames(args.out)
        return
    arrays, n_collisions = {}, 0
    for map_ref in MAPS:
        for name, options, driver in CASES:
            for i in range(EPISODES):
                seed = 1000 + 17 * i + 101 * MAPS.index(map_ref)
                rec = episode(map_ref, options, driver, seed)
                n_collisions += int(rec["collision"].any())
                key = f"{map_ref}|{name}|{seed}"
                for k, v in rec.items():
                    arrays[f"{key}|{k}"] = v
                print(f"{key}: {len(rec['action'])} steps, collision={bool(rec['collision'].any())}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **arrays)
    print(f"wrote {args.out} ({n_collisions} episodes end in a collision)")


if __name__ == "__main__":
    main()
