"""Runtime messages on top of the transport codec's typed helpers (weights, stats).

Keys (relative to ``csaot/{run}/``): ``traj/{role}``, ``traj/obs/{worker}``, ``weights/{role}``, ``stats/episode/{worker}``,
``stats/steps/{worker}``, ``stats/learner/{role}``, ``stats/worker/{worker}``. Stats travel as JSON
scalars in the safetensors metadata (``kind: stats``); ``source`` says what they are
(``episode/<worker>``, ``steps/<worker>``, ``learner/<role>``, ``worker/<worker>``). Decoders raise
``CodecError`` on anything that does not fit, so a receiver counts and skips it.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from csaot_dist.fragment import Fragment, observations_payload, stripped_payload
from csaot_dist.runtime.stats import EpisodeStat
from csaot_dist.transport import obs_key, traj_key
from csaot_dist.transport.codec import CodecError, Message, parse_stats, parse_weights, stats_message, weights_message

MAX_NAME = 200


def _parse(msg: Message, kind: str) -> tuple[str, dict]:
    """(sender id, values) of a ``{kind}/<id>`` stats message."""
    stats = parse_stats(msg)
    prefix, _, ident = stats.source.partition("/")
    if prefix != kind or not ident or len(ident) > MAX_NAME:
        raise CodecError(f"expected a {kind}/<id> stats message, got source {stats.source!r}")
    return ident, stats.values


def _number(values: dict, name: str, *, integer: bool = False) -> float:
    v = values.get(name)
    if (
        isinstance(v, bool)
        or not isinstance(v, (int, float))
        or (integer and not isinstance(v, int))
        or not math.isfinite(v)
    ):
        raise CodecError(f"stats value {name!r}: expected a finite {'integer' if integer else 'number'}, got {v!r}")
    return v


# ---------------------------------------------------------------------------------- trajectories
def window_messages(window: list[Fragment], ref: int, share: bool, compress: bool = True):
    """(key, arrays, meta) of one env window's messages, in sending order. ``share``: the window's
    observations once on ``traj/obs/{worker}`` (``ref`` numbers the window; ``compress``: frames as
    zlib), then every role's fragment without them on ``traj/{role}``; else every role's whole fragment."""
    if not share:
        return [(traj_key(f.role), *f.to_arrays()) for f in window]
    return [
        (obs_key(window[0].worker_id), *observations_payload(window[0], ref, compress=compress)),
        *((traj_key(f.role), *stripped_payload(f, ref)) for f in window),
    ]


# ------------------------------------------------------------------------------------- weights
def encode_weights(role: str, version: int, epsilon: float, tensors: dict[str, torch.Tensor]):
    return weights_message(role, version, epsilon, {k: t.detach().cpu().numpy() for k, t in tensors.items()})


def decode_weights(msg: Message) -> tuple[str, int, float, dict[str, torch.Tensor]]:
    w = parse_weights(msg)
    return w.role, w.version, w.epsilon, {k: torch.from_numpy(np.ascontiguousarray(a)) for k, a in w.tensors.items()}


# ---------------------------------------------------------------------------------------- stats
def encode_episode(ep: EpisodeStat):
    values = {
        "map": ep.map,
        "length": int(ep.length),
        "cumulative_reward": float(ep.cumulative_reward),
        "terminated": bool(ep.terminated),
        "collision": bool(ep.collision),
        **{f"return/{r}": float(v) for r, v in ep.role_returns.items()},
    }
    return stats_message(f"episode/{ep.worker_id}", values)


def decode_episode(msg: Message) -> EpisodeStat:
    worker, v = _parse(msg, "episode")
    name = v.get("map")
    if not isinstance(name, str) or not 0 < len(name) <= MAX_NAME:
        raise CodecError(f"episode map name invalid: {name!r}")
    length = int(_number(v, "length", integer=True))
    if length < 0:
        raise CodecError(f"episode length negative: {length}")
    if not isinstance(v.get("terminated"), bool) or not isinstance(v.get("collision"), bool):
        raise CodecError("episode terminated/collision must be booleans")
    roles = {k.split("/", 1)[1]: float(_number(v, k)) for k in v if k.startswith("return/")}
    return EpisodeStat(
        map=name,
        length=length,
        cumulative_reward=float(_number(v, "cumulative_reward")),
        terminated=v["terminated"],
        collision=v["collision"],
        worker_id=worker,
        role_returns=roles,
    )


def encode_steps(worker_id: str, seq: int, steps: int):
    return stats_message(f"steps/{worker_id}", {"seq": int(seq), "steps": int(steps)})


def decode_steps(msg: Message) -> tuple[str, int, int]:
    worker, v = _parse(msg, "steps")
    seq, steps = int(_number(v, "seq", integer=True)), int(_number(v, "steps", integer=True))
    if not 0 <= steps <= 10_000_000:
        raise CodecError(f"steps out of range: {steps}")
    return worker, seq, steps


def encode_scalars(kind: str, source: str, values: dict[str, float]):
    return stats_message(f"{kind}/{source}", {k: float(v) for k, v in values.items() if math.isfinite(v)})


def decode_scalars(msg: Message, kind: str) -> tuple[str, dict[str, float]]:
    source, v = _parse(msg, kind)
    return source, {k: float(_number(v, k)) for k in v}
