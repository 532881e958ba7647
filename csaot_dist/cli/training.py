"""``csaot train``, ``csaot pretrain``, ``csaot tune``, and a trained tracker's ``csaot register`` and ``csaot export``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from csaot_dist.cli.common import ADDRESS, URI, _fail, _user_errors, app, err
from csaot_dist.config import load_config


@app.command()
def train(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Experiment YAML (default: built-in defaults)."),
    set_: list[str] = typer.Option([], "--set", help="Override a key: --set ppo.learning_rate=0.001 (repeatable)."),
    address: Optional[str] = ADDRESS,
    resume: Optional[str] = typer.Option(None, "--resume", help="Continue this MLflow run id from its checkpoints."),
    mode: Optional[str] = typer.Option(None, "--mode", help="ray (default) or serial (one process, for debugging)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
    dashboard: bool = typer.Option(
        False, "--dashboard", help="Ray's dashboard on 127.0.0.1:8265 during the run (runtime.dashboard)."
    ),
) -> None:
    """Train CSAOT or SingleAgent; metrics, config and checkpoints go to MLflow."""
    overrides = (
        list(set_) + ([f"runtime.mode={mode}"] if mode else []) + (["runtime.dashboard=true"] if dashboard else [])
    )
    with _user_errors():
        if resume and config is None:  # the run's own resolved config, then the overrides
            from csaot_dist.config import apply_overrides, config_from_dict
            from csaot_dist.tracking import load_run_config

            # The store to find the run in: a --set tracking.uri=..., else MLFLOW_TRACKING_URI or the default.
            uri = next((o.split("=", 1)[1] for o in overrides if o.startswith("tracking.uri=")), None)
            base = load_run_config(uri, resume).model_dump(mode="json")
            cfg = config_from_dict(apply_overrides(base, overrides), f"run {resume} + --set")
        else:
            cfg = load_config(config, overrides)
        from csaot_dist.runtime.preflight import preflight

        preflight(cfg)  # a bad map or a taken port named before torch, Ray and MLflow are imported
        from csaot_dist.runtime.driver import train as run_train  # torch, Ray, MLflow: after the config is good

        result = run_train(cfg, address=address, resume=resume, show_progress=progress)
        registered = ""
        if cfg.tracking.register_model and cfg.tracking.log_checkpoints and result.status == "FINISHED":
            from mlflow.exceptions import MlflowException

            from csaot_dist.serve.registry import default_model_name, log_tracker
            from csaot_dist.serve.tracker_model import TrackerError

            name = cfg.tracking.model_name or default_model_name(cfg)
            try:
                info = log_tracker(result.run_id, uri=cfg.tracking.uri, name=name)
                registered = f"\nregistered as [bold]models:/{escape(name)}/{info.registered_model_version}[/]"
            except (TrackerError, MlflowException, OSError) as e:
                # The training is done and recorded (or in the fallback file); only the registration waits.
                err.print(
                    f"[yellow]warning:[/] the trained tracker was not registered ({escape(str(e))}); once the store is "
                    f"reachable: csaot register --run {result.run_id} --name {escape(name)}",
                    highlight=False,
                    soft_wrap=True,
                )
    from csaot_dist.tracking import resolve_uri

    uri = resolve_uri(cfg.tracking.uri)
    Console().print(
        f"[bold green]done[/] run [cyan]{result.run_id}[/]: {result.env_steps} env steps, {result.episodes} episodes, "
        f"learner versions {result.learner_versions}{registered}\n"
        f"open the UI with: [bold]csaot ui[/]  (store {escape(uri)}), then experiment '{escape(cfg.tracking.experiment)}'",
        highlight=False,
    )


@app.command()
def register(
    run: str = typer.Option(..., "--run", help="The training run whose tracker to register."),
    name: str = typer.Option(..., "--name", help="Registered model name (a new version of it is made)."),
    uri: Optional[str] = URI,
) -> None:
    """Log a trained run's tracker as an MLflow model and register it (models:/NAME/VERSION)."""
    with _user_errors():
        from csaot_dist.serve.registry import log_tracker

        info = log_tracker(run, uri=uri, name=name)
    Console().print(
        f"registered [bold]models:/{escape(name)}/{info.registered_model_version}[/] from run {run}", highlight=False
    )


