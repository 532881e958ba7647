"""Role agents and the worker Policy: shapes, bounds, memory resets, exact replay, ε-greedy, weights."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from csaot_dist.agents import Policy, build_policy, extra_dim, navigation_extra, obs_vector
from csaot_dist.agents.distributions import BoxBeta, behaviour_log_prob, sample_behaviour
from csaot_dist.agents.resnet import ResNet50
from csaot_dist.agents.role_agent import box_visible
from csaot_dist.config import AgentsConfig, EnvConfig, config_from_dict
from csaot_dist.env.spaces import ROLES, action_space, observation_space
from csaot_dist.ppo import PPOLearner


def small(method: str = "csaot", **agents: object) -> tuple[AgentsConfig, EnvConfig]:
    cfg = config_from_dict(
        {
            "env": {"frame_size": [40, 48]},
            "agents": {
                "method": method,
                "encoder": {"feature_dim": 32},
                "mlp_hidden": 32,
                "lstm_hidden": 24,
                "mop": {"hidden": 16},
                **agents,
            },
        }
    )
    return cfg.agents, cfg.env


def observations(env: EnvConfig, n: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    space = observation_space(tuple(env.frame_size), env.max_speed)
    space.seed(seed)
    return [space.sample() for _ in range(n)]


# ---------------------------------------------------------------------------- shapes and bounds
@pytest.mark.parametrize("method", ["csaot", "single"])
def test_act_shapes_and_bounds_on_default_sized_observations(method: str) -> None:
    cfg = config_from_dict({"agents": {"method": method}})
    policy = build_policy(cfg.agents, cfg.env)
    assert policy.roles == (ROLES if method == "csaot" else ("navigation",))
    state = policy.initial_state()
    for i, obs in enumerate(observations(cfg.env, 3)):
        prev_state = state
        out = policy.act(obs, state, start=i == 0, epsilon={r: 0.5 for r in policy.roles})
        for role in policy.roles:
            space = action_space(role, cfg.env.lidar_range)
            a = out.actions[role]
            assert a.dtype == np.float32 and a.shape == space.shape and space.contains(a), (role, a)
            assert np.isfinite(out.logprob[role]) and np.isfinite(out.value[role])
            assert out.extra[role].shape == (extra_dim(role, method),) and out.extra[role].dtype == np.float32
            h, c = out.state[role]
            assert h.shape == c.shape == (cfg.agents.lstm_hidden,) and h.dtype == np.float32
        state = out.state
    if method == "csaot":
        # Navigation reads this step's first-layer ESTIMATES (their means), not their sampled
        # actions: those carry the first layer's exploration noise.
        det = policy.act(obs, prev_state, start=False, deterministic=True)
        means = {r: det.actions[r] for r in ("detection", "movement", "obstacle")}
        expected = navigation_extra(means, box_visible(means["detection"]), cfg.env.lidar_range)
        np.testing.assert_allclose(out.extra["navigation"], expected, atol=1e-6)
        sampled = navigation_extra({r: out.actions[r] for r in means}, 1.0, cfg.env.lidar_range)
        assert np.abs(sampled[:7] - expected[:7]).max() > 1e-3


def test_extra_dim() -> None:
    assert [extra_dim(r, "csaot") for r in ROLES] == [0, 0, 0, 8]
    assert [extra_dim(r, "csaot-gt") for r in ROLES] == [0, 0, 0, 8]
    assert extra_dim("navigation", "single") == 0
    with pytest.raises(KeyError, match="not part of method"):
        extra_dim("detection", "single")


def test_deterministic_act_returns_the_mean_and_is_repeatable() -> None:
    agents, env = small()
    policy = build_policy(agents, env)
    obs = observations(env, 1)[0]
    a = policy.act(obs, None, True, deterministic=True, epsilon={r: 0.9 for r in ROLES})
    b = policy.act(obs, None, True, deterministic=True)
    for role in ROLES:
        np.testing.assert_array_equal(a.actions[role], b.actions[role])
        assert a.logprob[role] == b.logprob[role]


def test_action_point_mode_acts_with_each_betas_mode_and_passes_on_the_mean() -> None:
    """agents.action_point=mode: a PPO role's deterministic action is low + (high − low)·(α−1)/(α+β−2) of its
    Beta, the estimates navigation reads stay the first layer's means, and sampling is unchanged."""
    agents, env = small()
    mean_policy = build_policy(agents, env, seed=1)
    mode_policy = build_policy(agents.model_copy(update={"action_point": "mode"}), env, seed=1)
    assert mode_policy.action_point == "mode" and mean_policy.action_point == "mean"
    obs = observations(env, 1)[0]
    a = mean_policy.act(obs, None, True, deterministic=True)
    b = mode_policy.act(obs, None, True, deterministic=True)
    np.testing.assert_array_equal(a.extra["navigation"], b.extra["navigation"])  # the first layer's means
    det = mode_policy.agents["detection"]
    with torch.no_grad():
        step = det.step(
            torch.from_numpy(obs["frame"])[None],
            torch.from_numpy(obs_vector(obs))[None],
            torch.zeros(1, 0),
            (torch.zeros(1, det.state_dim), torch.zeros(1, det.state_dim)),
            True,
        )
    alpha, beta = step.alpha[0].numpy().astype(np.float64), step.beta[0].numpy().astype(np.float64)
    low, high = det.action_low, det.action_high
    np.testing.assert_allclose(b.actions["detection"], low + (high - low) * (alpha - 1) / (alpha + beta - 2), atol=1e-5)
    np.testing.assert_allclose(a.actions["detection"], low + (high - low) * alpha / (alpha + beta), atol=1e-5)
    for role in ROLES:  # the mode lies beyond the mean, away from the box's centre
        centre = (mean_policy.agents[role].action_low + mean_policy.agents[role].action_high) / 2
        assert np.all(np.abs(b.actions[role] - centre) >= np.abs(a.actions[role] - centre) - 1e-6), role
        assert not np.allclose(a.actions[role], b.actions[role]), role
    x = mean_policy.act(obs, None, True, rng=np.random.default_rng(3))
    y = mode_policy.act(obs, None, True, rng=np.random.default_rng(3))
    for role in ROLES:
        np.testing.assert_array_equal(x.actions[role], y.actions[role])


