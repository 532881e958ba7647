"""Sampling room: environments + role agents → trajectory fragments and episode stats.

No transport and no Ray here; the rollout worker actor and the serial runner both drive a
``Sampler``. Weights arrive in its inbox (``weights``, a ``WeightsInbox``) and are applied between
steps, never during a forward pass. Each env slot keeps its own LSTM state, teacher (``teachers``) and
window of steps (``adder.WindowAdder``); a window is emitted as every role's fragment when it holds
``fragment_length`` steps, with the value of the next observation as its bootstrap (computed by the
same forward pass that chooses the next action). The maps the envs play: ``method_env.MapPool``.

The slots step in lockstep: one batched forward pass (``Policy.act_batch``) chooses the actions of
every slot that needs one, then each env steps. At these model sizes per-call overhead dominates: a
pass over 4 rows costs about 1.3 times a pass over 1 (``csaot bench agents``), so the
``runtime.envs_per_worker`` envs share one pass per step.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch

from csaot_dist.agents import build_policy, obs_vector
from csaot_dist.agents.policy import ActOutput
from csaot_dist.config import Config
from csaot_dist.env.truth import privileged_vector, truth_vector
from csaot_dist.fragment import TEACHER_DIM, Fragment
from csaot_dist.runtime.adder import WindowAdder
from csaot_dist.runtime.method_env import MapPool, MethodEnv
from csaot_dist.runtime.records import EpisodeRecord
from csaot_dist.runtime.shaping import info_potential, shaping_term
from csaot_dist.runtime.teachers import Teachers
from csaot_dist.runtime.weights_inbox import WeightsInbox

log = logging.getLogger(__name__)


@dataclass
class SampleBatch:
    # One list per env window: every role's fragment of the same T steps, so of the same observations.
    windows: list[list[Fragment]]
    episodes: list[EpisodeRecord]
    steps: int  # env steps delivered in these fragments (each step counted once, not per role)

    @property
    def fragments(self) -> list[Fragment]:
        return [f for window in self.windows for f in window]


MAP_DRAW_SALT = 0x3A95  # draw mode: env k's map sequence is SeedSequence([MAP_DRAW_SALT, its seed])
DRIVE_SALT = 0x5D21  # agents.teacher.drive: who drives each episode, a stream of its own (the others keep theirs)
TAKEOVER_SALT = 0x7A4E  # agents.teacher.takeover: the same, its own stream, so that drive's draws stay as they were


class _Slot:
    """Per-env state: observation, LSTM state, episode counters, the window being filled."""

    def __init__(
        self, adapter: MethodEnv, roles: tuple[str, ...], map_source: str, seed: int, ship_features: bool
    ) -> None:
        self.adapter = adapter
        self.map_source = map_source  # name, path or procedural reference, to rebuild the env
        self.draw_rng: np.random.Generator | None = None  # draw mode: picks each episode's map
        self.seed = seed
        self.resets = 0
        self.roles = roles
        self.obs: dict[str, Any] | None = None
        self.info: dict[str, Any] | None = None  # ground truth of ``obs``'s frame (labels, privileged critic)
        self.privileged: np.ndarray | None = None  # privileged_vector(info), computed once per observation
        self.mover_phi = 0.0  # agents.mover_shaping: the potential of obs's state (0 when off)
        self.teacher: Any = None  # agents.teacher (teachers.Teacher): labels each observation once, in order
        self.teacher_action = np.zeros(TEACHER_DIM, np.float32)
        self.teacher_drives = False  # agents.teacher.drive: this episode executes the teacher's actions
        self.takeover = False  # agents.teacher.takeover: this episode executes the teacher's actions on evasion steps
        self.teacher_labelled = False  # teacher_action is a label of obs (agents.teacher.label_every)
        # agents.teacher.evasion_weight: each label comes with the mover-blind plan's (CornerFollower.act_and_blind)
        self.evasion = False
        self.teacher_gap = 0.0  # |teacher_action - the mover-blind label|, largest over the action (0 when off)
        self.observed = 0  # observations of this episode so far (agents.teacher.label_every's clock)
        self.state: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
        self.start = True
        self.episode_id = 0
        self.ep_len = 0
        self.ep_return = 0.0
        self.role_returns = {r: 0.0 for r in roles}
        self.window = WindowAdder(roles, ship_features)
        self.pending_out: ActOutput | None = None  # the act() output for self.obs, computed before the step
        self.n = 0  # steps in the fragment being filled


class Sampler:
    def __init__(self, cfg: Config, worker_id: str, seed: int, maps: list[str] | None = None) -> None:
        self.cfg = cfg
        self.worker_id = worker_id
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self._drive_rng = np.random.default_rng([DRIVE_SALT, seed])
        self._takeover_rng = np.random.default_rng([TAKEOVER_SALT, seed])
        self.policy = build_policy(cfg.agents, cfg.env)
        self.policy.eval()
        self.roles: tuple[str, ...] = tuple(self.policy.roles)
        # One frozen encoder for every role: its features of each frame travel instead of the pixels.
        self.ship_features = cfg.runtime.ship_features and self.policy.shared_features
        self.weights = WeightsInbox(self.policy)  # learners' weights, applied between steps
        # In draw mode each env draws the map of its next episode (seeded per env), rebuilding its world
        # when the map changes (~40 ms, a few % of an episode).
        self.maps = MapPool(cfg, maps)
        self.teachers = Teachers(cfg)
        self.slots = []
        for i in range(cfg.runtime.envs_per_worker):
            slot_seed = seed + 104729 * i
            draw_rng = np.random.default_rng([MAP_DRAW_SALT, slot_seed]) if self.maps.drawing else None
            source = self.maps.draw(draw_rng) if draw_rng else self.maps.names[i % len(self.maps.names)]
            slot = _Slot(MethodEnv(cfg, self.maps.spec(source)), self.roles, source, slot_seed, self.ship_features)
            slot.draw_rng = draw_rng
            self._attach_teacher(slot)
            self.slots.append(slot)
        self.seq = {r: 0 for r in self.roles}
        self.env_errors = 0
        self.timings = {"inference_s": 0.0, "env_s": 0.0, "teacher_s": 0.0, "weights_s": 0.0}
        self.steps_done = 0

    def _apply_weights(self) -> bool:
        if not self.weights.pending:  # the common case, every step: nothing to time
            return False
        t = time.perf_counter()
        applied = self.weights.apply()
        self.timings["weights_s"] += time.perf_counter() - t
        return applied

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
                epsilon=self.weights.epsilon,
                rng=self.rng,
                privileged=[cast(np.ndarray, s.privileged) for s in slots],  # set with every observation
            )
        for slot, out in zip(slots, outs, strict=True):
            slot.pending_out = out
        self.timings["inference_s"] += time.perf_counter() - t

    def _observe(self, slot: _Slot, obs: dict[str, Any], info: dict[str, Any]) -> None:
        slot.obs, slot.info = obs, info
        slot.privileged = privileged_vector(info, self.cfg.env.lidar_range, slot.adapter.spec.max_episode_length)
        shaping = self.cfg.agents.mover_shaping
        slot.mover_phi = info_potential(info, shaping) if shaping.coef > 0 else 0.0
        if slot.teacher is not None:
            t = time.perf_counter()
            # agents.teacher.label_every: the teacher follows every step and labels one in N; every step of an
            # episode that it drives (its actions are the ones executed).
            if slot.teacher_drives or slot.observed % self.cfg.agents.teacher.label_every == 0:
                if slot.evasion:
                    action, blind = slot.teacher.act_and_blind(obs, info)
                    slot.teacher_action = np.asarray(action, np.float32)
                    slot.teacher_gap = float(np.abs(slot.teacher_action - blind).max())
                else:
                    slot.teacher_action = np.asarray(slot.teacher.act(obs, info), np.float32)
                slot.teacher_labelled = True
            else:
                slot.teacher.observe(obs, info)
                slot.teacher_action = np.zeros(TEACHER_DIM, np.float32)
                slot.teacher_labelled = False
                slot.teacher_gap = 0.0
            self.timings["teacher_s"] += time.perf_counter() - t
        slot.observed += 1

    def _attach_teacher(self, slot: _Slot) -> None:
        """The slot's teacher for its env and map (and whether it labels the mover-blind plan too)."""
        slot.teacher = self.teachers.for_env(id(slot), str(slot.map_source), slot.adapter.spec)
        slot.evasion = self.teachers.evasion(slot.teacher)

    def _next_map(self, slot: _Slot) -> None:
        """In draw mode: the map of ``slot``'s next episode; a new one rebuilds its env (and teacher)."""
        if slot.draw_rng is None or slot.resets == 0:  # the first episode plays the map drawn at construction
            return
        source = self.maps.draw(slot.draw_rng)
        if source != slot.map_source:
            slot.adapter.close()
            slot.adapter, slot.map_source = MethodEnv(self.cfg, self.maps.spec(source)), source
            self._attach_teacher(slot)

    def _reset_slot(self, slot: _Slot) -> None:
        self._next_map(slot)
        # A distinct, reproducible seed per episode of this slot.
        seed = slot.seed + 7919 * slot.resets
        slot.resets += 1
        if slot.teacher is not None:
            slot.teacher.reset()
        slot.teacher_drives = self._teacher_drives(slot)
        slot.takeover = slot.evasion and not slot.teacher_drives and self.teachers.takes_over(self._takeover_rng)
        slot.observed = 0
        try:
            self._observe(slot, *slot.adapter.reset(seed))
        except Exception:  # a broken env: rebuild it once; a second failure is a real error
            self.env_errors += 1
            log.exception(
                "env reset failed on map %s (error %d); rebuilding the env", slot.adapter.map_name, self.env_errors
            )
            slot.adapter.close()
            slot.adapter = MethodEnv(self.cfg, self.maps.spec(slot.map_source))
            self._observe(slot, *slot.adapter.reset(seed + 1))
        slot.state = self.policy.initial_state()
        slot.start = True
        slot.ep_len, slot.ep_return = 0, 0.0
        slot.role_returns = {r: 0.0 for r in self.roles}
        slot.pending_out = None

    def _teacher_drives(self, slot: _Slot) -> bool:
        """DAgger's β: whether the slot's next episode executes its teacher's actions (``Teachers.drives``)."""
        if self.cfg.agents.teacher.drive <= 0 or slot.teacher is None:
            return False
        return self.teachers.drives(self._drive_rng, self.weights.versions.get("navigation", 0))

    def _new_window(self, slot: _Slot) -> None:
        zero = self.policy.initial_state()
        slot.window.begin(zero if slot.start or slot.state is None else slot.state)
        slot.n = 0

    def sample(self) -> SampleBatch:
        """Run every env slot until it completes one fragment; return the fragments and finished episodes."""
        T = self.cfg.runtime.fragment_length
        windows: list[list[Fragment]] = []
        episodes: list[EpisodeRecord] = []
        steps = 0
        for slot in self.slots:
            if slot.obs is None:
                self._reset_slot(slot)
            self._new_window(slot)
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
                    bootstrap = {r: float(out.value[r]) for r in self.roles}
                    windows.append(slot.window.emit(self.worker_id, self.seq, bootstrap))
                    steps += T
                    active.remove(slot)
                    continue
                slot.pending_out = None
                self._step_slot(slot, out, episodes)
        self.steps_done += steps
        return SampleBatch(windows, episodes, steps)

    def _step_slot(self, slot: _Slot, out: ActOutput, episodes: list[EpisodeRecord]) -> None:
        """Step one env with the chosen actions and append the step to the slot's buffers."""
        assert slot.obs is not None and slot.info is not None  # a slot steps once it has observed
        t = time.perf_counter()
        actions, logprob, logprob_pi = out.actions, out.logprob, out.logprob_pi
        # agents.teacher.takeover: on an evasion step (a labelled one whose label parts from the mover-blind twin's)
        # the teacher drives this step, as in a driven episode.
        drove = slot.teacher_drives or (
            slot.takeover and slot.teacher_labelled and slot.teacher_gap > self.cfg.agents.teacher.evasion_gap
        )
        if drove:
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
            self._new_window(slot)
            return
        self.timings["env_s"] += time.perf_counter() - t
        done = term or trunc
        shaping = self.cfg.agents.mover_shaping
        trained = rewards  # what the learners get; the episode's CR and returns stay the env's
        if shaping.coef > 0:
            shaped = shaping_term(slot.mover_phi, info_potential(info, shaping), self.cfg.ppo.gamma, shaping)
            trained = {**rewards, "navigation": rewards["navigation"] + shaped}
        slot.window.add(
            {
                ("features" if self.ship_features else "frame"): (
                    out.features if self.ship_features else slot.obs["frame"]
                ),
                "vec": obs_vector(slot.obs),
                "truth": truth_vector(slot.info),
                "privileged": slot.privileged,
                "done": done,
                "terminated": term,
                "start": slot.start,
                "episode_id": slot.episode_id,
                "teacher": slot.teacher_action,
                "teacher_drove": drove,
                "teacher_labelled": slot.teacher_labelled,
                "teacher_gap": slot.teacher_gap,
            },
            {
                r: {
                    "extra": out.extra[r],
                    "action": actions[r],
                    "logprob": logprob[r],
                    "logprob_pi": logprob_pi[r],
                    "value": out.value[r],
                    "reward": trained[r],
                    "policy_version": self.weights.versions[r],
                }
                for r in self.roles
            },
        )
        for r in self.roles:
            slot.role_returns[r] += rewards[r]
        slot.ep_len += 1
        slot.ep_return += rewards["navigation"]
        slot.n += 1
        if done:
            # The teacher's episodes, and those it could take over, are no measure of the student (nor counted).
            if not slot.teacher_drives and not slot.takeover:
                episodes.append(
                    EpisodeRecord(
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
