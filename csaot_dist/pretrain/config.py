"""``PretrainConfig``: what ``csaot pretrain`` generates and how it trains (YAML + ``--set``, like ``csaot train``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from csaot_dist.config import Section, apply_overrides, read_yaml_mapping, validate_model
from csaot_dist.env.maps import PAPER_MAPS

# Episode i of the data set resets its env with seed ``seed + i`` and procedural map k is generated
# with seed ``seed + k``. Evaluation draws its reset seeds from its own space (``episode_seed``, far
# above 10 million) and generalization's unseen maps use seeds 0, 1, ...; starting at 10 million keeps
# the pretraining data off both (tests/test_pretrain.py checks the first).
DATA_SEED_OFFSET = 10_000_000


class PretrainConfig(Section):
    frame_size: tuple[int, int] = Field(
        (64, 64),
        description="Camera frame (height, width); must equal env.frame_size of the runs that use the encoder.",
    )
    maps: list[str] = Field(
        default_factory=lambda: list(PAPER_MAPS), description="Shipped map names or map YAML paths."
    )
    n_procedural: int = Field(8, ge=0, description="Procedural maps added to `maps` (seeds seed+0, seed+1, ...).")
    procedural_difficulty: tuple[float, float] = Field(
        (0.2, 0.9), description="Difficulty range the procedural maps are spread over (evenly)."
    )
    episodes: int = Field(2000, ge=1, description="Most episodes generated (episode i on map i mod len(maps)).")
    frames: int = Field(40_000, ge=16, description="Frames budget: generation stops once it is reached.")
    lost_patience: int = Field(
        6,
        ge=0,
        le=20,
        description="env.reward.lost_patience of the data episodes: lost-target frames before an episode ends.",
    )
    start_jitter: float = Field(1.5, ge=0, description="env.start_jitter of the data episodes (m, and m/10 rad).")
    workers: int = Field(2, ge=1, description="Processes generating episodes (1: in this process).")
    holdout: float = Field(
        0.1, gt=0, lt=1, description="Fraction of episodes (whole episodes) held out for the metrics."
    )
    epochs: int = Field(15, ge=1)
    batch_size: int = Field(128, ge=1)
    lr: float = Field(1e-3, gt=0, description="Adam learning rate (cosine-decayed to 5 % over the epochs).")
    weight_decay: float = Field(0.0, ge=0)
    box_weight: float = Field(
        10.0, ge=0, description="Weight of the box and centre losses (smooth L1, visible frames)."
    )
    mover_weight: float = Field(
        0.0,
        ge=0,
        description="Weight of two more heads (supervised objective): the box around the moving obstacles' "
        "pixels (smooth L1 x box_weight, frames that show one) and their visibility (BCE). 0: no such heads. "
        "Beyond the paper: features that carry what crosses the road (configs/pretrain_movers.yaml).",
    )
    road_weight: float = Field(
        0.0,
        ge=0,
        description="Weight of a head on the road ahead (supervised objective): sine and cosine of the route's "
        "heading 8 and 16 m on, relative to the tracker's (MSE). 0: no such head. Beyond the paper: features that "
        "show a corner coming (configs/pretrain_scene.yaml).",
    )
    objective: Literal["supervised", "reconstruction"] = Field(
        "supervised",
        description="supervised: the encoder learns the frames' labels (box, centre, visibility, "
        "distance; agents.encoder.kind=pretrained, -gt methods). reconstruction: an autoencoder learns the frames "
        "alone, labels unused except to measure a linear probe on held-out episodes (agents.encoder.kind="
        "autoencoder, allowed in the paper-faithful methods).",
    )
    saliency_weight: float = Field(
        10.0,
        ge=0,
        description="reconstruction: each pixel's squared error is weighted 1 + this x its distance from "
        "the mean training frame, so small objects unlike the background (the cars, obstacles) are not averaged away.",
    )
    seed: int = Field(
        DATA_SEED_OFFSET, ge=0, le=2**61, description="Data seed offset (see DATA_SEED_OFFSET); also seeds the model."
    )
    feature_dim: int = Field(128, ge=8, description="Size of the encoder's feature vector.")
    torch_threads: int = Field(1, ge=1, description="torch threads for training (1 holds up best on a shared machine).")
    out: str = Field("pretrained_encoder.safetensors", description="Where the weights file goes.")
    experiment: str = Field("pretrain", description="MLflow experiment name.")
    uri: str | None = Field(
        None, description="MLflow tracking URI; default MLFLOW_TRACKING_URI or sqlite:///mlflow.db."
    )

    @field_validator("maps")
    @classmethod
    def _some_map(cls, v: list[str]) -> list[str]:
        if any(not m for m in v):
            raise ValueError("map names must not be empty")
        return v

    @model_validator(mode="after")
    def _check(self) -> PretrainConfig:
        if min(self.frame_size) < 36:
            raise ValueError(f"frame_size {tuple(self.frame_size)}: the encoder needs at least 36x36 px")
        lo, hi = self.procedural_difficulty
        if not 0 <= lo <= hi <= 1:
            raise ValueError(
                f"procedural_difficulty {self.procedural_difficulty} must be (lo, hi) with 0 <= lo <= hi <= 1"
            )
        if not self.maps and not self.n_procedural:
            raise ValueError("no maps: give maps or n_procedural > 0")
        for name in ("mover_weight", "road_weight"):
            if getattr(self, name) > 0 and self.objective != "supervised":
                raise ValueError(
                    f"{name} {getattr(self, name)}: its heads are supervised; objective reconstruction "
                    f"uses no labels (set {name}: 0)"
                )
        return self


def pretrain_config_from_dict(data: dict[str, Any] | None, source: str = "<dict>") -> PretrainConfig:
    return validate_model(PretrainConfig, data, "pretrain config", source)


def load_pretrain_config(path: str | Path | None = None, overrides: list[str] | None = None) -> PretrainConfig:
    """A YAML file (or the defaults) plus ``key=value`` overrides; bad keys fail by name (ConfigError)."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        data = read_yaml_mapping(path, "pretrain config")
    if overrides:
        data = apply_overrides(data, overrides)
        source += " + --set"
    return pretrain_config_from_dict(data, source)