def test_seeded_sampling_is_reproducible() -> None:
    agents, env = small()
    obs = observations(env, 4)
    runs = []
    for _ in range(2):
        policy, rng, state = build_policy(agents, env, seed=3), np.random.default_rng(9), None
        acts = []
        for i, o in enumerate(obs):
            out = policy.act(o, state, i == 0, epsilon={"detection": 0.5}, rng=rng)
            acts.append(np.concatenate([out.actions[r] for r in ROLES]))
            state = out.state
        runs.append(np.stack(acts))
    np.testing.assert_array_equal(runs[0], runs[1])


# ---------------------------------------------------------------------------------- LSTM memory
def test_start_resets_the_lstm_state() -> None:
    agents, env = small()
    policy = build_policy(agents, env)
    obs = observations(env, 5)
    state = policy.initial_state()
    for o in obs[:4]:
        state = policy.act(o, state, False, deterministic=True).state
    assert all(np.abs(state[r][0]).sum() > 0 for r in ROLES)
    carried = policy.act(obs[4], state, False, deterministic=True)
    reset = policy.act(obs[4], state, True, deterministic=True)
    fresh = policy.act(obs[4], policy.initial_state(), False, deterministic=True)
    for role in ROLES:
        np.testing.assert_array_equal(reset.actions[role], fresh.actions[role])
        assert not np.array_equal(carried.state[role][0], fresh.state[role][0])


def test_without_lstm_the_state_stays_zero() -> None:
    agents, env = small(use_lstm=False)
    policy = build_policy(agents, env)
    state = policy.initial_state()
    for i, o in enumerate(observations(env, 3)):
        state = policy.act(o, state, i == 0).state
    assert all(not np.any(state[r][0]) and not np.any(state[r][1]) for r in ROLES)


@pytest.mark.parametrize("gate", ["softmax", "noisy"])
def test_recurrent_replay_reproduces_rollout_logprobs_and_values(gate: str) -> None:
    """A fragment that starts mid-episode and holds two episode boundaries replays exactly."""
    agents, env = small(mop={"hidden": 16, "gate": gate})
    policy = build_policy(agents, env, seed=1)
    obs = observations(env, 23, seed=4)
    starts = [i in (0, 9, 17) for i in range(23)]
    rng, state, outs = np.random.default_rng(0), None, []
    for o, s in zip(obs, starts):
        out = policy.act(o, state, s, rng=rng)
        outs.append(out)
        state = out.state
    first = 5  # the fragment covers steps 5..22: h0 is a mid-episode state, resets at 9 and 17
    steps = outs[first:]
    for role in ROLES:
        agent = policy.agents[role]
        h0, c0 = outs[first - 1].state[role]  # the state step ``first`` read (it starts no episode)
        assert np.abs(h0).sum() > 0
        t = lambda a, dtype=torch.float32: torch.as_tensor(np.stack(a), dtype=dtype).unsqueeze(0)  # noqa: E731
        with torch.no_grad():
            ev = agent.evaluate(
                t([o["frame"] for o in obs[first:]], torch.uint8),
                t([obs_vector(o) for o in obs[first:]]),
                t([s.extra[role] for s in steps]),
                t([s.actions[role] for s in steps]),
                t(starts[first:], torch.bool),
                torch.from_numpy(h0)[None],
                torch.from_numpy(c0)[None],
            )
        np.testing.assert_allclose(ev.logprob[0].numpy(), [s.logprob[role] for s in steps], atol=1e-5, rtol=0)
        np.testing.assert_allclose(ev.value[0].numpy(), [s.value[role] for s in steps], atol=1e-5, rtol=0)


