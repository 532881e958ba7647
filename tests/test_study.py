"""csaot_dist/evaluate/study.py (scripts/study.py, csaot ablations): the table rows and learning curves (the
training and evaluation it drives are tested where they live)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from csaot_dist.evaluate import study
from csaot_dist.evaluate.tables import EpisodeResult


def _ep(length: int, max_length: int = 15) -> EpisodeResult:
    return EpisodeResult(
        map="SingleTurn",
        seed=0,
        length=length,
        cumulative_reward=-1.0,
        max_length=max_length,
        collision=False,
        iou=None,
    )


def test_row_interval_is_over_seeds_for_trained_rows_and_over_episodes_for_baselines() -> None:
    # Two seeds whose means are 10 and 14: the interval is that of the two seed means.
    row = study.row("m", [[_ep(10), _ep(10)], [_ep(14), _ep(14)]], "SingleTurn")
    assert row[4] == "12.0 [10.0, 14.0] / 15" and row[6] == "0%"
    assert row[5] == "12.0 [10.0, 14.0]"  # the IQM of the pooled episodes, its interval over seeds
    # One group (a baseline): the bootstrap runs over its episodes, so equal episodes give a point.
    assert study.row("b", [[_ep(8)] * 5], "SingleTurn")[4] == "8.0 [8.0, 8.0] / 15"
    spread = study.row("b", [[_ep(5), _ep(15)] * 10], "SingleTurn")[4]
    lo, hi = (float(x) for x in spread.split("[")[1].split("]")[0].split(","))
    assert 5 < lo < 10 < hi < 15
    assert study.row("f", [[_ep(15)] * 3], "SingleTurn")[6] == "100%"
    assert study.row("b", [[_ep(8)] * 5], "SingleTurn")[5] == "8.0"  # a baseline: the IQM, no interval


def test_learning_curve_bins_by_env_steps_and_carries_empty_bins() -> None:
    points = [SimpleNamespace(step=s, value=v) for s, v in ((10, 4.0), (20, 6.0), (95, 12.0))]
    client = SimpleNamespace(get_metric_history=lambda run_id, key: points)
    run = SimpleNamespace(info=SimpleNamespace(run_id="r"))
    curve = study.learning_curve(client, run, "SingleTurn", budget=100, bins=4)
    np.testing.assert_allclose(curve, [5.0, 5.0, 5.0, 12.0])  # bins 2 and 3 had no episode end


def test_curve_span_is_the_budget_or_the_fewest_steps_a_seed_reached() -> None:
    runs = [SimpleNamespace(data=SimpleNamespace(metrics={"perf/env_steps": n})) for n in (452_096, 431_000)]
    assert study.curve_span(400_000, runs) == 400_000
    assert study.curve_span(None, runs) == 431_000  # the clock decided: the range every seed covers
    with pytest.raises(SystemExit, match="--auc-budget"):
        study.curve_span(None, [SimpleNamespace(data=SimpleNamespace(metrics={}))])


def test_row_refuses_no_seeds() -> None:
    with pytest.raises(ValueError):
        study.row("m", [], "SingleTurn")


def test_worst_map_is_the_lowest_share_of_its_max_el() -> None:
    def ep(name: str, length: int, max_length: int) -> EpisodeResult:
        return EpisodeResult(
            map=name, seed=0, length=length, cumulative_reward=-1.0, max_length=max_length, collision=False, iou=None
        )

    per_seed = [
        [ep("A", 15, 15), ep("B", 30, 50), ep("C", 45, 50)],
        [ep("A", 13, 15), ep("B", 40, 50), ep("C", 40, 50)],
    ]
    assert study.worst("m", per_seed, ["A", "B", "C"]) == ["m", "B", "0.70", "2 of 3"]


def test_improvement_compares_seed_means() -> None:
    a = [[_ep(15), _ep(15)], [_ep(15), _ep(13)], [_ep(15), _ep(15)]]
    b = [[_ep(9), _ep(9)], [_ep(14), _ep(14)], [_ep(10), _ep(10)]]
    # Seed means A (15, 14, 15) against B (9, 14, 10): 8 pairs won, one tie (14 = 14) → 8.5 / 9.
    row = study.improvement("A", "B", a, b, "SingleTurn")
    assert row[:3] == ["A", "B", "SingleTurn"] and row[3].startswith("0.94 [")


def test_train_time_is_the_study_tag_else_the_reused_run_span() -> None:
    def run(tags: dict, start: int, end: int | None) -> SimpleNamespace:
        return SimpleNamespace(data=SimpleNamespace(tags=tags), info=SimpleNamespace(start_time=start, end_time=end))

    assert study.train_wall_s(run({"study.train_wall_s": "61.5"}, 0, 999_000)) == 61.5
    # A cell trained by another job (generalize) carries no tag: its span in ms, as seconds.
    assert study.train_wall_s(run({}, 1_000, 91_000)) == 90.0
    assert np.isnan(study.train_wall_s(run({}, 1_000, None)))


def test_maps_take_spaces_and_commas_as_csaot_eval() -> None:
    assert study.map_names(["SingleTurn", "SimpleLoop,SharpLoop", " Complex , "]) == [
        "SingleTurn",
        "SimpleLoop",
        "SharpLoop",
        "Complex",
    ]
    assert study.map_names(None) == [] and study.map_names([","]) == []


def test_validation_tables_give_each_seed_and_the_improvement_between_configs() -> None:
    """--validation: per config the seeds' validation means (and their mean over seeds), then P(A > B) on them."""
    a = [{"validation": [_ep(15), _ep(13)]}, {"validation": [_ep(12), _ep(12)]}]
    b = [{"validation": [_ep(9), _ep(9)]}, {"validation": [_ep(10), _ep(10)]}]
    md = study.validation_tables(
        {"A": a, "B": b}, {"A": ["SingleTurn"], "B": ["SingleTurn"]}, {"SingleTurn": "SingleTurn"}, 2
    )
    assert "2 validation episodes per seed and map" in md
    assert "| A | SingleTurn | 2 | 4 | 13.0 [12.0, 14.0] / 15 | 14.0 / 12.0 |" in md
    assert "| B | SingleTurn | 2 | 4 | 9.5 [9.0, 10.0] / 15 | 9.0 / 10.0 |" in md
    assert "| A | B | SingleTurn | 1.00 [" in md


