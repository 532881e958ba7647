"""Generated training maps (runtime.procedural_train) and procedural map references: a generalist's variety."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from csaot_dist.config import ConfigError, config_from_dict
from csaot_dist.env.maps import MapError, load_map
from csaot_dist.env.procedural import generate_map, procedural_pool
from csaot_dist.runtime.monitor import Monitor
from csaot_dist.runtime.records import EpisodeRecord


def _cfg(**runtime):
    return config_from_dict(
        {
            "env": {"frame_size": [36, 36], "map": "SingleTurn"},
            "agents": {
                "method": "single-gt",
                "encoder": {"feature_dim": 8},
                "mlp_hidden": 8,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
                "teacher": {"enabled": True, "kind": "route"},
            },
            "runtime": {"envs_per_worker": 1, "fragment_length": 32, **runtime},
        }
    )


def test_a_procedural_reference_is_the_generated_map_and_a_bad_one_says_how_to_write_it():
    assert load_map("procedural:12:0.7") == generate_map(12, 0.7)
    assert load_map("procedural:12") == generate_map(12, 0.5)
    assert load_map("procedural:12:0.7").name == "Procedural-12-0.70"
    for bad in ("procedural:x", "procedural:1:2.0", "procedural:-3", "procedural:1:0.5:9", "procedural:"):
        with pytest.raises(MapError, match="write procedural:SEED or procedural:SEED:DIFFICULTY"):
            load_map(bad)
    with pytest.raises(MapError, match=r"procedural:SEED\[:DIFFICULTY\]"):
        load_map("Nowhere")


def test_the_pool_is_seeded_and_spreads_its_difficulties_over_the_range():
    pool = procedural_pool(20, 500, (0.3, 0.8))
    assert pool == procedural_pool(20, 500, (0.3, 0.8)) and len(set(pool)) == 20
    seeds = [int(r.split(":")[1]) for r in pool]
    levels = np.array([float(r.split(":")[2]) for r in pool])
    assert seeds == list(range(500, 520))
    assert levels.min() >= 0.3 and levels.max() <= 0.8
    # Every tenth of the range holds at least one map (a golden-ratio sequence, not clustered draws).
    assert len(np.unique(np.minimum(((levels - 0.3) / 0.05).astype(int), 9))) == 10
    assert procedural_pool(0, 500, (0.3, 0.8)) == []


def test_config_names_a_bad_difficulty_range():
    with pytest.raises(ConfigError, match=r"runtime\.procedural_train\.difficulty.*0 <= lowest <= highest <= 1"):
        _cfg(procedural_train={"count": 2, "difficulty": [0.9, 0.2]})
    assert list(_cfg(procedural_train={"count": 3, "seed": 7}).runtime.procedural_train.seeds()) == [7, 8, 9]


def test_with_more_maps_than_envs_each_env_draws_its_episodes_map_and_the_teacher_follows():
    from csaot_dist.runtime.sampler import Sampler

    cfg = _cfg(procedural_train={"count": 3, "seed": 900, "difficulty": [0.2, 0.4]})
    s = Sampler(cfg, "w0", seed=4)
    try:
        assert s.maps.drawing and s.maps.names[0] == "SingleTurn" and len(s.maps.names) == 4
        seen, routes_ok = set(), True
        for _ in range(8):
            batch = s.sample()
            seen |= {ep.map for ep in batch.episodes}
            slot = s.slots[0]
            # The route teacher always drives the route of the map the env is on.
            routes_ok &= np.array_equal(slot.teacher.route.points, slot.adapter.spec.target_path().points)
        assert routes_ok
        assert len(seen) >= 3 and any(m.startswith("Procedural-") for m in seen), seen
        # The same seed draws the same sequence of maps.
        again = Sampler(cfg, "w0", seed=4)
        try:
            assert again.slots[0].map_source == Sampler(cfg, "w0", seed=4).slots[0].map_source
        finally:
            again.close()
    finally:
        s.close()


def test_share_sets_how_often_an_episode_plays_a_generated_map():
    from csaot_dist.runtime.sampler import Sampler

    cfg = _cfg(train_maps=["SingleTurn", "SimpleLoop"], procedural_train={"count": 50, "seed": 900, "share": 0.25})
    s = Sampler(cfg, "w0", seed=4)
    try:
        draws = [s.maps.draw(np.random.default_rng(k)) for k in range(4000)]
    finally:
        s.close()
    generated = np.mean([d.startswith("procedural:") for d in draws])
    assert abs(generated - 0.25) < 0.03
    assert abs(draws.count("SingleTurn") / len(draws) - 0.375) < 0.03  # the rest, split evenly


def test_up_to_one_map_per_env_each_env_keeps_its_map():
    from csaot_dist.runtime.sampler import Sampler

    cfg = _cfg(envs_per_worker=2, train_maps=["SingleTurn", "SimpleLoop"])
    s = Sampler(cfg, "w0", seed=4)
    try:
        assert not s.maps.drawing
        for _ in range(3):
            s.sample()
        assert [slot.map_source for slot in s.slots] == ["SingleTurn", "SimpleLoop"]
        assert [slot.adapter.map_name for slot in s.slots] == ["SingleTurn", "SimpleLoop"]
    finally:
        s.close()


def test_generated_training_maps_share_one_set_of_metrics():
    m = Monitor()
    for name, length in (("Procedural-900-0.20", 10), ("Procedural-901-0.40", 20), ("SingleTurn", 15)):
        m.on_episode(
            EpisodeRecord(
                map=name, length=length, cumulative_reward=-1.0, terminated=False, collision=False, worker_id="w0"
            )
        )
    keys = [k for k, _, _ in m.drain_metrics() if k.startswith("train/")]
    assert sorted(set(keys)) == sorted(
        f"train/{n}/{k}"
        for n in ("procedural", "SingleTurn")
        for k in ("episode_length", "cumulative_reward", "collision")
    )
    assert [el for _, el, _ in m.history["procedural"]] == [10.0, 20.0]


def test_preflight_names_the_pool_and_refuses_a_bad_reference():
    from csaot_dist.runtime.preflight import preflight

    cfg = _cfg(procedural_train={"count": 5, "seed": 900, "difficulty": [0.2, 0.4]}, mode="serial")
    assert preflight(cfg) == ["SingleTurn", "procedural[900..904]@0.2-0.4"]
    with pytest.raises(ConfigError, match="runtime.train_maps / env.map: procedural map reference 'procedural:zz'"):
        preflight(_cfg(train_maps=["procedural:zz"], mode="serial"))


def test_generalize_refuses_training_maps_that_are_its_unseen_test_maps():
    from csaot_dist.evaluate import load_generalization_config
    from csaot_dist.evaluate.generalize import cell_config

    shipped = Path(__file__).resolve().parent.parent / "configs" / "generalization.yaml"
    g = load_generalization_config(
        shipped,
        [
            "procedural.seed=1000",
            "procedural.count=4",
            "overrides=[runtime.procedural_train.count=10, runtime.procedural_train.seed=995]",
        ],
    )
    with pytest.raises(ConfigError, match="overlap the unseen test maps' seeds procedural.seed=1000..1003"):
        cell_config(g, "csaot", "SingleTurn", 0, 1.0, None)
    ok = load_generalization_config(
        shipped, ["overrides=[runtime.procedural_train.count=10, runtime.procedural_train.seed=5000]"]
    )
    assert cell_config(ok, "csaot", "SingleTurn", 0, 1.0, None).runtime.procedural_train.count == 10


def test_solvable_procedural_keeps_only_maps_follow_target_tracks_as_written():
    from csaot_dist.config import load_config
    from csaot_dist.evaluate.baseline_runs import baseline_config, baseline_episodes, solvable_procedural
    from csaot_dist.evaluate.evaluate import EvalError, episode_seed, with_randomization

    cfg = load_config(None, ["env.frame_size=[36,36]"])
    refs = solvable_procedural(2, 4000, 0.3, config=cfg)
    assert len(refs) == 2 and all(r.startswith("procedural:") and r.endswith(":0.30") for r in refs)
    checked = with_randomization(baseline_config(cfg), False)
    for ref in refs:
        spec = load_map(ref)
        (ep,) = baseline_episodes("follow-target", checked, spec, [episode_seed(0, 0)], 0)
        assert ep.length == spec.max_episode_length and not ep.collision
    with pytest.raises(EvalError, match="only 0 of seeds 4000..4000 at difficulty 0.3 are solvable by random"):
        solvable_procedural(1, 4000, 0.3, config=cfg, baseline="random", max_tries=1)


def test_corner_teachers_are_built_once_per_map_and_env_and_label_every_step():
    from csaot_dist.env.corner_follower import CornerFollower
    from csaot_dist.runtime.sampler import Sampler

    cfg = _cfg(train_maps=["SingleTurn", "SimpleLoop"], procedural_train={"count": 1, "seed": 900})
    cfg.agents.teacher.kind = "corner"
    s = Sampler(cfg, "w0", seed=4)
    try:
        made = {}
        for _ in range(6):
            batch = s.sample()
            slot = s.slots[0]
            assert isinstance(slot.teacher, CornerFollower)
            assert np.array_equal(slot.teacher.route.points, slot.adapter.spec.target_path().points)
            made.setdefault(slot.map_source, slot.teacher)
            assert made[slot.map_source] is slot.teacher  # the same map's teacher again, not a rebuilt one
            (frag,) = [f for f in batch.fragments if f.role == "navigation"]
            assert (np.abs(frag.teacher).sum(axis=1) > 0).mean() > 0.8 and len(np.unique(frag.teacher, axis=0)) > 3
        assert len(made) >= 2
    finally:
        s.close()
    one_map = _cfg(envs_per_worker=2, train_maps=["Complex"])
    one_map.agents.teacher.kind = "corner"
    two = Sampler(one_map, "w1", seed=4)
    try:
        a, b = two.slots  # two envs on one map: their own teachers over the same obstacle grids
        assert a.map_source == b.map_source == "Complex"
        assert (
            a.teacher is not b.teacher and a.teacher._road is b.teacher._road and a.teacher._static is b.teacher._static
        )
    finally:
        two.close()


def test_the_corner_teacher_can_know_only_the_movers_the_camera_has_shown():
    """agents.teacher.movers (and smooth, accel_smooth, clearance, mover_clearance, evade) reach the sampler's CornerFollower, which reads the env's own info."""
    from csaot_dist.config import ConfigError, config_from_dict
    from csaot_dist.runtime.sampler import Sampler

    cfg = _cfg(envs_per_worker=1, train_maps=["Complex"])
    cfg.agents.teacher.kind, cfg.agents.teacher.movers, cfg.agents.teacher.smooth = "corner", "seen", 0.5
    cfg.agents.teacher.clearance, cfg.agents.teacher.accel_smooth = 1.2, 3.0
    cfg.agents.teacher.mover_clearance, cfg.agents.teacher.evade = 1.5, "speed"
    s = Sampler(cfg, "w2", seed=5)
    try:
        for _ in range(3):
            (frag,) = [f for f in s.sample().fragments if f.role == "navigation"]
            assert (np.abs(frag.teacher).sum(axis=1) > 0).mean() > 0.8
        assert s.slots[0].teacher.movers == "seen" and s.slots[0].teacher.smooth_weight == 0.5
        assert s.slots[0].teacher.clearance == 1.2 and s.slots[0].teacher.accel_smooth_weight == 3.0
        assert s.slots[0].teacher.mover_clearance == 1.5 and s.slots[0].teacher.evade == "speed"
    finally:
        s.close()
    with pytest.raises(ConfigError, match="agents.teacher.movers='seen' needs agents.teacher.kind=corner"):
        config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "movers": "seen"}}})
    with pytest.raises(ConfigError, match="agents.teacher.clearance needs agents.teacher.kind=corner"):
        config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "clearance": 1.2}}})
    with pytest.raises(ConfigError, match="agents.teacher.evade='speed' needs agents.teacher.kind=corner and movers"):
        config_from_dict(
            {
                "agents": {
                    "method": "csaot-gt",
                    "teacher": {"enabled": True, "kind": "corner", "movers": "none", "evade": "speed"},
                }
            }
        )
    with pytest.raises(ConfigError, match="agents.teacher.mover_clearance needs agents.teacher.kind=corner"):
        config_from_dict({"agents": {"method": "csaot-gt", "teacher": {"enabled": True, "mover_clearance": 1.2}}})
