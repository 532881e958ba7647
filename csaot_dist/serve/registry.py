"""Log a trained run's tracker as one MLflow ``pyfunc`` model (every role of its method, its config and
frozen encoder; weights as safetensors), register it in the run's Model Registry, and load it back."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from csaot_dist.serve.tracker_model import (
    ARTIFACT_CONFIG,
    ARTIFACT_ENCODER,
    OBS_KEYS,
    WEIGHTS_PREFIX,
    TrackerError,
    TrackerModel,
    model_code_path,
)
from csaot_dist.tracking import resolve_uri

MODEL_NAME = "tracker"  # the model's name inside its run (runs/<id>/tracker)


def default_model_name(cfg: Any) -> str:
    """``{method}-{train map}``: e.g. ``csaot-SingleTurn`` (``all-maps`` for a run on several maps)."""
    maps = cfg.runtime.train_maps or [cfg.env.map]
    where = maps[0] if len(maps) == 1 and not cfg.runtime.procedural_train.count else "all-maps"
    return f"{cfg.agents.method}-{Path(str(where)).stem}"


def example_input(model: TrackerModel, batch: int = 1) -> dict[str, np.ndarray]:
    """A valid input of ``batch`` rows: blank frames, zero speed and controls, episode starts, zero state."""
    h, w = model.cfg.env.frame_size
    x: dict[str, np.ndarray] = {"frame": np.zeros((batch, h, w, 3), np.uint8)}
    for key in OBS_KEYS:
        x[key] = np.zeros((batch, 1), np.float32)
    for key in model.extra_keys:
        x[key] = np.ones((batch, model.cfg.env.lidar_rays), np.float32)
    x["start"] = np.ones(batch, np.bool_)
    return {**x, **model.initial_state(batch)}


def log_tracker(run_id: str, *, uri: str | None = None, name: str | None = None, checkpoint: Any = None) -> Any:
    """Log run ``run_id``'s tracker as a model of that run and, with ``name``, register it (a new version
    of ``name``). Returns MLflow's ``ModelInfo`` (``registered_model_version`` set when registered)."""
    import mlflow
    from safetensors.torch import save_file

    from csaot_dist import __version__
    from csaot_dist.evaluate.episodes import EvalError
    from csaot_dist.evaluate.trained import get_training_run, load_weights
    from csaot_dist.tracking import load_run_config

    try:
        get_training_run(uri, run_id)  # a clear error for an unknown run
        cfg = load_run_config(uri, run_id)
        weights = load_weights(cfg, run_id, uri, checkpoint)
    except EvalError as e:
        raise TrackerError(str(e)) from None
    tmp = Path(tempfile.mkdtemp(prefix="csaot-model-"))
    try:
        artifacts = {ARTIFACT_CONFIG: str(tmp / "config.yaml")}
        (tmp / "config.yaml").write_text(cfg.to_yaml())
        if cfg.agents.encoder.weights_path:
            src = Path(cfg.agents.encoder.weights_path)
            if not src.is_file():
                raise TrackerError(f"the run's encoder weights {src} are not here: the model must carry them")
            artifacts[ARTIFACT_ENCODER] = str(shutil.copy(src, tmp / src.name))
        for role, tensors in weights.items():
            path = tmp / f"{role}.safetensors"
            save_file({k: v.contiguous() for k, v in tensors.items()}, str(path))
            artifacts[f"{WEIGHTS_PREFIX}{role}"] = str(path)
        model = TrackerModel()
        model.load(artifacts)  # the same load as MLflow's: what is logged is known to load
        example = example_input(model)
        signature = mlflow.models.infer_signature(example, model.step(example))
        previous = mlflow.get_tracking_uri()
        mlflow.set_tracking_uri(resolve_uri(uri))
        try:
            with mlflow.start_run(run_id=run_id):
                info = mlflow.pyfunc.log_model(
                    name=MODEL_NAME,
                    python_model=model_code_path(),
                    artifacts=artifacts,
                    signature=signature,
                    input_example=example,
                    registered_model_name=name,
                    pip_requirements=[f"csaot_dist=={__version__}"],
                    metadata={"method": cfg.agents.method, "frame_size": list(cfg.env.frame_size)},
                )
        finally:
            mlflow.set_tracking_uri(previous)
        return info
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def load_tracker(
    model_uri: str, *, uri: str | None = None, method: str | None = None, frame_size: tuple[int, int] | None = None
) -> TrackerModel:
    """The ``TrackerModel`` behind ``model_uri`` (``models:/NAME/VERSION``, ``runs:/RUN/tracker``), or a
    ``TrackerError`` naming what does not exist; with ``method`` or ``frame_size``, also one naming a model
    of another method or frame size than the caller's."""
    import mlflow
    from mlflow.exceptions import MlflowException

    previous = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(resolve_uri(uri))
    try:
        loaded = mlflow.pyfunc.load_model(model_uri)
    except MlflowException as e:
        raise TrackerError(f"no model {model_uri!r} in the MLflow store {resolve_uri(uri)}: {e.message}") from None
    finally:
        mlflow.set_tracking_uri(previous)
    model = loaded.unwrap_python_model()
    if not isinstance(model, TrackerModel):
        raise TrackerError(f"{model_uri!r} is not a csaot_dist tracker (its model is {type(model).__name__})")
    if method is not None and model.cfg.agents.method != method:
        raise TrackerError(f"{model_uri!r} is a {model.cfg.agents.method} tracker, not {method}")
    if frame_size is not None and tuple(model.cfg.env.frame_size) != tuple(frame_size):
        raise TrackerError(
            f"{model_uri!r} sees {tuple(model.cfg.env.frame_size)} frames, not {tuple(frame_size)}: "
            "its env must use env.frame_size as the model's (tracker.cfg.env)"
        )
    return model


def model_source_run(model_uri: str, *, uri: str | None = None) -> str:
    """The training run a model was logged from (``models:/NAME/VERSION`` or ``runs:/RUN/...``)."""
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    if model_uri.startswith("runs:/"):
        return model_uri[len("runs:/") :].split("/", 1)[0]
    if not model_uri.startswith("models:/") or model_uri.count("/") != 2:
        raise TrackerError(f"--model {model_uri!r}: expected models:/NAME/VERSION or runs:/RUN_ID/{MODEL_NAME}")
    name, version = model_uri[len("models:/") :].split("/")
    try:
        run_id = MlflowClient(tracking_uri=resolve_uri(uri)).get_model_version(name, version).run_id
    except MlflowException as e:
        raise TrackerError(f"no model {model_uri!r} in the MLflow store {resolve_uri(uri)}: {e.message}") from None
    if not run_id:
        raise TrackerError(f"{model_uri!r} was not logged from a training run (no source run to nest under)")
    return run_id


def trained_weights(model: TrackerModel) -> tuple[Any, dict[str, Any]]:
    """(config, role -> weights) of a loaded tracker, as the evaluation job takes them."""
    return model.cfg, {r: model.policy.role_weights(r) for r in model.roles}
