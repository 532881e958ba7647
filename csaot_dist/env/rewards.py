"""The paper's rewards as pure functions (CSAOT, "Reward construction" and "Task-based component rewards").

Boxes are normalised image coordinates ``(x_l, y_l, x_r, y_r)`` in [0, 1] (x to the right, y down);
the frame is the unit square, so ``S_frame = 1`` and its centre is (0.5, 0.5). ``None`` as the true
box means the target is not visible. The paper prints some penalties without their sign; here every
penalty is returned negative and every reward is *added*:

    global = R_track + R_nav + R_move + R_steer + R_diff + R_lost      (or ``collision`` on a crash)

On a crash the step's reward is ``collision_reward``: the collision penalty, or more if that is what
it takes to bring the episode's CR down to the map's minimum, so that a crash is never a cheaper way
out than a lost target (see :func:`collision_reward`).

``R_lost`` is this project's one addition (``RewardConfig.lost``): the paper reports that an episode
that does not track for the whole maximum EL ends at the minimum CR, which needs a loss of the
target to cost far more than the per-step terms below (at most 4 per step) can; see :func:`lost_reward`.
The scales λ come from ``RewardConfig``.
"""

from __future__ import annotations

from collections.abc import Sequence

from csaot_dist.config import RewardConfig

Box = Sequence[float]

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


def collision_reward(cumulative_before: float, min_cumulative_reward: float, penalty: float) -> float:
    """Reward of a colliding step: ``penalty`` (negative), or lower so that the episode's CR ends at
    ``min_cumulative_reward`` at most.

    The paper's CR of a failed episode is the minimum ("unless the tracker can track the target for the
    span of the maximum EL, the CR is always the minimum value"). With a flat −50, crashing once the
    target was lost was the cheapest exit (a 40k-step run learned exactly that, docs/results.md): the
    lost-target stream costs ~−20 per step until CR −150. Ending a crash at the minimum CR makes every
    failure cost the same total, so the only ways to do better are to fail later (γ < 1) or not at all.
    """
    return float(min(penalty, min_cumulative_reward - cumulative_before))


def global_terms(
    box: Box | None,
    speed: float,
    accel: float,
    prev_accel: float,
    steer: float,
    cfg: RewardConfig,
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
