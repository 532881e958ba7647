"""PPO: GAE, a real learning test on a small task with a known optimum, checkpoints."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from csaot_dist.agents import Policy, build_role_agent, obs_vector
from csaot_dist.config import Config, config_from_dict
from csaot_dist.env.truth import PRIVILEGED_DIM, TRUTH_DIM
from csaot_dist.fragment import TEACHER_DIM, Fragment
from csaot_dist.ppo import PPOLearner, gae

FRAME = (36, 36)


def small_config(**ppo: object) -> Config:
    return config_from_dict(
        {
            "env": {"frame_size": list(FRAME)},
            "agents": {"encoder": {"feature_dim": 16}, "mlp_hidden": 32, "lstm_hidden": 32, "mop": {"hidden": 32}},
            "ppo": {
                "learning_rate": 3e-3,
                "epochs": 4,
                "minibatches": 4,
                "batch_fragments": 8,
                "gamma": 0.5,
                "gae_lambda": 0.9,
                "entropy_coef": 0.0,
                **ppo,
            },
        }
    )


# ------------------------------------------------------------------------------------------- GAE
def test_gae_matches_hand_computation() -> None:
    r = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    v = np.array([0.5, 1.0, 1.5, 2.0], np.float32)
    done = np.array([False, True, False, False])
    g, lam, boot = 0.9, 0.5, 10.0
    adv, ret = gae(r, v, done, boot, g, lam)
    d3 = 4.0 + g * boot - 2.0
    d2 = 3.0 + g * 2.0 - 1.5
    d1 = 2.0 - 1.0  # episode ended after step 1: no value past it
    d0 = 1.0 + g * 1.0 - 0.5
    expected = [d0 + g * lam * d1, d1, d2 + g * lam * d3, d3]
    np.testing.assert_allclose(adv, expected, rtol=1e-6)
    np.testing.assert_allclose(ret, adv + v, rtol=1e-6)


def test_gae_ignores_bootstrap_after_episode_end() -> None:
    adv, _ = gae(np.ones(2, np.float32), np.zeros(2, np.float32), np.array([False, True]), 100.0, 1.0, 1.0)
    np.testing.assert_allclose(adv, [2.0, 1.0])


# -------------------------------------------------------------------------- the learning task
class FollowTask:
    """2-D target following with a known optimum.

    The offset ``o ∈ [-1, 1]²`` from tracker to target is observed (in the acceleration and
    steering entries; the frame is blank). The role's action, mapped to ``u ∈ [-1, 1]²``, moves the
    tracker: ``o' = clip(o − u + w, −1, 1)`` with target jitter ``w ~ U(−0.2, 0.2)²``; reward
    ``−|o'|₁``. Optimal: ``u = o``, mean reward −0.2 per step; a random policy scores about −1.
    Episodes last 12 steps (truncated) and start at a random offset.
    """

    length = 12

    def __init__(self, low: np.ndarray, high: np.ndarray, seed: int):
        self.low, self.high = low, high
        self.rng = np.random.default_rng(seed)
        self.o = np.zeros(2)
        self.t = 0

    def obs(self) -> dict[str, np.ndarray]:
        return {
            "frame": np.zeros((*FRAME, 3), np.uint8),
            "speed": np.zeros(1, np.float32),
            "acceleration": np.array([0.5 * self.o[0]], np.float32),
            "steering": np.array([0.5 * self.o[1]], np.float32),
        }

    def reset(self) -> dict[str, np.ndarray]:
        self.o, self.t = self.rng.uniform(-1, 1, 2), 0
        return self.obs()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool]:
        u = 2.0 * (action.astype(np.float64) - self.low) / (self.high - self.low) - 1.0
        self.o = np.clip(self.o - u + self.rng.uniform(-0.2, 0.2, 2), -1, 1)
        self.t += 1
        return self.obs(), -float(np.abs(self.o).sum()), self.t >= self.length


class Collector:
    """A worker in miniature: acts with a Policy of one role and cuts the stream into Fragments."""

    def __init__(self, policy: Policy, role: str, seed: int, fragment_length: int = 16):
        self.policy, self.role, self.T = policy, role, fragment_length
        agent = policy.agents[role]
        self.task = FollowTask(agent.action_low, agent.action_high, seed)
        self.rng = np.random.default_rng(seed + 1)
        self.obs, self.state, self.start, self.episode, self.seq = self.task.reset(), None, True, 0, 0

    def fragment(self, version: int) -> Fragment:
        cols: dict[str, list] = {
            k: []
            for k in (
                "frame",
                "vec",
                "extra",
                "action",
                "logprob",
                "logprob_pi",
                "value",
                "reward",
                "done",
                "start",
                "episode_id",
            )
        }
        h0 = c0 = None
        for _ in range(self.T):
            if h0 is None:  # the state this first step reads: zeros where it starts an episode
                h0, c0 = (self.policy.initial_state() if self.start else self.state)[self.role]
            out = self.policy.act(self.obs, self.state, self.start, rng=self.rng)
            action = out.actions[self.role]
            next_obs, reward, done = self.task.step(action)
            for k, v in (
                ("frame", self.obs["frame"]),
                ("vec", obs_vector(self.obs)),
                ("extra", out.extra[self.role]),
                ("action", action),
                ("logprob", out.logprob[self.role]),
                ("logprob_pi", out.logprob_pi[self.role]),
                ("value", out.value[self.role]),
                ("reward", reward),
                ("done", done),
                ("start", self.start),
                ("episode_id", self.episode),
            ):
                cols[k].append(v)
            self.state, self.start = out.state, done
            if done:
                next_obs, self.episode = self.task.reset(), self.episode + 1
            self.obs = next_obs
        # The bootstrap value is the value of the next observation under the carried state.
        boot = (
            0.0
            if self.start
            else self.policy.act(self.obs, self.state, False, rng=np.random.default_rng(0)).value[self.role]
        )
        self.seq += 1
        f32 = lambda k: np.asarray(cols[k], np.float32)  # noqa: E731
        return Fragment(
            role=self.role,
            worker_id="test",
            seq=self.seq,
            frame=np.stack(cols["frame"]),
            vec=np.stack(cols["vec"]),
            extra=np.stack(cols["extra"]).astype(np.float32),
            action=np.stack(cols["action"]),
            logprob=f32("logprob"),
            logprob_pi=f32("logprob_pi"),
            value=f32("value"),
            reward=f32("reward"),
            done=np.array(cols["done"]),
            terminated=np.zeros(self.T, bool),
            start=np.array(cols["start"]),
            h0=h0,
            c0=c0,
            bootstrap_value=np.array([boot], np.float32),
            policy_version=np.full(self.T, version, np.int64),
            episode_id=np.asarray(cols["episode_id"], np.int64),
            truth=np.zeros((self.T, TRUTH_DIM), np.float32),
            privileged=np.zeros((self.T, PRIVILEGED_DIM), np.float32),
            teacher=np.zeros((self.T, TEACHER_DIM), np.float32),
            teacher_drove=np.zeros(self.T, np.bool_),
            teacher_labelled=np.zeros(self.T, np.bool_),
            features=np.zeros((self.T, 0), np.float32),
        )


def evaluate(policy: Policy, role: str, episodes: int = 8, seed: int = 123) -> float:
    """Mean reward per step of the deterministic policy."""
    agent = policy.agents[role]
    task = FollowTask(agent.action_low, agent.action_high, seed)
    rewards = []
    for _ in range(episodes):
        obs, state, start, done = task.reset(), None, True, False
        while not done:
            out = policy.act(obs, state, start, deterministic=True)
            obs, r, done = task.step(out.actions[role])
            rewards.append(r)
            state, start = out.state, False
    return float(np.mean(rewards))


def train(cfg: Config, role: str, max_updates: int, threshold: float) -> tuple[float, float]:
    """Train until the deterministic policy beats ``threshold``; (reward before, best reward after)."""
    learner = PPOLearner(role, cfg, seed=0)
    worker = Policy({role: build_role_agent(role, cfg.agents, cfg.env, seed=7)}, cfg.env.lidar_range)
    worker.load_role_weights(role, learner.weights())
    collector = Collector(worker, role, seed=0)
    before = best = evaluate(worker, role)
    for update in range(max_updates):
        frags = [collector.fragment(learner.version) for _ in range(cfg.ppo.batch_fragments)]
        learner.update(frags)
        worker.load_role_weights(role, learner.weights())
        if update % 5 == 4:
            best = max(best, evaluate(worker, role))
            if best > threshold:
                break
    return before, best


THRESHOLD = -0.4  # optimum −0.2; the untrained (deterministic) policy scores about −0.8


@pytest.mark.parametrize(
    "role,overrides",
    [
        ("movement", {}),  # CSAOT first-layer agent: MoP head (softmax top-2 of 4)
        ("navigation", {"method": "single"}),  # SingleAgent: plain MLP head
    ],
)
def test_ppo_learns_target_following(role: str, overrides: dict) -> None:
    cfg = small_config()
    cfg.agents = cfg.agents.model_copy(update=overrides)
    before, after = train(cfg, role, max_updates=30, threshold=THRESHOLD)
    assert before < -0.6, before
    assert after > THRESHOLD, (before, after)


# ------------------------------------------------------------------------- metrics and state
def _fragments(cfg: Config, role: str, n: int, version: int = 0, seed: int = 0) -> list[Fragment]:
    policy = Policy({role: build_role_agent(role, cfg.agents, cfg.env)}, cfg.env.lidar_range)
    collector = Collector(policy, role, seed=seed)
    return [collector.fragment(version) for _ in range(n)]


def replay(agent, f: Fragment, **kw):
    """``agent`` replaying one fragment as a batch of one, from the fragment's stored LSTM state."""
    return agent.evaluate(
        *(torch.from_numpy(x)[None] for x in (f.frame, f.vec, f.extra, f.action, f.start)),
        torch.from_numpy(f.h0)[None],
        torch.from_numpy(f.c0)[None],
        **kw,
    )


