"""Transport: bytes between processes, knowing no message types (docs/design.md, "Transport").

``codec``: named arrays + string metadata as one safetensors buffer, decoded as hostile input;
``bus``: a zenoh session scoped to one run (publish/subscribe, query, liveliness); ``zenoh_config``: its
config and endpoints; ``security``: who may join a bus and what each member may do (passwords, access
rules, TLS). The system's messages, keys and access rules are ``csaot_dist.runtime.messages``.
"""

from csaot_dist.transport.bus import Bus, BusCounts, Publisher, Subscription
from csaot_dist.transport.codec import CodecError, Message, SchemaMismatch, decode, encode
from csaot_dist.transport.errors import TransportError

__all__ = [
    "Bus",
    "BusCounts",
    "CodecError",
    "Message",
    "Publisher",
    "SchemaMismatch",
    "Subscription",
    "TransportError",
    "decode",
    "encode",
]
