"""The ways past the bends (README, "Getting past the bends"): the entropy schedule, and the teacher–student switch (FollowTarget
labels the student's states, navigation imitates them with a decaying weight). The start-state
curriculum (``env.route_start``) is tested with the env (tests/test_env.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from csaot_dist.config import Config, ConfigError, TeacherConfig, config_from_dict
from csaot_dist.env.scripted import FollowTarget
from csaot_dist.fragment import Fragment
from csaot_dist.ppo import PPOLearner
from csaot_dist.ppo.checkpoint import CheckpointError, slim_file
from csaot_dist.ppo.learner import linear_schedule
from csaot_dist.runtime.learner import RoleTrainer
from tests.test_ppo import _fragments, replay, small_config


def _single_gt(teacher: dict | None = None, agents_overrides: dict | None = None, **ppo: object):
    base = small_config(**ppo)
    agents = {**base.agents.model_dump(), "method": "single-gt", **(agents_overrides or {})}
    if teacher is not None:
        agents["teacher"] = teacher
    return config_from_dict({**base.model_dump(), "agents": agents})


def test_linear_schedule_by_hand() -> None:
    assert linear_schedule(0.03, 0.0, None, 10**9) == 0.03
    assert linear_schedule(0.03, 0.01, 100, 0) == pytest.approx(0.03)
    assert linear_schedule(0.03, 0.01, 100, 50) == pytest.approx(0.02)
    assert linear_schedule(0.03, 0.01, 100, 100) == pytest.approx(0.01)
    assert linear_schedule(0.03, 0.01, 100, 250) == pytest.approx(0.01)


def test_entropy_bonus_follows_its_schedule_in_env_steps() -> None:
    cfg = small_config(entropy_coef=0.04, entropy_coef_final=0.0, entropy_decay_steps=64)
    learner = PPOLearner("movement", cfg)
    m = learner.update(_fragments(cfg, "movement", 2))  # 32 steps seen after this update
    assert m["entropy_coef"] == pytest.approx(0.04)  # the schedule's value when the update ran
    assert learner.entropy_coef == pytest.approx(0.02)
    learner.update(_fragments(cfg, "movement", 4))
    assert learner.entropy_coef == 0.0
    assert PPOLearner("movement", small_config(entropy_coef=0.02)).entropy_coef == 0.02  # no schedule: constant


def test_the_teacher_is_refused_in_paper_faithful_methods() -> None:
    with pytest.raises(ConfigError, match=r"agents\.teacher\.enabled=true need method csaot-gt"):
        config_from_dict({"agents": {"method": "csaot", "teacher": {"enabled": True}}})
    assert config_from_dict({"agents": {"method": "single-gt", "teacher": {"enabled": True}}}).agents.teacher.enabled


def _labelled(cfg, n: int, label: tuple[float, float]) -> list[Fragment]:
    return [
        Fragment(
            **{
                **f.__dict__,
                "teacher": np.tile(np.asarray(label, np.float32), (f.length, 1)),
                "teacher_labelled": np.ones(f.length, np.bool_),
            }
        )
        for f in _fragments(cfg, "navigation", n)
    ]


def _evaluate(learner: PPOLearner, f: Fragment):
    """The learner's agent replaying one fragment (a batch of one), without gradients."""
    with torch.no_grad():
        return replay(learner.agent, f)


def _mean_action(learner: PPOLearner, f: Fragment) -> np.ndarray:
    return _evaluate(learner, f).mean[0].numpy()


def test_navigation_imitates_the_teacher_and_the_weight_decays() -> None:
    label = (0.3, -0.35)
    cfg = _single_gt({"enabled": True, "coef": 2.0, "decay_steps": 10**6}, target_kl=None)
    learner = PPOLearner("navigation", cfg)
    frags = _labelled(cfg, 4, label)
    gap0 = np.abs(_mean_action(learner, frags[0]) - label).mean()
    losses = [learner.update(frags)["teacher_loss"] for _ in range(30)]
    gap1 = np.abs(_mean_action(learner, frags[0]) - label).mean()
    assert losses[-1] < 0.25 * losses[0] and gap1 < 0.3 * gap0, (losses[0], losses[-1], gap0, gap1)
    # Without the teacher the same updates leave the labels unread.
    plain = PPOLearner("navigation", _single_gt(target_kl=None))
    for _ in range(30):
        m = plain.update(frags)
    assert "teacher_loss" not in m
    assert np.abs(_mean_action(plain, frags[0]) - label).mean() > 0.5 * gap0
    # The weight falls linearly with the env steps of data seen, to 0.
    decaying = PPOLearner("navigation", _single_gt({"enabled": True, "coef": 1.0, "decay_steps": 128}))
    assert decaying.update(frags)["teacher_coef"] == pytest.approx(1.0)
    assert decaying.teacher_coef == pytest.approx(0.5)  # 64 of 128 steps
    decaying.update(frags)
    assert decaying.teacher_coef == 0.0
    # With decay_start the weight holds for that many env steps, then falls over decay_steps.
    held = PPOLearner("navigation", _single_gt({"enabled": True, "coef": 1.0, "decay_steps": 128, "decay_start": 64}))
    held.update(frags)
    assert held.teacher_coef == pytest.approx(1.0)  # 64 steps seen: the fall starts here
    held.update(frags)
    assert held.teacher_coef == pytest.approx(0.5)  # 128 seen: 64 into the 128-step fall
    with pytest.raises(ConfigError, match=r"decay_start > 0 needs agents\.teacher\.decay_steps"):
        _single_gt({"enabled": True, "decay_steps": None, "decay_start": 64})


def test_the_sampler_labels_each_visited_state_with_follow_target() -> None:
    """The label stored with step t is FollowTarget's action for the state of step t, the teacher fed every
    observation of the episode in order (its trail) and reset at each episode start."""
    from csaot_dist.runtime import sampler as sampler_mod
    from csaot_dist.runtime import teachers as teachers_mod

    calls: list[tuple[float, np.ndarray]] = []

    class Recording(FollowTarget):
        def reset(self) -> None:
            super().reset()
            calls.append((float("nan"), np.full(2, np.nan, np.float32)))

        def act(self, obs, info):
            a = super().act(obs, info)
            calls.append((float(obs["speed"][0]), a))
            return a

    cfg = config_from_dict(
        {
            "env": {"frame_size": [36, 36], "map": "SingleTurn"},
            "agents": {
                "method": "single-gt",
                "encoder": {"feature_dim": 8},
                "mlp_hidden": 8,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
                "teacher": {"enabled": True, "distance": 6.0},
            },
            "runtime": {"envs_per_worker": 1, "fragment_length": 24},
        }
    )
    orig = teachers_mod.FollowTarget
    teachers_mod.FollowTarget = Recording  # type: ignore[misc]
    try:
        s = sampler_mod.Sampler(cfg, "w0", seed=3)
        batch = s.sample()
    finally:
        teachers_mod.FollowTarget = orig  # type: ignore[misc]
    (frag,) = batch.fragments
    # Replay the recorded calls: each reset starts an episode; each act labels the next stored step.
    labels, speeds, starts = [], [], []
    new_episode = False
    for speed, a in calls:
        if np.isnan(speed):
            new_episode = True
            continue
        labels.append(a)
        speeds.append(speed)
        starts.append(new_episode)
        new_episode = False
    T = frag.length
    np.testing.assert_array_equal(frag.teacher, np.stack(labels[:T]))
    np.testing.assert_allclose(frag.vec[:, 0], speeds[:T], atol=1e-6)
    np.testing.assert_array_equal(frag.start, starts[:T])
    assert np.abs(frag.teacher).max() <= 0.5 and np.abs(frag.teacher).sum() > 0
    s.close()


# ------------------------------------------------------------------------------------------ AGAC
def _drive_config(drive: float, env: dict | None = None, **teacher: object):
    return config_from_dict(
        {
            "env": {"frame_size": [36, 36], "map": "SingleTurn", **(env or {})},
            "agents": {
                "method": "single-gt",
                "encoder": {"feature_dim": 8},
                "mlp_hidden": 8,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
                "teacher": {"enabled": True, "distance": 6.0, "drive": drive, **teacher},
            },
            "runtime": {"envs_per_worker": 2, "fragment_length": 24},
        }
    )