def test_a_seed_stopped_before_the_span_is_named_and_left_out_of_the_area() -> None:
    """A cell whose clock ran out before its step budget carries its last EL over the rest of the span: not a curve."""

    def cell(seed: int, steps: float) -> dict:
        return {"seed": seed, "run": SimpleNamespace(data=SimpleNamespace(metrics={"perf/env_steps": steps}))}

    cells = [cell(0, 100_352), cell(1, 27_008), cell(2, 98_500), cell(3, 97_000)]
    assert study.short_of(cells, 100_000) == {1: 27_008, 3: 97_000}  # 98 % of the span counts as reached
    assert study.short_of(cells, 20_000) == {}
    assert study._stopped({3: 97_000, 1: 27_008}) == "seed 1 stopped at 27008, 3 stopped at 97000"


def test_a_cell_is_its_label_and_its_config_not_the_label_alone(mlflow_store, monkeypatch) -> None:
    """The same label under other overrides (another budget) is another cell: trained, not taken from the first."""
    from pathlib import Path

    from mlflow import MlflowClient

    client = MlflowClient(mlflow_store)
    trained: list[int] = []

    def fake_train(cfg, show_progress, tags):
        exp = client.get_experiment_by_name(cfg.tracking.experiment)
        eid = exp.experiment_id if exp else client.create_experiment(cfg.tracking.experiment)
        rid = client.create_run(eid, tags=tags).info.run_id
        client.set_terminated(rid, "FINISHED")
        trained.append(cfg.runtime.budget.env_steps)
        return SimpleNamespace(run_id=rid)

    monkeypatch.setattr(study, "train", fake_train)
    monkeypatch.setattr(study, "evaluate_run", lambda *a, **k: SimpleNamespace(episodes=[]))
    config = Path(__file__).resolve().parent.parent / "configs" / "smoke.yaml"

    def run(steps: int) -> str:
        sets = [f"runtime.budget.env_steps={steps}", "tracking.experiment=cells"]
        return study.cell(mlflow_store, config, 0, sets, ["SingleTurn"], 1, "csaot [smoke]")["run"].info.run_id

    first = run(100)
    assert run(100) == first and trained == [100]  # the same cell: found again
    other = run(200)
    assert other != first and trained == [100, 200]  # the same label, another budget: trained
    assert run(100) == first and run(200) == other and trained == [100, 200]