def test_segment_replay_equals_stepping_the_cell_in_values_and_gradients() -> None:
    """The re-laid single-call LSTM replay (``_replay``) is the step-by-step recurrence, rows starting
    episodes at different times included: in float64 outputs and the cell's weight gradients agree to
    1e-9 (the identity itself); in float32 outputs to 1e-5 absolute and gradients to 1e-5 relative
    (a gradient sums 128 steps of magnitude ~50, so float32 summation order alone moves it by ~1e-5)."""
    from csaot_dist.agents.role_agent import RoleAgent

    agents, env = small()
    B, T = 4, 32
    gen = torch.Generator().manual_seed(3)
    x32 = torch.randn(B, T, agents.mlp_hidden, generator=gen)
    start = torch.rand(B, T, generator=gen) < 0.12
    start[0, 0], start[2, 31], start[3] = True, True, False  # a start at 0, one at the end, a row with none
    h032, c032 = torch.randn(B, agents.lstm_hidden, generator=gen), torch.randn(B, agents.lstm_hidden, generator=gen)

    for dtype, atol, grad_tol in (
        (torch.float64, 1e-9, {"atol": 1e-9, "rtol": 0}),
        (torch.float32, 1e-5, {"atol": 1e-5, "rtol": 1e-5}),
    ):
        torch.manual_seed(0)
        agent = RoleAgent("navigation", agents, env).to(dtype)
        x, h0, c0 = x32.to(dtype), h032.to(dtype), c032.to(dtype)

        def loss_and_grads(fn):
            agent.zero_grad()
            z = fn()
            (z * torch.linspace(-1, 1, z.shape[-1], dtype=dtype)).sum().backward()
            return z.detach(), [p.grad.clone() for p in agent.lstm.parameters()]

        def stepped():
            state, zs = (h0, c0), []
            for t in range(T):
                z, state = agent._recur(x[:, t], state, start[:, t])
                zs.append(z)
            return torch.stack(zs, dim=1)

        z_ref, g_ref = loss_and_grads(stepped)
        torch.testing.assert_close(agent._replay_stepped(x, start, h0, c0), z_ref, atol=0, rtol=0)
        z_new, g_new = loss_and_grads(lambda: agent._replay(x, start, h0, c0))
        torch.testing.assert_close(z_new, z_ref, atol=atol, rtol=0)
        for a, b in zip(g_new, g_ref, strict=True):
            torch.testing.assert_close(a, b, **grad_tol)
    no_memory = RoleAgent("navigation", small(use_lstm=False)[0], env)
    assert no_memory._replay(x, start, h0, c0) is x


# ------------------------------------------------------------------------------ distributions
def test_box_beta_matches_torch_beta_in_env_units() -> None:
    low, high = torch.tensor([0.0, -0.5]), torch.tensor([20.0, 0.5])
    alpha, beta = torch.tensor([[1.5, 3.0]]), torch.tensor([[4.0, 1.2]])
    dist = BoxBeta(alpha, beta, low, high)
    ref = torch.distributions.Beta(alpha, beta)
    x = torch.tensor([[0.3, 0.8]])
    expected_lp = ref.log_prob(x).sum(-1) - torch.log(high - low).sum()
    torch.testing.assert_close(dist.log_prob(low + (high - low) * x), expected_lp)
    torch.testing.assert_close(dist.entropy(), ref.entropy().sum(-1) + torch.log(high - low).sum())


