"""What workers and learners report about themselves: a worker's id (its slot and incarnation), the record of
a finished episode (it travels on stats/episode/{worker}) and the process's resident memory."""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field


@dataclass
class EpisodeRecord:
    map: str
    length: int
    cumulative_reward: float
    terminated: bool
    collision: bool
    worker_id: str
    role_returns: dict[str, float] = field(default_factory=dict)


def process_rss_mb() -> float:
    """Resident memory of this process in MiB (workers and learners report it: the leak check)."""
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def new_worker_id(slot: int) -> str:
    """``w3-1a2b3c4d``: the actor slot, and a suffix that changes with every (re)start of it."""
    return f"w{slot}-{uuid.uuid4().hex[:8]}"


def incarnation_number(worker_id: str) -> int:
    """``w3-1a2b3c4d`` -> 0x1a2b3c4d: what tells this (re)start of the slot from the others."""
    return int(worker_id.split("-", 1)[1], 16)


def worker_slot(worker_id: str) -> int:
    """``w3-1a2b3c4d`` -> 3; -1 for an id of another form."""
    head = worker_id.split("-", 1)[0]
    return int(head[1:]) if head[:1] == "w" and head[1:].isdigit() else -1
