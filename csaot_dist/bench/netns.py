"""A two-node Ray cluster on one machine over a real network link: two network namespaces joined by a
veth pair (10.213.0.1 and 10.213.0.2, addresses that exist only inside them), ``ray start --head`` in
the first, ``ray start --address`` in the second, and a ``csaot train`` driver in the first whose zenoh
hub listens on TLS at the head's address. The worker node is killed mid-run (every process in its
namespace, SIGKILL: the node is lost); the run finishes on the head, and the time until its worker
samples again there is the recovery time.

    csaot bench netns [--config configs/smoke.yaml] [--steps 1800]      (root; Linux)

Everything is torn down afterwards, also on failure: the processes in both namespaces, the namespaces
(and the veth link with them) and the temporary directories. No address outside the namespaces is used.
cluster/README.md, "Rehearse a cluster on one machine", gives the same steps by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

HEAD_IP, NODE_IP = "10.213.0.1", "10.213.0.2"
RAY_PORT = 6380


def can_create_namespaces() -> tuple[bool, str]:
    """Whether this machine lets us make network namespaces (root, ``ip`` with netns support)."""
    if not sys.platform.startswith("linux"):
        return False, "network namespaces are Linux only"
    if os.geteuid() != 0:
        return False, "creating network namespaces needs root"
    if shutil.which("ip") is None:
        return False, "the `ip` command (iproute2) is missing"
    name = f"csaot-probe-{uuid.uuid4().hex[:6]}"
    made = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if made.returncode:
        return False, f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return True, ""


def _sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run(list(cmd), capture_output=True, text=True)
    if check and out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({out.returncode}): {out.stderr.strip() or out.stdout.strip()}")
    return out


class NetnsCluster:
    """The two namespaces, their link and a Ray node in each; ``close`` removes all of it."""

    def __init__(self, cpus: tuple[int, int] = (2, 2), ray_tls: bool = False) -> None:
        """``ray_tls``: Ray's own traffic (GCS, raylets, workers, the driver) over mutual TLS with a CA made
        for the two addresses (``RAY_USE_TLS``; every Ray process of the cluster gets it)."""
        tag = uuid.uuid4().hex[:6]
        self.head_ns, self.node_ns = f"csaot-head-{tag}", f"csaot-node-{tag}"
        self.tmp = Path(tempfile.mkdtemp(prefix="csaot-netns-"))
        self.cpus = cpus
        self.address = f"{HEAD_IP}:{RAY_PORT}"
        self._made: list[str] = []
        # What every process of the cluster (the driver too) runs with. Ray's token authentication (on
        # by default in recent Ray: `ray start --head` refuses to start without a token) with one
        # token for the cluster, as `ray get-auth-token --generate` makes it, kept in a 0600 file.
        token = self.tmp / "ray-auth-token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        self.env: dict[str, str] = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token)}
        if ray_tls:
            from csaot_dist.transport.security import make_certificates

            ca, cert, key = make_certificates([HEAD_IP, NODE_IP, "127.0.0.1", "localhost"], client_auth=True)
            tls = self.tmp / "ray-tls"
            tls.mkdir(mode=0o700)
            for name, data in (("ca.pem", ca), ("node.pem", cert), ("node.key", key)):
                (tls / name).write_bytes(data)
                (tls / name).chmod(0o600)
            self.env |= {
                "RAY_USE_TLS": "1",
                "RAY_TLS_SERVER_CERT": str(tls / "node.pem"),
                "RAY_TLS_SERVER_KEY": str(tls / "node.key"),
                "RAY_TLS_CA_CERT": str(tls / "ca.pem"),
            }

    def __enter__(self) -> NetnsCluster:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        veth_head, veth_node = f"vh{self.head_ns[-6:]}", f"vn{self.node_ns[-6:]}"
        for ns in (self.head_ns, self.node_ns):
            _sh("ip", "netns", "add", ns)
            self._made.append(ns)
            _sh("ip", "-n", ns, "link", "set", "lo", "up")
        _sh(
            "ip",
            "link",
            "add",
            veth_head,
            "netns",
            self.head_ns,
            "type",
            "veth",
            "peer",
            veth_node,
            "netns",
            self.node_ns,
        )
        for ns, dev, ip in ((self.head_ns, veth_head, HEAD_IP), (self.node_ns, veth_node, NODE_IP)):
            _sh("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", dev)
            _sh("ip", "-n", ns, "link", "set", dev, "up")
        ray = shutil.which("ray") or str(Path(sys.executable).with_name("ray"))
        common = ["--disable-usage-stats", "--include-dashboard=false"]
        # A lost node is noticed by the head's health checks: every second, dead after three misses
        # (Ray's defaults, 3 s x 5, would let a short run end before the loss is seen).
        self.exec(
            self.head_ns,
            "env", "RAY_health_check_period_ms=1000", "RAY_health_check_failure_threshold=3",
            ray, "start", "--head", f"--node-ip-address={HEAD_IP}", f"--port={RAY_PORT}",
            f"--num-cpus={self.cpus[0]}", f"--temp-dir={self.tmp / 'head'}", *common,
        )  # fmt: skip
        self.exec(
            self.node_ns,
            ray, "start", f"--address={self.address}", f"--node-ip-address={NODE_IP}",
            f"--num-cpus={self.cpus[1]}", f"--temp-dir={self.tmp / 'node'}", "--disable-usage-stats",
        )  # fmt: skip

    def _inside(self, ns: str) -> list[str]:
        """The prefix that runs a command in ``ns`` with the cluster's environment."""
        return ["ip", "netns", "exec", ns, "env", *(f"{k}={v}" for k, v in self.env.items())]

    def exec(self, ns: str, *cmd: str) -> subprocess.CompletedProcess:
        return _sh(*self._inside(ns), *cmd)

    def popen(self, ns: str, cmd: list[str], **kw) -> subprocess.Popen:
        return subprocess.Popen([*self._inside(ns), *cmd], **kw)

    def pids(self, ns: str) -> list[int]:
        out = _sh("ip", "netns", "pids", ns, check=False)
        return [int(p) for p in out.stdout.split()]

    def kill_namespace(self, ns: str) -> int:
        """SIGKILL every process in ``ns`` (the node is lost, as when a machine dies); returns how many."""
        n = 0
        for _ in range(5):  # a dying raylet may still spawn: repeat until the namespace is empty
            pids = self.pids(ns)
            if not pids:
                break
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                    n += 1
                except ProcessLookupError:
                    pass
            time.sleep(0.2)
        return n

    def close(self) -> None:
        for ns in reversed(self._made):
            self.kill_namespace(ns)
        for ns in reversed(self._made):
            _sh("ip", "netns", "del", ns, check=False)  # the veth pair goes with its namespaces
        self._made.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)


