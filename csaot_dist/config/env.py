"""The ``env`` section: the world, the camera, the rewards and the randomised episodes."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from csaot_dist.config.base import Section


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
