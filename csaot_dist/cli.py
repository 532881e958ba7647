"""``csaot`` command line (typer)."""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from csaot_dist.config import ConfigError, load_config

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Distributed CSAOT active-object-tracking trainer.")
bench_app = typer.Typer(no_args_is_help=True, help="Throughput benchmarks (results go to docs/benchmarks.md).")
app.add_typer(bench_app, name="bench")
err = Console(stderr=True)


def _fail(message: str, code: int = 2) -> None:
    err.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)  # unwrapped: greppable
    raise typer.Exit(code)


def _user_error(e: Exception) -> bool:
    """A bad-input error of ours. The evaluation and tracking modules (torch, mlflow: seconds to import)
    are looked up only if loaded: one that never was cannot have raised, so a bad config fails fast."""
    if isinstance(e, ConfigError):
        return True
    kinds = [
        getattr(sys.modules.get(mod), name, None)
        for mod, name in (
            ("csaot_dist.evaluate.evaluate", "EvalError"),
            ("csaot_dist.tracking.mlflow_tracker", "TrackingError"),
        )
    ]
    return any(k is not None and isinstance(e, k) for k in kinds)


@contextmanager
def _user_errors():
    """Bad input: one clear line and exit 2 (no traceback). Ctrl-C: exit 130."""
    try:
        yield
    except KeyboardInterrupt:
        err.print("[yellow]interrupted[/]")
        raise typer.Exit(130) from None
    except Exception as e:
        if not _user_error(e):
            raise
        _fail(str(e))