# The driver, run inside the head's namespace: it trains with workers spread over both nodes, tells the
# caller (a line on stdout) once the worker on the second node has sent fragments and applied published
# weights, and prints the result as JSON at the end.
DRIVER = r"""
import json, sys, threading, time
import ray
from csaot_dist.config import load_config
from csaot_dist.evaluate.evaluate import evaluate_run
from csaot_dist.runtime.driver import train

address, config, steps, uri = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
ray.init(address=address, log_to_driver=False)
head = ray.get_runtime_context().get_node_id()
nodes = sorted(n["NodeID"] for n in ray.nodes() if n["Alive"])
cfg = load_config(config, ["runtime.num_workers=2", f"runtime.budget.env_steps={steps}",
                           "runtime.budget.wall_time_s=900", "runtime.checkpoint_dir=ckpt",
                           f"transport.listen=[tls/{address.split(':')[0]}:0]", f"tracking.uri={uri}"])
out = {}
t = threading.Thread(target=lambda: out.setdefault("r", train(cfg, address=address, show_progress=False)))
t.start()
placed, ready, lost, recovered_at = {}, False, None, None
while t.is_alive() and recovered_at is None:
    time.sleep(0.5)
    for a in ray.util.list_named_actors(all_namespaces=True):
        if "-worker-" not in a["name"]:
            continue
        try:
            actor = ray.get_actor(a["name"], namespace=a["namespace"])
            if not ready:
                placed.setdefault(a["name"], ray.get(actor.node.remote(), timeout=10))
                if placed[a["name"]] != head and len(set(placed.values())) == 2:
                    p = ray.get(actor.progress.remote(), timeout=10)
                    if p["fragments_sent"] > 0 and p["weights_received"] >= 2:  # zenoh across the link both ways
                        ready, lost = True, (a["name"], p["worker_id"])
                        print("NODE_READY " + json.dumps(p), flush=True)
            elif a["name"] == lost[0]:  # the lost worker's replacement sampling on the head
                p = ray.get(actor.progress.remote(), timeout=10)
                if p["worker_id"] != lost[1] and p["fragments_sent"] > 0:
                    recovered_at = time.time()
        except (ValueError, ray.exceptions.RayError):
            pass
t.join()
r = out["r"]
ev = evaluate_run(r.run_id, maps=["SingleTurn"], episodes=1, uri=uri, show_progress=False) if "--eval" in sys.argv else None
print("RESULT " + json.dumps({
    "eval_el": ev.summaries["SingleTurn"].el_mean if ev else None, "eval_run": ev.run_id if ev else None,
    "nodes": nodes, "head": head, "placed": placed, "ready": ready, "recovered_at": recovered_at, "steps": r.env_steps, "status": r.status,
    "restarts": r.restarts, "recoveries": r.recoveries, "versions": r.learner_versions,
    "workers": [{k: s[k] for k in ("node", "fragments_sent", "weights_received")} for s in r.worker_summaries],
    "run": r.run_id, "endpoints": cfg.transport.listen}), flush=True)
"""


