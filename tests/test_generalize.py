"""`csaot generalize`: train on each map, test on all; the parent run holds complete tables."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest
from mlflow import MlflowClient

from csaot_dist.config import ConfigError
from csaot_dist.evaluate import generalize, load_generalization_config
from csaot_dist.evaluate.generalize import CellBudget, cell_config, scaled_budget

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "configs" / "generalization.yaml"


def test_shipped_config_gives_a_valid_config_for_every_cell():
    g = load_generalization_config(SHIPPED)
    assert set(g.methods) == {"csaot", "single"} and len(g.train_maps) == 4 and g.procedural.count >= 1
    for method in g.methods:
        for train_map in g.train_maps:
            cfg = cell_config(g, method, train_map, g.seeds[0], 0.5, None)
            assert cfg.agents.method == method and cfg.runtime.train_maps == [train_map]
            assert cfg.runtime.budget.env_steps == g.budget.env_steps // 2
    assert cell_config(g, "single", "SingleTurn", 0, 1.0, None).agents.task_rewards is False


@pytest.mark.parametrize("name", ["generalization_gt.yaml", "generalization_paper.yaml"])
def test_the_per_map_configs_give_each_cell_its_own_config_and_budget(name):
    """The shipped jobs that train each map with the config made for it: every cell validates, keeps its
    base config's budget (scaled by --budget), and is the method its column says."""
    from csaot_dist.config import load_config

    g = load_generalization_config(REPO / "configs" / name)
    for method in g.methods:
        for train_map in g.train_maps:
            cell = cell_config(g, method, train_map, 0, 0.5, None)
            base = load_config(REPO / "configs" / g.base_configs[method][train_map])
            assert cell.agents.method == method and cell.env.map == train_map
            assert cell.runtime.budget.wall_time_s == base.runtime.budget.wall_time_s * 0.5
            assert cell.agents.encoder.weights_path == base.agents.encoder.weights_path
    with pytest.raises(ConfigError, match="base_configs.csaot: not one of methods"):
        load_generalization_config(SHIPPED, ["methods=[single]", "base_configs={csaot: {SingleTurn: smoke.yaml}}"])
    with pytest.raises(ConfigError, match="base_configs.csaot.Mars: not one of train_maps"):
        load_generalization_config(SHIPPED, ["base_configs={csaot: {Mars: smoke.yaml}}"])


def test_a_study_seed_of_a_recommended_config_is_the_generalize_cell_of_that_map():
    """The config digest that finds a finished cell again: a seed trained from the recommended config (as
    scripts/study.py trains it) and the generalize cell of that map and seed are one training run."""
    from csaot_dist.config import load_config
    from csaot_dist.evaluate.cells import config_digest

    g = load_generalization_config(REPO / "configs" / "generalization_gt.yaml")
    for train_map in g.train_maps:
        base = REPO / "configs" / g.base_configs["csaot-gt"][train_map]
        study = load_config(base, ["runtime.seed=1", "tracking.experiment=a-study", "tracking.run_name=x"])
        cell = cell_config(g, "csaot-gt", train_map, 1, 1.0, "sqlite:///elsewhere.db")
        assert study.runtime.train_maps is None and cell.runtime.train_maps == [train_map]
        assert config_digest(study) == config_digest(cell), train_map
        assert config_digest(study) != config_digest(cell_config(g, "csaot-gt", train_map, 2, 1.0, None))
        assert config_digest(study) != config_digest(cell_config(g, "csaot-gt", train_map, 1, 0.5, None))
    complex_ = load_config(REPO / "configs" / "recommended" / "Complex.yaml")
    other_maps = load_config(REPO / "configs" / "recommended" / "Complex.yaml", ["runtime.train_maps=[SimpleLoop]"])
    assert config_digest(complex_) != config_digest(other_maps)


