"""The corner teacher's cost: ``CornerFollower.act`` on recorded states, optionally side by side with the
same class at another git revision (that revision's env package loaded beside this one), with the actions compared.

    csaot bench teacher [--against REV] [--evasion] [--episodes 3] [--repeats 4]

States come from seeded ``FollowTarget`` episodes (distance 7 m) on SharpLoop and Complex under the
evaluation randomisation, so they include corners and crossing obstacles; each repeat replays every
episode through a fresh ``reset`` of each teacher, alternating which goes first. A csaot-gt worker with
``agents.teacher.kind: corner`` calls ``act`` once per env step (the label of every state).

``--evasion``: ``agents.teacher.evasion_weight``'s labels, side by side on the same states: ``act`` alone,
``act_and_blind`` (the mover-blind label from the same search), and ``act`` plus a mover-blind copy's ``act``
(two plans, what the sampler did before ``act_and_blind``), with the blind labels compared.
"""

from __future__ import annotations

import argparse
import importlib
import io
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

# Any folder of the checkout will do for git; the revision's path is from the repository root.
HERE = Path(__file__).resolve().parent
MAPS = ("SharpLoop", "Complex")


def record(episodes: int) -> list[tuple[str, list]]:
    import gymnasium as gym

    import csaot_dist  # noqa: F401  (registers the env)
    from csaot_dist.config import EpisodeRandomization
    from csaot_dist.env.scripted import FollowTarget
    from csaot_dist.evaluate.episodes import episode_seed

    rand = EpisodeRandomization.evaluation()  # csaot eval's test setting
    cases = []
    for m in MAPS:
        env = gym.make("csaot/Tracking-v0", map=m, frame_size=(64, 64), randomize=rand.model_dump())
        driver = FollowTarget(distance=7.0)
        for i in range(episodes):
            obs, info = env.reset(seed=episode_seed(0, i))
            driver.reset()
            case = [(obs, info)]
            for _ in range(200):
                obs, _, term, trunc, info = env.step(driver.act(obs, info))
                if term or trunc:
                    break
                case.append((obs, info))
            cases.append((m, case))
        env.close()
    return cases


