"""Pretrain the frame encoder on simulator frames and write it as a safetensors file.

The model is the agents' own ``ConvEncoder`` (same layers, ``feature_dim`` features after a ReLU).
``objective: supervised`` (default) puts four linear heads on its features, trained on the simulator's
ground truth: box (4) and centre (2), smooth L1 on frames where the target is visible; visibility (1),
BCE; nearest-obstacle distance / lidar_range (1), L1. ``objective: reconstruction`` trains it as the
encoder of an autoencoder on the frames alone (a saliency-weighted squared error, labels unused), the
paper-faithful stand-in for the paper's ImageNet ResNet-50; its held-out metrics are those of a linear
probe fitted on its frozen features. Whole episodes (``holdout``) are held out, so the metrics measure
frames the encoder has not seen the neighbours of.

The file holds ``encoder.*`` (the ConvEncoder state: conv + fc) and ``heads.*`` (or ``decoder.*``)
tensors and string metadata (``PRETRAINED_SCHEMA``, objective, frame_size, feature_dim, data seeds and
size, held-out metrics); ``csaot_dist.agents.encoders.load_pretrained_encoder`` reads it
(``agents.encoder.kind: pretrained``, or ``autoencoder`` for a reconstruction file).
The run is logged to MLflow (experiment ``cfg.experiment``) with the file as an artifact.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn

from csaot_dist.agents.encoders import PRETRAINED_SCHEMA, _to_float
from csaot_dist.pretrain.config import PretrainConfig
from csaot_dist.pretrain.data import BOX, MOVER_BOX, MOVER_VISIBLE, VISIBLE, Dataset, generate, map_sources
from csaot_dist.pretrain.models import (  # noqa: F401  (re-exported)
    LIDAR_RANGE,
    Decoder,
    PretrainModel,
    ReconstructionModel,
    losses,
    reconstruction_loss,
    total_loss,
)
from csaot_dist.pretrain.quality import encode, linear_probe, metrics, predict  # noqa: F401  (re-exported)


def split(data: Dataset, holdout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) frame indices; whole episodes are held out (at least one, if there are two)."""
    n_ep = len(data.seeds)
    if n_ep < 2:
        raise ValueError(
            f"the data set has {n_ep} episode(s); holding out whole episodes needs at least 2 "
            "(raise frames or episodes)"
        )
    rng = np.random.default_rng([seed, 1])
    held = rng.choice(n_ep, size=min(max(1, round(holdout * n_ep)), n_ep - 1), replace=False)
    mask = np.isin(data.episode, held)
    return np.flatnonzero(~mask), np.flatnonzero(mask)


@dataclass
class PretrainResult:
    path: Path
    metrics: dict[str, float]
    data_size: int
    episodes: int
    run_id: str | None
    seconds: dict[str, float] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)


def _optimiser(cfg: PretrainConfig, model: nn.Module, n_train: int):
    """Adam with the learning rate cosine-decayed to 5 % over all the epochs' steps."""
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total = cfg.epochs * max(1, math.ceil(n_train / cfg.batch_size))
    cosine = lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(s / total, 1.0)))  # noqa: E731
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, cosine)


def _epoch_bar(cfg: PretrainConfig, show_progress: bool):
    """(a started rich progress bar over the epochs and its task, or (None, None))."""
    if not show_progress:
        return None, None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("epochs"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn()
    )
    bar = progress.add_task("epochs", total=cfg.epochs, info="")
    progress.start()
    return progress, bar


