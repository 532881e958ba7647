"""A trained tracker as an MLflow model (csaot_dist/serve): logged from code with safetensors weights,
registered, loaded in a fresh process with no Ray or zenoh, stepped in lockstep with its state explicit,
evaluated with ``csaot eval --model``; bad names, models and inputs are clear errors."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mlflow import MlflowClient
from mlflow.pyfunc import PythonModel
from typer.testing import CliRunner

from csaot_dist.cli import app
from csaot_dist.config import load_config
from csaot_dist.serve.registry import example_input, load_tracker, log_tracker, model_source_run
from csaot_dist.serve.tracker_model import TrackerError

REPO = Path(__file__).resolve().parents[1]

# README, "Use a trained tracker in your own loop": the same lines (the test runs them as a script).
README_LOOP = """
import gymnasium as gym
import mlflow
import numpy as np

import csaot_dist  # registers csaot/Tracking-v0

model = mlflow.pyfunc.load_model("models:/csaot-SingleTurn/1")
tracker = model.unwrap_python_model()
env = gym.make("csaot/Tracking-v0", map="SingleTurn", config=tracker.cfg.env)
obs, info = env.reset(seed=0)
state, start, done, steps = tracker.initial_state(batch=1), True, False, 0
while not done:
    batch = {k: np.asarray(v)[None] for k, v in obs.items()}  # one row: frame, speed, acceleration, steering
    out = model.predict({**batch, "start": np.array([start]), **state})
    state = {k: out[k] for k in state}  # the LSTM state, carried by the caller
    obs, reward, terminated, truncated, info = env.step(out["navigation"][0])
    done, start, steps = terminated or truncated, False, steps + 1
print("episode length", steps)
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A smoke run trained for a few hundred steps in serial mode, registered as csaot-SingleTurn/1 by
    ``csaot train``'s own end (tracking.register_model), in its own MLflow store."""
    root = tmp_path_factory.mktemp("serve-store")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        out = CliRunner().invoke(
            app,
            [
                "train",
                "-c",
                str(REPO / "configs" / "smoke.yaml"),
                "--no-progress",
                "--set",
                "runtime.mode=serial",
                "--set",
                "runtime.budget.env_steps=300",
                "--set",
                f"runtime.checkpoint_dir={root / 'ckpt'}",
            ],
        )
        assert out.exit_code == 0, out.output
        assert "registered as models:/csaot-SingleTurn/1" in out.output
        client = MlflowClient(uri)
        (version,) = client.search_model_versions("name='csaot-SingleTurn'")
        yield uri, version.run_id, root


