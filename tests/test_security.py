"""Who may join a run's bus and what each member may do there (transport/security.py, the rules in
runtime/messages.py ``ACCESS``): strangers, wrong passwords and plain-TCP clients of a TLS hub are refused;
a worker cannot publish weights or read fragments; a bus that would leave loopback unencrypted is refused
before anything is bound; the hub's secrets live in a private directory that goes with the bus."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import wait_until
from typer.testing import CliRunner

from csaot_dist.config import ConfigError, TransportConfig, load_config
from csaot_dist.runtime import messages as msg
from csaot_dist.transport import Bus, Message, TransportError
from csaot_dist.transport.security import Credentials, PrivateDir, sweep_stale

REPO = Path(__file__).resolve().parents[1]
CFG = TransportConfig()  # the default: loopback, per-run passwords and access rules


@pytest.fixture
def hub() -> Iterator[Bus]:
    with msg.open_bus(uuid.uuid4().hex[:12], CFG, role="hub") as b:
        yield b


def join(hub: Bus, kind: str, cfg: TransportConfig = CFG) -> Bus:
    assert hub.secrets is not None
    return msg.open_bus(
        hub.run_id, cfg, role="member", connect=hub.endpoints, credentials=hub.secrets.credentials(kind)
    )


def raw_client(endpoints: list[str], user: str | None = None, password: str | None = None) -> zenoh.Session:
    """A plain zenoh client, as a stranger would open one."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(conf)