def test_driving_teacher_needs_a_teacher() -> None:
    with pytest.raises(ConfigError, match=r"agents\.teacher\.drive > 0 needs agents\.teacher\.enabled=true"):
        config_from_dict({"agents": {"method": "single-gt", "teacher": {"drive": 0.5}}})


def test_the_teacher_drives_its_episodes_and_they_are_not_reported() -> None:
    """drive=1: every executed navigation action is the teacher's label of that state, flagged, and the
    episodes do not count as the student's; drive=0: the same sampler as without the option."""
    from csaot_dist.runtime.sampler import Sampler

    s = Sampler(_drive_config(1.0), "w0", seed=3)
    batch = s.sample()
    for frag in batch.fragments:
        assert frag.teacher_drove.all()
        np.testing.assert_array_equal(frag.action, frag.teacher)
    assert batch.episodes == []  # SingleTurn's episodes are 15 steps: some ended, none reported
    assert any(f.done.any() for f in batch.fragments)
    # The teacher tracks: its episodes run to the map's full length, untouched by the student's policy.
    assert all(f.start.sum() <= 2 for f in batch.fragments)
    s.close()

    off, plain = Sampler(_drive_config(0.0), "w0", seed=3), Sampler(_drive_config(0.0, enabled=False), "w0", seed=3)
    a, b = off.sample(), plain.sample()
    for fa, fb in zip(a.fragments, b.fragments, strict=True):
        assert not fa.teacher_drove.any()
        np.testing.assert_array_equal(fa.action, fb.action)  # the option's draws leave the student's stream alone
    off.close()
    plain.close()


def test_beta_decays_with_the_navigation_version() -> None:
    from csaot_dist.runtime.sampler import Sampler

    s = Sampler(_drive_config(1.0, drive_decay_steps=4 * 8 * 24), "w0", seed=0)  # 4 updates of 8 fragments x 24
    slot = s.slots[0]
    assert s._teacher_drives(slot)  # version -1: β = 1
    s.weights.versions["navigation"] = 4
    assert not any(s._teacher_drives(slot) for _ in range(50))  # β = 0 from then on
    s.weights.versions["navigation"] = 2
    share = np.mean([s._teacher_drives(slot) for _ in range(2000)])
    assert 0.45 < share < 0.55  # β = 0.5
    s.close()


def test_ppo_skips_the_steps_the_teacher_drove() -> None:
    """On steps the teacher drove, navigation's update is imitation and value regression only: with every
    step flagged the policy loss and entropy are exactly 0; unflagged, the same batch has a policy loss."""
    cfg = _single_gt({"enabled": True, "coef": 1.0, "decay_steps": None}, target_kl=None)
    frags = _labelled(cfg, 4, (0.3, -0.35))
    driven = [Fragment(**{**f.__dict__, "teacher_drove": np.ones(f.length, np.bool_)}) for f in frags]
    m = PPOLearner("navigation", cfg).update(driven)
    assert m["policy_loss"] == 0.0 and m["entropy"] == 0.0 and m["approx_kl"] == 0.0
    assert m["teacher_drove"] == 1.0 and m["teacher_loss"] > 0 and m["value_loss"] > 0
    m2 = PPOLearner("navigation", cfg).update(frags)
    assert m2["policy_loss"] != 0.0 and m2["entropy"] != 0.0 and m2["teacher_drove"] == 0.0


def test_label_every_labels_one_step_in_n_and_every_step_the_teacher_drives() -> None:
    """agents.teacher.label_every=2: the same trajectories as labelling every step (the student drives, the
    labels steer nothing), the same label on the steps labelled (each episode's 1st, 3rd, ...), zeros and
    the flag off on the others; in the teacher's own episodes every step is labelled."""
    from csaot_dist.runtime.sampler import Sampler

    every = Sampler(_drive_config(0.0, kind="corner"), "w0", seed=5)
    half = Sampler(_drive_config(0.0, kind="corner", label_every=2), "w0", seed=5)
    for _ in range(2):  # SingleTurn's 15-step episodes: windows of 24 cross episode starts
        a, b = every.sample(), half.sample()
        for fa, fb in zip(a.fragments, b.fragments, strict=True):
            np.testing.assert_array_equal(fa.action, fb.action)
            assert fa.teacher_labelled.all()
            step = np.zeros(fa.length, int)  # each step's index within its episode
            for t in range(1, fa.length):
                step[t] = 0 if fa.start[t] else step[t - 1] + 1
            if fa.start[0]:
                np.testing.assert_array_equal(fb.teacher_labelled, step % 2 == 0)
            else:  # a window that began mid-episode: alternating from wherever it began
                assert not np.any(fb.teacher_labelled[1:] & fb.teacher_labelled[:-1] & ~fb.start[1:])
            np.testing.assert_array_equal(fb.teacher[fb.teacher_labelled], fa.teacher[fb.teacher_labelled])
            assert not fb.teacher[~fb.teacher_labelled].any() and (~fb.teacher_labelled).any()
    assert 0 < half.timings["teacher_s"] < every.timings["teacher_s"]  # what the option is for (the bench measures it)
    every.close()
    half.close()
    driven = Sampler(_drive_config(1.0, kind="corner", label_every=2), "w0", seed=5)
    assert all(f.teacher_labelled.all() for f in driven.sample().fragments)
    driven.close()
    with pytest.raises(ConfigError, match=r"agents\.teacher\.label_every > 1 needs agents\.teacher\.kind=corner"):
        _drive_config(0.0, label_every=2)


def test_imitation_reads_only_the_labelled_steps() -> None:
    """A step without a label (teacher_labelled False) adds nothing to the imitation term: whatever its
    ``teacher`` holds, the update is the same; with no step labelled the term is 0."""
    cfg = _single_gt({"enabled": True, "coef": 1.0, "decay_steps": None}, target_kl=None)
    frags = _labelled(cfg, 4, (0.3, -0.35))
    odd = [Fragment(**{**f.__dict__, "teacher_labelled": np.arange(f.length) % 2 == 0}) for f in frags]
    other = [
        Fragment(**{**f.__dict__, "teacher": np.where(f.teacher_labelled[:, None], f.teacher, -0.4).astype(np.float32)})
        for f in odd
    ]
    torch.manual_seed(0)
    m1 = PPOLearner("navigation", cfg).update(odd)
    torch.manual_seed(0)
    m2 = PPOLearner("navigation", cfg).update(other)
    assert m1["teacher_loss"] > 0 and m1["teacher_labelled"] == pytest.approx(0.5, abs=0.05)
    assert m1["teacher_loss"] == m2["teacher_loss"] and m1["policy_loss"] == m2["policy_loss"]
    torch.manual_seed(0)
    m3 = PPOLearner("navigation", cfg).update(
        [Fragment(**{**f.__dict__, "teacher_labelled": np.zeros(f.length, np.bool_)}) for f in frags]
    )
    assert m3["teacher_loss"] == 0.0 and m3["teacher_labelled"] == 0.0


def test_box_beta_kl_matches_torch() -> None:
    from torch.distributions import Beta, kl_divergence

    from csaot_dist.agents.distributions import BoxBeta

    g = torch.Generator().manual_seed(0)
    a1, b1, a2, b2 = (torch.rand(5, 2, generator=g) * 5 + 0.5 for _ in range(4))
    low, high = torch.tensor([-0.5, -0.5]), torch.tensor([0.5, 0.5])
    ours = BoxBeta(a1, b1, low, high).kl(BoxBeta(a2, b2, low, high))
    torch.testing.assert_close(ours, kl_divergence(Beta(a1, b1), Beta(a2, b2)).sum(-1))
    assert torch.all(BoxBeta(a1, b1, low, high).kl(BoxBeta(a1, b1, low, high)).abs() < 1e-6)


