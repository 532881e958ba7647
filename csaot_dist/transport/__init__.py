"""Transport: the zenoh message bus and the safetensors message codec (DESIGN.md "Transport")."""

from csaot_dist.transport.bus import (
    OBS_ALL, STATS_ALL, Bus, BusStats, HandlerError, Publisher, Subscription, TransportError, obs_key, stats_key, traj_key,
    weights_key,
)
from csaot_dist.transport.codec import (
    CodecError, Message, Stats, Weights, decode, encode, fragment_message, parse_fragment, parse_stats,
    parse_weights, stats_message, weights_message,
)

__all__ = [
    "OBS_ALL", "STATS_ALL", "Bus", "BusStats", "CodecError", "HandlerError", "Message", "Publisher", "Stats", "Subscription",
    "TransportError", "Weights", "decode", "encode", "fragment_message", "obs_key", "parse_fragment", "parse_stats",
    "parse_weights", "stats_key", "stats_message", "traj_key", "weights_key", "weights_message",
]