def resend_until(send: Callable[[], object], pred: Callable[[], bool], timeout: float = 10.0) -> bool:
    """Send until ``pred`` holds: routes settle just after a publisher first matches a subscriber."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        send()
        if wait_until(pred, 0.2):
            return True
    return pred()


def weights(version: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    return msg.weights_message("navigation", version, 0.0, {"w": np.full(2, float(version), np.float32)})


def test_strangers_and_wrong_passwords_cannot_connect(hub: Bus) -> None:
    assert hub.secrets is not None
    creds = hub.secrets.credentials("worker")
    assert creds.password not in repr(creds) and creds.password not in repr(hub.secrets)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        raw_client(hub.endpoints)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        raw_client(hub.endpoints, "worker", "guessed")
    with pytest.raises(TransportError, match="cannot connect to the hub"):
        msg.open_bus(hub.run_id, CFG, role="member", connect=hub.endpoints, credentials=Credentials("learner", "x"))
    with pytest.raises(ValueError, match="needs its credentials"):
        msg.open_bus(hub.run_id, CFG, role="member", connect=hub.endpoints)
    # The same passwords let a member in: the refusals above are the credentials', not the link's.
    raw_client(hub.endpoints, creds.user, creds.password).close()


def test_a_worker_cannot_publish_weights_or_read_fragments(hub: Bus) -> None:
    """Only learners publish weights and read fragments; a worker's attempts reach nobody, while the
    same messages from their rightful senders arrive (so the test can fail)."""
    with join(hub, "learner") as learner, join(hub, "worker") as worker, join(hub, "worker") as other:
        got_weights: list[int] = []
        got_traj_learner: list[Message] = []
        got_traj_worker: list[Message] = []
        other.subscribe(msg.weights_key("navigation"), lambda m: got_weights.append(msg.parse_weights(m).version))
        learner.subscribe(msg.traj_key("navigation"), got_traj_learner.append)
        other.subscribe(msg.traj_key("navigation"), got_traj_worker.append)  # a worker reading fragments
        learner_pub = learner.publisher(msg.weights_key("navigation"))
        assert learner_pub.wait_for_subscribers(10)
        # A worker forging weights, then a learner's real ones: only the real ones arrive.
        for v in (666, 667):
            worker.publish(msg.weights_key("navigation"), *weights(v))
        assert resend_until(lambda: learner_pub.put(*weights(1)), lambda: 1 in got_weights)
        frag_pub = worker.publisher(msg.traj_key("navigation"))
        assert frag_pub.wait_for_subscribers(10)
        not_a_fragment = msg.stats_message("not/a/fragment", {"x": 1})  # any payload: routing is what is tested
        assert resend_until(
            lambda: frag_pub.put(*not_a_fragment), lambda: learner.counts.rejected.get("traj/navigation", 0) > 0
        )
        time.sleep(0.3)  # anything the access rules let through would have come by now
        assert 666 not in got_weights and 667 not in got_weights
        assert got_traj_worker == [] and other.counts.rejected == {}
        # A worker serving weights (a learner's part) is not asked; the learner is.
        worker.queryable(msg.weights_key("detection"), lambda: weights(9))
        learner.queryable(msg.weights_key("movement"), lambda: weights(3))
        assert wait_until(lambda: other.get(msg.weights_key("movement"), 1.0) is not None)
        assert other.get(msg.weights_key("detection"), 1.0) is None


def test_every_key_of_the_system_has_an_access_rule() -> None:
    """A key family added without a rule is closed (default deny); this names it instead of a run that
    silently moves nothing."""
    prefix = "csaot/r"
    sent = {
        "worker": [
            msg.traj_key("navigation"),
            msg.obs_key("w0-1a2b3c4d"),
            *(msg.stats_key(k, "w0-1a2b3c4d") for k in ("episode", "steps", "worker")),
        ],
        "learner": [msg.weights_key("detection"), msg.stats_key("learner", "detection")],
    }
    alive = {"worker": "alive/worker/w0-1a2b3c4d", "learner": "alive/learner/navigation-1a2b"}
    rules = {r.user: r for r in msg.ACCESS}
    assert set(rules) == set(msg.MEMBER_KINDS)

    def covered(key: str, patterns) -> bool:
        return any(zenoh.KeyExpr(f"{prefix}/{p}").includes(zenoh.KeyExpr(f"{prefix}/{key}")) for p in patterns)

    for kind, keys in sent.items():
        for key in keys:
            assert covered(key, rules[kind].publishes), (kind, key)
        assert covered(alive[kind], rules[kind].announces)
    assert covered(msg.weights_key("obstacle"), rules["worker"].subscribes)
    assert covered(msg.weights_key("obstacle"), rules["learner"].serves)
    assert covered(msg.traj_key("obstacle"), rules["learner"].subscribes)
    assert covered(msg.OBS_ALL, rules["learner"].subscribes)
    assert not covered(msg.weights_key("obstacle"), rules["worker"].publishes)
    assert not covered(msg.traj_key("obstacle"), rules["worker"].subscribes)


def test_tls_on_loopback_with_a_per_run_ca(hub: Bus) -> None:
    tls = TransportConfig(listen=["tls/127.0.0.1:0"])
    with msg.open_bus(uuid.uuid4().hex[:12], tls, role="hub") as h:
        assert h.secrets is not None and h.secrets.ca_pem and h.endpoints[0].startswith("tls/127.0.0.1:")
        got: list[Message] = []
        h.subscribe(msg.stats_key("worker", "*"), got.append)
        with join(h, "worker", tls) as w:
            pub = w.publisher(msg.stats_key("worker", "w0"))
            assert pub.wait_for_subscribers(10)
            pub.put(*msg.stats_message("worker/w0", {"steps": 1}))
            assert wait_until(lambda: len(got) == 1)
        creds = h.secrets.credentials("worker")
        plain = "tcp/" + h.endpoints[0].split("/", 1)[1]
        with pytest.raises(TransportError, match="cannot connect"):  # plain TCP to the TLS port
            msg.open_bus(h.run_id, CFG, role="member", connect=[plain], credentials=creds)
        with pytest.raises(TransportError, match="cannot connect"):  # TLS without the run's CA
            msg.open_bus(
                h.run_id, tls, role="member", connect=h.endpoints, credentials=Credentials("worker", creds.password)
            )


def test_the_hubs_secrets_are_private_and_go_with_the_bus() -> None:
    bus = msg.open_bus(uuid.uuid4().hex[:12], TransportConfig(listen=["tls/127.0.0.1:0"]), role="hub")
    private = bus._private
    assert private is not None
    mode = stat.S_IMODE(private.path.stat().st_mode)
    assert mode == 0o700, oct(mode)
    files = sorted(p.name for p in private.path.iterdir())
    assert files == ["hub.key", "hub.pem", "owner", "users"]
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in private.path.iterdir())
    bus.close()
    assert not private.path.exists()


def test_a_killed_owners_private_dir_is_swept_by_the_next_one(tmp_path) -> None:
    """A SIGKILLed process cannot remove its password file and TLS key: the next private directory made
    removes it, and leaves the directories of live owners, of other pid namespaces and without an owner."""
    made = "import sys, time; from csaot_dist.transport.security import PrivateDir; "
    made += f"print(PrivateDir({str(tmp_path)!r}).write('users', b'worker:pw'), flush=True); time.sleep(600)"
    child = subprocess.Popen([sys.executable, "-c", made], stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None
    dead = Path(child.stdout.readline().strip()).parent
    child.kill()
    child.wait()
    assert (dead / "users").exists()
    live = PrivateDir(tmp_path)
    assert not dead.exists()
    elsewhere, unowned = PrivateDir(tmp_path), tmp_path / "csaot-bus-unowned"
    _, start, _ = (elsewhere.path / "owner").read_text().split()
    (elsewhere.path / "owner").unlink()
    elsewhere.write("owner", f"{child.pid} {start} pid:[1]".encode())  # a dead pid, but another namespace's
    unowned.mkdir()
    newest = PrivateDir(tmp_path)
    assert live.path.exists() and elsewhere.path.exists() and unowned.exists() and newest.path.exists()
    assert sorted(sweep_stale(tmp_path)) == []  # nothing else is stale
    for d in (live, elsewhere, newest):
        d.remove()


@pytest.mark.parametrize("key", ["listen", "connect", "advertise"])
def test_a_bus_beyond_loopback_needs_tls_or_the_named_opt_out(key: str) -> None:
    with pytest.raises(
        ConfigError,
        match=rf"transport.{key} 'tcp/10\.213\.0\.1:7447' is not loopback and not TLS.*"
        r"tls/10\.213\.0\.1:7447.*transport\.insecure: true",
    ):
        load_config(None, [f"transport.{key}=[tcp/10.213.0.1:7447]"])
    assert load_config(None, [f"transport.{key}=[tls/10.213.0.1:7447]"]).transport.insecure is False
    assert load_config(None, [f"transport.{key}=[tcp/10.213.0.1:7447]", "transport.insecure=true"]).transport.insecure


def test_the_transport_refuses_an_open_link_a_zenoh_file_sets(tmp_path) -> None:
    """The second guard: endpoints from the user's zenoh file are checked when the bus opens."""
    path = tmp_path / "z.json5"
    path.write_text('{ listen: { endpoints: ["tcp/0.0.0.0:0"] } }')
    with pytest.raises(TransportError, match="leaves loopback without TLS.*transport.insecure: true"):
        msg.open_bus("zfile", TransportConfig(zenoh_config=str(path)), role="hub")


def test_csaot_train_refuses_an_open_endpoint_with_exit_2(tmp_path, monkeypatch) -> None:
    from csaot_dist.cli import app

    monkeypatch.chdir(tmp_path)
    out = CliRunner().invoke(
        app, ["train", "-c", str(REPO / "configs" / "smoke.yaml"), "--set", "transport.listen=[tcp/0.0.0.0:7447]"]
    )
    assert out.exit_code == 2, out.output
    assert "not loopback and not TLS" in out.output and "transport.insecure" in out.output
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "mlruns").exists()  # nothing started
