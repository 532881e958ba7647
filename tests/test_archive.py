"""``csaot runs export`` / ``import``: finished runs carried to another store, whole and only once."""

from __future__ import annotations

import json

import pytest
from mlflow import MlflowClient
from typer.testing import CliRunner

from csaot_dist.cli import app
from csaot_dist.evaluate.cells import CONFIG_TAG, finished_training
from csaot_dist.tracking.archive import SOURCE_TAG, ArchiveError, export_runs, import_runs


def _store(path) -> str:
    return f"sqlite:///{path / 'mlflow.db'}"


def _make_runs(client: MlflowClient, tmp_path) -> tuple[str, str, str]:
    """A finished training run with a metric history, params, a digest tag and a checkpoint; a finished eval
    run nested under it; a failed run beside them."""
    exp = client.create_experiment("a-study")
    train = client.create_run(exp, tags={CONFIG_TAG: "d1", "study.cell": "csaot/SingleTurn/seed0"}, run_name="t")
    tid = train.info.run_id
    client.log_param(tid, "env.map", "SingleTurn")
    for step, value in ((0, 1.5), (100, 2.25), (200, float("nan"))):
        client.log_metric(tid, "train/SingleTurn/episode_length", value, timestamp=1000 + step, step=step)
    ckpt = tmp_path / "navigation.pt"
    ckpt.write_bytes(b"\x00weights\xff")
    client.log_artifact(tid, str(ckpt), "checkpoints")
    client.set_terminated(tid, "FINISHED", end_time=train.info.start_time + 5000)
    ev = client.create_run(exp, tags={"mlflow.parentRunId": tid, "generalize.eval": "e1"}, run_name="eval")
    client.log_text(ev.info.run_id, "map,length\nSingleTurn,15\n", "eval/episodes.csv")
    client.set_terminated(ev.info.run_id, "FINISHED")
    failed = client.create_run(exp, run_name="crashed")
    client.set_terminated(failed.info.run_id, "FAILED")
    return tid, ev.info.run_id, failed.info.run_id


def test_the_runs_nested_under_a_run_left_out_are_left_out_too(tmp_path, monkeypatch):
    """A killed training run's finished evals (and theirs) stay behind with it: carried alone they would be orphans."""
    monkeypatch.chdir(tmp_path)
    client = MlflowClient(_store(tmp_path))
    exp = client.create_experiment("a-study")
    killed = client.create_run(exp, run_name="stopped by the clock").info.run_id
    client.set_terminated(killed, "KILLED")
    ev = client.create_run(exp, tags={"mlflow.parentRunId": killed}, run_name="its eval").info.run_id
    client.set_terminated(ev, "FINISHED")
    inner = client.create_run(exp, tags={"mlflow.parentRunId": ev}, run_name="nested deeper").info.run_id
    client.set_terminated(inner, "FINISHED")
    kept = client.create_run(exp, run_name="a finished one").info.run_id
    client.set_terminated(kept, "FINISHED")
    moved = export_runs(_store(tmp_path), tmp_path / "out", experiments=["a-study"])
    assert set(moved.runs) == {kept} and set(moved.skipped) == {killed, ev, inner}
    assert not (tmp_path / "out" / ev).exists()


def test_export_then_import_recreates_runs_in_another_store(tmp_path, monkeypatch):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "a")  # each store's artifacts under its own working directory
    src = MlflowClient(_store(tmp_path / "a"))
    tid, eid, failed = _make_runs(src, tmp_path)
    out = tmp_path / "export"
    moved = export_runs(_store(tmp_path / "a"), out, experiments=["a-study"])
    assert set(moved.runs) == {tid, eid} and moved.skipped == [failed]
    assert json.loads((out / tid / "run.json").read_text())["tags"][CONFIG_TAG] == "d1"

    monkeypatch.chdir(tmp_path / "b")
    dst = MlflowClient(_store(tmp_path / "b"))
    got = import_runs(_store(tmp_path / "b"), out)
    new_t, new_e = got.runs[tid], got.runs[eid]
    assert new_t != tid and got.skipped == []
    t, e = dst.get_run(new_t), dst.get_run(new_e)
    assert t.info.status == "FINISHED" and t.info.run_name == "t"
    assert t.info.start_time == src.get_run(tid).info.start_time and t.info.end_time == t.info.start_time + 5000
    assert t.data.params == {"env.map": "SingleTurn"} and t.data.tags[SOURCE_TAG] == tid
    hist = [(m.step, m.timestamp, m.value) for m in dst.get_metric_history(new_t, "train/SingleTurn/episode_length")]
    assert hist[:2] == [(0, 1000, 1.5), (100, 1100, 2.25)] and hist[2][2] != hist[2][2]  # NaN stays NaN
    assert e.data.tags["mlflow.parentRunId"] == new_t  # the nesting follows the new ids
    ck = dst.download_artifacts(new_t, "checkpoints/navigation.pt", str(tmp_path / "dl"))
    assert open(ck, "rb").read() == b"\x00weights\xff"
    # What the long jobs look for is found in the new store: the cell by its digest, with its checkpoints.
    assert finished_training(dst, "d1").info.run_id == new_t

    # Idempotent: a second import (or an import back into the source store) adds nothing.
    again = import_runs(_store(tmp_path / "b"), out)
    assert again.runs == got.runs and sorted(again.skipped) == sorted([tid, eid])
    assert len(dst.search_runs([t.info.experiment_id])) == 2
    monkeypatch.chdir(tmp_path / "a")
    back = import_runs(_store(tmp_path / "a"), out)
    assert back.runs == {tid: tid, eid: eid} and len(src.search_runs([t.info.experiment_id])) == 3


