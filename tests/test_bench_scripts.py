"""The benchmarks in csaot_dist/bench (``csaot bench``): the bucketing of profiles, a short real worker and
learner profile, the scaling bench's arithmetic, CSV, figure and rate measurement, and a short run of each
other bench; scripts/teacher_labels.py, scripts/student_labels.py and scripts/evasion_fit.py (probes that stay scripts)."""

from __future__ import annotations

import csv
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from csaot_dist.bench import common as bs
from csaot_dist.bench import profile_system as ps
from csaot_dist.bench import scaling

REPO = Path(__file__).resolve().parent.parent

SITE = "/venv/lib/python3.11/site-packages"
CSAOT = "/repo/csaot_dist"


@pytest.mark.parametrize(
    "func, bucket",
    [
        (("~", 0, "<built-in method pybullet.stepSimulation>"), ps.PHYSICS),
        (("~", 0, "<built-in method pybullet.resetBaseVelocity>"), ps.PHYSICS),
        (("~", 0, "<built-in method pybullet.getCameraImage>"), ps.RENDERING),
        (("~", 0, "<built-in method pybullet.computeViewMatrix>"), ps.RENDERING),
        (("~", 0, "<built-in method pybullet.rayTestBatch>"), ps.LIDAR),
        ((f"{CSAOT}/env/camera.py", 40, "capture"), ps.RENDERING),
        ((f"{CSAOT}/env/lidar.py", 20, "scan"), ps.LIDAR),
        ((f"{CSAOT}/env/vehicles.py", 103, "drive"), ps.PHYSICS),
        ((f"{CSAOT}/runtime/method_env.py", 37, "step"), ps.PHYSICS),
        ((f"{CSAOT}/agents/policy.py", 61, "act"), ps.POLICY),
        ((f"{CSAOT}/agents/role_agent.py", 214, "load_role_weights"), ps.ENCODING),
        ((f"{CSAOT}/runtime/sampler.py", 150, "_emit"), ps.ENCODING),
        ((f"{CSAOT}/runtime/sampler.py", 132, "_act"), ps.POLICY),
        ((f"{CSAOT}/runtime/sampler.py", 193, "sample"), ps.OTHER),
        ((f"{CSAOT}/transport/codec.py", 68, "encode"), ps.ENCODING),
        ((f"{CSAOT}/fragment.py", 54, "to_arrays"), ps.ENCODING),
        ((f"{SITE}/safetensors/numpy.py", 10, "save"), ps.ENCODING),
        ((f"{CSAOT}/ppo/learner.py", 85, "update"), ps.PPO),
        ((f"{CSAOT}/ppo/gae.py", 5, "gae"), ps.PPO),
        ((f"{SITE}/torch/optim/adam.py", 347, "_single_tensor_adam"), ps.PPO),
        ((f"{SITE}/torch/autograd/__init__.py", 255, "backward"), ps.PPO),
        (("~", 0, "<method 'run_backward' of 'torch._C._EngineBase' objects>"), ps.PPO),
        ((f"{SITE}/torch/nn/utils/clip_grad.py", 30, "clip_grad_norm_"), ps.PPO),
        # No bucket of their own: they inherit from their callers.
        (("~", 0, "<built-in method torch.conv2d>"), None),
        (("~", 0, "<built-in method numpy.frombuffer>"), None),
        ((f"{SITE}/torch/nn/modules/module.py", 1782, "_call_impl"), None),
        ((f"{SITE}/torch/autograd/grad_mode.py", 80, "__enter__"), None),
    ],
)
def test_classify_known_functions(func, bucket):
    assert ps.classify(func) == bucket


def _entry(tt, ct, callers):
    return (1, 1, tt, ct, callers)