@pytest.mark.parametrize("epsilon", [0.0, 0.3, 0.99, 1.0])
def test_epsilon_greedy_behaviour_density_is_exact(epsilon: float) -> None:
    """1-D obstacle Box [0, 20]: log μ integrates to 1 and equals the analytic mixture; samples follow μ."""
    low, high = np.array([0.0], np.float32), np.array([20.0], np.float32)
    alpha, beta = torch.tensor([[6.0]]), torch.tensor([[2.0]])
    dist = BoxBeta(alpha, beta, torch.from_numpy(low), torch.from_numpy(high))
    grid = np.linspace(0, 20, 20001, dtype=np.float32)[1:-1]
    log_pi = dist.log_prob(torch.from_numpy(grid)[:, None].expand(-1, 1).contiguous().view(-1, 1)).numpy()
    log_mu = np.array([behaviour_log_prob(float(lp), epsilon, low, high) for lp in log_pi])
    assert abs(np.trapezoid(np.exp(log_mu), grid) - 1.0) < 2e-3
    beta_pdf = torch.distributions.Beta(6.0, 2.0).log_prob(torch.from_numpy(grid / 20)).exp().numpy() / 20
    np.testing.assert_allclose(np.exp(log_mu), (1 - epsilon) * beta_pdf + epsilon / 20, rtol=1e-4, atol=1e-7)
    rng = np.random.default_rng(0)
    samples = np.array(
        [sample_behaviour(np.array([6.0]), np.array([2.0]), low, high, epsilon, rng)[0] for _ in range(20000)]
    )
    assert np.all((samples >= 0) & (samples <= 20))
    expected_mean = (1 - epsilon) * 20 * 6 / 8 + epsilon * 10
    assert abs(samples.mean() - expected_mean) < 0.15


@pytest.mark.parametrize("epsilon", [0.0, 0.4])
def test_row_helpers_equal_the_per_row_reference(epsilon: float) -> None:
    """act_batch's vectorised draws are the per-row ones (the same rng gives the same actions, row-major
    order), and its log-densities are the learner's BoxBeta ones, to float64 rounding."""
    from csaot_dist.agents.distributions import log_prob_rows, sample_rows

    gen = np.random.default_rng(5)
    alpha, beta = (1 + 5 * gen.random((6, 4))).astype(np.float32), (1 + 5 * gen.random((6, 4))).astype(np.float32)
    low, high = np.array([0, 0, 0, -1], np.float32), np.array([1, 1, 1, 20], np.float32)
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    rows = np.stack([sample_behaviour(alpha[i], beta[i], low, high, epsilon, a) for i in range(6)])
    together = sample_rows(alpha, beta, low, high, epsilon, b)
    np.testing.assert_array_equal(together, rows)
    assert a.random() == b.random()  # and the stream is left where the rows left it
    f64 = lambda a: torch.from_numpy(np.asarray(a, np.float64))  # noqa: E731
    expect = BoxBeta(f64(alpha), f64(beta), f64(low), f64(high)).log_prob(f64(rows)).numpy()
    np.testing.assert_allclose(log_prob_rows(alpha, beta, low, high, rows), expect, rtol=0, atol=1e-10)


# ------------------------------------------------------------------------------------- weights
def test_save_load_gives_identical_actions(tmp_path: Path) -> None:
    agents, env = small()
    src, dst = build_policy(agents, env, seed=0), build_policy(agents, env, seed=1)
    for role in ROLES:
        save_file(src.role_weights(role), str(tmp_path / f"{role}.safetensors"), metadata={"role": role})
        dst.load_role_weights(role, load_file(str(tmp_path / f"{role}.safetensors")))
    obs = observations(env, 3)
    sa = da = None
    for i, o in enumerate(obs):
        a = src.act(o, sa, i == 0, rng=np.random.default_rng(i))
        b = dst.act(o, da, i == 0, rng=np.random.default_rng(i))
        for role in ROLES:
            np.testing.assert_array_equal(a.actions[role], b.actions[role])
            assert a.logprob[role] == b.logprob[role] and a.value[role] == b.value[role]
        sa, da = a.state, b.state


def test_load_role_weights_is_strict_with_a_clear_error() -> None:
    agents, env = small()
    policy = build_policy(agents, env)
    w = policy.role_weights("movement")
    with pytest.raises(ValueError, match="missing"):
        policy.load_role_weights("movement", {k: v for k, v in w.items() if not k.startswith("value_head")})
    with pytest.raises(ValueError, match="mismatched"):
        policy.load_role_weights("detection", w)  # movement's action head is smaller
    with pytest.raises(KeyError):
        policy.load_role_weights("pilot", w)
    assert all(t.is_contiguous() and t.device.type == "cpu" for t in w.values())


