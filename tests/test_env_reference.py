"""The env's trajectories against poses recorded before the kinematic physics path existed
(``scripts/record_env_reference.py``, run on the stepped loop): the same seeded episodes, replayed
with the recorded actions, stay within 1 cm and 0.01 rad per step, with the same collisions, the
same target visibility and box, and the same length. Both physics modes are held to it; on the
default (kinematic) one every camera frame is also the recorded one, pixel for pixel (``--frames``)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import csaot_dist  # noqa: F401  (registers csaot/Tracking-v0)

DATA = Path(__file__).parent / "data" / "env_reference.npz"
REC = np.load(DATA)
EPISODES = sorted({k.rsplit("|", 1)[0] for k in REC.files})


def _recorder():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "rec", Path(__file__).parents[1] / "scripts" / "record_env_reference.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


RECORDER = _recorder()


def _replay(key: str, physics: str) -> dict[str, np.ndarray]:
    map_ref, case, seed = key.split("|")
    env = gym.make(
        "csaot/Tracking-v0", map=map_ref, frame_size=(64, 64), physics=physics, **RECORDER.case_options(case)
    )
    env.reset(seed=int(seed))
    out: dict[str, list] = {
        k: [] for k in ("tracker", "target", "speed", "collision", "visible", "bbox", "lidar", "done", "frame_sha")
    }
    for a in REC[f"{key}|action"]:
        obs, _, term, trunc, info = env.step(a)
        for k, v in RECORDER.observed(obs, info).items():
            out[k].append(v)
        out["done"].append(term or trunc)
        out["frame_sha"].append(RECORDER.frame_digest(obs["frame"]))
    world = env.unwrapped.world
    out["engine_share"] = world.timings["engine_substeps"] / (world.substeps * world.timings["steps"])
    env.close()
    return {k: np.asarray(v) for k, v in out.items()}


def _angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


@pytest.mark.parametrize("physics", ["kinematic", "stepped"])
@pytest.mark.parametrize("key", EPISODES)
def test_trajectory_matches_the_recorded_reference(key: str, physics: str) -> None:
    got = _replay(key, physics)
    n = len(got["done"])
    assert got["done"][-1] and not got["done"][:-1].any(), f"{key}: the episode must end where the reference did"
    for body in ("tracker", "target"):
        ref = REC[f"{key}|{body}"]
        pos = np.hypot(*(got[body][:, :2] - ref[:, :2]).T)
        assert pos.max() <= 0.01, f"{key} {body}: {pos.max():.4f} m off at step {int(pos.argmax())}"
        assert _angle_error(got[body][:, 2], ref[:, 2]).max() <= 0.01, f"{key} {body} heading"
    np.testing.assert_allclose(got["speed"], REC[f"{key}|speed"], atol=1e-4)
    np.testing.assert_array_equal(got["collision"], REC[f"{key}|collision"])
    np.testing.assert_array_equal(got["visible"], REC[f"{key}|visible"])
    np.testing.assert_allclose(got["bbox"], REC[f"{key}|bbox"], atol=2.0 / 64)  # within two pixels
    np.testing.assert_allclose(got["lidar"], REC[f"{key}|lidar"], atol=0.02)
    assert n == len(REC[f"{key}|action"])
    if physics == "kinematic":  # the frames were recorded on it (record_env_reference.py --frames)
        same = got["frame_sha"] == REC[f"{key}|frame_sha"]
        assert same.all(), f"{key}: the camera frame differs at steps {np.flatnonzero(~same)[:10].tolist()}"


def test_reference_covers_collisions_and_full_episodes() -> None:
    collided = [k for k in EPISODES if REC[f"{k}|collision"].any()]
    assert len(collided) >= 4 and len(EPISODES) - len(collided) >= 10


def test_the_engine_steps_only_near_contacts() -> None:
    """The kinematic path is what runs, and the engine takes over where something is touched."""
    far = _replay("Complex|follow|1303", "kinematic")  # 80 steps past seven obstacles and three moving ones
    assert far["engine_share"] < 0.2
    crash = _replay("SingleTurn|random|1000", "kinematic")  # ends in a collision
    assert crash["collision"][-1] and crash["engine_share"] > 0
    assert _replay("SingleTurn|follow|1000", "stepped")["engine_share"] == 1.0  # full length, every substep