def _on_policy(learner: PPOLearner, frags: list[Fragment]) -> list[Fragment]:
    """The fragments relabelled as collected by the learner's own weights (ratio 1 at the first minibatch)."""
    out = []
    for f in frags:
        lp = _evaluate(learner, f).logprob[0].numpy().astype(np.float32)
        out.append(
            Fragment(
                **{
                    **f.__dict__,
                    "logprob_pi": lp,
                    "logprob": lp,
                    "reward": np.zeros_like(f.reward),
                    "value": np.zeros_like(f.value),
                    "bootstrap_value": np.zeros_like(f.bootstrap_value),
                }
            )
        )
    return out


def test_agac_bonus_enters_the_advantage_with_its_weight() -> None:
    """With zero rewards and values the PPO advantage is 0, so the first minibatch's policy loss at ratio 1
    is exactly −c · mean(log π_old(a) − log π_adv(a))."""
    cfg = small_config(agac_coef=0.7, epochs=1, minibatches=1, target_kl=None, normalize_returns=False)
    cfg = config_from_dict({**cfg.model_dump(), "agents": {**cfg.agents.model_dump(), "method": "single"}})
    learner = PPOLearner("navigation", cfg)
    assert learner.adversary is not None
    frags = _on_policy(learner, _fragments(cfg, "navigation", 2))
    m = learner.update(frags)
    assert m["agac_coef"] == 0.7 and m["agac_bonus"] != 0.0
    assert m["policy_loss"] == pytest.approx(-0.7 * m["agac_bonus"], rel=1e-3, abs=1e-8)
    # Off: no adversary, no bonus.
    plain = PPOLearner(
        "navigation", config_from_dict({**cfg.model_dump(), "ppo": {**cfg.ppo.model_dump(), "agac_coef": 0}})
    )
    assert plain.adversary is None and "agac_bonus" not in plain.update(_on_policy(plain, frags))


def test_agac_adversary_learns_to_predict_the_actor_and_checkpoints(tmp_path) -> None:
    # Zero rewards and a tiny c: the actor stays (nearly) where it is, so the adversary chases a fixed target.
    cfg = small_config(agac_coef=1e-6, learning_rate=3e-3, target_kl=None)
    cfg = config_from_dict({**cfg.model_dump(), "agents": {**cfg.agents.model_dump(), "method": "single"}})
    learner = PPOLearner("navigation", cfg)
    with torch.no_grad():  # an actor far from the adversary's near-uniform start
        learner.agent.head[-1].bias.copy_(torch.tensor([3.0, -1.0, 0.0, 2.5]))
    frags = _on_policy(learner, _fragments(cfg, "navigation", 4))
    kls = [learner.update(frags)["adversary_kl"] for _ in range(25)]
    assert kls[0] > 0.1 and kls[-1] < 0.2 * kls[0], (kls[0], kls[-1])
    learner.save(tmp_path / "nav.pt")
    again = PPOLearner.load(tmp_path / "nav.pt", cfg)
    for k, v in learner.adversary.state_dict().items():
        torch.testing.assert_close(again.adversary.state_dict()[k], v)
    # A checkpoint without an adversary does not load into a config that needs one (and back).
    from csaot_dist.ppo.learner import CheckpointError

    off = config_from_dict({**cfg.model_dump(), "ppo": {**cfg.ppo.model_dump(), "agac_coef": 0}})
    with pytest.raises(CheckpointError, match="AGAC adversary"):
        PPOLearner.load(tmp_path / "nav.pt", off)


def test_agac_slower_adversary_lags_the_actor() -> None:
    """ppo.agac_adversary_lr_scale: at a twentieth of the actor's rate the adversary is still far from a fixed
    actor after the eight updates in which the full-rate one has caught it (its KL to the actor near 0)."""
    base = small_config(agac_coef=1e-6, learning_rate=3e-3, target_kl=None)
    base = config_from_dict({**base.model_dump(), "agents": {**base.agents.model_dump(), "method": "single"}})
    kls = {}
    for scale in (1.0, 0.05):
        cfg = config_from_dict(
            {**base.model_dump(), "ppo": {**base.ppo.model_dump(), "agac_adversary_lr_scale": scale}}
        )
        learner = PPOLearner("navigation", cfg, seed=3)
        assert learner.adversary is not None
        assert learner.adversary_optimizer.param_groups[0]["lr"] == pytest.approx(3e-3 * scale)
        with torch.no_grad():  # an actor far from the adversary's near-uniform start
            learner.agent.head[-1].bias.copy_(torch.tensor([3.0, -1.0, 0.0, 2.5]))
        frags = _on_policy(learner, _fragments(cfg, "navigation", 4))
        kls[scale] = [learner.update(frags)["adversary_kl"] for _ in range(8)]
    fast, slow = kls[1.0], kls[0.05]
    assert fast[-1] < 0.02 * fast[0], fast
    assert slow[-1] > 0.5 * slow[0] > 10 * fast[-1], (fast, slow)


def test_kl_early_stop_waits_while_imitating() -> None:
    frags_cfg = _single_gt({"enabled": True, "coef": 5.0, "decay_steps": 64}, target_kl=1e-9, learning_rate=3e-3)
    frags = _labelled(frags_cfg, 4, (0.4, 0.4))
    learner = PPOLearner("navigation", frags_cfg)
    assert learner.update(frags)["kl_early_stop"] == 0.0  # imitating: every epoch runs
    assert learner.teacher_coef == 0.0  # 4 x 16 = 64 steps seen: the weight is spent
    assert learner.update(frags[:2])["kl_early_stop"] == 1.0  # PPO alone: its trust region again


def test_learning_rate_is_sized_by_measured_kl() -> None:
    cfg = small_config(lr_kl_target=0.01, lr_bounds=(1e-4, 1e-2), learning_rate=1e-3, target_kl=None)
    learner = PPOLearner("movement", cfg)
    frags = _fragments(cfg, "movement", 2)
    learner._size_learning_rate(0.03)  # above 2x the target: smaller steps
    assert learner.learning_rate == pytest.approx(1e-3 / 1.5)
    learner._size_learning_rate(0.001)  # below half of it: larger steps
    assert learner.learning_rate == pytest.approx(1e-3)
    learner._size_learning_rate(0.01)  # on target: unchanged
    assert learner.learning_rate == pytest.approx(1e-3)
    for _ in range(20):
        learner._size_learning_rate(1.0)
    assert learner.learning_rate == pytest.approx(1e-4)  # bounded
    m = learner.update(frags)
    assert m["learning_rate"] == learner.learning_rate
    expect = 1e-4 * (1.5 if m["approx_kl"] < 0.005 else 1.0) if m["approx_kl"] <= 0.02 else 1e-4
    assert learner.learning_rate == pytest.approx(min(max(expect, 1e-4), 1e-2))
    # Off by default: the configured rate stays.
    fixed = PPOLearner("movement", small_config(learning_rate=1e-3))
    fixed.update(frags)
    assert fixed.learning_rate == 1e-3


def test_learning_rate_anneals_linearly_with_steps_seen(tmp_path) -> None:
    cfg = small_config(learning_rate=1e-3, lr_final=1e-4, lr_decay_steps=100, target_kl=None)
    learner = PPOLearner("movement", cfg)
    frags = _fragments(cfg, "movement", 2)
    assert learner.update(frags)["learning_rate"] == pytest.approx(1e-3)  # nothing seen yet: the full rate
    seen = learner.steps_seen
    assert 0 < seen < 100
    assert learner.update(frags)["learning_rate"] == pytest.approx(1e-3 - 9e-4 * seen / 100)
    learner.save(tmp_path / "m.pt")  # resumed, the schedule goes on from the counter, not from the start
    resumed = PPOLearner.load(tmp_path / "m.pt", cfg)
    want = linear_schedule(1e-3, 1e-4, 100, learner.steps_seen)
    assert resumed.update(frags)["learning_rate"] == learner.update(frags)["learning_rate"] == pytest.approx(want)
    while learner.steps_seen < 100:
        learner.update(frags)
    assert learner.update(frags)["learning_rate"] == pytest.approx(1e-4)  # then it stays at lr_final
    with pytest.raises(ConfigError, match="ppo.lr_decay_steps and ppo.lr_kl_target"):
        small_config(lr_decay_steps=100, lr_kl_target=0.01)


