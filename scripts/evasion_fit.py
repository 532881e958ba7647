"""Can the corner teacher's evasions be fitted from the state at all, and with how much data?

The teacher drives generated training maps from encounter starts (a crossing mover within the first steps), its
label plus Gaussian noise executed so that the states spread like a student's. Every step records the privileged
state (target and nearest mover in the tracker's frame, ``env.truth.privileged_vector``), the car's speed,
acceleration and steering, the teacher's label and its mover-blind twin's (``CornerFollower.act_and_blind``). An
MLP fits the evasion, label - blind, from all of that (the blind label an input: the route is not the question);
one map in five is held out. Reported on the evasion steps (|label - blind| > ``agents.teacher.evasion_gap``), on
training and held-out maps: the fit's mean |error| against the floor of driving as the blind twin (predicting 0),
and the share of steps where the fit is nearer the label than the twin is. The training error is what the labels'
own inconsistency leaves (a label the state does not decide); the held-out one what the data size leaves.

    python scripts/evasion_fit.py [--config configs/recommended/all_maps.yaml] [--maps 250] [--episodes 6] \
      [--noise 0.1] [--epochs 40] [--scaling] [--without-mover] [--teacher evade=speed ...]

``--scaling``: fits on 1/8, 1/4, 1/2 and all of the training maps, with equal gradient steps, for the data curve.
``--features``: what the fit reads (``FEATURES``): the privileged state with the blind label (the default), without
it, or the LIDAR scans the student observes (this step's and the last) with the car's state, and with the first layer's
targets (visibility, box, obstacle distance: what the student's supervised first layer estimates); or those
targets with the nearest mover's exact state and the action (``first-layer+mover``: what a student that estimated
the mover would read).

``--deploy RUN``: each fit (but those without the mover) drives the evasions of a trained student on generated
validation maps: the student acts, and where the fit's evasion exceeds ``evasion_gap`` (the fit gates itself) the
executed action is the student's own plus the fit's evasion (``--deploy-base blind``: the teacher's mover-blind
label plus the fit's, a route plan the student does not have); the share of max EL per map. How good a learned
evasion must be, measured on the student it would serve (``scripts/student_labels.py --takeover teacher``: the
teacher's own evasion there):

    python scripts/evasion_fit.py --maps 300 --features state+blind state lidar lidar+truth --deploy RUN --uri URI

``--estimate-mover`` first fits the nearest mover's position and velocity from the two LIDAR scans and the car
(dense labels: every step with a mover within 12 m) and prints its error on training and held-out maps;
``--features first-layer+estimate`` then reads that estimate where ``first-layer+mover`` reads the truth;
``--estimator conv`` makes it a circular convolution over the rays, and ``--lidar-rays N`` collects with N rays.
``--estimator geometric`` fits nothing: ``agents.mover_tracker`` (moving points against the old scans' free space,
one tracked object, odometry from the car's observed state, the target's centre from its image box) estimates the
mover along the collected episodes, scored on the steps with a mover within 12 m and on the evasion steps, and
online in the deploy. A ``--deploy`` run whose scan has a divisor of ``--lidar-rays`` rays sees every k-th ray of the
env's finer scan (the same angles: a 36-ray student beside a 180-ray tracker):

    python scripts/evasion_fit.py --maps 300 --lidar-rays 180 --estimate-mover --estimator geometric \
      --features first-layer+estimate --deploy RUN --uri URI --deploy-episodes 20

``--estimator seen`` is a bound, not an estimator: the exact state of the nearest mover among those the scan hit in
the last ``--seen-within`` steps (what a perfect tracker of this scan would know); both print the evasion steps by
what the scans showed of their mover (hit by this scan and the last, a first sight, hidden 1-3 steps, longer, never)
with the share the estimate reports and places within 1.5 m. ``--fit-seeds N`` fits (and deploys) each feature set
with N seeds: a deployed fit's closed loop moves with its seed.

``--cache FILE.npz`` keeps the collected steps (and what they were collected with) for the next call.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from csaot_dist.agents.mover_tracker import MoverTracker, odometry, scan_points, target_from_view, transform
from csaot_dist.env.truth import FIRST_LAYER_STATE, MOVER_STATE, REL_SCALE, SPEED_SCALE, mover_state

REPO = Path(__file__).resolve().parent.parent
HELD_OUT = 5  # every fifth map
VALIDATION_MAPS = [
    f"procedural:{m}" for m in ("8000:0.50", "8001:0.50", "8002:0.50", "8101:0.80", "8108:0.80", "8112:0.80")
]


def _truth_part(d: dict) -> np.ndarray:
    """The first layer's targets in the privileged vector: visibility, box, obstacle distance (env.truth)."""
    return d["priv"][..., FIRST_LAYER_STATE]