def test_learner_weights_load_into_the_worker_policy() -> None:
    cfg = config_from_dict(
        {
            "env": {"frame_size": [40, 48]},
            "agents": {"encoder": {"feature_dim": 32}, "mlp_hidden": 32, "lstm_hidden": 24, "mop": {"hidden": 16}},
        }
    )
    policy = build_policy(cfg.agents, cfg.env, seed=5)
    policy.load_role_weights("navigation", PPOLearner("navigation", cfg, seed=5).weights())


# -------------------------------------------------------------------------------------- ResNet50
def _resnet_weights(path: Path) -> None:
    torch.manual_seed(0)
    state = ResNet50().state_dict()
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 2048), torch.zeros(1000)  # as torchvision ships it
    torch.save(state, path)


def test_resnet50_encoder_loads_local_weights_frozen_and_shared(tmp_path: Path) -> None:
    path = tmp_path / "resnet50.pth"
    _resnet_weights(path)
    agents, env = small(encoder={"kind": "resnet50", "weights_path": str(path), "feature_dim": 32})
    policy = build_policy(agents, env)
    backbones = {id(policy.agents[r].encoder.backbone) for r in ROLES}
    assert len(backbones) == 1  # loaded once, shared by the four agents
    enc = policy.agents["navigation"].encoder
    frame = torch.from_numpy(observations(env, 1)[0]["frame"])[None]
    assert enc.backbone_features(frame).shape == (1, 2048) and enc(frame).shape == (1, 32)
    assert all(not p.requires_grad for p in enc.backbone.parameters())
    policy.train()
    assert not enc.backbone.training  # BatchNorm keeps the loaded statistics
    assert not any(k.startswith("encoder.backbone.") for k in policy.role_weights("navigation"))
    out = policy.act(observations(env, 1)[0], None, True)
    assert action_space("navigation").contains(out.actions["navigation"])


def test_resnet50_rejects_a_file_that_is_not_a_resnet50(tmp_path: Path) -> None:
    path = tmp_path / "bad.pth"
    torch.save({"conv1.weight": torch.zeros(1)}, path)
    agents, env = small(encoder={"kind": "resnet50", "weights_path": str(path)})
    with pytest.raises(ValueError, match="not a torchvision-style ResNet50"):
        build_policy(agents, env)
    agents, env = small(encoder={"kind": "resnet50", "weights_path": str(tmp_path / "missing.pth")})
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        build_policy(agents, env)


def _torchvision_importable() -> bool:
    if importlib.util.find_spec("torchvision") is None:
        return False
    try:
        import torchvision  # noqa: F401
    except Exception:  # a wheel built for another torch fails at import with various errors
        return False
    return True


@pytest.mark.skipif(not _torchvision_importable(), reason="torchvision is not importable next to this torch")
def test_resnet50_keys_match_torchvision() -> None:
    import torchvision

    tv = torchvision.models.resnet50(weights=None).state_dict()
    ours = ResNet50().state_dict()
    assert set(tv) - {"fc.weight", "fc.bias"} == set(ours)
    assert all(tv[k].shape == v.shape for k, v in ours.items())


# ------------------------------------------------------------------------------ real environment
def test_agents_on_real_env_observations(tmp_path: Path) -> None:
    pytest.importorskip("csaot_dist.env.tracking_env", reason="the PyBullet env is not available yet")
    import gymnasium as gym

    cfg = config_from_dict({})
    env = gym.make("csaot/Tracking-v0", map="SingleTurn")
    policy = build_policy(cfg.agents, cfg.env)
    obs, _ = env.reset(seed=0)
    state, start = None, True
    for _ in range(3):
        out = policy.act(obs, state, start)
        for role in ROLES:
            assert action_space(role, cfg.env.lidar_range).contains(out.actions[role])
        obs, _, terminated, truncated, _ = env.step(out.actions["navigation"])
        state, start = out.state, terminated or truncated
    copy = build_policy(cfg.agents, cfg.env, seed=9)
    for role in ROLES:
        save_file(policy.role_weights(role), str(tmp_path / "w.safetensors"))
        copy.load_role_weights(role, load_file(str(tmp_path / "w.safetensors")))
    a = policy.act(obs, None, True, deterministic=True)
    b = copy.act(obs, None, True, deterministic=True)
    assert all(np.array_equal(a.actions[r], b.actions[r]) for r in ROLES)
    env.close()


def test_policy_is_an_nn_module_container() -> None:
    agents, env = small()
    policy = build_policy(agents, env)
    assert isinstance(policy, Policy) and isinstance(policy, torch.nn.Module)
    assert set(policy.agents.keys()) == set(ROLES)
