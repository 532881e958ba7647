"""The methods, in one table: what tells them apart (roles, the paper's or beyond it, what each sets on a
base config, its name in tables, the baseline it is compared with).

``csaot`` is the paper's method (four role agents, each on its own PPO and task reward) and ``single``
its SingleAgent baseline; the ``-gt`` variants go beyond the paper (ground-truth training signals:
supervised first layer, privileged critic), and a paper-faithful method refuses those switches by name
(``config.AgentsConfig``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

ROLES: tuple[str, ...] = ("detection", "movement", "obstacle", "navigation")
FIRST_LAYER: tuple[str, ...] = ("detection", "movement", "obstacle")
_GT_CRITIC = {"separate": True, "privileged": True}


@dataclass(frozen=True)
class Method:
    name: str  # agents.method, and the MLflow tag ``method``
    label: str  # its name in results tables and figures
    layout: str  # "csaot": the four roles; "single": one navigation agent
    paper_faithful: bool  # the paper's method or baseline (tag ``paper_faithful``); else beyond the paper
    # What the method sets on top of a base config (generalization cells, benchmarks): the same as
    # configs/{csaot,single}_*.yaml for the paper's pair; the -gt variants add the switches each can use.
    preset: Mapping[str, Any] = field(default_factory=dict)
    baseline: str | None = None  # the method a difference table compares it with
    table_suffix: str = ""  # of those tables' names

    @property
    def roles(self) -> tuple[str, ...]:
        return ROLES if self.layout == "csaot" else ("navigation",)

    @property
    def label_with_learners(self) -> str:
        """``CSAOT (4 learners)``, ``SingleAgent (1 learner)``: a benchmark row's name."""
        n = len(self.roles)
        return f"{self.label} ({n} learner{'s' if n > 1 else ''})"


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("csaot", "CSAOT", "csaot", True, {"agents": {"method": "csaot"}}, baseline="single"),
        Method("single", "SingleAgent", "single", True,
               {"agents": {"method": "single", "use_mop": False, "task_rewards": False}}),
        Method("csaot-gt", "CSAOT-gt", "csaot", False,
               {"agents": {"method": "csaot-gt", "first_layer": "supervised", "critic": _GT_CRITIC}},
               baseline="single-gt", table_suffix="_gt"),
        Method("single-gt", "SingleAgent-gt", "single", False,
               {"agents": {"method": "single-gt", "use_mop": False, "task_rewards": False, "first_layer": "ppo",
                           "critic": _GT_CRITIC}}),
    )
}  # fmt: skip
PAPER_METHODS = tuple(n for n, m in METHODS.items() if m.paper_faithful)


def method(name: str) -> Method:
    """The method ``name``; a ValueError naming the methods otherwise."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; methods are {', '.join(METHODS)}")
    return METHODS[name]
