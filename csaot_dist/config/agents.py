"""The ``agents`` section: the method, the encoder, the networks, the critic, the teacher, the MoP head."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from csaot_dist.config.base import Section
from csaot_dist.methods import METHODS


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


class MoverShapingConfig(Section):
    """A privileged, shaped term on navigation's training reward for the nearest moving obstacle (*-gt only;
    beyond the paper). The collision penalty is one sparse −50 at the crash; this term tells PPO on every step
    that a mover is getting close, so that the evasion is credited where it starts. The potential is
    Φ(s) = −coef·max(0, 1 − d/reach), d the centre-to-centre distance (m) to the nearest mover (0 where the map
    has none). ``potential``: the reward gets γ·Φ(s') − Φ(s) (Ng et al. 1999: the optimal policy unchanged where
    a terminal state's Φ is 0; here a crash's own step keeps the Φ(s') of the state it leaves, so that the
    telescoping term never pays for a crash, a departure of at most γ·coef on that one step); otherwise Φ(s')
    itself, a per-step penalty for lingering near a mover. Only navigation's PPO reward changes: episode CR and every reported
    metric stay the env's reward."""

    coef: float = Field(0.0, ge=0, description="Depth of the potential at d = 0 (reward units). 0: off.")
    reach: float = Field(6.0, gt=0, description="Metres, centre to centre: beyond this a mover costs nothing.")
    potential: bool = Field(True, description="Potential-based (γΦ(s') − Φ(s)); False: the penalty Φ(s').")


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
        "target and the moving obstacles; 20/20 randomised episodes on all four maps, ~4 ms a step; "
        "env/corner_follower.py). The first two are in env/scripted.py.",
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
    decay_start: int = Field(
        0,
        ge=0,
        description="Env steps of learner data before the weight starts to fall (then over decay_steps): "
        "imitation at full weight first, then PPO fine-tuning on the task reward alone, as the teacher-student "
        "recipe goes (PPO sees what imitation cannot fit, e.g. an evasion's timing). 0: it falls from the start.",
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
    takeover: float = Field(
        0.0,
        ge=0,
        le=1,
        description="The probability that an episode the student drives hands the wheel to the teacher on its "
        "evasion steps (where the teacher's label parts from its mover-blind twin's by more than evasion_gap): "
        "the teacher's own evasion is executed from its first step, so the student is also labelled along an "
        "early, consistent evasion, not only along the rescues its own late states get. Those steps train "
        "navigation by imitation and value regression only, as drive's do; such episodes are left out of the "
        "training metrics (the student did not drive them alone). Needs kind corner, movers not none. 0: off.",
    )
    mover_weight: float = Field(
        0.0,
        ge=0,
        description="Extra weight of the imitation term on steps with a moving obstacle's centre within "
        "mover_radius of the tracker's (read from the privileged state): the term becomes a weighted mean with "
        "weights 1 + mover_weight there, 1 elsewhere. The teacher's evasions are rare; 0: a plain mean.",
    )
    mover_radius: float = Field(10.0, gt=0, description="Metres: what counts as near for mover_weight.")
    obstacle_weight: float = Field(
        0.0,
        ge=0,
        description="Extra weight of the imitation term on steps with an obstacle other than the target within "
        "obstacle_radius of the tracker's centre, read from the LIDAR scan navigation observes (the rays towards the "
        "target left out; needs agents.lidar_input=true): weights 1 + obstacle_weight there (added to mover_weight's). "
        "The teacher's clearance is kept on few steps, which a plain mean lets the open road outweigh. 0: off.",
    )
    obstacle_radius: float = Field(
        5.0, gt=0, description="Metres from the tracker's centre: what counts as near for obstacle_weight."
    )
    evasion_weight: float = Field(
        0.0,
        ge=-1,
        description="Extra weight of the imitation term on the steps where the movers change the teacher's label: "
        "a mover-blind twin of the corner teacher (movers: none, otherwise the same) labels every state too, and "
        "where the two labels differ by more than evasion_gap in either action the step weighs 1 + evasion_weight "
        "(added to mover_weight's and obstacle_weight's). Those are the evasions themselves, a few steps an "
        "encounter, where a student that fits the plain mean drives as the blind twin does (kind: corner, movers "
        "not none; the twin's plan is the teacher's own search scored without the movers, at almost no extra cost). Negative, down to -1: those steps weigh (1 + evasion_weight) times what they would, "
        "-1 leaving them to PPO alone, where a label that flips between passing ahead and waiting would teach its "
        "mean, as blind a drive as any (ADVISOR's idea: imitate only where the student can). 0: off.",
    )
    evasion_gap: float = Field(
        0.2,
        gt=0,
        description="The label difference (acceleration or steering, in action units; both range over +-0.5) "
        "above which a step counts as an evasion for evasion_weight.",
    )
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
    mover_clearance: float | None = Field(
        None,
        gt=0,
        description="The corner teacher's clearance in metres from the moving obstacles alone (None: clearance's). "
        "Wider than clearance: it parts from a crossing mover's beat earlier and by more, while the static obstacles "
        "beside a generated map's road keep the narrow clearance its route needs (kind: corner only).",
    )
    evade: Literal["any", "speed"] = Field(
        "any",
        description="How the corner teacher answers a mover: any, its cheapest plan (a swerve as often as a "
        "braking, the side flipping with the mover's phase); speed, by its speed alone, steering as its mover-blind "
        "twin, while some speed clears every mover, a swerve only where none does: labels an imitating student "
        "fits more easily (kind: corner, movers not none).",
    )
    horizon: int = Field(
        3,
        ge=1,
        le=6,
        description="The corner teacher's planning horizon in decision steps (each a control_period): a longer one "
        "sees a crossing mover earlier and starts its evasion sooner, at ~(horizon/3) times the cost (kind: corner only).",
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
        if self.decay_start > 0 and self.decay_steps is None:
            raise ValueError(
                "agents.teacher.decay_start > 0 needs agents.teacher.decay_steps (how long the fall takes)"
            )
        if self.drive > 0 and not self.enabled:
            raise ValueError("agents.teacher.drive > 0 needs agents.teacher.enabled=true (a teacher to drive)")
        if self.evasion_weight != 0 and (self.kind != "corner" or self.movers == "none"):
            raise ValueError(
                "agents.teacher.evasion_weight != 0 needs agents.teacher.kind=corner and movers other than none (its "
                f"evasions are where its label differs from a mover-blind twin's), got kind {self.kind!r}, movers "
                f"{self.movers!r}"
            )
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
        if self.takeover > 0 and (self.kind != "corner" or self.movers == "none"):
            raise ValueError(
                "agents.teacher.takeover > 0 needs agents.teacher.kind=corner and movers other than none (its "
                f"evasion steps are where its label parts from a mover-blind twin's), got kind {self.kind!r}, "
                f"movers {self.movers!r}"
            )
        if self.evade != "any" and (self.kind != "corner" or self.movers == "none"):
            raise ValueError(
                f"agents.teacher.evade={self.evade!r} needs agents.teacher.kind=corner and movers other than none, "
                f"got kind {self.kind!r}, movers {self.movers!r}"
            )
        for name in ("clearance", "mover_clearance"):
            if getattr(self, name) is not None and self.kind != "corner":
                raise ValueError(f"agents.teacher.{name} needs agents.teacher.kind=corner, got kind {self.kind!r}")
        if self.horizon != 3 and self.kind != "corner":
            raise ValueError(f"agents.teacher.horizon needs agents.teacher.kind=corner, got kind {self.kind!r}")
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
    action_point: Literal["mean", "mode"] = Field(
        "mean",
        description="The deterministic action of a role trained by PPO (evaluation, serving; training always "
        "samples): each Beta's mean, or its mode (α−1)/(α+β−2), the most likely action, which is sharper where the "
        "policy is concentrated (a full brake or lock, not its average). Roles learned by regression (the "
        "supervised first layer) and the estimates a role passes on keep the mean. Chosen per config on "
        "validation episodes (docs/results.md).",
    )
    weights: Literal["current", "average"] = Field(
        "current",
        description="Which trained weights evaluation, serving and export act with: the last update's (current) or "
        "their Polyak average (average; the run must have kept one: ppo.weight_average). Like action_point, an "
        "evaluation setting, chosen on validation episodes.",
    )
    critic: CriticConfig = Field(default_factory=CriticConfig)
    mover_shaping: MoverShapingConfig = Field(default_factory=MoverShapingConfig)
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
                    ("agents.mover_shaping.coef > 0", self.mover_shaping.coef > 0),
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
        if self.teacher.obstacle_weight > 0 and not self.lidar_input:
            raise ValueError(
                "agents.teacher.obstacle_weight > 0 needs agents.lidar_input=true (the obstacles near the car are "
                "read from the LIDAR scan in navigation's input)"
            )
        if self.critic.movers and not self.critic.privileged:
            raise ValueError(
                "agents.critic.movers needs agents.critic.privileged=true (the moving obstacles are "
                "part of the privileged state)"
            )
        return self
