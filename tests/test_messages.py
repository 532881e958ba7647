import numpy as np
import pytest
import torch

from csaot_dist.runtime import messages as msg
from csaot_dist.runtime.monitor import Monitor
from csaot_dist.runtime.records import EpisodeRecord
from csaot_dist.transport.codec import CodecError, decode, encode


def _wire(pair):
    """Through the real codec, as a receiver sees it."""
    return decode(encode(*pair), max_bytes=1 << 24)


def test_episode_round_trip():
    ep = EpisodeRecord(
        map="SingleTurn",
        length=15,
        cumulative_reward=-12.5,
        terminated=False,
        collision=False,
        worker_id="w0-abc",
        role_returns={"detection": 3.0, "navigation": -12.5},
    )
    assert msg.decode_episode(_wire(msg.encode_episode(ep))) == ep


def test_weights_round_trip_and_validation():
    t = {"a.weight": torch.randn(3, 4), "b.bias": torch.zeros(2)}
    role, version, eps, back = msg.decode_weights(_wire(msg.encode_weights("movement", 7, 0.25, t)))
    assert (role, version, eps) == ("movement", 7, 0.25)
    assert all(torch.equal(t[k], back[k]) for k in t)
    arrays, meta = msg.encode_weights("movement", 7, 0.25, t)
    arrays["a.weight"][0, 0] = np.nan
    with pytest.raises(CodecError, match="NaN"):
        msg.decode_weights(_wire((arrays, meta)))


def test_stats_kinds_do_not_mix_and_bad_values_are_rejected():
    m = _wire(msg.encode_scalars("learner", "navigation", {"policy_loss": 0.5, "version": 3}))
    assert msg.decode_scalars(m, "learner") == ("navigation", {"policy_loss": 0.5, "version": 3.0})
    with pytest.raises(CodecError, match="worker"):
        msg.decode_scalars(m, "worker")
    assert msg.decode_steps(_wire(msg.encode_steps("w1", 4, 32))) == ("w1", 4, 32)
    with pytest.raises(CodecError, match="integer"):
        msg.decode_steps(_wire(msg.stats_message("steps/w1", {"seq": 1, "steps": 1.5})))
    with pytest.raises(CodecError, match="map"):
        msg.decode_episode(_wire(msg.stats_message("episode/w1", {"length": 3})))


def test_monitor_counts_steps_once_and_names_metrics():
    mon = Monitor()
    assert mon.on_steps("w0-a", 0, 32) and not mon.on_steps("w0-a", 0, 32)
    assert mon.on_steps("w0-b", 0, 32)  # a restarted worker has a new incarnation id
    assert mon.env_steps == 64
    mon.on_episode(EpisodeRecord("SimpleLoop", 25, 10.0, False, False, "w0-a"))
    mon.on_learner("navigation", {"policy_loss": 0.1})
    keys = {k: v for k, v, _ in mon.drain_metrics()}
    assert keys["train/SimpleLoop/episode_length"] == 25.0
    assert keys["train/SimpleLoop/cumulative_reward"] == 10.0
    assert keys["learner/navigation/policy_loss"] == 0.1
    assert keys["perf/env_steps"] == 64.0
    assert "train/SimpleLoop/episode_length" not in {k for k, _, _ in mon.drain_metrics()}  # drained once


def test_resident_memory_is_reported_for_the_largest_worker():
    from csaot_dist.runtime.records import process_rss_mb

    mine = process_rss_mb()
    assert 10 < mine < 1e6  # this test process: some MiB
    mon = Monitor()
    mon.on_worker("w0-a", {"rss_mb": 300.0, "env_frac": 0.5})
    mon.on_worker("w1-a", {"rss_mb": 410.0, "env_frac": 0.4})
    keys = {k: v for k, v, _ in mon.drain_metrics()}
    assert keys["perf/worker_rss_mb_max"] == 410.0
    # Worker 1 replaced (a new id in the same slot): its figures replace the dead one's, counts add up.
    mon.on_worker("w1-a", {"rss_mb": 420.0, "env_frac": 0.4, "env_errors": 2.0})
    mon.on_worker("w1-b", {"rss_mb": 250.0, "env_frac": 0.6, "env_errors": 1.0})
    keys = {k: v for k, v, _ in mon.drain_metrics()}
    assert keys["perf/worker_rss_mb_max"] == 300.0 and keys["perf/worker_env_frac"] == pytest.approx(0.55)
    assert keys["perf/worker_env_errors"] == 3.0