def fit(
    cfg: PretrainConfig,
    data: Dataset,
    log: Callable[[dict[str, float], int], None] | None = None,
    show_progress: bool = False,
) -> tuple[PretrainModel, dict[str, float]]:
    """Train on ``data``; ``log(metrics, step)`` gets the per-epoch losses and held-out metrics."""
    torch.manual_seed(cfg.seed)
    train_idx, held_idx = split(data, cfg.holdout, cfg.seed)
    frames = torch.from_numpy(data.frames)
    labels = torch.from_numpy(data.labels)
    model = PretrainModel(
        cast(tuple[int, int], tuple(cfg.frame_size)),
        cfg.feature_dim,
        movers=cfg.mover_weight > 0,
        road=cfg.road_weight > 0,
    )
    vis_train = data.labels[train_idx, VISIBLE] > 0.5
    mean_box = data.labels[train_idx][vis_train, BOX].mean(axis=0) if vis_train.any() else np.zeros(4, np.float32)
    heads = cast("Mapping[str, nn.Linear]", model.heads)  # every head is an nn.Linear
    with torch.no_grad():  # start the regression heads at the training means
        heads["box"].bias.copy_(torch.from_numpy(mean_box))
        heads["centre"].bias.copy_(torch.from_numpy((mean_box[:2] + mean_box[2:]) / 2))
        mover_train = data.labels[train_idx, MOVER_VISIBLE] > 0.5
        if "mover_box" in heads and mover_train.any():
            heads["mover_box"].bias.copy_(torch.from_numpy(data.labels[train_idx][mover_train, MOVER_BOX].mean(axis=0)))
    opt, sched = _optimiser(cfg, model, len(train_idx))
    rng = np.random.default_rng([cfg.seed, 2])
    held_frames, held_y = frames[held_idx], data.labels[held_idx]
    progress, bar = _epoch_bar(cfg, show_progress)
    held: dict[str, float] = {}
    try:
        for epoch in range(1, cfg.epochs + 1):
            model.train()
            order = train_idx[rng.permutation(len(train_idx))]
            sums: dict[str, float] = {}
            for i in range(0, len(order), cfg.batch_size):
                idx = torch.from_numpy(order[i : i + cfg.batch_size])
                parts = losses(model(frames[idx]), labels[idx])
                loss = total_loss(cfg, parts)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                for k, v in {"loss": loss, **parts}.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach()) * len(idx)
            held = metrics(predict(model, held_frames), held_y, mean_box=mean_box)
            row = {f"pretrain/{k}": v / len(order) for k, v in sums.items()}
            row.update({f"holdout/{k}": v for k, v in held.items() if k not in ("frames", "visible_frames")})
            if log is not None:
                log(row, epoch)
            if progress is not None:
                progress.update(
                    bar,
                    completed=epoch,
                    info=f"loss {row['pretrain/loss']:.3f}  held-out IoU "
                    f"{held.get('iou', float('nan')):.3f}  vis acc {held['visible_accuracy']:.3f}",
                )
    finally:
        if progress is not None:
            progress.stop()
    return model, held


