"""`csaot eval`: a trained smoke run evaluated on real maps, with MLflow metrics, tables and figure."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest
from mlflow import MlflowClient
from PIL import Image
from typer.testing import CliRunner

from csaot_dist.cli import app
from csaot_dist.config import load_config
from csaot_dist.evaluate import EvalError, evaluate_run
from csaot_dist.evaluate.evaluate import episode_seed
from csaot_dist.runtime.driver import train
from csaot_dist.tracking import Tracker

REPO = Path(__file__).resolve().parent.parent
MAPS = ["SingleTurn", "SimpleLoop"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A smoke run trained for a few hundred steps in serial mode, in its own MLflow store."""
    root = tmp_path_factory.mktemp("eval-store")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)  # MLflow's default artifact root (./mlruns) lands here
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        cfg = load_config(
            REPO / "configs" / "smoke.yaml",
            ["runtime.mode=serial", "runtime.budget.env_steps=300", f"runtime.checkpoint_dir={root / 'ckpt'}"],
        )
        result = train(cfg, show_progress=False)
        yield uri, result


def _text(client: MlflowClient, run_id: str, path: str, dst: Path) -> str:
    return Path(client.download_artifacts(run_id, path, str(dst))).read_text()


def test_eval_logs_nested_run_with_metrics_tables_and_figure(trained, ray_session, tmp_path):
    uri, result = trained
    ev = evaluate_run(result.run_id, maps=MAPS, episodes=2, seed=5, uri=uri, show_progress=False)
    client = MlflowClient(uri)
    run = client.get_run(ev.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["mlflow.parentRunId"] == result.run_id and run.data.tags["csaot.kind"] == "eval"
    assert run.info.experiment_id == client.get_run(result.run_id).info.experiment_id
    m = run.data.metrics
    for name in MAPS:
        s = ev.summaries[name]
        for key, value in (
            ("episode_length_mean", s.el_mean),
            ("episode_length_std", s.el_std),
            ("cumulative_reward_mean", s.cr_mean),
            ("cumulative_reward_std", s.cr_std),
            ("success_rate", s.success_rate),
            ("collision_rate", s.collision_rate),
            ("detection_iou_mean", s.iou_mean),
        ):
            assert m[f"eval/{name}/{key}"] == pytest.approx(value), key
        lengths = [e.length for e in ev.episodes if e.map == name]
        assert len(lengths) == 2 and all(1 <= n <= s.max_length for n in lengths)
        assert 0.0 <= s.iou_mean <= 1.0 and 0.0 <= s.success_rate <= 1.0

    rows = list(csv.DictReader(io.StringIO(_text(client, ev.run_id, "eval/summary.csv", tmp_path))))
    assert [r["map"] for r in rows] == MAPS
    assert {"el_mean", "el_std", "cr_mean", "cr_std", "success_rate", "collision_rate", "detection_iou_mean"} <= set(
        rows[0]
    )
    assert float(rows[0]["el_mean"]) == pytest.approx(ev.summaries["SingleTurn"].el_mean, abs=1e-4)
    md = _text(client, ev.run_id, "eval/summary.md", tmp_path).strip().splitlines()
    table = [line for line in md if line.startswith("|")]
    assert len(table) == 2 + len(MAPS) and "Detection IoU" in table[0]
    episodes = list(csv.DictReader(io.StringIO(_text(client, ev.run_id, "eval/episodes.csv", tmp_path))))
    assert len(episodes) == 2 * len(MAPS)
    assert {int(r["seed"]) for r in episodes} == {episode_seed(5, 0), episode_seed(5, 1)}
    with Image.open(client.download_artifacts(ev.run_id, "figures/eval.png", str(tmp_path))) as fig:
        assert fig.width > fig.height > 200  # two panels side by side

    # Deterministic: the same seed gives the same numbers; another seed other episodes.
    again = evaluate_run(result.run_id, maps=MAPS, episodes=2, seed=5, uri=uri, show_progress=False)
    assert repr(again.episodes) == repr(ev.episodes) and repr(again.summaries) == repr(ev.summaries)  # NaN-safe
    other = evaluate_run(result.run_id, maps=MAPS[:1], episodes=1, seed=6, uri=uri, show_progress=False)
    assert other.episodes[0].seed != ev.episodes[0].seed


def test_eval_from_a_checkpoint_directory(trained, ray_session):
    uri, result = trained
    ckpt_dir = Path(result.checkpoints["navigation"]).parent
    ev = evaluate_run(
        result.run_id, maps=["SingleTurn"], episodes=1, seed=5, uri=uri, checkpoint=ckpt_dir, show_progress=False
    )
    assert MlflowClient(uri).get_run(ev.run_id).data.params["eval.checkpoint"] == str(ckpt_dir)
    assert ev.summaries["SingleTurn"].episodes == 1


def test_eval_errors_name_the_problem(trained, tmp_path):
    uri, result = trained
    with pytest.raises(EvalError, match="unknown run id 'no-such-run'"):
        evaluate_run("no-such-run", uri=uri, show_progress=False)
    with pytest.raises(EvalError, match="unknown map 'Nowhere'"):
        evaluate_run(result.run_id, maps=["Nowhere"], uri=uri, show_progress=False)
    with pytest.raises(EvalError, match="checkpoint for role 'detection' not found"):
        evaluate_run(result.run_id, maps=["SingleTurn"], checkpoint=tmp_path, uri=uri, show_progress=False)
    # A run with a config but without checkpoint artifacts (e.g. tracking.log_checkpoints=false).
    bare = Tracker(uri, "smoke", run_name="no-checkpoints")
    bare.log_text(load_config(REPO / "configs" / "smoke.yaml").to_yaml(), "config.yaml")
    bare.finish()
    with pytest.raises(EvalError, match=f"run {bare.run_id} has no checkpoint artifact checkpoints/detection.pt"):
        evaluate_run(bare.run_id, maps=["SingleTurn"], uri=uri, show_progress=False)


def test_cli_eval_fails_with_exit_code_and_message(trained):
    uri, _ = trained
    out = CliRunner().invoke(app, ["eval", "--run", "no-such-run", "--uri", uri, "--no-progress"])
    assert out.exit_code == 2
    assert "unknown run id 'no-such-run'" in out.output


def test_episodes_csv_round_trip():
    from csaot_dist.evaluate.tables import EpisodeResult, episodes_csv, episodes_from_csv

    eps = [
        EpisodeResult("SingleTurn", 3, 15, -12.5, 15, False, 0.4375),
        EpisodeResult("Complex", 4, 7, -48.25, 80, True, None, "mover"),
        EpisodeResult("Complex", 5, 9, -50.0, 80, True, None, "mover+static"),
    ]
    assert episodes_from_csv(episodes_csv(eps)) == eps


def test_collisions_are_split_by_what_was_hit_and_unknown_kinds_are_not_counted_as_none():
    from csaot_dist.evaluate.tables import EpisodeResult, episodes_csv, episodes_from_csv, summarize, summary_markdown

    eps = [EpisodeResult("Complex", i, 80, 0.0, 80, False) for i in range(5)] + [
        EpisodeResult("Complex", 5, 10, -50.0, 80, True, collided_with="mover"),
        EpisodeResult("Complex", 6, 12, -50.0, 80, True, collided_with="mover+static"),
        EpisodeResult("Complex", 7, 30, -50.0, 80, True, collided_with="target"),
    ]
    s = summarize("Complex", eps)
    assert s.collision_rate == 3 / 8
    assert s.collision_by == {"mover": 2 / 8, "static": 1 / 8, "target": 1 / 8}
    assert s.metrics("eval")["eval/Complex/collision_rate_mover"] == 0.25
    assert "| 38% (25% / 12% / 12%) |" in summary_markdown([s])
    # A CSV from before the env named the body: its crashes are of unknown kind, so no split at all.
    old = "\n".join(",".join(line.split(",")[:-1]) for line in episodes_csv(eps).splitlines()) + "\n"
    assert "collided_with" not in old
    s_old = summarize("Complex", episodes_from_csv(old))
    assert s_old.collision_by == {} and "eval/Complex/collision_rate_mover" not in s_old.metrics("eval")
    assert "| 38% |" in summary_markdown([s_old])


# ---------------------------------------------------------------------- randomised test episodes
def test_eval_seeds_never_collide_with_training_reset_seeds():
    """Training resets (runtime/sampler.py: slot seed + 7919 * resets, and + 1 after an env rebuild;
    slot seeds runtime.seed + 1000 * (worker + 1) + 104729 * slot, actors.py / driver.py) against the
    evaluation seed space: the first 10k resets of seeds 0..9 (8 workers × 4 envs each) never meet the
    first 1000 evaluation seeds of eval seeds 0..9."""
    import numpy as np

    from csaot_dist.evaluate.evaluate import EVAL_SEED_BASE

    resets = 7919 * np.arange(10_000, dtype=np.int64)
    train = np.concatenate(
        [
            seed + 1000 * (w + 1) + 104729 * slot + resets + rebuild
            for seed in range(10)
            for w in range(8)
            for slot in range(4)
            for rebuild in (0, 1)
        ]
    )
    evals = np.array([episode_seed(s, i) for s in range(10) for i in range(1000)], dtype=np.uint64)
    assert len(set(evals.tolist())) == evals.size  # distinct per (seed, index)
    assert evals.min() >= EVAL_SEED_BASE > train.max()  # disjoint by construction ...
    assert not np.isin(train.astype(np.uint64), evals).any()  # ... and in fact
    assert episode_seed(0, 0) == episode_seed(0, 0) != episode_seed(1, 0)


def test_eval_randomizes_by_default_and_blind_is_its_own_tagged_run(trained, ray_session):
    uri, result = trained
    client = MlflowClient(uri)
    ev = evaluate_run(result.run_id, maps=["SingleTurn"], episodes=1, seed=5, uri=uri, show_progress=False)
    run = client.get_run(ev.run_id)
    assert run.data.tags["blind"] == "false" and run.data.tags["eval.randomized"] == "true"
    assert run.data.params["eval.randomize.target_speed"] == "0.2"
    assert run.data.params["eval.randomize.obstacle_phase"] == "True"
    plain = evaluate_run(
        result.run_id, maps=["SingleTurn"], episodes=1, seed=5, uri=uri, show_progress=False, randomize=False
    )
    assert client.get_run(plain.run_id).data.params["eval.randomize.start_along"] == "0.0"
    blind = evaluate_run(
        result.run_id, maps=["SingleTurn"], episodes=1, seed=5, uri=uri, show_progress=False, blind=True
    )
    b = client.get_run(blind.run_id)
    assert b.data.tags["blind"] == "true" and b.data.tags["mlflow.parentRunId"] == result.run_id
    assert b.data.params["eval.blind"] == "True" and b.info.run_name.startswith("eval-blind-")
    assert blind.episodes[0].seed == ev.episodes[0].seed  # the same episode, seen blind