def test_update_reports_metrics_and_decays_epsilon() -> None:
    cfg = small_config(epsilon_greedy=0.99, epsilon_decay=0.9, epsilon_min=0.5)
    cfg.agents = cfg.agents.model_copy(update={"mop": cfg.agents.mop.model_copy(update={"gate": "noisy"})})
    learner = PPOLearner("movement", cfg, seed=0)
    frags = _fragments(cfg, "movement", 3)
    frags[1] = Fragment(
        **{
            **frags[1].__dict__,
            **{
                k: v[:7]
                for k, v in frags[1].__dict__.items()
                if isinstance(v, np.ndarray) and k not in ("h0", "c0", "bootstrap_value")
            },
        }
    )
    m = learner.update(frags)  # fragments of unequal length are padded and masked
    for key in (
        "policy_loss",
        "value_loss",
        "entropy",
        "approx_kl",
        "clip_fraction",
        "explained_variance",
        "grad_norm",
        "load_balance_loss",
        "mean_policy_lag",
        "epsilon",
    ):
        assert key in m and np.isfinite(m[key]), key
    shares = [m[f"expert_utilisation/{i}"] for i in range(4)]
    assert abs(sum(shares) - 1.0) < 1e-6
    assert learner.version == 1 and m["epsilon"] == pytest.approx(0.891) and m["mean_policy_lag"] == 0.0
    for _ in range(9):
        m = learner.update(_fragments(cfg, "movement", 1, version=learner.version - 2))
    assert learner.epsilon == 0.5 and m["mean_policy_lag"] == 2.0


