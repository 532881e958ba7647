"""The learning-core fixes (docs/results.md, "The six defects of the learning core"), each with a test that failed before its fix:
the ε-greedy ratio centred at the old parameters, the first layer's bandit discount, a critic that
does not train the actor, normalised returns, supervised first-layer agents, method switches, and
checkpoints of another schema refused by name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from csaot_dist.config import ConfigError, config_from_dict
from csaot_dist.env.truth import PRIVILEGED_BASE_DIM, PRIVILEGED_DIM, TRUTH_DIM, privileged_vector, truth_vector
from csaot_dist.fragment import Fragment
from csaot_dist.ppo import PPOLearner
from csaot_dist.ppo.learner import CheckpointError, RunningMoments
from tests.test_ppo import _fragments, replay, small_config

DATA = Path(__file__).parent / "data"


def _with(frag: Fragment, **arrays: np.ndarray) -> Fragment:
    return Fragment(**{**frag.__dict__, **arrays})


# ----------------------------------------------------------------------------- ε-greedy (defect 6)
def test_ratio_is_centred_at_the_old_policy_under_epsilon_greedy() -> None:
    """At the acting parameters the PPO ratio is exactly 1 (nothing clipped) however large ε is; the
    ε mixture enters as a truncated importance weight min(1, π_old/μ) on the advantage."""
    cfg = small_config(epsilon_greedy=0.9, epochs=1, minibatches=1, target_kl=None, learning_rate=1e-12)
    learner = PPOLearner(
        "navigation", config_from_dict({**cfg.model_dump(), "agents": {**cfg.agents.model_dump(), "method": "single"}})
    )
    cfg = learner.cfg
    frags = _fragments(cfg, "navigation", 4)
    # The fragments were collected by another policy: relabel them as collected by the learner's own
    # weights with ε = 0.9, so log π_old is what the learner computes and log μ is the mixture.
    from csaot_dist.agents.distributions import behaviour_log_prob

    agent = learner.agent
    relabelled = []
    for f in frags:
        with torch.no_grad():
            out = replay(agent, f)
        log_pi = out.logprob[0].numpy().astype(np.float32)
        mu = np.array(
            [behaviour_log_prob(float(lp), 0.9, agent.action_low, agent.action_high) for lp in log_pi], np.float32
        )
        relabelled.append(_with(f, logprob_pi=log_pi, logprob=mu))
    m = learner.update(relabelled)
    assert m["clip_fraction"] == 0.0
    assert m["approx_kl"] == pytest.approx(0.0, abs=1e-6)
    expected_rho = np.mean([np.minimum(1.0, np.exp(f.logprob_pi - f.logprob)) for f in relabelled])
    assert m["is_weight"] == pytest.approx(expected_rho, rel=1e-4)
    assert m["is_weight"] < 1.0  # ε = 0.9 really down-weights


def test_epsilon_decays_per_interval_of_env_steps() -> None:
    cfg = small_config(epsilon_greedy=0.8, epsilon_decay=0.5, epsilon_decay_steps=40)
    learner = PPOLearner("movement", cfg)
    learner.update(_fragments(cfg, "movement", 2))  # 2 × 16 = 32 steps: no full interval yet
    assert learner.epsilon == pytest.approx(0.8)
    learner.update(_fragments(cfg, "movement", 2))  # 64 steps: one interval
    assert learner.epsilon == pytest.approx(0.4)
    learner.update(_fragments(cfg, "movement", 3))  # 112 steps: two intervals
    assert learner.epsilon == pytest.approx(0.2)


# ------------------------------------------------------------------------ discounts (defect 3)
def test_first_layer_uses_its_own_discount() -> None:
    cfg = small_config(first_layer_gamma=0.0, gamma=0.9)
    assert PPOLearner("movement", cfg).gamma == 0.0
    nav = config_from_dict({**cfg.model_dump(), "agents": {**cfg.agents.model_dump(), "method": "single"}})
    assert PPOLearner("navigation", nav).gamma == 0.9
    # γ = 0: the return of each step is its own reward (a bandit), whatever follows.
    learner = PPOLearner("movement", small_config(first_layer_gamma=0.0, normalize_returns=False))
    f = _fragments(learner.cfg, "movement", 1)[0]
    batch = learner._batch([f])
    np.testing.assert_allclose(batch.ret[0].numpy(), f.reward, rtol=1e-6)


# ------------------------------------------------------------------------------ critic (defect 4)
@pytest.mark.parametrize("separate", [True, False])
def test_value_loss_reaches_the_actor_trunk_only_with_a_shared_critic(separate: bool) -> None:
    cfg = small_config()
    cfg = config_from_dict(
        {**cfg.model_dump(), "agents": {**cfg.agents.model_dump(), "critic": {"separate": separate}}}
    )
    learner = PPOLearner("movement", cfg)
    agent = learner.agent
    f = _fragments(cfg, "movement", 1)[0]
    out = replay(agent, f)
    out.value.pow(2).mean().backward()
    trunk = [p.grad for n, p in agent.named_parameters() if n.startswith(("encoder.", "mlp.", "lstm."))]
    reached = any(g is not None and g.abs().sum() > 0 for g in trunk)
    assert reached is (not separate)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.value_head.parameters())


def test_running_moments_match_numpy() -> None:
    rng = np.random.default_rng(0)
    chunks = [rng.normal(-30, 12, n) for n in (5, 40, 17)]
    m = RunningMoments()
    for c in chunks:
        m.update(c)
    allx = np.concatenate(chunks)
    assert m.mean == pytest.approx(allx.mean(), rel=1e-3)
    assert m.std == pytest.approx(allx.std(), rel=1e-3)


def test_returns_are_normalised_for_the_critic() -> None:
    cfg = small_config(normalize_returns=True, gamma=0.99)
    nav = config_from_dict({**cfg.model_dump(), "agents": {**cfg.agents.model_dump(), "method": "single"}})
    learner = PPOLearner("navigation", nav)
    frags = [_with(f, reward=f.reward * 0 - 40.0) for f in _fragments(nav, "navigation", 4)]
    learner.update(frags)
    assert learner.returns.mean < -30  # the statistics follow the returns' scale ...
    # ... and the value loss is computed in normalised units, so it stays of order 1, not 40².
    m = learner.update(frags)
    assert m["value_loss"] < 10.0


# ----------------------------------------------------------------------- supervised first layer
def _gt_config(**agents: object):
    base = small_config()
    return config_from_dict(
        {
            **base.model_dump(),
            "agents": {**base.agents.model_dump(), "method": "csaot-gt", "first_layer": "supervised", **agents},
        }
    )


def _labelled(cfg, role: str, n: int, truth_row: np.ndarray) -> list[Fragment]:
    """Fragments of the 2-D test task relabelled for ``role`` (its action shape) with a constant truth."""
    dim = {"detection": 4, "movement": 2, "obstacle": 1}[role]
    return [
        _with(
            f,
            role=role,
            action=np.full((f.length, dim), 0.5, np.float32),
            truth=np.tile(truth_row, (f.length, 1)).astype(np.float32),
        )
        for f in _fragments(cfg, "movement", n)
    ]


@pytest.mark.parametrize(
    "role,row,check",
    [
        ("obstacle", [0, 0, 0, 0, 0, 7.5], lambda mean, vis: abs(mean[0] - 7.5) < 1.0),
        ("movement", [0.1, 0.2, 0.5, 0.6, 1, 9], lambda mean, vis: abs(mean[0] - 0.3) + abs(mean[1] - 0.4) < 0.1),
        (
            "detection",
            [0.1, 0.2, 0.5, 0.6, 1, 9],
            lambda mean, vis: np.abs(mean - [0.1, 0.2, 0.5, 0.6]).sum() < 0.2 and vis > 0.8,
        ),
    ],
)
def test_supervised_first_layer_regresses_the_frames_truth(role: str, row: list[float], check) -> None:
    cfg = _gt_config()
    learner = PPOLearner(role, cfg)
    assert learner.agent.supervised and learner.agent.value_head is None
    frags = _labelled(cfg, role, 4, np.array(row, np.float32))
    for _ in range(40):
        m = learner.update(frags)
    assert "supervised_loss" in m and "policy_loss" not in m
    f = frags[0]
    with torch.no_grad():
        out = replay(learner.agent, f)
    vis = None if out.visibility is None else torch.sigmoid(out.visibility[0, -1]).item()
    assert check(out.mean[0, -1].numpy(), vis), (out.mean[0, -1], vis)


def _adam_steps(learner: PPOLearner) -> int:
    return max(int(st["step"]) for st in learner.optimizer.state.values())


def test_supervised_epochs_apply_to_the_supervised_first_layer_only() -> None:
    base = _gt_config()
    cfg = config_from_dict(
        {
            **base.model_dump(),
            "ppo": {**base.ppo.model_dump(), "epochs": 3, "minibatches": 2, "supervised_epochs": 1, "target_kl": None},
        }
    )
    sup = PPOLearner("obstacle", cfg)
    sup.update(_labelled(cfg, "obstacle", 4, np.array([0, 0, 0, 0, 0, 7.5], np.float32)))
    assert _adam_steps(sup) == 1 * 2  # one pass of two minibatches
    single = config_from_dict(
        {**cfg.model_dump(), "agents": {**small_config().agents.model_dump(), "method": "single"}}
    )
    nav = PPOLearner("navigation", single)
    nav.update(_fragments(single, "navigation", 4))
    assert _adam_steps(nav) == 3 * 2  # PPO keeps ppo.epochs


def test_supervised_agents_act_with_their_estimate() -> None:
    from csaot_dist.agents import build_policy
    from tests.test_agents import observations

    cfg = _gt_config()
    policy = build_policy(cfg.agents, cfg.env)
    obs = observations(cfg.env, 1)[0]
    a = policy.act(obs, None, True, epsilon={r: 1.0 for r in policy.roles}, rng=np.random.default_rng(0))
    d = policy.act(obs, None, True, deterministic=True)
    for role in ("detection", "movement", "obstacle"):
        np.testing.assert_array_equal(a.actions[role], d.actions[role])  # no exploration, even at ε = 1
    assert not np.array_equal(a.actions["navigation"], d.actions["navigation"])  # navigation still explores
    # agents.action_point=mode: only the PPO role acts with its mode; the regression's estimate stays its mean.
    mode = build_policy(cfg.agents.model_copy(update={"action_point": "mode"}), cfg.env)
    m = mode.act(obs, None, True, deterministic=True)
    for role in ("detection", "movement", "obstacle"):
        np.testing.assert_array_equal(m.actions[role], d.actions[role])
    assert not np.allclose(m.actions["navigation"], d.actions["navigation"])


# --------------------------------------------------------------------------- methods and switches
@pytest.mark.parametrize(
    "key,value",
    [
        ("first_layer", "supervised"),
        ("critic", {"privileged": True}),
        ("encoder", {"kind": "pretrained", "weights_path": "x.safetensors"}),
    ],
)
def test_paper_faithful_methods_refuse_ground_truth_switches(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=r"agents\..*need method csaot-gt"):
        config_from_dict({"agents": {"method": "csaot", key: value}})
    cfg = config_from_dict({"agents": {"method": "csaot-gt", key: value}})
    assert not cfg.agents.paper_faithful and cfg.agents.base_method == "csaot"


def test_privileged_critic_needs_a_separate_critic_and_single_has_no_first_layer() -> None:
    with pytest.raises(ConfigError, match="critic.separate"):
        config_from_dict({"agents": {"method": "csaot-gt", "critic": {"separate": False, "privileged": True}}})
    with pytest.raises(ConfigError, match="needs a first layer"):
        config_from_dict({"agents": {"method": "single-gt", "first_layer": "supervised"}})


def test_privileged_critic_reads_the_simulator_state() -> None:
    base = small_config()
    cfg = config_from_dict(
        {
            **base.model_dump(),
            "agents": {**base.agents.model_dump(), "method": "single-gt", "critic": {"privileged": True}},
        }
    )
    nav = PPOLearner("navigation", cfg).agent
    f = _fragments(cfg, "navigation", 1)[0]
    with torch.no_grad():
        v0 = replay(nav, f, privileged=torch.zeros(1, f.length, PRIVILEGED_DIM)).value
        v1 = replay(nav, f, privileged=torch.ones(1, f.length, PRIVILEGED_DIM)).value
        a0 = replay(nav, f, privileged=torch.zeros(1, f.length, PRIVILEGED_DIM)).logprob
        a1 = replay(nav, f, privileged=torch.ones(1, f.length, PRIVILEGED_DIM)).logprob
    assert not torch.allclose(v0, v1)  # the critic reads it ...
    torch.testing.assert_close(a0, a1, rtol=0, atol=0)  # ... the actor never does
    # By default the critic reads the leading PRIVILEGED_BASE_DIM (not the moving obstacles) ...
    assert nav.privileged_dim == PRIVILEGED_BASE_DIM
    movers_only = torch.zeros(1, f.length, PRIVILEGED_DIM)
    movers_only[..., PRIVILEGED_BASE_DIM:] = 1.0
    with torch.no_grad():
        torch.testing.assert_close(replay(nav, f, privileged=movers_only).value, v0, rtol=0, atol=0)
    # ... and all of it with critic.movers.
    cfg_m = config_from_dict(
        {**cfg.model_dump(), "agents": {**cfg.agents.model_dump(), "critic": {"privileged": True, "movers": True}}}
    )
    nav_m = PPOLearner("navigation", cfg_m).agent
    assert nav_m.privileged_dim == PRIVILEGED_DIM
    with torch.no_grad():
        assert not torch.allclose(
            replay(nav_m, f, privileged=movers_only).value,
            replay(nav_m, f, privileged=torch.zeros(1, f.length, PRIVILEGED_DIM)).value,
        )
    with pytest.raises(ConfigError, match="critic.movers needs"):
        config_from_dict({"agents": {"method": "csaot-gt", "critic": {"movers": True}}})


def test_truth_and_privileged_vectors_by_hand() -> None:
    info = {
        "target_bbox": np.array([0.2, 0.3, 0.4, 0.7], np.float32),
        "target_visible": True,
        "obstacle_distance": 5.0,
        "tracker_pose": np.array([1.0, 2.0, np.pi / 2], np.float32),
        "target_pose": np.array([1.0, 12.0, np.pi / 2], np.float32),
        "episode_length": 3,
    }
    np.testing.assert_allclose(truth_vector(info), [0.2, 0.3, 0.4, 0.7, 1.0, 5.0], rtol=1e-6)
    p = privileged_vector(info, lidar_range=20.0, max_episode_length=15)
    # 10 m straight ahead of a tracker facing +y: x_ahead = 0.5 (of 20 m), y_left = 0, same heading.
    np.testing.assert_allclose(p[:11], [0.5, 0.0, 0.0, 1.0, 1.0, 0.2, 0.3, 0.4, 0.7, 0.25, 0.2], atol=1e-5)
    hidden = {**info, "target_visible": False}
    assert truth_vector(hidden)[:5].tolist() == [0, 0, 0, 0, 0] and truth_vector(hidden).shape == (TRUTH_DIM,)
    # Two moving obstacles; the nearer, 4 m to the tracker's left (-x in the world), moving at 2 m/s
    # along +y (the tracker's heading): position (0, 0.2), velocity (0.2, 0) in the tracker's frame.
    movers = np.array([[-3.0, 2.0, np.pi / 2, 2.0], [30.0, 2.0, 0.0, 1.0]], np.float32)
    q = privileged_vector({**info, "dynamic_obstacles_state": movers}, lidar_range=20.0, max_episode_length=15)
    assert q.shape == (PRIVILEGED_DIM,)
    np.testing.assert_allclose(q[:11], p[:11])
    np.testing.assert_allclose(q[11:], [0.0, 0.2, 0.2, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(p[11:], 0.0)  # no movers: zeros and no presence
    assert np.all(
        privileged_vector({**info, "dynamic_obstacles_state": np.zeros((0, 4), np.float32)}, 20.0, 15)[11:] == 0
    )


# ---------------------------------------------------------------------------------- checkpoints
def test_a_stored_schema_1_checkpoint_is_refused_by_name() -> None:
    """``tests/data/checkpoint_schema1_navigation.pt`` was written by the code before those fixes
    (commit d0309ea, a tiny csaot config); it cannot be migrated and is refused with its schema."""
    cfg = config_from_dict(
        {
            "env": {"frame_size": [36, 36]},
            "agents": {
                "method": "csaot",
                "encoder": {"feature_dim": 8},
                "mlp_hidden": 8,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
            },
        }
    )
    with pytest.raises(CheckpointError, match="schema 1.*reads schema 2.*cannot be migrated"):
        PPOLearner.load(DATA / "checkpoint_schema1_navigation.pt", cfg)


def test_a_checkpoint_of_another_method_is_refused(tmp_path: Path) -> None:
    cfg = small_config()
    PPOLearner("movement", cfg).save(tmp_path / "m.pt")
    with pytest.raises(CheckpointError, match="method 'csaot'.*'csaot-gt'"):
        PPOLearner.load(tmp_path / "m.pt", _gt_config())


def test_a_slim_checkpoint_acts_the_same_and_is_refused_for_training(tmp_path: Path) -> None:
    """``csaot runs export --slim``: the weights only, a fraction of the bytes; evaluation loads the same
    weights, a resumed learner is told why it cannot start from it."""
    from csaot_dist.ppo.checkpoint import slim_file

    cfg = small_config()
    learner = PPOLearner("movement", cfg, seed=3)
    learner.update(_fragments(cfg, "movement", 2))  # optimizer moments and counters worth keeping
    learner.save(tmp_path / "n.pt")
    full = (tmp_path / "n.pt").stat().st_size
    slim_file(tmp_path / "n.pt")
    assert (tmp_path / "n.pt").stat().st_size < 0.6 * full
    slim_file(tmp_path / "n.pt")  # already slim: left alone
    back = PPOLearner.load(tmp_path / "n.pt", cfg, for_training=False)
    assert back.version == learner.version and back.steps_seen == learner.steps_seen
    for k, v in learner.weights().items():
        torch.testing.assert_close(back.weights()[k], v, rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="weights only.*evaluated, not trained further"):
        PPOLearner.load(tmp_path / "n.pt", cfg)


# --------------------------------------------------------------------------- update size (defect 5)
def _kl_of_one_update(**ppo: object) -> float:
    """KL(π_old‖π_new) (k3 estimator) on the batch of one update, on data that is on-policy for it."""
    cfg = config_from_dict(
        {
            "env": {"frame_size": [36, 36]},
            "agents": {
                "method": "single",
                "encoder": {"feature_dim": 16},
                "mlp_hidden": 32,
                "lstm_hidden": 32,
                "mop": {"hidden": 32},
            },
            "ppo": ppo,
        }
    )
    learner = PPOLearner("navigation", cfg, seed=0)
    agent = learner.agent

    def logprob(f: Fragment) -> torch.Tensor:
        with torch.no_grad():
            return replay(agent, f).logprob[0]

    frags = []
    for f in _fragments(cfg, "navigation", cfg.ppo.batch_fragments):
        lp = logprob(f).numpy()
        frags.append(_with(f, logprob=lp, logprob_pi=lp))
    learner.update(frags)
    kls = []
    for f in frags:
        lr = logprob(f) - torch.from_numpy(f.logprob_pi)
        kls.append(((lr.exp() - 1) - lr).mean().item())
    return float(np.mean(kls))


def test_an_update_moves_the_policy_far_more_than_the_old_settings() -> None:
    """The smoke config's old update (2 epochs of 2 minibatches over 4 fragments: 4 Adam steps) moved
    the policy by an approx-KL of ~1e-4 in training and never reached the clip; the defaults now take
    4 epochs × 4 minibatches over 8 fragments (stopped early past ppo.target_kl)."""
    old = _kl_of_one_update(epochs=2, batch_fragments=4, minibatches=2, normalize_returns=False, target_kl=None)
    new = _kl_of_one_update()
    assert new > 10 * old, (new, old)