def test_unbucketed_time_is_split_over_callers_and_shares_sum_to_100():
    root = ("harness.py", 1, "main")
    camera = (f"{CSAOT}/env/camera.py", 1, "capture")
    act = (f"{CSAOT}/agents/policy.py", 1, "act")
    learn = (f"{CSAOT}/ppo/learner.py", 1, "update")
    frombuffer = ("~", 0, "<built-in method numpy.frombuffer>")
    call = (f"{SITE}/torch/nn/modules/module.py", 1, "_call_impl")
    fwd = (f"{SITE}/torch/nn/modules/linear.py", 1, "forward")
    stats = {
        root: _entry(0.5, 10.0, {}),
        camera: _entry(1.0, 4.0, {root: (1, 1, 1.0, 4.0)}),
        act: _entry(1.0, 3.0, {root: (1, 1, 1.0, 3.0)}),
        learn: _entry(0.5, 2.5, {root: (1, 1, 0.5, 2.5)}),
        # 3 s own time, 2 s of it under camera.py, 1 s under the agents: 2 s rendering, 1 s policy.
        frombuffer: _entry(3.0, 3.0, {camera: (1, 1, 2.0, 2.0), act: (1, 1, 1.0, 1.0)}),
        # A call cycle (module -> forward -> module), entered from the agents and from PPO alike.
        call: _entry(2.0, 2.0, {act: (1, 1, 0.5, 1.0), learn: (1, 1, 0.5, 1.0), fwd: (1, 1, 1.0, 1.0)}),
        fwd: _entry(1.0, 2.0, {call: (1, 1, 1.0, 2.0)}),
    }
    times = ps.bucket_times(stats)
    assert set(times) == set(ps.BUCKETS)
    total_own = sum(v[2] for v in stats.values())
    assert sum(times.values()) == pytest.approx(total_own)
    assert times[ps.RENDERING] == pytest.approx(1.0 + 2.0)
    assert times[ps.OTHER] == pytest.approx(0.5)  # the unbucketed root
    # The cycle's 3 s split half-half between the agents and PPO; the policy also has its own 1 s + 1 s.
    assert times[ps.POLICY] == pytest.approx(1.0 + 1.0 + 1.5)
    assert times[ps.PPO] == pytest.approx(0.5 + 1.5)
    pct = ps.shares(times)
    assert sum(pct.values()) == pytest.approx(100.0)
    assert ps.shares({b: 0.0 for b in ps.BUCKETS})[ps.OTHER] == 0.0


