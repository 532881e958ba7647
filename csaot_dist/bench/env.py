"""Environment step throughput: one env (split into physics, rendering, LIDAR), then one per core,
for each physics mode side by side (``env.physics``: kinematic, the default, and stepped, the
reference), with the share of substeps that went through the engine.

    csaot bench env [--map SingleTurn] [--steps 600] [--procs N] [--renderer tiny] [--physics kinematic stepped]

Actions are uniform random (seeded); episodes that end are reset and the reset counts in the time.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time

import numpy as np


def run(
    map_name: str, steps: int, frame: tuple[int, int], renderer: str, seed: int = 0, physics: str = "kinematic"
) -> dict[str, float]:
    from csaot_dist.env.tracking_env import TrackingEnv

    env = TrackingEnv(map_name, frame_size=frame, renderer=renderer, physics=physics)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    base = env.timings
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-0.5, 0.5, 2))
        if terminated or truncated:
            env.reset()
    wall = time.perf_counter() - t0
    t = {k: env.timings[k] - base[k] for k in base}
    substeps = env.world.substeps
    env.close()
    return {
        "steps": steps,
        "wall_s": wall,
        "steps_per_s": steps / wall,
        "physics_ms": 1e3 * t["physics_s"] / steps,
        "render_ms": 1e3 * t["render_s"] / steps,
        "lidar_ms": 1e3 * t["lidar_s"] / steps,
        "other_ms": 1e3 * (wall - t["physics_s"] - t["render_s"] - t["lidar_s"]) / steps,
        "substeps_per_step": substeps,
        "engine_share": t["engine_substeps"] / (substeps * t["steps"]),  # substeps through stepSimulation
        "camera_fps": steps / t["render_s"],  # frames/s of the camera (render + bbox) alone
    }


def _worker(args: tuple[str, int, tuple[int, int], str, int, str]) -> dict[str, float]:
    return run(*args)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="csaot bench env", description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="SingleTurn")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--frame", type=int, nargs=2, default=(84, 84), metavar=("H", "W"))
    ap.add_argument("--renderer", default="tiny", choices=["tiny", "egl", "auto"])
    ap.add_argument("--procs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", action="store_true", help="print the raw numbers as JSON")
    ap.add_argument("--physics", nargs="+", default=["kinematic", "stepped"], choices=["kinematic", "stepped"])
    a = ap.parse_args(argv)
    frame = (a.frame[0], a.frame[1])

    results = {}
    for physics in a.physics:
        one = run(a.map, a.steps, frame, a.renderer, physics=physics)
        with mp.get_context("spawn").Pool(a.procs) as pool:
            t0 = time.perf_counter()
            many = pool.map(_worker, [(a.map, a.steps, frame, a.renderer, s, physics) for s in range(a.procs)])
            wall = time.perf_counter() - t0
        results[physics] = {
            "one": one,
            "procs": a.procs,
            "per_proc": many,
            "pool_wall_s": wall,
            "aggregate_steps_per_s": sum(r["steps_per_s"] for r in many),
        }
    if a.json:
        print(json.dumps(results, indent=1))
        return
    for physics, r in results.items():
        one, many = r["one"], r["per_proc"]
        print(
            f"map {a.map}, frame {frame[0]}x{frame[1]}, renderer {a.renderer}, physics {physics}, "
            f"{one['substeps_per_step']} substeps/step ({100 * one['engine_share']:.0f} % through the engine)"
        )
        print(
            f"1 env:   {one['steps_per_s']:.0f} steps/s = physics {one['physics_ms']:.2f} ms + render {one['render_ms']:.2f} ms"
            f" + LIDAR {one['lidar_ms']:.2f} ms + rest {one['other_ms']:.2f} ms per step; camera alone {one['camera_fps']:.0f} frames/s"
        )
        each = ", ".join(f"{x['steps_per_s']:.0f}" for x in many)
        print(
            f"{a.procs} procs: {r['aggregate_steps_per_s']:.0f} steps/s in aggregate ({each} each;"
            f" {a.procs * a.steps / r['pool_wall_s']:.0f} steps/s over the pool's wall time incl. start-up)"
        )
    if len(results) == 2:
        k, s_ = results["kinematic"], results["stepped"]
        print(
            f"kinematic / stepped: 1 env {k['one']['steps_per_s'] / s_['one']['steps_per_s']:.2f}x, "
            f"{a.procs} procs {k['aggregate_steps_per_s'] / s_['aggregate_steps_per_s']:.2f}x"
        )


if __name__ == "__main__":
    main()