def _clock_config(tmp_path, decay_steps: int | None = 10**6) -> Config:
    """small_config with the rate annealed by the clock too (a 100 s wall budget), checkpoints under tmp_path."""
    data = small_config(learning_rate=1e-3, lr_final=0.0, target_kl=None).model_dump(mode="json")
    data["ppo"].update(lr_decay_clock=True, lr_decay_steps=decay_steps)
    data["runtime"].update(budget={"wall_time_s": 100.0}, checkpoint_dir=str(tmp_path))
    return config_from_dict(data)


def test_learning_rate_anneals_by_the_clock_when_it_is_further_along(tmp_path) -> None:
    cfg = _clock_config(tmp_path)
    learner = PPOLearner("movement", cfg)
    frags = _fragments(cfg, "movement", 2)
    assert learner.update(frags)["learning_rate"] == 1e-3  # nothing seen, no time gone
    learner.clock_progress = 0.5  # half the wall budget used, a tiny share of the 10^6 steps
    assert learner.update(frags)["learning_rate"] == pytest.approx(5e-4)
    learner.clock_progress = 0.25  # never back (a resumed run's clock starts again)
    assert learner.update(frags)["learning_rate"] == pytest.approx(5e-4)
    learner.save(tmp_path / "m.pt")
    resumed = PPOLearner.load(tmp_path / "m.pt", cfg)
    assert resumed.lr_progress == learner.lr_progress == 0.5
    assert resumed.update(frags)["learning_rate"] == pytest.approx(5e-4)
    learner.clock_progress = 1.7  # past the budget (the run's last updates): lr_final, not below it
    assert learner.update(frags)["learning_rate"] == 0.0
    # The steps further along than the clock: they lead.
    steps_first = PPOLearner("movement", _clock_config(tmp_path, decay_steps=100))
    steps_first.update(frags)
    seen = steps_first.steps_seen
    steps_first.clock_progress = 0.01 * seen / 100
    assert steps_first.update(frags)["learning_rate"] == pytest.approx(linear_schedule(1e-3, 0.0, 100, seen))
    # With the switch off the clock is never read: the anneal is linear_schedule over the steps, as before.
    plain = PPOLearner("movement", small_config(learning_rate=1e-3, lr_final=0.0, lr_decay_steps=100, target_kl=None))
    plain.update(frags)
    plain.clock_progress, seen = 0.9, plain.steps_seen
    assert plain.update(frags)["learning_rate"] == linear_schedule(1e-3, 0.0, 100, seen)
    with pytest.raises(ConfigError, match=r"ppo.lr_decay_clock=true needs runtime.budget.wall_time_s"):
        small_config(lr_decay_clock=True)
    with pytest.raises(ConfigError, match="ppo.lr_decay_clock and ppo.lr_kl_target"):
        small_config(lr_decay_clock=True, lr_kl_target=0.01)


def test_the_learning_room_tells_its_learner_the_share_of_the_wall_budget_used(tmp_path) -> None:
    """RoleTrainer measures the clock from the run's start (the driver's, given) and the learner anneals by it."""
    now = [1000.0]
    cfg = _clock_config(tmp_path)
    core = RoleTrainer(cfg, "movement", "run", 0, resume=False, started_at=960.0, clock=lambda: now[0])
    for f in _fragments(cfg, "movement", cfg.ppo.batch_fragments):
        assert core.add(f) is None
    m = core.train(timeout=0)
    assert m is not None and m["learning_rate"] == pytest.approx(6e-4)  # 40 of the 100 s gone
    assert core.learner.clock_progress == pytest.approx(0.4)


def test_weight_average_is_a_polyak_average_kept_beside_the_weights(tmp_path) -> None:
    cfg = small_config(weight_average=0.75, target_kl=None)
    learner = PPOLearner("movement", cfg)
    before = learner.weights()
    assert all(torch.equal(v, before[k]) for k, v in learner.weights(average=True).items())  # starts at them
    learner.update(_fragments(cfg, "movement", 2))
    after, avg = learner.weights(), learner.weights(average=True)
    changed = [k for k in after if after[k].is_floating_point() and not torch.equal(after[k], before[k])]
    assert changed  # an update moved the weights; their average moved a quarter of the way
    for k in changed:
        torch.testing.assert_close(avg[k], 0.75 * before[k] + 0.25 * after[k])
    # A checkpoint keeps it: resumed exactly, and still there once slimmed for archiving.
    learner.save(tmp_path / "m.pt")
    resumed = PPOLearner.load(tmp_path / "m.pt", cfg)
    assert all(torch.equal(v, avg[k]) for k, v in resumed.weights(average=True).items())
    slim_file(tmp_path / "m.pt")
    evaluated = PPOLearner.load(tmp_path / "m.pt", cfg, for_training=False)
    assert all(torch.equal(v, avg[k]) for k, v in evaluated.weights(average=True).items())
    # A run that kept none has none to give (never the fresh learner's initial weights), and a resume that
    # disagrees with the config is refused by the key's name.
    plain_cfg = small_config(target_kl=None)
    plain = PPOLearner("movement", plain_cfg)
    with pytest.raises(CheckpointError, match="no weight average"):
        plain.weights(average=True)
    plain.save(tmp_path / "p.pt")
    with pytest.raises(CheckpointError, match="ppo.weight_average"):
        PPOLearner.load(tmp_path / "p.pt", cfg)
    learner.save(tmp_path / "m.pt")
    with pytest.raises(CheckpointError, match="ppo.weight_average"):
        PPOLearner.load(tmp_path / "m.pt", plain_cfg)
    with pytest.raises(ConfigError, match="agents.weights=average needs ppo.weight_average"):
        config_from_dict({"agents": {"weights": "average"}})
    # An average that does not fit the agent (here a tensor of the wrong shape) is refused as the weights are.
    state = torch.load(tmp_path / "m.pt", weights_only=True)
    k = changed[0]
    state["average"][k] = torch.zeros(3, 1)
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=f"weight average does not fit.*{k}"):
        PPOLearner.load(tmp_path / "bad.pt", cfg, for_training=False)


def test_evaluation_loads_the_average_where_agents_weights_says_so(tmp_path) -> None:
    from csaot_dist.agents import roles_for
    from csaot_dist.evaluate.trained import load_weights

    cfg = small_config(weight_average=0.5, target_kl=None)
    want = {}
    for role in roles_for(cfg.agents.method):
        learner = PPOLearner(role, cfg)
        if role == "movement":  # the test task's actions fit movement's; one role that moved is enough
            learner.update(_fragments(cfg, role, 2))
        learner.save(tmp_path / f"{role}.pt")
        want[role] = (learner.weights(), learner.weights(average=True))
    average_cfg = cfg.model_copy(update={"agents": cfg.agents.model_copy(update={"weights": "average"})})
    for c, which in ((cfg, 0), (average_cfg, 1)):
        got = load_weights(c, "unused", None, str(tmp_path))
        assert all(torch.equal(got[r][k], want[r][which][k]) for r in got for k in got[r])
    assert any(not torch.equal(want[r][0][k], want[r][1][k]) for r in want for k in want[r][0])
    # Checkpoints that kept no average, under a config that says they did: a clear error, not a traceback.
    from csaot_dist.evaluate.episodes import EvalError

    plain = small_config(target_kl=None)
    for role in roles_for(plain.agents.method):
        PPOLearner(role, plain).save(tmp_path / "plain" / f"{role}.pt")
    with pytest.raises(EvalError, match="ppo.weight_average"):
        load_weights(average_cfg, "unused", None, str(tmp_path / "plain"))


