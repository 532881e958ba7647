"""The one config tree of csaot_dist.

Every section is a pydantic model with ``extra="forbid"``, so an unknown or mistyped key fails at
load time with a message that names it (``ppo.lerning_rate: Extra inputs are not permitted``).
YAML files give the values; ``--set a.b=c`` overrides them (parsed as YAML scalars).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from csaot_dist.methods import METHODS


class ConfigError(ValueError):
    """A config that cannot be used; the message names the offending key."""


class Section(BaseModel):
    """The base of every config section (the generalization, tune and pretrain configs' too): unknown keys
    are refused by name, assignments validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


# --------------------------------------------------------------------------------------------- env
class RewardConfig(Section):
    """Scales (λ) of the paper's reward components. Defaults keep every per-step term in [-3, 2]."""

    track: float = Field(1.0, description="λ_track: bbox-area reward, peak λ at 25 % of the frame.")
    nav: float = Field(1.0, description="λ_nav: normalised Manhattan distance of bbox centre to frame centre.")
    diff: float = Field(1.0, description="λ_diff: penalty on change of acceleration command between steps.")
    move_penalty: float = Field(3.0, description="R_move magnitude: braking while standing still.")
    steer_penalty: float = Field(3.0, description="R_steer magnitude: steering while standing still.")
    collision: float = Field(-50.0, description="Reward of a colliding step (the episode then ends).")
    detect: float = Field(1.0, description="λ_detect: IoU of the predicted and true bbox.")
    obstacle: float = Field(1.0, description="λ_obstacle: |predicted − true| nearest-obstacle distance, per metre.")
    movement: float = Field(1.0, description="λ_movement: Manhattan distance of predicted and true centre.")
    speed_epsilon: float = Field(
        0.05, ge=0, description="|speed| (m/s) below which the tracker counts as standing still."
    )
    lost: float = Field(-1.0, le=0, description="R_lost: added on a step where the target is not in the frame.")
    lost_patience: int = Field(
        3, ge=0, description="Steps in a row without the target in frame that end the episode (0: never)."
    )
    lost_end: float = Field(-40.0, le=0, description="Reward of the step on which lost_patience runs out.")

    @model_validator(mode="after")
    def _crash_never_cheaper_than_losing(self) -> RewardConfig:
        # A crash that costs less than losing the target teaches the tracker to crash once it is lost
        # (the first 40k-step run did exactly that, docs/results.md).
        if self.lost_patience:
            worst_lost = self.lost_end + self.lost_patience * (self.lost - self.nav)
            if self.collision > worst_lost:
                raise ValueError(
                    f"collision ({self.collision}) must not cost less than losing the target "
                    f"(lost_end + lost_patience * (lost - nav) = {worst_lost}); lower env.reward.collision "
                    "or raise env.reward.lost_end"
                )
        return self


class EpisodeRandomization(Section):
    """Per-episode variation of a map, drawn from the env's seeded ``np_random`` at reset (the same reset
    seed gives the same episode). All off by default: training and the paper's setting use the map as
    written. Evaluation turns it on (``evaluation()``), so a test episode is not one memorised trajectory."""

    target_speed: float = Field(
        0.0, ge=0, lt=1, description="The target's cruise speed times U(1 - x, 1 + x) per episode (0: the map's speed)."
    )
    start_along: float = Field(
        0.0,
        ge=0,
        description="The tracker's start moves U(-x, x) metres along its start heading (+ = towards the "
        "target), never closer than env.world.MIN_START_GAP (4 m centre to centre) behind the target's start.",
    )
    start_across: float = Field(0.0, ge=0, description="The tracker's start moves U(-x, x) metres sideways (+ = left).")
    obstacle_phase: bool = Field(
        False,
        description="Each dynamic obstacle starts at a uniformly random point of its path (False: its first waypoint).",
    )

    @property
    def enabled(self) -> bool:
        return bool(self.target_speed or self.start_along or self.start_across or self.obstacle_phase)

    @classmethod
    def evaluation(cls) -> EpisodeRandomization:
        """The test setting of ``csaot eval`` and the generalization job."""
        return cls(target_speed=0.2, start_along=2.0, start_across=0.5, obstacle_phase=True)


class RouteStart(Section):
    """Start-state curriculum (training): a share of episodes begin at a seeded point along the target's
    route, the tracker a gap behind it on the route, both heading along it at their start speeds (a chase
    configuration), so that a policy meets the bends from its first steps instead of only after it has
    learned to survive the straight before them. Off by default; evaluation always starts at the map's start."""

    probability: float = Field(0.0, ge=0, le=1, description="Share of episodes that start along the route (0: none).")
    max_fraction: float = Field(
        0.9, gt=0, le=1, description="The target starts U(0, x) of the route's length along it (0 = the map's start)."
    )
    gap: float = Field(
        6.0,
        ge=4.0,
        description="Metres along the route from the tracker's centre back from the target's (>= 4: the "
        "bodies never overlap).",
    )
    encounter: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Share of the route starts placed so that the tracker meets a dynamic obstacle "
        "where its beat crosses the route: the tracker starts encounter_lead seconds of the target's cruise before a "
        "crossing drawn uniformly, and that obstacle is phased to be there then, give or take encounter_spread "
        "(0: none; a map with no such crossing gets plain route starts).",
    )
    encounter_lead: tuple[float, float] = Field(
        (3.0, 10.0), description="Seconds (min, max), drawn uniformly, until the tracker reaches the crossing."
    )
    encounter_spread: float = Field(
        2.0,
        ge=0,
        description="Metres, drawn uniformly ±, of the obstacle from the crossing when the tracker reaches it.",
    )

    @model_validator(mode="after")
    def _lead_range(self) -> RouteStart:
        lo, hi = self.encounter_lead
        if not 0 < lo <= hi:
            raise ValueError(f"encounter_lead must be (min, max) with 0 < min <= max, got {self.encounter_lead}")
        return self