def test_real_worker_and_learner_profiles_have_their_own_buckets(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = ps.load_cfg(REPO / "configs" / "smoke.yaml", "csaot", ["runtime.fragment_length=8", "ppo.batch_fragments=2"])
    wst, winfo = ps.profile_worker(cfg, 3.0)
    assert winfo["steps"] > 0 and winfo["fragments"] > 0
    assert set(winfo["payloads"]) == {"detection", "movement", "obstacle", "navigation"}
    w = ps.shares(ps.bucket_times(wst.stats))
    assert sum(w.values()) == pytest.approx(100.0)
    for bucket in (ps.PHYSICS, ps.RENDERING, ps.POLICY, ps.ENCODING):
        assert w[bucket] > 0, (bucket, w)
    assert w[ps.PHYSICS] + w[ps.RENDERING] + w[ps.POLICY] > 60, w  # env + inference are the worker's job
    assert w[ps.PPO] < 1, w  # no learning in a worker
    assert "pybullet" in ps.top_table(wst, "tottime", 15)

    lst, linfo = ps.profile_learner(cfg, winfo["payloads"], 2.0)
    assert linfo["updates"] >= 1
    lrn = ps.shares(ps.bucket_times(lst.stats))
    assert lrn[ps.PPO] > 20 and lrn[ps.POLICY] > 0 and lrn[ps.ENCODING] > 0, lrn
    assert lrn[ps.PHYSICS] == lrn[ps.RENDERING] == lrn[ps.LIDAR] == 0.0


def test_scaling_resource_requests_fit_every_node():
    assert bs.resource_requests(1, 4, 2.0) == (0.5, bs.LEARNER_CPUS)
    for workers, learners, cpus, nodes in [
        (4, 4, 2.0, 1),
        (8, 4, 2.0, 1),
        (2, 4, 1.0, 2),
        (4, 4, 1.0, 2),
        (3, 1, 1.0, 2),
    ]:
        w, lc = bs.resource_requests(workers, learners, cpus, nodes)
        per_node = -(-workers // nodes)
        assert 0 < w <= 0.5 and per_node * w + learners * lc <= cpus + 1e-9
    with pytest.raises(ValueError):
        bs.resource_requests(100, 4, 1.0, 1)


def test_run_figures_from_a_runs_final_metrics():
    """Hand-computed: busy cores = sum of update_s x updates/s; dropped share over all roles and reasons."""
    metrics = {
        "perf/worker_inference_frac": 0.3,
        "perf/worker_env_frac": 0.5,
        "perf/worker_transport_frac": 0.02,
        "perf/worker_teacher_frac": 0.1,
        "learner/navigation/update_s": 0.5,
        "learner/navigation/updates_per_s": 1.2,
        "learner/obstacle/update_s": 0.1,
        "learner/obstacle/updates_per_s": 2.0,
        "learner/navigation/accepted": 90.0,
        "learner/obstacle/accepted": 100.0,
        "learner/navigation/dropped_stale": 6.0,
        "learner/obstacle/dropped_queue_full": 4.0,
        "learner/navigation/policy_lag_median": 1.0,
        "learner/obstacle/policy_lag_median": 2.0,
    }
    out = bs.run_figures(metrics)
    assert out == pytest.approx(
        {
            "inference_frac": 0.3,
            "env_frac": 0.5,
            "teacher_frac": 0.1,
            "transport_frac": 0.02,
            "learner_busy": 0.5 * 1.2 + 0.1 * 2.0,
            "dropped_frac": 10 / 200,
            "policy_lag_median": 2.0,
        }
    )
    assert bs.run_figures({}) == {}  # a run that logged nothing gives no figures, not zeros


def test_scaling_efficiency_and_bend():
    eff = scaling.efficiencies({1: 100.0, 2: 200.0, 3: 210.0, 4: 200.0})
    assert eff == pytest.approx({1: 1.0, 2: 1.0, 3: 0.7, 4: 0.5})
    at, gains = scaling.bend({1: 100.0, 2: 200.0, 3: 210.0, 4: 200.0})
    assert at == 2
    assert [(a, b) for a, b, _ in gains] == [(1, 2), (2, 3), (3, 4)]
    assert gains[0][2] == pytest.approx(1.0) and gains[1][2] == pytest.approx(0.1)
    assert scaling.bend({1: 100.0, 2: 190.0, 4: 370.0})[0] is None  # linear enough: no bend


def test_scaling_table_csv_and_figure(tmp_path):
    raw = {1: 400.0, 2: 800.0}
    local = {
        "csaot": {
            1: {
                "system_steps_per_s": 100.0,
                "window_s": 20.0,
                "nodes_used": 1,
                "inference_frac": 0.5,
                "env_frac": 0.4,
                "transport_frac": 0.01,
                "learner_busy": 0.9,
            },
            2: {"system_steps_per_s": 150.0, "window_s": 20.0, "nodes_used": 1},
        }
    }
    cluster = {"csaot": {2: {"system_steps_per_s": 140.0, "window_s": 20.0, "nodes_used": 2}}}
    rows = scaling.make_rows(raw, local, cluster, nodes=2)
    by = {(r["setup"], r["workers"]): r for r in rows}
    assert by[("local Ray", 2)]["ratio"] == pytest.approx(150 / 800)
    assert by[("local Ray", 2)]["efficiency"] == pytest.approx(0.75)
    assert by[("2-node cluster", 2)]["efficiency"] == pytest.approx(0.70)  # against the local 1-worker point
    table = scaling.markdown(rows)
    assert "| 2-node cluster | csaot | 2 | 800.0 | 140.0 | 0.17 | 0.70 |" in table
    assert table.splitlines()[-1].endswith("| 2 | 20 |")  # nodes used, measuring window
    assert "50 % / 40 % / 1 %" in table
    out = tmp_path / "fig" / "scaling.png"
    scaling.write_csv(rows, out.with_suffix(".csv"))
    got = list(csv.DictReader(out.with_suffix(".csv").open()))
    assert len(got) == 5 and got[0].keys() == set(scaling.CSV_FIELDS)
    assert float(got[-1]["system_steps_per_s"]) == 140.0 and got[-1]["nodes_used"] == "2"
    scaling.plot(raw, local, cluster, 2, out, "test")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_steady_rate_is_the_slope_after_the_warmup(tmp_path):
    from mlflow import MlflowClient
    from mlflow.entities import Metric

    store = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(store)
    run = client.create_run(client.create_experiment("t"))
    t0 = 1_700_000_000_000
    # Start-up (zeros), a slow first 10 s (warm-up), then 50 steps/s for 20 s.
    samples = [(t0, 0), (t0 + 1000, 0), (t0 + 2000, 10)] + [(t0 + 2000 + 1000 * k, 10 + 5 * k) for k in range(1, 11)]
    samples += [(t0 + 12000 + 1000 * k, 60 + 50 * k) for k in range(1, 21)]
    client.log_batch(run.info.run_id, metrics=[Metric("perf/env_steps", v, ts, i) for i, (ts, v) in enumerate(samples)])
    rate, window = bs.steady_rate(store, run.info.run_id, warmup=10)
    assert rate == pytest.approx(50.0) and window == pytest.approx(20.0)
    with pytest.raises(RuntimeError, match="too few samples"):
        bs.steady_rate(store, run.info.run_id, warmup=100)


def test_cli_lists_the_new_benchmarks():
    from typer.testing import CliRunner

    from csaot_dist.cli import app

    out = CliRunner().invoke(app, ["bench", "--help"]).output
    assert "scaling" in out and "profile" in out


def test_bench_learner_times_both_replays_and_finds_them_equal(capsys) -> None:
    from csaot_dist.bench import learner as bench_learner

    bench_learner.main(
        [
            "--repeats",
            "1",
            "--samples",
            "1",
            "--set",
            "env.frame_size=[36,36]",  # the smoke config
            "--set",
            "runtime.envs_per_worker=1",
            "--set",
            "runtime.fragment_length=16",
        ]
    )
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "ms" not in line]
    assert {r.split("|")[1].strip() for r in rows} == {"detection", "movement", "obstacle", "navigation"}
    assert all(float(r.split("|")[5]) < 1e-5 for r in rows)  # the same update either way


def test_bench_memory_reports_growth_after_the_first_minute_and_flags_a_leak(mlflow_store, capsys):
    from mlflow import MlflowClient

    from csaot_dist.bench import memory as bench_memory

    client = MlflowClient(mlflow_store)
    exp = client.create_experiment("mem")

    def run(worker_end: float) -> str:
        r = client.create_run(exp)
        t0 = r.info.start_time
        for minute, (worker, learner) in enumerate(
            [(900.0, 500.0), (600.0, 530.0), (601.0, 531.0), (worker_end, 532.0)]
        ):
            ts = t0 + minute * 60_000 + 1  # the first sample (start-up) is before the first minute
            client.log_metric(r.info.run_id, "perf/worker_rss_mb_max", worker, timestamp=ts)
            client.log_metric(r.info.run_id, "learner/navigation/rss_mb", learner, timestamp=ts)
        client.set_terminated(r.info.run_id)
        return r.info.run_id

    flat = run(606.0)
    assert bench_memory.main(["--uri", mlflow_store, "--run", flat]) == 0
    out = capsys.readouterr().out
    assert "| `perf/worker_rss_mb_max` | 600.0 | 606.0 | +1.00 % | 3.0 |" in out
    assert "| `learner/navigation/rss_mb` | 530.0 | 532.0 | +0.38 % | 3.0 |" in out
    assert bench_memory.main(["--uri", mlflow_store, "--run", run(660.0)]) == 1  # +10 %: flagged
    assert "LEAK?" in capsys.readouterr().out
    assert bench_memory.main(["--uri", mlflow_store, "--run", "0" * 32]) == 2


def test_bench_teacher_runs_side_by_side_with_a_git_revision(capsys):
    """Against HEAD the working tree's CornerFollower (the same file in a clean checkout) gives the same actions."""
    import subprocess

    from csaot_dist.bench import teacher as bench_teacher

    if subprocess.run(["git", "-C", str(REPO), "cat-file", "-e", "HEAD:csaot_dist/env"]).returncode:
        pytest.skip("not a git checkout with history")
    bench_teacher.main(["--episodes", "1", "--repeats", "1", "--against", "HEAD"])
    out = capsys.readouterr().out
    assert "| now |" in out and "| HEAD |" in out
    dirty = subprocess.run(["git", "-C", str(REPO), "diff", "--quiet", "HEAD", "--", "csaot_dist/env"]).returncode
    if not dirty:
        assert "actions differ on 0 of" in out


def test_bench_teacher_times_the_mover_blind_labels_and_finds_them_equal(capsys):
    from csaot_dist.bench import teacher as bench_teacher

    bench_teacher.main(["--evasion", "--episodes", "1", "--repeats", "1"])
    out = capsys.readouterr().out
    assert "| act_and_blind |" in out and "| act + blind copy's act |" in out
    assert re.search(r"blind labels differ on 0 of [1-9]\d* states", out), out


def test_bench_wire_reports_bytes_per_step_each_way(capsys) -> None:
    from csaot_dist.bench import wire as bench_wire

    bench_wire.main(
        [
            "--config",
            str(REPO / "configs" / "smoke.yaml"),
            "--maps",
            "SingleTurn",
            "--windows",
            "2",
            "--set",
            "runtime.envs_per_worker=2",
            "--set",
            "runtime.fragment_length=8",
        ]
    )
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| SingleTurn"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    whole, shared, zipped = (float(c.replace(",", "")) for c in cells[2:5])
    assert cells[1] == "frames, 4 roles" and zipped < shared < whole / 3.5
    assert float(cells[5]) == pytest.approx(zipped / whole, abs=1e-3)


def test_bench_fanin_delivers_every_simulated_workers_window_to_the_learner(capsys) -> None:
    """Three simulated workers on two publisher processes, through a loopback hub, into a learner's
    receive path: every window's navigation fragment joined with its observations, nothing lost."""
    from csaot_dist.bench import fanin as bench_fanin

    (row,) = bench_fanin.main(
        [
            "--config",
            str(REPO / "configs" / "smoke.yaml"),
            "--workers",
            "3",
            "--seconds",
            "2",
            "--steps-per-s",
            "64",
            "--set",
            "runtime.envs_per_worker=1",
            "--set",
            "runtime.fragment_length=8",
        ]
    )
    assert row["offered_windows"] >= 3 * 2  # 8 windows/s each, 2 s: the schedule ran
    assert row["accepted"] == row["expected_fragments"] == row["offered_windows"] and row["lost"] == 0
    assert row["rejected"] == 0 and not any(row["dropped"].values()) and row["unjoined_waiting"] == 0
    assert "| 3 |" in capsys.readouterr().out


def test_teacher_labels_reports_el_and_label_changes_per_smoothing_weight(capsys):
    sys.path.insert(0, str(REPO / "scripts"))
    import teacher_labels

    teacher_labels.main(["--weights", "0", "1000", "--maps", "SingleTurn", "--episodes", "1"])
    rows = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()[2:]]
    assert [r[0].strip() for r in rows] == ["0", "1000"] and all(r[1].strip() == "SingleTurn" for r in rows)
    plain, held = (float(r[5]) for r in rows)
    assert held < plain  # a very large weight holds the steering the car has
    teacher_labels.main(["--weights", "0", "--accel-smooth", "1000", "--maps", "SingleTurn", "--episodes", "1"])
    (row,) = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()[2:]]
    assert float(row[7]) < float(rows[0][7])  # and the acceleration the car has, with --accel-smooth
    teacher_labels.main(["--weights", "0", "--maps", "SingleTurn", "--episodes", "2", "--per-episode"])
    out = capsys.readouterr().out.splitlines()
    assert out[-1].startswith("  SingleTurn, smooth 0, movers known: ")
    lengths = [int(x.rstrip("c")) for x in out[-1].split(": ")[-1].split()]
    el = float(out[-2].split("|")[3].split("/")[0])  # the row's EL: the mean of the lengths printed below it
    assert len(lengths) == 2 and sum(lengths) / 2 == pytest.approx(el, abs=0.05)
    # A generated map needs a config; with one, the validation episodes and the pooled row of every map
    with pytest.raises(SystemExit, match="pass --config"):
        teacher_labels.main(["--weights", "0", "--maps", "procedural:8000:0.5", "--episodes", "1"])
    config = str(REPO / "configs" / "recommended" / "all_maps.yaml")
    args = ["--weights", "0", "--maps", "procedural:8000:0.5", "Complex", "--episodes", "1", "--validation"]
    teacher_labels.main([*args, "--config", config, "--mover-clearance", "1.5"])
    *per_map, pooled = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()[2:]]
    assert [r[1].strip() for r in per_map] == ["procedural:8000:0.5", "Complex"] and pooled[1].strip() == "all 2"
    shares = [float(r[2].split("/")[0]) / float(r[2].split("/")[1]) for r in per_map]
    assert float(pooled[2].split()[0]) == pytest.approx(sum(shares) / 2, abs=1e-3)
    evasions = [float(r[8].rstrip(" %")) for r in per_map]
    assert (
        0 <= min(evasions) and max(evasions) > 0
    )  # a mover on one of the two maps makes the teacher part from its twin


