"""``csaot ui``, the ``csaot bench`` commands and ``csaot ablations``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Optional

import typer
from rich.console import Console

from csaot_dist.cli.common import URI, _fail, _user_errors, app, bench_app, err, runs_app, say


@app.command()
def ui(port: int = typer.Option(5000, help="Port on 127.0.0.1."), uri: Optional[str] = URI) -> None:
    """Start the MLflow UI on 127.0.0.1 for the configured store."""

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
    Console().print(
        f"MLflow UI for {store} at http://127.0.0.1:{port}  (Ctrl-C stops it)", highlight=False, markup=False
    )
    # The server in a process group of its own, stopped as a whole however this process is asked to stop
    # (Ctrl-C, SIGTERM from kill or a process manager, a closed terminal): a plain call() left it running,
    # re-parented to init and holding the port. If this process is SIGKILLed, the kernel tells the server.
    proc = subprocess.Popen(cmd, env=env, start_new_session=True, preexec_fn=_die_with_parent)

    def stop(signum: int, _frame: object) -> None:
        _stop_group(proc)
        raise typer.Exit(0 if signum == signal.SIGINT else 128 + signum)

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, stop)
    try:
        code = proc.wait()
    finally:
        _stop_group(proc)
    raise typer.Exit(code)


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the parent dies (Linux's PR_SET_PDEATHSIG; elsewhere nothing)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1: PR_SET_PDEATHSIG


def _stop_group(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    """SIGTERM the child's process group, SIGKILL what is left after ``grace_s``."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return  # the whole group is gone
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            proc.poll()  # reap the leader, so the group can empty
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.05)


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
    "netns": ("netns", "Two Ray nodes in two network namespaces over a veth link: train, lose a node, recover."),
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


@runs_app.command("export")
def runs_export(
    out: str = typer.Option(..., "--out", help="Folder to write the runs to, one subfolder per run."),
    experiment: list[str] = typer.Option(
        [], "--experiment", "-e", help="Export every finished run of it (repeatable)."
    ),
    run: list[str] = typer.Option([], "--run", help="Export this run and the runs nested under it (repeatable)."),
    slim: bool = typer.Option(
        False, "--slim", help="Checkpoints with the weights only (a third of the bytes): evaluable, not resumable."
    ),
    history: list[str] = typer.Option(
        [],
        "--history",
        help="Keep the whole history only of metrics matching this glob (repeatable, e.g. 'train/*'); "
        "the others keep their last value. Default: every history.",
    ),
    leave_out: list[str] = typer.Option(
        [],
        "--leave-out",
        help="Leave out the artifacts whose path matches this glob (repeatable, e.g. 'checkpoints/*': a run kept "
        "for its curves and results only, no longer evaluable); the export and the imported run's "
        "csaot.archive.left_out tag name them.",
    ),
    uri: Optional[str] = URI,
) -> None:
    """Write finished runs (tags, params, metric histories, artifacts) to a folder that `csaot runs import` reads."""
    if not experiment and not run:
        _fail("name the runs to export: --experiment NAME or --run RUN_ID")
    with _user_errors():
        from pathlib import PurePosixPath

        from csaot_dist.tracking.archive import export_runs

        def slim_checkpoints(artifact: str, path) -> None:
            if PurePosixPath(artifact).match("checkpoints/*.pt"):
                from csaot_dist.ppo.checkpoint import slim_file

                slim_file(path)

        moved = export_runs(
            uri,
            out,
            experiments=experiment,
            run_ids=run,
            rewrite=slim_checkpoints if slim else None,
            history=history,
            leave_out=leave_out,
            progress=say,
        )
    skipped = f", {len(moved.skipped)} not finished and left out" if moved.skipped else ""
    Console().print(f"exported {len(moved.runs)} runs to {out}{skipped}", highlight=False, markup=False)


@runs_app.command("import")
def runs_import(
    src: str = typer.Argument(..., help="A folder written by `csaot runs export`."), uri: Optional[str] = URI
) -> None:
    """Re-create exported runs in this store (experiments by name; runs already imported are left alone)."""
    with _user_errors():
        from csaot_dist.tracking.archive import import_runs

        moved = import_runs(uri, src, progress=say)
    new = len(moved.runs) - len(moved.skipped)
    Console().print(f"imported {new} runs from {src}, {len(moved.skipped)} already here", highlight=False, markup=False)