class EnvConfig(Section):
    map: str = Field("SingleTurn", description="A shipped map name or a path to a map-spec YAML.")
    frame_size: tuple[int, int] = Field((84, 84), description="Camera frame (height, width) in pixels.")
    renderer: Literal["tiny", "egl", "auto"] = Field(
        "tiny", description="tiny: CPU TinyRenderer (works everywhere); egl: GPU plugin; auto: egl if it loads."
    )
    control_period: float = Field(1.0, gt=0, description="Simulated seconds per decision step.")
    physics_hz: int = Field(60, ge=30, le=1000, description="PyBullet substeps per simulated second.")
    physics: Literal["kinematic", "stepped"] = Field(
        "kinematic",
        description="kinematic: the cars' substeps integrated in Python and the engine stepped only "
        "near a contact (the same trajectories, faster); stepped: every substep through PyBullet (the reference).",
    )
    camera_fov: float = Field(70.0, gt=10, lt=170, description="Vertical field of view of the tracker camera, degrees.")
    lidar_rays: int = Field(36, ge=4, le=1024, description="LIDAR rays in a horizontal circle.")
    lidar_range: float = Field(20.0, gt=0, description="LIDAR range in metres; also the obstacle agent's action bound.")
    lidar_observation: bool = Field(
        False,
        description="Observe the LIDAR scan too: obs['lidar'], each ray's range / lidar_range (1: nothing hit), "
        "ray 0 straight ahead, then counter-clockwise (beyond the paper, which uses the LIDAR for the reward only).",
    )
    lidar_rate: bool = Field(
        False,
        description="With lidar_observation, also obs['lidar_rate']: each ray's change since the last step "
        "(this scan minus the last, in the scan's units; zeros after reset), so that what moves across the rays "
        "(a crossing obstacle) differs from what the tracker's own motion sweeps past in one step's input.",
    )
    max_speed: float = Field(8.0, gt=0, description="Tracker speed limit in m/s.")
    start_jitter: float = Field(
        0.5, ge=0, description="Seeded uniform ±jitter of the tracker's start: metres in x and y, jitter/10 rad in yaw."
    )
    render_size: tuple[int, int] = Field((240, 320), description="(height, width) of render()'s chase view.")
    reward: RewardConfig = Field(default_factory=RewardConfig)
    randomize: EpisodeRandomization = Field(
        default_factory=EpisodeRandomization, description="Per-episode variation of the map (all off by default)."
    )
    route_start: RouteStart = Field(
        default_factory=RouteStart,
        description="Start-state curriculum: episodes that begin along the route (training only).",
    )

    @model_validator(mode="after")
    def _rate_of_an_observed_scan(self) -> EnvConfig:
        if self.lidar_rate and not self.lidar_observation:
            raise ValueError("lidar_rate=true needs lidar_observation=true (the rate is the observed scan's change)")
        return self


# ------------------------------------------------------------------------------------------ agents
class EncoderConfig(Section):
    kind: Literal["cnn", "resnet50", "pretrained", "autoencoder"] = Field(
        "cnn",
        description="cnn: compact CNN trained end to end; resnet50: frozen, local weights; pretrained: the CNN "
        "pre-trained on simulator ground truth by `csaot pretrain` (a csaot-gt/single-gt variant); autoencoder: the "
        "CNN pre-trained WITHOUT labels (`csaot pretrain --set objective=reconstruction`: frames only, as the paper's "
        "ImageNet ResNet50 knows nothing of this task), allowed in the paper-faithful methods.",
    )
    weights_path: str | None = Field(
        None,
        description="Local weights file: a ResNet50 state_dict (kind=resnet50) or a `csaot pretrain` safetensors "
        "file (kind=pretrained). Relative paths in a YAML file are relative to that file's folder.",
    )
    feature_dim: int = Field(256, ge=8, description="Size of the encoded frame vector.")
    freeze: bool = Field(
        True,
        description="kind=pretrained: frozen features (computed once per frame for all roles) or fine-tuned "
        "(every role its own copy).",
    )

    @model_validator(mode="after")
    def _resnet_needs_weights(self) -> EncoderConfig:
        if self.kind in ("resnet50", "pretrained", "autoencoder") and not self.weights_path:
            raise ValueError(
                f"encoder.kind={self.kind} needs encoder.weights_path (a local file; nothing is downloaded)"
            )
        if self.kind == "resnet50" and not self.freeze:
            raise ValueError(
                "encoder.freeze=false is for kind=pretrained or autoencoder; the resnet50 backbone is always frozen"
            )
        return self


