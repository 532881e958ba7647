"""A trained run's weights: from its MLflow run's checkpoint artifacts, a folder of ``{role}.pt`` files,
or the paths ``driver.train`` returns; every role of the config's method, or a clear error naming what is missing."""

from __future__ import annotations

import tempfile
from pathlib import Path

from csaot_dist.agents.role_agent import roles_for
from csaot_dist.config import Config
from csaot_dist.evaluate.episodes import EvalError, Weights
from csaot_dist.tracking import resolve_uri


def mlflow_client(uri: str | None):
    """The MLflow client of the store ``uri`` resolves to (``tracking.resolve_uri``)."""
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=resolve_uri(uri))


def get_training_run(uri: str | None, run_id: str):
    from mlflow.exceptions import MlflowException

    try:
        return mlflow_client(uri).get_run(run_id)
    except MlflowException:
        raise EvalError(f"unknown run id {run_id!r} in MLflow store {resolve_uri(uri)}") from None


def load_weights(cfg: Config, run_id: str, uri: str | None, checkpoint: str | Path | dict[str, str] | None) -> Weights:
    """The trained weights of every role of ``cfg``'s method.

    ``checkpoint``: None → the run's ``checkpoints/{role}.pt`` MLflow artifacts; a directory → its
    ``{role}.pt`` files; a dict → role → checkpoint file (what ``driver.train`` returns).
    """
    from mlflow.artifacts import download_artifacts
    from mlflow.exceptions import MlflowException

    roles = roles_for(cfg.agents.method)
    if checkpoint is None:
        # The weights are read into memory, so the downloaded files need not outlive this call.
        with tempfile.TemporaryDirectory(prefix="csaot-eval-ckpt-") as tmp:
            paths: dict[str, Path] = {}
            for role in roles:
                try:
                    paths[role] = Path(
                        download_artifacts(
                            run_id=run_id,
                            artifact_path=f"checkpoints/{role}.pt",
                            dst_path=tmp,
                            tracking_uri=resolve_uri(uri),
                        )
                    )
                except (MlflowException, OSError) as e:
                    raise EvalError(
                        f"run {run_id} has no checkpoint artifact checkpoints/{role}.pt ({e}); was it "
                        "trained with tracking.log_checkpoints=false, stopped early, or exported with `csaot runs export "
                        "--leave-out`? pass --checkpoint DIR"
                    ) from None
            return _load_checkpoints(cfg, paths)
    if isinstance(checkpoint, dict):
        return _load_checkpoints(cfg, {r: Path(checkpoint[r]) for r in roles if r in checkpoint})
    return _load_checkpoints(cfg, {r: Path(checkpoint) / f"{r}.pt" for r in roles})


def _load_checkpoints(cfg: Config, paths: dict[str, Path]) -> Weights:
    from csaot_dist.ppo import PPOLearner
    from csaot_dist.ppo.checkpoint import CheckpointError

    weights: Weights = {}
    for role in roles_for(cfg.agents.method):
        p = paths.get(role)
        if p is None or not p.is_file():
            raise EvalError(f"checkpoint for role {role!r} not found: {p}")
        try:
            learner = PPOLearner.load(p, cfg, for_training=False)
            weights[role] = learner.weights(average=cfg.agents.weights == "average")
        except CheckpointError as e:  # another schema, role or setting: the user's to fix, not a traceback
            raise EvalError(f"checkpoint {p}: {e}") from None
    return weights