def fit_reconstruction(
    cfg: PretrainConfig,
    data: Dataset,
    log: Callable[[dict[str, float], int], None] | None = None,
    show_progress: bool = False,
) -> tuple[ReconstructionModel, dict[str, float]]:
    """Train the autoencoder on ``data``'s frames alone; the held-out metrics are its reconstruction
    loss and, after the last epoch, a linear probe of the labels from its frozen features (``metrics``
    of ``linear_probe``'s predictions: the labels measure the features, they never train them)."""
    torch.manual_seed(cfg.seed)
    train_idx, held_idx = split(data, cfg.holdout, cfg.seed)
    frames = torch.from_numpy(data.frames)
    model = ReconstructionModel(cast(tuple[int, int], tuple(cfg.frame_size)), cfg.feature_dim)
    rng = np.random.default_rng([cfg.seed, 2])
    mean_frame = _to_float(frames[rng.choice(train_idx, min(len(train_idx), 4096), replace=False)]).mean(
        0, keepdim=True
    )
    opt, sched = _optimiser(cfg, model, len(train_idx))
    held_frames = frames[held_idx]
    progress, bar = _epoch_bar(cfg, show_progress)
    held: dict[str, float] = {}
    try:
        for epoch in range(1, cfg.epochs + 1):
            model.train()
            order = train_idx[rng.permutation(len(train_idx))]
            total_loss = 0.0
            for i in range(0, len(order), cfg.batch_size):
                idx = torch.from_numpy(order[i : i + cfg.batch_size])
                loss = reconstruction_loss(model, frames[idx], mean_frame, cfg.saliency_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total_loss += float(loss.detach()) * len(idx)
            model.eval()
            with torch.no_grad():
                held_loss = float(
                    np.mean(
                        [
                            float(reconstruction_loss(model, held_frames[i : i + 512], mean_frame, cfg.saliency_weight))
                            for i in range(0, len(held_frames), 512)
                        ]
                    )
                )
            row = {"pretrain/loss": total_loss / len(order), "holdout/reconstruction_loss": held_loss}
            if epoch == cfg.epochs:  # the probe reads every training frame's features: once, at the end
                vis = data.labels[train_idx, VISIBLE] > 0.5
                mean_box = data.labels[train_idx][vis, BOX].mean(axis=0) if vis.any() else np.zeros(4, np.float32)
                pred = linear_probe(
                    encode(model.encoder, frames[train_idx]),
                    data.labels[train_idx],
                    encode(model.encoder, held_frames),
                    data.labels[held_idx],
                )
                held = {"reconstruction_loss": held_loss, **metrics(pred, data.labels[held_idx], mean_box=mean_box)}
                row.update(
                    {
                        f"holdout/probe_{k}": v
                        for k, v in held.items()
                        if k not in ("frames", "visible_frames", "reconstruction_loss")
                    }
                )
            if log is not None:
                log(row, epoch)
            if progress is not None:
                progress.update(bar, completed=epoch, info=f"loss {row['pretrain/loss']:.4f}  held-out {held_loss:.4f}")
    finally:
        if progress is not None:
            progress.stop()
    return model, held


def save_weights(model: nn.Module, path: str | Path, metadata: dict[str, str]) -> Path:
    """The encoder and heads as safetensors with string metadata (written atomically)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tmp = p.with_name(p.name + ".tmp")
    save_file(tensors, str(tmp), metadata={k: str(v) for k, v in metadata.items()})
    os.chmod(tmp, 0o644)  # safetensors writes 0600; a weights file is meant to be shared
    os.replace(tmp, p)
    return p


def pretrain(cfg: PretrainConfig, show_progress: bool = False) -> PretrainResult:
    """Generate the data, train, write ``cfg.out``, and log it all as one MLflow run."""
    from csaot_dist.config import ConfigError, flatten
    from csaot_dist.env.maps import MapError
    from csaot_dist.tracking import Tracker
    from csaot_dist.tracking.mlflow_tracker import git_commit

    try:
        maps = map_sources(cfg)
    except MapError as e:
        raise ConfigError(f"maps: {e}") from None
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.torch_threads)
    tracker = Tracker(
        cfg.uri,
        cfg.experiment,
        run_name=f"pretrain-{cfg.frame_size[0]}x{cfg.frame_size[1]}",
        tags={
            "csaot.kind": "pretrain",
            "pretrain.objective": cfg.objective,
            # Label-free features may serve the paper's methods (as its ImageNet ResNet50 does).
            "paper_faithful": str(cfg.objective == "reconstruction").lower(),
            "git_commit": git_commit() or "unknown",
        },
    )
    status = "FAILED"
    try:
        tracker.log_params(flatten(cfg.model_dump(mode="json")))
        t0 = time.perf_counter()
        data = generate(cfg, show_progress=show_progress, maps=maps)
        if len(data.seeds) < 2:
            raise ConfigError(
                f"the data set has {len(data.seeds)} episode(s); holding out whole episodes needs at least 2 "
                "(raise frames or episodes)"
            )
        t1 = time.perf_counter()
        seeds = {"episodes": [data.seeds[0], data.seeds[-1]], "procedural_maps": data.map_seeds}
        tracker.log_params(
            {
                "data.size": len(data),
                "data.episodes": len(data.seeds),
                "data.seeds": json.dumps(seeds),
                "data.visible_fraction": round(float(data.visible.mean()), 4),
            }
        )

        def log(row: dict[str, float], step: int) -> None:
            tracker.log_metrics(row, step)
            tracker.flush()

        trainer = fit_reconstruction if cfg.objective == "reconstruction" else fit
        model, held = trainer(cfg, data, log, show_progress)
        t2 = time.perf_counter()
        metadata = {
            "schema": PRETRAINED_SCHEMA,
            "objective": cfg.objective,
            "mover_weight": str(cfg.mover_weight),
            "road_weight": str(cfg.road_weight),
            "frame_size": json.dumps(list(cfg.frame_size)),
            "feature_dim": str(cfg.feature_dim),
            "data_seeds": json.dumps(seeds),
            "data_size": str(len(data)),
            "data_episodes": str(len(data.seeds)),
            "data_visible_fraction": f"{float(data.visible.mean()):.4f}",
            "maps": json.dumps(sorted(set(data.episode_maps))),
            "epochs": str(cfg.epochs),
            "holdout_metrics": json.dumps({k: round(v, 4) for k, v in held.items()}),
            "mlflow_run_id": tracker.run_id,
            "git_commit": git_commit() or "unknown",
        }
        path = save_weights(model, cfg.out, metadata)
        seconds = {"data_s": t1 - t0, "train_s": t2 - t1}
        tracker.log_metrics(
            {
                **{f"holdout/{k}": v for k, v in held.items()},
                "perf/data_s": seconds["data_s"],
                "perf/train_s": seconds["train_s"],
                "perf/frames_per_s": len(data) / max(t1 - t0, 1e-9),
            },
            cfg.epochs,
        )
        tracker.log_artifact(path, "weights")
        status = "FINISHED"
        return PretrainResult(
            path=path,
            metrics=held,
            data_size=len(data),
            episodes=len(data.seeds),
            run_id=tracker.run_id,
            seconds=seconds,
            metadata=metadata,
        )
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    finally:
        tracker.finish(status)
        torch.set_num_threads(threads)