class MoPConfig(Section):
    n_experts: int = Field(4, ge=1, description="Number of expert policy heads (paper: 4).")
    k: int = Field(2, ge=1, description="Experts chosen per input (paper: 2).")
    gate: Literal["softmax", "noisy"] = Field(
        "softmax", description="softmax: plain top-K of softmax(g(x)); noisy: noisy top-K with a load-balancing loss."
    )
    load_balance_coef: float = Field(0.01, ge=0, description="Weight of the load-balancing loss (noisy gate only).")
    hidden: int = Field(64, ge=1, description="Hidden units of each expert.")

    @model_validator(mode="after")
    def _k_le_n(self) -> MoPConfig:
        if self.k > self.n_experts:
            raise ValueError(f"mop.k ({self.k}) must be <= mop.n_experts ({self.n_experts})")
        return self


class CriticConfig(Section):
    """The value function. ``separate``: its own MLP on the actor's features with the gradient stopped,
    so value regression no longer trains the actor's encoder and trunk (at initialisation the value
    loss's gradient was ~40 against the policy loss's 0.05, and the CNN learned almost only from it)."""

    separate: bool = Field(
        True, description="A value network beside the actor's trunk (False: one shared trunk, the paper's)."
    )
    privileged: bool = Field(
        False,
        description="Asymmetric actor-critic: the critic also reads the simulator's state (relative pose and "
        "speed of the target, true box, episode progress). Not paper-faithful: only in *-gt methods.",
    )
    movers: bool = Field(
        False,
        description="With privileged: the critic also reads the nearest moving obstacle's position and "
        "velocity in the tracker's frame, so that its values can foresee a crossing (Complex).",
    )
    hidden: int = Field(128, ge=1, description="Width of the separate critic's MLP.")