def test_bench_agents_times_the_fused_first_layer_against_one_pass_per_role(capsys) -> None:
    from csaot_dist.bench import agents as bench_agents

    bench_agents.fused_against_per_role(str(REPO / "configs" / "recommended" / "Complex.yaml"), [2], 4, 2)
    out = capsys.readouterr().out
    assert "first-layer roles fused: detection, movement, obstacle" in out
    row = next(line for line in out.splitlines() if line.startswith("| 2 |"))
    per_role, fused, ratio = (float(v) for v in row.strip("|").split("|")[1:])
    assert per_role > 0 and fused > 0 and ratio == pytest.approx(fused / per_role, abs=0.02)


def test_bench_train_runs_each_config_again_with_each_variant(monkeypatch, capsys):
    """--variants: one more row per config and variant, the variant's settings passed to the run and named
    in the row; a bad key is refused before any row has run."""
    from csaot_dist.bench import train as bt
    from csaot_dist.config import ConfigError

    calls = []
    monkeypatch.setattr(bt, "raw_env", lambda *a: 500.0)
    monkeypatch.setattr(
        bt, "system", lambda *a, overrides=None, **k: calls.append(overrides) or {"steps_per_s": 100.0 + len(calls)}
    )
    monkeypatch.chdir(REPO)
    bt.main(
        [
            "--methods",
            "--references",
            "none",
            "--envs-per-worker",
            "4",
            "--configs",
            "configs/recommended/Complex.yaml",
            "--variants",
            "agents.teacher.label_every=2 runtime.fragment_length=16",
        ]
    )
    assert calls == [[], ["agents.teacher.label_every=2", "runtime.fragment_length=16"]]
    out = capsys.readouterr().out
    assert "| `configs/recommended/Complex.yaml` (csaot-gt), 4 envs/worker | 101.0 | 0.20 |" in out
    assert "with `agents.teacher.label_every=2 runtime.fragment_length=16`" in out
    monkeypatch.setattr(bt, "raw_env", lambda *a: pytest.fail("ran a row before refusing the bad variant"))
    with pytest.raises(ConfigError, match="label_evry"):
        bt.main(
            [
                "--methods",
                "--references",
                "none",
                "--configs",
                "configs/recommended/Complex.yaml",
                "--variants",
                "agents.teacher.label_evry=2",
            ]
        )


