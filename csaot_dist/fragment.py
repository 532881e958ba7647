"""Trajectory fragment: the unit a rollout worker ships to a role's learner.

A fragment is ``T`` consecutive steps of one environment, for one role (Acme's "adder" output).
It carries everything PPO needs without the env: observations, the role's extra inputs (the
navigation agent's view of the first layer's actions), actions, behaviour log-probs and values,
rewards, episode boundaries, the LSTM state at the first step (CleanRL's recurrent PPO), the value
of the observation after the last step (GAE bootstrap), and per-step policy versions (Acme: the
learner's parameter version travels with the data so policy lag is measured, not guessed).

Arrays only; ``to_arrays``/``from_arrays`` map it to the flat ``dict[str, np.ndarray]`` that the
transport codec writes as safetensors. ``validate`` checks shapes and dtypes of untrusted input.

Every role's fragment of one env window holds the same observations (``SHARED``: the frames or the
frozen encoder's features, their ground truth, the episode boundaries). On the wire a worker sends them once per window
(``observations_payload``, kind ``observations``) and each role's fragment without them, naming the
window (``stripped_payload``: meta ``obs_ref``); a learner joins the two (``join``) before validating.
The observations message carries the frames zlib-compressed (level 1): rendered 64x64 scenes shrink
10-40x for ~0.07 ms a frame (docs/benchmarks.md).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field, fields

import numpy as np

from csaot_dist.env.truth import PRIVILEGED_DIM, TRUTH_DIM

SCHEMA_VERSION = "8"  # 2: logprob_pi, truth, privileged; 3: teacher; 4: teacher_drove; 5: features; 6: privileged 16;
# 7: teacher_labelled; 8: teacher_gap
TEACHER_DIM = 2  # the teacher's navigation action (acceleration, steering)
Payload = tuple[dict[str, np.ndarray], dict[str, str]]  # (arrays, meta): what the transport codec encodes


# The arrays that every role's fragment of one env window holds alike: the observations, their ground
# truth, the episode boundaries and the teacher's labels (what differs: the role's actions, values, rewards).
SHARED = (
    "frame",
    "features",
    "vec",
    "truth",
    "privileged",
    "done",
    "terminated",
    "start",
    "episode_id",
    "teacher",
    "teacher_drove",
    "teacher_labelled",
    "teacher_gap",
)


class FragmentError(ValueError):
    """A fragment whose arrays do not fit together (shape, dtype, length)."""


@dataclass
class Fragment:
    role: str
    worker_id: str
    seq: int  # per (worker, role) sequence number, for de-duplication
    frame: np.ndarray  # [T, H, W, 3] uint8; [T, 0, 0, 3] when ``features`` travel instead
    vec: np.ndarray  # [T, 3] float32: speed, acceleration, steering
    extra: np.ndarray  # [T, E] float32 (E = 0 except navigation: first-layer actions, then any mover/LIDAR input)
    action: np.ndarray  # [T, A] float32
    logprob: np.ndarray  # [T] float32, behaviour policy log-density of ``action`` (log μ, ε-greedy included)
    logprob_pi: np.ndarray  # [T] float32, log π_old(action) of the acting weights without ε (PPO's clip centre)
    value: np.ndarray  # [T] float32
    reward: np.ndarray  # [T] float32, this role's reward
    done: np.ndarray  # [T] bool: the episode ended after this step (terminated or truncated)
    terminated: np.ndarray  # [T] bool: ended by a terminal state (no bootstrap)
    start: np.ndarray  # [T] bool: this step is the first of an episode (LSTM state reset before it)
    h0: np.ndarray  # [L] float32 LSTM hidden state before step 0 (already reset if start[0])
    c0: np.ndarray  # [L] float32 LSTM cell state before step 0
    bootstrap_value: np.ndarray  # [1] float32: value of the observation after the last step
    policy_version: np.ndarray  # [T] int64: learner version that produced each step's action
    episode_id: np.ndarray  # [T] int64: worker-local episode counter (episode boundaries, de-duplication)
    truth: np.ndarray  # [T, 6] float32: ground truth of each step's frame (``env.truth.truth_vector``)
    privileged: np.ndarray  # [T, P] float32: simulator state for a privileged critic (``env.truth.privileged_vector``)
    teacher: np.ndarray  # [T, 2] float32: the teacher's navigation action for each step's state (zeros without one)
    # [T] bool: the teacher's navigation action was the one executed (DAgger's β, ``agents.teacher.drive``), so the
    # step is no sample of the student's policy: its navigation learner imitates it and fits values, no PPO.
    teacher_drove: np.ndarray
    # [T, F] float32: a frozen encoder's backbone features of each step's frame, shared by every role of the
    # worker (``runtime.ship_features``): 0.5 KB a step instead of 12 KB of pixels. F = 0: the frames travel.
    features: np.ndarray
    # [T] bool: ``teacher`` holds a label for this step (False without a teacher, and on the steps that
    # ``agents.teacher.label_every`` leaves unlabelled: their ``teacher`` is zeros and imitation skips them).
    teacher_labelled: np.ndarray
    # [T] float32: how far the movers moved the teacher's label (the largest |label - a mover-blind twin's label| over
    # the action's dimensions; ``agents.teacher.evasion_weight``). Left out: zeros (no twin, nothing measured).
    teacher_gap: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def __post_init__(self) -> None:
        if self.teacher_gap.size == 0 and self.action.ndim >= 1 and self.action.shape[0] > 0:
            self.teacher_gap = np.zeros(self.action.shape[0], np.float32)

    @property
    def length(self) -> int:
        return int(self.action.shape[0])

    _META = ("role", "worker_id", "seq")

    def to_arrays(self) -> Payload:
        arrays = {f.name: np.ascontiguousarray(getattr(self, f.name)) for f in fields(self) if f.name not in self._META}
        meta = {
            "schema": SCHEMA_VERSION,
            "kind": "fragment",
            "role": self.role,
            "worker_id": self.worker_id,
            "seq": str(self.seq),
            "policy_version": str(int(self.policy_version.min()) if self.length else -1),
        }
        return arrays, meta

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], meta: dict[str, str]) -> Fragment:
        if meta.get("schema") != SCHEMA_VERSION or meta.get("kind") != "fragment":
            raise FragmentError(
                f"not a fragment of schema {SCHEMA_VERSION}: {meta.get('kind')!r}/{meta.get('schema')!r}"
            )
        if "obs_ref" in meta:
            raise FragmentError("a fragment sent without its observations (obs_ref): join it with them first")
        names = [f.name for f in fields(cls) if f.name not in cls._META]
        missing = [n for n in names if n not in arrays]
        unknown = [n for n in arrays if n not in names]
        if missing or unknown:
            raise FragmentError(f"fragment arrays: missing {missing}, unknown {unknown}")
        try:
            seq = int(meta["seq"])
        except (KeyError, ValueError) as e:
            raise FragmentError(f"fragment meta seq invalid: {meta.get('seq')!r}") from e
        frag = cls(
            role=str(meta.get("role", "")),
            worker_id=str(meta.get("worker_id", "")),
            seq=seq,
            **{n: arrays[n] for n in names},
        )
        return frag  # its arrays are checked once, at the learner's door (``RoleTrainer.add``: ``validate``)

    def validate(
        self,
        *,
        role: str | None = None,
        frame_shape: tuple[int, int, int] | None = None,
        action_dim: int | None = None,
        extra_dim: int | None = None,
        state_dim: int | None = None,
    ) -> None:
        """Raise FragmentError unless every array has the dtype and shape the learner expects."""
        T = self.action.shape[0] if self.action.ndim == 2 else -1
        if T < 1:
            raise FragmentError(f"action must be [T, A] with T >= 1, got shape {self.action.shape}")
        expect = {
            "frame": (np.uint8, 4),
            "vec": (np.float32, 2),
            "extra": (np.float32, 2),
            "action": (np.float32, 2),
            "logprob": (np.float32, 1),
            "logprob_pi": (np.float32, 1),
            "value": (np.float32, 1),
            "reward": (np.float32, 1),
            "done": (np.bool_, 1),
            "terminated": (np.bool_, 1),
            "start": (np.bool_, 1),
            "h0": (np.float32, 1),
            "c0": (np.float32, 1),
            "bootstrap_value": (np.float32, 1),
            "policy_version": (np.int64, 1),
            "episode_id": (np.int64, 1),
            "truth": (np.float32, 2),
            "privileged": (np.float32, 2),
            "teacher": (np.float32, 2),
            "teacher_drove": (np.bool_, 1),
            "features": (np.float32, 2),
            "teacher_labelled": (np.bool_, 1),
            "teacher_gap": (np.float32, 1),
        }
        for name, (dtype, ndim) in expect.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != dtype or a.ndim != ndim:
                got = f"{getattr(a, 'dtype', type(a))}/{getattr(a, 'ndim', '?')}d"
                raise FragmentError(f"{name}: expected {np.dtype(dtype)} {ndim}d, got {got}")
            if name not in ("h0", "c0", "bootstrap_value") and a.shape[0] != T:
                raise FragmentError(f"{name}: length {a.shape[0]} != fragment length {T}")
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise FragmentError(f"{name}: contains NaN or inf")
        if self.truth.shape[1] != TRUTH_DIM:
            raise FragmentError(f"truth: expected [T, {TRUTH_DIM}], got {self.truth.shape}")
        if self.privileged.shape[1] != PRIVILEGED_DIM:
            raise FragmentError(f"privileged: expected [T, {PRIVILEGED_DIM}], got {self.privileged.shape}")
        if self.teacher.shape[1] != TEACHER_DIM:
            raise FragmentError(f"teacher: expected [T, {TEACHER_DIM}], got {self.teacher.shape}")
        if self.vec.shape[1] != 3:
            raise FragmentError(f"vec: expected [T, 3], got {self.vec.shape}")
        if self.frame.shape[3] != 3:
            raise FragmentError(f"frame: expected [T, H, W, 3], got {self.frame.shape}")
        if self.bootstrap_value.shape != (1,):
            raise FragmentError(f"bootstrap_value: expected shape (1,), got {self.bootstrap_value.shape}")
        if self.h0.shape != self.c0.shape:
            raise FragmentError(f"h0 {self.h0.shape} and c0 {self.c0.shape} differ")
        if role is not None and self.role != role:
            raise FragmentError(f"fragment for role {self.role!r} sent to role {role!r}")
        if self.features.shape[1] > 0 and self.frame.shape[1:3] != (0, 0):
            raise FragmentError(
                f"features and frames both carry data ({self.features.shape}, {self.frame.shape}): one or the other"
            )
        if (
            frame_shape is not None
            and self.features.shape[1] == 0
            and tuple(self.frame.shape[1:]) != tuple(frame_shape)
        ):
            raise FragmentError(f"frame: expected [T, {frame_shape}], got {self.frame.shape}")
        if action_dim is not None and self.action.shape[1] != action_dim:
            raise FragmentError(f"action: expected dim {action_dim}, got {self.action.shape[1]}")
        if extra_dim is not None and self.extra.shape[1] != extra_dim:
            raise FragmentError(f"extra: expected dim {extra_dim}, got {self.extra.shape[1]}")
        if state_dim is not None and self.h0.shape[0] != state_dim:
            raise FragmentError(f"h0: expected size {state_dim}, got {self.h0.shape[0]}")


MAX_FRAMES_BYTES = 1 << 28  # what a compressed frames array may claim to inflate to (a hostile sender's bomb)


def observations_payload(frag: Fragment, ref: int, *, compress: bool = True) -> Payload:
    """The ``SHARED`` arrays of ``frag``'s window, once for all its roles; ``ref`` numbers the window
    among its worker's (unique per worker incarnation, as ``worker_id`` is). ``compress``: the frames as
    zlib bytes, their shape in meta ``frame_zlib``."""
    arrays = {n: np.ascontiguousarray(getattr(frag, n)) for n in SHARED}
    meta = {"schema": SCHEMA_VERSION, "kind": "observations", "worker_id": frag.worker_id, "obs_ref": str(ref)}
    if compress and frag.frame.size:
        arrays["frame"] = np.frombuffer(zlib.compress(arrays["frame"].tobytes(), 1), np.uint8)
        meta["frame_zlib"] = ",".join(str(d) for d in frag.frame.shape)
    return arrays, meta


def _inflate_frames(data: np.ndarray, shape_text: str) -> np.ndarray:
    """The uint8 frames of a ``frame_zlib`` array, refusing anything but exactly the declared size."""
    try:
        shape = tuple(int(d) for d in shape_text.split(","))
    except ValueError as e:
        raise FragmentError(f"frame_zlib shape invalid: {shape_text[:100]!r}") from e
    n = math.prod(shape)
    if len(shape) != 4 or min(shape) < 0 or n > MAX_FRAMES_BYTES:
        raise FragmentError(
            f"frame_zlib shape invalid: {shape_text[:100]!r} (4 dims, at most {MAX_FRAMES_BYTES} bytes)"
        )
    if not isinstance(data, np.ndarray) or data.dtype != np.uint8 or data.ndim != 1:
        raise FragmentError("frame_zlib: the frames must be a 1-d uint8 array of zlib bytes")
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(data.tobytes(), n + 1)  # one byte more than declared reveals a liar
    except zlib.error as e:
        raise FragmentError(f"frame_zlib: not zlib data: {e}") from e
    if len(raw) != n or not inflater.eof:
        raise FragmentError(
            f"frame_zlib: inflates to {'more than ' if len(raw) > n else ''}{len(raw)} bytes, shape {shape} needs {n}"
        )
    return np.frombuffer(raw, np.uint8).reshape(shape)


def stripped_payload(frag: Fragment, ref: int) -> Payload:
    """``frag`` without the ``SHARED`` arrays, naming the window whose observations complete it."""
    arrays, meta = frag.to_arrays()
    return {k: v for k, v in arrays.items() if k not in SHARED}, {**meta, "obs_ref": str(ref)}


def window_key(meta: dict[str, str]) -> tuple[str, int]:
    """(worker, window) that a stripped fragment or an observations message names."""
    try:
        return str(meta["worker_id"]), int(meta["obs_ref"])
    except (KeyError, ValueError) as e:
        raise FragmentError(
            f"window reference invalid: worker {meta.get('worker_id')!r}, obs_ref {meta.get('obs_ref')!r}"
        ) from e


def join(own: Payload, observations: Payload) -> Fragment:
    """The whole fragment from a stripped one and its window's observations (validated, as ``from_arrays``)."""
    (arrays, meta), (obs, obs_meta) = own, observations
    if obs_meta.get("kind") != "observations" or obs_meta.get("schema") != SCHEMA_VERSION:
        raise FragmentError(
            f"not observations of schema {SCHEMA_VERSION}: {obs_meta.get('kind')!r}/{obs_meta.get('schema')!r}"
        )
    if window_key(meta) != window_key(obs_meta):
        raise FragmentError(
            f"observations of window {window_key(obs_meta)} offered to a fragment of {window_key(meta)}"
        )
    if set(obs) != set(SHARED) or set(arrays) & set(SHARED):
        raise FragmentError(
            f"observations must carry exactly {list(SHARED)} (got {sorted(obs)}), the fragment none of them"
        )
    if "frame_zlib" in obs_meta:
        obs = {**obs, "frame": _inflate_frames(obs["frame"], obs_meta["frame_zlib"])}
    return Fragment.from_arrays({**arrays, **obs}, {k: v for k, v in meta.items() if k != "obs_ref"})
