"""A seeded study of one or more configs: train each on N seeds, test each trained run on
randomised episodes and with its frames blanked (the blind control), and write the results table
beside the zero-action, random and FollowTarget baselines on the same maps and episodes.

Each (config, seed) is one cell: a training run tagged ``study.cell`` in the config's MLflow
experiment plus its two nested eval runs. A cell that already finished (in an earlier session, say)
is reused, not retrained, so a long study is run in pieces: rerun the same command until it has
every cell; so is a run with the same training config that another study or ``csaot generalize``
finished (tag ``generalize.config``, evaluate/cells.py), whichever experiment holds it. The table's EL
is the mean over seeds of each seed's mean over its test episodes, with a percentile bootstrap 95 %
interval over the seeds (``tables.seed_means_ci``); full-length % and CR pool the episodes. The
learning curves (training EL against env steps, binned, mean over seeds) and their area under the
curve (AUC: the binned curve's mean, i.e. normalised by the budget) are written too. The machinery is
csaot_dist/evaluate/study.py (``csaot ablations`` runs on it too).

    python scripts/study.py configs/recommended/SingleTurn.yaml --seeds 0 1 2 3 4 \
        --uri sqlite:///study.db --out docs/results/singleturn

``--validation N`` adds each seed's N validation episodes (``csaot eval --validation``: seeds no reported number
comes from) and their own table with the probability of improvement, to choose between configs on.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from csaot_dist.evaluate.study import config_arm, map_names, run_study


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("configs", nargs="+", type=Path)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--set", dest="sets", action="append", default=[], help="override for every config")
    ap.add_argument(
        "--maps",
        nargs="+",
        default=None,
        help="test maps, space- or comma-separated as csaot eval's (default: each config's env.map)",
    )
    ap.add_argument(
        "--procedural",
        action="append",
        default=[],
        metavar="COUNT:SEED:DIFFICULTY",
        help="add COUNT unseen generated test maps from SEED on, each checked solvable by FollowTarget "
        "(evaluate.solvable_procedural); repeatable, e.g. --procedural 5:7000:0.5 --procedural 5:7100:0.8",
    )
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument(
        "--validation",
        type=int,
        default=0,
        metavar="N",
        help="also evaluate each seed on N validation episodes (episodes no reported number comes from: choose "
        "between configs on these) and add their table; 0: off",
    )
    ap.add_argument("--uri", default="sqlite:///mlflow.db")
    ap.add_argument("--out", type=Path, required=True, help="folder for results.md and curves.png")
    ap.add_argument(
        "--auc-budget",
        type=int,
        default=None,
        help="env steps the learning curves and their AUC cover (default: each config's budget); "
        "compare methods at a budget where neither saturates",
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    result = run_study(
        [config_arm(c, args.sets) for c in args.configs],
        args.seeds,
        args.uri,
        args.out,
        maps=map_names(args.maps) or None,
        procedural=args.procedural,
        episodes=args.episodes,
        validation=args.validation,
        auc_budget=args.auc_budget,
    )
    print(result.markdown)


if __name__ == "__main__":
    main()
