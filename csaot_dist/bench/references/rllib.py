"""Reference trainer: Ray RLlib PPO on the new API stack, on the same env and machine.

    python -m csaot_dist.bench.references.rllib --workers 2 --seconds 30     (standalone; needs pip install -e ".[bench]")

What it runs (RLlib 2.61): ``PPOConfig().api_stack(enable_rl_module_and_learner=True,
enable_env_runner_and_connector_v2=True)`` (RLModule / Learner / EnvRunner / ConnectorV2, the default
in 2.61, set explicitly here) with ``n`` remote ``SingleAgentEnvRunner`` actors (``num_env_runners=n``,
one env each, 1 CPU each or less when n exceeds the cores), one local torch Learner in the driver
process (``num_learners=0``, CPU), on ``TrackingEnv`` seen through ``common.FrameOnly`` (the
camera frame alone, float in [0, 1]). The RLModule is RLlib's default PPO catalog for a 3-D Box: a
CNN encoder (conv 16-8/4, 32-4/2, 64-4/2, "same" padding: 64x64 → 4x4x64, flattened) shared by the
policy (diagonal Gaussian) and value heads, one dense 256 layer in each head. Each training
iteration samples ``train_batch_size`` = 128 env steps from the runners in fragments of 32
(``rollout_fragment_length=32``), then runs 2 epochs of minibatches of 64 (our smoke config's update:
4 fragments × 32 steps, 2 minibatches, 2 epochs; lr 3e-4, γ 0.99, λ 0.95, clip 0.2, entropy 0.01,
value 0.5 without value clipping, grad-norm 0.5), then broadcasts the weights to the runners.

How it differs from our system (CSAOT / SingleAgent in ``csaot bench train``): sampling and learning are
synchronous (the runners wait while the learner updates; ours overlap, with bounded policy lag);
weights and episodes move through Ray's object store, not zenoh; no MLflow; the policy sees the
frame only (not speed, acceleration, steering), has no LSTM and no Mixture of Policies; one agent on
the global reward. RLlib's default action connector unsquashes the Gaussian's actions from [-1, 1]
to the env's bounds; the env clips what is left out of range.

Throughput is the slope of ``result["env_runners"]["num_env_steps_sampled_lifetime"]`` (RLlib's
``ENV_RUNNER_RESULTS`` / ``NUM_ENV_STEPS_SAMPLED_LIFETIME``) over wall time, sampled after every
``algo.train()``, leaving out the first ``warmup`` seconds after the first iteration (Ray start-up,
actor creation and the first iteration do not count).
"""

from __future__ import annotations

import math
import os
import sys
import time

ENV_NAME = "csaot-frame-only"
# Sized for 64x64 frames (RLlib's own 64x64 default has four stride-2 layers and 128 channels).
CONV_FILTERS = [[16, [8, 8], 4], [32, [4, 4], 2], [64, [4, 4], 2]]
FRAGMENT = 32
TRAIN_BATCH = 128
MINIBATCH = 64
EPOCHS = 2


def available() -> str | None:
    """None when RLlib can be imported, else why not (one line)."""
    try:
        import ray.rllib  # noqa: F401
        from ray.rllib.algorithms.ppo import PPOConfig  # noqa: F401
    except Exception as e:  # noqa: BLE001 -- ImportError, or a missing RLlib dependency (dm-tree, lz4, ...)
        return f"{type(e).__name__}: {e}"
    return None


MULTI_ENV_NAME = "csaot-roles-frame-only"


