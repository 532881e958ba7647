"""Can the corner teacher's evasions be fitted from the state at all, and with how much data?

The teacher drives generated training maps from encounter starts (a crossing mover within the first steps), its
label plus Gaussian noise executed so that the states spread like a student's. Every step records the privileged
state (target and nearest mover in the tracker's frame, ``env.truth.privileged_vector``), the car's speed,
acceleration and steering, the teacher's label and its mover-blind twin's (``CornerFollower.act_and_blind``). An
MLP fits the evasion, label - blind, from all of that (the blind label an input: the route is not the question);
one map in five is held out. Reported on the evasion steps (|label - blind| > ``agents.teacher.evasion_gap``), on
training and held-out maps: the fit's mean |error| against the floor of driving as the blind twin (predicting 0),
and the share of steps where the fit is nearer the label than the twin is. The training error is what the labels'
own inconsistency leaves (a label the state does not decide); the held-out one what the data size leaves.

    python scripts/evasion_fit.py [--config configs/recommended/all_maps.yaml] [--maps 250] [--episodes 6] \
      [--noise 0.1] [--epochs 40] [--scaling] [--without-mover] [--teacher evade=speed ...]

``--scaling``: fits on 1/8, 1/4, 1/2 and all of the training maps, with equal gradient steps, for the data curve.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
HELD_OUT = 5  # every fifth map


def collect(cfg: Any, maps: int, episodes: int, noise: float, teacher: dict[str, Any], seed: int = 0) -> dict:
    """Steps of the teacher (plus noise) on the first ``maps`` of the config's generated training maps
    (``runtime.procedural_train``'s seeds and difficulties), every episode an encounter start."""
    from csaot_dist.config import config_from_dict
    from csaot_dist.env.procedural import procedural_pool
    from csaot_dist.env.truth import privileged_vector
    from csaot_dist.evaluate.baseline_runs import baseline_config
    from csaot_dist.evaluate.evaluate import resolve_maps
    from csaot_dist.runtime.method_env import MethodEnv
    from csaot_dist.runtime.teachers import corner_teacher

    data = baseline_config(cfg).model_dump(mode="json")
    data["env"]["route_start"] = {**data["env"]["route_start"], "probability": 1.0, "encounter": 1.0}
    env_cfg = config_from_dict(data, "evasion_fit env")
    rng = np.random.default_rng(seed)
    pool = cfg.runtime.procedural_train
    refs = procedural_pool(maps, pool.seed, pool.difficulty)
    map_ix, x, y = [], [], []
    for k, spec in enumerate(resolve_maps(refs)):
        env = MethodEnv(env_cfg, spec)
        planner = corner_teacher(spec, cfg, **teacher)
        try:
            for _ in range(episodes):
                obs, info = env.reset(int(rng.integers(1 << 30)))
                planner.reset()
                while True:
                    label, blind = planner.act_and_blind(obs, info)
                    priv = privileged_vector(info, env.lidar_range, spec.max_episode_length)
                    car = np.concatenate([obs["speed"], obs["acceleration"], obs["steering"]])
                    map_ix.append(k)
                    x.append(np.concatenate([priv, car, blind]))
                    y.append(label - blind)
                    act = np.clip(label + rng.normal(0.0, noise, 2), -0.5, 0.5).astype(np.float32)
                    obs, _, term, trunc, info = env.step({"navigation": act})
                    if term or trunc:
                        break
        finally:
            env.close()
    return {"map": np.array(map_ix), "x": np.stack(x).astype(np.float32), "y": np.stack(y).astype(np.float32)}


def fit(d: dict, columns: list[int], gap: float, epochs: int, share: float = 1.0, hidden: int = 256) -> dict | None:
    """Fit label - blind on the training maps (the first ``share`` of them); errors on the evasion steps (None
    where the training or the held-out maps have none)."""
    import torch

    torch.manual_seed(0)
    test = d["map"] % HELD_OUT == 0
    train = ~test & (d["map"] <= share * d["map"].max())
    evasion = np.abs(d["y"]).max(1) > gap
    if not (train & evasion).any() or not (test & evasion).any():
        return None  # too few maps for this share: nothing to fit or to hold out
    x, y = torch.tensor(d["x"][:, columns]), torch.tensor(d["y"])
    tr = torch.tensor(train)
    mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-6
    x = (x - mu) / sd
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, hidden), torch.nn.Tanh(),
        torch.nn.Linear(hidden, 2),
    )  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    weight = torch.where(torch.tensor(evasion), 11.0, 1.0)  # the generalist's evasion_weight 10
    xt, yt, wt = x[tr], y[tr], weight[tr]
    for _ in range(epochs):
        order = torch.randperm(len(xt))
        for b in range(0, len(xt), 512):
            i = order[b : b + 512]
            loss = ((((net(xt[i]) - yt[i]) ** 2).sum(-1)) * wt[i]).sum() / wt[i].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        err = np.abs(net(x).numpy() - d["y"]).sum(1)
    blind = np.abs(d["y"]).sum(1)
    out = {"steps": int(train.sum()), "evasions": int((train & evasion).sum())}
    for name, m in (("train", train & evasion), ("held_out", test & evasion)):
        out[name] = {
            "error": float(err[m].mean()),
            "blind": float(blind[m].mean()),
            "nearer": float((err[m] < blind[m]).mean()),
        }
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(REPO / "configs" / "recommended" / "all_maps.yaml"))
    ap.add_argument("--maps", type=int, default=250, help="generated training maps (one in five held out)")
    ap.add_argument("--episodes", type=int, default=6, help="encounter-start episodes per map")
    ap.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian noise on the executed label")
    ap.add_argument("--epochs", type=int, default=40, help="passes over the full training set")
    ap.add_argument("--scaling", action="store_true", help="also fit on 1/8, 1/4 and 1/2 of the training maps")
    ap.add_argument("--without-mover", action="store_true", help="also fit without the mover's part of the state")
    ap.add_argument("--teacher", nargs="*", default=[], metavar="KEY=VALUE", help="agents.teacher overrides")
    args = ap.parse_args(argv)
    from csaot_dist.config import load_config
    from csaot_dist.env.truth import MOVER_STATE
    from csaot_dist.runtime.teachers import teacher_overrides

    cfg = load_config(args.config)
    try:
        overrides = teacher_overrides(cfg, args.teacher)
    except ValueError as e:
        ap.error(f"--teacher: {e}")
    t0 = time.perf_counter()
    d = collect(cfg, args.maps, args.episodes, args.noise, overrides)
    gap = cfg.agents.teacher.evasion_gap
    evasion = np.abs(d["y"]).max(1) > gap
    print(
        f"{len(d['y'])} steps on {args.maps} maps in {time.perf_counter() - t0:.0f} s; evasion steps {evasion.mean():.1%}"
    )
    print(
        "| fit | training steps | evasion steps | evasion |error|, training maps (blind) | nearer the label | "
        "held-out maps (blind) | nearer the label |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    columns = list(range(d["x"].shape[1]))
    fits: list[tuple[str, list[int], float]] = []
    if args.scaling:
        fits += [(f"{s:g} of the maps", columns, s) for s in (0.125, 0.25, 0.5)]
    fits.append(("all", columns, 1.0))
    if args.without_mover:
        fits.append(
            ("all, without the mover", [c for c in columns if c not in range(MOVER_STATE.start, MOVER_STATE.stop)], 1.0)
        )
    for name, cols, share in fits:
        r = fit(d, cols, gap, max(1, int(args.epochs / share)), share)  # equal gradient steps per fit
        if r is None:
            print(f"| {name} | no evasion steps to fit or hold out: more --maps | | | | | |")
            continue
        tr, ho = r["train"], r["held_out"]
        print(
            f"| {name} | {r['steps']} | {r['evasions']} | {tr['error']:.3f} ({tr['blind']:.3f}) | {tr['nearer']:.1%} | "
            f"{ho['error']:.3f} ({ho['blind']:.3f}) | {ho['nearer']:.1%} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