def test_navigation_margin_lets_the_mean_reach_full_lock() -> None:
    """With a margin the navigation Beta spans a wider box; a mean past ±0.5 is clipped by the env, and a
    modest concentration already asks for full lock."""
    from csaot_dist.agents import build_policy
    from csaot_dist.env.tracking_env import TrackingEnv

    cfg = config_from_dict(
        {
            "env": {"frame_size": [36, 36]},
            "agents": {
                "method": "single",
                "navigation_margin": 0.1,
                "encoder": {"feature_dim": 8},
                "mlp_hidden": 8,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
            },
        }
    )
    nav = build_policy(cfg.agents, cfg.env).agents["navigation"]
    np.testing.assert_allclose(nav.action_low, [-0.6, -0.6])
    np.testing.assert_allclose(nav.action_high, [0.6, 0.6])
    # Beta(12, 1) on [-0.6, 0.6]: mean 0.51 (full lock after the env's clip); on [-0.5, 0.5]: 0.42.
    mean = lambda lo, hi: lo + (hi - lo) * 12 / 13  # noqa: E731
    assert mean(-0.6, 0.6) > 0.5 > 0.45 > mean(-0.5, 0.5)
    env = TrackingEnv("SingleTurn", frame_size=(8, 8))
    env.reset(seed=0)
    assert env.check_action(np.array([0.58, -0.6])) == (0.5, -0.5)
    env.close()
    # Only navigation widens: the first layer's boxes are what its task rewards score.
    from csaot_dist.env.spaces import action_space

    csaot = config_from_dict(
        {
            "env": {"frame_size": [36, 36]},
            "agents": {
                "method": "csaot",
                "navigation_margin": 0.1,
                "encoder": {"feature_dim": 8},
                "mlp_hidden": 8,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
            },
        }
    )
    agents = build_policy(csaot.agents, csaot.env).agents
    for role in ("detection", "movement", "obstacle"):
        np.testing.assert_array_equal(agents[role].action_high, action_space(role, csaot.env.lidar_range).high)
    np.testing.assert_allclose(agents["navigation"].action_high, [0.6, 0.6])


def test_imitation_weights_by_hand() -> None:
    from csaot_dist.env.truth import PRIVILEGED_DIM
    from csaot_dist.ppo.terms import imitation_weights

    priv = torch.zeros(4, PRIVILEGED_DIM)
    priv[0, 11:16] = torch.tensor([0.3, 0.4, 0.0, 0.0, 1.0])  # (6 m, 8 m): 10 m away, not within 10
    priv[1, 11:16] = torch.tensor([0.15, -0.2, 0.5, 0.0, 1.0])  # 5 m away: near
    priv[2, 11:16] = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0])  # no mover on this map
    priv[3, 11:16] = torch.tensor([-0.1, 0.0, 0.0, 0.0, 1.0])  # 2 m behind: near
    w, near = imitation_weights(priv, TeacherConfig(mover_weight=4.0, mover_radius=10.0))
    assert w.tolist() == [1.0, 5.0, 1.0, 5.0] and near["near_mover"].tolist() == [0.0, 1.0, 0.0, 1.0]
    assert list(near) == ["near_mover"]
    assert imitation_weights(priv, TeacherConfig(mover_weight=4.0, mover_radius=10.5))[0].tolist() == [5, 5, 1, 5]


def test_near_obstacle_by_hand_leaves_the_target_out() -> None:
    """8 rays, 45° apart (ray 0 ahead, counter-clockwise), range 20 m, radius 5 m. The target's sector is
    atan(2.1 / d) + 45° either side of its bearing."""
    from csaot_dist.env.truth import PRIVILEGED_DIM
    from csaot_dist.ppo.terms import imitation_weights, near_obstacle

    priv = torch.zeros(5, PRIVILEGED_DIM)
    scan = torch.ones(5, 8)
    priv[0, :2] = torch.tensor([0.3, 0.0])  # target 6 m ahead...
    scan[0, 0] = 6.0 / 20  # ...its own return: not an obstacle
    priv[1, :2] = torch.tensor([0.3, 0.0])
    scan[1, 0], scan[1, 2] = 6.0 / 20, 3.0 / 20  # and a wall 3 m to the left (ray 2, 90°): near
    priv[2, :2] = torch.tensor([0.0, 0.15])  # target 3 m to the left: sector 90° ± (35° + 45°)...
    scan[2, 1], scan[2, 3] = 2.0 / 20, 2.5 / 20  # ...holds rays 1-3 (45°-135°): nothing near
    priv[3, :2] = torch.tensor([0.0, 0.15])
    scan[3, 0] = 4.9 / 20  # ray 0 ahead, 90° from the target, outside its sector: near
    priv[4, :2] = torch.tensor([0.3, 0.0])
    scan[4, 4] = 5.1 / 20  # behind, but beyond the radius
    assert near_obstacle(priv, scan, 20.0, 5.0).tolist() == [0.0, 1.0, 0.0, 1.0, 0.0]
    t = TeacherConfig(mover_weight=2.0, mover_radius=10.0, obstacle_weight=3.0, obstacle_radius=5.0)
    priv[1, 11:16] = torch.tensor([0.1, 0.0, 0.0, 0.0, 1.0])  # and a mover 2 m ahead on row 1
    w, near = imitation_weights(priv, t, scan, 20.0)
    assert w.tolist() == [1.0, 6.0, 1.0, 4.0, 1.0] and sorted(near) == ["near_mover", "near_obstacle"]


def test_obstacle_weight_needs_the_lidar_input_and_weights_the_imitation() -> None:
    teacher = {"enabled": True, "coef": 1.0, "decay_steps": None, "obstacle_weight": 3.0, "obstacle_radius": 5.0}
    with pytest.raises(ConfigError, match=r"agents\.teacher\.obstacle_weight > 0 needs agents\.lidar_input=true"):
        _single_gt(teacher)
    base = small_config(target_kl=None, epochs=1, minibatches=1).model_dump()
    base["agents"].update(method="single-gt", lidar_input=True, teacher=teacher)
    base["env"].update(lidar_observation=True, lidar_rays=8)
    cfg = config_from_dict(base)
    learner = PPOLearner("navigation", cfg)
    assert learner.agent.lidar_slice == slice(0, 8)
    frags = _labelled(_single_gt(), 2, (0.3, -0.35))  # collected without a scan; the scans are set below
    rng = np.random.default_rng(0)
    for i, f in enumerate(frags):
        near = rng.random(f.length) < 0.3
        f.privileged[:, :2] = [0.3, 0.0]  # the target 6 m ahead, its return on ray 0
        scan = np.ones((f.length, 8), np.float32)
        scan[:, 0] = 0.3
        scan[near, 6] = 0.1  # 2 m to the right (270°)
        frags[i] = Fragment(**{**f.__dict__, "extra": scan})
        f = frags[i]
        f.teacher[:] = rng.uniform(-0.5, 0.5, f.teacher.shape)
    num = den = 0.0
    for f in frags:
        err = (((_mean_action(learner, f) - f.teacher) / 0.5) ** 2).sum(-1)
        w = np.where(f.extra[:, 6] < 0.25, 4.0, 1.0)
        num, den = num + float((w * err).sum()), den + float(w.sum())
    m = learner.update(frags)
    assert m["teacher_loss"] == pytest.approx(num / den, rel=1e-5)
    assert m["teacher_near_obstacle"] == pytest.approx(np.mean(np.concatenate([f.extra[:, 6] < 0.25 for f in frags])))
    assert "teacher_near_mover" not in m