def test_student_labels_sets_a_student_beside_its_teacher_and_the_mover_blind_twin(tmp_path, capsys):
    """scripts/student_labels.py on checkpoints a test writes itself (an untrained single-gt student): every step of
    the episodes it drives is labelled, the evasion steps are those whose two labels part by more than evasion_gap,
    and the table's rows count them."""
    import yaml

    from csaot_dist.config import config_from_dict
    from csaot_dist.ppo import PPOLearner

    sys.path.insert(0, str(REPO / "scripts"))
    import student_labels

    cfg = config_from_dict(
        {
            "env": {"frame_size": [36, 36], "map": "Complex"},
            "agents": {
                "method": "single-gt",
                "encoder": {"feature_dim": 8},
                "mlp_hidden": 8,
                "lstm_hidden": 8,
                "teacher": {"enabled": True, "kind": "corner", "evasion_gap": 0.05},
            },
        }
    )
    PPOLearner("navigation", cfg).save(tmp_path / "ckpt" / "navigation.pt")
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    from csaot_dist.evaluate.trained import load_weights

    weights = load_weights(cfg, "", None, str(tmp_path / "ckpt"))
    r = student_labels.measure(cfg, weights, ["Complex", "procedural:8000:0.5"], 1, validation=True)
    assert len(r["S"]) == len(r["T"]) == len(r["B"]) == sum(k for _, k, _, _ in r["ends"]) > 0
    np.testing.assert_array_equal(r["evasion"], np.abs(r["T"] - r["B"]).max(axis=1) > 0.05)
    np.testing.assert_array_equal(r["E"], r["S"])  # no takeover: the student's own actions
    # --takeover: the evasion steps execute the teacher's label (or a full brake with the student's steering), the
    # others the student's action (a teacher that keeps 4 m from the movers evades on these episodes).
    wide = {"mover_clearance": 4.0}
    for mode in ("teacher", "brake"):
        t = student_labels.measure(cfg, weights, ["Complex", "procedural:8000:0.5"], 2, True, mode, wide)
        ev = t["evasion"]
        assert ev.any() and (~ev).any()
        np.testing.assert_allclose(t["E"][~ev], t["S"][~ev], atol=1e-6)
        if mode == "teacher":
            np.testing.assert_allclose(t["E"][ev], t["T"][ev], atol=1e-6)
        else:
            np.testing.assert_array_equal(t["E"][ev, 0], -0.5)
            np.testing.assert_allclose(t["E"][ev, 1], t["S"][ev, 1], atol=1e-6)
    # --teacher overrides reach the planner (a 2-step horizon plans otherwise) and are validated
    h2 = student_labels.measure(cfg, weights, ["Complex"], 1, validation=True, teacher={"horizon": 2})
    assert not np.array_equal(h2["T"], r["T"][: len(h2["T"])])
    student_labels.main(
        ["--config", str(tmp_path / "cfg.yaml"), "--checkpoint", str(tmp_path / "ckpt"), "--maps", "Complex",
         "--episodes", "1", "--validation", "--before-collisions", "2", "--takeover", "teacher"]
    )  # fmt: skip
    out = capsys.readouterr().out
    n = int(re.search(r"steps (\d+), evasion steps (\d+)", out).group(1))
    rows = {
        line.split("|")[1].strip(): int(line.split("|")[2])
        for line in out.splitlines()
        if line.startswith(("| evasion", "| other"))
    }
    assert rows["evasion"] + rows["other"] == n
    assert "share of max EL: Complex " in out
    with pytest.raises(SystemExit):
        student_labels.main(["--config", str(tmp_path / "cfg.yaml"), "--maps", "Complex"])  # no --checkpoint
    with pytest.raises(SystemExit):
        student_labels.main(
            ["--config", str(tmp_path / "cfg.yaml"), "--checkpoint", str(tmp_path / "ckpt"), "--maps", "Complex",
             "--teacher", "horizn=4"]
        )  # fmt: skip
    assert "horizn" in capsys.readouterr().err


