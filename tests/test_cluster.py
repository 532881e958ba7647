"""cluster/: the launcher files parse and validate with Ray's and zenoh's own parsers, a standalone zenoh
router carries csaot traffic, and a 2-node Ray cluster on one machine trains the smoke config with
rollout workers on both nodes, survives losing one node and evaluates."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import free_port

from csaot_dist.config import TransportConfig, load_config

REPO = Path(__file__).resolve().parent.parent
CLUSTER = REPO / "cluster"


@pytest.mark.parametrize("name", ["ray-onprem.yaml", "ray-aws.yaml"])
def test_launcher_yaml_passes_rays_own_validation(name):
    # What `ray up` does with the file before it touches a machine: fill defaults, then schema-check.
    from ray.autoscaler._private.util import prepare_config, validate_config

    config = yaml.safe_load((CLUSTER / name).read_text())
    validate_config(prepare_config(config))
    assert any("csaot_dist" in c for c in config["setup_commands"])


def test_kuberay_manifest_runs_csaot_train_with_the_zenoh_service():
    docs = list(yaml.safe_load_all((CLUSTER / "kuberay-rayjob.yaml").read_text()))
    by_kind = {d["kind"]: d for d in docs}
    assert set(by_kind) == {"ConfigMap", "Deployment", "Service", "RayJob"}
    assert by_kind["ConfigMap"]["data"]["router.json5"] == (CLUSTER / "zenoh" / "router.json5").read_text()
    job = by_kind["RayJob"]
    assert job["apiVersion"] == "ray.io/v1"
    assert job["spec"]["rayClusterSpec"]["workerGroupSpecs"] and job["spec"]["rayClusterSpec"]["headGroupSpec"]
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[:2] == ["csaot", "train"] and argv[argv.index("--address") + 1] == "auto"
    # The entrypoint's config and overrides validate, and members connect to the router's Service.
    cfg = load_config(
        REPO / argv[argv.index("--config") + 1], [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    )
    service = by_kind["Service"]
    assert cfg.transport.connect == [f"tcp/{service['metadata']['name']}:{service['spec']['ports'][0]['port']}"]
    assert cfg.transport.insecure  # a plain-TCP router in the namespace: the opt-out is named, never implied


def test_standalone_router_config_carries_csaot_traffic():
    """cluster/zenoh/router.json5 (parsed by zenoh itself) as the hub between a driver and a worker,
    wired the way cluster/README.md says: driver router and members both connect to it."""
    import zenoh

    from csaot_dist.runtime.messages import open_bus, parse_stats, stats_message

    conf = zenoh.Config.from_file(str(CLUSTER / "zenoh" / "router.json5"))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # the test's stand-in for <router-host>:7447
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router = zenoh.open(conf)
    cfg = TransportConfig(connect=[endpoint])
    driver = open_bus("clustertest", cfg, role="hub", listen=[f"tcp/127.0.0.1:{free_port()}"])
    worker = open_bus("clustertest", cfg, role="member")
    try:
        # Both directions: worker → driver (stats) and driver → worker (as the learners' weights go).
        for sender, receiver, key in ((worker, driver, "stats/worker/w0"), (driver, worker, "stats/learner/x")):
            got: list[dict] = []
            receiver.subscribe(key, lambda m: got.append(parse_stats(m).values))
            pub = sender.publisher(key)
            assert pub.wait_for_subscribers(10.0), f"{key}: the router did not link the driver and the worker"
            deadline = time.monotonic() + 10.0
            while not got and time.monotonic() < deadline:  # routes settle just after matching: resend
                pub.put(*stats_message(key, {"steps": 32}, {"x": np.zeros(3, np.float32)}))
                time.sleep(0.2)
            assert got and got[0] == {"steps": 32}, key
    finally:
        worker.close()
        driver.close()
        router.close()


_CLUSTER_JOB = textwrap.dedent("""
    import json, sys, threading, time
    import ray
    from ray.cluster_utils import Cluster
    from csaot_dist.config import load_config
    from csaot_dist.evaluate import evaluate_run
    from csaot_dist.runtime.driver import train

    def workers():
        # (name, actor) of every rollout worker the driver has started and Ray still has.
        for a in ray.util.list_named_actors(all_namespaces=True):
            if "-worker-" in a["name"]:
                try:
                    yield a["name"], ray.get_actor(a["name"], namespace=a["namespace"])
                except ValueError:
                    pass  # already gone

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2})
    doomed = cluster.add_node(num_cpus=2)
    cluster.wait_for_nodes()
    try:
        ray.init(address=cluster.address, log_to_driver=False)
        nodes = sorted(n["NodeID"] for n in ray.nodes() if n["Alive"])
        cfg = load_config(sys.argv[1], ["runtime.num_workers=2", "runtime.budget.env_steps=1800",
                                        "runtime.budget.wall_time_s=200", "runtime.checkpoint_dir=ckpt",
                                        "runtime.checkpoint_every=2"])
        out = {}
        t = threading.Thread(target=lambda: out.setdefault("r", train(cfg, address=cluster.address,
                                                                      show_progress=False)))
        t.start()
        # Record where each worker runs; once the worker on the second node has sent fragments and applied
        # a published update (zenoh across the nodes both ways), remove that node.
        placed, doomed_progress = {}, None
        while t.is_alive() and doomed_progress is None:
            time.sleep(0.5)
            for name, actor in workers():
                try:
                    if name not in placed:
                        placed[name] = ray.get(actor.node.remote(), timeout=10)
                    node = placed[name]
                    if node == doomed.node_id and len(set(placed.values())) == 2:
                        p = ray.get(actor.progress.remote(), timeout=10)
                        if p["fragments_sent"] > 0 and p["weights_received"] > 4:
                            doomed_progress = p
                except ray.exceptions.RayError:
                    pass  # not up yet: the next round asks again
        if doomed_progress is not None:
            cluster.remove_node(doomed)
        t.join()
        r = out["r"]
        ev = evaluate_run(r.run_id, maps=["SingleTurn"], episodes=1, show_progress=False)
        print("RESULT " + json.dumps({
            "nodes": nodes, "placed": placed, "doomed": doomed.node_id, "head": cluster.head_node.node_id,
            "doomed_progress": doomed_progress, "steps": r.env_steps, "status": r.status, "restarts": r.restarts,
            "recoveries": r.recoveries, "versions": r.learner_versions, "checkpoints": sorted(r.checkpoints),
            "workers": [{k: s[k] for k in ("node", "fragments_sent", "weights_received")} for s in r.worker_summaries],
            "eval_el": ev.summaries["SingleTurn"].el_mean, "eval_run": ev.run_id, "train_run": r.run_id}))
    finally:
        ray.shutdown()
        cluster.shutdown()
