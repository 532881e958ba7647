"""The corner teacher's labels as a student sees them: for each ``smooth_weight`` and map, the teacher's
test EL and full-length episodes on the evaluation's randomised episodes (``episode_seed(0, i)``, the
episodes every results table uses), and how much its steering label changes from one step to the next.

    python scripts/teacher_labels.py --weights 0 0.5 1 2 [--movers known] [--clearance 1.2] [--accel-smooth 3] [--maps Complex] [--episodes 20] [--per-episode]

Each map uses its recommended config (``configs/recommended/MAP.yaml``: frame size, teacher distance).
A label that flips between neighbouring grid cells from step to step cannot be fitted from what the
student observes; ``agents.teacher.smooth`` is the weight a training run gives the teacher, and
``--clearance`` is ``agents.teacher.clearance`` (the teacher's clearance from obstacles; default its own), and
``--accel-smooth`` is ``agents.teacher.accel_smooth`` (the same cost for the acceleration; its label's change a
step is reported too). ``--per-episode`` also prints each episode's length (``c``: it ended in a collision), in
the form the results' per-episode lines use, to set beside a trained student's.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
MAPS = ("SimpleLoop", "SharpLoop", "Complex", "SingleTurn")


def measure(
    map_name: str, weight: float, movers: str, episodes: int, clearance: float | None = None, accel_smooth: float = 0.0
) -> dict[str, Any]:
    from csaot_dist.config import load_config
    from csaot_dist.env.corner_follower import CornerFollower
    from csaot_dist.env.maps import load_map
    from csaot_dist.evaluate.baseline_runs import baseline_config
    from csaot_dist.evaluate.evaluate import episode_seed, with_randomization
    from csaot_dist.runtime.method_env import MethodEnv

    cfg = load_config(REPO / "configs" / "recommended" / f"{map_name}.yaml")
    spec = load_map(map_name)
    env = MethodEnv(with_randomization(baseline_config(cfg), True), spec)
    teacher = CornerFollower.for_map(
        spec,
        cfg.env.control_period,
        cfg.agents.teacher.distance,
        camera_fov=cfg.env.camera_fov,
        max_speed=cfg.env.max_speed,
        movers=movers,
        smooth_weight=weight,
        accel_smooth_weight=accel_smooth,
        **({} if clearance is None else {"clearance": clearance}),
    )
    lengths, full, steer, change, accel_change, ends = [], 0, [], [], [], []
    try:
        for i in range(episodes):
            obs, info = env.reset(episode_seed(0, i))
            teacher.reset()
            previous, n = None, 0  # the last action: (acceleration, steering)
            while True:
                action = teacher.act(obs, info)
                n += 1
                steer.append(abs(float(action[1])))
                if previous is not None:
                    accel_change.append(abs(float(action[0]) - float(previous[0])))
                    change.append(abs(float(action[1]) - float(previous[1])))
                previous = action
                obs, _, term, trunc, info = env.step({"navigation": action})
                if term or trunc:
                    break
            lengths.append(n)
            ends.append(f"{n}{'c' if info['collision'] else ''}")
            full += int(n == spec.max_episode_length and not info["collision"])
    finally:
        env.close()
    change_a = np.asarray(change)
    return {
        "el": float(np.mean(lengths)),
        "max": spec.max_episode_length,
        "full": full,
        "episodes": episodes,
        "steer": float(np.mean(steer)),
        "change": float(change_a.mean()),
        "big": float((change_a >= 0.2 - 1e-6).mean()),
        "accel_change": float(np.mean(accel_change)),
        "episodes_line": " ".join(ends),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0])
    ap.add_argument("--movers", default="known", choices=("known", "seen", "visible", "none"))
    ap.add_argument("--maps", nargs="+", default=list(MAPS))
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument(
        "--clearance",
        type=float,
        default=None,
        help="the teacher's clearance from obstacles, m (agents.teacher.clearance; default: CornerFollower's own)",
    )
    ap.add_argument(
        "--accel-smooth",
        type=float,
        default=0.0,
        help="the teacher's cost per unit of acceleration change (agents.teacher.accel_smooth; default 0)",
    )
    ap.add_argument("--per-episode", action="store_true", help="print each episode's length after the table row")
    args = ap.parse_args(argv)
    print(
        "| smooth weight | map | EL | full length | mean abs steering | mean abs change a step | change >= 0.2 "
        "| acceleration's mean abs change |"
    )
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for w in args.weights:
        for m in args.maps:
            r = measure(m, w, args.movers, args.episodes, args.clearance, args.accel_smooth)
            print(
                f"| {w:g} | {m} | {r['el']:.1f} / {r['max']} | {r['full']}/{r['episodes']} | {r['steer']:.3f} | "
                f"{r['change']:.3f} | {100 * r['big']:.0f} % | {r['accel_change']:.3f} |",
                flush=True,
            )
            if args.per_episode:
                print(f"  {m}, smooth {w:g}, movers {args.movers}: {r['episodes_line']}", flush=True)


if __name__ == "__main__":
    main()