def test_finished_training_in_the_experiment_or_anywhere_in_the_store(mlflow_store, tmp_path):
    """``reuse_scope``'s two lookups, on a real store: only FINISHED runs with the digest and with their
    checkpoint artifacts count; the experiment scope does not see another experiment's run."""
    from csaot_dist.evaluate.cells import CONFIG_TAG, finished_training

    client = MlflowClient(mlflow_store)
    ckpt = tmp_path / "navigation.pt"
    ckpt.write_bytes(b"weights")

    def run(experiment: str, digest: str, status: str = "FINISHED", checkpoints: bool = True) -> str:
        exp = client.get_experiment_by_name(experiment)
        exp_id = exp.experiment_id if exp else client.create_experiment(experiment)
        r = client.create_run(exp_id, tags={CONFIG_TAG: digest})
        if checkpoints:
            client.log_artifact(r.info.run_id, str(ckpt), "checkpoints")
        client.set_terminated(r.info.run_id, status)
        return r.info.run_id

    study_run = run("a-study", "abc")
    run("a-study", "abc", status="FAILED")  # newer, but not finished
    run("a-study", "abc", checkpoints=False)  # newer, finished, but cannot be tested again
    run("a-study", "other")
    assert finished_training(client, "abc", "generalization-gt") is None  # no such experiment yet
    run("generalization-gt", "zzz")
    assert finished_training(client, "abc", "generalization-gt") is None
    assert finished_training(client, "abc").info.run_id == study_run
    assert finished_training(client, "abc", "a-study").info.run_id == study_run
    assert finished_training(client, "nothing") is None
    own = run("generalization-gt", "abc")
    assert finished_training(client, "abc", "generalization-gt").info.run_id == own
    assert finished_training(client, "abc").info.run_id == own  # the newest anywhere
    newer = run("a-study", "abc")
    assert finished_training(client, "abc").info.run_id == newer
    assert finished_training(client, "abc", prefer="generalization-gt").info.run_id == own  # the job's own first
    assert finished_training(client, "abc", prefer="a-study").info.run_id == newer


def test_a_cell_left_running_by_a_stopped_job_is_marked_killed_and_a_live_one_is_not(mlflow_store):
    """``retire_stale`` on a real store, its clock given: a RUNNING run of the digest whose last perf/env_steps is
    older than the idle limit (or that never logged, started before it) is KILLED, tagged, ended at its last metric;
    one that logged within the limit, one of another digest and a FINISHED one are left as they were."""
    from csaot_dist.evaluate.cells import CONFIG_TAG, STALE_AFTER_S, retire_stale

    client = MlflowClient(mlflow_store)
    exp = client.create_experiment("cells")
    now = 10_000_000_000_000  # ms
    limit = int(1000 * STALE_AFTER_S)

    def run(digest: str, last: int | None, start: int, finished: bool = False) -> str:
        r = client.create_run(exp, start_time=start, tags={CONFIG_TAG: digest})
        if last is not None:
            client.log_metric(r.info.run_id, "perf/env_steps", 100.0, timestamp=last - 5000, step=100)
            client.log_metric(r.info.run_id, "perf/env_steps", 200.0, timestamp=last, step=200)
        if finished:
            client.set_terminated(r.info.run_id, "FINISHED")
        return r.info.run_id

    dead = run("abc", last=now - limit - 1, start=now - 2 * limit)
    silent = run("abc", last=None, start=now - limit - 1)
    live = run("abc", last=now - limit + 60_000, start=now - 2 * limit)
    young = run("abc", last=None, start=now - 1000)
    other = run("xyz", last=now - 2 * limit, start=now - 3 * limit)
    done = run("abc", last=now - 2 * limit, start=now - 3 * limit, finished=True)
    assert sorted(retire_stale(client, "abc", now_ms=now)) == sorted([dead, silent])
    for rid in (dead, silent):
        info = client.get_run(rid)
        assert info.info.status == "KILLED" and "marked KILLED" in info.data.tags["csaot.stale"]
    assert client.get_run(dead).info.end_time == now - limit - 1
    assert [client.get_run(r).info.status for r in (live, young, other, done)] == ["RUNNING"] * 3 + ["FINISHED"]
    # A slow logger's limit scales with its interval: 20 intervals of 60 s is more than STALE_AFTER_S.
    slow = run("abc", last=now - limit - 1, start=now - 2 * limit)
    assert retire_stale(client, "abc", log_interval_s=60.0, now_ms=now) == []
    assert client.get_run(slow).info.status == "RUNNING"