def build_config(n: int, map_name: str, frame: tuple[int, int], cpus: int, multi_agent: bool = False):
    """``multi_agent``: the four CSAOT roles as four policies (one default PPO RLModule each, agent id =
    module id) on the PettingZoo face (``common.rllib_multi_agent_env_creator``): CSAOT's work at
    RLlib's hands. Every env step then trains four modules on the same epochs x minibatches."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    config = (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        .framework("torch")
        .environment(
            env=MULTI_ENV_NAME if multi_agent else ENV_NAME, env_config={"map": map_name, "frame": list(frame)}
        )
        .env_runners(
            num_env_runners=n,
            num_envs_per_env_runner=1,
            # RLlib annotates this int, but Ray takes a fractional CPU share, which more runners than cores need
            num_cpus_per_env_runner=1 if n <= cpus else cpus / n,  # type: ignore[arg-type]
            rollout_fragment_length=FRAGMENT,
        )
        .learners(num_learners=0, num_gpus_per_learner=0)
        .training(
            train_batch_size_per_learner=TRAIN_BATCH,
            minibatch_size=MINIBATCH,
            num_epochs=EPOCHS,
            lr=3e-4,
            gamma=0.99,
            lambda_=0.95,
            clip_param=0.2,
            entropy_coeff=0.01,
            vf_loss_coeff=0.5,
            vf_clip_param=1e9,
            grad_clip=0.5,
        )
        .rl_module(
            # RLlib annotates a list of tuples; its own catalog reads lists alike (and documents them as lists)
            model_config=DefaultModelConfig(
                conv_filters=CONV_FILTERS,  # type: ignore[arg-type]
                head_fcnet_hiddens=[256],
                vf_share_layers=True,
            )
        )
        .debugging(seed=0, log_level="ERROR")
    )
    if multi_agent:
        from csaot_dist.env.spaces import ROLES

        config = config.multi_agent(policies=set(ROLES), policy_mapping_fn=lambda agent_id, episode, **kw: agent_id)
    return config


def rllib_ppo(
    n: int,
    map_name: str,
    frame: tuple[int, int],
    seconds: float,
    warmup: float,
    init_ray: bool = True,
    verbose: bool = False,
    multi_agent: bool = False,
    min_steady: int = 2,
) -> dict[str, float]:
    """Train for ``warmup + seconds`` after the first iteration, and on until ``min_steady`` iterations
    have ended after the warm-up (a loaded machine gets a longer run, not too few iterations);
    {"steps_per_s": ..., ...} (env steps: one per step of the world, however many agents act in it).

    ``init_ray``: start (and afterwards shut down) a fresh local Ray instance with all the cores;
    False uses the caller's (e.g. the tests' session fixture) and leaves it running.
    """
    import ray
    import torch
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, EPISODE_RETURN_MEAN, NUM_ENV_STEPS_SAMPLED_LIFETIME
    from ray.tune.registry import register_env

    from csaot_dist.bench.references import common

    cpus = os.cpu_count() or 1
    if init_ray:
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the local learner runs in this process
    algo = None
    try:
        register_env(ENV_NAME, common.rllib_env_creator)
        register_env(MULTI_ENV_NAME, common.rllib_multi_agent_env_creator)
        cpus = int(ray.cluster_resources().get("CPU", cpus))
        algo = build_config(n, map_name, frame, cpus, multi_agent).build_algo()
        marks: list[tuple[float, int]] = []
        returns: list[float] = []
        deadline = math.inf

        def steady() -> list[tuple[float, int]]:  # the iterations that ended after the warm-up
            return [m for m in marks if m[0] - marks[0][0] >= warmup]

        while time.perf_counter() < deadline or len(steady()) < min_steady:
            res = algo.train()
            now = time.perf_counter()
            env = res[ENV_RUNNER_RESULTS]
            marks.append((now, int(env[NUM_ENV_STEPS_SAMPLED_LIFETIME])))
            if EPISODE_RETURN_MEAN in env and env[EPISODE_RETURN_MEAN] == env[EPISODE_RETURN_MEAN]:
                returns.append(float(env[EPISODE_RETURN_MEAN]))
            if len(marks) == 1:
                deadline = now + warmup + seconds
            if verbose:
                print(
                    f"iter {len(marks):4d}  steps {marks[-1][1]:7d}  "
                    f"return {returns[-1] if returns else float('nan'):8.2f}",
                    flush=True,
                )
    finally:
        if algo is not None:
            algo.stop()
        torch.set_num_threads(threads)
        if init_ray:
            ray.shutdown()
    done = steady()
    if len(done) < 2 or done[-1][0] <= done[0][0]:
        raise RuntimeError("rllib: too few iterations for a steady rate; raise --seconds")
    rate = (done[-1][1] - done[0][1]) / (done[-1][0] - done[0][0])
    out = {"steps_per_s": rate, "iterations": float(len(marks))}
    if returns:
        out["episode_return_mean"] = returns[-1]
    return out


def main(argv: list[str] | None = None) -> None:
    from csaot_dist.bench.references.common import standalone_args

    a = standalone_args(__doc__, "env runners (one env each)", multi_agent=True, argv=argv)
    why = available()
    if why:
        sys.exit(f'RLlib is not importable ({why}); pip install -e ".[bench]"')
    res = rllib_ppo(a.n, a.map, tuple(a.frame), a.seconds, a.warmup, verbose=True, multi_agent=a.multi_agent)
    print(
        f"\nRLlib PPO{' (4 policies, one per role)' if a.multi_agent else ''}, {a.n} env runner(s): {res['steps_per_s']:.1f} env steps/s over {a.seconds:.0f} s "
        f"after {a.warmup:.0f} s warm-up; episode return mean {res.get('episode_return_mean', float('nan')):.2f}"
    )


if __name__ == "__main__":
    main()
