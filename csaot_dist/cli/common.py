"""What every ``csaot`` command shares: the app, the error console, and bad input as one clear line."""

from __future__ import annotations

import sys
from contextlib import contextmanager

import typer
from rich.console import Console
from rich.markup import escape

from csaot_dist.config import ConfigError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Distributed CSAOT active-object-tracking trainer.")
bench_app = typer.Typer(no_args_is_help=True, help="Throughput benchmarks (results go to docs/benchmarks.md).")
app.add_typer(bench_app, name="bench")
runs_app = typer.Typer(
    no_args_is_help=True, help="Finished runs carried between tracking stores (a study's cells to another machine)."
)
app.add_typer(runs_app, name="runs")
err = Console(stderr=True)

# Options that several commands take, with one help text each.
URI = typer.Option(None, "--uri", help="Tracking store (default MLFLOW_TRACKING_URI or sqlite:///mlflow.db).")
ADDRESS = typer.Option(None, "--address", help="Ray cluster address ('auto' joins a running one).")


def _fail(message: str, code: int = 2) -> None:
    # escaped: a run name such as ``csaot-gt [all_maps]`` would otherwise be read as rich markup and vanish
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)  # unwrapped: greppable
    raise typer.Exit(code)


def say(message: str) -> None:
    """A progress line on stderr, printed as it is (run names hold brackets that rich would take for markup)."""
    err.print(message, markup=False, highlight=False)


def _user_error(e: Exception) -> bool:
    """A bad-input error of ours. The evaluation and tracking modules (torch, mlflow: seconds to import)
    are looked up only if loaded: one that never was cannot have raised, so a bad config fails fast."""
    if isinstance(e, ConfigError):
        return True
    kinds = [
        getattr(sys.modules.get(mod), name, None)
        for mod, name in (
            ("csaot_dist.evaluate.episodes", "EvalError"),
            ("csaot_dist.tracking.mlflow_tracker", "TrackingError"),  # and archive.ArchiveError
            ("csaot_dist.serve.tracker_model", "TrackerError"),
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