def test_the_action_point_is_an_evaluation_setting_not_a_training_one():
    """A cell evaluated with the mode reuses the training run of the same config with the mean (the digest
    leaves agents.action_point out) but not its eval run; the mean's eval digest is the one from before."""
    from csaot_dist.config import load_config
    from csaot_dist.evaluate.cells import config_digest, eval_settings

    mean = load_config(REPO / "configs" / "recommended" / "SingleTurn.yaml")
    mode = load_config(REPO / "configs" / "recommended" / "SingleTurn.yaml", ["agents.action_point=mode"])
    assert config_digest(mean) == config_digest(mode)
    settings = {"episodes": 20, "seed": 0}
    assert eval_settings(settings, mean) == settings
    assert eval_settings(settings, mode) == {**settings, "action_point": "mode"}
    # The weight average: which weights act is an evaluation setting too; keeping the average is training's.
    kept = load_config(REPO / "configs" / "recommended" / "SingleTurn.yaml", ["ppo.weight_average=0.99"])
    average = load_config(
        REPO / "configs" / "recommended" / "SingleTurn.yaml", ["ppo.weight_average=0.99", "agents.weights=average"]
    )
    assert config_digest(kept) == config_digest(average) != config_digest(mean)
    assert eval_settings(settings, kept) == settings
    assert eval_settings(settings, average) == {**settings, "weights": "average"}


def test_the_store_wide_lookup_pages_through_every_experiment(mlflow_store):
    from csaot_dist.evaluate.cells import _all_experiment_ids

    client = MlflowClient(mlflow_store)
    made = {client.create_experiment(f"e{i}") for i in range(5)}
    assert made <= set(_all_experiment_ids(client, page_size=2))
    assert _all_experiment_ids(client, page_size=2) == _all_experiment_ids(client)


def test_config_digest_reads_the_encoder_weights_by_content(tmp_path):
    """The same weights in another checkout's folder are the same cell; other bytes at the same path are not."""
    from csaot_dist.config import load_config
    from csaot_dist.evaluate.cells import config_digest

    a, b = tmp_path / "a" / "enc.safetensors", tmp_path / "b" / "enc.safetensors"
    for p in (a, b):
        p.parent.mkdir()
        p.write_bytes(b"the same weights")

    def digest(path: Path) -> str:
        return config_digest(
            load_config(REPO / "configs" / "recommended" / "SingleTurn.yaml", [f"agents.encoder.weights_path={path}"])
        )

    assert digest(a) == digest(b)
    before = digest(b)
    b.write_bytes(b"retrained weights")
    assert digest(b) != before
    assert digest(tmp_path / "gone.safetensors") != digest(a)  # not here: only its path is known


