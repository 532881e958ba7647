"""`--record`: one episode as annotated footage, one frame per decision step."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from csaot_dist.agents import build_policy
from csaot_dist.config import load_config
from csaot_dist.env.maps import load_map
from csaot_dist.evaluate import EvalError
from csaot_dist.evaluate.evaluate import run_episode
from csaot_dist.evaluate.record import CAMERA_HEIGHT, check_writer, record_episode
from csaot_dist.runtime.method_env import MethodEnv

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("method", ["csaot", "single"])
def test_gif_has_one_frame_per_step_at_the_composed_size(method, tmp_path):
    overrides = (
        [] if method == "csaot" else ["agents.method=single", "agents.use_mop=false", "agents.task_rewards=false"]
    )
    cfg = load_config(REPO / "configs" / "smoke.yaml", overrides)
    policy = build_policy(cfg.agents, cfg.env, seed=1)
    spec = load_map("SingleTurn")
    info = record_episode(policy, cfg, spec, seed=7, out=tmp_path / "episode.gif")

    frames = iio.imread(info.path, index=None)
    assert frames.shape[0] == info.frames == info.episode.length >= 1
    h, w = info.size
    assert frames.shape[1:] == (h, w, 3)
    # Camera upscaled to >= CAMERA_HEIGHT, the chase view beside it, a text strip below; mp4-friendly sizes.
    assert h >= CAMERA_HEIGHT + 32 and w > 2 * CAMERA_HEIGHT and h % 16 == 0 and w % 16 == 0
    assert frames.std() > 0 and not np.array_equal(frames[0], frames[-1])

    # The footage is the same episode an evaluation without rendering runs.
    env = MethodEnv(cfg, spec)
    try:
        assert repr(run_episode(policy, env, 7)) == repr(info.episode)  # repr: NaN-safe
    finally:
        env.close()


def test_record_rejects_unknown_formats_and_mp4_without_ffmpeg(tmp_path):
    with pytest.raises(EvalError, match=r"must end in \.gif or \.mp4"):
        check_writer(tmp_path / "clip.avi")
    if importlib.util.find_spec("imageio_ffmpeg") is None:
        with pytest.raises(EvalError, match="pip install imageio-ffmpeg"):
            check_writer(tmp_path / "clip.mp4")
    else:
        check_writer(tmp_path / "clip.mp4")