""")


@pytest.mark.slow
def test_two_node_cluster_trains_on_both_nodes_survives_losing_one_and_evaluates(mlflow_store, tmp_path):
    """A 2-node Ray cluster on one machine trains the smoke config with a rollout worker on each node
    (zenoh across the nodes both ways); the node holding one worker is removed mid-run, the run finishes
    its budget with that worker restarted on the remaining node, and the trained run evaluates as a
    nested MLflow run. (Its own process: a ray.cluster_utils.Cluster cannot share the session's Ray
    instance. One cluster for both halves: a cluster's start costs more than the assertions.)"""
    from csaot_dist.bench.netns import can_create_namespaces

    if can_create_namespaces()[0]:
        pytest.skip("the network-namespace cluster test below covers this on a real link (and costs the same)")
    script = tmp_path / "cluster_job.py"
    script.write_text(_CLUSTER_JOB)
    # The timeout only guards against a hang: the job's own budget is in env steps.
    proc = subprocess.run(
        [sys.executable, str(script), str(REPO / "configs" / "smoke.yaml")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-6000:]
    out = json.loads(lines[-1][len("RESULT ") :])
    assert len(out["nodes"]) == 2
    assert sorted(set(out["placed"].values())) == out["nodes"], "rollout workers were not spread over both nodes"
    # zenoh across the nodes: the second node's worker published fragments and applied published weights.
    assert out["doomed_progress"], "the worker on the second node never sent fragments and got an update"
    assert out["status"] == "FINISHED" and out["steps"] >= 1800
    assert out["restarts"] >= 1 and any(k == "worker" for k, _ in out["recoveries"]), out
    assert [w["node"] for w in out["workers"]] == [out["head"]] * 2, "the finished workers run on the head node"
    assert all(w["fragments_sent"] > 0 and w["weights_received"] >= 4 for w in out["workers"])
    assert out["checkpoints"] == ["detection", "movement", "navigation", "obstacle"]
    assert all(v >= 1 for v in out["versions"].values())
    assert 1 <= out["eval_el"] <= 15
    from mlflow import MlflowClient

    assert MlflowClient(mlflow_store).get_run(out["eval_run"]).data.tags["mlflow.parentRunId"] == out["train_run"]


@pytest.fixture
def netns_or_skip() -> None:
    """Network namespaces, or a skip with the reason; with CSAOT_REQUIRE_NETNS=1 (CI) a failure instead."""
    import os

    from csaot_dist.bench.netns import can_create_namespaces

    ok, why = can_create_namespaces()
    if not ok:
        if os.environ.get("CSAOT_REQUIRE_NETNS") == "1":
            pytest.fail(f"CSAOT_REQUIRE_NETNS=1, but this machine cannot make network namespaces: {why}")
        pytest.skip(f"no network namespaces here: {why}")


@pytest.mark.slow
@pytest.mark.timeout(1500)  # the run's own bound is 1200 s; the suite's 300 s was hit on a loaded machine
def test_two_ray_nodes_in_network_namespaces_over_tls_lose_one_and_leave_nothing(netns_or_skip, tmp_path):
    """Two Ray nodes in two namespaces joined by a veth pair (10.213.0.1 and .2, inside them only), the
    zenoh hub on TLS at the head's namespace address and Ray's own traffic on mutual TLS (RAY_USE_TLS): workers on both nodes sample, the worker node is
    killed (every process in its namespace), the run finishes its budget on the head with the lost worker
    replaced, the trained run evaluates, and no namespace, link or process is left behind."""
    import psutil

    from csaot_dist.bench.netns import HEAD_IP, run

    before = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    r = run(str(REPO / "configs" / "smoke.yaml"), 3000, tmp_path / "job", evaluate=True, ray_tls=True)
    assert r.get("status") == "FINISHED" and r["returncode"] == 0, r.get("driver_log_tail")
    assert r["endpoints"] == [f"tls/{HEAD_IP}:0"]  # the hub listened in the head's namespace, over TLS
    assert len(r["nodes"]) == 2 and sorted(set(r["placed"].values())) == r["nodes"], r["placed"]
    assert r["ready"] and r["killed_processes"] > 0  # the second node's worker sampled, then the node was lost
    assert r["steps"] >= 3000 and r["restarts"] >= 1, r
    # The lost worker sampled again on the head before the budget ran out, and both clocks of that are kept.
    assert r["recovery_from_loss_s"] is not None and r["recovery_s"] is not None, r
    assert [w["node"] for w in r["workers"]] == [r["head"]] * 2, "the finished workers run on the head node"
    assert all(w["fragments_sent"] > 0 and w["weights_received"] >= 4 for w in r["workers"])
    assert all(v >= 1 for v in r["versions"].values())
    assert 1 <= r["eval_el"] <= 15
    # Torn down: the namespaces (and with them the veth pair), their processes, the temporary directories.
    assert subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout == before
    left = []
    for p in psutil.process_iter(["cmdline"]):
        try:
            if any("csaot-netns-" in a for a in p.info["cmdline"] or ()):
                left.append(p.info["cmdline"])
        except psutil.Error:
            pass
    assert not left, left