# What a fit reads, from one step's parts: priv (env.truth.privileged_vector), car (speed, acceleration, steering),
# blind (the mover-blind label, or at deployment the action the evasion is added to), lidar and prev (this step's
# and the last step's scans, obs["lidar"]).
FEATURES = {
    "state+blind": lambda d: [d["priv"], d["car"], d["blind"]],
    "state": lambda d: [d["priv"], d["car"]],
    # what a student that estimated the nearest mover's state would read: its first layer's targets, the mover's
    # exact state, the car and its own action (no exact pose of the target)
    "first-layer+mover": lambda d: [_truth_part(d), d["priv"][..., MOVER_STATE], d["car"], d["blind"]],
    "lidar": lambda d: [d["lidar"], d["prev"], d["car"]],
    "lidar+truth": lambda d: [d["lidar"], d["prev"], d["car"], _truth_part(d)],
    # the same with the mover's state estimated from the scans (--estimate-mover's fit, not the truth)
    "first-layer+estimate": lambda d: [_truth_part(d), d["estimate"], d["car"], d["blind"]],
}
NEEDS_LIDAR = ("lidar", "lidar+truth", "first-layer+estimate")
NEAR = 12.0  # m: the movers the estimator is fitted and scored on (an evasion's mover is nearer)
MOVER_SCALE = np.array([REL_SCALE, REL_SCALE, SPEED_SCALE, SPEED_SCALE])  # MOVER_STATE's x, y, vx, vy to m and m/s
MAX_MOVERS = 8  # movers a step records (the generated maps have up to 3, Complex 4)


def features(d: dict, name: str, without_mover: bool = False) -> np.ndarray:
    """The fit's input for feature set ``name`` (``without_mover``: the mover's part of the privileged state left out)."""
    parts = FEATURES[name](d)
    if without_mover:
        keep = [c for c in range(d["priv"].shape[-1]) if c not in range(MOVER_STATE.start, MOVER_STATE.stop)]
        parts = [p[..., keep] if p is d["priv"] else p for p in parts]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def step_parts(obs: dict, info: dict, prev: np.ndarray | None, lidar_range: float, max_el: int) -> dict:
    """One step's parts (all but ``blind``), ``prev`` the last step's scan (this one's on an episode's first step)."""
    from csaot_dist.env.truth import privileged_vector

    lidar = np.asarray(obs.get("lidar", np.zeros(0)), np.float32).reshape(-1)
    movers = np.asarray(info.get("dynamic_obstacles_state", ()), np.float32).reshape(-1, 4)
    if len(movers) > MAX_MOVERS:
        raise ValueError(f"a map with {len(movers)} movers: a step records at most MAX_MOVERS={MAX_MOVERS}")
    padded = np.zeros((MAX_MOVERS, 5), np.float32)  # x, y, heading, speed and 1 per mover (world frame)
    padded[: len(movers), :4], padded[: len(movers), 4] = movers, 1.0
    return {
        "priv": privileged_vector(info, lidar_range, max_el),
        "car": np.concatenate([obs["speed"], obs["acceleration"], obs["steering"]]).astype(np.float32),
        "lidar": lidar,
        "prev": lidar if prev is None else prev,
        "pose": np.asarray(info["tracker_pose"], np.float32),  # for --estimator seen and the visibility table
        "movers": padded,
    }


def collect(cfg: Any, maps: int, episodes: int, noise: float, teacher: dict[str, Any], seed: int = 0) -> dict:
    """Steps of the teacher (plus noise) on the first ``maps`` of the config's generated training maps
    (``runtime.procedural_train``'s seeds and difficulties), every episode an encounter start: each step's parts
    (``step_parts``, ``blind``), its map's index, whether it starts an episode and the evasion ``y`` = label - blind."""
    from csaot_dist.config import config_from_dict
    from csaot_dist.env.procedural import procedural_pool
    from csaot_dist.evaluate.baseline_runs import baseline_config
    from csaot_dist.evaluate.evaluate import resolve_maps
    from csaot_dist.runtime.method_env import MethodEnv
    from csaot_dist.runtime.teachers import corner_teacher

    data = baseline_config(cfg).model_dump(mode="json")
    data["env"]["route_start"] = {**data["env"]["route_start"], "probability": 1.0, "encounter": 1.0}
    env_cfg = config_from_dict(data, "evasion_fit env")
    rng = np.random.default_rng(seed)
    pool = cfg.runtime.procedural_train
    refs = procedural_pool(maps, pool.seed, pool.difficulty)
    rows: dict[str, list] = {
        k: [] for k in ("map", "start", "priv", "car", "blind", "lidar", "prev", "pose", "movers", "y")
    }
    for k, spec in enumerate(resolve_maps(refs)):
        env = MethodEnv(env_cfg, spec)
        planner = corner_teacher(spec, cfg, **teacher)
        try:
            for _ in range(episodes):
                obs, info = env.reset(int(rng.integers(1 << 30)))
                planner.reset()
                prev = None
                while True:
                    label, blind = planner.act_and_blind(obs, info)
                    parts = step_parts(obs, info, prev, env.lidar_range, spec.max_episode_length)
                    extra = {"map": k, "start": prev is None, "blind": blind, "y": label - blind}
                    for key, value in {**parts, **extra}.items():
                        rows[key].append(value)
                    prev = parts["lidar"]
                    act = np.clip(label + rng.normal(0.0, noise, 2), -0.5, 0.5).astype(np.float32)
                    obs, _, term, trunc, info = env.step({"navigation": act})
                    if term or trunc:
                        break
        finally:
            env.close()
    return {k: np.array(v) if k in ("map", "start") else np.stack(v).astype(np.float32) for k, v in rows.items()}