def test_finished_training_found_again_after_the_config_tree_grows(mlflow_store, tmp_path):
    """A run tagged by an older revision (its config.yaml lacks a field added since) is the cell when its
    config, read now, has the cell's digest; a run whose config differs, or no longer validates, is not."""
    import yaml

    from csaot_dist.config import load_config
    from csaot_dist.evaluate.cells import CONFIG_TAG, config_digest, finished_training

    client = MlflowClient(mlflow_store)
    exp_id = client.create_experiment("older-study")
    cfg = load_config(REPO / "configs" / "recommended" / "SingleTurn.yaml")
    ckpt = tmp_path / "navigation.pt"
    ckpt.write_bytes(b"weights")

    def run(edit) -> str:
        data = cfg.model_dump(mode="json")
        edit(data)
        r = client.create_run(exp_id, tags={CONFIG_TAG: "older-revision"})
        for k in ("env.map", "agents.method", "runtime.seed"):
            client.log_param(r.info.run_id, k, cfg.flat()[k])
        (tmp_path / "config.yaml").write_text(yaml.safe_dump(data))
        client.log_artifact(r.info.run_id, str(tmp_path / "config.yaml"))
        client.log_artifact(r.info.run_id, str(ckpt), "checkpoints")
        client.set_terminated(r.info.run_id, "FINISHED")
        return r.info.run_id

    digest = config_digest(cfg)
    run(lambda d: d["ppo"].update(learning_rate=1e-5))  # another config: never the cell
    run(lambda d: d["ppo"].update(no_such_field=1))  # does not validate now: skipped, no error
    assert finished_training(client, digest, cfg=cfg) is None
    older = run(lambda d: d["ppo"].pop("agac_adversary_lr_scale"))  # trained before the field existed
    assert finished_training(client, digest) is None  # the tag alone does not find it
    assert finished_training(client, digest, cfg=cfg).info.run_id == older
    assert finished_training(client, digest, "older-study", cfg).info.run_id == older
    other_seed = cfg.model_copy(update={"runtime": cfg.runtime.model_copy(update={"seed": 1})})
    assert finished_training(client, config_digest(other_seed), cfg=other_seed) is None


def test_gt_methods_keep_the_base_configs_encoder_and_get_their_own_difference_table():
    from csaot_dist.evaluate.generalize import Cell, build_tables
    from csaot_dist.evaluate.tables import EpisodeResult

    base = REPO / "configs" / "recommended" / "SingleTurn.yaml"
    g = load_generalization_config(SHIPPED, [f"base_config={base}", "methods=[csaot-gt, single-gt]"])
    gt = cell_config(g, "csaot-gt", "SimpleLoop", 0, 1.0, None).agents
    assert (gt.method, gt.first_layer, gt.critic.privileged, gt.encoder.kind) == (
        "csaot-gt",
        "supervised",
        True,
        "pretrained",
    )
    single = cell_config(g, "single-gt", "SimpleLoop", 0, 1.0, None).agents
    assert (single.method, single.first_layer, single.critic.privileged, single.use_mop) == (
        "single-gt",
        "ppo",
        True,
        False,
    )

    def ep(length: int) -> EpisodeResult:
        return EpisodeResult(
            map="SingleTurn", seed=0, length=length, cumulative_reward=-1.0, max_length=15, collision=False
        )

    cells = [
        Cell("csaot-gt", "SingleTurn", 0, "a", "b", [ep(15)]),
        Cell("single-gt", "SingleTurn", 0, "c", "d", [ep(11)]),
    ]
    tables = build_tables(cells, ["csaot-gt", "single-gt"], ["SingleTurn"], ["SingleTurn"])
    assert "el_diff" not in tables and "CSAOT-gt − SingleAgent-gt" in tables["el_diff_gt"].title
    assert tables["el_diff_gt"].mean[0, 0] == pytest.approx(4.0)


def test_budget_scaling_and_config_errors(tmp_path):
    assert scaled_budget(CellBudget(env_steps=1000, wall_time_s=60), 0.01) == {"env_steps": 10, "wall_time_s": 0.6}
    assert scaled_budget(CellBudget(episodes=3), 0.01) == {"episodes": 1}
    with pytest.raises(ConfigError, match="--budget must be a positive number"):
        scaled_budget(CellBudget(env_steps=10), 0)
    with pytest.raises(ConfigError, match="train_mapz: Extra inputs are not permitted"):
        load_generalization_config(SHIPPED, ["train_mapz=[SingleTurn]"])
    with pytest.raises(ConfigError, match="seeds: .*listed twice: 1"):
        load_generalization_config(SHIPPED, ["seeds=[1, 1]"])
    with pytest.raises(ConfigError, match="a cell's method comes from `methods`, not from the overrides"):
        load_generalization_config(SHIPPED, ["overrides=[agents.method=single]"])
    # The overrides come after the method's preset: an ablation can take a -gt switch away.
    g = load_generalization_config(SHIPPED, ["overrides=[agents.first_layer=ppo, agents.critic.privileged=false]"])
    cell = cell_config(g, "csaot-gt", "SingleTurn", 0, 1.0, None).agents
    assert (cell.method, cell.first_layer, cell.critic.privileged) == ("csaot-gt", "ppo", False)
    with pytest.raises(ConfigError, match="generalization config not found"):
        load_generalization_config(tmp_path / "missing.yaml")