def test_mover_weight_makes_imitation_a_weighted_mean() -> None:
    """One epoch, one minibatch: the reported imitation loss is that of the weights before the step, so it
    must equal the weighted mean computed here from the agent's own means."""
    teacher = {"enabled": True, "coef": 1.0, "decay_steps": None, "mover_weight": 3.0, "mover_radius": 8.0}
    cfg = _single_gt(teacher, target_kl=None, epochs=1, minibatches=1)
    learner = PPOLearner("navigation", cfg)
    frags = _labelled(cfg, 2, (0.3, -0.35))
    rng = np.random.default_rng(0)
    for f in frags:
        f.privileged[:, 11:16] = 0.0
        near = rng.random(f.length) < 0.3
        f.privileged[near, 11:16] = [0.1, 0.1, 0.0, 0.0, 1.0]  # 2.8 m away
        f.teacher[:] = rng.uniform(-0.5, 0.5, f.teacher.shape)
    num = den = 0.0
    for f in frags:
        err = (((_mean_action(learner, f) - f.teacher) / 0.5) ** 2).sum(-1)
        w = np.where(f.privileged[:, 15] > 0.5, 4.0, 1.0)
        num, den = num + float((w * err).sum()), den + float(w.sum())
    m = learner.update(frags)
    assert m["teacher_loss"] == pytest.approx(num / den, rel=1e-5)
    near_share = np.mean(np.concatenate([f.privileged[:, 15] for f in frags]))
    assert m["teacher_near_mover"] == pytest.approx(near_share)
    plain = PPOLearner(
        "navigation", _single_gt({**teacher, "mover_weight": 0.0}, target_kl=None, epochs=1, minibatches=1)
    )
    assert "teacher_near_mover" not in plain.update(frags)


def test_mover_aux_is_a_gt_switch_whose_head_learns_the_movers_state() -> None:
    with pytest.raises(ConfigError, match=r"agents\.mover_aux > 0 need method csaot-gt"):
        config_from_dict({"agents": {"method": "csaot", "mover_aux": 1.0}})
    cfg = _single_gt(target_kl=None, epochs=1, minibatches=1)
    cfg = config_from_dict({**cfg.model_dump(), "agents": {**cfg.agents.model_dump(), "mover_aux": 2.0}})
    learner = PPOLearner("navigation", cfg)
    assert "mover_head.weight" in learner.agent.role_weights()  # it travels with the role's weights
    frags = _fragments(cfg, "navigation", 3)
    state = np.array([0.2, -0.1, 0.3, 0.0, 1.0], np.float32)  # a mover 4 m ahead, 2 m right, crossing
    for f in frags:
        f.privileged[:, 11:16] = state
    # One epoch, one minibatch: the reported loss is the one before the step, computed here by hand.
    num = den = 0.0
    with torch.no_grad():
        for f in frags:
            out = _evaluate(learner, f)
            err = ((learner.agent.mover_head(out.core)[0].numpy() - state) ** 2).sum(-1)
            num, den = num + float(err.sum()), den + len(err)
    losses = [learner.update(frags)["mover_aux_loss"] for _ in range(40)]
    assert losses[0] == pytest.approx(num / den, rel=1e-4)
    assert losses[-1] < 0.2 * losses[0], (losses[0], losses[-1])
    assert "mover_aux_loss" not in PPOLearner("navigation", _single_gt(target_kl=None)).update(frags)


def test_the_imitation_set_is_a_ring_of_whole_fragments() -> None:
    """agents.teacher.aggregate: the set keeps the last N fragments of the batches, each as it came (labels,
    stored state, starts), shorter ones padded as the learner pads them, and draws whole fragments."""
    from csaot_dist.ppo.dagger import ImitationSet

    cfg = _single_gt({"enabled": True})
    learner = PPOLearner("navigation", cfg)
    frags = _labelled(cfg, 5, (0.1, 0.2))
    for i, f in enumerate(frags):
        f.h0[:] = i  # a marker per fragment
        f.teacher[:] = i / 10
    short = Fragment(
        **{
            k: (v[:5] if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == frags[4].length else v)
            for k, v in frags[4].__dict__.items()
        }
    )
    s = ImitationSet(3, learner.device)
    s.add(learner._batch(frags[:2]))
    assert s.size == 2
    s.add(learner._batch(frags[2:4]))
    assert s.size == 3
    drawn = s.sample(3, np.random.default_rng(0))
    assert sorted(drawn["h0"][:, 0].tolist()) == [1.0, 2.0, 3.0]  # fragment 0 was overwritten by 3
    for row in range(3):
        i = int(drawn["h0"][row, 0])
        np.testing.assert_array_equal(drawn["teacher"][row].numpy(), frags[i].teacher)
        np.testing.assert_array_equal(drawn["start"][row].numpy(), frags[i].start)
        assert drawn["mask"][row].all()
    s.add(learner._batch([short]))  # 5 of 16 steps: padding as in the learner's batches
    newest = s.sample(3, np.random.default_rng(1))
    row = int(np.nonzero(newest["h0"][:, 0].numpy() == 4.0)[0][0])
    assert newest["mask"][row].tolist() == [True] * 5 + [False] * (frags[4].length - 5)
    assert newest["start"][row, 5:].all() and not newest["teacher"][row, 5:].any()
    with pytest.raises(ValueError, match="empty imitation set"):
        ImitationSet(2, learner.device).sample(1, np.random.default_rng(0))


def test_dagger_aggregate_keeps_imitating_earlier_states() -> None:
    """With the aggregated set, states labelled only in an early batch are still imitated after later
    batches of other states; without it the later batches alone move the policy."""
    with pytest.raises(ConfigError, match="agents.teacher.aggregate > 0 needs agents.teacher.enabled=true"):
        config_from_dict({"agents": {"method": "single-gt", "teacher": {"aggregate": 4}}})
    teacher = {"enabled": True, "coef": 2.0, "decay_steps": None}
    early = (0.3, -0.35)

    def gap_after(aggregate: int) -> tuple[float, dict]:
        cfg = _single_gt(
            {**teacher, "aggregate": aggregate, "aggregate_minibatches": 4, "aggregate_fragments": 4}, target_kl=None
        )
        learner = PPOLearner("navigation", cfg)
        first = _labelled(cfg, 4, early)
        for f in first:
            f.vec[:] = 1.0  # states that the later ones are told apart from
        learner.update(first)
        for _ in range(12):  # other states, labelled otherwise
            later = [
                Fragment(**{**f.__dict__, "teacher": -f.teacher, "vec": -np.ones_like(f.vec)})
                for f in _labelled(cfg, 4, early)
            ]
            m = learner.update(later)
        return float(np.abs(_mean_action(learner, first[0]) - early).mean()), m

    with_set, m = gap_after(64)
    without, plain = gap_after(0)
    assert m["dagger_size"] == 52 and 0 <= m["dagger_steer_agreement"] <= 1 and m["dagger_loss"] >= 0
    assert "dagger_loss" not in plain
    assert with_set < 0.5 * without, (with_set, without)  # measured 0.014 against 0.048


@pytest.mark.parametrize("method", ["csaot-gt", "single-gt"])
def test_mover_input_diagnostic_reads_the_privileged_mover_state_at_acting_and_evaluation(method) -> None:
    """agents.mover_input: navigation's extra ends with the privileged nearest-mover state, which changes its
    action; acting without the privileged vector is refused by name; the evaluation episode passes it."""
    from csaot_dist.agents import build_policy
    from csaot_dist.env.truth import MOVER_STATE, PRIVILEGED_DIM
    from csaot_dist.evaluate.baselines import BlindPolicy
    from csaot_dist.evaluate.evaluate import run_episode
    from csaot_dist.runtime.method_env import MethodEnv

    with pytest.raises(ConfigError, match=r"agents\.mover_input=true need method csaot-gt"):
        config_from_dict({"agents": {"method": "csaot", "mover_input": True}})
    base = small_config()
    cfg = config_from_dict(
        {
            **base.model_dump(),
            "env": {**base.env.model_dump(), "map": "Complex"},
            "agents": {**base.agents.model_dump(), "method": method, "mover_input": True},
        }
    )
    policy = build_policy(cfg.agents, cfg.env)
    assert policy.reads_privileged and policy.agents["navigation"].extra_dim == (13 if method == "csaot-gt" else 5)
    env = MethodEnv(cfg, "Complex")
    try:
        obs, _ = env.reset(0)
        with pytest.raises(ValueError, match="agents.mover_input"):
            policy.act(obs, None, start=True)
        priv = np.zeros(PRIVILEGED_DIM, np.float32)
        near = priv.copy()
        near[MOVER_STATE] = [0.2, -0.1, 0.3, 0.0, 1.0]
        a = policy.act(obs, None, start=True, deterministic=True, privileged=priv)
        b = policy.act(obs, None, start=True, deterministic=True, privileged=near)
        np.testing.assert_array_equal(b.extra["navigation"][-5:], near[MOVER_STATE])
        assert not np.array_equal(a.actions["navigation"], b.actions["navigation"])
        assert run_episode(policy, env, 3).length >= 1  # the evaluation's episode gives it the state
        assert run_episode(BlindPolicy(policy), env, 3).length >= 1  # and so does the blind control's
    finally:
        env.close()
    plain = build_policy(small_config().agents, small_config().env)
    assert not plain.reads_privileged


