"""Ablations the paper's discussion asks for: CSAOT with one part removed or swapped, same budget.

    csaot ablations --map SingleTurn --seeds 0 1 2 --env-steps 15000
    csaot ablations --method csaot-gt --base recommended/SimpleLoop.yaml --map SimpleLoop \
        --env-steps 150000 --episodes 20

Variants of ``--method csaot`` (the paper's method; each a set of ``--set`` overrides on top of ``--base``):
  full        CSAOT as shipped: MoP heads (softmax gate), LSTM, task rewards
  no-mop      a plain MLP policy head per agent (``agents.use_mop=false``)
  noisy-gate  the MoP's noisy top-K gate with its load-balancing loss (``agents.mop.gate=noisy``)
  no-task     the first layer learns from the global reward (``agents.task_rewards=false``)
  no-lstm     no memory (``agents.use_lstm=false``)
Variants of ``--method csaot-gt`` (each of its switches removed, one at a time, from a ``--base`` that
uses them all, e.g. ``recommended/SimpleLoop.yaml``):
  full                   the base as it is
  no-curriculum          no start-state curriculum (``env.route_start.probability=0``)
  no-teacher             no teacher (``agents.teacher.enabled=false``)
  no-privileged-critic   the critic reads what the actor reads (``agents.critic.privileged=false``)
  no-pretrained-encoder  a CNN trained from scratch instead of the pre-trained encoder (``agents.encoder.kind=cnn``)
  no-supervised          the first layer on PPO and its task rewards (``agents.first_layer=ppo``)
Each variant runs through ``csaot generalize``'s machinery (train on the map, test on it
deterministically), so every cell is an ordinary MLflow training run with a nested eval run.
``--reuse VARIANT=PARENT_RUN_ID`` takes a variant's cells from an earlier generalization run (e.g.
the protocol's CSAOT cells for ``full``) instead of training them again.

Prints a Markdown table (EL, CR, full-length and collision rates, mean ± std over seeds and
episodes) and writes the learning curves of every variant to ``--figure``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

VARIANTS: dict[str, list[str]] = {
    "full": [],
    "no-mop": ["agents.use_mop=false"],
    "noisy-gate": ["agents.mop.gate=noisy"],
    "no-task": ["agents.task_rewards=false"],
    "no-lstm": ["agents.use_lstm=false"],
}
GT_VARIANTS: dict[str, list[str]] = {
    "full": [],
    "no-curriculum": ["env.route_start.probability=0"],
    "no-teacher": ["agents.teacher.enabled=false"],
    "no-privileged-critic": ["agents.critic.privileged=false"],
    "no-pretrained-encoder": ["agents.encoder.kind=cnn"],
    "no-supervised": ["agents.first_layer=ppo"],
}
METHOD_VARIANTS = {"csaot": VARIANTS, "csaot-gt": GT_VARIANTS}


def generalization_config(
    variant: str,
    map_name: str,
    seeds: list[int],
    env_steps: int,
    episodes: int,
    base: str,
    extra: list[str],
    method: str = "csaot",
):
    """The one-map, one-method generalization job that trains and tests ``variant`` of ``method``."""
    from csaot_dist.evaluate import load_generalization_config

    variants = METHOD_VARIANTS[method]
    if variant not in variants:
        raise SystemExit(f"unknown {method} variant {variant!r}; variants are {', '.join(variants)}")
    overrides = [*extra, *variants[variant]]
    suffix = "" if method == "csaot" else f"-{method}"
    return load_generalization_config(
        Path("configs/generalization.yaml"),
        [
            f"experiment=ablations{suffix}-{map_name}",
            f"run_name={variant}",
            f"base_config={base}",
            f"methods=[{method}]",
            f"train_maps=[{map_name}]",
            f"test_maps=[{map_name}]",
            f"seeds=[{', '.join(map(str, seeds))}]",
            f"budget={{env_steps: {env_steps}}}",
            f"eval={{episodes: {episodes}, seed: 0}}",
            "procedural.count=0",
            f"overrides=[{', '.join(repr(o) for o in overrides)}]",
        ],
    )


def cells_from_run(uri: str, parent_run_id: str, map_name: str, method: str = "csaot"):
    """The (train run, eval episodes) of every ``method`` cell of an earlier generalization run on ``map_name``."""
    import tempfile

    from mlflow import MlflowClient

    from csaot_dist.evaluate.cells import EVAL_TAG
    from csaot_dist.evaluate.generalize import Cell
    from csaot_dist.evaluate.tables import episodes_from_csv

    client = MlflowClient(uri)
    runs = client.search_runs(
        [client.get_run(parent_run_id).info.experiment_id], f"tags.mlflow.parentRunId = '{parent_run_id}'"
    )
    cells = []
    for r in runs:
        if r.data.params.get("agents.method") != method or r.data.params.get("env.map") != map_name:
            continue
        # the cell's own eval run (tagged by the generalization job), never a blind or validation one
        evals = client.search_runs(
            [r.info.experiment_id], f"tags.mlflow.parentRunId = '{r.info.run_id}' and tags.`{EVAL_TAG}` LIKE '%'"
        )
        if not evals:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            text = Path(client.download_artifacts(evals[0].info.run_id, "eval/episodes.csv", tmp)).read_text()
        episodes = [e for e in episodes_from_csv(text) if e.map == map_name]
        cells.append(
            Cell(method, map_name, int(r.data.params["runtime.seed"]), r.info.run_id, evals[0].info.run_id, episodes)
        )
    if not cells:
        raise SystemExit(f"no {method} cells on {map_name} with an eval run under generalization run {parent_run_id}")
    return cells


def row(variant: str, cells) -> list[str]:
    from csaot_dist.evaluate.tables import pm, summarize

    s = summarize(cells[0].train_map, [e for c in cells for e in c.episodes])
    return [
        variant,
        str(len(cells)),
        f"{pm(s.el_mean, s.el_std, 1)} / {s.max_length}",
        pm(s.cr_mean, s.cr_std),
        f"{s.success_rate:.0%}",
        f"{s.collision_rate:.0%}",
    ]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot ablations", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--map", default="SingleTurn")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--env-steps", type=int, default=15000, help="training budget per cell")
    ap.add_argument("--episodes", type=int, default=5, help="deterministic test episodes per cell")
    ap.add_argument(
        "--method",
        default="csaot",
        choices=list(METHOD_VARIANTS),
        help="csaot: the paper's parts; csaot-gt: each ground-truth switch removed in turn",
    )
    ap.add_argument(
        "--variants",
        nargs="+",
        default=None,
        help=f"csaot: {', '.join(VARIANTS)}; csaot-gt: {', '.join(GT_VARIANTS)} (default: all of the method's)",
    )
    ap.add_argument("--base", default="smoke.yaml", help="experiment YAML in configs/ every cell starts from")
    ap.add_argument("--set", dest="extra", action="append", default=[], help="override for every cell")
    ap.add_argument("--reuse", action="append", default=[], metavar="VARIANT=PARENT_RUN_ID")
    ap.add_argument("--uri", default=None, help="tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db)")
    ap.add_argument("--figure", type=Path, default=Path("docs/figures/ablations.png"))
    args = ap.parse_args(argv)
    variants = args.variants or list(METHOD_VARIANTS[args.method])

    from csaot_dist.env.maps import load_map
    from csaot_dist.evaluate import generalize
    from csaot_dist.evaluate.generalize import training_curves
    from csaot_dist.evaluate.plots import seed_curves
    from csaot_dist.evaluate.tables import markdown_table
    from csaot_dist.tracking import resolve_uri
    from csaot_dist.tracking.figures import plt

    uri = resolve_uri(args.uri)
    reuse = dict(r.split("=", 1) for r in args.reuse)
    results, curves = {}, {}
    for variant in variants:
        if variant in reuse:
            cells = cells_from_run(uri, reuse[variant], args.map, args.method)
        else:
            g = generalization_config(
                variant, args.map, args.seeds, args.env_steps, args.episodes, args.base, args.extra, args.method
            )
            cells = generalize(g, uri=uri, show_progress=False).cells
        results[variant] = cells
        for (_, name), per_seed in training_curves(cells, uri).items():
            curves[(variant, name)] = per_seed
        print(f"{variant}: {row(variant, cells)}", file=sys.stderr, flush=True)

    print(
        markdown_table(
            ["variant", "seeds", "EL", "CR", "full-length", "collision"],
            [row(v, c) for v, c in results.items()],
            f"Ablations of {args.method} on {args.map}, {args.env_steps} env steps per seed",
        )
    )
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    fig = seed_curves(
        curves,
        {args.map: load_map(args.map).max_episode_length},
        title=f"Ablations on {args.map}: training EL (mean ± std over seeds)",
    )
    fig.savefig(args.figure, dpi=120)
    plt.close(fig)
    print(f"learning curves: {args.figure}")


if __name__ == "__main__":
    main()
