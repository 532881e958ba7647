"""The corner teacher's labels as a student sees them: for each ``smooth_weight`` and map, the teacher's
test EL and full-length episodes on the evaluation's randomised episodes (``episode_seed(0, i)``, the
episodes every results table uses; ``--validation``: the validation episodes, ``validation_seed(0, i)``),
how much its labels change from one step to the next, and its evasions: the steps where its label parts from
its mover-blind twin's by more than ``agents.teacher.evasion_gap`` (what ``evasion_weight`` weights), and how
much those labels change from one evasion step to the next.

    python scripts/teacher_labels.py --weights 0 0.5 1 2 [--movers known] [--clearance 1.2] [--mover-clearance 1.2] [--evade speed] [--accel-smooth 3] [--maps Complex procedural:8000:0.5] [--config CONFIG] [--episodes 20] [--validation] [--per-episode]

Each paper map uses its recommended config (``configs/recommended/MAP.yaml``: frame size, teacher distance), or
``--config`` for every map (a generated map, ``procedural:SEED:DIFFICULTY`` as ``csaot eval --maps`` takes it,
needs one). A label that flips between neighbouring grid cells from step to step cannot be fitted from what the
student observes; ``agents.teacher.smooth`` is the weight a training run gives the teacher, and
``--clearance`` is ``agents.teacher.clearance`` (the teacher's clearance from obstacles; default its own),
``--mover-clearance`` ``agents.teacher.mover_clearance`` (from the movers alone), ``--evade`` ``agents.teacher.evade``
(``speed``: it answers a mover by its speed alone where that clears it), and
``--accel-smooth`` is ``agents.teacher.accel_smooth`` (the same cost for the acceleration; its label's change a
step is reported too). ``--per-episode`` also prints each episode's length (``c``: it ended in a collision), in
the form the results' per-episode lines use, to set beside a trained student's. With more than one map, a last
row per weight pools them (EL as the mean share of each map's max EL).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
MAPS = ("SimpleLoop", "SharpLoop", "Complex", "SingleTurn")


def config_for(map_name: str, config: str | Path | None) -> Path:
    """``config``, or the map's recommended one; a clear exit where it has none (a generated map)."""
    if config is not None:
        return Path(config)
    path = REPO / "configs" / "recommended" / f"{map_name}.yaml"
    if not path.exists():
        raise SystemExit(f"map {map_name!r} has no configs/recommended/{map_name}.yaml: pass --config")
    return path


