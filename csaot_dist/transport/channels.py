"""The bus's parts: key checks, its counters, a publisher and a subscription (``bus.Bus`` makes them)."""

from __future__ import annotations

import re
import threading
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from csaot_dist.transport.codec import encode

_PART = re.compile(r"[A-Za-z0-9_.:+=,-]+")  # no zenoh specials (* $ # ? /), no '@' (admin/verbatim chunks)


def check_part(part: str, what: str) -> str:
    if not isinstance(part, str) or not _PART.fullmatch(part):
        raise ValueError(
            f"invalid {what} {part!r}: must be non-empty and use only letters, digits and "
            "_ . : + = , - (no '*', '$', '/', '#', '?', '@' or spaces)"
        )
    return part


def check_key(key: str, *, pattern: bool = False) -> str:
    """A key relative to csaot/{run}/; ``pattern`` also allows whole-chunk wildcards * and **."""
    if not isinstance(key, str) or not key:
        raise ValueError(f"invalid key {key!r}: must be a non-empty string like 'traj/navigation'")
    for part in key.split("/"):
        if not (pattern and part in ("*", "**")):
            check_part(part, f"key part of {key!r}")
    return key


@dataclass(frozen=True)
class BusCounts:
    bytes_sent: int
    bytes_received: int
    messages_sent: int
    messages_received: int  # valid messages handed to handlers
    rejected: dict[str, int]  # per subscribed key
    handler_errors: dict[str, int]


class Counters:
    """Counters touched from zenoh's threads and the caller's; one lock keeps ``+=`` exact."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.bytes_sent = self.bytes_received = self.messages_sent = self.messages_received = 0
        self.rejected: Counter[str] = Counter()
        self.handler_errors: Counter[str] = Counter()

    def sent(self, n: int) -> None:
        with self.lock:
            self.bytes_sent += n
            self.messages_sent += 1

    def snapshot(self) -> BusCounts:
        with self.lock:
            return BusCounts(
                self.bytes_sent,
                self.bytes_received,
                self.messages_sent,
                self.messages_received,
                dict(self.rejected),
                dict(self.handler_errors),
            )


class Publisher:
    """A declared zenoh publisher on one key (BLOCK congestion control, reliable)."""

    def __init__(
        self,
        key: str,
        zpub: zenoh.Publisher,
        limit: int,
        counters: Counters,
        check_usable: Callable[[], None],
        on_close: Callable[[str], None],
    ) -> None:
        self.key = key
        self._zpub, self._limit, self._counters = zpub, limit, counters
        self._check_usable, self._on_close = check_usable, on_close

    def put(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, str]) -> int:
        """Encode and send; returns the bytes sent."""
        return self.put_encoded(encode(arrays, meta))

    def put_encoded(self, payload: bytes) -> int:
        """Send an already encoded payload (e.g. weights encoded once for publisher and queryable)."""
        limit = self._limit
        if len(payload) > limit:
            raise ValueError(
                f"message of {len(payload)} bytes on {self.key!r} exceeds "
                f"transport.max_payload_bytes={limit}; receivers would reject it"
            )
        self._check_usable()
        self._zpub.put(payload)
        self._counters.sent(len(payload))
        return len(payload)

    def has_subscribers(self) -> bool:
        return bool(self._zpub.matching_status)

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait until some subscriber matches (declarations propagate asynchronously); True if one does."""
        ev = threading.Event()

        def on_status(status: Any) -> None:
            if status.matching:
                ev.set()

        listener = self._zpub.declare_matching_listener(on_status)
        try:
            return self.has_subscribers() or ev.wait(timeout)
        finally:
            listener.undeclare()

    def close(self) -> None:
        self._on_close(self.key)
        self._zpub.undeclare()


class Subscription:
    """A subscriber (or queryable) of the bus; counts what it received, rejected and failed on."""

    def __init__(self, key: str) -> None:
        self.key = key
        self.received = 0
        self.rejected = 0
        self.handler_errors = 0
        self._zobj: Any = None

    def close(self) -> None:
        if self._zobj is not None:
            self._zobj.undeclare()
            self._zobj = None