class TeacherConfig(Section):
    """Teacher–student (a *-gt switch): a privileged scripted driver (``kind``) labels every state the
    student visits (DAgger's labelling; the student always acts, DAgger's β = 0 after its first round),
    and navigation's PPO loss adds the imitation term ``coef · Σ((mean − teacher) / bound)²`` on its Beta
    mean, decaying linearly to 0 over ``decay_steps`` env steps of learner data (``ppo.target_kl``'s early
    stop is off while the weight is above 0); from then on plain PPO fine-tunes what was imitated. The student reads only the paper's observations; the teacher reads
    the poses."""

    enabled: bool = Field(
        False, description="Label the student's states with a scripted teacher's actions (*-gt only)."
    )
    kind: Literal["follow-target", "route", "corner"] = Field(
        "follow-target",
        description="follow-target: FollowTarget (the target's trail and a straight-line gap); route: "
        "RouteFollower (drives the target's route, an arc-length gap behind; 20/20 randomised SimpleLoop episodes, "
        "but not SharpLoop's corners); corner: CornerFollower (a receding-horizon search against predictions of the "
        "target and the moving obstacles; 20/20 randomised episodes on all four maps, ~4 ms a step). All in "
        "env/scripted.py.",
    )
    distance: float = Field(
        6.0, gt=0, description="The teacher's following gap in metres (FollowTarget on SharpLoop: 7)."
    )
    coef: float = Field(1.0, gt=0, description="Initial weight of the imitation term in navigation's loss.")
    decay_steps: int | None = Field(
        30_000,
        ge=1,
        description="Env steps of learner data over which the weight falls linearly to 0 (None: constant).",
    )
    drive: float = Field(
        0.0,
        ge=0,
        le=1,
        description="DAgger's β: the probability that a training episode is driven by the teacher (its "
        "actions executed, the student's only labelled) rather than by the student; those steps train navigation by "
        "imitation and value regression only, never by PPO. 0: the student always drives.",
    )
    drive_decay_steps: int | None = Field(
        None, ge=1, description="Env steps of learner data over which β falls linearly to 0 (None: constant)."
    )
    mover_weight: float = Field(
        0.0,
        ge=0,
        description="Extra weight of the imitation term on steps with a moving obstacle's centre within "
        "mover_radius of the tracker's (read from the privileged state): the term becomes a weighted mean with "
        "weights 1 + mover_weight there, 1 elsewhere. The teacher's evasions are rare; 0: a plain mean.",
    )
    mover_radius: float = Field(10.0, gt=0, description="Metres: what counts as near for mover_weight.")
    movers: Literal["known", "seen", "visible", "none"] = Field(
        "known",
        description="What the corner teacher knows of the moving obstacles: known, every one always; seen, "
        "each from the first frame that shows it (the student's camera), its whole beat from then on; visible, each "
        "only while a frame shows it; none. Labels from less than the teacher knows agree better with what the "
        "student can know (kind: corner only).",
    )
    smooth: float = Field(
        0.0,
        ge=0,
        description="The corner teacher's cost per unit of steering change from what the car holds: "
        "smoother labels (without it its steering flips between near-equal choices from step to step; kind: "
        "corner only). 0: off.",
    )
    accel_smooth: float = Field(
        0.0,
        ge=0,
        description="The same for the acceleration: the corner teacher's cost per unit of change from the "
        "acceleration the car holds (without it the gap is kept bang-bang, full throttle and full brake alternating; "
        "Complex: 3 halves the label's change a step and still tracks the 20 test episodes; kind: corner only). 0: off.",
    )
    clearance: float | None = Field(
        None,
        gt=0,
        description="The corner teacher's clearance in metres from any obstacle's disc along its rollouts "
        "(None: the planner's 0.6). Larger: its evasions start earlier and pass wider, leaving an imitating student "
        "more room for error (Complex: 1.2 still tracks the 20 test episodes; kind: corner only).",
    )
    label_every: int = Field(
        1,
        ge=1,
        description="Label one step in N of the episodes that the student drives (the corner teacher's "
        "planning is ~3.4 ms a step, about as much CPU as the env: 2 gives the run more env steps in the same time; "
        "the teacher still follows every step, so each label is the one it gives when labelling all). The "
        "imitation term is a mean over the labelled steps; the episodes the teacher drives are labelled on every "
        "step (kind: corner only). 1: every step.",
    )
    loss: Literal["mse", "l1", "nll"] = Field(
        "mse",
        description="The imitation term per step: mse, Σ((mean − teacher) / bound)², the squared error of the "
        "Beta's mean (its fit is the teacher's mean action given what the student observes); l1, Σ|mean − teacher| / "
        "bound, whose fit is the median, decisive where the teacher swerves on most but not all similar steps; nll, "
        "−log π(teacher), the Beta's log-likelihood of the label (it also fits the spread).",
    )
    aggregate: int = Field(
        0,
        ge=0,
        description="DAgger's aggregated data set: navigation's learner keeps the last N labelled fragments "
        "(in memory: ~20 KB each with a frozen encoder's features, ~0.4 MB with 64x64 frames) and after each update "
        "takes aggregate_minibatches imitation-only steps on minibatches drawn from all of them (ppo/dagger.py). "
        "0: off, each batch is imitated only during its own update.",
    )
    aggregate_minibatches: int = Field(8, ge=1, description="Imitation steps on the aggregated set per update.")
    aggregate_fragments: int = Field(16, ge=1, description="Fragments in each of those minibatches.")

    @model_validator(mode="after")
    def _drive_needs_teacher(self) -> TeacherConfig:
        if self.drive > 0 and not self.enabled:
            raise ValueError("agents.teacher.drive > 0 needs agents.teacher.enabled=true (a teacher to drive)")
        if self.smooth > 0 and self.kind != "corner":
            raise ValueError(f"agents.teacher.smooth > 0 needs agents.teacher.kind=corner, got kind {self.kind!r}")
        if self.accel_smooth > 0 and self.kind != "corner":
            raise ValueError(
                f"agents.teacher.accel_smooth > 0 needs agents.teacher.kind=corner, got kind {self.kind!r}"
            )
        if self.label_every > 1 and self.kind != "corner":
            raise ValueError(
                f"agents.teacher.label_every > 1 needs agents.teacher.kind=corner (the teacher that can "
                f"follow a step without labelling it), got kind {self.kind!r}"
            )
        if self.clearance is not None and self.kind != "corner":
            raise ValueError(f"agents.teacher.clearance needs agents.teacher.kind=corner, got kind {self.kind!r}")
        if self.aggregate > 0 and not self.enabled:
            raise ValueError(
                "agents.teacher.aggregate > 0 needs agents.teacher.enabled=true (a teacher's labels to keep)"
            )
        if self.movers != "known" and self.kind != "corner":
            raise ValueError(
                f"agents.teacher.movers={self.movers!r} needs agents.teacher.kind=corner (only the corner "
                f"teacher plans around moving obstacles), got kind {self.kind!r}"
            )
        return self


