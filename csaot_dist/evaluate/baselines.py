"""Policies that are not a trained run: the baseline rows of a results table and the blind control.

Each acts like ``agents.policy.Policy`` where evaluation uses it: ``.roles`` and
``act(obs, state, start, deterministic=True)`` returning an ``ActOutput`` (only ``.actions`` and
``.state`` are used). Baselines take one more keyword, ``info`` (the ground truth of ``obs``'s frame),
which ``evaluate.run_episode`` passes to any policy whose ``act`` has an ``info`` parameter.

- ``ZeroAction`` (``zero-action``): navigation (0, 0) every step: keep the start speed, drive straight.
- ``RandomAction`` (``random``): uniform in the navigation Box, seeded.
- ``FollowTargetPolicy`` (``follow-target``): the privileged scripted driver ``env.scripted.FollowTarget``
  (reads the true poses; an upper reference, not a method), ``distance`` per map
  (``FOLLOW_DISTANCE``: 7 m on SharpLoop, see its docstring; 6 m elsewhere).
- ``ScriptedPolicy(RouteFollower)`` (``route-follower``): the privileged ``env.scripted.RouteFollower``,
  which also knows the target's route (the teacher of ``agents.teacher.kind: route``): a teacher is only
  worth imitating where its own row tracks.
- ``ScriptedPolicy(CornerFollower)`` (``corner-follower``): the privileged receding-horizon
  ``env.corner_follower.CornerFollower`` (route, obstacles and their motion known; ``agents.teacher.kind:
  corner``). Built with the env's default camera and speed limit.
- ``corner-follower-seen``, ``-visible``, ``-no-movers`` (opt-in, never in the default set): the same
  planner told of a moving obstacle from the first frame that shows it on (``info["dynamic_obstacles_in_view"]``;
  its whole beat from then on), only while a frame shows it, or never. Bounds for a student that reads
  only the camera: with memory and perfect inference of a mover's motion, without memory, and blind to movers.
- ``BlindPolicy(policy)``: the blind control: ``policy`` with every camera frame replaced by an
  all-zero (black) frame of the same shape, speed and commands untouched. A policy that tracks as
  well blind as sighted has not learned to use its camera. Black rather than a constant grey: it
  reads unmistakably as "no picture" (what a dead camera delivers); neither is a frame the policy
  ever saw in training, and a constant frame of any value carries no information.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np

from csaot_dist.agents.policy import ActOutput
from csaot_dist.env.corner_follower import CornerFollower
from csaot_dist.env.maps import MapSpec
from csaot_dist.env.scripted import FollowTarget, RouteFollower
from csaot_dist.env.spaces import NAV_BOUND

NAV = "navigation"
RANDOM_SALT = 0x5A4D  # the random baseline's actions: SeedSequence([RANDOM_SALT, seed])
FOLLOW_DISTANCE: dict[str, float] = {"SharpLoop": 7.0}  # metres behind the target; FollowTarget's default elsewhere


def accepts_info(policy: Any) -> bool:
    """Whether ``policy.act`` takes the ``info`` keyword (baselines do, ``Policy`` does not)."""
    try:
        return "info" in inspect.signature(policy.act).parameters
    except (TypeError, ValueError):
        return False


class ZeroAction:
    """Navigation (0, 0): no acceleration, wheels straight."""

    roles = (NAV,)

    def act(
        self,
        obs: dict[str, np.ndarray],
        state: Any,
        start: bool,
        deterministic: bool = True,
        info: dict[str, Any] | None = None,
    ) -> ActOutput:
        return ActOutput(actions={NAV: np.zeros(2, np.float32)}, state={})


class RandomAction:
    """Uniform actions in the navigation Box ``[-NAV_BOUND, NAV_BOUND]²``; the same ``seed`` and episode
    order give the same actions (one generator for the object's life: build one per map and seed)."""

    roles = (NAV,)

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(np.random.SeedSequence([RANDOM_SALT, seed]))

    def act(
        self,
        obs: dict[str, np.ndarray],
        state: Any,
        start: bool,
        deterministic: bool = True,
        info: dict[str, Any] | None = None,
    ) -> ActOutput:
        return ActOutput(actions={NAV: self.rng.uniform(-NAV_BOUND, NAV_BOUND, 2).astype(np.float32)}, state={})


class ScriptedPolicy:
    """A privileged scripted driver (``reset()``, ``act(obs, info)``) as a policy; it needs ``info`` (the
    true tracker and target poses)."""

    roles = (NAV,)

    def __init__(self, driver: Any, name: str) -> None:
        self.driver, self.name = driver, name

    def act(
        self,
        obs: dict[str, np.ndarray],
        state: Any,
        start: bool,
        deterministic: bool = True,
        info: dict[str, Any] | None = None,
    ) -> ActOutput:
        if info is None:
            raise ValueError(f"{self.name} reads the ground truth: call act(..., info=info)")
        if start:
            self.driver.reset()
        return ActOutput(actions={NAV: self.driver.act(obs, info)}, state={})


class FollowTargetPolicy(ScriptedPolicy):
    """``FollowTarget`` as a policy."""

    def __init__(self, control_period: float = 1.0, distance: float = 6.0) -> None:
        super().__init__(FollowTarget(control_period, distance=distance), "follow-target")


class BlindPolicy:
    """``policy`` acting on all-zero frames (the blind control); everything else is passed through."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.roles = tuple(policy.roles)
        self._info = accepts_info(policy)

    def act(
        self,
        obs: dict[str, np.ndarray],
        state: Any,
        start: bool,
        deterministic: bool = True,
        info: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> Any:
        blind = {**obs, "frame": np.zeros_like(obs["frame"])}
        if self._info:
            kwargs["info"] = info
        return self.policy.act(blind, state, start, deterministic=deterministic, **kwargs)

    def __getattr__(self, name: str) -> Any:  # initial_state, eval, ... of the wrapped policy
        if name == "policy":
            raise AttributeError(name)
        return getattr(self.policy, name)


# The baselines by their MLflow ``method`` tag: (map spec, control period, seed) -> a fresh policy.
BASELINES: dict[str, Callable[[MapSpec, float, int], Any]] = {
    "zero-action": lambda spec, period, seed: ZeroAction(),
    "random": lambda spec, period, seed: RandomAction(seed),
    "follow-target": lambda spec, period, seed: FollowTargetPolicy(period, FOLLOW_DISTANCE.get(spec.name, 6.0)),
    "route-follower": lambda spec, period, seed: ScriptedPolicy(
        RouteFollower(spec.target_path(), period), "route-follower"
    ),
    "corner-follower": lambda spec, period, seed: ScriptedPolicy(
        CornerFollower.for_map(spec, period), "corner-follower"
    ),
}
# Bounds, opt-in (``csaot baselines --only ...``): what the planner knows of the moving obstacles.
# (Typed Callable[..., Any]: each lambda binds its movers and name through parameter defaults.)
_BOUNDS: dict[str, Callable[..., Any]] = {
    f"corner-follower-{suffix}": (
        lambda spec, period, seed, movers=movers, name=f"corner-follower-{suffix}": ScriptedPolicy(
            CornerFollower.for_map(spec, period, movers=movers), name
        )
    )
    for suffix, movers in (("seen", "seen"), ("visible", "visible"), ("no-movers", "none"))
}
BASELINES.update(_BOUNDS)


DEFAULT_BASELINES = ("zero-action", "random", "follow-target", "route-follower", "corner-follower")


def make_baseline(name: str, spec: MapSpec, control_period: float = 1.0, seed: int = 0) -> Any:
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; baselines are {', '.join(BASELINES)}")
    return BASELINES[name](spec, control_period, seed)
