"""`csaot ui`: the MLflow UI on 127.0.0.1 for the configured store, stopped with its whole process group."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import psutil
from conftest import free_port, wait_for_http

# Hang guards, not timings: the test waits for the server to answer (or die); 90 s was too short once on
# a machine busy with a training study (MLflow's server starts several processes and migrates the store).
START_TIMEOUT_S = 600.0
STOP_TIMEOUT_S = 60.0
REPO = Path(__file__).resolve().parents[1]


def _listeners(port: int) -> set[str]:
    return {
        c.laddr.ip
        for c in psutil.net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN and c.laddr.port == port
    }


def _start_ui(port: int, store: str, tmp_path: Path) -> tuple[subprocess.Popen, Any]:
    """`csaot ui` in a session of its own (its server workers share one process group we can stop as a
    whole), its output in a file (a pipe nobody reads while waiting could fill up and stall the server)."""
    log = open(tmp_path / "ui.log", "w+b")  # noqa: SIM115 (the caller closes it)
    proc = subprocess.Popen(
        [sys.executable, "-m", "csaot_dist.cli", "ui", "--port", str(port), "--uri", store],
        cwd=tmp_path,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    return proc, log


def test_ui_serves_on_loopback_and_sigterm_to_csaot_alone_stops_its_server(mlflow_store, tmp_path):
    """The UI answers on 127.0.0.1 only. Stopped as a user's ``kill PID`` or a process manager would stop
    it, only the csaot process getting SIGTERM (not its group): the MLflow server and its workers go with
    it and the port is free again. (One start for both: an MLflow server takes ~20 s to come up.)"""
    port = free_port()
    proc, log = _start_ui(port, mlflow_store, tmp_path)  # its group for the cleanup only; the signal goes to the pid
    children: list[psutil.Process] = []
    try:
        status, body = wait_for_http(f"http://127.0.0.1:{port}/", proc, START_TIMEOUT_S)
        assert proc.poll() is None, (
            f"csaot ui exited with {proc.returncode}: {(tmp_path / 'ui.log').read_text()[-2000:]}"
        )
        assert status == 200, (tmp_path / "ui.log").read_text()[-2000:]
        assert "mlflow" in body.lower()
        assert _listeners(port) == {"127.0.0.1"}  # loopback only, never all interfaces
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children  # the server runs in processes of its own
        proc.send_signal(signal.SIGTERM)
        proc.wait(STOP_TIMEOUT_S)
        gone, alive = psutil.wait_procs(children, timeout=STOP_TIMEOUT_S)
        assert not alive, [p.cmdline() for p in alive]
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while _listeners(port) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _listeners(port)
    finally:
        for p in [*children, psutil.Process(proc.pid) if proc.poll() is None else None]:
            if p is not None and p.is_running():
                p.kill()
        proc.wait(STOP_TIMEOUT_S)
        log.close()


def test_train_with_dashboard_serves_rays_dashboard_on_loopback(mlflow_store, tmp_path):
    """`csaot train --dashboard` (its own local Ray): the dashboard answers on 127.0.0.1 during the run, its
    URL is printed beside the run id and kept as the run's tag; SIGTERM then stops the run in order (this
    test found that, with a Ray the driver started itself, Ray's handler aborted it instead)."""
    import re

    from mlflow import MlflowClient

    port = free_port()
    log = open(tmp_path / "train.log", "w+")  # noqa: SIM115 (closed in finally)
    proc = subprocess.Popen(
        [
            sys.executable, "-m", "csaot_dist.cli", "train", "-c", str(REPO / "configs" / "smoke.yaml"),
            "--no-progress", "--dashboard", "--set", f"runtime.dashboard_port={port}",
            "--set", "runtime.budget.wall_time_s=900", "--set", "runtime.budget.env_steps=100000000",
            "--set", f"tracking.uri={mlflow_store}", "--set", f"runtime.checkpoint_dir={tmp_path / 'ckpt'}",
        ],
        cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    try:
        deadline, url = time.monotonic() + START_TIMEOUT_S, None
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            m = re.search(r"Ray dashboard at (http://\S+) \(run (\w+)\)", (tmp_path / "train.log").read_text())
            url, run_id = (m[1], m[2]) if m else (None, None)
            time.sleep(0.5)
        assert url == f"http://127.0.0.1:{port}", (tmp_path / "train.log").read_text()[-3000:]
        status, _ = wait_for_http(url, proc, START_TIMEOUT_S)
        assert status == 200
        assert _listeners(port) == {"127.0.0.1"}  # loopback only
        assert MlflowClient(mlflow_store).get_run(run_id).data.tags["ray.dashboard"] == url
        # The orderly stop: not Ray's own SIGTERM handler, which ray.init installs and which aborts the
        # driver (exit -6, the run left RUNNING): the run is closed KILLED, exit 130.
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(STOP_TIMEOUT_S * 5) == 130, (tmp_path / "train.log").read_text()[-3000:]
        assert MlflowClient(mlflow_store).get_run(run_id).info.status == "KILLED"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