@pytest.mark.parametrize("loss", ["mse", "l1", "nll"])
def test_imitation_loss_kinds_by_hand(loss) -> None:
    """One epoch, one minibatch: the reported imitation term is that of the weights before the step; here it is
    recomputed from the agent's own Beta (mean, or the log-density written out with lgamma)."""
    from math import lgamma

    cfg = _single_gt(
        {"enabled": True, "coef": 1.0, "decay_steps": None, "loss": loss},
        {"navigation_margin": 0.1},
        target_kl=None,
        epochs=1,
        minibatches=1,
    )
    learner = PPOLearner("navigation", cfg)
    frags = _labelled(cfg, 2, (0.0, 0.0))
    rng = np.random.default_rng(1)
    for f in frags:
        f.teacher[:] = rng.uniform(-0.5, 0.5, f.teacher.shape)
        f.teacher[::5, 1] = 0.5  # full lock, inside the widened box
    lo, hi = -0.6, 0.6
    per_step = []
    for f in frags:
        out = _evaluate(learner, f)
        mean, a, b = (t[0].double().numpy() for t in (out.mean, out.alpha, out.beta))
        if loss == "mse":
            per_step.append((((mean - f.teacher) / 0.5) ** 2).sum(-1))
        elif loss == "l1":
            per_step.append((np.abs(mean - f.teacher) / 0.5).sum(-1))
        else:
            x = (f.teacher - lo) / (hi - lo)
            lbeta = np.vectorize(lambda p, q: lgamma(p) + lgamma(q) - lgamma(p + q))(a, b)
            logpdf = (a - 1) * np.log(x) + (b - 1) * np.log1p(-x) - lbeta - np.log(hi - lo)
            per_step.append(-logpdf.sum(-1))
    m = learner.update(frags)
    assert m["teacher_loss"] == pytest.approx(float(np.concatenate(per_step).mean()), rel=1e-4)


def test_nll_imitation_needs_a_widened_box() -> None:
    with pytest.raises(ConfigError, match="navigation_margin"):
        _single_gt({"enabled": True, "loss": "nll"})
    with pytest.raises(ConfigError, match="loss"):
        _single_gt({"enabled": True, "loss": "huber"})


def test_lidar_input_reaches_navigation_only_and_trains() -> None:
    """``agents.lidar_input``: navigation's extra ends with the observed LIDAR scan (the first layer's agents
    and the paper-faithful methods never read it); a real worker's fragments train with it."""
    from csaot_dist.agents import build_policy
    from csaot_dist.env.tracking_env import TrackingEnv
    from csaot_dist.runtime.sampler import Sampler

    base = small_config()
    data = {
        **base.model_dump(),
        "env": {**base.env.model_dump(), "lidar_observation": True, "lidar_rays": 12},
        "agents": {**base.agents.model_dump(), "method": "csaot-gt", "lidar_input": True},
    }
    cfg = config_from_dict(data)
    policy = build_policy(cfg.agents, cfg.env)
    assert policy.agents["navigation"].extra_dim == 8 + 12
    assert all(policy.agents[r].extra_dim == 0 for r in ("detection", "movement", "obstacle"))
    env = TrackingEnv(cfg.env.map, cfg.env)
    obs, _ = env.reset(seed=0)
    out = policy.act(obs, None, True)
    np.testing.assert_array_equal(out.extra["navigation"][-12:], obs["lidar"])
    with pytest.raises(ValueError, match="no 'lidar'"):
        policy.act({k: v for k, v in obs.items() if k != "lidar"}, None, True)
    env.close()

    sampler = Sampler(config_from_dict({**data, "runtime": {"envs_per_worker": 1, "fragment_length": 8}}), "w0", seed=0)
    frags = [f for f in sampler.sample().fragments if f.role == "navigation"]
    sampler.close()
    assert frags and all(f.extra.shape[1] == 20 for f in frags)
    learner = PPOLearner("navigation", cfg)
    before = [p.detach().clone() for p in learner.agent.parameters()]
    m = learner.update(frags * cfg.ppo.batch_fragments)
    assert np.isfinite(m["policy_loss"]) and any(
        not torch.equal(a, b) for a, b in zip(before, learner.agent.parameters())
    )

    with pytest.raises(ConfigError, match=r"agents\.lidar_input=true needs method csaot-gt"):
        config_from_dict({**data, "agents": {**data["agents"], "method": "csaot"}})
    with pytest.raises(ConfigError, match=r"env\.lidar_observation=true"):
        config_from_dict({**data, "env": {**data["env"], "lidar_observation": False}})

    # env.lidar_rate: the scan's change follows the scan in navigation's extra.
    rated = config_from_dict({**data, "env": {**data["env"], "lidar_rate": True}})
    policy = build_policy(rated.agents, rated.env)
    assert policy.agents["navigation"].extra_dim == 8 + 12 + 12
    env = TrackingEnv(rated.env.map, rated.env)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.array([0.5, 0.3], np.float32))
    out = policy.act(obs, None, True)
    np.testing.assert_array_equal(out.extra["navigation"][-24:-12], obs["lidar"])
    np.testing.assert_array_equal(out.extra["navigation"][-12:], obs["lidar_rate"])
    with pytest.raises(ValueError, match="no 'lidar_rate'"):
        policy.act({k: v for k, v in obs.items() if k != "lidar_rate"}, None, True)
    env.close()


def test_near_obstacle_on_the_envs_own_scans_sees_the_block_and_never_the_target() -> None:
    """A FollowTarget episode on SingleTurn, whose one obstacle is the 14.5 x 21.5 m block inside its
    turn: with the radius 1 m beyond the target's distance (its car always within it, on the scan's rays
    towards it), a step is near exactly where the block is within the radius (0.5 m either side left out,
    the rays' 10° spacing)."""
    from csaot_dist.env.tracking_env import TrackingEnv
    from csaot_dist.env.truth import privileged_vector
    from csaot_dist.ppo.terms import near_obstacle

    env = TrackingEnv("SingleTurn", frame_size=(16, 16), lidar_observation=True)
    obs, info = env.reset(seed=0)
    driver, done, seen = FollowTarget(distance=6.0), False, {True: 0, False: 0}
    while not done:
        x, y, _ = info["tracker_pose"]
        block = float(np.hypot(max(-x, 0.0, x - 14.5), max(4.5 - y, 0.0, y - 26.0)))
        radius = float(info["target_distance"]) + 1.0
        assert obs["lidar"].min() * env.config.lidar_range < radius  # the target's return at least
        priv = torch.from_numpy(privileged_vector(info, env.config.lidar_range, 15))[None]
        near = near_obstacle(priv, torch.from_numpy(obs["lidar"])[None], env.config.lidar_range, radius).item()
        if abs(block - radius) > 0.5:
            assert near == float(block < radius), (block, radius, info["episode_length"])
            seen[block < radius] += 1
        obs, _, terminated, truncated, info = env.step(driver.act(obs, info))
        done = terminated or truncated
    env.close()
    assert seen[True] >= 5 and seen[False] >= 1, seen


