"""A learner's checkpoint: its schema, what it holds (so a resumed run continues exactly), the checks that
refuse one of another schema, role, method or network by name, and the atomic write."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_SCHEMA = 2  # 2: separate critic, visibility head, return statistics


class CheckpointError(ValueError):
    """A checkpoint this version cannot load (another schema, another role)."""


def learner_state(learner: Any) -> dict[str, Any]:
    """Everything a PPOLearner needs to continue exactly: weights, optimizer, counters, RNG states."""
    return {
        "schema": CHECKPOINT_SCHEMA,
        "role": learner.role,
        "method": learner.cfg.agents.method,
        "version": learner.version,
        "epsilon": learner.epsilon,
        "steps_seen": learner.steps_seen,
        "lr_progress": learner.lr_progress,
        "returns": learner.returns.state(),
        "model": learner.agent.role_weights(),
        "optimizer": learner.optimizer.state_dict(),
        "numpy_rng": learner._rng.bit_generator.state,
        "torch_rng": learner._gen.get_state(),
        **({"average": learner.weights(average=True)} if learner.average is not None else {}),
        **(
            {
                "adversary": learner.adversary.state_dict(),
                "adversary_optimizer": learner.adversary_optimizer.state_dict(),
            }
            if learner.adversary is not None
            else {}
        ),
    }


# What a checkpoint keeps when slimmed for archiving (``csaot runs export --slim``): enough to act and be
# evaluated, not to continue training (no optimizer moments, no RNG states).
_SLIM_KEYS = ("schema", "role", "method", "version", "epsilon", "steps_seen", "returns", "model", "average")


def slim_state(state: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint without what only training needs (about a third of the bytes), marked ``slim``."""
    return {**{k: state[k] for k in _SLIM_KEYS if k in state}, "slim": True}


def slim_file(path: str | Path) -> None:
    """Rewrite the checkpoint at ``path`` slimmed (atomically); one already slim is left as it is."""
    state = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not state.get("slim"):
        write_atomically(slim_state(state), path)


def restore(learner: Any, state: dict[str, Any], *, for_training: bool = True) -> None:
    """Load ``learner_state`` into ``learner``, refusing by name a checkpoint of another schema, role,
    method, network shape or AGAC setting. A slim checkpoint (``slim_state``) loads only where
    ``for_training`` is False (evaluation): resumed, its optimizer would silently start again."""
    schema = state.get("schema")
    if schema != CHECKPOINT_SCHEMA:
        hint = (
            (
                " (schema 1 is from before the learning-core fixes: its networks have no separate critic and read the first "
                "layer's sampled actions, so it cannot be migrated; train a new run)"
            )
            if schema == 1
            else ""
        )
        raise CheckpointError(
            f"learner checkpoint schema {schema!r}, this version reads schema {CHECKPOINT_SCHEMA}{hint}"
        )
    if state["role"] != learner.role:
        raise CheckpointError(f"checkpoint is for role {state['role']!r}, this learner is {learner.role!r}")
    if state.get("method", learner.cfg.agents.method) != learner.cfg.agents.method:
        raise CheckpointError(
            f"checkpoint is of method {state['method']!r}, the config's is {learner.cfg.agents.method!r}"
        )
    try:
        learner.agent.load_role_weights(state["model"])
    except ValueError as e:
        raise CheckpointError(f"checkpoint does not fit the config's {learner.role} agent: {e}") from None
    if "average" in state:  # evaluation may act with it whatever the config; training checks below
        try:
            learner.agent.check_role_weights(state["average"])
        except ValueError as e:
            raise CheckpointError(f"the checkpoint's weight average does not fit the config's agent: {e}") from None
        learner.average = {k: v.to(learner.device) for k, v in state["average"].items()}
    else:  # never the fresh learner's copy of its initial weights
        learner.average = None
    learner.version = int(state["version"])
    learner.epsilon = float(state["epsilon"])
    learner.steps_seen = int(state["steps_seen"])
    learner.lr_progress = float(state.get("lr_progress", 0.0))  # older checkpoints: steps_seen alone rebuilds it
    learner.returns.load(state["returns"])
    if state.get("slim"):
        if for_training:
            raise CheckpointError(
                f"the {learner.role} checkpoint holds the weights only (slimmed by `csaot runs export --slim`): "
                "it can be evaluated, not trained further"
            )
        return
    if (learner.cfg.ppo.weight_average is not None) != ("average" in state):
        raise CheckpointError(
            f"checkpoint {'keeps' if 'average' in state else 'keeps no'} weight average, the config's "
            f"ppo.weight_average is {learner.cfg.ppo.weight_average}"
        )
    if (learner.adversary is not None) != ("adversary" in state):
        raise CheckpointError(
            f"checkpoint {'has' if 'adversary' in state else 'has no'} AGAC adversary, the "
            f"config's ppo.agac_coef is {learner.cfg.ppo.agac_coef}"
        )
    learner.optimizer.load_state_dict(state["optimizer"])
    if learner.adversary is not None:
        learner.adversary.load_state_dict(state["adversary"])
        learner.adversary_optimizer.load_state_dict(state["adversary_optimizer"])
    learner._rng.bit_generator.state = state["numpy_rng"]
    learner._gen.set_state(state["torch_rng"])


def write_atomically(state: dict[str, Any], path: str | Path) -> None:
    """Write a checkpoint atomically: a temp file in the same folder, fsynced, then os.replace."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
