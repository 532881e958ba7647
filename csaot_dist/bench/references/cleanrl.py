"""Reference trainer: CleanRL-style PPO in one file and one learner process.

    python -m csaot_dist.bench.references.cleanrl --seconds 30           (standalone: prints each iteration)

What it runs, top to bottom (after CleanRL's ``ppo_continuous_action.py`` / ``ppo_atari.py``):
``num_envs`` env processes (``gymnasium.vector.AsyncVectorEnv``, spawn, same-step autoreset) of
``TrackingEnv`` seen through ``common.FrameOnly`` (the camera frame alone, float in [0, 1]); one
Nature-CNN actor-critic (conv 32-8/4, 64-4/2, 64-3/1, dense 512, shared by a Gaussian policy head
with a state-independent log-std and a value head); each iteration collects ``num_steps`` steps per
env with the current weights, computes GAE, and runs ``update_epochs`` passes of clipped PPO over
``num_minibatches`` shuffled minibatches, all in this process with one torch thread. Sampling and
learning alternate: the envs wait while the learner updates.

How it differs from our system (CSAOT / SingleAgent in ``csaot bench train``): one process does both
inference and learning (no Ray, no zenoh, no MLflow, no weight publishing, no policy lag); the
policy sees the frame only (not speed, acceleration, steering), has no LSTM and no Mixture of
Policies; one agent on the global reward. The hyperparameters match configs/smoke.yaml where they
exist (an update per 128 env steps in total, 2 minibatches, 2 epochs, lr 3e-4, γ 0.99, λ 0.95,
clip 0.2, entropy 0.01, value 0.5, grad-norm 0.5). Episodes that end (terminated or truncated) are
not bootstrapped, as in our ``ppo/gae.py``.

Throughput is the slope of env steps over wall time after the first ``warmup`` seconds (counted from
the first env step, so process start-up does not count), as in ``csaot bench train``.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import cast

import numpy as np


@dataclass
class Args:
    map: str = "SingleTurn"
    """map name or map-spec path"""
    frame: tuple[int, int] = (64, 64)
    """camera frame (H, W)"""
    num_envs: int = 1
    """env processes stepped in parallel"""
    batch_size: int = 128
    """env steps per update, all envs together (our smoke config: 4 fragments × 32 steps)"""
    num_minibatches: int = 2
    """minibatches per epoch"""
    update_epochs: int = 2
    """passes over each batch"""
    learning_rate: float = 3e-4
    """Adam learning rate (not annealed: the run is time-bounded)"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE λ"""
    clip_coef: float = 0.2
    """PPO ratio clip ε"""
    ent_coef: float = 0.01
    """entropy bonus"""
    vf_coef: float = 0.5
    """value-loss weight"""
    max_grad_norm: float = 0.5
    """gradient-norm clip"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    seed: int = 0
    """seed of torch, numpy, and the envs' resets"""
    seconds: float = 30.0
    """measured seconds (after warm-up)"""
    warmup: float = 10.0
    """seconds of sampling left out of the rate"""
    verbose: bool = False
    """print one line per iteration"""

    @property
    def num_steps(self) -> int:
        """steps per env per iteration"""
        return max(1, self.batch_size // self.num_envs)


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    next_value: np.ndarray,
    next_done: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """CleanRL's GAE over a rollout, arrays [T, N] (or [T]); returns (advantages, returns).

    CleanRL's convention: ``dones[t]`` is 1 when observation ``t`` is the first of a new episode (the
    step before it ended the previous one); ``next_done`` is that flag for the observation after the
    rollout, ``next_value`` its value. So step t is bootstrapped from t+1 unless ``dones[t+1]``.
    """
    T = len(rewards)
    adv = np.zeros_like(np.asarray(rewards, dtype=np.float32))
    last = np.zeros_like(adv[0])
    for t in reversed(range(T)):
        if t == T - 1:
            nonterminal = 1.0 - np.asarray(next_done, np.float32)
            next_values = np.asarray(next_value, np.float32)
        else:
            nonterminal = 1.0 - np.asarray(dones[t + 1], np.float32)
            next_values = np.asarray(values[t + 1], np.float32)
        delta = rewards[t] + gamma * next_values * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + np.asarray(values, np.float32)


def _agent(frame: tuple[int, int], act_dim: int):
    import torch
    from torch import nn

    def layer_init(layer, std=2**0.5, bias=0.0):
        nn.init.orthogonal_(layer.weight, std)
        nn.init.constant_(layer.bias, bias)
        return layer

    class Agent(nn.Module):
        def __init__(self):
            super().__init__()
            conv = nn.Sequential(
                layer_init(nn.Conv2d(3, 32, 8, stride=4)),
                nn.ReLU(),
                layer_init(nn.Conv2d(32, 64, 4, stride=2)),
                nn.ReLU(),
                layer_init(nn.Conv2d(64, 64, 3, stride=1)),
                nn.ReLU(),
                nn.Flatten(),
            )
            with torch.no_grad():
                flat = conv(torch.zeros(1, 3, *frame)).shape[1]
            self.network = nn.Sequential(conv, layer_init(nn.Linear(flat, 512)), nn.ReLU())
            self.actor_mean = layer_init(nn.Linear(512, act_dim), std=0.01)
            self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))
            self.critic = layer_init(nn.Linear(512, 1), std=1.0)

        def hidden(self, x):  # x: float [B, H, W, 3] in [0, 1]
            return self.network(x.permute(0, 3, 1, 2))

        def get_value(self, x):
            return self.critic(self.hidden(x))

        def get_action_and_value(self, x, action=None):
            h = self.hidden(x)
            mean = self.actor_mean(h)
            probs = torch.distributions.Normal(mean, self.actor_logstd.expand_as(mean).exp())
            if action is None:
                action = probs.sample()
            return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(h)

    return Agent()