class AgentsConfig(Section):
    method: Literal["csaot", "single", "csaot-gt", "single-gt"] = Field(
        "csaot",
        description="csaot: the paper's four role agents; single: its SingleAgent baseline; csaot-gt / "
        "single-gt: the same with ground-truth training signals (supervised first layer, pre-trained encoder, "
        "privileged critic), which are refused in the paper-faithful methods.",
    )
    encoder: EncoderConfig = Field(default_factory=EncoderConfig)
    mlp_hidden: int = Field(128, ge=1, description="Width of each agent's input MLP.")
    lstm_hidden: int = Field(128, ge=1, description="LSTM state size.")
    use_lstm: bool = Field(True, description="Ablation switch: False replaces the LSTM with identity.")
    use_mop: bool = Field(True, description="Ablation switch: False uses a plain MLP policy head.")
    task_rewards: bool = Field(
        True, description="Ablation switch: False trains first-layer agents on the global reward."
    )
    first_layer: Literal["ppo", "supervised"] = Field(
        "ppo",
        description="How detection, movement and obstacle learn: ppo on their task rewards (the paper), or "
        "supervised regression on the ground truth of the frame they see (csaot-gt only).",
    )
    navigation_margin: float = Field(
        0.0,
        ge=0,
        le=0.5,
        description="Navigation's Beta spans its action box widened by this on each side (the env "
        "clips to ±0.5), so that its mean can reach full throttle or full lock: a Beta mean nears a bound only with "
        "very large concentrations (an imitating student's steering stopped at 0.44 of the teacher's 0.5).",
    )
    mover_aux: float = Field(
        0.0,
        ge=0,
        description="Weight of an auxiliary loss on navigation (*-gt only; beyond the paper): a linear "
        "head on its memory's output predicts the nearest moving obstacle's position and velocity in the "
        "tracker's frame and its presence (the privileged state), so that the memory the actor reads tracks "
        "the movers it must evade. 0: off (no head).",
    )
    mover_input: bool = Field(
        False,
        description="A diagnostic, not a camera-only student (*-gt only; beyond the paper): navigation's input "
        "also carries the privileged nearest-mover state (position and velocity in the tracker's frame, presence; "
        "env/truth.py), at training and at evaluation. Whether a student that is told the movers learns to evade "
        "them tells a perception limit from a control one.",
    )
    lidar_input: bool = Field(
        False,
        description="Navigation's input also carries the LIDAR scan (beyond the paper, not ground truth: the "
        "tracker's own sensor, at training and at evaluation; needs env.lidar_observation=true; with env.lidar_rate "
        "also the scan's change since the last step), so that it can "
        "place the obstacles, moving ones included, around the car without reading them from the frame.",
    )
    critic: CriticConfig = Field(default_factory=CriticConfig)
    teacher: TeacherConfig = Field(default_factory=TeacherConfig)
    mop: MoPConfig = Field(default_factory=MoPConfig)

    @property
    def base_method(self) -> str:
        """``csaot`` or ``single``: the role layout, whatever the training signals."""
        return METHODS[self.method].layout

    @property
    def paper_faithful(self) -> bool:
        return METHODS[self.method].paper_faithful

    @model_validator(mode="after")
    def _privileged_only_in_gt(self) -> AgentsConfig:
        if self.paper_faithful:
            used = [
                name
                for name, on in (
                    ("agents.first_layer=supervised", self.first_layer == "supervised"),
                    ("agents.critic.privileged=true", self.critic.privileged),
                    ("agents.encoder.kind=pretrained", self.encoder.kind == "pretrained"),
                    ("agents.teacher.enabled=true", self.teacher.enabled),
                    ("agents.mover_aux > 0", self.mover_aux > 0),
                    ("agents.mover_input=true", self.mover_input),
                )
                if on
            ]
            if used:
                raise ValueError(
                    f"method {self.method!r} is the paper-faithful method and uses no ground truth; "
                    f"{', '.join(used)} need method {self.method}-gt"
                )
            if self.lidar_input:
                raise ValueError(
                    f"method {self.method!r} is the paper-faithful method, whose navigation reads no LIDAR; "
                    f"agents.lidar_input=true needs method {self.method}-gt"
                )
        if self.base_method == "single" and self.first_layer == "supervised":
            raise ValueError(f"agents.first_layer=supervised needs a first layer: method csaot-gt, not {self.method}")
        if self.critic.privileged and not self.critic.separate:
            raise ValueError("agents.critic.privileged needs agents.critic.separate=true (the actor must not read it)")
        if self.teacher.loss == "nll" and self.navigation_margin <= 0:
            raise ValueError(
                "agents.teacher.loss=nll needs agents.navigation_margin > 0: the teacher's labels reach the "
                "action bounds (full lock), where a Beta on the box itself has an unbounded density"
            )
        if self.critic.movers and not self.critic.privileged:
            raise ValueError(
                "agents.critic.movers needs agents.critic.privileged=true (the moving obstacles are "
                "part of the privileged state)"
            )
        return self