# ------------------------------------------------------------------------------ evasion weight
def test_evasion_weight_needs_a_corner_teacher_that_knows_the_movers() -> None:
    with pytest.raises(ConfigError, match=r"agents\.teacher\.evasion_weight != 0 needs agents\.teacher\.kind=corner"):
        _drive_config(0.0, evasion_weight=3.0)  # follow-target
    with pytest.raises(ConfigError, match=r"movers other than none.*movers 'none'"):
        _drive_config(0.0, kind="corner", movers="none", evasion_weight=3.0)
    assert _drive_config(0.0, kind="corner", evasion_weight=3.0).agents.teacher.evasion_gap == 0.2


def test_evasion_weights_by_hand() -> None:
    from csaot_dist.env.truth import PRIVILEGED_DIM
    from csaot_dist.ppo.terms import imitation_weights

    priv = torch.zeros(4, PRIVILEGED_DIM)
    gap = torch.tensor([0.0, 0.19, 0.21, 1.0])  # above evasion_gap (0.2) counts
    w, near = imitation_weights(priv, TeacherConfig(kind="corner", evasion_weight=4.0), gap=gap)
    assert w.tolist() == [1.0, 1.0, 5.0, 5.0] and list(near) == ["evasion"]
    priv[3, 11:16] = torch.tensor([0.1, 0.0, 0.0, 0.0, 1.0])  # a mover 2 m ahead on the last row too
    w, near = imitation_weights(
        priv, TeacherConfig(kind="corner", evasion_weight=4.0, evasion_gap=0.5, mover_weight=2.0), gap=gap
    )
    assert w.tolist() == [1.0, 1.0, 1.0, 7.0] and sorted(near) == ["evasion", "near_mover"]
    # negative: a share of what the step would weigh (mover_weight's included); -1 leaves the evasions to PPO
    w, _ = imitation_weights(
        priv, TeacherConfig(kind="corner", evasion_weight=-0.5, evasion_gap=0.5, mover_weight=2.0), gap=gap
    )
    assert w.tolist() == [1.0, 1.0, 1.0, 1.5]
    w, _ = imitation_weights(priv, TeacherConfig(kind="corner", evasion_weight=-1.0), gap=gap)
    assert w.tolist() == [1.0, 1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="evasion_weight"):
        TeacherConfig(kind="corner", evasion_weight=-1.5)


@pytest.mark.parametrize("weight", [3.0, -1.0])
def test_evasion_weight_makes_imitation_a_weighted_mean_on_the_gap(weight: float) -> None:
    """One epoch, one minibatch: the reported imitation loss is the mean weighted 1 + evasion_weight on the steps
    whose ``teacher_gap`` exceeds ``evasion_gap`` (-1: those steps left out), computed here from the agent's own
    means."""
    teacher = {"enabled": True, "kind": "corner", "coef": 1.0, "decay_steps": None, "evasion_weight": weight}
    cfg = _single_gt(teacher, target_kl=None, epochs=1, minibatches=1)
    learner = PPOLearner("navigation", cfg)
    rng = np.random.default_rng(1)
    frags = [
        Fragment(**{**f.__dict__, "teacher_gap": (rng.random(f.length) < 0.25).astype(np.float32) * 0.6})
        for f in _labelled(cfg, 2, (0.3, -0.35))
    ]
    for f in frags:
        f.teacher[:] = rng.uniform(-0.5, 0.5, f.teacher.shape)
    num = den = 0.0
    for f in frags:
        err = (((_mean_action(learner, f) - f.teacher) / 0.5) ** 2).sum(-1)
        w = np.where(f.teacher_gap > 0.2, 1.0 + weight, 1.0)
        num, den = num + float((w * err).sum()), den + float(w.sum())
    m = learner.update(frags)
    assert m["teacher_loss"] == pytest.approx(num / den, rel=1e-5)
    assert m["teacher_evasion"] == pytest.approx(np.mean(np.concatenate([f.teacher_gap > 0.2 for f in frags])))


def _complex_corner_config(**teacher: object):
    # Every episode starts shortly before a crossing mover, so that the movers matter early; the teacher drives.
    start = {"probability": 1.0, "max_fraction": 0.9, "gap": 6.0, "encounter": 1.0}
    return _drive_config(1.0, {"map": "Complex", "route_start": start}, kind="corner", **teacher)


def test_the_sampler_measures_each_label_against_a_mover_blind_twin() -> None:
    """evasion_weight: every labelled step carries |label - the mover-blind twin's label| (largest over the action),
    which on Complex's encounter starts is above evasion_gap on some steps and 0 on most; the labels and the
    trajectories are those of the sampler without the twin (it steers nothing); off, the gap is 0 everywhere."""
    from csaot_dist.env.corner_follower import CornerFollower
    from csaot_dist.runtime.sampler import Sampler

    twin = Sampler(_complex_corner_config(evasion_weight=3.0), "w0", seed=2)
    plain = Sampler(_complex_corner_config(), "w0", seed=2)
    assert all(s.evasion and isinstance(s.teacher, CornerFollower) for s in twin.slots)
    assert all(s.teacher.movers == "known" for s in twin.slots)
    gaps = []
    for _ in range(12):  # encounters start a few steps in; 12 windows of 2 x 24 steps hold several
        a, b = twin.sample(), plain.sample()
        for fa, fb in zip(a.fragments, b.fragments, strict=True):
            np.testing.assert_array_equal(fa.action, fb.action)
            np.testing.assert_array_equal(fa.teacher, fb.teacher)
            assert not fb.teacher_gap.any()
            assert fa.teacher_gap.min() >= 0 and fa.teacher_gap.max() <= 1.0 + 1e-6  # actions range over +-0.5
        gaps.append(np.concatenate([f.teacher_gap for f in a.fragments if f.role == "navigation"]))
        if (np.concatenate(gaps) > 0.2).any():
            break
    gap = np.concatenate(gaps)
    assert (gap > 0.2).any(), "no step where the movers changed the label"
    assert np.median(gap) < 0.05  # most steps: the movers change nothing
    twin.close()
    plain.close()


def test_the_teacher_takes_over_the_evasion_steps_and_those_episodes_are_not_reported() -> None:
    """takeover=1: in the episodes the student drives, exactly the evasion steps (label parting from the mover-blind
    twin's by more than evasion_gap) execute the teacher's label and are flagged as driven (PPO skips them), every
    other step is the student's; the episodes are not reported as the student's. takeover=0 with the same twin: no
    step is driven."""
    from csaot_dist.runtime.sampler import Sampler

    def run(takeover: float, **teacher: object):
        # drive 0: the student drives every episode (encounter starts: a mover within the first steps)
        start = {"probability": 1.0, "max_fraction": 0.9, "gap": 6.0, "encounter": 1.0}
        cfg = _drive_config(0.0, {"map": "Complex", "route_start": start}, kind="corner", takeover=takeover, **teacher)
        sampler = Sampler(cfg, "w0", seed=2)
        assert all(slot.evasion for slot in sampler.slots)  # takeover alone labels the mover-blind plan too
        frags, episodes = [], []
        for _ in range(12):
            batch = sampler.sample()
            frags += [f for f in batch.fragments if f.role == "navigation"]
            episodes += batch.episodes
            if takeover and any((f.teacher_gap > 0.2).any() for f in frags) and any(f.done.any() for f in frags):
                break
        sampler.close()
        return frags, episodes

    frags, episodes = run(1.0)
    evasion = np.concatenate([f.teacher_gap > 0.2 for f in frags])
    drove = np.concatenate([f.teacher_drove for f in frags])
    assert evasion.any() and not evasion.all()
    np.testing.assert_array_equal(drove, evasion)
    for f in frags:
        np.testing.assert_array_equal(f.action[f.teacher_drove], f.teacher[f.teacher_drove])
    assert episodes == []  # every episode could be taken over: none is the student's alone
    frags, episodes = run(0.0, evasion_weight=3.0)
    assert (np.concatenate([f.teacher_gap for f in frags]) > 0.2).any()
    assert not np.concatenate([f.teacher_drove for f in frags]).any()
    with pytest.raises(ConfigError, match=r"agents\.teacher\.takeover > 0 needs agents\.teacher\.kind=corner"):
        _drive_config(0.0, takeover=0.5)  # follow-target
