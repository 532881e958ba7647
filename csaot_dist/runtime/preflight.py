"""What a run checks before it spawns anything (maps load, the encoder's weights fit, zenoh endpoints are
free), importing no torch, Ray or MLflow up front, so that ``csaot train`` names a bad map or a taken port
in about a second instead of after the heavy imports."""

from __future__ import annotations

from pathlib import Path

from csaot_dist.config import Config, ConfigError
from csaot_dist.env.maps import load_map
from csaot_dist.runtime.method_env import train_map_pool
from csaot_dist.transport.zenoh_config import endpoint_in_use


def preflight(cfg: Config) -> list[str]:
    """Fail before spawning anything: maps load, zenoh endpoints are free. Returns the map names."""
    maps = cfg.runtime.train_maps or [cfg.env.map]
    names = []
    for m in maps:
        try:
            names.append(load_map(m).name)
        except (FileNotFoundError, ValueError) as e:
            raise ConfigError(f"runtime.train_maps / env.map: {e}") from None
    proc = cfg.runtime.procedural_train
    if proc.count:  # the workers generate the maps they draw; one here proves the generator runs
        load_map(train_map_pool(cfg)[len(maps)])
        names.append(f"procedural[{proc.seed}..{proc.seed + proc.count - 1}]@{proc.difficulty[0]}-{proc.difficulty[1]}")
    if cfg.agents.encoder.kind in ("pretrained", "autoencoder"):  # the weights file exists and fits env.frame_size
        from csaot_dist.agents.encoders import load_pretrained_encoder

        try:
            load_pretrained_encoder(
                cfg.agents.encoder.weights_path or "",
                (cfg.env.frame_size[0], cfg.env.frame_size[1]),
                label_free=cfg.agents.encoder.kind == "autoencoder",
            )
        except (FileNotFoundError, ValueError) as e:
            raise ConfigError(str(e)) from None
    if cfg.runtime.mode == "ray":
        for ep in cfg.transport.listen:
            if endpoint_in_use(ep):
                raise ConfigError(
                    f"transport.listen: {ep} is already in use (another run or program listens "
                    "there); pick another port, or port 0 for a free one"
                )
        if cfg.transport.zenoh_config and not Path(cfg.transport.zenoh_config).is_file():
            raise ConfigError(f"transport.zenoh_config: file not found: {cfg.transport.zenoh_config}")
    return names
