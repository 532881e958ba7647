"""Generalised Advantage Estimation over one fragment (Schulman et al. 2016).

Episode ends inside or at the end of a fragment cut the recursion. The fragment's
``bootstrap_value`` (the value of the observation after its last step) continues an episode that
runs past the fragment. An episode that ended — terminated or truncated — is not bootstrapped:
a fragment has no value of a truncated episode's final observation (the step after it is the next
episode's first), and the only truncation the env produces is the map's maximum episode length,
which is part of the task the paper optimises (the undiscounted return up to that length, γ = 1;
"time limits as part of the task", Pardo et al. 2018). Bootstrapping a truncated step from its own
value instead would, with γ = 1, make the value target grow without bound.
"""

from __future__ import annotations

import numpy as np


def gae(
    reward: np.ndarray, value: np.ndarray, done: np.ndarray, bootstrap_value: float, gamma: float, lam: float
) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns (advantage + value), float32 [T], for one fragment."""
    T = len(reward)
    adv = np.zeros(T, np.float32)
    running = 0.0
    for t in reversed(range(T)):
        next_value = bootstrap_value if t == T - 1 else float(value[t + 1])
        alive = 0.0 if done[t] else 1.0
        delta = float(reward[t]) + gamma * next_value * alive - float(value[t])
        running = delta + gamma * lam * alive * running
        adv[t] = running
    return adv, adv + value.astype(np.float32)
