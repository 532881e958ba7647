"""``agents.mover_shaping``: a privileged, shaped term on navigation's training reward for the nearest
moving obstacle (*-gt only). Pure functions of the env's info dicts; the sampler adds the term to the
reward it ships for navigation and to nothing else (episode CR stays the env's reward)."""

from __future__ import annotations

from typing import Any

from csaot_dist.config import MoverShapingConfig
from csaot_dist.env.truth import nearest_mover


def mover_potential(distance: float | None, coef: float, reach: float) -> float:
    """Φ = −coef·max(0, 1 − d/reach): −coef with the mover's centre on the tracker's, 0 from ``reach`` m out
    and where there is no mover (``distance`` None)."""
    if distance is None:
        return 0.0
    return -coef * max(0.0, 1.0 - distance / reach)


def info_potential(info: dict[str, Any], cfg: MoverShapingConfig) -> float:
    """Φ of the state an info dict describes."""
    near = nearest_mover(info)
    return mover_potential(None if near is None else near[1], cfg.coef, cfg.reach)


def shaping_term(phi_before: float, phi_after: float, gamma: float, cfg: MoverShapingConfig) -> float:
    """What navigation's reward gets for a step from a state of potential ``phi_before`` to one of
    ``phi_after``: γ·Φ(s') − Φ(s) (potential-based), or Φ(s') (``cfg.potential`` False)."""
    return gamma * phi_after - phi_before if cfg.potential else phi_after
