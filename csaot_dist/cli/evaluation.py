"""``csaot eval``, ``csaot baselines`` and ``csaot generalize``."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from csaot_dist.cli.common import ADDRESS, URI, _fail, _user_errors, app
from csaot_dist.config import load_config


class ActionPoint(StrEnum):
    mean = "mean"
    mode = "mode"


class WeightsChoice(StrEnum):
    current = "current"
    average = "average"


@app.command("eval")
def eval_(
    run: Optional[str] = typer.Option(None, "--run", help="MLflow run id of a training run."),
    model: Optional[str] = typer.Option(
        None,
        "--model",
        help="A registered tracker instead: models:/NAME/VERSION (its eval run nests under its source run).",
    ),
    maps: list[str] = typer.Option(
        [],
        "--maps",
        help="Maps to test on: names or map YAML paths, repeatable or comma-separated (default: the four paper maps).",
    ),
    episodes: int = typer.Option(20, "--episodes", "-n", help="Deterministic episodes per map."),
    seed: int = typer.Option(
        0,
        "--seed",
        help="Seed of the episodes' env resets (same seed, same numbers; an "
        "evaluation seed space no training reset uses).",
    ),
    randomize: bool = typer.Option(
        True,
        "--randomize/--no-randomize",
        help="Randomised test episodes (target "
        "speed ±20 %, start ±2 m along / ±0.5 m across, obstacle phases); "
        "--no-randomize: the maps exactly as written.",
    ),
    blind: bool = typer.Option(
        False,
        "--blind",
        help="Also run the blind control (all-zero frames) as a second nested eval run tagged blind=true.",
    ),
    checkpoint: Optional[Path] = typer.Option(
        None, "--checkpoint", help="Directory with {role}.pt checkpoints (default: the run's checkpoints/ artifacts)."
    ),
    validation: bool = typer.Option(
        False,
        "--validation",
        help="Validation episodes instead of the test ones (csaot tune's seed space, which no reported number "
        "comes from): to choose a setting such as --action-point; the eval run is tagged eval.split=validation.",
    ),
    action_point: Optional[ActionPoint] = typer.Option(
        None,
        "--action-point",
        help="A trained role's deterministic action: its Beta's mean or mode (default: the run's agents.action_point).",
    ),
    weights: Optional[WeightsChoice] = typer.Option(
        None,
        "--weights",
        help="The last update's weights or their Polyak average (kept by runs trained with ppo.weight_average; "
        "default: the run's agents.weights).",
    ),
    record: Optional[Path] = typer.Option(None, "--record", help="Also write one episode (first map) as .gif or .mp4."),
    address: Optional[str] = ADDRESS,
    uri: Optional[str] = URI,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Evaluate a trained run (or a registered model) on maps; results go to a nested MLflow run under it."""
    from csaot_dist.evaluate import evaluate_run
    from csaot_dist.evaluate.tables import summary_markdown

    names = [m.strip() for item in maps for m in item.split(",") if m.strip()] or None
    if (run is None) == (model is None):
        _fail("give one of --run RUN_ID or --model models:/NAME/VERSION")
    trained, tags = None, None
    point = None if action_point is None else action_point.value
    which = None if weights is None else weights.value
    split = "validation" if validation else "test"
    with _user_errors():
        if model is not None:
            from csaot_dist.serve.registry import load_tracker, model_source_run, trained_weights

            run = model_source_run(model, uri=uri)
            trained, tags = trained_weights(load_tracker(model, uri=uri)), {"model": model}
        assert run is not None
        result = evaluate_run(
            run,
            maps=names,
            episodes=episodes,
            seed=seed,
            checkpoint=checkpoint,
            uri=uri,
            record=record,
            address=address,
            show_progress=progress,
            randomize=randomize,
            trained=trained,
            tags=tags,
            action_point=point,
            weights=which,
            split=split,
        )
        blind_result = None
        if blind:
            blind_result = evaluate_run(
                run,
                maps=names,
                episodes=episodes,
                seed=seed,
                checkpoint=checkpoint,
                uri=uri,
                address=address,
                show_progress=progress,
                randomize=randomize,
                blind=True,
                trained=trained,
                tags=tags,
                action_point=point,
                weights=which,
                split=split,
            )
    out = Console()
    out.print(summary_markdown(list(result.summaries.values())), highlight=False, markup=False)
    out.print(
        f"[bold green]done[/] eval run [cyan]{result.run_id}[/] (nested under {run})"
        + (f"; recording {escape(str(result.recording))}" if result.recording else ""),
        highlight=False,
    )
    if blind_result is not None:
        out.print(
            summary_markdown(list(blind_result.summaries.values()), "blind control (all-zero frames)"),
            highlight=False,
            markup=False,
        )
        out.print(
            f"[bold green]done[/] blind eval run [cyan]{blind_result.run_id}[/] (nested under {run})", highlight=False
        )