def test_update_rejects_fragments_of_another_role_or_shape() -> None:
    cfg = small_config()
    learner = PPOLearner("movement", cfg)
    with pytest.raises(ValueError, match="role"):
        PPOLearner("navigation", cfg).update(_fragments(cfg, "movement", 1))
    with pytest.raises(KeyError, match="no learner"):
        PPOLearner("detection", config_from_dict({"agents": {"method": "single"}}))
    with pytest.raises(ValueError, match="at least one"):
        learner.update([])


def test_state_dict_round_trip_continues_identically(tmp_path: Path) -> None:
    cfg = small_config(epsilon_greedy=0.5)
    a = PPOLearner("movement", cfg, seed=1)
    a.update(_fragments(cfg, "movement", 2, seed=1))
    path = tmp_path / "ckpt" / "movement.pt"
    a.save(path)
    assert os.listdir(path.parent) == ["movement.pt"]  # no temp file left behind
    b = PPOLearner.load(path, cfg)
    assert (b.version, b.epsilon) == (a.version, a.epsilon) == (1, 0.45)
    opt_a, opt_b = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
    assert opt_a.keys() == opt_b.keys()
    for k in opt_a:
        torch.testing.assert_close(opt_a[k]["exp_avg"], opt_b[k]["exp_avg"], rtol=0, atol=0)
    frags = _fragments(cfg, "movement", 2, seed=2)
    ma, mb = a.update(frags), b.update(frags)  # same RNG states, so the same minibatch order
    assert ma == mb
    for k, v in a.weights().items():
        torch.testing.assert_close(v, b.weights()[k], rtol=0, atol=0)


def test_save_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = small_config()
    learner = PPOLearner("movement", cfg)
    path = tmp_path / "movement.pt"
    learner.save(path)
    before = path.read_bytes()
    learner.version = 7

    def broken_save(obj: object, f: object) -> None:
        f.write(b"partial")  # type: ignore[attr-defined]
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        learner.save(path)
    assert path.read_bytes() == before and os.listdir(tmp_path) == ["movement.pt"]
    monkeypatch.undo()
    assert PPOLearner.load(path, cfg).version == 0


def test_device_auto_resolves() -> None:
    learner = PPOLearner("movement", small_config(device="auto"))
    assert learner.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