# --------------------------------------------------------------------------------------------- ppo
class PPOConfig(Section):
    learning_rate: float = Field(3e-4, gt=0, description="Adam learning rate (paper preset: 0.003).")
    lr_kl_target: float | None = Field(
        None,
        gt=0,
        description="Update sizing by measured KL: after each update the learning rate is divided by 1.5 "
        "when its mean approx-KL exceeded 2x this, multiplied by 1.5 when it fell below half of it (None: fixed rate).",
    )
    lr_bounds: tuple[float, float] = Field((1e-5, 3e-3), description="The range lr_kl_target may move the rate in.")
    epochs: int = Field(4, ge=1, description="Passes over each batch (paper: 2 epochs per sample).")
    minibatches: int = Field(4, ge=1, description="Minibatches per epoch; each holds whole fragments (sequences).")
    batch_fragments: int = Field(8, ge=1, description="Fragments gathered before one update.")
    gamma: float = Field(0.99, ge=0, le=1, description="Discount of the navigation (global) reward (paper: 1.0).")
    first_layer_gamma: float = Field(
        0.0,
        ge=0,
        le=1,
        description="Discount of the first layer's task rewards. Their reward scores this step's prediction alone "
        "(a bandit: a box predicted now changes no later reward), so 0 is exact and any larger value only adds "
        "variance; the paper uses one gamma for all.",
    )
    gae_lambda: float = Field(0.95, ge=0, le=1, description="GAE λ.")
    clip: float = Field(0.2, gt=0, description="PPO ratio clip ε.")
    target_kl: float | None = Field(
        0.05, gt=0, description="Stop an update's epochs once the approx-KL of a minibatch exceeds this (None: never)."
    )
    value_coef: float = Field(0.5, ge=0)
    agac_coef: float = Field(
        0.0,
        ge=0,
        description="AGAC directed exploration for navigation (ppo/agac.py): weight c of the advantage bonus "
        "c·(log π_old(a) − log π_adv(a)) from an adversary that imitates the actor (0: off; no privileged input).",
    )
    agac_decay_steps: int | None = Field(
        None, ge=1, description="Env steps of learner data over which agac_coef falls linearly to 0 (None: constant)."
    )
    agac_hidden: int = Field(64, ge=1, description="Width of the AGAC adversary's MLP.")
    entropy_coef: float = Field(
        0.01, ge=0, description="Entropy bonus (the schedule's start when entropy_decay_steps is set)."
    )
    entropy_coef_final: float = Field(0.0, ge=0, description="Entropy bonus at the end of the schedule.")
    entropy_decay_steps: int | None = Field(
        None,
        ge=1,
        description="Env steps of learner data over which the bonus moves linearly from entropy_coef to "
        "entropy_coef_final, then stays (None: constant entropy_coef).",
    )
    max_grad_norm: float = Field(0.5, gt=0)
    normalize_advantages: bool = True
    normalize_returns: bool = Field(
        True,
        description="The critic regresses returns scaled by their running mean and std (returns reach −50; "
        "unscaled, the value loss swamps the policy loss).",
    )
    clip_value: bool = Field(False, description="Clip the value update like the policy ratio.")
    supervised_coef: float = Field(
        1.0, gt=0, description="Weight of the supervised loss (agents.first_layer=supervised)."
    )
    supervised_epochs: int | None = Field(
        None,
        ge=1,
        description="Passes over each batch for the supervised first layer (agents.first_layer=supervised; "
        "None: epochs). A regression on frozen features needs fewer than PPO, and its three learners were half "
        "of a csaot-gt run's CPU at 4.",
    )
    epsilon_greedy: float = Field(0.0, ge=0, le=1, description="Initial ε of ε-greedy exploration (paper: 0.99).")
    epsilon_decay: float = Field(
        0.9, gt=0, le=1, description="ε multiplied by this once per decay interval (paper: 0.9)."
    )
    epsilon_decay_steps: int | None = Field(
        None,
        ge=1,
        description="Env steps of learner data per ε decay (None: once per update, which with the "
        "paper's 0.9 leaves ε ~ 0 after ~44 updates).",
    )
    epsilon_min: float = Field(0.0, ge=0, le=1)
    device: str = Field("cpu", description="Torch device of the learner: cpu, cuda, or auto.")


# ----------------------------------------------------------------------------------------- runtime
class BudgetConfig(Section):
    env_steps: int | None = Field(None, ge=1, description="Stop after this many environment steps in total.")
    episodes: int | None = Field(None, ge=1, description="Stop after this many finished episodes.")
    wall_time_s: float | None = Field(None, gt=0, description="Stop after this many seconds.")

    @model_validator(mode="after")
    def _some_budget(self) -> BudgetConfig:
        if self.env_steps is None and self.episodes is None and self.wall_time_s is None:
            raise ValueError("runtime.budget needs at least one of env_steps, episodes, wall_time_s")
        return self


