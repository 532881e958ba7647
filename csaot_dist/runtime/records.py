"""What workers and learners report about themselves: the record of a finished episode (it travels on
stats/episode/{worker}) and the process's resident memory."""

from __future__ import annotations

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
