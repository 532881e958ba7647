"""`csaot pretrain` and `agents.encoder.kind: pretrained`: data labels, the weights file, the encoder it
builds (frozen and shared, or fine-tuned per role), refusals by name, relative paths, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file
from typer.testing import CliRunner

from csaot_dist.agents import build_policy
from csaot_dist.agents.encoders import (
    PRETRAINED_SCHEMA,
    PretrainedEncoder,
    load_pretrained_encoder,
    pretrained_metadata,
)
from csaot_dist.config import ConfigError, config_from_dict, load_config
from csaot_dist.env.spaces import ROLES
from csaot_dist.pretrain import DATA_SEED_OFFSET, PretrainConfig, load_pretrain_config
from csaot_dist.pretrain.data import BOX, CENTRE, DISTANCE, LABELS, MOVER_BOX, MOVER_VISIBLE, ROAD, VISIBLE, generate
from csaot_dist.pretrain.train import fit, save_weights

REPO = Path(__file__).resolve().parent.parent
SIZE = (48, 48)
TINY = {
    "frame_size": list(SIZE),
    "maps": ["SingleTurn", "Complex"],
    "n_procedural": 1,
    "frames": 160,
    "workers": 1,
    "epochs": 1,
    "batch_size": 32,
    "feature_dim": 16,
}


@pytest.fixture(scope="module")
def tiny() -> tuple[PretrainConfig, object]:
    cfg = PretrainConfig(**TINY)
    return cfg, generate(cfg)


@pytest.fixture(scope="module")
def weights(tiny, tmp_path_factory) -> Path:
    cfg, data = tiny
    model, held = fit(cfg, data)
    path = tmp_path_factory.mktemp("w") / "enc.safetensors"
    return save_weights(
        model,
        path,
        {
            "schema": PRETRAINED_SCHEMA,
            "frame_size": json.dumps(list(SIZE)),
            "feature_dim": "16",
            "holdout_metrics": json.dumps(held),
        },
    )


def agents_cfg(path: Path, frame_size=SIZE, **encoder: object):
    cfg = config_from_dict(
        {
            "env": {"frame_size": list(frame_size)},
            "agents": {
                "method": "csaot-gt",
                "mlp_hidden": 16,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
                "encoder": {"kind": "pretrained", "weights_path": str(path), "feature_dim": 12, **encoder},
            },
        }
    )
    return cfg.agents, cfg.env


# ------------------------------------------------------------------------------------------ data
def test_data_labels_are_consistent(tiny) -> None:
    cfg, data = tiny
    n = len(data)
    assert n == cfg.frames and data.frames.shape == (n, *SIZE, 3) and data.frames.dtype == np.uint8
    assert data.labels.shape == (n, len(LABELS)) and data.labels.dtype == np.float32
    vis = data.labels[:, VISIBLE] > 0.5
    assert vis.any()
    box = data.labels[:, BOX]
    assert np.all((box[vis, 2] > box[vis, 0]) & (box[vis, 3] > box[vis, 1]))  # positive area
    assert np.all((box >= 0) & (box <= 1))
    assert np.allclose(data.labels[vis, CENTRE], (box[vis, :2] + box[vis, 2:]) / 2)
    assert np.all(data.labels[~vis, : VISIBLE + 1] == 0)  # box, centre and visible are zeros
    assert np.all((data.labels[:, DISTANCE] >= 0) & (data.labels[:, DISTANCE] <= 1))  # 0 on a crash
    movers = data.labels[:, MOVER_VISIBLE] > 0.5  # Complex's moving obstacles show in some frames
    mbox = data.labels[:, MOVER_BOX]
    assert movers.any() and (~movers).any()
    assert np.all((mbox[movers, 2] > mbox[movers, 0]) & (mbox[movers, 3] > mbox[movers, 1]))
    assert np.all(mbox[~movers] == 0)
    road = data.labels[:, ROAD]  # (sin, cos) pairs of the route's heading 8 and 16 m ahead, relative to the tracker's
    np.testing.assert_allclose(road[:, 0] ** 2 + road[:, 1] ** 2, 1.0, atol=1e-5)
    np.testing.assert_allclose(road[:, 2] ** 2 + road[:, 3] ** 2, 1.0, atol=1e-5)
    first = data.episode == 0  # episode 0 starts on SingleTurn's first straight, facing along it
    assert data.episode_maps[0] == "SingleTurn" and road[first][0, 1] > 0.95
    assert (road[:, 1] < 0.7).any()  # and some frames see a bend ahead
    assert data.seeds == [cfg.seed + i for i in range(len(data.seeds))] and set(data.episode) == set(
        range(len(data.seeds))
    )
    assert set(data.episode_maps) >= {"SingleTurn", "Complex"} and list(data.map_seeds.values()) == [cfg.seed]


def test_data_seeds_stay_off_evaluation_seeds() -> None:
    from csaot_dist.evaluate.evaluate import episode_seed

    cfg = PretrainConfig()
    assert cfg.seed == DATA_SEED_OFFSET
    used = range(cfg.seed, cfg.seed + cfg.episodes)
    assert not any(episode_seed(s, i) in used for s in range(3) for i in range(100))


def test_data_does_not_depend_on_the_number_of_processes() -> None:
    cfg = PretrainConfig(**{**TINY, "maps": ["SingleTurn"], "n_procedural": 0, "frames": 40})
    one, two = generate(cfg), generate(cfg.model_copy(update={"workers": 2}))
    assert np.array_equal(one.frames, two.frames) and np.array_equal(one.labels, two.labels)
    assert one.seeds == two.seeds


# -------------------------------------------------------------------------------- weights file
def test_weights_file_loads_as_a_frozen_shared_encoder(weights: Path) -> None:
    assert pretrained_metadata(weights)["schema"] == PRETRAINED_SCHEMA
    assert load_pretrained_encoder(weights, SIZE).fc.out_features == 16
    agents, env = agents_cfg(weights)
    policy = build_policy(agents, env)
    encoders = [policy.agents[r].encoder for r in ROLES]
    assert all(isinstance(e, PretrainedEncoder) and e.shared_backbone for e in encoders)
    assert len({id(e.backbone) for e in encoders}) == 1  # loaded once, features computed once per frame
    assert all(not p.requires_grad for p in encoders[0].backbone.parameters())
    assert not any(k.startswith("encoder.backbone.") for k in policy.role_weights("detection"))

    agent = policy.agents["detection"]
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    opt = torch.optim.Adam(agent.parameters(), lr=0.1)  # every parameter, frozen ones included
    frames = torch.randint(0, 255, (4, *SIZE, 3), dtype=torch.uint8)
    agent.train()
    agent.encoder(frames).square().mean().backward()
    opt.step()
    after = agent.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("encoder.backbone."))
    assert not torch.equal(before["encoder.fc.weight"], after["encoder.fc.weight"])  # the projection trains
    out = policy.act(
        {
            "frame": frames[0].numpy(),
            "speed": np.zeros(1, np.float32),
            "acceleration": np.zeros(1, np.float32),
            "steering": np.zeros(1, np.float32),
        },
        None,
        True,
    )
    assert set(out.actions) == set(ROLES)


def test_unfrozen_encoder_is_fine_tuned_per_role(weights: Path) -> None:
    agents, env = agents_cfg(weights, freeze=False)
    policy = build_policy(agents, env)
    encoders = [policy.agents[r].encoder for r in ROLES]
    assert not any(e.shared_backbone for e in encoders)
    assert len({id(e.backbone) for e in encoders}) == len(ROLES)  # every role its own copy
    assert all(p.requires_grad for p in encoders[0].backbone.parameters())
    assert any(k.startswith("encoder.backbone.") for k in policy.role_weights("navigation"))
    enc = encoders[0]
    before = enc.backbone.fc.weight.clone()
    opt = torch.optim.Adam(enc.parameters(), lr=0.1)
    enc(torch.randint(0, 255, (4, *SIZE, 3), dtype=torch.uint8)).sum().backward()
    opt.step()
    assert not torch.equal(before, enc.backbone.fc.weight)
    assert torch.equal(before, encoders[1].backbone.fc.weight)


def test_mismatched_frame_size_and_foreign_files_are_refused_by_name(weights: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"enc\.safetensors.*frame_size \[48, 48\].*env\.frame_size is \[64, 64\]"):
        load_pretrained_encoder(weights, (64, 64))
    agents, env = agents_cfg(weights, frame_size=(64, 64))
    with pytest.raises(ValueError, match=r"encoder\.weights_path .*enc\.safetensors.*frame_size"):
        build_policy(agents, env)
    from csaot_dist.runtime.preflight import preflight  # `csaot train` refuses it before starting anything

    cfg = config_from_dict(
        {
            "env": {"frame_size": [64, 64]},
            "runtime": {"mode": "serial"},
            "agents": {"method": "csaot-gt", "encoder": {"kind": "pretrained", "weights_path": str(weights)}},
        }
    )
    with pytest.raises(ConfigError, match=r"enc\.safetensors was pre-trained at frame_size \[48, 48\]"):
        preflight(cfg)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign), metadata={"schema": "something-else/1"})
    with pytest.raises(ValueError, match=r"foreign\.safetensors: metadata schema 'something-else/1'"):
        load_pretrained_encoder(foreign, SIZE)
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="junk.safetensors is not a safetensors file"):
        load_pretrained_encoder(tmp_path / "junk.safetensors", SIZE)
    with pytest.raises(FileNotFoundError, match="missing.safetensors does not exist"):
        load_pretrained_encoder(tmp_path / "missing.safetensors", SIZE)


def test_pretrained_kind_needs_weights_and_a_gt_method() -> None:
    with pytest.raises(ConfigError, match="weights_path"):
        load_config(None, ["agents.method=csaot-gt", "agents.encoder.kind=pretrained"])
    with pytest.raises(ConfigError, match="csaot-gt"):
        load_config(None, ["agents.encoder.kind=pretrained", "agents.encoder.weights_path=w.safetensors"])


# ----------------------------------------------------------------------------------- YAML paths
def test_relative_weights_path_resolves_from_the_yaml_folder(tmp_path: Path, monkeypatch) -> None:
    (tmp_path / "configs" / "weights").mkdir(parents=True)
    yml = tmp_path / "configs" / "run.yaml"
    yml.write_text(
        "agents:\n  method: csaot-gt\n  encoder: {kind: pretrained, weights_path: weights/enc.safetensors}\n"
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_config(yml)
    assert cfg.agents.encoder.weights_path == str((tmp_path / "configs" / "weights" / "enc.safetensors").resolve())
    # a --set path is the user's, relative to the working directory; an absolute one stays as it is
    assert (
        load_config(yml, ["agents.encoder.weights_path=w.safetensors"]).agents.encoder.weights_path == "w.safetensors"
    )
    yml.write_text(f"agents:\n  method: csaot-gt\n  encoder: {{kind: pretrained, weights_path: {tmp_path}/a.st}}\n")
    assert load_config(yml).agents.encoder.weights_path == f"{tmp_path}/a.st"


def test_shipped_pretrain_config_loads() -> None:
    cfg = load_pretrain_config(REPO / "configs" / "pretrain.yaml")
    assert tuple(cfg.frame_size) == (64, 64) and cfg.seed == DATA_SEED_OFFSET


@pytest.mark.skipif(not (REPO / "configs/weights/encoder64.safetensors").is_file(), reason="no shipped weights yet")
def test_shipped_weights_load_at_64() -> None:
    path = REPO / "configs/weights/encoder64.safetensors"
    assert path.stat().st_size < 2_000_000
    meta = pretrained_metadata(path)
    assert json.loads(meta["frame_size"]) == [64, 64] and int(meta["data_size"]) > 0
    assert json.loads(meta["holdout_metrics"])["iou"] >= 0.6
    load_pretrained_encoder(path, (64, 64))


# ------------------------------------------------------------------------------------------- CLI
def test_cli_pretrain_smoke_and_bad_input(tmp_path: Path, mlflow_store: str) -> None:
    from mlflow import MlflowClient

    from csaot_dist.cli import app

    out = tmp_path / "w" / "enc.safetensors"
    sets = [
        a
        for k, v in {
            "frames": 100,
            "maps": "[SingleTurn]",
            "n_procedural": 1,
            "epochs": 1,
            "workers": 1,
            "frame_size": "[48,48]",
            "feature_dim": 16,
        }.items()
        for a in ("--set", f"{k}={v}")
    ]
    runner = CliRunner()
    result = runner.invoke(app, ["pretrain", *sets, "--out", str(out), "--uri", mlflow_store, "--no-progress"])
    assert result.exit_code == 0, result.output
    meta = pretrained_metadata(out)
    assert meta["data_size"] == "100" and json.loads(meta["frame_size"]) == [48, 48]
    assert json.loads(meta["data_seeds"])["episodes"][0] == DATA_SEED_OFFSET
    client = MlflowClient(mlflow_store)
    run = client.get_run(meta["mlflow_run_id"])
    assert run.info.status == "FINISHED" and run.data.params["data.size"] == "100"
    assert "holdout/iou" in run.data.metrics and "pretrain/loss" in run.data.metrics
    assert [a.path for a in client.list_artifacts(run.info.run_id, "weights")] == ["weights/enc.safetensors"]
    assert client.get_experiment(run.info.experiment_id).name == "pretrain"

    for args, name in (
        (["--set", "epochs=0"], "epochs"),
        (["--set", "maps=[Nowhere]"], "maps"),
        (["--set", "bogus=1"], "bogus"),
        (["--config", str(tmp_path / "none.yaml")], "none.yaml"),
    ):
        bad = runner.invoke(app, ["pretrain", *args, "--out", str(tmp_path / "x.safetensors"), "--no-progress"])
        assert bad.exit_code == 2 and name in bad.output, bad.output


# ------------------------------------------------------------- label-free: objective reconstruction
def test_reconstruction_never_reads_the_labels_and_probes_its_features(tiny) -> None:
    from csaot_dist.pretrain.data import Dataset
    from csaot_dist.pretrain.train import fit_reconstruction

    cfg, data = tiny
    cfg = cfg.model_copy(update={"objective": "reconstruction", "epochs": 2})
    model, held = fit_reconstruction(cfg, data)
    # The same frames with scrambled labels train the same weights: labels only feed the final probe.
    scrambled = Dataset(**{**data.__dict__, "labels": np.random.default_rng(0).permutation(data.labels)})
    again, held2 = fit_reconstruction(cfg, scrambled)
    for (k, a), b in zip(model.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k
    assert held["reconstruction_loss"] == held2["reconstruction_loss"]
    assert {"iou", "visible_accuracy", "distance_mae_m"} <= set(held) and 0.0 <= held["iou"] <= 1.0


def test_linear_probe_recovers_a_linear_label() -> None:
    from csaot_dist.pretrain.train import linear_probe

    rng = np.random.default_rng(1)
    x = rng.normal(size=(400, 6)).astype(np.float32)
    y = np.zeros((400, 8), np.float32)
    y[:, BOX] = 0.5 + 0.05 * x[:, :4]  # box = an affine map of the features
    y[:, CENTRE] = 0.5 + 0.05 * x[:, 4:6]
    y[:, VISIBLE] = (x[:, 0] > 0).astype(np.float32)
    y[:, DISTANCE] = 0.3 + 0.1 * x[:, 5]
    pred = linear_probe(x[:300], y[:300], x[300:], y[300:])
    vis = y[300:, VISIBLE] > 0.5
    np.testing.assert_allclose(pred["box"][vis], y[300:][vis][:, BOX], atol=5e-3)  # ridge shrinks a little
    np.testing.assert_allclose(pred["distance"][:, 0], y[300:, DISTANCE], atol=5e-3)
    assert np.mean((pred["visible"][:, 0] > 0) == vis) > 0.8


def test_autoencoder_kind_serves_the_paper_method_and_refuses_a_supervised_file(
    tiny, weights: Path, tmp_path: Path
) -> None:
    from csaot_dist.pretrain.train import fit_reconstruction

    cfg, data = tiny
    model, held = fit_reconstruction(cfg.model_copy(update={"objective": "reconstruction"}), data)
    path = save_weights(
        model,
        tmp_path / "ae.safetensors",
        {
            "schema": PRETRAINED_SCHEMA,
            "objective": "reconstruction",
            "frame_size": json.dumps(list(SIZE)),
            "feature_dim": "16",
        },
    )
    paper = config_from_dict(
        {
            "env": {"frame_size": list(SIZE)},
            "agents": {
                "method": "csaot",
                "mlp_hidden": 16,
                "lstm_hidden": 8,
                "mop": {"hidden": 8},
                "encoder": {"kind": "autoencoder", "weights_path": str(path), "feature_dim": 12},
            },
        }
    )
    assert paper.agents.paper_faithful
    policy = build_policy(paper.agents, paper.env)
    encoders = [policy.agents[r].encoder for r in ROLES]
    assert all(isinstance(e, PretrainedEncoder) and e.shared_backbone for e in encoders)
    torch.testing.assert_close(encoders[0].backbone.fc.weight, model.encoder.fc.weight)
    with pytest.raises(
        ValueError, match=r"enc\.safetensors was pre-trained on simulator labels \(objective 'supervised'\)"
    ):
        load_pretrained_encoder(weights, SIZE, label_free=True)
    with pytest.raises(ConfigError, match="weights_path"):
        load_config(None, ["agents.encoder.kind=autoencoder"])


def test_mover_and_road_heads_learn_from_their_labels_and_are_left_out_of_the_encoder(tiny, tmp_path: Path) -> None:
    """mover_weight > 0 adds the moving-obstacle heads: they train on their labels (a loss that falls),
    report held-out metrics, and the agents load the encoder alone from the file."""
    cfg, data = tiny
    cfg = cfg.model_copy(update={"mover_weight": 1.0, "epochs": 3})
    rows: list[dict] = []
    model, held = fit(cfg, data, log=lambda row, step: rows.append(row))
    assert {"mover_box", "mover_visible"} <= set(model.heads)
    assert "mover_visible_accuracy" in held and rows[-1]["pretrain/mover_visible"] < rows[0]["pretrain/mover_visible"]
    path = save_weights(
        model,
        tmp_path / "m.safetensors",
        {"schema": PRETRAINED_SCHEMA, "frame_size": json.dumps(list(SIZE)), "feature_dim": "16"},
    )
    assert load_pretrained_encoder(path, SIZE).fc.out_features == 16
    plain, _ = fit(cfg.model_copy(update={"mover_weight": 0.0, "epochs": 1}), data)
    assert "mover_box" not in plain.heads and "road" not in plain.heads
    rows.clear()
    road, held = fit(
        cfg.model_copy(update={"mover_weight": 0.0, "road_weight": 1.0}), data, log=lambda row, step: rows.append(row)
    )
    assert "road" in road.heads and "road_r2" in held and rows[-1]["pretrain/road"] < rows[0]["pretrain/road"]


def test_mover_heads_need_the_supervised_objective() -> None:
    with pytest.raises(Exception, match="mover_weight"):
        PretrainConfig(**TINY, mover_weight=1.0, objective="reconstruction")
    with pytest.raises(Exception, match="road_weight"):
        PretrainConfig(**TINY, road_weight=1.0, objective="reconstruction")
    assert load_pretrain_config(REPO / "configs" / "pretrain_movers.yaml").mover_weight > 0
    scene = load_pretrain_config(REPO / "configs" / "pretrain_scene.yaml")
    assert scene.mover_weight > 0 and scene.road_weight > 0


def test_held_out_metrics_by_hand() -> None:
    """Two frames, the target seen in the first only; a mover seen in the second only."""
    from csaot_dist.pretrain.train import metrics

    y = np.zeros((2, len(LABELS)), np.float32)
    y[0, BOX], y[0, VISIBLE], y[:, DISTANCE] = [0.0, 0.0, 0.5, 0.5], 1.0, [0.2, 0.4]
    y[1, MOVER_BOX], y[1, MOVER_VISIBLE] = [0.5, 0.5, 1.0, 1.0], 1.0
    pred = {
        "box": np.array([[0.0, 0.0, 0.5, 0.25], [0, 0, 1, 1]]),
        "visible": np.array([[1.0], [-1.0]]),
        "centre": np.zeros((2, 2)),
        "distance": np.array([[0.2], [0.5]]),
        "mover_visible": np.array([[-1.0], [1.0]]),
        "mover_box": np.array([[0, 0, 1, 1], [0.5, 0.5, 1.0, 0.75]]),
    }
    m = metrics(pred, y, lidar_range=10.0, mean_box=np.array([0.0, 0.0, 0.25, 0.5]))
    assert m["iou"] == pytest.approx(0.5) and m["baseline_iou"] == pytest.approx(0.5)
    assert m["mover_iou"] == pytest.approx(0.5) and m["mover_balanced_accuracy"] == 1.0
    assert m["visible_accuracy"] == 1.0 and m["distance_mae_m"] == pytest.approx(0.5)