@app.command()
def train(
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Experiment YAML (default: built-in defaults)."),
    set_: list[str] = typer.Option([], "--set", help="Override a key: --set ppo.learning_rate=0.001 (repeatable)."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address ('auto' joins a running one)."),
    resume: Optional[str] = typer.Option(None, "--resume", help="Continue this MLflow run id from its checkpoints."),
    mode: Optional[str] = typer.Option(None, "--mode", help="ray (default) or serial (one process, for debugging)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Train CSAOT or SingleAgent; metrics, config and checkpoints go to MLflow."""
    overrides = list(set_) + ([f"runtime.mode={mode}"] if mode else [])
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
        from csaot_dist.runtime.driver import train as run_train  # torch, Ray, MLflow: after the config is good

        result = run_train(cfg, address=address, resume=resume, show_progress=progress)
    from csaot_dist.tracking import resolve_uri

    uri = resolve_uri(cfg.tracking.uri)
    Console().print(
        f"[bold green]done[/] run [cyan]{result.run_id}[/]: {result.env_steps} env steps, {result.episodes} episodes, "
        f"learner versions {result.learner_versions}\n"
        f"open the UI with: [bold]csaot ui[/]  (store {uri}), then experiment '{cfg.tracking.experiment}'",
        highlight=False,
    )


@app.command()
def pretrain(
    config: Optional[Path] = typer.Option(
        None, "--config", "-c", help="Pretrain YAML, e.g. configs/pretrain.yaml (default: built-in defaults)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a key: --set frames=8000 (repeatable)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Weights file to write (overrides the config's out)."),
    uri: Optional[str] = typer.Option(
        None, "--uri", help="Tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db)."
    ),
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
        f"[bold green]done[/] wrote [cyan]{result.path}[/] ({result.path.stat().st_size / 1e6:.2f} MB) from "
        f"{result.data_size} frames of {result.episodes} episodes in {sum(result.seconds.values()):.0f} s; held out"
        f"{' (a linear probe of the frozen features)' if label_free else ''}: "
        f"box IoU {m.get('iou', float('nan')):.3f}, visibility accuracy {m['visible_accuracy']:.3f}, centre L1 "
        f"{m.get('centre_l1', float('nan')):.3f}, distance MAE {m['distance_mae_m']:.2f} m; MLflow run "
        f"[cyan]{result.run_id}[/] (experiment '{cfg.experiment}')\n"
        f"use it with: {use} "
        f"--set agents.encoder.weights_path={result.path} --set env.frame_size=[{cfg.frame_size[0]},{cfg.frame_size[1]}]",
        highlight=False,
    )


@app.command("eval")
def eval_(
    run: str = typer.Option(..., "--run", help="MLflow run id of a training run."),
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
    record: Optional[Path] = typer.Option(None, "--record", help="Also write one episode (first map) as .gif or .mp4."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address ('auto' joins a running one)."),
    uri: Optional[str] = typer.Option(
        None, "--uri", help="Tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Evaluate a trained run on maps; results go to a nested MLflow run under it."""
    from csaot_dist.evaluate import evaluate_run
    from csaot_dist.evaluate.tables import summary_markdown

    names = [m.strip() for item in maps for m in item.split(",") if m.strip()] or None
    with _user_errors():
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
            )
    out = Console()
    out.print(summary_markdown(list(result.summaries.values())), highlight=False, markup=False)
    out.print(
        f"[bold green]done[/] eval run [cyan]{result.run_id}[/] (nested under {run})"
        + (f"; recording {result.recording}" if result.recording else ""),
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
    uri: Optional[str] = typer.Option(
        None, "--uri", help="Tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Zero-action, random and the privileged scripted drivers (follow-target, route-follower, corner-follower) on the eval episodes; one MLflow
    run per baseline (tag method, paper_faithful=n/a) under a parent run with the results table."""
    from csaot_dist.evaluate.baseline_runs import evaluate_baselines
    from csaot_dist.evaluate.tables import results_table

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
    out.print(f"[bold green]done[/] baselines run [cyan]{parent}[/] (experiment '{experiment}')", highlight=False)


@app.command()
def generalize(
    config: Path = typer.Option(Path("configs/generalization.yaml"), "--config", "-c", help="Generalization YAML."),
    budget: float = typer.Option(
        1.0, "--budget", help="Multiplier of the per-cell training budget (e.g. 0.01 for a quick pass)."
    ),
    set_: list[str] = typer.Option([], "--set", help="Override a key of the generalization YAML: --set seeds=[0]."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address ('auto' joins a running one)."),
    uri: Optional[str] = typer.Option(
        None, "--uri", help="Tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db)."
    ),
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
        f"[bold green]done[/] generalization run [cyan]{result.run_id}[/] ({len(result.cells)} cells); "
        "tables, heat maps and the CR tables are its artifacts (csaot ui)",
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
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address ('auto' joins a running one)."),
    uri: Optional[str] = typer.Option(
        None, "--uri", help="Tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db)."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
) -> None:
    """Ray Tune search (ASHA) over a config's hyperparameters on validation episodes (never reported);
    each trial a nested MLflow run; prints the best --set list and writes best.yaml."""
    from rich.markup import escape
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
def ui(
    port: int = typer.Option(5000, help="Port on 127.0.0.1."),
    uri: Optional[str] = typer.Option(
        None, "--uri", help="Tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db)."
    ),
) -> None:
    """Start the MLflow UI on 127.0.0.1 for the configured store."""
    import subprocess

    from csaot_dist.tracking import resolve_uri

    store = resolve_uri(uri)
    # One server worker and no job runner: a personal UI needs 2 processes, not 16, and starts in half the time.
    cmd = [
        sys.executable,
        "-m",
        "mlflow",
        "ui",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--backend-store-uri",
        store,
        "--workers",
        "1",
    ]
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    Console().print(f"MLflow UI for {store} at http://127.0.0.1:{port}  (Ctrl-C stops it)", highlight=False)
    try:
        raise typer.Exit(subprocess.call(cmd, env=env))
    except KeyboardInterrupt:
        raise typer.Exit(0) from None


def _run_main(module: str, args: list[str]) -> None:
    """Run ``module.main(args)`` (an argparse main of its own: its ``--help`` lists the options)."""
    import importlib

    code = importlib.import_module(module).main(args)
    if isinstance(code, int) and code:
        raise typer.Exit(code)


_PASSTHROUGH = {"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []}
_BENCHES = {
    "env": ("env", "Env steps/s split into physics, rendering and LIDAR."),
    "agents": ("agents", "Per-step inference time of the role agents."),
    "learner": ("learner", "One PPO update per role: the LSTM replayed step by step against the fused replay."),
    "transport": ("transport", "zenoh fragment throughput and latency."),
    "wire": ("wire", "Bytes on the wire per env step: whole fragments, shared observations, compressed frames."),
    "fanin": ("fanin", "Many simulated workers' messages on loopback against one learner's receive path."),
    "train": ("train", "Training throughput against the raw env, RLlib PPO and a CleanRL-style loop."),
    "recovery": ("recovery", "Failure injection: recovery time and throughput around each failure."),
    "scaling": ("scaling", "Throughput vs number of workers (raw env, full system, multi-node cluster)."),
    "teacher": ("teacher", "The corner teacher's act() on recorded states, optionally against a git revision."),
    "memory": ("memory", "Leak check: resident memory of a finished run's workers and learners over time."),
    "profile": ("profile_system", "cProfile of a rollout worker and a learner, time by bucket."),
}


def _register_bench(name: str, module: str, doc: str) -> None:
    def command(ctx: typer.Context) -> None:
        _run_main(f"csaot_dist.bench.{module}", ctx.args)

    command.__doc__ = f"{doc} (csaot_dist/bench/{module}.py; --help lists its options)"
    bench_app.command(name, context_settings=_PASSTHROUGH)(command)


for _name, (_module, _doc) in _BENCHES.items():
    _register_bench(_name, _module, _doc)


@app.command(context_settings=_PASSTHROUGH)
def ablations(ctx: typer.Context) -> None:
    """The method with one part changed or removed at a time: train and test, 3 seeds (--help lists the options)."""
    _run_main("csaot_dist.evaluate.ablations", ctx.args)


@bench_app.command("ablations", hidden=True, context_settings=_PASSTHROUGH)
def bench_ablations(ctx: typer.Context) -> None:
    """Old name of ``csaot ablations`` (a learning study, not a benchmark)."""
    err.print("[yellow]`csaot bench ablations` is now `csaot ablations`; the old name will go[/]", highlight=False)
    _run_main("csaot_dist.evaluate.ablations", ctx.args)


if __name__ == "__main__":
    app()