def measure(
    map_name: str,
    weight: float,
    movers: str,
    episodes: int,
    clearance: float | None = None,
    accel_smooth: float = 0.0,
    *,
    mover_clearance: float | None = None,
    evade: str = "any",
    horizon: int | None = None,
    config: str | Path | None = None,
    validation: bool = False,
) -> dict[str, Any]:
    from csaot_dist.config import load_config
    from csaot_dist.evaluate.baseline_runs import baseline_config
    from csaot_dist.evaluate.episodes import episode_seed, validation_seed
    from csaot_dist.evaluate.evaluate import resolve_maps, with_randomization
    from csaot_dist.runtime.method_env import MethodEnv
    from csaot_dist.runtime.teachers import corner_teacher

    cfg = load_config(config_for(map_name, config))
    (spec,) = resolve_maps([map_name])
    seed_of = validation_seed if validation else episode_seed
    env = MethodEnv(with_randomization(baseline_config(cfg), True), spec)
    # The flags, not the config, set the planner (clearance None: the planner's own 0.6, as the docstring says).
    teacher = corner_teacher(
        spec,
        cfg,
        movers=movers,
        smooth=weight,
        accel_smooth=accel_smooth,
        clearance=clearance,
        mover_clearance=mover_clearance,
        evade=evade,
        **({} if horizon is None else {"horizon": horizon}),
    )
    gap_limit = cfg.agents.teacher.evasion_gap
    lengths, full, steer, change, accel_change, ends = [], 0, [], [], [], []
    evasions, evasion_change = 0, []
    try:
        for i in range(episodes):
            obs, info = env.reset(seed_of(0, i))
            teacher.reset()
            previous, n = None, 0  # the last action: (acceleration, steering)
            last_evasion = None  # the label of the step before, if that was an evasion
            while True:
                if movers == "none":
                    action = teacher.act(obs, info)
                    evading = False
                else:
                    action, blind = teacher.act_and_blind(obs, info)
                    evading = bool(np.abs(action - blind).max() > gap_limit)
                evasions += int(evading)
                if evading and last_evasion is not None:
                    evasion_change.append(float(np.abs(action - last_evasion).sum()))
                last_evasion = action if evading else None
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
        "evasion": evasions / len(steer),  # steer holds every step's label
        "evasion_change": float(np.mean(evasion_change)) if evasion_change else float("nan"),
        "episodes_line": " ".join(ends),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0])
    ap.add_argument("--movers", default="known", choices=("known", "seen", "visible", "none"))
    ap.add_argument("--maps", nargs="+", default=list(MAPS), help="paper maps or procedural:SEED:DIFFICULTY")
    ap.add_argument("--config", default=None, help="the config for every map (default: each map's recommended one)")
    ap.add_argument("--validation", action="store_true", help="the validation episodes, not the test ones")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument(
        "--clearance",
        type=float,
        default=None,
        help="the teacher's clearance from obstacles, m (agents.teacher.clearance; default: CornerFollower's own)",
    )
    ap.add_argument(
        "--mover-clearance",
        type=float,
        default=None,
        help="the teacher's clearance from the movers alone, m (agents.teacher.mover_clearance; default: --clearance)",
    )
    ap.add_argument(
        "--evade",
        default="any",
        choices=("any", "speed"),
        help="how the teacher answers a mover (agents.teacher.evade): any plan, or its speed alone where that clears it",
    )
    ap.add_argument(
        "--accel-smooth",
        type=float,
        default=0.0,
        help="the teacher's cost per unit of acceleration change (agents.teacher.accel_smooth; default 0)",
    )
    ap.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="the teacher's planning horizon in decision steps (agents.teacher.horizon; default: the config's)",
    )
    ap.add_argument("--per-episode", action="store_true", help="print each episode's length after the table row")
    args = ap.parse_args(argv)
    for m in args.maps:  # before the table starts
        config_for(m, args.config)
    print(
        "| smooth weight | map | EL | full length | mean abs steering | mean abs change a step | change >= 0.2 "
        "| acceleration's mean abs change | evasion steps | evasion label's change a step |"
    )
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for w in args.weights:
        rows = []
        for m in args.maps:
            r = measure(
                m,
                w,
                args.movers,
                args.episodes,
                args.clearance,
                args.accel_smooth,
                mover_clearance=args.mover_clearance,
                evade=args.evade,
                horizon=args.horizon,
                config=args.config,
                validation=args.validation,
            )
            rows.append(r)
            print(
                f"| {w:g} | {m} | {r['el']:.1f} / {r['max']} | {r['full']}/{r['episodes']} | {r['steer']:.3f} | "
                f"{r['change']:.3f} | {100 * r['big']:.0f} % | {r['accel_change']:.3f} | {100 * r['evasion']:.1f} % | "
                f"{r['evasion_change']:.3f} |",
                flush=True,
            )
            if args.per_episode:
                print(f"  {m}, smooth {w:g}, movers {args.movers}: {r['episodes_line']}", flush=True)
        if len(rows) > 1:
            share = np.mean([r["el"] / r["max"] for r in rows])
            full = sum(r["full"] for r in rows)
            print(
                f"| {w:g} | all {len(rows)} | {share:.3f} of max | {full}/{sum(r['episodes'] for r in rows)} | | | | | "
                f"{100 * np.mean([r['evasion'] for r in rows]):.1f} % | "
                f"{np.nanmean([r['evasion_change'] for r in rows]):.3f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
