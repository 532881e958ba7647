"""A scripted "follow the target" tracker that uses privileged ground truth (the target's pose).

It drives along the trail of positions the target has been seen at (not straight at the target,
which would cut corners into buildings), with pure pursuit at one decision step's lookahead, and
holds ``distance`` metres behind it with a proportional speed law. It proves each map solvable and
is the reference driver for benchmarks and recordings. With the defaults (6 m) it tracks SingleTurn,
SimpleLoop and Complex for their whole maximum EL; on SharpLoop's 120-degree corners a 6 m gap is too
short to turn behind the target without meeting it (``distance=7`` tracks the whole 45 steps). It reads ``info["tracker_pose"]``,
``info["target_pose"]`` and ``obs["speed"]``, so it works with ``TrackingEnv`` and the parallel env.

``RouteFollower`` drives the target's route an arc-length gap behind it (the route teacher), and
``CornerFollower`` is a model-predictive follower that also knows the obstacles and tracks all four
paper maps, SharpLoop's corners and Complex's crossing obstacles included.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from csaot_dist.env.paths import Polyline
from csaot_dist.env.spaces import NAV_BOUND
from csaot_dist.env.vehicles import WHEELBASE, PathDriver


class FollowTarget:
    """Privileged follower. ``act`` tries ``STEER_CANDIDATES`` wheel angles, predicts where each
    leaves the tracker after one decision step and where the target will be (extrapolating its last
    step's speed and turn rate), and picks the one that best keeps the target centred ahead while
    staying near the target's trail (the road it drove, which avoids corners and buildings)."""

    STEER_CANDIDATES = np.linspace(-NAV_BOUND, NAV_BOUND, 21)
    TRAIL_WEIGHT = 0.15  # rad of bearing error traded for one metre off the trail
    MARGIN = 1.5  # brake when the predicted gap falls this far below ``distance``

    def __init__(self, control_period: float = 1.0, distance: float = 6.0, gain: float = 0.5) -> None:
        self.period, self.distance, self.gain = control_period, distance, gain
        self.trail: list[tuple[float, float]] = []
        self._last: tuple[float, float, float] | None = None

    def reset(self) -> None:
        self.trail.clear()
        self._last = None

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
        """The navigation action (acceleration, steering; paper convention, + = right) for this step."""
        x, y, yaw = (float(v) for v in info["tracker_pose"])
        tx, ty, tyaw = (float(v) for v in info["target_pose"])
        speed, T = float(obs["speed"][0]), self.period
        v_t = w_t = 0.0
        if self._last is not None:
            lx, ly, lyaw = self._last
            v_t = math.hypot(tx - lx, ty - ly) / T
            w_t = math.remainder(tyaw - lyaw, math.tau) / T
        self._last = (tx, ty, tyaw)
        if not self.trail or math.hypot(tx - self.trail[-1][0], ty - self.trail[-1][1]) > 0.25:
            self.trail.append((tx, ty))
        del self.trail[:-12]  # the last dozen steps are all the road that matters

        # Where the target will be after this step (constant speed and turn rate).
        if abs(w_t) > 1e-3:
            px = tx + v_t / w_t * (math.sin(tyaw + w_t * T) - math.sin(tyaw))
            py = ty - v_t / w_t * (math.cos(tyaw + w_t * T) - math.cos(tyaw))
        else:
            px, py = tx + v_t * T * math.cos(tyaw), ty + v_t * T * math.sin(tyaw)

        gap = math.hypot(tx - x, ty - y)
        want = max(v_t + self.gain * (gap - self.distance), 0.0)
        accel = min(max((want - speed) / T, -NAV_BOUND), NAV_BOUND)

        road = np.array([*self.trail, (px, py)])
        steer_left, (ex, ey) = self._best_steer(road, (px, py), (x, y, yaw), speed, accel)
        if math.hypot(px - ex, py - ey) < self.distance - self.MARGIN:
            # The target is turning back across our way (a sharp corner): brake, and re-aim.
            accel = -NAV_BOUND
            steer_left, _ = self._best_steer(road, (px, py), (x, y, yaw), speed, accel)
        return np.array([accel, -steer_left], dtype=np.float32)

    def _best_steer(
        self,
        road: np.ndarray,
        target: tuple[float, float],
        pose: tuple[float, float, float],
        speed: float,
        accel: float,
    ) -> tuple[float, tuple[float, float]]:
        """(wheel angle, + = left; the tracker's position after the step) of the best candidate."""
        best, best_cost, best_end = 0.0, math.inf, (pose[0], pose[1])
        for steer_left in self.STEER_CANDIDATES:
            ex, ey, eyaw = _drive(*pose, speed, accel, float(steer_left), self.period)
            bearing = abs(math.remainder(math.atan2(target[1] - ey, target[0] - ex) - eyaw, math.tau))
            cost = bearing + self.TRAIL_WEIGHT * _distance_to_polyline(road, ex, ey)
            if cost < best_cost:
                best, best_cost, best_end = float(steer_left), cost, (ex, ey)
        return best, best_end


class RouteFollower:
    """Privileged follower that drives the target's own route, ``distance`` metres of arc behind it.

    It knows the route (the map spec's) and both poses: its speed law holds the gap along the route
    (not the straight-line gap, which shrinks on every bend), and each step it picks the wheel angle
    whose predicted pose after the step lies closest to the route point it should reach, heads along
    the route, and keeps the target's predicted position within ``fov`` rad of straight ahead. Made as
    a teacher for ``agents.teacher.kind: route``: under the evaluation randomisation it tracks
    SimpleLoop in 20 of 20 test episodes where ``FollowTarget`` tracks 15 (its straight-line speed law
    closes the gap on the loop's lobes and meets the target); on SharpLoop's 120-degree corners, which
    the target turns tighter than the tracker can, it loses the target (use ``FollowTarget`` there).
    """

    STEER_CANDIDATES = np.linspace(-NAV_BOUND, NAV_BOUND, 41)
    HEADING_LOOKAHEAD = 3.0  # metres of route ahead of the aim point that the heading term looks at

    def __init__(
        self,
        route: Polyline,
        control_period: float = 1.0,
        distance: float = 6.0,
        gain: float = 0.5,
        heading_weight: float = 1.0,
        bearing_weight: float = 2.0,
        fov: float = 0.45,
    ) -> None:
        self.route, self.period, self.distance, self.gain = route, control_period, distance, gain
        self.heading_weight, self.bearing_weight, self.fov = heading_weight, bearing_weight, fov
        self.reset()

    def reset(self) -> None:
        self._seg_tracker: int | None = None
        self._seg_target: int | None = None
        self._s_target: float | None = None

    def _gap(self, s_target: float, s_tracker: float, x: float, y: float) -> float:
        r = self.route
        if r.loop:
            return (s_target - s_tracker) % r.length
        if s_tracker <= 0.0:  # behind an open route's start: add the way along the first segment's extension
            h, (x0, y0) = r.heading_at(0.0), r.points[0]
            return s_target + max(0.0, -((x - x0) * math.cos(h) + (y - y0) * math.sin(h)))
        return s_target - s_tracker

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
        r, T = self.route, self.period
        x, y, yaw = (float(v) for v in info["tracker_pose"])
        tx, ty = (float(v) for v in info["target_pose"][:2])
        speed = float(obs["speed"][0])
        if self._seg_target is None:  # an episode's first step (it may start along the route): the nearest
            self._seg_target, self._seg_tracker = r.nearest_segment(tx, ty), r.nearest_segment(x, y)
        self._seg_target, s_target = r.advance(self._seg_target, tx, ty)  # then forward only
        assert self._seg_tracker is not None  # set together with _seg_target
        self._seg_tracker, s_tracker = r.advance(self._seg_tracker, x, y)
        v_target = speed
        if self._s_target is not None:
            d = s_target - self._s_target
            v_target = (d % r.length if r.loop else d) / T
        self._s_target = s_target
        want = max(v_target + self.gain * (self._gap(s_target, s_tracker, x, y) - self.distance), 0.0)
        accel = min(max((want - speed) / T, -NAV_BOUND), NAV_BOUND)

        s_aim = s_tracker + 0.5 * (2 * speed + accel * T) * T  # where the route says we will be
        ax, ay = r.point_at(s_aim) if (r.loop or s_aim >= 0.0) else (None, None)
        hx, hy = r.point_at(s_aim + self.HEADING_LOOKAHEAD)
        px, py = r.point_at(s_target + v_target * T)  # the target after this step
        best, best_cost = 0.0, math.inf
        for steer_left in self.STEER_CANDIDATES:
            ex, ey, eyaw = _drive(x, y, yaw, speed, accel, float(steer_left), T)
            off_route = 0.0 if ax is None or ay is None else math.hypot(ax - ex, ay - ey)  # both None or neither
            heading = abs(math.remainder(math.atan2(hy - ey, hx - ex) - eyaw, math.tau))
            bearing = abs(math.remainder(math.atan2(py - ey, px - ex) - eyaw, math.tau))
            cost = off_route + self.heading_weight * heading + self.bearing_weight * max(0.0, bearing - self.fov)
            if cost < best_cost:
                best, best_cost = float(steer_left), cost
        return np.array([accel, -best], dtype=np.float32)


def _drive(
    x: float, y: float, yaw: float, v: float, a: float, steer_left: float, T: float, n: int = 8
) -> tuple[float, float, float]:
    """The tracker's pose after ``T`` s of the env's bicycle model (see ``vehicles``)."""
    dt = T / n
    k = math.tan(steer_left) / WHEELBASE
    for _ in range(n):
        v += a * dt
        yaw += v * k * dt
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
    return x, y, yaw


def _distance_to_polyline(points: np.ndarray, x: float, y: float) -> float:
    if len(points) == 1:
        return math.hypot(points[0, 0] - x, points[0, 1] - y)
    a, b = points[:-1], points[1:]
    return float(np.min(_segment_point_distance(a[:, 0], a[:, 1], b[:, 0], b[:, 1], x, y, min_l2=1e-9)))


# ------------------------------------------------------------------------------------------------
MOVER_KNOWLEDGE = ("known", "seen", "visible", "none")  # CornerFollower(movers=...): see its __init__


class CornerFollower:
    """Privileged model-predictive follower: it searches short action sequences against a prediction of
    the target and of the moving obstacles, and keeps the target in the camera's view through corners.

    Each step it predicts the target's next ``horizon`` decision steps by running the target's own
    controller (``vehicles.PathDriver``: pure pursuit along the known route at its cruise speed), and the
    dynamic obstacles' positions along their beats (their phases and speeds are known: the reset's
    ``episode_params`` and the map spec; the step count gives the time). It rolls the tracker's bicycle
    model (vectorised) out for every sequence of a fine grid of first actions followed by coarse
    actions for the later steps, and scores each: the target outside ``camera_fov`` (minus
    ``fov_margin``) or hidden behind a static obstacle at a step's end; closer than ``min_gap`` to the
    target, or within ``clearance`` of an obstacle (static or dynamic) at any sample; the straight-line
    gap away from ``distance``; off the road (more than ``road_width`` from the route). The first action
    of the best sequence is taken (receding horizon). Unlike ``RouteFollower`` it slows down and turns
    early on SharpLoop's corners (which the target turns tighter than the tracker can), and it brakes
    or swerves for Complex's crossing obstacles.

    Under the evaluation randomisation, on the evaluation job's 20 episodes per map (``episode_seed(0, i)``)
    it tracks all four paper maps to full length (20/20 each; FollowTarget: SimpleLoop 15, SharpLoop 13,
    Complex 11; RouteFollower: SharpLoop 0, Complex 11), and 239/240 on 60 held-out episodes per map of
    seeds 2 and 3 each (one SharpLoop loss each). ``horizon=4, road_width=2.0`` is as good (479/480 on
    seeds 0-2) at about 1.5 times the cost. One ``act`` costs 3-5 ms (825 rollouts of 3 steps).

    Reads ``info["tracker_pose"]``, ``info["target_pose"]``, ``info["episode_length"]``, ``obs["speed"]``
    (and ``obs["steering"]`` with ``smooth_weight``, ``obs["acceleration"]`` with ``accel_smooth_weight``) and,
    on the reset's info, ``info["episode_params"]``
    (the target's cruise speed, the obstacles' phases; without them it estimates the speed from the
    target's motion and assumes phase 0, so on Complex it then meets crossing obstacles it did not expect). ``camera_fov`` (degrees, vertical; the
    frame is square) and ``max_speed`` must match the env's config.
    """

    FIRST_ACCEL = np.linspace(-NAV_BOUND, NAV_BOUND, 5)
    FIRST_STEER = np.linspace(-NAV_BOUND, NAV_BOUND, 11)
    LATER_ACCEL = np.array([-NAV_BOUND, 0.0, NAV_BOUND])
    SUBSTEPS = 5  # rollout samples per decision step (collision and clearance are checked at each)
    CAMERA_AHEAD = 1.9  # m, the camera's eye ahead of the car's centre (world._sense)
    CAR_CIRCLES = (-1.2, 0.0, 1.2)  # the tracker's 3.6 x 1.8 m body as three discs along its axis...
    CAR_RADIUS = 1.05  # ...of this radius
    TARGET_SUBSTEPS = 10  # the target controller's simulation steps per second of prediction

    def __init__(
        self,
        route: Polyline,
        control_period: float = 1.0,
        distance: float = 6.0,
        *,
        static_obstacles: Any = (),
        dynamic_obstacles: Any = (),
        camera_fov: float = 70.0,
        max_speed: float = 8.0,
        horizon: int = 3,
        fov_margin: float = 0.1,
        min_gap: float = 4.5,
        clearance: float = 0.6,
        road_width: float = 3.0,
        gap_weight: float = 1.0,
        visibility_weight: float = 20.0,
        bearing_weight: float = 0.5,
        road_weight: float = 1.0,
        steer_weight: float = 0.05,
        hold_later: bool = True,
        later_steer: int = 5,
        movers: str = "known",
        smooth_weight: float = 0.0,
        accel_smooth_weight: float = 0.0,
    ) -> None:
        if movers not in MOVER_KNOWLEDGE:
            raise ValueError(f"movers must be one of {', '.join(MOVER_KNOWLEDGE)}, got {movers!r}")
        self.route, self.period, self.distance = route, control_period, distance
        # What the planner knows of the moving obstacles (MOVER_KNOWLEDGE): "known", all of them always;
        # "seen", each from the first frame that shows it (info["dynamic_obstacles_in_view"]), its whole
        # beat from then on (an upper bound for a policy that reads only the frame, which must also infer
        # the motion from what it saw); "visible", each only while the frame shows it (no memory); "none".
        self.movers = movers
        self.half_fov = math.radians(camera_fov) / 2.0
        self.max_speed, self.horizon, self.fov_margin = max_speed, int(horizon), fov_margin
        self.min_gap, self.clearance, self.road_width = min_gap, clearance, road_width
        self.gap_weight, self.visibility_weight, self.bearing_weight = gap_weight, visibility_weight, bearing_weight
        self.road_weight, self.steer_weight = road_weight, steer_weight
        # Cost per unit of change from the steering the car holds (obs["steering"]): without it the search's
        # first steering flips between near-equal grid cells (Complex: a mean |change| of 0.164 a step against
        # a mean |steer| of 0.145; scripts/teacher_labels.py), labels that a student cannot fit from what it observes.
        self.smooth_weight = float(smooth_weight)
        # The same for the acceleration (from obs["acceleration"], the command in force): without it the gap is
        # kept bang-bang (Complex: a third of the labels at full throttle or full brake, the sign flipping on
        # 23 % of steps), a label whose mean, which an imitating student fits, is a timid 0.
        self.accel_smooth_weight = float(accel_smooth_weight)
        self.hold_later, self.later_steer = hold_later, np.linspace(-NAV_BOUND, NAV_BOUND, int(later_steer))
        # Static obstacles: discs (x, y, r) and boxes (x, y, yaw, half length, half width).
        self._discs = [(o.position[0], o.position[1], o.size[0]) for o in static_obstacles if o.shape == "cylinder"]
        self._boxes = [
            (o.position[0], o.position[1], o.yaw, o.size[0] / 2, o.size[1] / 2)
            for o in static_obstacles
            if o.shape == "box"
        ]
        # Dynamic obstacles as discs moving along their beats: (path, speed, radius).
        self._movers = [
            (
                Polyline(o.path, o.loop),
                o.speed,
                o.size[0] if o.shape == "cylinder" else math.hypot(o.size[0], o.size[1]) / 2,
            )
            for o in dynamic_obstacles
        ]
        self._build_sequences()
        self._build_fields()
        self.reset()

    @classmethod
    def for_map(cls, spec: Any, control_period: float = 1.0, distance: float = 6.0, **options: Any) -> CornerFollower:
        """The follower for a ``MapSpec``: its route, static and dynamic obstacles."""
        return cls(
            spec.target_path(),
            control_period,
            distance,
            static_obstacles=spec.static_obstacles,
            dynamic_obstacles=spec.dynamic_obstacles,
            **options,
        )

    def _build_sequences(self) -> None:
        first = np.array([(a, s) for a in self.FIRST_ACCEL for s in self.FIRST_STEER])
        later = np.array([(a, s) for a in self.LATER_ACCEL for s in self.later_steer])
        seqs = first[:, None, :]
        blocks = [self.horizon - 1] if self.hold_later else [1] * (self.horizon - 1)
        for length in blocks:
            if length < 1:
                continue
            n, m = len(seqs), len(later)
            block = np.repeat(np.tile(later, (n, 1))[:, None, :], length, axis=1)
            seqs = np.concatenate([np.repeat(seqs, m, axis=0), block], axis=1)
        self._accel = seqs[:, :, 0]  # (N, H), paper sign irrelevant: steering here is + = left
        self._steer_left = seqs[:, :, 1]
        self._k = np.tan(self._steer_left) / WHEELBASE
        # Per rollout sample (SUBSTEPS per decision step): the speed change and the curvature it applies.
        self._accel_dt = np.repeat(self._accel, self.SUBSTEPS, axis=1) * (self.period / self.SUBSTEPS)
        self._k_samples = np.repeat(self._k, self.SUBSTEPS, axis=1)

    def _rollouts(self, x: float, y: float, yaw: float, speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, S) tracker positions and headings at every rollout sample of every action sequence.

        Each sample is one semi-implicit bicycle step (the speed, then the chord at the mid heading), the
        speed held within the env's limit. The steps are running sums along the samples: np.add.accumulate
        adds left to right, so each value is a sample-by-sample loop's to the bit, from a dozen calls on the
        whole array instead of a dozen per sample."""
        N, dt = len(self._accel), self.period / self.SUBSTEPS
        PV = np.add.accumulate(np.concatenate([np.full((N, 1), speed), self._accel_dt], axis=1), axis=1)[:, 1:]
        if np.abs(PV).max() > self.max_speed:  # a rollout reaches the speed limit: clamp sample by sample
            PV = self._clamped_speeds(speed)
        W = PV * self._k_samples
        yaws = np.add.accumulate(np.concatenate([np.full((N, 1), yaw), W * dt], axis=1), axis=1)
        # float32 trigonometry: SIMD in numpy, a quarter of float64's cost; 1e-7 relative on a 0.2 s chord.
        mid = (yaws[:, :-1] + 0.5 * W * dt).astype(np.float32)
        X = np.add.accumulate(np.concatenate([np.full((N, 1), x), PV * np.cos(mid) * dt], axis=1), axis=1)[:, 1:]
        Y = np.add.accumulate(np.concatenate([np.full((N, 1), y), PV * np.sin(mid) * dt], axis=1), axis=1)[:, 1:]
        return X, Y, yaws[:, 1:]

    def _clamped_speeds(self, speed: float) -> np.ndarray:
        """(N, S) speeds at the samples with the env's speed limit applied at each (the rare case in which
        a rollout reaches it; otherwise the running sum is the same)."""
        out: np.ndarray = np.empty(self._accel_dt.shape)  # (N, S); numpy's stubs lose the shape's length
        pv = np.full(len(self._accel_dt), float(speed))
        for j in range(out.shape[1]):
            # np.minimum/np.maximum, not np.clip: the same values at a fifth of the call overhead.
            pv = np.minimum(np.maximum(pv + self._accel_dt[:, j], -self.max_speed), self.max_speed)
            out[:, j] = pv
        return out

    FIELD_CELL = 0.25  # m, the grid of the distance fields
    FIELD_MARGIN = 25.0  # m of grid beyond the route and the obstacles

    def _build_fields(self) -> None:
        """Distance fields: to the route's centre line, and to the nearest static obstacle's footprint."""
        pts = [self.route.points] + [np.array([[o[0], o[1]]]) for o in self._discs + self._boxes]
        xy = np.vstack(pts)
        lo, hi = xy.min(axis=0) - self.FIELD_MARGIN, xy.max(axis=0) + self.FIELD_MARGIN
        a, b = self.route.points[:-1], self.route.points[1:]

        def road(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            d = np.full(x.shape, np.inf)
            for (ax, ay), (bx, by) in zip(a.tolist(), b.tolist(), strict=True):
                d = np.minimum(d, _segment_point_distance(ax, ay, bx, by, x, y))
            return d

        def static(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            d = np.full(x.shape, 1e3)
            for ox, oy, rad in self._discs:
                d = np.minimum(d, np.hypot(x - ox, y - oy) - rad)
            for box in self._boxes:
                d = np.minimum(d, _box_distance(x, y, *box))
            return d

        self._road = _Field(road, tuple(lo), tuple(hi), self.FIELD_CELL)
        self._static = _Field(static, tuple(lo), tuple(hi), self.FIELD_CELL) if self._discs or self._boxes else None

    def reset(self) -> None:
        self._seg_target: int | None = None
        self._cruise: float | None = None
        self._phases: list[float] | None = None
        self._cruise_known = False
        self._chords = 0
        self._last_target: tuple[float, float] | None = None
        self._seen = [False] * len(self._movers)

    # ------------------------------------------------------------------------------ prediction
    def _predict_target(self, tx: float, ty: float, tyaw: float, n: int) -> np.ndarray:
        """(n, 2) target positions at the rollout's sample times (``SUBSTEPS`` per decision step)."""
        r, cruise = self.route, float(self._cruise or 0.0)
        per_sample = max(1, round(self.TARGET_SUBSTEPS * self.period / self.SUBSTEPS))
        dt = self.period / self.SUBSTEPS / per_sample
        seg = self._seg_target
        assert seg is not None  # act() calls observe() first, which sets it
        out = np.empty((n, 2))
        x, y, yaw = tx, ty, tyaw
        for i in range(n):
            for _ in range(per_sample):
                seg, s = r.advance(seg, x, y)
                v = cruise
                if not r.loop:
                    v = min(v, math.sqrt(2.0 * PathDriver.BRAKE * max(r.length - s - 0.5, 0.0)))
                cx, cy = r.point_at(s + PathDriver.LOOKAHEAD)
                alpha = math.atan2(cy - y, cx - x) - yaw
                steer = math.atan2(2.0 * WHEELBASE * math.sin(alpha), max(math.hypot(cx - x, cy - y), 1e-6))
                steer = min(max(steer, -PathDriver.MAX_STEER), PathDriver.MAX_STEER)
                x += v * math.cos(yaw) * dt
                y += v * math.sin(yaw) * dt
                yaw += v * math.tan(steer) / WHEELBASE * dt
            out[i] = x, y
        return out

    def _predict_movers(self, t0: float, n: int) -> list[tuple[np.ndarray, float]]:
        """Each dynamic obstacle's (n, 2) positions at the sample times after ``t0`` s, and its radius."""
        dt = self.period / self.SUBSTEPS
        phases = self._phases or [0.0] * len(self._movers)
        out = []
        for (path, speed, radius), phase, seen in zip(self._movers, phases, self._seen, strict=True):
            if self.movers == "none" or (self.movers in ("seen", "visible") and not seen):
                continue
            out.append((np.array([path.point_at(phase + speed * (t0 + dt * (i + 1))) for i in range(n)]), radius))
        return out

    # ------------------------------------------------------------------------------------- act
    def observe(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> None:
        """Follow this step's state without planning an action (``act`` does both): the target's progress
        along its route, its cruise speed, the movers seen. A caller that labels only some steps
        (``agents.teacher.label_every``) calls this on the others, so that every label is the one ``act``
        on every step would have given."""
        r, T = self.route, self.period
        tx, ty = (float(v) for v in info["target_pose"][:2])
        speed = float(obs["speed"][0])
        params = info.get("episode_params")
        if params is not None:  # the reset's info: what this episode drew
            self._cruise = float(params.get("target_speed", 0.0)) or None
            self._cruise_known = self._cruise is not None
            phases = params.get("obstacle_phase")
            self._phases = (
                [float(p) for p in phases] if phases is not None and len(phases) == len(self._movers) else None
            )
        if self.movers in ("seen", "visible") and self._movers:
            if "dynamic_obstacles_in_view" not in info:
                raise KeyError(
                    f"CornerFollower(movers={self.movers!r}) reads info['dynamic_obstacles_in_view'] (TrackingEnv's info)"
                )
            shown = [bool(b) for b in info["dynamic_obstacles_in_view"]]
            if len(shown) != len(self._movers):
                raise ValueError(
                    f"info['dynamic_obstacles_in_view'] has {len(shown)} flags; the map has {len(self._movers)} "
                    "moving obstacles"
                )
            self._seen = shown if self.movers == "visible" else [a or b for a, b in zip(self._seen, shown, strict=True)]
        if self._seg_target is None:
            self._seg_target = r.nearest_segment(tx, ty)
        self._seg_target, _ = r.advance(self._seg_target, tx, ty)
        if not self._cruise_known:
            # No reset info: the target cruises at a constant speed, so the longest step it has made (a chord,
            # never longer than the arc it drove); on the first step, the tracker's (the map's start speed).
            if self._last_target is not None:
                chord = math.hypot(tx - self._last_target[0], ty - self._last_target[1]) / T
                self._cruise = chord if self._chords == 0 else max(self._cruise or 0.0, chord)
                self._chords += 1
            elif self._cruise is None:
                self._cruise = speed
        self._last_target = (tx, ty)

    def act(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> np.ndarray:
        """The navigation action (acceleration, steering; paper convention, + = right) for this step."""
        self.observe(obs, info)
        x, y, yaw = (float(v) for v in info["tracker_pose"])
        tx, ty, tyaw = (float(v) for v in info["target_pose"])
        speed, T = float(obs["speed"][0]), self.period
        H, K = self.horizon, self.SUBSTEPS
        S = H * K
        target = self._predict_target(tx, ty, tyaw, S)  # (S, 2)
        t0 = float(info.get("episode_length", 0)) * T
        movers = self._predict_movers(t0, S)

        X, Y, YAW = self._rollouts(x, y, yaw, speed)  # (N, S) tracker poses at every sample

        horizon_s = H * T
        self._origin, self._target_now = (x, y), (tx, ty)
        self._reach = abs(speed) * horizon_s + 0.5 * NAV_BOUND * horizon_s**2 + 1.8  # + half a body
        self._target_reach = float(np.max(_norm(target[:, 0] - tx, target[:, 1] - ty)))
        cost = np.zeros(len(X))
        # Target: never closer than min_gap; the gap near ``distance`` at step ends.
        gap = _norm(target[None, :, 0] - X, target[None, :, 1] - Y)
        cost += 100.0 * np.maximum(self.min_gap - gap, 0.0).sum(axis=1)
        ends = np.arange(K - 1, S, K)
        cost += self.gap_weight * np.abs(gap[:, ends] - self.distance).sum(axis=1)
        # Visibility at step ends, from the camera's eye.
        ex = X[:, ends] + self.CAMERA_AHEAD * np.cos(YAW[:, ends])
        ey = Y[:, ends] + self.CAMERA_AHEAD * np.sin(YAW[:, ends])
        gx, gy = target[ends, 0][None, :], target[ends, 1][None, :]
        bearing = np.abs(np.remainder(np.arctan2(gy - ey, gx - ex) - YAW[:, ends] + math.pi, math.tau) - math.pi)
        out_of_view = np.maximum(bearing - (self.half_fov - self.fov_margin), 0.0)
        hidden = self._occluded(ex, ey, gx, gy)
        cost += self.visibility_weight * (out_of_view + hidden).sum(axis=1) + self.bearing_weight * bearing.sum(axis=1)
        # Obstacles: the body's discs against static and moving obstacles at every sample.
        cost += 100.0 * self._obstacle_violation(X, Y, YAW, movers)
        # The road.
        if self.road_weight > 0:
            off = self._road(X[:, ends], Y[:, ends])
            cost += self.road_weight * np.maximum(off - self.road_width, 0.0).sum(axis=1)
        cost += self.steer_weight * np.abs(self._steer_left[:, 0])
        if self.smooth_weight > 0:
            held_left = -float(obs["steering"][0])  # obs: the paper's convention, + = right
            cost += self.smooth_weight * np.abs(self._steer_left[:, 0] - held_left)
        if self.accel_smooth_weight > 0:
            cost += self.accel_smooth_weight * np.abs(self._accel[:, 0] - float(obs["acceleration"][0]))
        best = int(np.argmin(cost))
        return np.array([self._accel[best, 0], -self._steer_left[best, 0]], dtype=np.float32)

    # ------------------------------------------------------------------------------ geometry
    def _obstacle_violation(
        self, X: np.ndarray, Y: np.ndarray, YAW: np.ndarray, movers: list[tuple[np.ndarray, float]]
    ) -> np.ndarray:
        """Per rollout: the summed metres by which the body comes within ``clearance`` of an obstacle."""
        N = X.shape[0]
        total = np.zeros(N)
        x0, y0 = self._origin
        limit = self.CAR_RADIUS + self.clearance
        reach = self._reach + limit  # no rollout's body gets farther than this from the tracker's centre
        # The centre disc at every sample; the other discs only where the centre is near an obstacle (they
        # lie ``|o|`` metres from it). Exact: a moving obstacle by the triangle inequality; the static field,
        # bilinear over a 1-Lipschitz distance, changes by at most sqrt(2) per metre.
        offsets = [o for o in self.CAR_CIRCLES if o != 0.0]
        far = max((abs(o) for o in offsets), default=0.0)

        def off_centre(near: np.ndarray, violation: Any) -> None:
            """Add the off-centre discs' violations at the samples ``near`` (N, S) marks; ``violation(cx,
            cy, samples)`` gets those discs' centres and each one's sample index (column)."""
            rows = np.flatnonzero(near.any(axis=1))
            if not len(rows):
                return
            sub = near[rows]
            samples = np.nonzero(sub)[1]  # in the order boolean indexing picks them
            xs, ys, yaws = X[rows][sub], Y[rows][sub], YAW[rows][sub]
            c, s = np.cos(yaws), np.sin(yaws)  # the costly part: only for the samples that need it
            for o in offsets:
                v = np.zeros(sub.shape)
                v[sub] = violation(xs + o * c, ys + o * s, samples)
                total[rows] += v.sum(axis=1)

        if self._static is not None and float(self._static(np.array(x0), np.array(y0))) < reach:
            centre = self._static(X, Y)
            total += np.maximum(limit - centre, 0.0).sum(axis=1)
            off_centre(
                centre < limit + math.sqrt(2.0) * far + 1e-3,
                lambda cx, cy, _samples: np.maximum(limit - self._static(cx, cy), 0.0),
            )
        for pos, rad in movers:
            if float(np.min(_norm(pos[:, 0] - x0, pos[:, 1] - y0))) - rad > reach:
                continue
            centre = _norm(X - pos[None, :, 0], Y - pos[None, :, 1])
            total += np.maximum(limit + rad - centre, 0.0).sum(axis=1)

            def moving(cx: np.ndarray, cy: np.ndarray, samples: np.ndarray, rad: float = rad, pos=pos) -> np.ndarray:
                return np.maximum(limit + rad - _norm(cx - pos[samples, 0], cy - pos[samples, 1]), 0.0)

            off_centre(centre < limit + rad + far, moving)
        return total

    def _occluded(self, ex: np.ndarray, ey: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        """1.0 where the sight line from the eye (ex, ey) to the target (gx, gy) crosses a static obstacle."""
        hit = np.zeros(np.broadcast(ex, gx).shape, dtype=bool)
        # Every sight line lies within the hull of the eyes' and the target's reach: skip obstacles beyond.
        x0, y0 = self._origin
        lx, ly = self._target_now
        reach = self._reach + self.CAMERA_AHEAD
        for ox, oy, rad in self._discs:
            if float(_segment_point_distance(x0, y0, lx, ly, ox, oy)) - rad > reach + self._target_reach:
                continue
            hit |= _segment_point_distance(ex, ey, gx, gy, ox, oy) < rad
        for ox, oy, oyaw, hl, hw in self._boxes:
            if float(_segment_point_distance(x0, y0, lx, ly, ox, oy)) - math.hypot(hl, hw) > reach + self._target_reach:
                continue
            hit |= _segment_hits_box(ex, ey, gx, gy, ox, oy, oyaw, hl, hw)
        return hit.astype(np.float64)


class _Field:
    """A scalar function of the plane sampled on a grid, read back with bilinear interpolation (points
    outside the grid read its nearest edge): the per-sample distance lookups of the rollouts."""

    def __init__(self, fn: Any, lo: tuple[float, float], hi: tuple[float, float], cell: float) -> None:
        self.x0, self.y0, self.cell = lo[0], lo[1], cell
        nx, ny = int(math.ceil((hi[0] - lo[0]) / cell)) + 1, int(math.ceil((hi[1] - lo[1]) / cell)) + 1
        gx, gy = np.meshgrid(self.x0 + cell * np.arange(nx), self.y0 + cell * np.arange(ny))
        # (ny, nx); float32 halves what each map's teacher keeps (the generalist holds hundreds of maps)
        # and is far finer than the 0.6 m obstacle margin it is read against.
        self.values = fn(gx, gy).astype(np.float32)
        self.nx, self.ny = nx, ny

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        # np.minimum/np.maximum rather than np.clip: the same values, less call overhead (the rollouts' hot path).
        u = np.minimum(np.maximum((x - self.x0) / self.cell, 0.0), self.nx - 1.000001)
        v = np.minimum(np.maximum((y - self.y0) / self.cell, 0.0), self.ny - 1.000001)
        i, j = u.astype(np.intp), v.astype(np.intp)
        fu, fv = u - i, v - j
        gu = 1 - fu
        g, k = self.values.ravel(), j * self.nx + i  # flat indices: one gather per corner, no fancy 2-D indexing
        top = g.take(k) * gu + g.take(k + 1) * fu
        bottom = g.take(k + self.nx) * gu + g.take(k + self.nx + 1) * fu
        return top * (1 - fv) + bottom * fv


def _norm(dx: Any, dy: Any) -> Any:
    """sqrt(dx² + dy²): np.hypot guards against overflow that metre-scale coordinates never reach, at ten
    times the cost on the rollouts' arrays."""
    return np.sqrt(dx * dx + dy * dy)


def _segment_point_distance(ax: Any, ay: Any, bx: Any, by: Any, px: Any, py: Any, min_l2: float = 1e-12) -> np.ndarray:
    """Distance from points (px, py) to segments a-b (numpy broadcasting); ``min_l2`` floors a segment's
    squared length (a zero-length segment is its point)."""
    dx, dy = bx - ax, by - ay
    l2 = np.maximum(dx * dx + dy * dy, min_l2)
    f = np.clip(((px - ax) * dx + (py - ay) * dy) / l2, 0.0, 1.0)
    return _norm(ax + f * dx - px, ay + f * dy - py)


def _box_distance(px: Any, py: Any, ox: float, oy: float, oyaw: float, hl: float, hw: float) -> np.ndarray:
    """Distance from points to an oriented rectangle (centre, yaw, half length, half width); 0 inside."""
    c, s = math.cos(oyaw), math.sin(oyaw)
    dx, dy = px - ox, py - oy
    u, v = dx * c + dy * s, -dx * s + dy * c
    return _norm(np.maximum(np.abs(u) - hl, 0.0), np.maximum(np.abs(v) - hw, 0.0))


def _segment_hits_box(
    ax: Any, ay: Any, bx: Any, by: Any, ox: float, oy: float, oyaw: float, hl: float, hw: float
) -> np.ndarray:
    """Whether segments a-b cross an oriented rectangle (slab test in the rectangle's frame)."""
    c, s = math.cos(oyaw), math.sin(oyaw)
    au, av = (ax - ox) * c + (ay - oy) * s, -(ax - ox) * s + (ay - oy) * c
    bu, bv = (bx - ox) * c + (by - oy) * s, -(bx - ox) * s + (by - oy) * c
    lo, hi = np.zeros(np.broadcast(au, bu).shape), np.ones(np.broadcast(au, bu).shape)
    for p0, p1, h in ((au, bu, hl), (av, bv, hw)):
        d = p1 - p0
        small = np.abs(d) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (-h - p0) / d, (h - p0) / d
        tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
        inside = np.abs(p0) <= h
        tmin = np.where(small, np.where(inside, 0.0, 2.0), tmin)
        tmax = np.where(small, np.where(inside, 1.0, -1.0), tmax)
        lo, hi = np.maximum(lo, tmin), np.minimum(hi, tmax)
    return lo <= hi