def test_a_re_export_of_the_same_runs_writes_the_same_bytes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tid, _, _ = _make_runs(MlflowClient(_store(tmp_path)), tmp_path)
    export_runs(_store(tmp_path), tmp_path / "x", run_ids=[tid])
    first = {p.relative_to(tmp_path / "x"): p.read_bytes() for p in (tmp_path / "x").rglob("*") if p.is_file()}
    export_runs(_store(tmp_path), tmp_path / "x", run_ids=[tid])
    second = {p.relative_to(tmp_path / "x"): p.read_bytes() for p in (tmp_path / "x").rglob("*") if p.is_file()}
    assert first == second and len({p.parts[0] for p in first}) == 2  # the run and the eval nested under it


def test_bad_inputs_are_named(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    uri = _store(tmp_path)
    with pytest.raises(ArchiveError, match="no experiment 'nope'"):
        export_runs(uri, tmp_path / "x", experiments=["nope"])
    with pytest.raises(ArchiveError, match="unknown run id 'abc'"):
        export_runs(uri, tmp_path / "x", run_ids=["abc"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ArchiveError, match="no exported runs"):
        import_runs(uri, tmp_path / "empty")
    (tmp_path / "bad" / "r1").mkdir(parents=True)
    (tmp_path / "bad" / "r1" / "run.json").write_text('{"format": 99}')
    with pytest.raises(ArchiveError, match="export format 99"):
        import_runs(uri, tmp_path / "bad")


def test_cli_export_and_import(tmp_path, monkeypatch):
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path)
    tid, _, _ = _make_runs(MlflowClient(_store(tmp_path)), tmp_path)
    runner = CliRunner()
    r = runner.invoke(app, ["runs", "export", "-e", "a-study", "--out", "x", "--uri", _store(tmp_path)])
    assert r.exit_code == 0 and "exported 2 runs" in r.output and "1 not finished" in r.output, r.output
    monkeypatch.chdir(tmp_path / "b")
    r = runner.invoke(app, ["runs", "import", str(tmp_path / "x"), "--uri", _store(tmp_path / "b")])
    assert r.exit_code == 0 and "imported 2 runs" in r.output, r.output
    r = runner.invoke(app, ["runs", "export", "--out", "x", "--uri", _store(tmp_path)])
    assert r.exit_code == 2 and "--experiment NAME or --run RUN_ID" in r.output
    r = runner.invoke(app, ["runs", "import", str(tmp_path / "nothing"), "--uri", _store(tmp_path / "b")])
    assert r.exit_code == 2 and "no exported runs" in r.output


def test_history_filter_keeps_whole_curves_only_where_asked(tmp_path, monkeypatch):
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path)
    client = MlflowClient(_store(tmp_path))
    tid, _, _ = _make_runs(client, tmp_path)
    for step, value in ((1, 0.5), (2, 0.25), (3, 0.125)):
        client.log_metric(tid, "learner/navigation/kl", value, timestamp=5000 - step, step=step)
    r = CliRunner().invoke(
        app, ["runs", "export", "--run", tid, "--history", "train/*", "--out", "x", "--uri", _store(tmp_path)]
    )
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "x" / tid / "run.json").read_text())["history"] == ["train/*"]
    monkeypatch.chdir(tmp_path / "b")
    new = import_runs(_store(tmp_path / "b"), tmp_path / "x").runs[tid]
    dst = MlflowClient(_store(tmp_path / "b"))
    assert len(dst.get_metric_history(new, "train/SingleTurn/episode_length")) == 3  # matched: whole
    kl = dst.get_metric_history(new, "learner/navigation/kl")
    assert [(m.step, m.value) for m in kl] == [(3, 0.125)]  # the last step's value, though its timestamp is oldest
    assert dst.get_run(new).data.metrics["learner/navigation/kl"] == 0.125


