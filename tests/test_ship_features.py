"""Features on the wire (runtime.ship_features): with one frozen encoder shared by every role, a worker's
fragments carry that encoder's features of each frame instead of the pixels; a learner updates on them
exactly as it would on the frames, and the bytes per env step fall to a fraction."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from csaot_dist.config import config_from_dict
from csaot_dist.fragment import Fragment, FragmentError
from csaot_dist.ppo import PPOLearner
from csaot_dist.runtime.messages import fragment_message
from csaot_dist.runtime.sampler import Sampler
from csaot_dist.transport.codec import encode

WEIGHTS = Path(__file__).parents[1] / "configs" / "weights" / "encoder64.safetensors"


def _config(ship: bool, kind: str = "pretrained", method: str = "csaot-gt"):
    encoder = {"kind": kind, "feature_dim": 16}
    if kind == "pretrained":
        encoder.update(weights_path=str(WEIGHTS), freeze=True)
    return config_from_dict(
        {
            "env": {"frame_size": [64, 64], "map": "SingleTurn"},
            "agents": {
                "method": method,
                "first_layer": "supervised" if method == "csaot-gt" else "ppo",
                "encoder": encoder,
                "mlp_hidden": 16,
                "lstm_hidden": 16,
                "mop": {"hidden": 8},
            },
            "ppo": {"epochs": 2, "minibatches": 2, "target_kl": None},
            "runtime": {"envs_per_worker": 2, "fragment_length": 12, "ship_features": ship},
        }
    )


@pytest.fixture(scope="module")
def both():
    """The same seeded sampling with features shipped and with frames shipped."""
    out = {}
    for ship in (True, False):
        s = Sampler(_config(ship), "w0", seed=5)
        out[ship] = s.sample().fragments
        s.close()
    return out


def test_fragments_carry_the_frozen_encoders_features_of_each_frame(both) -> None:
    learner = PPOLearner("navigation", _config(False))
    for feat, pix in zip(both[True], both[False], strict=True):
        assert feat.frame.shape == (feat.length, 0, 0, 3) and feat.features.shape[1] == learner.feature_dim > 0
        assert pix.features.shape == (pix.length, 0) and pix.frame.shape[1:] == (64, 64, 3)
        np.testing.assert_array_equal(feat.action, pix.action)  # the same episode, step for step
        with torch.no_grad():
            expect = learner.agent.features(torch.from_numpy(pix.frame)).numpy()
        np.testing.assert_allclose(feat.features, expect, atol=1e-5)


@pytest.mark.parametrize("role", ["navigation", "detection"])
def test_an_update_on_features_equals_the_update_on_frames(both, role: str) -> None:
    results = []
    for ship in (True, False):
        learner = PPOLearner(role, _config(False), seed=0)
        learner.update([f for f in both[ship] if f.role == role])
        results.append({k: v.detach().clone() for k, v in learner.agent.state_dict().items()})
    for k in results[0]:
        torch.testing.assert_close(results[0][k], results[1][k], atol=1e-5, rtol=1e-4, msg=k)


def test_bytes_per_env_step_fall_below_a_quarter(both) -> None:
    def size(frags: list[Fragment]) -> int:
        return sum(len(encode(*fragment_message(f))) for f in frags)

    ratio = size(both[True]) / size(both[False])
    assert ratio < 0.25, ratio


def test_a_trained_encoder_refuses_features_and_the_option_leaves_it_frames(both) -> None:
    cnn = _config(True, kind="cnn", method="csaot")
    s = Sampler(cnn, "w0", seed=5)
    assert not s.ship_features  # trained encoders need the frames
    s.close()
    learner = PPOLearner("navigation", cnn)
    nav = [f for f in both[True] if f.role == "navigation"]
    with pytest.raises(FragmentError, match="needs the frames"):
        learner.update(nav)  # the batch refuses them, with the reason
    with pytest.raises(FragmentError, match="one or the other"):
        Fragment(**{**nav[0].__dict__, "frame": np.zeros((nav[0].length, 64, 64, 3), np.uint8)}).validate()