def run(
    config: str, steps: int, workdir: Path, timeout_s: float = 1200.0, evaluate: bool = False, ray_tls: bool = False
) -> dict:
    """Train on the namespace cluster, kill the worker node once its worker has exchanged data with the
    head, and return the driver's result with ``lost_at`` and ``recovery_s`` (from the kill to the
    replacement worker's first fragment, as the driver measured it); with ``evaluate`` the trained run is
    also evaluated (one SingleTurn episode, a nested MLflow run)."""
    workdir.mkdir(parents=True, exist_ok=True)
    script = workdir / "netns_driver.py"
    script.write_text(DRIVER)
    uri = f"sqlite:///{workdir / 'mlflow.db'}"
    with NetnsCluster(ray_tls=ray_tls) as cluster:
        log = open(workdir / "driver.log", "w+")  # noqa: SIM115 (closed below)
        proc = cluster.popen(
            cluster.head_ns,
            [
                sys.executable,
                str(script),
                cluster.address,
                str(Path(config).resolve()),
                str(steps),
                uri,
                *(["--eval"] if evaluate else []),
            ],
            cwd=workdir,
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
        )
        result: dict = {}
        try:
            assert proc.stdout is not None
            for line in proc.stdout:
                if line.startswith("NODE_READY "):
                    result["killed_processes"] = cluster.kill_namespace(cluster.node_ns)
                    result["lost_at"] = time.time()
                elif line.startswith("RESULT "):
                    result.update(json.loads(line[len("RESULT ") :]))
            proc.wait(timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
            log.close()
        result["driver_log_tail"] = (workdir / "driver.log").read_text()[-4000:]
        result["returncode"] = proc.returncode
    # From the kill to the replacement's first fragment on the head (detection, restart, weights, sampling),
    # and the driver's own measure (from noticing the failure to the replacement's first report).
    at = result.get("recovered_at")
    result["recovery_from_loss_s"] = at - result["lost_at"] if at and "lost_at" in result else None
    result["recovery_s"] = max((s for k, s in result.get("recoveries", []) if k == "worker"), default=None)
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="csaot bench netns", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "config_files" / "smoke.yaml"))
    ap.add_argument("--steps", type=int, default=3000, help="the run's env-step budget")
    ap.add_argument("--ray-tls", action="store_true", help="Ray's own traffic over mutual TLS too (RAY_USE_TLS)")
    args = ap.parse_args(argv)
    ok, why = can_create_namespaces()
    if not ok:
        print(f"cannot run: {why}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="csaot-bench-netns-") as d:
        t0 = time.monotonic()
        r = run(args.config, args.steps, Path(d), ray_tls=args.ray_tls)
        wall = time.monotonic() - t0
    if r.get("status") != "FINISHED":
        print(json.dumps(r, indent=1), file=sys.stderr)
        return 1
    print("| measure | value |\n|---|---:|")
    print(f"| env steps | {r['steps']} |\n| workers restarted | {r['restarts']} |")
    print(f"| node lost to its worker sampling again on the head (s) | {r['recovery_from_loss_s']:.1f} |")
    print(f"| driver: failure noticed to the replacement's first report (s) | {r['recovery_s']:.1f} |")
    print(f"| wall time, cluster start to teardown (s) | {wall:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
