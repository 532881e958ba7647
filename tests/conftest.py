"""Shared fixtures: one Ray instance for the session, free loopback ports, a temp MLflow store."""

from __future__ import annotations

import os
import socket

import pytest

os.environ.setdefault("RAY_DEDUP_LOGS", "0")
os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
# Ray starts its workers at nice 15: beside other work on the machine (the suite under load, a busy CI host)
# they got ~3 % of a core each and every Ray test slowed thirtyfold. The suite competes as one equal.
os.environ.setdefault("RAY_worker_niceness", "0")


def free_port() -> int:
    """A loopback TCP port nobody listens on right now (the OS hands out distinct ones)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred, timeout: float = 10.0, poll: float = 0.005) -> bool:
    """Poll ``pred`` until it holds or ``timeout`` s pass (a bound against a hang, not a timing); its last value."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return pred()


def metric_steps(client, run_id: str, key: str) -> list[int]:
    """The steps at which an MLflow run logged ``key``, in logging order."""
    return [m.step for m in client.get_metric_history(run_id, key)]


def csaot_actors_alive(ray, run_id: str) -> list[str]:
    """Named actors of this run still registered in any namespace (killed ones are removed)."""
    named = ray.util.list_named_actors(all_namespaces=True)
    return [a["name"] for a in named if a["name"].startswith(f"csaot-{run_id[:8]}")]


def wait_for_http(url: str, proc, timeout: float) -> tuple[int | None, str]:
    """Poll ``url`` with plain 2-s requests until it answers, ``proc`` (the server's process) exits or
    ``timeout`` s pass: (HTTP status, up to 4 KB of the body), or (None, "") without an answer. Plain
    requests, not a client with its own retries and backoff, whose sleeps would add to every attempt."""
    import time
    import urllib.error
    import urllib.request

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.status, r.read(4096).decode(errors="replace")
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            time.sleep(0.5)
    return None, ""


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small models on a shared 2-core machine: extra OpenMP threads only spin against other processes."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def loopback_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray instance shared by every test that needs it (starting Ray costs seconds)."""
    import ray

    if not ray.is_initialized():
        # address="local": a fresh instance even if some other Ray cluster runs on this machine.
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.fixture
def mlflow_store(tmp_path, monkeypatch):
    """A fresh SQLite MLflow store in a temp dir, with the test running inside that dir."""
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri
