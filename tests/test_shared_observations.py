"""Observations once per worker (runtime.share_observations): every role's fragment of one env
window holds the same frames (or features) and ground truth; a worker sends them once on
traj/obs/{worker} and each role's fragment without them, and each learner joins the two halves back,
in whichever order they arrive, into the fragment the worker made."""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from csaot_dist.config import config_from_dict
from csaot_dist.fragment import SHARED, Fragment, FragmentError, join, observations_payload, stripped_payload
from csaot_dist.runtime import messages as msg
from csaot_dist.runtime.learner import RoleTrainer, WindowJoin
from csaot_dist.runtime.sampler import Sampler
from csaot_dist.transport.codec import decode, encode

WEIGHTS = Path(__file__).parents[1] / "configs" / "weights" / "encoder64.safetensors"


def _config(frozen: bool, runtime: dict | None = None, **sections: dict):
    encoder = (
        {"kind": "pretrained", "weights_path": str(WEIGHTS), "freeze": True, "feature_dim": 16}
        if frozen
        else {"kind": "cnn", "feature_dim": 16}
    )
    return config_from_dict(
        {
            "env": {"frame_size": [64, 64], "map": "SingleTurn"},
            "agents": {
                "method": "csaot-gt" if frozen else "csaot",
                "encoder": encoder,
                "first_layer": "supervised" if frozen else "ppo",
                "mlp_hidden": 16,
                "lstm_hidden": 16,
                "mop": {"hidden": 8},
            },
            "runtime": {"envs_per_worker": 2, "fragment_length": 8, **(runtime or {})},
            **sections,
        }
    )


@pytest.fixture(scope="module")
def windows():
    """One sampled batch per encoder kind: frames travel (trained CNN) or features (frozen encoder)."""
    out = {}
    for frozen in (False, True):
        s = Sampler(_config(frozen), "w0-abc", seed=3)
        out[frozen] = s.sample().windows
        s.close()
    return out


def _wire(arrays, meta):
    """Through the codec as the bus would carry it."""
    m = decode(encode(arrays, meta), max_bytes=1 << 26)
    return m.arrays, m.meta


def _assert_same(a: Fragment, b: Fragment) -> None:
    assert (a.role, a.worker_id, a.seq) == (b.role, b.worker_id, b.seq)
    for k, v in a.to_arrays()[0].items():
        np.testing.assert_array_equal(v, b.to_arrays()[0][k], err_msg=k)


def test_a_window_holds_every_role_with_the_same_observations(windows) -> None:
    for frozen, batch in windows.items():
        assert len(batch) == 2  # one window per env
        for window in batch:
            assert [f.role for f in window] == ["detection", "movement", "obstacle", "navigation"]
            for f in window[1:]:
                for name in SHARED:
                    np.testing.assert_array_equal(getattr(f, name), getattr(window[0], name), err_msg=name)
            assert (window[0].features.shape[1] > 0) == frozen and (window[0].frame.shape[1] == 64) != frozen


@pytest.mark.parametrize("observations_first", [True, False])
def test_the_halves_join_into_the_fragment_the_worker_made(windows, observations_first: bool) -> None:
    for batch in windows.values():
        for ref, window in enumerate(batch):
            for frag in window:
                wj = WindowJoin(8, on_evict=lambda: pytest.fail("nothing may be evicted"))
                halves = [_wire(*observations_payload(window[0], ref)), _wire(*stripped_payload(frag, ref))]
                if not observations_first:
                    halves.reverse()
                assert wj.offer(*halves[0]) is None and wj.waiting() == 1
                joined = wj.offer(*halves[1])
                assert wj.waiting() == 0
                _assert_same(joined, frag)


def test_messages_of_a_window_in_sending_order(windows) -> None:
    window = windows[False][0]
    keys = [k for k, _, _ in msg.window_messages(window, 7, share=True)]
    assert keys == ["traj/obs/w0-abc", "traj/detection", "traj/movement", "traj/obstacle", "traj/navigation"]
    assert all(m["obs_ref"] == "7" for _, _, m in msg.window_messages(window, 7, share=True))
    whole = msg.window_messages(window, 7, share=False)
    assert [k for k, _, _ in whole] == keys[1:] and all("obs_ref" not in m for _, _, m in whole)


def test_bytes_per_env_step_fall_below_a_quarter(windows) -> None:
    """Four roles, 64x64 frames: the frames travel once instead of four times, and compressed (the
    rendered scenes shrink ~40x); features travel once instead of four times."""

    def size(batch, share: bool) -> int:
        return sum(len(encode(a, m)) for ref, w in enumerate(batch) for _, a, m in msg.window_messages(w, ref, share))

    frames = size(windows[False], True) / size(windows[False], False)
    features = size(windows[True], True) / size(windows[True], False)
    assert frames <= 0.05, frames
    assert features <= 0.45, features


def test_bad_halves_are_refused_and_lost_partners_counted(windows) -> None:
    window = windows[False][0]
    frag = window[1]
    stripped = stripped_payload(frag, 0)
    with pytest.raises(FragmentError, match="obs_ref"):
        Fragment.from_arrays(*stripped)  # never mistaken for a whole fragment
    evicted = []
    wj = WindowJoin(2, on_evict=lambda: evicted.append(1))
    wj.offer(*observations_payload(window[0], 0))
    with pytest.raises(FragmentError, match="second observations"):
        wj.offer(*observations_payload(window[0], 0))
    # Observations that lie about what they carry: joined (both halves gone), and refused at the
    # learner's door, where every fragment is validated once (RoleTrainer.add).
    obs, meta = observations_payload(window[0], 1, compress=False)
    wj.offer({**obs, "frame": obs["frame"][:3]}, meta)
    joined = wj.offer(*stripped_payload(frag, 1))
    with pytest.raises(FragmentError, match="length"):
        joined.validate()
    obs, meta = observations_payload(window[0], 2)
    wj.offer({k: v for k, v in obs.items() if k != "truth"}, meta)
    with pytest.raises(FragmentError, match="exactly"):
        wj.offer(*stripped_payload(frag, 2))
    with pytest.raises(FragmentError, match="window reference"):
        wj.offer(obs, {**meta, "obs_ref": "x"})
    with pytest.raises(FragmentError, match="window reference"):
        wj.offer(*frag.to_arrays())  # a whole fragment names no window
    with pytest.raises(FragmentError, match="kind"):
        wj.offer({}, {"kind": "weights"})
    # More partners missing than it holds: the oldest go, each counted.
    for ref in range(10, 15):
        wj.offer(*stripped_payload(frag, ref))
    assert len(evicted) == 3 and wj.waiting() == 1 + 2  # window 0's observations and two fragments


def test_compressed_frames_inflate_to_exactly_their_declared_shape(windows) -> None:
    import zlib

    window = windows[False][0]
    frag = window[2]
    obs, meta = observations_payload(window[0], 0)
    assert obs["frame"].ndim == 1 and meta["frame_zlib"] == "8,64,64,3" and obs["frame"].nbytes < frag.frame.nbytes / 4
    plain = observations_payload(window[0], 0, compress=False)
    _assert_same(join((stripped_payload(frag, 0)), plain), frag)

    def offered(frames: np.ndarray, shape: str) -> Fragment:
        return join(stripped_payload(frag, 0), ({**obs, "frame": frames}, {**meta, "frame_zlib": shape}))

    bomb = np.frombuffer(zlib.compress(bytes(8 * 64 * 64 * 3 * 50)), np.uint8)  # 5 MB of zeros in a few KB
    with pytest.raises(FragmentError, match="more than"):
        offered(bomb, "8,64,64,3")
    with pytest.raises(FragmentError, match="needs"):
        offered(obs["frame"], "8,64,64,4")  # fewer bytes than declared
    with pytest.raises(FragmentError, match="not zlib"):
        offered(np.arange(100, dtype=np.uint8), "8,64,64,3")
    for shape in ("8,64,64", "8,64,x,3", "-8,64,64,3", "100000,1000,1000,3"):
        with pytest.raises(FragmentError, match="shape invalid"):
            offered(obs["frame"], shape)
    with pytest.raises(FragmentError, match="1-d uint8"):
        offered(obs["frame"].astype(np.int16), "8,64,64,3")


def test_a_learner_counts_what_it_could_not_join(windows) -> None:
    cfg = _config(False)
    core = RoleTrainer(cfg, "movement", uuid.uuid4().hex, 0, resume=False)
    window = windows[False][0]
    frag = next(f for f in window if f.role == "movement")
    assert core.add_part(*_wire(*stripped_payload(frag, 0))) is None
    assert core.add_part(*_wire(*observations_payload(window[0], 0))) is None  # joined and queued
    assert core.accepted == 1 and core.queue.qsize() == 1
    obs, meta = observations_payload(window[0], 1, compress=False)
    assert core.add_part({**obs, "frame": obs["frame"][:, :8]}, meta) is None  # waits: alone it proves nothing
    assert core.add_part(*stripped_payload(frag, 1)) == "invalid"
    for ref in range(2, 2 + 4 * cfg.runtime.learner_queue + 1):
        core.add_part(*observations_payload(window[0], ref))
    assert core.dropped["unjoined"] == 1 and core.dropped["invalid"] == 1


def test_live_learners_train_on_split_windows_from_a_real_hub(tmp_path) -> None:
    """RoleLearners on a real zenoh hub (loopback) hear the worker's messages for every window
    (window_messages, as RolloutWorker sends them) and train on the joined fragments: nothing unjoined.
    One publishes its weights after every update, the other (runtime.weights_interval_s) at most once
    an interval; both queryables answer with the newest. One sampler feeds both: the costly part."""
    from conftest import free_port

    from csaot_dist.runtime.actors import LearnerActor
    from csaot_dist.runtime.messages import open_bus

    run_id = uuid.uuid4().hex
    listen = {"listen": [f"tcp/127.0.0.1:{free_port()}"]}
    intervals = {"obstacle": 0.0, "movement": 3600.0}
    cfgs = {
        role: _config(
            False,
            {"checkpoint_dir": str(tmp_path / role), "weights_interval_s": iv},
            ppo={"batch_fragments": 2},
            transport=listen,
        )
        for role, iv in intervals.items()
    }
    hub = open_bus(run_id, cfgs["obstacle"].transport, role="hub")
    heard: dict[str, list[int]] = {role: [] for role in intervals}
    learners, threads, results = {}, [], {role: {} for role in intervals}
    for role in intervals:
        hub.subscribe(f"weights/{role}", lambda m, r=role: heard[r].append(msg.decode_weights(m)[1]))
        learners[role] = LearnerActor(
            cfgs[role].model_dump(mode="json"), role, run_id, hub.endpoints, 0, hub.secrets.credentials("learner")
        )
        threads.append(threading.Thread(target=lambda r=role: results[r].update(learners[r].run()), daemon=True))
        threads[-1].start()
    sampler = Sampler(cfgs["obstacle"], "w1-live", seed=4)
    try:
        for learner in learners.values():
            learner.wait_ready(60)
        ref, deadline = 0, time.monotonic() + 600  # a condition, with a bound only against a hang
        while min(lr.core.version for lr in learners.values()) < 3 and time.monotonic() < deadline:
            for role, learner in learners.items():
                w = learner.core.learner
                sampler.weights.put(role, w.version, w.weights(), w.epsilon)
            for window in sampler.sample().windows:
                for key, arrays, meta in msg.window_messages(window, ref, share=True):
                    hub.publish(key, arrays, meta)
                ref += 1
        for role, learner in learners.items():
            assert learner.core.dropped["unjoined"] == 0 and learner.core.dropped["invalid"] == 0, role
            assert learner.rejected == 0, role
            newest = learner.core.version
            # The learner is still training on queued data: an update that has just raised its version
            # serves its new weights a moment later (the refresh follows the update), so ask until it does.
            deadline, got = time.monotonic() + 60, -1
            while got < newest and time.monotonic() < deadline:
                got = msg.decode_weights(hub.get(f"weights/{role}", timeout=10.0))[1]
            assert got >= newest, role
        assert set(heard["movement"]) <= {0}, heard  # only the first publish (if heard at all): the interval holds
        deadline = time.monotonic() + 60
        while not {1, 2} <= set(heard["obstacle"]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert {1, 2} <= set(heard["obstacle"]), heard
    finally:
        for learner in learners.values():
            learner.stop()
        for thread in threads:
            thread.join(timeout=60)
        sampler.close()
        hub.close()
    for role in intervals:
        assert results[role]["version"] >= 3 and results[role]["accepted"] >= 6, role