def test_evasion_fit_fits_the_teachers_evasions_it_is_given(capsys, tmp_path):
    """scripts/evasion_fit.py: on a few generated maps the fit memorises the training maps' evasions (its error
    there well below driving as the blind twin), a held-out row is printed for each fit, and a bad --teacher
    setting is named before anything runs."""
    sys.path.insert(0, str(REPO / "scripts"))
    import evasion_fit

    evasion_fit.main(["--maps", "6", "--episodes", "1", "--epochs", "60", "--without-mover", "--teacher", "horizon=4"])
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[1:4] == ["steps", "on", "6"]
    rows = {r.split("|")[1].strip(): r.split("|")[2:-1] for r in out[3:]}
    assert set(rows) == {"all", "all, without the mover"}
    train_error, train_blind = (float(v) for v in rows["all"][2].replace("(", "").replace(")", "").split())
    assert train_error < 0.5 * train_blind
    held_out, held_blind = (float(v) for v in rows["all"][4].replace("(", "").replace(")", "").split())
    assert held_out >= 0 and held_blind > 0
    with pytest.raises(SystemExit):
        evasion_fit.main(["--maps", "1", "--teacher", "no_such_setting=1"])
    assert "no_such_setting" in capsys.readouterr().err
    # the other feature sets: one row each, the LIDAR's from this step's and the last step's scans
    cache = tmp_path / "steps.npz"
    tables = []
    for _ in range(2):  # collected, then read back from --cache: the same steps and fits
        evasion_fit.main(
            ["--maps", "6", "--episodes", "1", "--epochs", "5", "--features", "state", "lidar+truth", "first-layer+mover",
             "--cache", str(cache)]
        )  # fmt: skip
        out = capsys.readouterr().out.splitlines()
        assert [r.split("|")[1].strip() for r in out[3:]] == [
            "all (state)", "all (lidar+truth)", "all (first-layer+mover)"
        ]  # fmt: skip
        tables.append((out[0].split()[0], out[3:]))
    assert tables[0] == tables[1]
    # the mover estimated from the scans first: its error table, then the fit that reads the estimate
    evasion_fit.main(
        ["--maps", "6", "--episodes", "1", "--epochs", "5", "--features", "first-layer+estimate", "--estimate-mover",
         "--cache", str(cache)]
    )  # fmt: skip
    out = capsys.readouterr().out
    est = {r.split("|")[1].strip(): r.split("|")[2:-1] for r in out.splitlines() if r.startswith(("| train", "| held"))}
    assert set(est) == {"train", "held-out"} and all(int(v[0]) > 0 for v in est.values())
    assert "| all (first-layer+estimate) |" in out
    # the convolution over the rays, on a scan of 72 rays
    evasion_fit.main(
        ["--maps", "6", "--episodes", "1", "--epochs", "5", "--features", "first-layer+estimate", "--estimate-mover",
         "--estimator", "conv", "--lidar-rays", "72"]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert "(conv, 72 rays)" in out and "| all (first-layer+estimate) |" in out
    # the geometric tracker (agents.mover_tracker): nothing fitted, its scores, then the fit on its estimate
    evasion_fit.main(
        ["--maps", "6", "--episodes", "1", "--epochs", "5", "--features", "first-layer+estimate", "--estimate-mover",
         "--estimator", "geometric", "--cache", str(cache)]
    )  # fmt: skip
    out = capsys.readouterr().out
    scores = {r.split("|")[1].strip(): r.split("|")[2:-1] for r in out.splitlines() if r.startswith("| near")}
    assert set(scores) == {"near", "near evasion"} and 0 <= float(scores["near"][1]) <= 1
    assert "agents.mover_tracker" in out and "| all (first-layer+estimate) |" in out
    # the bound (the exact state of the movers this scan hits), two fit seeds: the visibility table's classes share
    # out every evasion step with a mover near
    evasion_fit.main(
        ["--maps", "6", "--episodes", "1", "--epochs", "5", "--features", "first-layer+estimate", "--estimate-mover",
         "--estimator", "seen", "--seen-within", "0", "--fit-seeds", "2", "--cache", str(cache)]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert "scan hit in the last 0 steps: a bound" in out
    classes = [
        r.split("|")[1:-1] for r in out.splitlines() if r.startswith(("| hit by", "| a first", "| hidden", "| never"))
    ]
    assert len(classes) == 5 and abs(sum(float(c[1]) for c in classes) - 1.0) < 0.01
    assert float(classes[0][3]) == 1.0  # a mover this scan hits is reported exactly
    assert all(f"| all (first-layer+estimate), fit seed {k} |" in out for k in (0, 1))
    with np.load(cache) as z:  # a cache of an older revision, without the episode starts: named, not guessed
        np.savez(cache, **{k: z[k] for k in z.files if k != "start"})
    with pytest.raises(SystemExit):
        evasion_fit.main(
            ["--maps", "6", "--episodes", "1", "--features", "first-layer+estimate", "--estimate-mover",
             "--estimator", "geometric", "--cache", str(cache)]
        )  # fmt: skip
    assert "episode starts" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evasion_fit.main(["--maps", "6", "--lidar-rays", "2"])  # fewer than env.lidar_rays allows
    assert "lidar_rays" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the estimate's fit needs --estimate-mover
        evasion_fit.main(
            ["--maps", "6", "--episodes", "1", "--features", "first-layer+estimate", "--cache", str(cache)]
        )
    assert "--estimate-mover" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a cache made with other settings is refused
        evasion_fit.main(["--maps", "6", "--episodes", "2", "--cache", str(cache)])
    assert "other settings" in capsys.readouterr().err


def test_seen_bound_reports_the_movers_the_scan_hit_and_carries_them_exactly():
    """evasion_fit.SeenEstimate: a mover the scan hits is reported in the exact state of env.truth's mover part; hidden,
    it is carried exactly for ``within`` steps, then dropped; another mover the scan never hit is never reported."""
    sys.path.insert(0, str(REPO / "scripts"))
    from types import SimpleNamespace

    import evasion_fit

    from csaot_dist.env.truth import mover_state

    movers = np.zeros((evasion_fit.MAX_MOVERS, 5), np.float32)
    movers[0] = (5.0, 0.0, 0.0, 1.0, 1.0)  # ahead, driving along x at 1 m/s
    movers[1] = (0.0, 3.0, 0.0, 1.0, 1.0)  # nearer, to the left, never hit
    pose = np.zeros(3, np.float32)
    seen_scan, empty = np.ones(36, np.float32), np.ones(36, np.float32)
    seen_scan[0] = 4.6 / 20.0  # ray 0 hits the first mover's near face
    assert evasion_fit.scan_hits_movers(seen_scan, pose, movers, 20.0).tolist()[:2] == [True, False]
    for within, reported in ((0, [True, False, False]), (1, [True, True, False])):
        est = evasion_fit.SeenEstimate(SimpleNamespace(lidar_range=20.0), within)
        for t, (scan, shown) in enumerate(zip((seen_scan, empty, empty), reported, strict=True)):
            movers[0, 0] = 5.0 + t
            out = est.step(scan, pose, movers)
            expected = mover_state(pose, movers[0, :4]) if shown else [0.0] * 5
            np.testing.assert_allclose(out, expected, atol=1e-6)


def test_evasion_fit_deploys_a_fit_on_a_student(tmp_path):
    """evasion_fit.deploy: a fit that never evades leaves the student's own episodes (the same lengths as
    student_labels drives on the same validation seeds); one that always evades by +1 (full throttle and full lock
    from the first step) changes them."""
    sys.path.insert(0, str(REPO / "scripts"))
    import evasion_fit
    import student_labels

    from csaot_dist.config import config_from_dict
    from csaot_dist.evaluate.trained import load_weights
    from csaot_dist.ppo import PPOLearner

    cfg = config_from_dict(
        {
            "env": {"frame_size": [36, 36], "map": "Complex", "lidar_observation": True},
            "agents": {"method": "single-gt", "encoder": {"feature_dim": 8}, "mlp_hidden": 8, "lstm_hidden": 8},
        }
    )
    PPOLearner("navigation", cfg).save(tmp_path / "navigation.pt")
    weights = load_weights(cfg, "", None, str(tmp_path))
    maps = ["procedural:8000:0.5"]
    d = evasion_fit.collect(cfg, 1, 1, 0.1, {})
    assert evasion_fit.features(d, "lidar").shape[1] == 2 * cfg.env.lidar_rays + 3
    assert evasion_fit.features(d, "first-layer+mover").shape[1] == 6 + 5 + 3 + 2
    never = evasion_fit.deploy(lambda x: np.zeros((len(x), 2)), "lidar", cfg, weights, maps, 2, "student", 0.2)
    own = student_labels.measure(cfg, weights, maps, 2, validation=True)["ends"]
    assert never == {"Procedural-8000-0.50": np.mean([k / m for _, k, m, _ in own])}
    always = evasion_fit.deploy(lambda x: np.ones((len(x), 2)), "state+blind", cfg, weights, maps, 2, "student", 0.2)
    assert always != never
    # the env scanning twice as finely, the student seeing every second ray (the same angles), the geometric tracker
    # estimating the mover online: a fit that never evades leaves the student's own episodes
    fine = config_from_dict({**cfg.model_dump(mode="json"), "env": {**cfg.model_dump(mode="json")["env"],
                             "lidar_rays": 2 * cfg.env.lidar_rays}})  # fmt: skip
    estimate = evasion_fit.GeometricEstimate(fine.env)
    twice = evasion_fit.deploy(
        lambda x: np.zeros((len(x), 2)), "first-layer+estimate", cfg, weights, maps, 2, "student", 0.2, estimate,
        fine.env.lidar_rays,
    )  # fmt: skip
    assert twice == never
