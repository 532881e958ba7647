"""Hostile messages into a live learner, and bad inputs that must fail before anything is spawned."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from csaot_dist.config import load_config
from csaot_dist.fragment import SCHEMA_VERSION

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"


# ----------------------------------------------------------------------------- live learner fuzzing
class LiveLearner:
    """A real LearnerActor running on a real zenoh hub, with a valid fragment source beside it."""

    def __init__(self, tmp: Path, port: int) -> None:
        from csaot_dist.runtime.actors import LearnerActor
        from csaot_dist.runtime.messages import open_bus
        from csaot_dist.runtime.sampler import Sampler

        self.cfg = load_config(
            SMOKE,
            [
                "agents.method=single",
                "agents.use_mop=false",
                "ppo.batch_fragments=2",
                f"runtime.checkpoint_dir={tmp}",
                "runtime.fragment_length=8",
                f"transport.listen=[tcp/127.0.0.1:{port}]",
            ],
        )
        self.run_id = uuid.uuid4().hex
        self.hub = open_bus(self.run_id, self.cfg.transport, role="hub")
        self.learner = LearnerActor(
            self.cfg.model_dump(mode="json"),
            "navigation",
            self.run_id,
            self.hub.endpoints,
            0,
            self.hub.secrets.credentials("learner"),
        )
        self.result: dict = {}
        self.thread = threading.Thread(target=lambda: self.result.update(self.learner.run()), daemon=True)
        self.thread.start()
        self.learner.wait_ready(60)
        self.pub = self.hub.publisher("traj/navigation")
        self.sampler = Sampler(self.cfg, "fuzz-w0", seed=1)
        self.sent_hostile = 0

    def send_valid(self, n: int) -> None:
        w = self.learner.core.learner
        self.sampler.weights.put("navigation", w.version, w.weights(), w.epsilon)
        sent = 0
        while sent < n:
            for frag in self.sampler.sample().fragments:
                self.pub.put(*frag.to_arrays())
                sent += 1

    def counted(self) -> int:
        """Every message the learner heard: rejected, dropped (by reason) or accepted."""
        core = self.learner.core
        return self.learner.rejected + sum(core.dropped.values()) + core.accepted

    def close(self) -> None:
        self.learner.stop()
        self.thread.join(timeout=60)
        self.sampler.close()
        self.hub.close()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    from conftest import free_port

    ll = LiveLearner(tmp_path_factory.mktemp("fuzz"), free_port())
    yield ll
    ll.close()


def _valid_payload(live: LiveLearner) -> bytes:
    from csaot_dist.transport.codec import encode

    frag = live.sampler.sample().fragments[0]
    return encode(*frag.to_arrays())


@st.composite
def hostile(draw, template: bytes):
    kind = draw(st.sampled_from(["random", "truncated", "bitflip", "header"]))
    if kind == "random":
        return draw(st.binary(min_size=0, max_size=2048))
    if kind == "truncated":
        return template[: draw(st.integers(0, len(template) - 1))]
    if kind == "bitflip":  # flips inside the length prefix and JSON header, which always breaks it
        header_len = int.from_bytes(template[:8], "little") + 8
        buf = bytearray(template)
        for i in draw(st.lists(st.integers(0, header_len - 1), min_size=1, max_size=8, unique=True)):
            buf[i] ^= 1 << draw(st.integers(0, 7))
        return bytes(buf)
    # A well-formed safetensors payload that lies about being a fragment.
    from csaot_dist.transport.codec import encode

    n = draw(st.integers(1, 4))
    arrays = {f"a{i}": np.zeros(draw(st.integers(0, 5)), np.float32) for i in range(n)}
    return encode(arrays, {"schema": SCHEMA_VERSION, "kind": "fragment", "role": "navigation", "seq": "1"})


def test_fuzzed_messages_are_rejected_and_training_continues(live):
    version0 = live.learner.core.version
    live.send_valid(4)
    template = _valid_payload(live)
    deadline = time.monotonic() + 30
    while live.counted() < 4 and time.monotonic() < deadline:
        time.sleep(0.1)
    before, rejected0 = live.counted(), live.learner.rejected

    @settings(max_examples=2000, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(payload=hostile(template))
    def fire(payload: bytes) -> None:
        live.pub.put_encoded(payload)
        live.sent_hostile += 1

    fire()
    deadline = time.monotonic() + 60
    while live.counted() - before < live.sent_hostile and time.monotonic() < deadline:
        time.sleep(0.2)
    assert live.sent_hostile >= 2000
    assert live.counted() - before == live.sent_hostile  # every message accounted for, none lost
    # A bit flip in a header digit (say, seq) can still leave a valid fragment; the rest are rejected.
    assert live.learner.rejected - rejected0 >= 0.95 * live.sent_hostile
    assert live.thread.is_alive()
    live.send_valid(6)  # and it still trains on valid data
    deadline = time.monotonic() + 60
    while live.learner.core.version <= version0 + 1 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert live.learner.core.version > version0 + 1
    assert live.thread.is_alive()


# ----------------------------------------------------------------------------------- bad inputs
def _train(args: list[str], cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "csaot_dist.cli", "train", "--no-progress", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _nothing_spawned(proc: subprocess.CompletedProcess, cwd: Path) -> None:
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Started a local Ray instance" not in proc.stderr
    assert not (cwd / "mlflow.db").exists(), "an MLflow run was created before the error"
    assert not (cwd / "checkpoints").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--set", "ppo.lerning_rate=0.1"], "ppo.lerning_rate: Extra inputs are not permitted"),
        (["--set", "runtime.fragment_length=many"], "runtime.fragment_length: Input should be a valid integer"),
        (["--set", "env.map=no/such/map.yaml"], "no/such/map.yaml"),
        (["--set", "env.map=SingleTrun"], "SingleTurn"),
    ],
)
def test_bad_config_fails_before_spawning(tmp_path, args, message):
    proc = _train(["--config", str(SMOKE), *args], tmp_path)
    assert message in proc.stderr, proc.stderr[-2000:]
    _nothing_spawned(proc, tmp_path)


def test_endpoint_in_use_fails_before_spawning(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = _train(["--config", str(SMOKE), "--set", f"transport.listen=[tcp/127.0.0.1:{port}]"], tmp_path)
    assert f"transport.listen: tcp/127.0.0.1:{port} is already in use" in proc.stderr, proc.stderr[-2000:]
    _nothing_spawned(proc, tmp_path)


def test_unreachable_tracking_uri_fails_before_spawning(tmp_path):
    from conftest import free_port

    uri = f"http://127.0.0.1:{free_port()}"
    proc = _train(["--config", str(SMOKE), "--set", f"tracking.uri={uri}"], tmp_path, timeout=600)
    assert f"tracking.uri: MLflow tracking store {uri!r}" in proc.stderr, proc.stderr[-2000:]
    assert "Connection refused" in proc.stderr
    _nothing_spawned(proc, tmp_path)
    # It costs seconds, not MLflow's minutes of retries with backoff: one retry, a 10-s request timeout,
    # unless the user sets otherwise (a setting, checked as one: no clock raced here).
    code = "import os, csaot_dist.tracking.mlflow_tracker; print(os.environ['MLFLOW_HTTP_REQUEST_MAX_RETRIES'], os.environ['MLFLOW_HTTP_REQUEST_TIMEOUT'])"
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_HTTP_REQUEST")}
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env).stdout.split() == [
        "1",
        "10",
    ]


@pytest.mark.timeout(1500)  # the server's start and the run are waited for, however slow the machine
def test_mlflow_lost_mid_run_does_not_stop_training(tmp_path):
    """The tracking server dies mid-run: training finishes, metrics land in the local fallback file."""
    from conftest import free_port, wait_for_http
    from mlflow import MlflowClient

    port = free_port()
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mlflow",
            "server",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--backend-store-uri",
            f"sqlite:///{tmp_path / 'server.db'}",
            "--artifacts-destination",
            str(tmp_path / "server-artifacts"),
            "--workers",
            "1",
        ],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    uri = f"http://127.0.0.1:{port}"
    try:
        client = MlflowClient(uri)
        # Guards against a hang, not timings: a loaded 2-core machine can take minutes to start the server.
        status, _ = wait_for_http(f"{uri}/health", server, 600)
        assert status == 200, "the MLflow server did not start"
        work = tmp_path / "work"
        work.mkdir()
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "csaot_dist.cli",
                "train",
                "--no-progress",
                "--config",
                str(SMOKE),
                "--mode",
                "serial",
                "--set",
                f"tracking.uri={uri}",
                "--set",
                "runtime.budget.env_steps=1200",
                "--set",
                "tracking.experiment=lost",
            ],
            cwd=work,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 600
        run_id = None
        while run_id is None or "perf/env_steps" not in client.get_run(run_id).data.metrics:
            assert time.monotonic() < deadline and proc.poll() is None, "training did not log to the server"
            exp = client.get_experiment_by_name("lost")
            runs = client.search_runs([exp.experiment_id]) if exp else []
            run_id = runs[0].info.run_id if runs else None
            time.sleep(0.5)
        # The server dies (its whole process group, at once: a graceful stop of its workers can take
        # longer than any fixed wait on a loaded machine).
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
        out, err = proc.communicate(timeout=300)
    finally:
        if server.poll() is None:
            server.kill()
    assert proc.returncode == 0, err[-3000:]
    assert "unreachable" in err and "mlflow-fallback" in err
    # The end's registration of the tracker waits for the store, and says how (the run itself succeeded).
    assert "was not registered" in err and f"csaot register --run {run_id}" in err
    fallback = work / f"mlflow-fallback-{run_id}.jsonl"
    import json

    points = [json.loads(ln) for ln in fallback.read_text().splitlines()]
    assert any(p["key"] == "train/SingleTurn/episode_length" for p in points)
    assert max(p["value"] for p in points if p["key"] == "perf/env_steps") >= 1200  # nothing after the loss is lost