class ProceduralTrain(Section):
    """Generated training maps beside ``runtime.train_maps`` (a generalist's variety): ``count`` maps of
    seeds ``seed .. seed + count - 1``, difficulties spread over ``difficulty`` (``procedural.procedural_pool``).
    Keep the seeds apart from every test map's (``csaot generalize`` refuses an overlap)."""

    count: int = Field(0, ge=0, le=100_000, description="Generated training maps (0: none).")
    seed: int = Field(100_000, ge=0, description="Seed of the first; map k uses seed + k.")
    difficulty: tuple[float, float] = Field(
        (0.3, 0.8), description="[lowest, highest] generator difficulty, in [0, 1]."
    )
    share: float | None = Field(
        None,
        ge=0,
        le=1,
        description="Share of episodes on a generated map (the rest on train_maps, each equally "
        "often); None: every map of the pool equally often.",
    )

    @field_validator("difficulty")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= v[0] <= v[1] <= 1.0:
            raise ValueError(f"needs 0 <= lowest <= highest <= 1, got {list(v)}")
        return v

    def seeds(self) -> range:
        return range(self.seed, self.seed + self.count)


class RuntimeConfig(Section):
    mode: Literal["ray", "serial"] = Field("ray", description="ray: distributed; serial: one process, for debugging.")
    ship_features: bool = Field(
        True,
        description="With one frozen encoder shared by every role (agents.encoder freeze), fragments carry its "
        "features of each frame (0.5 KB a step) instead of the pixels (12 KB at 64x64); the learners read them as "
        "they are. Off: the frames travel (e.g. to inspect them).",
    )
    share_observations: bool = Field(
        True,
        description="Each env window's observations (frames or features, and their ground truth) travel once "
        "per worker on traj/obs/{worker}, not once in every role's fragment; the learners join them back. Off: "
        "every role's fragment carries its own copy (4x the frames' bytes with CSAOT's four roles).",
    )
    num_workers: int | None = Field(None, ge=1, description="Rollout workers; default fills the machine's cores.")
    envs_per_worker: int = Field(
        4,
        ge=1,
        le=64,
        description="Envs each rollout worker steps in lockstep with one batched forward pass per step "
        "(CSAOT: 1.6x the env steps/s of 1 on 2 cores, docs/benchmarks.md).",
    )
    train_maps: list[str] | None = Field(
        None,
        description="Maps the workers train on (names, YAML paths, procedural:SEED[:DIFFICULTY]); default "
        "[env.map]. Up to envs_per_worker maps: each env keeps one; more (with procedural_train): each env draws "
        "its next episode's map, seeded.",
    )
    procedural_train: ProceduralTrain = Field(default_factory=ProceduralTrain)
    fragment_length: int = Field(32, ge=2, le=4096, description="Steps per trajectory fragment.")
    max_policy_lag: int = Field(4, ge=0, description="Fragments more versions behind than this are dropped (counted).")
    weights_interval_s: float = Field(
        0.0,
        ge=0,
        description="A learner publishes its weights at most this often (the newest then, when the "
        "interval has passed); its queryable always answers with the newest. Every publish reaches every worker, "
        "so at scale the weights fan-out (workers x updates/s x size) is the first limit (docs/benchmarks.md, "
        "'Scale on paper'); a longer interval shows as policy lag. 0: after every update.",
    )
    learner_queue: int = Field(64, ge=1, description="Bounded fragment queue per learner (backpressure beyond).")
    worker_cpus: float = Field(0.5, gt=0, description="Ray CPU request per worker (fractional is fine).")
    learner_cpus: float = Field(0.25, gt=0, description="Ray CPU request per learner.")
    learner_gpus: float = Field(0.0, ge=0, description="Ray GPU request per learner.")
    torch_threads: int = Field(1, ge=1, description="torch threads in each process (avoid oversubscription).")
    checkpoint_every: int = Field(20, ge=1, description="Learner updates between checkpoints.")
    checkpoint_dir: str = Field("checkpoints", description="Where learners write checkpoints (per run id).")
    stats_interval_s: float = Field(2.0, gt=0, description="How often the driver logs metrics to MLflow.")
    liveliness_timeout_s: float = Field(
        60.0,
        gt=0,
        description="A worker with no steps, or a learner with no update while data flows, for this long is replaced.",
    )
    seed: int = Field(0, ge=0)
    budget: BudgetConfig = Field(default_factory=lambda: BudgetConfig(env_steps=20_000))


class TransportConfig(Section):
    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:0"],
        description="zenoh endpoints the driver listens on; loopback by default (port 0 = pick a free one).",
    )
    connect: list[str] = Field(default_factory=list, description="zenoh endpoints to connect to (cluster routers).")
    advertise: list[str] = Field(
        default_factory=list,
        description="Endpoints workers and learners connect to, when the hub listens on 0.0.0.0 (e.g. tcp/HEAD_IP:7447).",
    )
    zenoh_config: str | None = Field(None, description="A zenoh JSON5 config file passed through (TLS, ACL).")
    max_payload_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="Messages larger than this are rejected.")

    @field_validator("listen", "connect", "advertise")
    @classmethod
    def _endpoint_shape(cls, v: list[str]) -> list[str]:
        for e in v:
            if "/" not in e:
                raise ValueError(f"zenoh endpoint {e!r} must look like proto/host:port, e.g. tcp/127.0.0.1:7447")
        return v


