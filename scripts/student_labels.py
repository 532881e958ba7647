"""A trained student beside its corner teacher: does it act as the teacher would where the movers matter?

The student drives (deterministically, as ``csaot eval`` does) the randomised episodes of each map; at every step
a corner teacher with the run's ``agents.teacher`` settings labels the state with its plan and its mover-blind
twin's, as in training (``CornerFollower.act_and_blind``). On the evasion steps (the two labels part by more than
``agents.teacher.evasion_gap``) and on the others: the student's mean |gap| to the teacher's label and to the blind
twin's, per action part, and the share of evasion steps where it is nearer the teacher than the twin. With
``--before-collisions N``, the last N steps before each collision (student, teacher, blind twin). With ``--takeover teacher``
the teacher's label is executed on each evasion step instead of the student's navigation action (the student drives
every other step): the share of max EL that a student that evaded exactly as its teacher would reach, the ceiling of
what learning the evasions can give; ``--takeover brake`` brakes at full there, keeping the student's steering (a
student that knew only when to evade, not how). ``--teacher KEY=VALUE`` changes the teacher's settings (validated as
``agents.teacher``), to read another teacher's evasions.

    python scripts/student_labels.py --run RUN --uri sqlite:///mlflow.db --maps procedural:8000:0.5 Complex [--episodes 5] [--validation] [--before-collisions 5] [--takeover teacher|brake] [--teacher evade=speed ...]
    python scripts/student_labels.py --config CONFIG --checkpoint DIR --maps ...   (a run's checkpoints folder)
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np


def measure(
    cfg: Any,
    weights: Any,
    maps: list[str],
    episodes: int,
    validation: bool,
    takeover: str | None = None,
    teacher: dict[str, Any] | None = None,
) -> dict[str, Any]:
    from csaot_dist.env.spaces import NAV_BOUND
    from csaot_dist.evaluate.episodes import build_eval_policy, episode_seed, privileged_vector, validation_seed
    from csaot_dist.evaluate.evaluate import eval_randomization, resolve_maps, with_randomization
    from csaot_dist.runtime.method_env import MethodEnv
    from csaot_dist.runtime.teachers import corner_teacher

    cfg = with_randomization(cfg, eval_randomization(True))
    policy = build_eval_policy(cfg, weights)
    t = cfg.agents.teacher
    overrides = {"movers": "known" if t.movers == "none" else t.movers, **(teacher or {})}  # the twin knows the movers
    seed_of = validation_seed if validation else episode_seed
    steps: list[dict[str, Any]] = []  # one per step: map, episode, step, student / teacher / blind, what it hit
    ends = []
    for spec in resolve_maps(maps):
        env = MethodEnv(cfg, spec)
        planner = corner_teacher(spec, cfg, **overrides)
        try:
            for i in range(episodes):
                obs, info = env.reset(seed_of(0, i))
                planner.reset()
                state, start, k = None, True, 0
                while True:
                    kwargs = {}
                    if getattr(policy, "reads_privileged", False):  # agents.mover_input, a diagnostic
                        kwargs["privileged"] = privileged_vector(info, env.lidar_range, spec.max_episode_length)
                    out = policy.act(obs, state, start=start, deterministic=True, **kwargs)
                    label, blind = planner.act_and_blind(obs, info)
                    student = np.asarray(out.actions["navigation"], dtype=np.float64)[:2]
                    actions = out.actions
                    if takeover and np.abs(label - blind).max() > t.evasion_gap:  # the teacher drives the evasion
                        nav = np.array(actions["navigation"], dtype=np.float32, copy=True)
                        if takeover == "teacher":
                            nav[:2] = label
                        else:  # "brake": full brake, the student's own steering
                            nav[0] = -NAV_BOUND
                        actions = {**actions, "navigation": nav}
                    obs, _, term, trunc, info = env.step(actions)
                    hit = info["collided_with"] if info["collision"] else ""
                    executed = np.asarray(actions["navigation"], dtype=np.float64)[:2]
                    steps.append(
                        dict(map=spec.name, episode=i, step=k, s=student, t=label, b=blind, e=executed, hit=hit)
                    )
                    k += 1
                    if term or trunc:
                        ends.append((spec.name, k, spec.max_episode_length, hit))
                        break
                    state, start = out.state, False
        finally:
            env.close()
    S, T, B, E = (np.array([row[key] for row in steps], dtype=np.float64).reshape(-1, 2) for key in "stbe")
    evasion = np.abs(T - B).max(axis=1) > t.evasion_gap
    return {"steps": steps, "S": S, "T": T, "B": B, "E": E, "evasion": evasion, "ends": ends, "gap": t.evasion_gap}


def report(r: dict[str, Any], before: int) -> None:
    S, T, B, ev = r["S"], r["T"], r["B"], r["evasion"]
    share: dict[str, list[float]] = {}
    for name, k, max_el, hit in r["ends"]:
        print(f"{name}: EL {k}/{max_el}{' hit ' + hit if hit else ''}")
        share.setdefault(name, []).append(k / max_el)
    print("share of max EL: " + ", ".join(f"{m} {np.mean(v):.2f}" for m, v in share.items()))
    print(f"\nsteps {len(S)}, evasion steps {int(ev.sum())} ({ev.mean():.1%}; evasion_gap {r['gap']})")
    print("| steps | n | student - teacher: acceleration | steering | student - blind twin: acceleration | steering |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, m in (("evasion", ev), ("other", ~ev)):
        if not m.any():
            print(f"| {name} | 0 | | | | |")
            continue
        st, sb = np.abs(S - T)[m].mean(axis=0), np.abs(S - B)[m].mean(axis=0)
        print(f"| {name} | {int(m.sum())} | {st[0]:.3f} | {st[1]:.3f} | {sb[0]:.3f} | {sb[1]:.3f} |")
    if ev.any():
        nearer = np.linalg.norm(S - T, axis=1) < np.linalg.norm(S - B, axis=1)
        print(f"evasion steps where the student is nearer the teacher than the blind twin: {nearer[ev].mean():.1%}")
    if before > 0:
        print("\nbefore each collision: step, student / teacher / blind twin (acceleration, steering), E: evasion step")
        rows = r["steps"]
        for j, row in enumerate(rows):
            if not row["hit"]:
                continue
            print(f"{row['map']} episode {row['episode']}: hit {row['hit']} at step {row['step'] + 1}")
            for q in range(max(0, j - before + 1), j + 1):
                if (rows[q]["map"], rows[q]["episode"]) != (row["map"], row["episode"]):
                    continue
                s, t, b = (f"({v[0]:+.2f}, {v[1]:+.2f})" for v in (S[q], T[q], B[q]))
                print(f"  {rows[q]['step']:3d}  {s}  {t}  {b}  {'E' if ev[q] else ''}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", help="the training run (its config and checkpoints from the store)")
    ap.add_argument("--uri", default=None, help="MLflow tracking URI of --run")
    ap.add_argument("--config", help="instead of --run: the training config...")
    ap.add_argument("--checkpoint", help="...and the folder holding each role's ROLE.pt")
    ap.add_argument("--maps", nargs="+", required=True, help="paper maps or procedural:SEED:DIFFICULTY")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--validation", action="store_true", help="the validation episodes, not the test ones")
    ap.add_argument("--before-collisions", type=int, default=0, metavar="N", help="print the N steps before each")
    ap.add_argument("--teacher", nargs="*", default=[], metavar="KEY=VALUE", help="agents.teacher overrides")
    ap.add_argument(
        "--takeover",
        choices=("teacher", "brake"),
        help="on every evasion step execute the teacher's label, or a full brake with the student's steering",
    )
    args = ap.parse_args(argv)
    if (args.run is None) == (args.config is None) or (args.config is None) != (args.checkpoint is None):
        ap.error("give --run, or --config with --checkpoint")
    from csaot_dist.config import load_config
    from csaot_dist.evaluate.trained import load_weights
    from csaot_dist.runtime.teachers import teacher_overrides
    from csaot_dist.tracking import load_run_config

    cfg = load_run_config(args.uri, args.run) if args.run else load_config(args.config)
    try:
        overrides = teacher_overrides(cfg, args.teacher)
    except ValueError as e:
        ap.error(f"--teacher: {e}")
    weights = load_weights(cfg, args.run or "", args.uri, args.checkpoint)
    r = measure(cfg, weights, args.maps, args.episodes, args.validation, args.takeover, overrides)
    report(r, args.before_collisions)


if __name__ == "__main__":
    main()
