"""The ``runtime``, ``transport`` and ``tracking`` sections: processes, budget, zenoh, MLflow."""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import Field, field_validator, model_validator

from csaot_dist.config.base import Section


class BudgetConfig(Section):
    env_steps: int | None = Field(None, ge=1, description="Stop after this many environment steps in total.")
    episodes: int | None = Field(None, ge=1, description="Stop after this many finished episodes.")
    wall_time_s: float | None = Field(None, gt=0, description="Stop after this many seconds.")

    @model_validator(mode="after")
    def _some_budget(self) -> BudgetConfig:
        if self.env_steps is None and self.episodes is None and self.wall_time_s is None:
            raise ValueError("runtime.budget needs at least one of env_steps, episodes, wall_time_s")
        return self


class ProceduralTrain(Section):
    """Generated training maps beside ``runtime.train_maps`` (a generalist's variety): ``count`` maps of
    seeds ``seed .. seed + count - 1``, difficulties spread over ``difficulty`` (``procedural.procedural_pool``).
    Keep the seeds apart from every test map's (``csaot generalize`` refuses an overlap)."""

    count: int = Field(0, ge=0, le=100_000, description="Generated training maps (0: none).")
    seed: int = Field(100_000, ge=0, description="Seed of the first; map k uses seed + k.")
    difficulty: tuple[float, float] = Field(
        (0.3, 0.8), description="[lowest, highest] generator difficulty, in [0, 1]."
    )
    share: float | None = Field(
        None,
        ge=0,
        le=1,
        description="Share of episodes on a generated map (the rest on train_maps, each equally "
        "often); None: every map of the pool equally often.",
    )

    @field_validator("difficulty")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= v[0] <= v[1] <= 1.0:
            raise ValueError(f"needs 0 <= lowest <= highest <= 1, got {list(v)}")
        return v

    def seeds(self) -> range:
        return range(self.seed, self.seed + self.count)


class RuntimeConfig(Section):
    renamed = {"stats_interval_s": "log_interval_s"}
    mode: Literal["ray", "serial"] = Field("ray", description="ray: distributed; serial: one process, for debugging.")
    ship_features: bool = Field(
        True,
        description="With one frozen encoder shared by every role (agents.encoder freeze), fragments carry its "
        "features of each frame (0.5 KB a step) instead of the pixels (12 KB at 64x64); the learners read them as "
        "they are. Off: the frames travel (e.g. to inspect them).",
    )
    share_observations: bool = Field(
        True,
        description="Each env window's observations (frames or features, and their ground truth) travel once "
        "per worker on traj/obs/{worker}, not once in every role's fragment; the learners join them back. Off: "
        "every role's fragment carries its own copy (4x the frames' bytes with CSAOT's four roles).",
    )
    num_workers: int | None = Field(None, ge=1, description="Rollout workers; default fills the machine's cores.")
    envs_per_worker: int = Field(
        4,
        ge=1,
        le=64,
        description="Envs each rollout worker steps in lockstep with one batched forward pass per step "
        "(CSAOT: 1.6x the env steps/s of 1 on 2 cores, docs/benchmarks.md).",
    )
    train_maps: list[str] | None = Field(
        None,
        description="Maps the workers train on (names, YAML paths, procedural:SEED[:DIFFICULTY]); default "
        "[env.map]. Up to envs_per_worker maps: each env keeps one; more (with procedural_train): each env draws "
        "its next episode's map, seeded.",
    )
    procedural_train: ProceduralTrain = Field(default_factory=ProceduralTrain)
    fragment_length: int = Field(32, ge=2, le=4096, description="Steps per trajectory fragment.")
    max_policy_lag: int = Field(4, ge=0, description="Fragments more versions behind than this are dropped (counted).")
    weights_interval_s: float = Field(
        0.0,
        ge=0,
        description="A learner publishes its weights at most this often (the newest then, when the "
        "interval has passed); its queryable always answers with the newest. Every publish reaches every worker, "
        "so at scale the weights fan-out (workers x updates/s x size) is the first limit (docs/benchmarks.md, "
        "'Scale on paper'); a longer interval shows as policy lag. 0: after every update.",
    )
    learner_queue: int = Field(64, ge=1, description="Bounded fragment queue per learner (backpressure beyond).")
    worker_cpus: float = Field(0.5, gt=0, description="Ray CPU request per worker (fractional is fine).")
    learner_cpus: float = Field(0.25, gt=0, description="Ray CPU request per learner.")
    learner_gpus: float = Field(0.0, ge=0, description="Ray GPU request per learner.")
    torch_threads: int = Field(1, ge=1, description="torch threads in each process (avoid oversubscription).")
    checkpoint_every: int = Field(20, ge=1, description="Learner updates between checkpoints.")
    checkpoint_dir: str = Field("checkpoints", description="Where learners write checkpoints (per run id).")
    log_interval_s: float = Field(
        2.0, gt=0, description="How often the driver logs metrics to MLflow (was stats_interval_s, still accepted)."
    )
    dashboard: bool = Field(
        False,
        description="Start Ray's dashboard with a local Ray (actors, restarts, CPU and memory per process, logs); "
        "its URL is printed beside the run id and logged as the run's tag ray.dashboard. Needs ray[default].",
    )
    dashboard_host: str = Field("127.0.0.1", description="Where the dashboard listens: loopback unless you say so.")
    dashboard_port: int = Field(8265, ge=1, le=65535, description="The dashboard's port.")
    liveliness_timeout_s: float = Field(
        60.0,
        gt=0,
        description="A worker with no steps, or a learner with no update while data flows, for this long is replaced.",
    )
    start_timeout_s: float = Field(
        600.0,
        gt=0,
        description="A worker that has not reported its first steps this long after it was (re)started is "
        "replaced (a hang at start); until then liveliness_timeout_s does not apply, since a new process imports "
        "torch and builds its envs first, which a loaded machine stretches past a minute.",
    )
    seed: int = Field(0, ge=0)
    budget: BudgetConfig = Field(default_factory=lambda: BudgetConfig(env_steps=20_000))


