"""Statistics records shared by the sampler, the messages and the driver's monitor."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class EpisodeStat:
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