def fit(
    d: dict, inputs: np.ndarray, gap: float, epochs: int, share: float = 1.0, hidden: int = 256, seed: int = 0
) -> dict | None:
    """Fit label - blind from ``inputs`` on the training maps (the first ``share`` of them); errors on the evasion
    steps (None where the training or the held-out maps have none), and the fitted ``predict`` (inputs -> evasion).
    ``seed``: the net's initial weights and batch order (a deployed fit's closed loop moves with it)."""
    import torch

    torch.manual_seed(seed)
    test = d["map"] % HELD_OUT == 0
    train = ~test & (d["map"] <= share * d["map"].max())
    evasion = np.abs(d["y"]).max(1) > gap
    if not (train & evasion).any() or not (test & evasion).any():
        return None  # too few maps for this share: nothing to fit or to hold out
    x, y = torch.tensor(inputs), torch.tensor(d["y"])
    tr = torch.tensor(train)
    mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-6
    x = (x - mu) / sd
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, hidden), torch.nn.Tanh(),
        torch.nn.Linear(hidden, 2),
    )  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    weight = torch.where(torch.tensor(evasion), 11.0, 1.0)  # the generalist's evasion_weight 10
    xt, yt, wt = x[tr], y[tr], weight[tr]
    for _ in range(epochs):
        order = torch.randperm(len(xt))
        for b in range(0, len(xt), 512):
            i = order[b : b + 512]
            loss = ((((net(xt[i]) - yt[i]) ** 2).sum(-1)) * wt[i]).sum() / wt[i].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        err = np.abs(net(x).numpy() - d["y"]).sum(1)
    blind = np.abs(d["y"]).sum(1)
    net.eval()

    def predict(rows: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net((torch.as_tensor(rows, dtype=torch.float32) - mu) / sd).numpy()

    out: dict[str, Any] = {"steps": int(train.sum()), "evasions": int((train & evasion).sum()), "predict": predict}
    for name, m in (("train", train & evasion), ("held_out", test & evasion)):
        out[name] = {
            "error": float(err[m].mean()),
            "blind": float(blind[m].mean()),
            "nearer": float((err[m] < blind[m]).mean()),
        }
    return out


# --estimator: a dense MLP over the scans, a circular convolution over the rays, or agents.mover_tracker (nothing fitted)
ESTIMATORS = ("mlp", "conv", "geometric", "seen")


def _estimator_net(kind: str, rays: int, hidden: int) -> Any:
    """``mlp``: a dense net over [scan, last scan, car] (standardised); ``conv``: three circular 1-D convolutions over
    the rays of (scan, last scan, their difference), the same weights at every angle, so that a mover is the same
    pattern wherever it lies, then a dense head with the car's state."""
    import torch

    if kind == "mlp":
        return torch.nn.Sequential(
            torch.nn.Linear(2 * rays + 3, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
            torch.nn.Linear(hidden, 4),
        )  # fmt: skip

    class RayConv(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            conv = [
                torch.nn.Conv1d(c, o, 5, padding=2, padding_mode="circular") for c, o in ((3, 32), (32, 32), (32, 16))
            ]
            self.conv = torch.nn.Sequential(
                conv[0], torch.nn.ReLU(), conv[1], torch.nn.ReLU(), conv[2], torch.nn.ReLU()
            )
            self.head = torch.nn.Sequential(
                torch.nn.Linear(16 * rays + 3, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 4)
            )

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            scan, last, car = x[:, :rays], x[:, rays : 2 * rays], x[:, 2 * rays :]
            rings = self.conv(torch.stack([scan, last, scan - last], 1))
            return self.head(torch.cat([rings.flatten(1), car], 1))

    return RayConv()


def fit_mover_estimator(
    d: dict, kind: str = "mlp", epochs: int = 30, hidden: int = 256
) -> tuple[Any, dict, np.ndarray]:
    """The nearest mover's position and velocity in the tracker's frame (MOVER_STATE's first four, scaled) fitted from
    the two LIDAR scans and the car's state (``kind``: ``_estimator_net``), on every step of the training maps whose
    nearest mover is within ``NEAR`` (dense labels, unlike the evasions); its mean |error| in m and m/s there and on
    the held-out maps, ``estimate(parts) -> [N, 4]``, and its estimate of ``d``'s steps."""
    import torch

    torch.manual_seed(0)
    mover = d["priv"][:, MOVER_STATE][:, :4]
    present = d["priv"][:, MOVER_STATE][:, 4] > 0.5
    near = present & (np.hypot(mover[:, 0], mover[:, 1]) * REL_SCALE < NEAR)
    held = d["map"] % HELD_OUT == 0
    rays = d["lidar"].shape[1]
    x = torch.tensor(np.concatenate([d["lidar"], d["prev"], d["car"]], 1))
    mu, sd = x[~held].mean(0), x[~held].std(0) + 1e-6
    if kind == "conv":  # the scans stay ranges (a ray's own scale would break the angle's symmetry)
        mu[: 2 * rays], sd[: 2 * rays] = 0.0, 1.0
    net = _estimator_net(kind, rays, hidden)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    xn, y = (x - mu) / sd, torch.tensor(mover)
    rows = torch.tensor(np.flatnonzero(~held & near))
    for _ in range(epochs):
        order = rows[torch.randperm(len(rows))]
        for b in range(0, len(order), 512):
            i = order[b : b + 512]
            loss = ((net(xn[i]) - y[i]) ** 2).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    net.eval()

    def estimate(parts: dict) -> np.ndarray:
        with torch.no_grad():
            rows = torch.as_tensor(np.concatenate([parts["lidar"], parts["prev"], parts["car"]], -1))
            return np.concatenate([net(c).numpy() for c in torch.split((rows - mu) / sd, 8192)])

    estimated = estimate(d)
    err = np.abs(estimated - mover) * MOVER_SCALE
    scale = np.abs(mover - mover[~held & near].mean(0)) * MOVER_SCALE
    errors = {
        name: {"error": err[m].mean(0), "mean": scale[m].mean(0), "steps": int(m.sum())}
        for name, m in (("train", ~held & near), ("held_out", held & near))
    }
    return estimate, errors, estimated


class GeometricEstimate:
    """``agents.mover_tracker``'s tracker as the mover estimate a ``first-layer+estimate`` fit reads (nothing fitted):
    the pose change by odometry from the car's observed speed, acceleration and steering, the target's centre from
    its image box (the first layer's targets, read from the truth here as by every fit of this script) and the scan.
    ``over(d)`` runs it along collected steps; called on one step's rows (``FitDriven``) it keeps its state until
    ``reset``. Its estimate: MOVER_STATE's scaled x, y, vx, vy and 1 where a mover is reported, zeros elsewhere."""

    def __init__(self, env_cfg: Any) -> None:
        from csaot_dist.env.vehicles import LENGTH, WHEELBASE

        e = env_cfg
        self.tracker = MoverTracker(e.lidar_rays, e.lidar_range, e.control_period)
        self.kinematics = {
            "control_period": e.control_period, "physics_hz": e.physics_hz, "max_speed": e.max_speed,
            "wheelbase": WHEELBASE,
        }  # fmt: skip
        h, w = e.frame_size
        self.view = {"fov_deg": e.camera_fov, "aspect": w / h, "eye_ahead": LENGTH / 2 + 0.1}  # world._sense's camera
        self.lidar_range = e.lidar_range
        self._speed: float | None = None

    def reset(self) -> None:
        self._speed = None

    def step(self, lidar: np.ndarray, car: np.ndarray, truth: np.ndarray) -> np.ndarray:
        delta = None if self._speed is None else odometry(self._speed, car[1], car[2], **self.kinematics)
        self._speed = float(car[0])
        visible, box = truth[0] > 0.5, truth[1:5]  # FIRST_LAYER_STATE: visible, box, obstacle distance
        target = target_from_view(box, lidar, self.lidar_range, **self.view) if visible else None
        e = self.tracker.step(lidar, delta, target)
        return (e / np.append(MOVER_SCALE, 1.0)).astype(np.float32)

    def __call__(self, rows: dict) -> np.ndarray:
        return self.step(rows["lidar"][0], rows["car"][0], _truth_part(rows)[0])[None]

    def over(self, d: dict) -> np.ndarray:
        out = np.zeros((len(d["map"]), 5), np.float32)
        truth = _truth_part(d)
        for i in range(len(out)):
            if d["start"][i]:
                self.reset()
            out[i] = self.step(d["lidar"][i], d["car"][i], truth[i])
        return out


HIT_RADIUS = 0.7  # m: a scan point this near a mover's centre is a hit of that mover


def scan_hits_movers(scan: np.ndarray, pose: np.ndarray, movers: np.ndarray, lidar_range: float) -> np.ndarray:
    """Which of ``movers`` (``step_parts``' rows: world x, y, heading, speed, present) this scan hits: a hit point
    within ``HIT_RADIUS`` of the mover's centre (the 0.8 m box's faces lie within 0.57 m of it)."""
    present = movers[:, 4] > 0.5
    pts = scan_points(scan, lidar_range, np.linspace(0.0, 2 * np.pi, len(scan), endpoint=False))
    if not len(pts) or not present.any():
        return np.zeros(len(movers), bool)
    world = transform(np.asarray(pose, np.float64), pts)
    d = np.hypot(world[None, :, 0] - movers[:, None, 0], world[None, :, 1] - movers[:, None, 1]).min(1)
    return present & (d < HIT_RADIUS)


def mover_distances(pose: np.ndarray, movers: np.ndarray) -> np.ndarray:
    """Each of ``movers`` (``step_parts``' rows) centre to the car's centre, m; inf for an empty row (as
    ``env.truth.nearest_mover`` measures the nearest)."""
    return np.where(movers[:, 4] > 0.5, np.hypot(movers[:, 0] - pose[0], movers[:, 1] - pose[1]), np.inf)


class SeenEstimate:
    """A bound, not an estimator (privileged: it reads every mover's true state): the exact state of the nearest mover
    among those the scan hit within the last ``within`` steps (0: this scan), zeros where none. What a tracker that
    found every mover the scan shows, and carried it exactly while hidden, would report; the share of the deployed
    target that is left to any tracker of this scan."""

    def __init__(self, env_cfg: Any, within: int) -> None:
        self.range, self.within = env_cfg.lidar_range, within
        self.reset()

    def reset(self) -> None:
        self._t = 0
        self._last: dict[int, int] = {}  # mover index -> the step the scan last hit it

    def step(self, lidar: np.ndarray, pose: np.ndarray, movers: np.ndarray) -> np.ndarray:
        for j in np.flatnonzero(scan_hits_movers(lidar, pose, movers, self.range)):
            self._last[int(j)] = self._t
        known = [j for j, t in self._last.items() if self._t - t <= self.within]
        self._t += 1
        if not known:
            return np.zeros(5, np.float32)
        dist = mover_distances(pose, movers)
        j = min(known, key=lambda j: float(dist[j]))
        return np.array(mover_state(pose, movers[j, :4]), np.float32)

    def __call__(self, rows: dict) -> np.ndarray:
        return self.step(rows["lidar"][0], rows["pose"][0], rows["movers"][0])[None]

    def over(self, d: dict) -> np.ndarray:
        out = np.zeros((len(d["map"]), 5), np.float32)
        for i in range(len(out)):
            if d["start"][i]:
                self.reset()
            out[i] = self.step(d["lidar"][i], d["pose"][i], d["movers"][i])
        return out


def visibility_table(
    d: dict, estimated: np.ndarray, gap: float, lidar_range: float
) -> list[tuple[str, float, float, float]]:
    """The evasion steps whose nearest mover is within ``NEAR``, by what the scans showed of it: hit by this scan and
    the last, hit by this one first (a first sight), hidden for 1-3 steps, hidden longer, never hit this episode.
    Per class: its share of those steps, and the share where ``estimated`` reports a mover, and one within 1.5 m."""
    age = np.zeros(len(d["map"]), np.int64)
    first = np.zeros(len(d["map"]), bool)
    never = 1 << 30
    last: dict[int, int] = {}  # mover -> the step this episode's scans last hit it
    t0 = 0  # the episode's first step
    for i in range(len(age)):
        if d["start"][i]:
            last, t0 = {}, i
        movers = d["movers"][i]
        hits = scan_hits_movers(d["lidar"][i], d["pose"][i], movers, lidar_range)
        j = int(np.argmin(mover_distances(d["pose"][i], movers)))  # the nearest mover, as env.truth's
        first[i] = bool(hits[j]) and last.get(j, -2) != i - 1 and i > t0
        for k in np.flatnonzero(hits):
            last[int(k)] = i
        age[i] = i - last[j] if j in last else never
    mover = d["priv"][:, MOVER_STATE]
    near = (mover[:, 4] > 0.5) & (np.hypot(mover[:, 0], mover[:, 1]) * REL_SCALE < NEAR) & ~d["start"]
    evasion = near & (np.abs(d["y"]).max(1) > gap)
    found = estimated[:, 4] > 0.5
    close = found & (np.hypot(*((estimated[:, :2] - mover[:, :2]) * REL_SCALE).T) < 1.5)
    classes = {
        "hit by this scan and the last": (age == 0) & ~first,
        "a first sight (hit now, not by the last scan)": (age == 0) & first,
        "hidden 1-3 steps": (age >= 1) & (age <= 3),
        "hidden longer": (age > 3) & (age < never),
        "never hit this episode": age == never,
    }
    n = max(1, int(evasion.sum()))
    return [
        (name, float((evasion & c).sum() / n), float(found[evasion & c].mean()) if (evasion & c).any() else float("nan"),
         float(close[evasion & c].mean()) if (evasion & c).any() else float("nan"))
        for name, c in classes.items()
    ]  # fmt: skip


def geometric_scores(d: dict, estimated: np.ndarray, gap: float) -> dict[str, dict[str, float]]:
    """How the geometric estimate finds the nearest mover within ``NEAR``: on all such steps and on the evasion steps
    among them, the share where it reports one, its position error (median, mean, m) and velocity error (mean
    |vx|, |vy| error, m/s) there; and how often it reports one with no mover within ``NEAR`` + 2 m."""
    mover = d["priv"][:, MOVER_STATE]
    dist = np.hypot(mover[:, 0], mover[:, 1]) * REL_SCALE
    near = (mover[:, 4] > 0.5) & (dist < NEAR) & ~d["start"]
    evasion = np.abs(d["y"]).max(1) > gap
    found = estimated[:, 4] > 0.5
    err = np.abs(estimated[:, :4] - mover[:, :4]) * MOVER_SCALE
    pos = np.hypot(err[:, 0], err[:, 1])
    out = {}
    for name, m in (("near", near), ("near evasion", near & evasion)):
        f = m & found
        out[name] = {
            "steps": int(m.sum()), "found": float(f.sum() / max(1, m.sum())),
            "position median": float(np.median(pos[f])) if f.any() else float("nan"),
            "position mean": float(pos[f].mean()) if f.any() else float("nan"),
            "vx": float(err[f, 2].mean()) if f.any() else float("nan"),
            "vy": float(err[f, 3].mean()) if f.any() else float("nan"),
        }  # fmt: skip
    none = ~d["start"] & ~((mover[:, 4] > 0.5) & (dist < NEAR + 2.0))
    out["false"] = {"steps": int(none.sum()), "reported": float(found[none].mean()) if none.any() else float("nan")}
    return out


class FitDriven:
    """A trained student whose navigation action a fit changes where the fit evades (``deploy``): the executed action
    is ``base`` (the student's own action, or ``planner``'s mover-blind label) plus the fit's evasion wherever that
    exceeds ``gap``. A policy for ``evaluate.episodes.run_episode``, which hands it the step's info (and the
    privileged vector to a student that reads it)."""

    def __init__(
        self,
        policy: Any,
        predict: Any,
        feature_set: str,
        gap: float,
        planner: Any,
        estimate: Any,
        env: Any,
        stride: int = 1,
    ) -> None:
        self.policy, self.predict, self.feature_set, self.gap = policy, predict, feature_set, gap
        self.planner, self.estimate, self.env = planner, estimate, env
        self.roles = tuple(policy.roles)
        self.stride = stride  # the student sees every stride-th ray of the env's finer scan (the same angles)
        self._prev: np.ndarray | None = None

    def act(
        self, obs: dict, state: Any, start: bool, deterministic: bool = True, info: Any = None, **kwargs: Any
    ) -> Any:
        from csaot_dist.env.spaces import NAV_BOUND

        if start:
            self._prev = None
            if self.planner is not None:
                self.planner.reset()
            if hasattr(self.estimate, "reset"):  # a stateful estimate (GeometricEstimate)
                self.estimate.reset()
        parts = step_parts(obs, info, self._prev, self.env.lidar_range, self.env.spec.max_episode_length)
        self._prev = parts["lidar"]
        seen = obs if self.stride == 1 else {**obs, "lidar": np.asarray(obs["lidar"])[..., :: self.stride]}
        out = self.policy.act(seen, state, start=start, deterministic=deterministic, **kwargs)
        nav = np.array(out.actions["navigation"], dtype=np.float32, copy=True)
        parts["blind"] = nav[:2] if self.planner is None else self.planner.act_and_blind(obs, info)[1]
        rows = {key: v[None] for key, v in parts.items()}
        if self.estimate is not None:
            rows["estimate"] = self.estimate(rows)
        evasion = self.predict(features(rows, self.feature_set))[0]
        if np.abs(evasion).max() > self.gap:
            nav[:2] = np.clip(parts["blind"] + evasion, -NAV_BOUND, NAV_BOUND)
            out.actions = {**out.actions, "navigation": nav}
        return out

    def __getattr__(self, name: str) -> Any:  # reads_privileged, initial_state, ... of the student
        if name == "policy":
            raise AttributeError(name)
        return getattr(self.policy, name)


def deploy(
    predict: Any,
    feature_set: str,
    run_cfg: Any,
    weights: Any,
    maps: list[str],
    episodes: int,
    base: str,
    gap: float,
    estimate: Any = None,
    rays: int | None = None,
) -> dict[str, float]:
    """A trained student on ``maps`` (validation episodes, deterministic), the fit driving its evasions (``FitDriven``;
    ``estimate``: the mover estimator a ``first-layer+estimate`` fit reads). ``rays``: the env scans with this many
    rays (a multiple of the run's), the student seeing every k-th. The share of max EL per map."""
    from csaot_dist.evaluate.episodes import build_eval_policy, run_episode, validation_seed
    from csaot_dist.evaluate.evaluate import eval_randomization, resolve_maps, with_randomization
    from csaot_dist.runtime.method_env import MethodEnv
    from csaot_dist.runtime.teachers import corner_teacher

    cfg = with_randomization(run_cfg, eval_randomization(True))
    policy = build_eval_policy(cfg, weights)
    stride = 1
    if rays is not None and rays != cfg.env.lidar_rays:
        from csaot_dist.config import config_from_dict

        if rays % cfg.env.lidar_rays:
            raise ValueError(f"deploy: rays={rays} is not a multiple of the run's {cfg.env.lidar_rays}")
        stride = rays // cfg.env.lidar_rays
        data = cfg.model_dump(mode="json")
        data["env"]["lidar_rays"] = rays
        cfg = config_from_dict(data, "deploy --lidar-rays")
    shares = {}
    for spec in resolve_maps(maps):
        env = MethodEnv(cfg, spec)
        planner = corner_teacher(spec, cfg, movers="known") if base == "blind" else None
        driven = FitDriven(policy, predict, feature_set, gap, planner, estimate, env, stride)
        try:
            ends = [run_episode(driven, env, validation_seed(0, i)) for i in range(episodes)]
        finally:
            env.close()
        shares[spec.name] = float(np.mean([e.length / e.max_length for e in ends]))
    return shares


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(REPO / "configs" / "recommended" / "all_maps.yaml"))
    ap.add_argument("--maps", type=int, default=250, help="generated training maps (one in five held out)")
    ap.add_argument("--episodes", type=int, default=6, help="encounter-start episodes per map")
    ap.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian noise on the executed label")
    ap.add_argument("--epochs", type=int, default=40, help="passes over the full training set")
    ap.add_argument("--scaling", action="store_true", help="also fit on 1/8, 1/4 and 1/2 of the training maps")
    ap.add_argument("--without-mover", action="store_true", help="also fit without the mover's part of the state")
    ap.add_argument("--teacher", nargs="*", default=[], metavar="KEY=VALUE", help="agents.teacher overrides")
    ap.add_argument("--features", nargs="+", default=["state+blind"], choices=list(FEATURES), help="what the fit reads")
    ap.add_argument(
        "--estimate-mover",
        action="store_true",
        help="fit the nearest mover's state from the LIDAR scans first (needed by --features first-layer+estimate)",
    )
    ap.add_argument("--estimator", choices=ESTIMATORS, default="mlp", help="--estimate-mover's model")
    ap.add_argument(
        "--seen-within",
        type=int,
        default=3,
        metavar="K",
        help="--estimator seen: movers the scan hit in the last K steps",
    )
    ap.add_argument("--fit-seeds", type=int, default=1, metavar="N", help="fit (and deploy) each feature set N times")
    ap.add_argument(
        "--lidar-rays", type=int, help="collect with env.lidar_rays set to this (a --deploy run's rays must divide it)"
    )
    ap.add_argument("--cache", metavar="FILE.npz", help="keep the collected steps here, and reuse them from here")
    ap.add_argument("--deploy", metavar="RUN", help="a trained run whose student the fits' evasions then drive")
    ap.add_argument("--uri", default=None, help="MLflow tracking URI of --deploy")
    ap.add_argument("--deploy-maps", nargs="+", default=VALIDATION_MAPS, help="maps --deploy drives")
    ap.add_argument("--deploy-episodes", type=int, default=10, help="validation episodes per map")
    ap.add_argument(
        "--deploy-base", choices=("student", "blind"), default="student", help="what the evasion is added to"
    )
    args = ap.parse_args(argv)
    from csaot_dist.config import load_config
    from csaot_dist.runtime.teachers import teacher_overrides

    cfg = load_config(args.config)
    if args.lidar_rays is not None:
        from csaot_dist.config import config_from_dict

        data = cfg.model_dump(mode="json")
        data["env"]["lidar_rays"] = args.lidar_rays
        try:
            cfg = config_from_dict(data, "--lidar-rays")
        except ValueError as e:  # ConfigError names the key
            ap.error(str(e))
    try:
        overrides = teacher_overrides(cfg, args.teacher)
    except ValueError as e:
        ap.error(f"--teacher: {e}")
    if "first-layer+estimate" in args.features and not args.estimate_mover:
        ap.error("--features first-layer+estimate reads --estimate-mover's estimate: add --estimate-mover")
    if not cfg.env.lidar_observation and (set(args.features) & set(NEEDS_LIDAR) or args.estimate_mover):
        ap.error(f"--features {' '.join(NEEDS_LIDAR)} read obs['lidar']: {args.config} has env.lidar_observation false")
    run = None
    if args.deploy:
        from csaot_dist.evaluate.trained import load_weights
        from csaot_dist.tracking import load_run_config

        run_cfg = load_run_config(args.uri, args.deploy)
        if cfg.env.lidar_rays % run_cfg.env.lidar_rays or run_cfg.env.lidar_range != cfg.env.lidar_range:
            ap.error(
                f"--deploy: the run's LIDAR ({run_cfg.env.lidar_rays} rays, range {run_cfg.env.lidar_range:g}) does "
                f"not divide --config's ({cfg.env.lidar_rays} rays, range {cfg.env.lidar_range:g}): the student sees "
                "every k-th ray of the collection's scan"
            )
        run = (run_cfg, load_weights(run_cfg, args.deploy, args.uri, None))
    t0 = time.perf_counter()
    # What the collected steps depend on: a --cache file made under other settings is refused, not reused.
    made_by = json.dumps(
        {"config": cfg.model_dump(mode="json"), "maps": args.maps, "episodes": args.episodes, "noise": args.noise,
         "teacher": overrides}, sort_keys=True, default=str,
    )  # fmt: skip
    if args.cache and Path(args.cache).is_file():
        with np.load(args.cache) as z:
            if str(z["made_by"]) != made_by:
                ap.error(f"--cache {args.cache} was collected with other settings; remove it or name another file")
            d = {k: z[k] for k in z.files if k != "made_by"}
    else:
        d = collect(cfg, args.maps, args.episodes, args.noise, overrides)
        if args.cache:
            np.savez(args.cache, made_by=np.array(made_by), **d)
    gap = cfg.agents.teacher.evasion_gap
    evasion = np.abs(d["y"]).max(1) > gap
    print(
        f"{len(d['y'])} steps on {args.maps} maps in {time.perf_counter() - t0:.0f} s; evasion steps {evasion.mean():.1%}"
    )
    estimate = None
    if args.estimate_mover and args.estimator in ("geometric", "seen"):
        for key, what in (("start", "episode starts"), ("movers", "poses and movers")):
            if key not in d:
                ap.error(f"--cache {args.cache} has no {what} (an older revision's): remove it or name another")
        estimate = (
            GeometricEstimate(cfg.env) if args.estimator == "geometric" else SeenEstimate(cfg.env, args.seen_within)
        )
        d["estimate"] = estimate.over(d)
        scores = geometric_scores(d, d["estimate"], gap)
        what = (
            "agents.mover_tracker, odometry, the target from its image box"
            if args.estimator == "geometric"
            else f"the exact state of those the scan hit in the last {args.seen_within} steps: a bound"
        )
        print(f"the nearest mover from the LIDAR scans ({what}; {cfg.env.lidar_rays} rays), movers within {NEAR:g} m:")
        print("| steps | n | found | position median, m | mean, m | vx error, m/s | vy error, m/s |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for name in ("near", "near evasion"):
            g = scores[name]
            print(
                f"| {name} | {g['steps']} | {g['found']:.2f} | {g['position median']:.2f} | {g['position mean']:.2f} "
                f"| {g['vx']:.2f} | {g['vy']:.2f} |"
            )
        print(f"no mover within {NEAR + 2:g} m: a mover reported on {scores['false']['reported']:.1%} of the steps")
        print("\nthe evasion steps with a mover within 12 m, by what the scans showed of it:")
        print("| the nearest mover | share | reported | within 1.5 m |\n|---|---:|---:|---:|")
        for name, share, reported, close in visibility_table(d, d["estimate"], gap, cfg.env.lidar_range):
            print(f"| {name} | {share:.3f} | {reported:.2f} | {close:.2f} |")
    elif args.estimate_mover:
        estimate, errors, d["estimate"] = fit_mover_estimator(d, args.estimator)
        print(
            f"the nearest mover's state from the LIDAR scans ({args.estimator}, {cfg.env.lidar_rays} rays), movers "
            f"within {NEAR:g} m, mean |error| (predicting the mean):"
        )
        print("| maps | steps | x, m | y, m | vx, m/s | vy, m/s |\n|---|---:|---:|---:|---:|---:|")
        for name, e in errors.items():
            cells = " | ".join(f"{a:.2f} ({b:.2f})" for a, b in zip(e["error"], e["mean"], strict=True))
            print(f"| {name.replace('_', '-')} | {e['steps']} | {cells} |")
    print(
        "| fit | training steps | evasion steps | evasion |error|, training maps (blind) | nearer the label | "
        "held-out maps (blind) | nearer the label |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    fits: list[tuple[str, str, bool, float, int]] = []  # (row, feature set, without the mover, share, fit seed)

    def add(row: str, fs: str, without_mover: bool, share: float) -> None:
        for k in range(args.fit_seeds):
            fits.append((row if args.fit_seeds == 1 else f"{row}, fit seed {k}", fs, without_mover, share, k))

    for fs in args.features:
        tag = "" if fs == "state+blind" else f" ({fs})"
        if args.scaling:
            for s in (0.125, 0.25, 0.5):
                add(f"{s:g} of the maps{tag}", fs, False, s)
        add(f"all{tag}", fs, False, 1.0)
        if args.without_mover and fs in ("state+blind", "state"):
            add(f"all, without the mover{tag}", fs, True, 1.0)
    deployed: list[tuple[str, dict[str, float]]] = []
    for name, fs, without_mover, share, seed in fits:
        r = fit(
            d, features(d, fs, without_mover), gap, max(1, int(args.epochs / share)), share, seed=seed
        )  # equal steps
        if r is None:
            print(f"| {name} | no evasion steps to fit or hold out: more --maps | | | | | |")
            continue
        tr, ho = r["train"], r["held_out"]
        print(
            f"| {name} | {r['steps']} | {r['evasions']} | {tr['error']:.3f} ({tr['blind']:.3f}) | {tr['nearer']:.1%} | "
            f"{ho['error']:.3f} ({ho['blind']:.3f}) | {ho['nearer']:.1%} |",
            flush=True,
        )
        if run is not None and not without_mover:
            shares = deploy(
                r["predict"], fs, *run, args.deploy_maps, args.deploy_episodes, args.deploy_base, gap, estimate,
                cfg.env.lidar_rays,
            )  # fmt: skip
            deployed.append((name, shares))
    if deployed:
        names = list(deployed[0][1])
        print(f"\nthe fits driving {args.deploy}'s evasions (base: {args.deploy_base}), share of max EL:")
        print("| fit | " + " | ".join(names) + " | mean | worst |")
        print("|---|" + "---:|" * (len(names) + 2))
        for name, shares in deployed:
            v = list(shares.values())
            print(f"| {name} | " + " | ".join(f"{x:.2f}" for x in v) + f" | {np.mean(v):.3f} | {min(v):.2f} |")


if __name__ == "__main__":
    main()