@app.command()
def baselines(
    maps: list[str] = typer.Option(
        [],
        "--maps",
        help="Maps: names or map YAML paths, repeatable or comma-separated (default: the four paper maps).",
    ),
    episodes: int = typer.Option(20, "--episodes", "-n", help="Episodes per map and baseline."),
    seed: int = typer.Option(0, "--seed", help="Seed of the episodes (the same seeds `csaot eval --seed` uses)."),
    config: Optional[Path] = typer.Option(
        None, "--config", "-c", help="Experiment YAML whose env section to use (default: built-in defaults)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a config key: --set env.frame_size=[64,64]."),
    only: list[str] = typer.Option(
        [],
        "--only",
        help="Some baselines: zero-action, random, follow-target, route-follower, corner-follower (the default set); the opt-in bounds corner-follower-seen, -visible, -no-movers.",
    ),
    randomize: bool = typer.Option(
        True, "--randomize/--no-randomize", help="Randomised test episodes (as csaot eval)."
    ),
    experiment: str = typer.Option("baselines", "--experiment", help="MLflow experiment."),
    uri: Optional[str] = URI,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Zero-action, random and the privileged scripted drivers (follow-target, route-follower, corner-follower) on the eval episodes; one MLflow
    run per baseline (tag method, paper_faithful=n/a) under a parent run with the results table."""
    from csaot_dist.evaluate.baseline_runs import evaluate_baselines
    from csaot_dist.evaluate.results_table import results_table

    names = [m.strip() for item in maps for m in item.split(",") if m.strip()] or None
    which = [b.strip() for item in only for b in item.split(",") if b.strip()] or None
    with _user_errors():
        cfg = load_config(config, set_)
        results = evaluate_baselines(
            maps=names,
            episodes=episodes,
            seed=seed,
            config=cfg,
            randomize=randomize,
            baselines=which,
            uri=uri,
            experiment=experiment,
            show_progress=progress,
        )
    table = results_table({b: r.episodes for b, r in results.items()})
    out = Console()
    out.print(table.to_markdown(), highlight=False, markup=False, soft_wrap=True)  # unwrapped: a valid table
    parent = next(iter(results.values())).parent_run_id
    out.print(
        f"[bold green]done[/] baselines run [cyan]{parent}[/] (experiment '{escape(experiment)}')", highlight=False
    )


@app.command()
def generalize(
    config: Path = typer.Option(Path("configs/generalization.yaml"), "--config", "-c", help="Generalization YAML."),
    budget: float = typer.Option(
        1.0, "--budget", help="Multiplier of the per-cell training budget (e.g. 0.01 for a quick pass)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a key of the generalization YAML: --set seeds=[0]."),
    address: Optional[str] = ADDRESS,
    uri: Optional[str] = URI,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bars."),
) -> None:
    """Train each method on each map (× seeds), test on all maps; tables and heat maps go to one MLflow run."""
    from csaot_dist.evaluate import generalize as run_generalize
    from csaot_dist.evaluate import load_generalization_config

    with _user_errors():
        g = load_generalization_config(config, set_)
        result = run_generalize(g, budget_scale=budget, address=address, uri=uri, show_progress=progress)
    out = Console()
    for key in ("el_csaot", "el_single", "el_diff"):
        if key in result.tables:
            out.print(result.tables[key].to_markdown(), highlight=False, markup=False)
    out.print(
        f"[bold green]done[/] generalization run [cyan]{result.run_id}[/] ({len(result.cells)} cells, "
        f"{result.reused} finished runs of earlier jobs reused); "
        "tables, heat maps and the CR tables are its artifacts (csaot ui)",
        highlight=False,
    )