def load_at(rev: str):
    """``csaot_dist.env`` as of git revision ``rev``, imported beside this one as ``csaot_dist_at_rev.env``
    (its own imports of ``csaot_dist.env`` rewritten to match; what it imports from the rest of the package
    is this tree's), and its ``scripted`` module, which has CornerFollower at every revision."""
    top = subprocess.run(
        ["git", "-C", str(HERE), "rev-parse", "--show-toplevel"], capture_output=True, text=True, check=True
    ).stdout.strip()
    archive = subprocess.run(
        ["git", "-C", top, "archive", "--format=tar", f"{rev}:csaot_dist/env"], capture_output=True, check=True
    ).stdout
    root = Path(tempfile.mkdtemp(prefix="csaot-teacher-"))
    pkg = root / "csaot_dist_at_rev"
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(pkg / "env", filter="data")
    (pkg / "__init__.py").write_text("")  # not the package's own: that would register the env id again
    for f in (pkg / "env").glob("*.py"):
        f.write_text(f.read_text().replace("csaot_dist.env", "csaot_dist_at_rev.env"))
    sys.path.insert(0, str(root))
    try:
        return importlib.import_module("csaot_dist_at_rev.env.scripted")
    finally:
        sys.path.remove(str(root))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot bench teacher", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--against", help="git revision whose CornerFollower runs beside this one")
    ap.add_argument("--evasion", action="store_true", help="time the mover-blind label's ways instead")
    ap.add_argument("--episodes", type=int, default=3, help="FollowTarget episodes per map")
    ap.add_argument("--repeats", type=int, default=4)
    args = ap.parse_args(argv)
    import torch

    from csaot_dist.env import scripted
    from csaot_dist.env.maps import load_map

    torch.set_num_threads(1)
    cases = record(args.episodes)
    if args.evasion:
        evasion(cases, args.episodes, args.repeats)
        return
    mods = {"now": scripted}
    if args.against:
        mods[args.against] = load_at(args.against)
    teachers = {(k, m): mod.CornerFollower.for_map(load_map(m), 1.0, 6.0) for k, mod in mods.items() for m in MAPS}
    seconds = dict.fromkeys(mods, 0.0)
    actions: dict[str, list] = {k: [] for k in mods}
    n = 0
    for rep in range(args.repeats):
        order = list(mods) if rep % 2 == 0 else list(reversed(mods))
        for m, case in cases:
            for k in order:
                teacher = teachers[(k, m)]
                teacher.reset()
                for obs, info in case:
                    # CPU time of this (single-threaded) process, not wall time: on a busy machine a
                    # preemption inside one act would otherwise count against whichever teacher it hit.
                    t = time.process_time()
                    a = teacher.act(obs, info)
                    seconds[k] += time.process_time() - t
                    if rep == 0:
                        actions[k].append(a)
        n += sum(len(c) for _, c in cases)
    print(
        f"{n // args.repeats} states ({args.episodes} FollowTarget episodes on each of {', '.join(MAPS)}), "
        f"{args.repeats} repeats"
    )
    print("| CornerFollower | CPU ms per act | ratio |")
    print("|---|---:|---:|")
    base = seconds[args.against] if args.against else seconds["now"]
    for k in mods:
        print(f"| {k} | {1e3 * seconds[k] / n:.3f} | {seconds[k] / base:.2f} |")
    if args.against:
        a, b = np.array(actions["now"]), np.array(actions[args.against])
        differ = int((np.abs(a - b) > 1e-6).any(axis=1).sum())
        print(f"\nactions differ on {differ} of {len(a)} states (largest difference {np.abs(a - b).max():.2e})")


def evasion(cases: list[tuple[str, list]], episodes: int, repeats: int) -> None:
    """The three ways of labelling a state with the teacher's action and its mover-blind one, timed in turn."""
    import copy

    from csaot_dist.env.corner_follower import CornerFollower
    from csaot_dist.env.maps import load_map

    def alone(t, obs, info):
        return t[0].act(obs, info), None

    def shared(t, obs, info):
        return t[0].act_and_blind(obs, info)

    def two_plans(t, obs, info):
        return t[0].act(obs, info), t[1].act(obs, info)

    ways = {"act": alone, "act_and_blind": shared, "act + blind copy's act": two_plans}
    seconds = dict.fromkeys(ways, 0.0)
    blind: dict[str, list] = {k: [] for k in ways}
    n = 0
    for rep in range(repeats):
        order = list(ways) if rep % 2 == 0 else list(reversed(ways))
        for m, case in cases:
            for k in order:
                teacher = CornerFollower.for_map(load_map(m), 1.0, 6.0)
                twin = copy.copy(teacher)
                twin.movers = "none"
                twin.reset()
                for obs, info in case:
                    t = time.process_time()  # CPU time, as main()'s
                    _, b = ways[k]((teacher, twin), obs, info)
                    seconds[k] += time.process_time() - t
                    if rep == 0 and b is not None:
                        blind[k].append(b)
        n += sum(len(c) for _, c in cases)
    print(f"{n // repeats} states ({episodes} FollowTarget episodes on each of {', '.join(MAPS)}), {repeats} repeats")
    print("| label | CPU ms per state | ratio to act |")
    print("|---|---:|---:|")
    for k in ways:
        print(f"| {k} | {1e3 * seconds[k] / n:.3f} | {seconds[k] / seconds['act']:.2f} |")
    a, b = np.array(blind["act_and_blind"]), np.array(blind["act + blind copy's act"])
    print(f"\nblind labels differ on {int((a != b).any(axis=1).sum())} of {len(a)} states")


if __name__ == "__main__":
    main()