class TrackingConfig(Section):
    uri: str | None = Field(
        None, description="MLflow tracking URI; default MLFLOW_TRACKING_URI or sqlite:///mlflow.db."
    )
    experiment: str = Field("csaot", description="MLflow experiment name.")
    run_name: str | None = None
    log_checkpoints: bool = Field(True, description="Upload final checkpoints as run artifacts.")


class Config(Section):
    env: EnvConfig = Field(default_factory=EnvConfig)
    agents: AgentsConfig = Field(default_factory=AgentsConfig)
    ppo: PPOConfig = Field(default_factory=PPOConfig)
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)
    transport: TransportConfig = Field(default_factory=TransportConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)

    @model_validator(mode="after")
    def _lidar_observed(self) -> Config:
        if self.agents.lidar_input and not self.env.lidar_observation:
            raise ValueError("agents.lidar_input=true needs env.lidar_observation=true (the scan navigation reads)")
        return self

    def flat(self) -> dict[str, Any]:
        """The config as dotted keys, for MLflow params."""
        return flatten(self.model_dump(mode="json"))

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)


# ------------------------------------------------------------------------------------------ loading
def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def format_validation_error(err: ValidationError, header: str, prefix: str = "") -> str:
    """One line per problem, each naming its dotted key (``ppo.learning_rate: ...``; ``prefix``, e.g.
    ``env.``, before keys given relative to a section). Every config error of the package reads so."""
    lines = [header]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        lines.append(f"  {prefix}{loc}: {e['msg']}" if loc else f"  {prefix.rstrip('.') or '<root>'}: {e['msg']}")
    return "\n".join(lines)


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``a.b=c`` overrides; values are parsed as YAML (``3``, ``true``, ``[1, 2]``)."""
    data = copy.deepcopy(data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. ppo.learning_rate=0.001")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not all(key.split(".")):
            raise ConfigError(f"--set {item!r}: empty key segment")
        try:
            value = yaml.safe_load(raw) if raw != "" else ""
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item!r}: value is not valid YAML: {e}") from e
        set_dotted(data, key, value, f"--set {item!r}")
    return data


def set_dotted(data: dict[str, Any], key: str, value: Any, what: str = "") -> None:
    """``data[a][b][c] = value`` for ``key`` ``a.b.c`` (sections made as needed); ``what`` names the key in
    the error when a part of the path is a value, not a section."""
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{what or key}: {p} is a value, not a section")
        node = nxt
    node[parts[-1]] = value


M = TypeVar("M", bound=BaseModel)


def validate_model(model: type[M], data: dict[str, Any] | None, what: str, source: str) -> M:
    """``model`` from ``data``, or a ConfigError with one line per bad key (the config trees of training,
    ``csaot pretrain`` and ``csaot tune`` all load through here)."""
    try:
        return model.model_validate(data or {})
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, f"invalid {what} ({source}):")) from None


def config_from_dict(data: dict[str, Any] | None, source: str = "<dict>") -> Config:
    return validate_model(Config, data, "config", source)


def read_yaml_mapping(path: str | Path, what: str = "config") -> dict[str, Any]:
    """The mapping at the top of a YAML file, or a ConfigError that names the file and the problem."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} file not found: {p}")
    try:
        loaded = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{what} file {p} is not valid YAML: {e}") from e
    if loaded is not None and not isinstance(loaded, dict):
        raise ConfigError(f"{what} file {p} must hold a mapping at the top level")
    return loaded or {}


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a YAML config (or the defaults when ``path`` is None) and apply ``--set`` overrides."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        data = _read_config_file(Path(path), ())
    if overrides:
        data = apply_overrides(data, overrides)
    return config_from_dict(data, source)


def _read_config_file(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    """A config file's mapping with its ``extends:`` base merged under it: a study config states only how it
    differs from the config it builds on (a path relative to its own folder; sections merge key by key,
    any other value, lists included, replaces the base's). Each file's relative paths are its own."""
    data = _paths_relative_to(read_yaml_mapping(path), path.parent)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: extends must be the path of the YAML config it builds on, got {base!r}")
    base_path, chain = (path.parent / base).resolve(), (*chain, path.resolve())
    if base_path in chain:
        raise ConfigError(f"{path}: extends {base} closes a loop ({' -> '.join(str(p) for p in (*chain, base_path))})")
    return _merged(_read_config_file(base_path, chain), data)


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def _paths_relative_to(data: dict[str, Any], folder: Path) -> dict[str, Any]:
    """A relative ``agents.encoder.weights_path`` of a YAML file, made absolute from the file's folder
    (so a shipped config works from any working directory; ``--set`` paths stay relative to the cwd)."""
    agents = data.get("agents")
    encoder = agents.get("encoder") if isinstance(agents, dict) else None
    wp = encoder.get("weights_path") if isinstance(encoder, dict) else None
    if isinstance(wp, str) and wp and not Path(wp).expanduser().is_absolute():
        data = copy.deepcopy(data)
        data["agents"]["encoder"]["weights_path"] = str((folder / wp).resolve())
    return data