@app.command()
def pretrain(
    config: Optional[Path] = typer.Option(
        None, "--config", "-c", help="Pretrain YAML, e.g. configs/pretrain.yaml (default: built-in defaults)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a key: --set frames=8000 (repeatable)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Weights file to write (overrides the config's out)."),
    uri: Optional[str] = URI,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bars."),
) -> None:
    """Pre-train the frame encoder on simulator frames: on their ground truth (agents.encoder.kind: pretrained,
    -gt methods) or, with --set objective=reconstruction, on the frames alone (kind: autoencoder, any method);
    logged to MLflow."""
    from csaot_dist.pretrain import load_pretrain_config

    with _user_errors():
        cfg = load_pretrain_config(config, set_)
        if out is not None:
            cfg.out = str(out)
        if uri is not None:
            cfg.uri = uri
        from csaot_dist.pretrain.train import pretrain as run_pretrain

        result = run_pretrain(cfg, show_progress=progress)
    m = result.metrics
    label_free = cfg.objective == "reconstruction"
    use = (
        "--set agents.encoder.kind=autoencoder"
        if label_free
        else "--set agents.method=csaot-gt --set agents.encoder.kind=pretrained"
    )
    Console().print(
        f"[bold green]done[/] wrote [cyan]{escape(str(result.path))}[/] ({result.path.stat().st_size / 1e6:.2f} MB) from "
        f"{result.data_size} frames of {result.episodes} episodes in {sum(result.seconds.values()):.0f} s; held out"
        f"{' (a linear probe of the frozen features)' if label_free else ''}: "
        f"box IoU {m.get('iou', float('nan')):.3f}, visibility accuracy {m['visible_accuracy']:.3f}, centre L1 "
        f"{m.get('centre_l1', float('nan')):.3f}, distance MAE {m['distance_mae_m']:.2f} m; MLflow run "
        f"[cyan]{result.run_id}[/] (experiment '{escape(cfg.experiment)}')\n"
        f"use it with: {use} "
        f"--set agents.encoder.weights_path={result.path} --set env.frame_size=[{cfg.frame_size[0]},{cfg.frame_size[1]}]",
        highlight=False,
    )


@app.command()
def tune(
    config: Path = typer.Option(..., "--config", "-c", help="Tune YAML, e.g. configs/tune/SingleTurn.yaml."),
    set_: list[str] = typer.Option(
        [],
        "--set",
        help="Override a key of the tune YAML: --set num_samples=4, "
        "--set base=configs/single_single_turn.yaml (repeatable).",
    ),
    num_samples: Optional[int] = typer.Option(None, "--num-samples", "-n", min=1, help="Trials (sets num_samples)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Also write the best config (best.yaml) here."),
    address: Optional[str] = ADDRESS,
    uri: Optional[str] = URI,
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Ray Tune search (ASHA) over a config's hyperparameters on validation episodes (never reported);
    each trial a nested MLflow run; prints the best --set list and writes best.yaml."""
    from rich.table import Table

    from csaot_dist.tune import TuneError, load_tune_config, run_tune
    from csaot_dist.tune.search import trials_table

    overrides = (
        list(set_) + ([f"num_samples={num_samples}"] if num_samples else []) + ([f"tracking.uri={uri}"] if uri else [])
    )
    with _user_errors():
        tc = load_tune_config(config, overrides)
        try:
            result = run_tune(tc, address=address, out=out, show_progress=progress)
        except TuneError as e:
            _fail(str(e), code=1)
    table = Table(title=f"trials (validation {result.metric}, maximised; never a reported number)")
    header, rows = trials_table(result.trials, tc)
    for h in header:
        table.add_column(h, overflow="fold")
    for t, row in zip(result.trials, rows):
        table.add_row(*(escape(c) for c in row), style="bold green" if t is result.best else None)
    out_console = Console()
    out_console.print(table)
    out_console.print(
        f"[bold green]done[/] tune run [cyan]{result.run_id}[/] ({len(result.trials)} trials); best trial "
        f"{result.best.trial_id}: {result.metric} {result.best.metric(result.metric):.3f} at {result.best.env_steps} "
        f"env steps\ntrain with it: [bold]csaot train --config {escape(str(tc.base_path))} "
        f"{escape(result.set_args())}[/]"
        + (f"\n  or: [bold]csaot train --config {escape(str(result.out))}[/]" if result.out else "")
        + "\n(best.yaml and the trials table are artifacts of the tune run)",
        highlight=False,
        soft_wrap=True,
    )


@app.command()
def export(
    model: str = typer.Option(..., "--model", help="A registered tracker: models:/NAME/VERSION."),
    onnx: Path = typer.Option(..., "--onnx", help="Where to write the ONNX file."),
    uri: Optional[str] = URI,
) -> None:
    """Export a registered tracker's decision step to ONNX (checked against PyTorch before it is kept)."""
    with _user_errors():
        from csaot_dist.serve.onnx_export import export as export_onnx
        from csaot_dist.serve.registry import example_input, load_tracker

        tracker = load_tracker(model, uri=uri)
        path = export_onnx(tracker, onnx, example_input(tracker))
    Console().print(
        f"wrote [bold]{escape(str(path))}[/] (inputs and outputs as the MLflow model's; ONNX Runtime runs it)",
        highlight=False,
    )