def train(args: Args) -> dict[str, float]:
    """Run PPO for ``args.warmup + args.seconds`` seconds of sampling; returns steps_per_s and more."""
    import gymnasium as gym
    import torch
    from torch import nn, optim

    from csaot_dist.bench.references.common import make_env

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    frame = cast(tuple[int, int], tuple(args.frame))
    envs = gym.vector.AsyncVectorEnv(
        [functools.partial(make_env, args.map, frame) for _ in range(args.num_envs)],
        context="spawn",
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    try:
        # FrameOnly's spaces: Boxes (the frame as float, the navigation action)
        obs_space = cast(gym.spaces.Box, envs.single_observation_space)
        action_space = cast(gym.spaces.Box, envs.single_action_space)
        low = torch.as_tensor(action_space.low)
        high = torch.as_tensor(action_space.high)
        agent = _agent(frame, action_space.shape[0])
        optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
        T, N = args.num_steps, args.num_envs
        obs = torch.zeros((T, N, *obs_space.shape))
        actions = torch.zeros((T, N, *action_space.shape))
        logprobs, rewards, dones, values = (torch.zeros((T, N)) for _ in range(4))

        next_obs = torch.as_tensor(envs.reset(seed=[args.seed + i for i in range(N)])[0])
        next_done = torch.zeros(N)
        ep_return = np.zeros(N)
        t0: float | None = None  # time of the first env step
        marks: list[tuple[float, int]] = []  # (time, env steps so far), after every vector step
        steps, iteration, finished = 0, 0, []
        deadline = math.inf
        while time.perf_counter() < deadline:
            iteration += 1
            it_returns: list[float] = []
            for step in range(T):
                obs[step], dones[step] = next_obs, next_done
                with torch.no_grad():
                    action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step], actions[step], logprobs[step] = value.flatten(), action, logprob
                o, r, term, trunc, _ = cast(
                    tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict],
                    envs.step(torch.clamp(action, low, high).numpy()),
                )
                done = np.logical_or(term, trunc)
                rewards[step] = torch.as_tensor(r, dtype=torch.float32)
                next_obs, next_done = torch.as_tensor(o), torch.as_tensor(done, dtype=torch.float32)
                ep_return += r
                for j in np.flatnonzero(done):
                    it_returns.append(float(ep_return[j]))
                    ep_return[j] = 0.0
                steps += N
                now = time.perf_counter()
                if t0 is None:
                    t0, deadline = now, now + args.warmup + args.seconds
                marks.append((now, steps))
                if now >= deadline:
                    break
            else:  # a full rollout: update
                with torch.no_grad():
                    next_value = agent.get_value(next_obs).reshape(1, -1)
                adv, ret = gae(
                    rewards.numpy(),
                    values.numpy(),
                    dones.numpy(),
                    next_value.numpy()[0],
                    next_done.numpy(),
                    args.gamma,
                    args.gae_lambda,
                )
                b_obs = obs.reshape((-1, *obs_space.shape))
                b_actions = actions.reshape((-1, *action_space.shape))
                b_logprobs = logprobs.reshape(-1)
                b_adv, b_ret = torch.as_tensor(adv).reshape(-1), torch.as_tensor(ret).reshape(-1)
                batch = T * N
                mb = max(1, batch // args.num_minibatches)
                for _ in range(args.update_epochs):
                    idx = rng.permutation(batch)
                    for start in range(0, batch, mb):
                        i = torch.as_tensor(idx[start : start + mb])
                        _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[i], b_actions[i])
                        ratio = (newlogprob - b_logprobs[i]).exp()
                        a = b_adv[i]
                        if args.norm_adv and len(i) > 1:
                            a = (a - a.mean()) / (a.std() + 1e-8)
                        pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                        v_loss = 0.5 * ((newvalue.view(-1) - b_ret[i]) ** 2).mean()
                        loss = pg_loss - args.ent_coef * entropy.mean() + args.vf_coef * v_loss
                        optimizer.zero_grad()
                        loss.backward()
                        nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                        optimizer.step()
            finished += it_returns
            if args.verbose:
                el = time.perf_counter() - (t0 or time.perf_counter())
                mean = f"{np.mean(it_returns):8.2f}" if it_returns else "       -"
                print(
                    f"iter {iteration:4d}  steps {steps:7d}  {steps / max(el, 1e-9):7.1f} steps/s  "
                    f"episodes {len(it_returns):3d}  mean return {mean}",
                    flush=True,
                )
    finally:
        envs.close()
        torch.set_num_threads(threads)
    steady = [m for m in marks if m[0] - marks[0][0] >= args.warmup]
    if len(steady) < 2 or steady[-1][0] <= steady[0][0]:
        raise RuntimeError("cleanrl: too few samples for a steady rate; raise --seconds")
    rate = (steady[-1][1] - steady[0][1]) / (steady[-1][0] - steady[0][0])
    out = {"steps_per_s": rate, "iterations": float(iteration), "episodes": float(len(finished))}
    if finished:
        out["episode_return_mean"] = float(np.mean(finished[-20:]))
    return out


def cleanrl_ppo(
    n: int, map_name: str, frame: tuple[int, int], seconds: float, warmup: float, verbose: bool = False
) -> dict[str, float]:
    """The bench row: ``n`` env processes, one learner process; {"steps_per_s": ..., ...}."""
    return train(
        Args(
            map=map_name,
            frame=cast(tuple[int, int], tuple(frame)),
            num_envs=n,
            seconds=seconds,
            warmup=warmup,
            verbose=verbose,
        )
    )


def main(argv: list[str] | None = None) -> None:
    from csaot_dist.bench.references.common import standalone_args

    a = standalone_args(__doc__, "env processes", argv=argv)
    res = cleanrl_ppo(a.n, a.map, tuple(a.frame), a.seconds, a.warmup, verbose=True)
    print(
        f"\nCleanRL-style PPO, {a.n} env process(es): {res['steps_per_s']:.1f} env steps/s "
        f"over {a.seconds:.0f} s after {a.warmup:.0f} s warm-up; {int(res['episodes'])} episodes, "
        f"mean return of the last 20: {res.get('episode_return_mean', float('nan')):.2f}"
    )


if __name__ == "__main__":
    main()
