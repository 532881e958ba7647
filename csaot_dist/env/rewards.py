"""The paper's rewards as pure functions (CSAOT, "Reward construction" and "Task-based component rewards").

Boxes are normalised image coordinates ``(x_l, y_l, x_r, y_r)`` in [0, 1] (x to the right, y down);
the frame is the unit square, so ``S_frame = 1`` and its centre is (0.5, 0.5). ``None`` as the true
box means the target is not visible. The paper prints some penalties without their sign; here every
penalty is returned negative and every reward is *added*:

    global = R_track + R_nav + R_move + R_steer + R_diff + R_lost      (or ``collision`` on a crash)

How an episode fails is this project's addition (docs/results.md tells why): a crash costs
``RewardConfig.collision`` (−50) and ends it; a target out of frame costs ``R_lost``
(``RewardConfig.lost``, −1) per step, and ``lost_patience`` such steps in a row end the episode with
``lost_end`` (−40, :func:`lost_end_reward`). Both failures cost a fixed, bounded amount, and a crash
never less than losing the target (``RewardConfig`` refuses scales where it would), so the dense
per-step terms decide which states are better. The paper's CR threshold (the map's
``min_cumulative_reward``) still ends an episode too.
The scales λ come from ``RewardConfig``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from csaot_dist.config import RewardConfig

Box = Sequence[float] | np.ndarray  # a float sequence or a float32 array [4]

FRAME_CENTRE = (0.5, 0.5)
# Manhattan((0, 0), centre(frame)) in normalised coordinates: the paper's R_nav denominator.
NAV_NORM = FRAME_CENTRE[0] + FRAME_CENTRE[1]
# The largest Manhattan distance between two points of the unit square: the movement agent's worst case.
MAX_MANHATTAN = 2.0


def area(box: Box) -> float:
    """Area of a box; an empty or inverted box (x_r <= x_l or y_r <= y_l) has area 0."""
    return max(box[2] - box[0], 0.0) * max(box[3] - box[1], 0.0)


def centre(box: Box) -> tuple[float, float]:
    """The mean of the box's corners (the paper's ``center``)."""
    return (box[0] + box[2]) / 2, (box[1] + box[3]) / 2


def manhattan(a: Sequence[float], b: Sequence[float]) -> float:
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


def iou(a: Box, b: Box) -> float:
    """Intersection over union; 0 when either box is empty (so an inverted prediction scores 0)."""
    inter = area((max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])))
    union = area(a) + area(b) - inter
    return float(inter / union) if union > 0 else 0.0


# ------------------------------------------------------------------------------ global reward terms
def track_reward(box: Box | None, lam: float) -> float:
    """R_track = min(S/(0.25·S_frame), 2 − S/(0.25·S_frame))·λ_track: peak λ when the target fills a
    quarter of the frame, 0 at an empty box and at half the frame, −2λ at the whole frame.
    Not visible: 0 (the value of an empty box)."""
    if box is None:
        return 0.0
    ratio = area(box) / 0.25
    return float(min(ratio, 2.0 - ratio) * lam)


def nav_reward(box: Box | None, lam: float) -> float:
    """R_nav = −Manhattan(centre(m), centre(frame)) / Manhattan((0, 0), centre(frame))·λ_nav: 0 with
    the target centred, −λ with its centre in a corner. In normalised coordinates (identical to the
    pixel formula for square frames). Not visible: −λ, the worst value."""
    if box is None:
        return -lam
    return float(-manhattan(centre(box), FRAME_CENTRE) / NAV_NORM * lam)


def move_reward(speed: float, accel: float, penalty: float, speed_epsilon: float) -> float:
    """R_move = −penalty if speed = 0 (|speed| <= ε) and Δv <= 0 (the acceleration command does not
    push forward): braking or idling while standing still."""
    return -penalty if abs(speed) <= speed_epsilon and accel <= 0.0 else 0.0


def steer_reward(speed: float, steer: float, penalty: float, speed_epsilon: float) -> float:
    """R_steer = −penalty if speed = 0 (|speed| <= ε) and Δα ≠ 0 (any steering command): steering a
    car that does not move."""
    return -penalty if abs(speed) <= speed_epsilon and steer != 0.0 else 0.0


def diff_reward(accel: float, prev_accel: float, lam: float) -> float:
    """R_diff = −|Δv_t − Δv_{t−1}|·λ_diff: a sudden change of the acceleration command."""
    return float(-abs(accel - prev_accel) * lam)


def lost_reward(visible: bool, penalty: float) -> float:
    """R_lost = ``penalty`` (negative) on a step where the target is not in the frame, else 0."""
    return 0.0 if visible else penalty


def lost_end_reward(lost_steps: int, patience: int, penalty: float) -> float | None:
    """The terminal reward once the target has been out of frame ``patience`` steps in a row, else None
    (the episode goes on). ``patience`` 0 never ends an episode this way."""
    return float(penalty) if patience > 0 and lost_steps >= patience else None


def global_terms(
    box: Box | None, speed: float, accel: float, prev_accel: float, steer: float, cfg: RewardConfig
) -> dict[str, float]:
    """Every term of the global reward for one step without a collision.

    ``speed`` is the tracker's speed when the action was chosen; ``accel``/``steer`` the action,
    ``prev_accel`` the previous step's acceleration command (0 at the start of an episode), ``box``
    the target's true box after the step.
    """
    return {
        "track": track_reward(box, cfg.track),
        "nav": nav_reward(box, cfg.nav),
        "move": move_reward(speed, accel, cfg.move_penalty, cfg.speed_epsilon),
        "steer": steer_reward(speed, steer, cfg.steer_penalty, cfg.speed_epsilon),
        "diff": diff_reward(accel, prev_accel, cfg.diff),
        "lost": lost_reward(box is not None, cfg.lost),
    }


# ---------------------------------------------------------------------------------- task rewards
def detection_reward(pred: Box, true: Box | None, lam: float) -> float:
    """R_detect = IoU(m, a_d)·λ_detect. Not visible: 0 (no box to overlap)."""
    return 0.0 if true is None else iou(pred, true) * lam


def movement_reward(pred: Sequence[float], true: Box | None, lam: float) -> float:
    """R_movement = −Manhattan(a_n, centre(m))·λ_movement. Not visible: −2λ, the worst distance
    between two points of the unit square."""
    if true is None:
        return -MAX_MANHATTAN * lam
    return float(-manhattan(pred, centre(true)) * lam)


def obstacle_reward(pred: float, true_distance: float, lam: float) -> float:
    """R_obstacle = −|a_a − d_true|·λ_obstacle, with d_true the LIDAR's nearest distance (visibility
    of the target does not matter)."""
    return float(-abs(pred - true_distance) * lam)
