"""``csaot ablations``: the method with one part removed or swapped at a time, each variant trained on the
same seeds and budget and tested as a study is (csaot_dist/evaluate/study.py): randomised test episodes, the
blind control, the zero-action, random and scripted baselines on the same episodes, bootstrap intervals over
seeds, IQM, the learning curves and their area. A last table says what each part is worth: the variant's
test EL and AUC less the full method's, with intervals, and P(full > variant).

    csaot ablations --base studies/csaot-ae_SingleTurn.yaml --env-steps 20000 --seeds 0 1 2
    csaot ablations --method csaot-gt --base recommended/SimpleLoop.yaml --env-steps 150000 --seeds 0 1 2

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
Every cell is an ordinary MLflow training run (tag ``study.cell``) with its nested eval runs in experiment
``ablations[-METHOD]-MAP``; a finished cell is reused when the command is run again (so is a run of the same
training config finished by a study or ``csaot generalize``), so a long ablation runs across sessions. A cell
stops at ``--env-steps`` or at the base config's own clock, whichever comes first: the table gives the env
steps each variant reached.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from csaot_dist.config import load_config
from csaot_dist.env.maps import load_map
from csaot_dist.evaluate.statistics import difference_ci, probability_of_improvement
from csaot_dist.evaluate.study import Arm, StudyResult, run_study
from csaot_dist.evaluate.tables import markdown_table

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


def arms(
    method: str, variants: list[str], base: str, map_name: str | None, env_steps: int | None, extra: list[str]
) -> list[Arm]:
    """One study arm per variant: ``base`` (a path, or one under configs/) with ``extra``, the budget, the experiment and the
    variant's overrides on top (the variant's last, so that it wins)."""
    table = METHOD_VARIANTS[method]
    config = Path(base) if Path(base).is_file() else Path("configs") / base
    if not config.is_file():
        raise SystemExit(f"--base {base}: no such file (as given, or under configs/)")
    cfg = load_config(config, extra)
    if cfg.agents.method != method:
        raise SystemExit(f"--base {base} trains {cfg.agents.method!r}, not --method {method!r}")
    map_name = map_name or cfg.env.map
    suffix = "" if method == "csaot" else f"-{method}"
    common = [
        *extra,
        *([f"env.map={map_name}"] if map_name != cfg.env.map else []),
        *([f"runtime.budget.env_steps={env_steps}"] if env_steps else []),
        f"tracking.experiment=ablations{suffix}-{load_map(map_name).name}",
    ]
    out = []
    for variant in variants:
        if variant not in table:
            raise SystemExit(f"unknown {method} variant {variant!r}; variants are {', '.join(table)}")
        out.append(Arm(f"{method} [{config.stem}] {variant}", config, (*common, *table[variant])))
    return out


def worth_table(result: StudyResult, labels: dict[str, str], map_name: str) -> str:
    """What each part is worth: every variant's test EL and AUC less the full method's (bootstrap intervals over
    each one's seeds), P(full > variant) on the test EL, and the env steps its cells reached."""
    full = labels["full"]

    def seed_els(label: str) -> list[float]:
        return [float(np.mean([e.length for e in c["eval"] if e.map == map_name])) for c in result.cells[label]]

    def reached(label: str) -> str:
        steps = [int(c["run"].data.metrics.get("perf/env_steps", 0)) for c in result.cells[label]]
        return f"{min(steps)}–{max(steps)}" if min(steps) != max(steps) else str(steps[0])

    rows = []
    for variant, label in labels.items():
        el = seed_els(label)
        d, lo, hi = difference_ci(el, seed_els(full))
        has_auc = result.auc[label].size > 0 and result.auc[full].size > 0  # none where no seed reached the span
        da, alo, ahi = difference_ci(result.auc[label], result.auc[full]) if has_auc else (np.nan,) * 3
        p, plo, phi = probability_of_improvement(seed_els(full), el)
        same = variant == "full"
        rows.append(
            [
                variant,
                str(len(el)),
                f"{np.mean(el):.1f}",
                "–" if same else f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]",
                f"{np.mean(result.auc[label]):.2f}" if result.auc[label].size else "–",
                "–" if same or not has_auc else f"{da:+.2f} [{alo:+.2f}, {ahi:+.2f}]",
                "–" if same else f"{p:.2f} [{plo:.2f}, {phi:.2f}]",
                reached(label),
            ]
        )
    return markdown_table(
        [
            "variant",
            "seeds",
            "test EL",
            "Δ test EL vs full [95 % CI]",
            "AUC",
            "Δ AUC vs full [95 % CI]",
            "P(full > variant) [95 % CI]",
            "env steps reached",
        ],
        rows,
        "What each part is worth (a part matters where its Δ interval excludes 0)",
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="csaot ablations", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--method", default="csaot", choices=list(METHOD_VARIANTS), help="whose parts are removed")
    ap.add_argument(
        "--base", default="studies/csaot-ae_SingleTurn.yaml", help="experiment YAML (a path, or one under configs/)"
    )
    ap.add_argument("--map", default=None, help="training and test map (default: the base config's)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--env-steps", type=int, default=None, help="training budget per cell (default: the base's)")
    ap.add_argument("--episodes", type=int, default=20, help="randomised test episodes per cell")
    ap.add_argument(
        "--variants",
        nargs="+",
        default=None,
        help=f"csaot: {', '.join(VARIANTS)}; csaot-gt: {', '.join(GT_VARIANTS)} (default: all of the method's)",
    )
    ap.add_argument("--set", dest="extra", action="append", default=[], help="override for every cell")
    ap.add_argument("--uri", default=None, help="tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db)")
    ap.add_argument("--out", type=Path, default=None, help="folder for results.md and curves.png")
    args = ap.parse_args(argv)
    variants = args.variants or list(METHOD_VARIANTS[args.method])
    if "full" not in variants:
        variants = ["full", *variants]  # what every part is measured against

    from csaot_dist.tracking import resolve_uri

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    study_arms = arms(args.method, variants, args.base, args.map, args.env_steps, args.extra)
    map_name = load_map(load_config(study_arms[0].config, list(study_arms[0].sets)).env.map).name
    out = args.out or Path("results") / "ablations" / f"{args.method}-{map_name}"
    result = run_study(study_arms, args.seeds, resolve_uri(args.uri), out, episodes=args.episodes)
    md = result.markdown + "\n" + worth_table(result, dict(zip(variants, (a.label for a in study_arms))), map_name)
    (out / "results.md").write_text(md)
    print(md)
    print(f"tables and learning curves: {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
