"""Where a profile's time goes: every profiled function sorted into a bucket (physics, rendering, LIDAR,
policy forward, fragment encoding, PPO, other) by its file and name, and the buckets' times and shares."""

from __future__ import annotations

PHYSICS = "physics/pybullet"
RENDERING = "rendering"
LIDAR = "LIDAR"
POLICY = "policy forward"
ENCODING = "fragment encoding/safetensors"
PPO = "PPO loss/backward/optimizer"
OTHER = "other"
BUCKETS = (PHYSICS, RENDERING, LIDAR, POLICY, ENCODING, PPO, OTHER)

Func = tuple[str, int, str]  # pstats' key: (filename, line, function name)

_RENDER_CALLS = ("getCameraImage", "computeViewMatrix", "computeProjectionMatrix")
_LIDAR_CALLS = ("rayTest",)  # rayTest, rayTestBatch
_ENV_FILES = (
    "world.py",
    "vehicles.py",
    "obstacles.py",
    "paths.py",
    "scripted.py",
    "tracking_env.py",
    "rewards.py",
    "parallel.py",
    "maps.py",
    "scenery.py",
    "spaces.py",
    "procedural.py",
)


def norm_path(path: str) -> str:
    return path.replace("\\", "/")


def classify(func: Func) -> str | None:
    """The bucket a function's own time belongs to, or None when it has no bucket of its own (it then
    inherits its callers' buckets; see ``bucket_times``)."""
    filename, _, name = func
    path = norm_path(filename)
    if "pybullet" in name or "/pybullet" in path or path.endswith("pybullet_utils/bullet_client.py"):
        if any(c in name for c in _RENDER_CALLS):
            return RENDERING
        if any(c in name for c in _LIDAR_CALLS):
            return LIDAR
        return PHYSICS
    if "/csaot_dist/" in path:
        sub = path.rsplit("/csaot_dist/", 1)[1]
        if sub == "env/camera.py":
            return RENDERING
        if sub == "env/lidar.py":
            return LIDAR
        if sub.startswith("env/") and sub.rsplit("/", 1)[-1] in _ENV_FILES or sub == "runtime/method_env.py":
            return PHYSICS
        if sub in ("fragment.py", "runtime/messages.py") or sub.startswith("transport/"):
            return ENCODING
        if sub == "runtime/sampler.py":
            return {"_emit": ENCODING, "_act": POLICY, "_apply_weights": ENCODING}.get(name, OTHER)
        if sub.startswith("agents/"):
            return ENCODING if name in ("load_role_weights", "role_weights") else POLICY
        if sub.startswith("ppo/"):
            return ENCODING if name == "weights" else PPO
        return None
    if "/safetensors/" in path:
        return ENCODING
    if (
        ("/torch/autograd/" in path and not path.endswith(("grad_mode.py", "profiler.py")))
        or "/torch/optim/" in path
        or path.endswith("torch/nn/utils/clip_grad.py")
    ):
        return PPO
    if "run_backward" in name or "_EngineBase" in name:
        return PPO
    return None


def bucket_shares_of(stats: dict[Func, tuple], classify_fn=classify):
    """A function ``func -> {bucket: fraction}`` over pstats' raw table (``pstats.Stats(...).stats``:
    func -> (primitive calls, calls, tottime, cumtime, callers), callers: caller -> (cc, nc, tt, ct)).

    A function with a bucket of its own (``classify_fn``) is all that bucket. One without inherits its
    callers' mix, each caller weighted by the cumulative time it spends in the function: the fixed
    point of d(f) = sum_c w(c, f) d(c), solved by iteration (recursion and call cycles included, e.g.
    torch's ``_call_impl`` -> ``forward`` -> ``_call_impl``). Mass that reaches no bucketed caller (a
    root such as the profiling harness, or a closed cycle) is ``other``."""
    import numpy as np

    funcs = list(stats)
    for entry in list(stats.values()):
        funcs.extend(c for c in entry[4] if c not in stats)
    index = {f: i for i, f in enumerate(dict.fromkeys(funcs))}
    col = {b: j for j, b in enumerate(BUCKETS)}
    n = len(index)
    fixed = np.zeros((n, len(BUCKETS)))
    src, dst, wts = [], [], []
    for f, i in index.items():
        own = classify_fn(f)
        if own is not None:
            fixed[i, col.setdefault(own, col[OTHER])] = 1.0
            continue
        callers = stats.get(f, (0, 0, 0.0, 0.0, {}))[4]
        weights = {}
        for caller, edge in callers.items():
            if caller == f:
                continue  # direct recursion: the outer frame decides
            if isinstance(edge, tuple):
                weights[caller] = edge[3] if edge[3] > 0 else edge[1] * 1e-9
            else:  # old pstats: a plain call count
                weights[caller] = float(edge) * 1e-9
        total = sum(weights.values())
        for caller, w in weights.items():
            if total > 0 and w > 0:
                src.append(index[caller])
                dst.append(i)
                wts.append(w / total)
    src_a, dst_a, w_a = np.asarray(src, int), np.asarray(dst, int), np.asarray(wts, float)[:, None]
    d = fixed.copy()
    for _ in range(10_000):
        new = fixed.copy()
        if len(src_a):
            np.add.at(new, dst_a, w_a * d[src_a])
        done = np.abs(new - d).max() < 1e-12
        d = new
        if done:
            break
    d[:, col[OTHER]] += np.clip(1.0 - d.sum(axis=1), 0.0, None)

    def dist(func: Func) -> dict[str, float]:
        i = index.get(func)
        if i is None:
            return {classify_fn(func) or OTHER: 1.0}
        return {b: float(d[i, j]) for b, j in col.items() if d[i, j] > 0}

    return dist


def bucket_times(stats: dict[Func, tuple], classify_fn=classify) -> dict[str, float]:
    """Seconds of own time (tottime) per bucket, see ``bucket_shares_of``. Covers every bucket in
    ``BUCKETS`` and sums to the table's total own time."""
    dist = bucket_shares_of(stats, classify_fn)
    out = {b: 0.0 for b in BUCKETS}
    for func, (_, _, tt, _, _) in stats.items():
        if tt > 0:
            for bucket, share in dist(func).items():
                out[bucket] = out.get(bucket, 0.0) + tt * share
    return out


def shares(times: dict[str, float]) -> dict[str, float]:
    """Percent of the total per bucket (sums to 100 unless everything is zero)."""
    total = sum(times.values())
    return {b: (100.0 * t / total if total > 0 else 0.0) for b, t in times.items()}