def test_smallest_generalization_fills_every_cell(mlflow_store, ray_session, tmp_path, monkeypatch):
    g = load_generalization_config(
        SHIPPED,
        [
            "base_config=smoke.yaml",
            "train_maps=[SingleTurn, SimpleLoop]",
            "test_maps=[SingleTurn]",
            "seeds=[0]",
            "eval.episodes=1",
            "procedural.count=1",
            "procedural.difficulty=0.2",
            "budget.env_steps=20000",
            f"overrides=[runtime.mode=serial, 'runtime.checkpoint_dir={tmp_path / 'ckpt'}']",
        ],
    )
    result = generalize(g, budget_scale=0.01, show_progress=False)  # 200 env steps per cell

    client = MlflowClient(mlflow_store)
    parent = client.get_run(result.run_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["csaot.kind"] == "generalize"
    assert len(result.cells) == 4
    test_maps = ["SingleTurn", "Procedural0"]
    for key in ("el_csaot", "el_single", "cr_csaot", "cr_single", "el_diff", "cr_diff"):
        t = result.tables[key]
        assert t.rows == ["SingleTurn", "SimpleLoop"] and t.cols == test_maps and t.filled(), key
        rows = list(
            csv.DictReader(
                io.StringIO(
                    Path(client.download_artifacts(result.run_id, f"tables/{key}.csv", str(tmp_path))).read_text()
                )
            )
        )
        assert [r["train map"] for r in rows] == t.rows
        assert all(r[f"{c}_mean"] and r[f"{c}_std"] for r in rows for c in test_maps)
        md = Path(client.download_artifacts(result.run_id, f"tables/{key}.md", str(tmp_path))).read_text()
        assert "–" not in md and len([line for line in md.splitlines() if line.startswith("|")]) == 2 + 2
        assert Path(client.download_artifacts(result.run_id, f"figures/{key}.png", str(tmp_path))).stat().st_size > 0
    el = result.tables
    assert np.allclose(el["el_diff"].mean, el["el_csaot"].mean - el["el_single"].mean)
    assert np.all((el["el_csaot"].mean >= 1) & (el["el_csaot"].mean <= 80))

    # Nesting: parent → training run per cell → its eval run; the generated map is an artifact.
    for cell in result.cells:
        train_run = client.get_run(cell.train_run_id)
        assert train_run.data.tags["mlflow.parentRunId"] == result.run_id
        assert train_run.data.params["runtime.budget.env_steps"] == "200"
        assert client.get_run(cell.eval_run_id).data.tags["mlflow.parentRunId"] == cell.train_run_id
    assert [a.path for a in client.list_artifacts(result.run_id, "maps")] == ["maps/Procedural0.yaml"]
    cells = list(
        csv.DictReader(
            io.StringIO(Path(client.download_artifacts(result.run_id, "tables/cells.csv", str(tmp_path))).read_text())
        )
    )
    assert len(cells) == 4 * len(test_maps)
    # The paper-format table: one row per (train = test map) × method, with the paper's numbers beside.
    paper = Path(client.download_artifacts(result.run_id, "tables/paper_format.md", str(tmp_path))).read_text()
    rows = [line for line in paper.splitlines() if line.startswith("| SingleTurn")]
    assert len(rows) == 2 and "15 ± 0" in rows[0] and "-25.46 ± 3.04" in rows[0]
    curves = list(
        csv.DictReader(
            io.StringIO(
                Path(client.download_artifacts(result.run_id, "tables/learning_curves.csv", str(tmp_path))).read_text()
            )
        )
    )
    assert {(r["method"], r["train_map"]) for r in curves} >= {("CSAOT", "SingleTurn"), ("SingleAgent", "SimpleLoop")}
    assert (
        Path(client.download_artifacts(result.run_id, "figures/learning_curves.png", str(tmp_path))).stat().st_size > 0
    )

    # The same job again (as after a session's end): every cell's training and eval run is taken as it is,
    # and the tables come out the same; with other test episodes only the evaluations run again.
    trainings = lambda: client.search_runs(  # noqa: E731
        [parent.info.experiment_id], "tags.`generalize.cell` != ''", max_results=100
    )
    before = {r.info.run_id for r in trainings()}
    again = generalize(g, budget_scale=0.01, show_progress=False)
    assert again.reused == 8 and {r.info.run_id for r in trainings()} == before
    assert [(c.train_run_id, c.eval_run_id) for c in again.cells] == [
        (c.train_run_id, c.eval_run_id) for c in result.cells
    ]
    np.testing.assert_allclose(again.tables["el_diff"].mean, result.tables["el_diff"].mean)
    more = generalize(
        g.model_copy(update={"eval": g.eval.model_copy(update={"episodes": 2})}), budget_scale=0.01, show_progress=False
    )
    assert more.reused == 4 and {r.info.run_id for r in trainings()} == before
    assert all(
        c.eval_run_id != o.eval_run_id and len(c.episodes) == 2 * len(test_maps)
        for c, o in zip(more.cells, result.cells)
    )

    # The finished cells carried to a fresh store on another machine (`csaot runs export` / `import`): the
    # job there trains and tests nothing again, and its tables are the first job's.
    from csaot_dist.tracking.archive import export_runs, import_runs

    export_runs(mlflow_store, tmp_path / "carried", experiments=[g.experiment])
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # that store's artifacts under its own folder
    far = f"sqlite:///{elsewhere / 'mlflow.db'}"
    import_runs(far, tmp_path / "carried")
    there = generalize(g, budget_scale=0.01, show_progress=False, uri=far)
    assert there.reused == 8
    np.testing.assert_allclose(there.tables["el_diff"].mean, result.tables["el_diff"].mean)


def test_binned_mean_and_seed_curves():
    from csaot_dist.evaluate.plots import binned_mean, seed_curves

    edges = np.array([0.0, 10.0, 20.0, 30.0])
    got = binned_mean([(0, 1.0), (5, 3.0), (10, 5.0), (30, 7.0), (31, 100.0)], edges)
    np.testing.assert_allclose(got, [2.0, 5.0, 7.0])  # 31 is outside; 30 falls in the closed last bin
    assert np.isnan(binned_mean([(1, 1.0)], edges)[1])
    fig = seed_curves(
        {("CSAOT", "SingleTurn"): [[(0, 5.0), (100, 9.0)], [(0, 7.0), (100, 11.0)]]}, {"SingleTurn": 15}, bins=2
    )
    line = fig.axes[0].lines[0]
    np.testing.assert_allclose(line.get_ydata(), [6.0, 10.0])  # mean over the two seeds per bin


def test_method_overrides_mean_what_the_cells_mean():
    from csaot_dist.config import load_config
    from csaot_dist.evaluate.generalize import method_overrides

    g = load_generalization_config(SHIPPED)
    for method in ("csaot", "single", "csaot-gt", "single-gt"):
        cell = cell_config(g, method, "SingleTurn", 0, 1.0, None).agents
        scripted = load_config(REPO / "configs" / "smoke.yaml", method_overrides(method)).agents
        fields = ("method", "use_mop", "task_rewards", "first_layer", "critic")
        assert [getattr(scripted, f) for f in fields] == [getattr(cell, f) for f in fields]
    assert method_overrides("csaot-gt") == [
        "agents.method=csaot-gt",
        "agents.first_layer=supervised",
        "agents.critic.separate=true",
        "agents.critic.privileged=true",
    ]
    with pytest.raises(ConfigError, match="unknown method 'pilot'"):
        method_overrides("pilot")