def test_slim_export_keeps_what_evaluation_loads(tmp_path, monkeypatch):
    """``--slim``: the checkpoints carried with the weights only; the imported run's tracker is the trained one."""
    import torch

    from csaot_dist.agents.roles import roles_for
    from csaot_dist.evaluate.trained import load_weights
    from csaot_dist.ppo import PPOLearner
    from tests.test_ppo import small_config

    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path)
    cfg = small_config()
    client = MlflowClient(_store(tmp_path))
    run = client.create_run(client.create_experiment("cells"))
    learners = {role: PPOLearner(role, cfg, seed=i) for i, role in enumerate(roles_for(cfg.agents.method))}
    for role, learner in learners.items():
        learner.save(tmp_path / f"{role}.pt")
        client.log_artifact(run.info.run_id, str(tmp_path / f"{role}.pt"), "checkpoints")
    client.set_terminated(run.info.run_id, "FINISHED")
    r = CliRunner().invoke(
        app, ["runs", "export", "--run", run.info.run_id, "--slim", "--out", "x", "--uri", _store(tmp_path)]
    )
    assert r.exit_code == 0, r.output
    carried = sorted((tmp_path / "x").rglob("*.pt"))
    assert len(carried) == 4 and all(torch.load(p, weights_only=True)["slim"] for p in carried)
    monkeypatch.chdir(tmp_path / "b")
    new = import_runs(_store(tmp_path / "b"), tmp_path / "x").runs[run.info.run_id]
    weights = load_weights(cfg, new, _store(tmp_path / "b"), None)
    for role, learner in learners.items():
        for k, v in learner.weights().items():
            torch.testing.assert_close(weights[role][k], v, rtol=0, atol=0)


def test_leave_out_drops_matching_artifacts_and_says_so(tmp_path, monkeypatch):
    """``--leave-out 'checkpoints/*'``: the run's other artifacts and metrics travel, the checkpoint does not, and
    the export and the imported run both name what was left out; evaluation then says why it cannot load."""
    from csaot_dist.evaluate.trained import EvalError, load_weights
    from csaot_dist.tracking.archive import LEFT_OUT_TAG
    from tests.test_ppo import small_config

    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path)
    tid, eid, _ = _make_runs(MlflowClient(_store(tmp_path)), tmp_path)
    r = CliRunner().invoke(
        app,
        ["runs", "export", "-e", "a-study", "--leave-out", "checkpoints/*", "--out", "x", "--uri", _store(tmp_path)],
    )
    assert r.exit_code == 0 and "exported 2 runs" in r.output, r.output
    assert not (tmp_path / "x" / tid / "artifacts" / "checkpoints").exists()
    assert json.loads((tmp_path / "x" / tid / "run.json").read_text())["left_out"] == ["checkpoints/navigation.pt"]
    assert (tmp_path / "x" / eid / "artifacts" / "eval" / "episodes.csv").exists()  # no match: kept
    assert "left_out" not in json.loads((tmp_path / "x" / eid / "run.json").read_text())
    monkeypatch.chdir(tmp_path / "b")
    ids = import_runs(_store(tmp_path / "b"), tmp_path / "x").runs
    dst = MlflowClient(_store(tmp_path / "b"))
    assert dst.get_run(ids[tid]).data.tags[LEFT_OUT_TAG] == "checkpoints/navigation.pt"
    assert len(dst.get_metric_history(ids[tid], "train/SingleTurn/episode_length")) == 3
    assert [a.path for a in dst.list_artifacts(ids[tid])] == []
    with pytest.raises(EvalError, match="--leave-out"):
        load_weights(small_config(), ids[tid], _store(tmp_path / "b"), None)


def test_run_names_and_paths_with_brackets_print_as_they_are(tmp_path, monkeypatch):
    """rich reads ``[all_maps]`` as a markup tag and drops it; the progress lines and errors must not."""
    monkeypatch.chdir(tmp_path)
    client = MlflowClient(_store(tmp_path))
    run = client.create_run(client.create_experiment("gen"), run_name="eval-csaot-gt [all_maps]-seed0")
    client.set_terminated(run.info.run_id, "FINISHED")
    runner = CliRunner()
    r = runner.invoke(app, ["runs", "export", "-e", "gen", "--out", "x", "--uri", _store(tmp_path)])
    assert r.exit_code == 0 and "eval-csaot-gt [all_maps]-seed0" in r.output, r.output
    missing = tmp_path / "cells [all_maps]"
    r = runner.invoke(app, ["runs", "import", str(missing), "--uri", _store(tmp_path)])
    assert r.exit_code == 2 and "cells [all_maps]" in r.output, r.output
