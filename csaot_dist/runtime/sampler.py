"""Sampling room: environments + role agents → trajectory fragments and episode stats.

No transport and no Ray here; the rollout worker actor and the serial runner both drive a
``Sampler``. Weights arrive through ``set_weights`` and are applied between steps, never during a
forward pass. Each env slot keeps its own LSTM state and per-role fragment buffers; a fragment is
emitted when it holds ``fragment_length`` steps, with the value of the next observation as its
bootstrap (computed by the same forward pass that chooses the next action).

The slots step in lockstep: one batched forward pass (``Policy.act_batch``) chooses the actions of
every slot that needs one, then each env steps. At these model sizes per-call overhead dominates: a
pass over 4 rows costs about 1.3 times a pass over 1 (``csaot bench agents``), so the
``runtime.envs_per_worker`` envs share one pass per step.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch

from csaot_dist.agents import build_policy, obs_vector
from csaot_dist.agents.policy import ActOutput
from csaot_dist.config import Config
from csaot_dist.env.corner_follower import CornerFollower
from csaot_dist.env.maps import MapSpec, load_map
from csaot_dist.env.scripted import FollowTarget, RouteFollower
from csaot_dist.env.truth import PRIVILEGED_DIM, TRUTH_DIM, privileged_vector, truth_vector
from csaot_dist.fragment import SHARED, TEACHER_DIM, Fragment
from csaot_dist.runtime.method_env import MethodEnv, train_map_pool
from csaot_dist.runtime.stats import EpisodeStat

log = logging.getLogger(__name__)


@dataclass
class SampleBatch:
    # One list per env window: every role's fragment of the same T steps, so of the same observations.
    windows: list[list[Fragment]]
    episodes: list[EpisodeStat]
    steps: int  # env steps delivered in these fragments (each step counted once, not per role)

    @property
    def fragments(self) -> list[Fragment]:
        return [f for window in self.windows for f in window]


Teacher = FollowTarget | RouteFollower | CornerFollower
MAP_DRAW_SALT = 0x3A95  # draw mode: env k's map sequence is SeedSequence([MAP_DRAW_SALT, its seed])
DRIVE_SALT = 0x5D21  # agents.teacher.drive: who drives each episode, a stream of its own (the others keep theirs)


class _Slot:
    """Per-env state: observation, LSTM state, episode counters, fragment buffers."""

    def __init__(self, adapter: MethodEnv, roles: tuple[str, ...], map_source: str, seed: int) -> None:
        self.adapter = adapter
        self.map_source = map_source  # name, path or procedural reference, to rebuild the env
        self.draw_rng: np.random.Generator | None = None  # draw mode: picks each episode's map
        self.seed = seed
        self.resets = 0
        self.roles = roles
        self.obs: dict[str, Any] | None = None
        self.info: dict[str, Any] | None = None  # ground truth of ``obs``'s frame (labels, privileged critic)
        self.privileged: np.ndarray | None = None  # privileged_vector(info), computed once per observation
        self.teacher: Any = None  # agents.teacher (sampler.Teacher): labels each observation once, in order
        self.teacher_action = np.zeros(TEACHER_DIM, np.float32)
        self.teacher_drives = False  # agents.teacher.drive: this episode executes the teacher's actions
        self.teacher_labelled = False  # teacher_action is a label of obs (agents.teacher.label_every)
        self.observed = 0  # observations of this episode so far (agents.teacher.label_every's clock)
        self.state: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
        self.start = True
        self.episode_id = 0
        self.ep_len = 0
        self.ep_return = 0.0
        self.role_returns = {r: 0.0 for r in roles}
        self.buf: dict[str, dict[str, list]] = {}  # per role: what differs between the roles
        self.obs_buf: dict[str, list] = {}  # fragment.SHARED: what every role's fragment of the window holds
        self.h0: dict[str, np.ndarray] = {}
        self.c0: dict[str, np.ndarray] = {}
        self.pending_out: ActOutput | None = None  # the act() output for self.obs, computed before the step
        self.n = 0  # steps in the fragment being filled


class Sampler:
    def __init__(self, cfg: Config, worker_id: str, seed: int, maps: list[str] | None = None) -> None:
        self.cfg = cfg
        self.worker_id = worker_id
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self._drive_rng = np.random.default_rng([DRIVE_SALT, seed])
        self.policy = build_policy(cfg.agents, cfg.env)
        self.policy.eval()
        self.roles: tuple[str, ...] = tuple(self.policy.roles)
        # One frozen encoder for every role: its features of each frame travel instead of the pixels.
        self.ship_features = cfg.runtime.ship_features and self.policy.shared_features
        # -1: the worker's own random init; any learner version replaces it.
        self.versions = {r: -1 for r in self.roles}
        self.epsilon = {r: 0.0 for r in self.roles}
        self.weights_received = 0
        self._pending_weights: dict[str, tuple[int, dict[str, torch.Tensor], float]] = {}
        self._weights_lock = threading.Lock()  # set_weights runs on the transport's receive thread
        self._shapes: dict[str, dict[str, tuple]] = {}
        self.pool = list(maps or train_map_pool(cfg))
        self._generated = 0 if maps else cfg.runtime.procedural_train.count  # the pool's last entries
        self._specs: dict[str, MapSpec] = {}  # the maps this worker has loaded (generated ones cost ~0.1 s)
        self._teachers: dict[tuple[int, str], Teacher] = {}
        self._corner_grids: dict[str, CornerFollower] = {}  # one per map: the slots' corner teachers copy it
        # Up to one map per env: each env keeps its map. More maps than envs: each env draws the map of its
        # next episode (seeded per env), rebuilding its world when the map changes (~40 ms, a few % of an episode).
        self.draw = len(self.pool) > cfg.runtime.envs_per_worker
        self.slots = []
        for i in range(cfg.runtime.envs_per_worker):
            slot_seed = seed + 104729 * i
            draw_rng = np.random.default_rng([MAP_DRAW_SALT, slot_seed]) if self.draw else None
            source = self._draw(draw_rng) if draw_rng else self.pool[i % len(self.pool)]
            slot = _Slot(MethodEnv(cfg, self._spec(source)), self.roles, source, slot_seed)
            slot.draw_rng = draw_rng
            slot.teacher = self._teacher(slot)
            self.slots.append(slot)
        self.seq = {r: 0 for r in self.roles}
        self.env_errors = 0
        self.timings = {"inference_s": 0.0, "env_s": 0.0, "teacher_s": 0.0, "weights_s": 0.0}
        self.steps_done = 0

    # ------------------------------------------------------------------------------- weights
    def check_weights(self, role: str, tensors: dict[str, torch.Tensor]) -> None:
        """Raise ValueError unless ``tensors`` have exactly this role's names, shapes and dtypes."""
        if role not in self.versions:
            raise KeyError(f"weights for unknown role {role!r}; this worker runs {self.roles}")
        mine = self._shapes.setdefault(
            role, {k: (tuple(t.shape), t.dtype) for k, t in self.policy.role_weights(role).items()}
        )
        theirs = {k: (tuple(t.shape), t.dtype) for k, t in tensors.items()}
        if theirs != mine:
            missing, extra = sorted(set(mine) - set(theirs)), sorted(set(theirs) - set(mine))
            wrong = sorted(k for k in set(mine) & set(theirs) if mine[k] != theirs[k])
            raise ValueError(
                f"weights for {role!r} do not fit: missing {missing[:3]}, unexpected {extra[:3]}, "
                f"wrong shape/dtype {wrong[:3]}"
            )

    def set_weights(self, role: str, version: int, tensors: dict[str, torch.Tensor], epsilon: float) -> None:
        """Queue weights (from any thread); applied before the next step. Older never replace newer."""
        if role not in self.versions:
            raise KeyError(f"weights for unknown role {role!r}")
        with self._weights_lock:
            newest = max(self.versions[role], self._pending_weights.get(role, (-1, None, 0.0))[0])
            if version > newest:
                self._pending_weights[role] = (version, tensors, epsilon)

    def pending_roles(self) -> set[str]:
        with self._weights_lock:
            return set(self._pending_weights)

    def _apply_weights(self) -> bool:
        if not self._pending_weights:  # racy read is fine: a miss is picked up next step
            return False
        t = time.perf_counter()
        with self._weights_lock:
            pending, self._pending_weights = self._pending_weights, {}
        for role, (version, tensors, eps) in pending.items():
            self.policy.load_role_weights(role, tensors)
            self.versions[role] = version
            self.epsilon[role] = eps
            self.weights_received += 1
        self.timings["weights_s"] += time.perf_counter() - t
        return True

    # ------------------------------------------------------------------------------ sampling
    def _act(self, slots: list[_Slot]) -> None:
        """One batched forward pass: sets ``pending_out`` of each slot in ``slots``."""
        t = time.perf_counter()
        with torch.no_grad():
            outs = self.policy.act_batch(
                [cast("dict[str, Any]", s.obs) for s in slots],  # a slot acts once it has observed
                [s.state for s in slots],
                [s.start for s in slots],
                deterministic=False,
                epsilon=self.epsilon,
                rng=self.rng,
                privileged=[cast(np.ndarray, s.privileged) for s in slots],  # set with every observation
            )
        for slot, out in zip(slots, outs, strict=True):
            slot.pending_out = out
        self.timings["inference_s"] += time.perf_counter() - t

    def _observe(self, slot: _Slot, obs: dict[str, Any], info: dict[str, Any]) -> None:
        slot.obs, slot.info = obs, info
        slot.privileged = privileged_vector(info, self.cfg.env.lidar_range, slot.adapter.spec.max_episode_length)
        if slot.teacher is not None:
            t = time.perf_counter()
            # agents.teacher.label_every: the teacher follows every step and labels one in N; every step of an
            # episode that it drives (its actions are the ones executed).
            if slot.teacher_drives or slot.observed % self.cfg.agents.teacher.label_every == 0:
                slot.teacher_action = np.asarray(slot.teacher.act(obs, info), np.float32)
                slot.teacher_labelled = True
            else:
                slot.teacher.observe(obs, info)
                slot.teacher_action = np.zeros(TEACHER_DIM, np.float32)
                slot.teacher_labelled = False
            self.timings["teacher_s"] += time.perf_counter() - t
        slot.observed += 1

    def _teacher(self, slot: _Slot) -> Teacher | None:
        """agents.teacher for the map of ``slot``'s env (route and corner teachers know the map), one per
        map and slot. A corner teacher's obstacle grids (up to a second and ~5 MB a map) are built once per
        map and shared by the slots' shallow copies (its per-episode state is reassigned, never mutated)."""
        teacher, env = self.cfg.agents.teacher, self.cfg.env
        if not teacher.enabled:
            return None
        key = (id(slot), str(slot.map_source))
        if key not in self._teachers:
            spec = slot.adapter.spec
            if teacher.kind == "route":
                made: Teacher = RouteFollower(spec.target_path(), env.control_period, teacher.distance)
            elif teacher.kind == "corner":
                source = str(slot.map_source)
                if source not in self._corner_grids:
                    self._corner_grids[source] = CornerFollower.for_map(
                        spec,
                        env.control_period,
                        teacher.distance,
                        camera_fov=env.camera_fov,
                        max_speed=env.max_speed,
                        movers=teacher.movers,
                        smooth_weight=teacher.smooth,
                        accel_smooth_weight=teacher.accel_smooth,
                        **({} if teacher.clearance is None else {"clearance": teacher.clearance}),
                    )
                made = copy.copy(self._corner_grids[source])
                made.reset()
            else:
                made = FollowTarget(env.control_period, teacher.distance)
            self._teachers[key] = made
        return self._teachers[key]

    def _next_map(self, slot: _Slot) -> None:
        """In draw mode: the map of ``slot``'s next episode; a new one rebuilds its env (and teacher)."""
        if slot.draw_rng is None or slot.resets == 0:  # the first episode plays the map drawn at construction
            return
        source = self._draw(slot.draw_rng)
        if source != slot.map_source:
            slot.adapter.close()
            slot.adapter, slot.map_source = MethodEnv(self.cfg, self._spec(source)), source
            slot.teacher = self._teacher(slot)

    def _draw(self, rng: np.random.Generator) -> str:
        share = self.cfg.runtime.procedural_train.share
        split = len(self.pool) - self._generated
        named, generated = self.pool[:split], self.pool[split:]
        if share is None or not named or not generated:
            return self.pool[int(rng.integers(len(self.pool)))]
        group = generated if rng.random() < share else named
        return group[int(rng.integers(len(group)))]

    def _spec(self, source: str) -> MapSpec:
        if source not in self._specs:
            self._specs[source] = load_map(source)
        return self._specs[source]

    def _reset_slot(self, slot: _Slot) -> None:
        self._next_map(slot)
        # A distinct, reproducible seed per episode of this slot.
        seed = slot.seed + 7919 * slot.resets
        slot.resets += 1
        if slot.teacher is not None:
            slot.teacher.reset()
        slot.teacher_drives = self._teacher_drives(slot)
        slot.observed = 0
        try:
            self._observe(slot, *slot.adapter.reset(seed))
        except Exception:  # a broken env: rebuild it once; a second failure is a real error
            self.env_errors += 1
            log.exception(
                "env reset failed on map %s (error %d); rebuilding the env", slot.adapter.map_name, self.env_errors
            )
            slot.adapter.close()
            slot.adapter = MethodEnv(self.cfg, self._spec(slot.map_source))
            self._observe(slot, *slot.adapter.reset(seed + 1))
        slot.state = self.policy.initial_state()
        slot.start = True
        slot.ep_len, slot.ep_return = 0, 0.0
        slot.role_returns = {r: 0.0 for r in self.roles}
        slot.pending_out = None

    def _teacher_drives(self, slot: _Slot) -> bool:
        """DAgger's β (``agents.teacher.drive``): whether the next episode executes the teacher's actions. Its
        decay counts env steps of learner data as the navigation weights' version × the steps of one update."""
        t = self.cfg.agents.teacher
        if t.drive <= 0 or slot.teacher is None:
            return False
        beta = t.drive
        if t.drive_decay_steps:
            steps = (
                max(self.versions.get("navigation", 0), 0)
                * self.cfg.ppo.batch_fragments
                * self.cfg.runtime.fragment_length
            )
            beta *= max(0.0, 1.0 - steps / t.drive_decay_steps)
        return bool(self._drive_rng.random() < beta)

    def _new_buffers(self, slot: _Slot) -> None:
        zero = self.policy.initial_state()
        slot.buf = {
            r: {k: [] for k in ("extra", "action", "logprob", "logprob_pi", "value", "reward", "policy_version")}
            for r in self.roles
        }
        slot.obs_buf = {k: [] for k in SHARED}
        for r in self.roles:
            h, c = zero[r] if slot.start or slot.state is None else slot.state[r]
            slot.h0[r], slot.c0[r] = np.asarray(h, np.float32).copy(), np.asarray(c, np.float32).copy()

    def _emit(self, slot: _Slot, bootstrap: dict[str, float]) -> list[Fragment]:
        """Every role's fragment of the slot's window; what they hold alike (fragment.SHARED) is built
        once and shared by all of them."""
        ob = slot.obs_buf
        n = len(ob["truth"])
        shared: dict[str, Any] = {
            "frame": (
                np.zeros((n, 0, 0, 3), np.uint8)
                if self.ship_features
                else np.stack(ob["frame"]).astype(np.uint8, copy=False)
            ),
            "features": (
                np.asarray(ob["features"], np.float32) if self.ship_features else np.zeros((n, 0), np.float32)
            ),
            "vec": np.asarray(ob["vec"], np.float32),
            "truth": np.asarray(ob["truth"], np.float32).reshape(-1, TRUTH_DIM),
            "privileged": np.asarray(ob["privileged"], np.float32).reshape(-1, PRIVILEGED_DIM),
            "done": np.asarray(ob["done"], np.bool_),
            "terminated": np.asarray(ob["terminated"], np.bool_),
            "start": np.asarray(ob["start"], np.bool_),
            "episode_id": np.asarray(ob["episode_id"], np.int64),
            "teacher": np.asarray(ob["teacher"], np.float32).reshape(-1, TEACHER_DIM),
            "teacher_drove": np.asarray(ob["teacher_drove"], np.bool_),
            "teacher_labelled": np.asarray(ob["teacher_labelled"], np.bool_),
        }
        frags = []
        for r in self.roles:
            b = slot.buf[r]
            frags.append(
                Fragment(
                    role=r,
                    worker_id=self.worker_id,
                    seq=self.seq[r],
                    **shared,
                    extra=np.asarray(b["extra"], np.float32).reshape(len(b["extra"]), -1),
                    action=np.asarray(b["action"], np.float32),
                    logprob=np.asarray(b["logprob"], np.float32),
                    logprob_pi=np.asarray(b["logprob_pi"], np.float32),
                    value=np.asarray(b["value"], np.float32),
                    reward=np.asarray(b["reward"], np.float32),
                    h0=slot.h0[r],
                    c0=slot.c0[r],
                    bootstrap_value=np.asarray([bootstrap[r]], np.float32),
                    policy_version=np.asarray(b["policy_version"], np.int64),
                )
            )
            self.seq[r] += 1
        return frags

    def sample(self) -> SampleBatch:
        """Run every env slot until it completes one fragment; return the fragments and finished episodes."""
        T = self.cfg.runtime.fragment_length
        windows: list[list[Fragment]] = []
        episodes: list[EpisodeStat] = []
        steps = 0
        for slot in self.slots:
            if slot.obs is None:
                self._reset_slot(slot)
            self._new_buffers(slot)
            slot.n = 0
        active = list(self.slots)
        while active:
            if self._apply_weights():
                for slot in self.slots:  # chosen by the old weights; choose again with the new ones
                    slot.pending_out = None
            need = [slot for slot in active if slot.pending_out is None]
            if need:
                self._act(need)
            for slot in list(active):
                out = slot.pending_out
                assert out is not None  # every active slot acted above
                if slot.n == T:
                    # This forward pass also chooses the next fragment's first action: keep it pending.
                    windows.append(self._emit(slot, {r: float(out.value[r]) for r in self.roles}))
                    steps += T
                    active.remove(slot)
                    continue
                slot.pending_out = None
                self._step_slot(slot, out, episodes)
        self.steps_done += steps
        return SampleBatch(windows, episodes, steps)

    def _step_slot(self, slot: _Slot, out: ActOutput, episodes: list[EpisodeStat]) -> None:
        """Step one env with the chosen actions and append the step to the slot's buffers."""
        assert slot.obs is not None and slot.info is not None  # a slot steps once it has observed
        t = time.perf_counter()
        actions, logprob, logprob_pi = out.actions, out.logprob, out.logprob_pi
        if slot.teacher_drives:
            # The teacher's action is executed; the student's log-densities are of no use (PPO skips the step).
            actions = {**actions, "navigation": slot.teacher_action.copy()}
            logprob, logprob_pi = {**logprob, "navigation": 0.0}, {**logprob_pi, "navigation": 0.0}
        try:
            next_obs, rewards, term, trunc, info = slot.adapter.step(actions)
        except Exception:  # a broken env costs its partial fragment, never the worker
            self.env_errors += 1
            log.exception(
                "env step failed on map %s (error %d); resetting it and dropping the partial fragment",
                slot.adapter.map_name,
                self.env_errors,
            )
            self.timings["env_s"] += time.perf_counter() - t
            self._reset_slot(slot)
            self._new_buffers(slot)
            slot.n = 0
            return
        self.timings["env_s"] += time.perf_counter() - t
        done = term or trunc
        ob = slot.obs_buf
        ob["features" if self.ship_features else "frame"].append(
            out.features if self.ship_features else slot.obs["frame"]
        )
        for k, v in (
            ("vec", obs_vector(slot.obs)),
            ("truth", truth_vector(slot.info)),
            ("privileged", slot.privileged),
            ("done", done),
            ("terminated", term),
            ("start", slot.start),
            ("episode_id", slot.episode_id),
            ("teacher", slot.teacher_action),
            ("teacher_drove", slot.teacher_drives),
            ("teacher_labelled", slot.teacher_labelled),
        ):
            ob[k].append(v)
        for r in self.roles:
            b = slot.buf[r]
            b["extra"].append(out.extra[r])
            b["action"].append(actions[r])
            b["logprob"].append(logprob[r])
            b["logprob_pi"].append(logprob_pi[r])
            b["value"].append(out.value[r])
            b["reward"].append(rewards[r])
            b["policy_version"].append(self.versions[r])
            slot.role_returns[r] += rewards[r]
        slot.ep_len += 1
        slot.ep_return += rewards["navigation"]
        slot.n += 1
        if done:
            if not slot.teacher_drives:  # the teacher's episodes are no measure of the student (nor counted)
                episodes.append(
                    EpisodeStat(
                        map=slot.adapter.map_name,
                        length=slot.ep_len,
                        cumulative_reward=slot.ep_return,
                        terminated=term,
                        collision=bool(info.get("collision", False)),
                        worker_id=self.worker_id,
                        role_returns=dict(slot.role_returns),
                    )
                )
            slot.episode_id += 1
            self._reset_slot(slot)
        else:
            assert next_obs is not None  # only a finished episode has no next observation
            self._observe(slot, next_obs, info)
            slot.state, slot.start = out.state, False

    def close(self) -> None:
        for slot in self.slots:
            slot.adapter.close()
