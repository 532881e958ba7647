"""Baseline policies (zero-action, random, follow-target, route-follower), the blind control, and the results table
with bootstrap intervals."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
from mlflow import MlflowClient
from typer.testing import CliRunner

from csaot_dist.cli import app
from csaot_dist.config import load_config
from csaot_dist.evaluate.evaluate import episode_seed


# -------------------------------------------------------------------------- baselines and blind
class _Spy:
    """A policy that records what it is handed and brakes."""

    roles = ("navigation",)

    def __init__(self):
        self.seen = []

    def act(self, obs, state, start, deterministic=False):
        from csaot_dist.agents.policy import ActOutput

        self.seen.append({k: v.copy() for k, v in obs.items()})
        return ActOutput(actions={"navigation": np.array([-0.5, 0.0], np.float32)}, state={})


def _env(map_name="SingleTurn"):
    from csaot_dist.evaluate.baseline_runs import baseline_config
    from csaot_dist.evaluate.evaluate import with_randomization
    from csaot_dist.runtime.method_env import MethodEnv

    cfg = baseline_config(load_config(None, ["env.frame_size=[16,16]"]))
    return MethodEnv(with_randomization(cfg, True), map_name), cfg


def test_blind_policy_hands_the_policy_all_zero_frames():
    from csaot_dist.evaluate.baselines import BlindPolicy
    from csaot_dist.evaluate.evaluate import run_episode

    spy = _Spy()
    blind = BlindPolicy(spy)
    assert blind.roles == spy.roles
    obs = {
        "frame": np.full((16, 16, 3), 200, np.uint8),
        "speed": np.array([3.0], np.float32),
        "acceleration": np.zeros(1, np.float32),
        "steering": np.zeros(1, np.float32),
    }
    blind.act(obs, None, True)
    got = spy.seen[-1]
    assert got["frame"].shape == (16, 16, 3) and got["frame"].dtype == np.uint8 and not got["frame"].any()
    assert got["speed"][0] == 3.0 and obs["frame"].min() == 200  # the rest passes, the caller's obs is untouched
    env, _ = _env()
    try:
        ep = run_episode(blind, env, episode_seed(0, 0))
    finally:
        env.close()
    assert len(spy.seen) == 1 + ep.length and all(not o["frame"].any() for o in spy.seen)


def test_baselines_act_in_the_navigation_box_and_follow_target_reads_info():
    from csaot_dist.env.maps import load_map
    from csaot_dist.evaluate.baselines import FollowTargetPolicy, RandomAction, ZeroAction, make_baseline
    from csaot_dist.evaluate.evaluate import run_episode

    obs = {"frame": np.zeros((8, 8, 3), np.uint8), "speed": np.array([3.0], np.float32)}
    assert np.array_equal(ZeroAction().act(obs, None, True).actions["navigation"], [0.0, 0.0])
    first = [RandomAction(3).act(obs, None, True).actions["navigation"] for _ in range(2)]
    assert np.array_equal(*first)  # seeded
    r = RandomAction(5)
    many = np.array([r.act(obs, None, False).actions["navigation"] for _ in range(500)])
    assert many.dtype == np.float32 and many.min() >= -0.5 and many.max() <= 0.5 and many.std() > 0.2
    with pytest.raises(ValueError, match="follow-target reads the ground truth"):
        FollowTargetPolicy().act(obs, None, True)
    with pytest.raises(ValueError, match="route-follower reads the ground truth"):
        make_baseline("route-follower", load_map("SingleTurn")).act(obs, None, True)
    assert make_baseline("follow-target", load_map("SharpLoop")).driver.distance == 7.0
    env, cfg = _env()
    try:
        ep = run_episode(make_baseline("follow-target", env.spec, cfg.env.control_period), env, episode_seed(0, 1))
    finally:
        env.close()
    assert ep.length == 15 and not ep.collision and ep.iou is None


def test_cli_baselines_log_a_run_per_baseline(mlflow_store):
    out = CliRunner().invoke(
        app,
        [
            "baselines",
            "--maps",
            "SingleTurn",
            "-n",
            "2",
            "--set",
            "env.frame_size=[16,16]",
            "--uri",
            mlflow_store,
            "--no-progress",
        ],
    )
    assert out.exit_code == 0, out.output
    assert "| zero-action |" in out.output and "| follow-target | 15.0 [15.0, 15.0] / 15 | 100% |" in out.output
    assert "| route-follower | 15.0 [15.0, 15.0] / 15 | 100% |" in out.output
    assert "| corner-follower | 15.0 [15.0, 15.0] / 15 | 100% |" in out.output
    client = MlflowClient(mlflow_store)
    runs = client.search_runs([client.get_experiment_by_name("baselines").experiment_id])
    parent = next(r for r in runs if r.data.tags["csaot.kind"] == "baselines")
    kids = {r.data.tags["method"]: r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id}
    assert set(kids) == {"zero-action", "random", "follow-target", "route-follower", "corner-follower"}
    for r in kids.values():
        assert r.data.tags["paper_faithful"] == "n/a" and r.data.tags["csaot.kind"] == "eval"
        assert r.data.params["env.frame_size"] == "[16, 16]" and r.data.params["eval.randomize.start_along"] == "2.0"
        assert "eval/SingleTurn/episode_length_mean" in r.data.metrics
    assert kids["follow-target"].data.metrics["eval/SingleTurn/success_rate"] == 1.0
    bad = CliRunner().invoke(app, ["baselines", "--only", "oracle", "--uri", mlflow_store, "--no-progress"])
    assert bad.exit_code == 2 and "unknown baseline(s) oracle" in bad.output


# ---------------------------------------------------------------------------------------- tables
def test_bootstrap_ci_hand_computed_cases():
    from csaot_dist.evaluate.tables import bootstrap_ci, seed_means_ci

    assert bootstrap_ci([7.0] * 20) == (7.0, 7.0)  # all equal: zero width
    assert bootstrap_ci([3.0]) == (3.0, 3.0)
    # [0, 1]: a resample's mean is 0, 0.5 or 1 with probability 1/4, 1/2, 1/4: the 2.5 % and 97.5 %
    # quantiles are 0 and 1.
    assert bootstrap_ci([0.0, 1.0]) == (0.0, 1.0)
    # [0, 0, 0, 1]: the resample mean is k/4 with k ~ Binomial(4, 1/4); P(k = 0) = 81/256 > 2.5 %,
    # P(k <= 2) = 243/256 = 94.9 % < 97.5 % <= P(k <= 3) = 255/256: the interval is [0, 0.75].
    assert bootstrap_ci([0, 0, 0, 1]) == (0.0, 0.75)
    lo, hi = bootstrap_ci(np.arange(20.0), seed=1)
    assert (lo, hi) == bootstrap_ci(np.arange(20.0), seed=1)  # seeded
    # the normal approximation: mean 9.5 ± 1.96 · 5.77 / sqrt(20) = 9.5 ± 2.53
    assert lo == pytest.approx(9.5 - 2.53, abs=0.3) and hi == pytest.approx(9.5 + 2.53, abs=0.3)
    # 50 %: P(k = 0) > 25 % and P(k <= 1) = 189/256 = 73.8 % < 75 % <= P(k <= 2): [0, 0.5].
    assert bootstrap_ci([0, 0, 0, 1], confidence=0.5) == (0.0, 0.5)
    # Per-seed means [1, 3] (each seed's episodes averaged first): mean 2, CI [1, 3] as for [0, 1].
    assert seed_means_ci({0: [1.0, 1.0, 1.0], 1: [3.0]}) == (2.0, 1.0, 3.0)
    with pytest.raises(ValueError):
        bootstrap_ci([])


def test_results_table_rows_are_methods_and_columns_maps():
    from csaot_dist.evaluate.results_table import method_label, results_table
    from csaot_dist.evaluate.tables import EpisodeResult, full_length_rate

    def eps(m, lengths, max_len):
        return [EpisodeResult(m, i, n, -float(n), max_len, False) for i, n in enumerate(lengths)]

    rows = {
        "csaot": eps("SingleTurn", [15, 15, 15, 15], 15) + eps("Complex", [80, 10], 80),
        method_label("csaot", blind=True): eps("SingleTurn", [15, 15, 15, 3], 15),
        "zero-action": eps("SingleTurn", [3, 3], 15),
    }
    assert full_length_rate(rows["csaot (blind)"]) == 0.75
    t = results_table(rows, ["SingleTurn", "Complex"])
    assert list(t.rows) == ["csaot", "csaot (blind)", "zero-action"]
    c = t.rows["csaot (blind)"]["SingleTurn"]
    assert (c.el_mean, c.el_lo, c.el_hi, c.full_length) == (12.0, 6.0, 15.0, 0.75)  # 15 − 12·k/4, k ~ Bin(4, 1/4)
    assert "Complex" not in t.rows["zero-action"]
    md = t.to_markdown().splitlines()
    assert md[2].startswith("| Method | SingleTurn EL [95 % CI] | SingleTurn full-length | SingleTurn CR | Complex EL")
    assert (
        md[4] == "| csaot | 15.0 [15.0, 15.0] / 15 | 100% | -15.0 ± 0.0 | 45.0 [10.0, 80.0] / 80 | 50% | -45.0 ± 35.0 |"
    )
    assert md[6].startswith("| zero-action | 3.0 [3.0, 3.0] / 15 | 0% | -3.0 ± 0.0 | – | – | – |")
    rows_csv = list(csv.DictReader(io.StringIO(t.to_csv())))
    assert len(rows_csv) == 4 and rows_csv[0]["method"] == "csaot" and rows_csv[0]["el_ci_low"] == "15.0000"


# ------------------------------------------------------------- IQM and probability of improvement
def test_iqm_against_hand_computed_values():
    from csaot_dist.evaluate.tables import iqm

    assert iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx((3 + 4 + 5 + 6) / 4)  # the middle half, 100 ignored
    # 3 values: each covers a third; [0.25, 0.75) takes 1/12 of the lowest, all of the middle, 1/12 of the top.
    assert iqm([0.0, 6.0, 12.0]) == pytest.approx((0 * 1 / 12 + 6 * 1 / 3 + 12 * 1 / 12) / 0.5)
    assert iqm([7.0]) == 7.0 and iqm([9.0, 1.0]) == pytest.approx(5.0)
    with pytest.raises(ValueError):
        iqm([])


def test_iqm_ci_resamples_seeds_and_probability_of_improvement_counts_pairs():
    from csaot_dist.evaluate.tables import iqm_ci, probability_of_improvement

    # Pooled: four 9s and eight 15s; the middle six sorted values are one 9 and five 15s.
    point, lo, hi = iqm_ci([[15.0] * 4, [15.0] * 4, [9.0] * 4])
    assert point == pytest.approx(14.0) and lo == pytest.approx(9.0) and hi == pytest.approx(15.0)
    assert iqm_ci([[3.0, 5.0]]) == (4.0, 4.0, 4.0)
    # All 9 pairs of X = (3, 4, 5) against Y = (1, 4, 6): 3>1, 4>1, 5>1, 5>4, 4=4 (half) → 4.5 of 9.
    p, lo, hi = probability_of_improvement([3, 4, 5], [1, 4, 6])
    assert p == pytest.approx(0.5) and 0.0 <= lo <= p <= hi <= 1.0
    assert probability_of_improvement([15, 15, 15], [9, 10, 11])[:3] == (1.0, 1.0, 1.0)


def test_difference_ci_bootstraps_each_method_on_its_own():
    from csaot_dist.evaluate.statistics import difference_ci

    # Constant groups: the difference is exact, and so is every resample's.
    assert difference_ci([15, 15], [9, 9, 9]) == (6.0, 6.0, 6.0)
    # X = (10, 14), Y = (8,): resamples of X take means 10, 12 or 14, so the interval lies in [2, 6] around 4.
    d, lo, hi = difference_ci([10, 14], [8])
    assert d == pytest.approx(4.0) and lo == pytest.approx(2.0) and hi == pytest.approx(6.0)
    with pytest.raises(ValueError, match="at least one run"):
        difference_ci([], [1.0])