def test_the_registered_model_loads_in_a_fresh_process_and_tracks_in_lockstep(trained):
    uri, run_id, root = trained
    script = root / "loop.py"
    script.write_text(README_LOOP)
    env = {"MLFLOW_TRACKING_URI": uri, "PATH": "", "HOME": str(root)}
    proc = subprocess.run([sys.executable, str(script)], cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "episode length" in proc.stdout
    steps = int(proc.stdout.split("episode length")[1].split()[0])
    assert 1 <= steps <= 15
    # Nothing of Ray or zenoh was loaded to use the model.
    probe = textwrap.dedent("""
        import sys, mlflow
        m = mlflow.pyfunc.load_model("models:/csaot-SingleTurn/1")
        print(sorted(k for k in sys.modules if k.split(".")[0] in ("ray", "zenoh")))
    """)
    out = subprocess.run([sys.executable, "-c", probe], cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr[-2000:]


def test_predict_is_the_policys_deterministic_step_and_rows_are_independent(trained):
    """Two rows stepped together give each row's result alone, and the actions are the trained policy's
    Beta means (the evaluation job's)."""
    uri, run_id, _ = trained
    model = load_tracker("models:/csaot-SingleTurn/1", uri=uri)
    rng = np.random.default_rng(0)
    x = example_input(model, batch=2)
    x["frame"] = rng.integers(0, 256, x["frame"].shape, dtype=np.uint8)
    x["speed"] = np.array([[2.0], [5.0]], np.float32)
    both = model.step(x)
    for i in range(2):
        one = model.step({k: v[i : i + 1] for k, v in x.items()})
        for k in both:
            np.testing.assert_allclose(both[k][i : i + 1], one[k], atol=1e-5)
    # The next step continues from the returned state (not from zero): it differs from a fresh start.
    y = {**x, "start": np.zeros(2, np.bool_), **{k: both[k] for k in model.initial_state(2)}}
    assert not np.allclose(model.step(y)["h_navigation"], both["h_navigation"])
    from csaot_dist.evaluate.trained import load_weights
    from csaot_dist.tracking import load_run_config

    cfg = load_run_config(uri, run_id)
    weights = load_weights(cfg, run_id, uri, None)
    for role, tensors in weights.items():
        mine = model.policy.role_weights(role)
        assert set(mine) == set(tensors) and all(np.array_equal(mine[k].numpy(), tensors[k].numpy()) for k in mine)


def test_bad_names_models_and_inputs_are_clear_errors(trained):
    uri, run_id, _ = trained
    with pytest.raises(TrackerError, match="no model 'models:/nope/1'"):
        load_tracker("models:/nope/1", uri=uri)
    with pytest.raises(TrackerError, match="no model 'models:/csaot-SingleTurn/9'"):
        model_source_run("models:/csaot-SingleTurn/9", uri=uri)
    with pytest.raises(TrackerError, match="expected models:/NAME/VERSION"):
        model_source_run("csaot-SingleTurn", uri=uri)
    with pytest.raises(TrackerError, match="unknown run id|no run"):
        log_tracker("0" * 32, uri=uri, name="x")
    model = load_tracker("models:/csaot-SingleTurn/1", uri=uri)
    h, w = model.cfg.env.frame_size
    with pytest.raises(TrackerError, match="is a csaot tracker, not single"):
        load_tracker("models:/csaot-SingleTurn/1", uri=uri, method="single")
    with pytest.raises(TrackerError, match=rf"sees \({h}, {w}\) frames, not \(84, 84\)"):
        load_tracker("models:/csaot-SingleTurn/1", uri=uri, frame_size=(84, 84))
    good = example_input(model)
    with pytest.raises(TrackerError, match=rf"frame: expected uint8 \[B, {h}, {w}, 3\] \(this model's frame size\)"):
        model.step({**good, "frame": np.zeros((1, h * 2, w * 2, 3), np.uint8)})
    with pytest.raises(TrackerError, match="the input has no 'speed'"):
        model.step({k: v for k, v in good.items() if k != "speed"})
    with pytest.raises(TrackerError, match=r"h_navigation: expected float32 \[1, "):
        model.step({**good, "h_navigation": np.zeros((1, 3), np.float32)})
    with pytest.raises(TrackerError, match="a dict of named arrays"):
        model.step(np.zeros(3))  # type: ignore[arg-type]
    # A model that is not a tracker.
    import mlflow

    mlflow.set_tracking_uri(uri)
    with mlflow.start_run():
        mlflow.pyfunc.log_model(name="m", python_model=_Echo(), registered_model_name="not-a-tracker")
    with pytest.raises(TrackerError, match="is not a csaot_dist tracker"):
        load_tracker("models:/not-a-tracker/1", uri=uri)


class _Echo(PythonModel):  # the smallest pyfunc that is not a tracker
    def predict(self, context, model_input, params=None):
        return model_input


def test_csaot_register_and_eval_model(trained, ray_session):
    uri, run_id, root = trained
    out = CliRunner().invoke(app, ["register", "--run", run_id, "--name", "mine", "--uri", uri])
    assert out.exit_code == 0 and "registered models:/mine/1" in out.output, out.output
    assert model_source_run("models:/mine/1", uri=uri) == run_id
    ev = CliRunner().invoke(
        app, ["eval", "--model", "models:/mine/1", "--maps", "SingleTurn", "-n", "1", "--uri", uri, "--no-progress"]
    )
    assert ev.exit_code == 0, ev.output
    client = MlflowClient(uri)
    exp = client.get_run(run_id).info.experiment_id
    (child,) = client.search_runs([exp], f"tags.mlflow.parentRunId = '{run_id}' and tags.model = 'models:/mine/1'")
    assert "eval/SingleTurn/episode_length_mean" in child.data.metrics
    bad = CliRunner().invoke(app, ["eval", "--model", "models:/mine/7", "--uri", uri, "--no-progress"])
    assert bad.exit_code == 2 and "no model 'models:/mine/7'" in bad.output
    both = CliRunner().invoke(app, ["eval", "--run", run_id, "--model", "models:/mine/1", "--uri", uri])
    assert both.exit_code == 2 and "give one of --run" in both.output
    assert load_config(REPO / "configs" / "smoke.yaml").tracking.register_model  # the default registers


def test_the_readme_shows_the_loop_this_file_runs():
    readme = (REPO / "README.md").read_text()
    block = (
        readme.split("### Use a trained tracker in your own loop", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    )
    assert block.strip() == README_LOOP.strip()


def test_onnx_runtime_gives_pytorchs_actions_over_recorded_steps_of_all_four_maps(trained, tmp_path):
    """`csaot export`: ONNX Runtime and PyTorch give the same deterministic actions (to 1e-5) on >= 1,000
    recorded steps from SingleTurn, SimpleLoop, SharpLoop and Complex, each carrying its own LSTM state."""
    import gymnasium as gym

    import csaot_dist  # noqa: F401  (registers the env)
    from csaot_dist.serve.onnx_export import OnnxTracker

    uri, _, _ = trained
    path = tmp_path / "tracker.onnx"
    out = CliRunner().invoke(
        app, ["export", "--model", "models:/csaot-SingleTurn/1", "--onnx", str(path), "--uri", uri]
    )
    assert out.exit_code == 0 and path.is_file(), out.output
    model, onnx = load_tracker("models:/csaot-SingleTurn/1", uri=uri), OnnxTracker(path)
    state_t, state_o = model.initial_state(1), model.initial_state(1)
    steps, worst = 0, 0.0
    for name in ("SingleTurn", "SimpleLoop", "SharpLoop", "Complex"):
        env = gym.make("csaot/Tracking-v0", map=name, config=model.cfg.env)
        n, seed = 0, 0
        while n < 260:
            obs, _ = env.reset(seed=seed)
            seed, start, done = seed + 1, True, False
            while not done:
                x = {k: np.asarray(v)[None] for k, v in obs.items()} | {"start": np.array([start])}
                a, b = model.step({**x, **state_t}), onnx.step({**x, **state_o})
                worst = max(worst, *(float(np.abs(a[k] - b[k]).max()) for k in a))
                state_t, state_o = {k: a[k] for k in state_t}, {k: b[k] for k in state_o}
                obs, _, terminated, truncated, _ = env.step(a["navigation"][0])
                done, start, n = terminated or truncated, False, n + 1
        env.close()
        steps += n
    assert steps >= 1000 and worst <= 1e-5, (steps, worst)


def test_onnx_export_follows_the_action_point(trained, tmp_path):
    """A tracker that acts with its Betas' modes (agents.action_point=mode) exports a step that gives the
    modes too (to 1e-5 of PyTorch), not the means."""
    from csaot_dist.serve.onnx_export import OnnxTracker, export
    from csaot_dist.serve.registry import example_input

    uri, _, _ = trained
    model = load_tracker("models:/csaot-SingleTurn/1", uri=uri)
    rng = np.random.default_rng(0)
    x = example_input(model, batch=4)
    x["frame"] = rng.integers(0, 255, x["frame"].shape, dtype=np.uint8)
    means = model.step(x)
    model.policy.action_point = "mode"
    modes = model.step(x)
    onnx = OnnxTracker(export(model, tmp_path / "mode.onnx", example_input(model)))
    got = onnx.step(x)
    for role in model.policy.roles:
        np.testing.assert_allclose(got[role], modes[role], atol=1e-5)
        assert not np.allclose(modes[role], means[role], atol=1e-4), role


def test_eval_on_validation_episodes_with_the_mode_is_tagged_so(trained, tmp_path):
    """`csaot eval --validation --action-point mode`: the episodes come from the validation seed space (never
    a test episode's), the run says so (tag eval.split, name val-...) and logs the action point."""
    from csaot_dist.evaluate.episodes import episode_seed, validation_seed
    from csaot_dist.evaluate.tables import episodes_from_csv

    uri, run_id, _ = trained
    args = ["eval", "--run", run_id, "--maps", "SingleTurn", "-n", "1", "--uri", uri, "--no-progress"]
    out = CliRunner().invoke(app, [*args, "--validation", "--action-point", "mode"])
    assert out.exit_code == 0, out.output
    client = MlflowClient(uri)
    exp = client.get_run(run_id).info.experiment_id
    (val,) = client.search_runs([exp], f"tags.mlflow.parentRunId = '{run_id}' and tags.`eval.split` = 'validation'")
    assert val.info.run_name.startswith("val-") and val.data.params["eval.action_point"] == "mode"
    assert val.data.params["eval.seed_space"].startswith("validation_seed")
    text = Path(client.download_artifacts(val.info.run_id, "eval/episodes.csv", str(tmp_path))).read_text()
    (episode,) = episodes_from_csv(text)
    assert episode.seed == validation_seed(0, 0) != episode_seed(0, 0)
    bad = CliRunner().invoke(app, [*args, "--action-point", "median"])
    assert bad.exit_code == 2 and "median" in bad.output
    # The run kept no weight average: asking for it is refused by the key's name, and nothing is logged.
    before = len(client.search_runs([exp], f"tags.mlflow.parentRunId = '{run_id}'"))
    no_avg = CliRunner().invoke(app, [*args, "--weights", "average"])
    assert no_avg.exit_code != 0 and "ppo.weight_average" in no_avg.output
    assert len(client.search_runs([exp], f"tags.mlflow.parentRunId = '{run_id}'")) == before
    from csaot_dist.evaluate import EvalError, evaluate_run

    with pytest.raises(EvalError, match="agents.action_point"):  # the Python API checks it as the config does
        evaluate_run(run_id, maps=["SingleTurn"], episodes=1, uri=uri, action_point="median", show_progress=False)
