"""The privileged teachers a sampler's envs carry (``agents.teacher``): which driver labels each state,
one per env and map, and DAgger's β, the chance that an episode executes the teacher's actions."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from csaot_dist.config import Config
from csaot_dist.env.corner_follower import CornerFollower
from csaot_dist.env.maps import MapSpec
from csaot_dist.env.scripted import FollowTarget, RouteFollower

Teacher = FollowTarget | RouteFollower | CornerFollower


def corner_teacher(spec: MapSpec, cfg: Config, **overrides: Any) -> CornerFollower:
    """The corner teacher that ``cfg.agents.teacher`` describes, for one map (the env's camera and top speed);
    ``overrides`` replace some of its ``agents.teacher`` settings (a probe's flags)."""
    teacher, env = cfg.agents.teacher.model_copy(update=overrides), cfg.env
    return CornerFollower.for_map(
        spec,
        env.control_period,
        teacher.distance,
        camera_fov=env.camera_fov,
        max_speed=env.max_speed,
        movers=teacher.movers,
        smooth_weight=teacher.smooth,
        accel_smooth_weight=teacher.accel_smooth,
        mover_clearance=teacher.mover_clearance,
        evade=teacher.evade,
        horizon=teacher.horizon,
        **({} if teacher.clearance is None else {"clearance": teacher.clearance}),
    )


def teacher_overrides(cfg: Config, items: list[str]) -> dict[str, Any]:
    """A probe's ``KEY=VALUE`` flags for ``corner_teacher``'s ``overrides``, validated as ``agents.teacher`` (so that
    "4" is a horizon, and a bad key or value is named): ValueError otherwise."""
    raw = dict(item.partition("=")[::2] for item in items)
    if any(not k or not v for k, v in raw.items()):
        raise ValueError(f"teacher overrides take KEY=VALUE, got {items}")
    checked = type(cfg.agents.teacher).model_validate({**cfg.agents.teacher.model_dump(), **raw})
    return {k: getattr(checked, k) for k in raw}


class Teachers:
    """``agents.teacher`` for each (env, map) pair, built on first use (route and corner teachers know the
    map). A corner teacher's obstacle grids (up to a second and ~5 MB a map) are built once per map and
    shared by the envs' shallow copies (its per-episode state is reassigned, never mutated)."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self._made: dict[tuple[int, str], Teacher] = {}
        self._corner_grids: dict[str, CornerFollower] = {}  # one per map: the envs' corner teachers copy it

    def for_env(self, env_key: int, source: str, spec: MapSpec) -> Teacher | None:
        teacher, env = self.cfg.agents.teacher, self.cfg.env
        if not teacher.enabled:
            return None
        key = (env_key, source)
        if key not in self._made:
            if teacher.kind == "route":
                made: Teacher = RouteFollower(spec.target_path(), env.control_period, teacher.distance)
            elif teacher.kind == "corner":
                if source not in self._corner_grids:
                    self._corner_grids[source] = corner_teacher(spec, self.cfg)
                made = copy.copy(self._corner_grids[source])
                made.reset()
            else:
                made = FollowTarget(env.control_period, teacher.distance)
            self._made[key] = made
        return self._made[key]

    def evasion(self, teacher: Teacher | None) -> bool:
        """``agents.teacher.evasion_weight`` or ``takeover``: whether ``teacher`` labels each state with its mover-blind
        plan too (``CornerFollower.act_and_blind``); where the two labels part, the movers made the difference."""
        t = self.cfg.agents.teacher
        if (t.evasion_weight == 0 and t.takeover <= 0) or teacher is None:
            return False
        assert isinstance(teacher, CornerFollower)  # config validation: both need kind=corner
        return True

    def takes_over(self, rng: np.random.Generator) -> bool:
        """``agents.teacher.takeover``: whether the next episode the student drives hands the wheel to the teacher
        on its evasion steps."""
        p = self.cfg.agents.teacher.takeover
        return p > 0 and bool(rng.random() < p)

    def drives(self, rng: np.random.Generator, navigation_version: int) -> bool:
        """DAgger's β (``agents.teacher.drive``): whether the next episode executes the teacher's actions. Its
        decay counts env steps of learner data as the navigation weights' version × the steps of one update."""
        t = self.cfg.agents.teacher
        beta = t.drive
        if t.drive_decay_steps:
            steps = max(navigation_version, 0) * self.cfg.ppo.batch_fragments * self.cfg.runtime.fragment_length
            beta *= max(0.0, 1.0 - steps / t.drive_decay_steps)
        return bool(rng.random() < beta)