class TlsFiles(Section):
    ca: str = Field(
        description="PEM file of the CA that signed the hub's certificate (members verify the hub with it)."
    )
    certificate: str = Field(description="PEM file of the hub's certificate (its names must cover the endpoints).")
    key: str = Field(description="PEM file of the hub's private key.")


def endpoint_host(endpoint: str) -> str:
    """The host of a zenoh endpoint ``proto/host:port[?...][#...]`` (an IPv6 address without brackets)."""
    rest = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    return (rest.rsplit(":", 1)[0] if ":" in rest else rest).strip("[]")


def is_loopback(endpoint: str) -> bool:
    """Whether an endpoint stays on this machine's loopback (``localhost`` or a loopback address; a DNS
    name is assumed to leave it)."""
    host = endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class TransportConfig(Section):
    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:0"],
        description="zenoh endpoints the driver listens on; loopback by default (port 0 = pick a free one).",
    )
    connect: list[str] = Field(default_factory=list, description="zenoh endpoints to connect to (cluster routers).")
    advertise: list[str] = Field(
        default_factory=list,
        description="Endpoints workers and learners connect to, when the hub listens on 0.0.0.0 (e.g. tcp/HEAD_IP:7447).",
    )
    zenoh_config: str | None = Field(None, description="A zenoh JSON5 config file passed through.")
    max_payload_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="Messages larger than this are rejected.")
    shared_memory: bool = Field(
        False,
        description="zenoh's shared-memory transport between processes of one host. Off by default: every "
        "receiver maps each sender's 16 MiB pool and keeps the mapping after the sender is gone, so each "
        "replaced worker added ~20 MiB to every learner (docs/reliability.md, the soak).",
    )
    tls: TlsFiles | None = Field(
        None,
        description="The hub's own CA, certificate and key for tls/ endpoints; default: the driver makes a "
        "per-run CA and a certificate for the hub's addresses.",
    )
    insecure: bool = Field(
        False,
        description="INSECURE: no authentication, no encryption and no access control on the bus, so anyone who "
        "can reach an endpoint can read and inject fragments and weights. Only for a trusted private network; "
        "by default a non-loopback endpoint must be tls/ and every member authenticates.",
    )

    @field_validator("listen", "connect", "advertise")
    @classmethod
    def _endpoint_shape(cls, v: list[str]) -> list[str]:
        for e in v:
            if "/" not in e:
                raise ValueError(f"zenoh endpoint {e!r} must look like proto/host:port, e.g. tcp/127.0.0.1:7447")
        return v

    @model_validator(mode="after")
    def _closed_to_strangers(self) -> TransportConfig:
        """Refuse, before anything is bound or spawned, a bus that would be open beyond loopback."""
        if self.insecure:
            return self
        for name in ("listen", "connect", "advertise"):
            for e in getattr(self, name):
                if not is_loopback(e) and not e.lower().startswith("tls/"):
                    proto, _, rest = e.partition("/")
                    raise ValueError(
                        f"transport.{name} {e!r} is not loopback and not TLS: anyone who can reach it could read "
                        f"and inject fragments and weights. Use tls/{rest} (the driver makes a per-run CA and "
                        "certificates, or give transport.tls; members authenticate with per-run passwords), or, on "
                        "a trusted private network only, set transport.insecure: true"
                    )
        return self


class TrackingConfig(Section):
    uri: str | None = Field(
        None, description="MLflow tracking URI; default MLFLOW_TRACKING_URI or sqlite:///mlflow.db."
    )
    experiment: str = Field("csaot", description="MLflow experiment name.")
    run_name: str | None = None
    log_checkpoints: bool = Field(True, description="Upload final checkpoints as run artifacts.")
    register_model: bool = Field(
        True,
        description="At the end of `csaot train`, log the trained tracker as an MLflow model (pyfunc) of the run "
        "and register it as a new version of tracking.model_name (needs log_checkpoints).",
    )
    model_name: str | None = Field(
        None, description="Registered model name; default '{method}-{train map}', e.g. 'csaot-SingleTurn'."
    )
