"""``CornerFollower``: a privileged model-predictive follower that knows the route, the obstacles and
their motion, and tracks all four paper maps (SharpLoop's corners and Complex's crossing obstacles
included): the CornerFollower teacher (``agents.teacher.kind: corner``) and the evaluation's scripted
reference. Its action grid and rollouts are ``env.rollouts``, its geometry and obstacle costs
``env.planar``."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from csaot_dist.env.paths import Polyline
from csaot_dist.env.planar import (
    DistanceField,
    body_violations,
    box_distance,
    footprints,
    norm,
    segment_point_distance,
    sight_blocked,
)
from csaot_dist.env.rollouts import SequenceRollouts
from csaot_dist.env.spaces import NAV_BOUND
from csaot_dist.env.vehicles import WHEELBASE, PathDriver

MOVER_KNOWLEDGE = ("known", "seen", "visible", "none")  # CornerFollower(movers=...): see its __init__
EVADE = ("any", "speed")  # CornerFollower(evade=...): see its __init__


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
        mover_clearance: float | None = None,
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
        evade: str = "any",
    ) -> None:
        if movers not in MOVER_KNOWLEDGE:
            raise ValueError(f"movers must be one of {', '.join(MOVER_KNOWLEDGE)}, got {movers!r}")
        if evade not in EVADE:
            raise ValueError(f"evade must be one of {', '.join(EVADE)}, got {evade!r}")
        # How it answers a mover: "any", the cheapest plan; "speed", by its speed alone while a plan with the
        # mover-blind plan's first steering clears every mover, a swerve only where none does. A student
        # imitates a braking or a waiting more easily than a swerve whose side flips with the mover's phase.
        self.evade = evade
        self.route, self.period, self.distance = route, control_period, distance
        # What the planner knows of the moving obstacles (MOVER_KNOWLEDGE): "known", all of them always;
        # "seen", each from the first frame that shows it (info["dynamic_obstacles_in_view"]), its whole
        # beat from then on (an upper bound for a policy that reads only the frame, which must also infer
        # the motion from what it saw); "visible", each only while the frame shows it (no memory); "none".
        self.movers = movers
        self.half_fov = math.radians(camera_fov) / 2.0
        self.max_speed, self.horizon, self.fov_margin = max_speed, int(horizon), fov_margin
        self.min_gap, self.clearance, self.road_width = min_gap, clearance, road_width
        # The clearance kept from the moving obstacles alone (None: ``clearance``). A wider one makes the
        # planner part from a crossing mover's beat earlier and by more, while the static obstacles that
        # line a generated map's road keep the narrow clearance the route needs.
        if mover_clearance is not None and mover_clearance < 0:
            raise ValueError(f"mover_clearance must be >= 0, got {mover_clearance}")
        self.mover_clearance = clearance if mover_clearance is None else float(mover_clearance)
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
        self._discs, self._boxes = footprints(static_obstacles)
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
        self.rollouts = SequenceRollouts(
            first,
            later,
            horizon=self.horizon,
            hold_later=self.hold_later,
            period=self.period,
            substeps=self.SUBSTEPS,
            max_speed=self.max_speed,
        )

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
                d = np.minimum(d, segment_point_distance(ax, ay, bx, by, x, y))
            return d

        def static(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            d = np.full(x.shape, 1e3)
            for ox, oy, rad in self._discs:
                d = np.minimum(d, np.hypot(x - ox, y - oy) - rad)
            for box in self._boxes:
                d = np.minimum(d, box_distance(x, y, *box))
            return d

        self._road = DistanceField(road, tuple(lo), tuple(hi), self.FIELD_CELL)
        self._static = (
            DistanceField(static, tuple(lo), tuple(hi), self.FIELD_CELL) if self._discs or self._boxes else None
        )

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
        """Each dynamic obstacle's (n, 2) positions at the sample times after ``t0`` s, and its radius (grown by
        what ``mover_clearance`` adds to ``clearance``, so that one limit serves both kinds of obstacle)."""
        dt = self.period / self.SUBSTEPS
        extra = self.mover_clearance - self.clearance
        phases = self._phases or [0.0] * len(self._movers)
        out = []
        for (path, speed, radius), phase, seen in zip(self._movers, phases, self._seen, strict=True):
            if self.movers == "none" or (self.movers in ("seen", "visible") and not seen):
                continue
            out.append(
                (np.array([path.point_at(phase + speed * (t0 + dt * (i + 1))) for i in range(n)]), radius + extra)
            )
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
        return self._plan(obs, info, blind=False)[0]

    def act_and_blind(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """``act``'s action, and the one that the same search picks with the moving obstacles left out: to the
        bit what a mover-blind copy of this planner (``movers="none"``) that followed the same states would
        take (``agents.teacher.evasion_weight``'s labels), for the cost of one plan, not two."""
        action, blind = self._plan(obs, info, blind=True)
        assert blind is not None
        return action, blind

    def _plan(
        self, obs: dict[str, np.ndarray], info: dict[str, Any], *, blind: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        self.observe(obs, info)
        x, y, yaw = (float(v) for v in info["tracker_pose"])
        tx, ty, tyaw = (float(v) for v in info["target_pose"])
        speed, T = float(obs["speed"][0]), self.period
        H, K = self.horizon, self.SUBSTEPS
        S = H * K
        target = self._predict_target(tx, ty, tyaw, S)  # (S, 2)
        t0 = float(info.get("episode_length", 0)) * T
        movers = self._predict_movers(t0, S)

        X, Y, YAW = self.rollouts(x, y, yaw, speed)  # (N, S) tracker poses at every sample

        horizon_s = H * T
        reach = abs(speed) * horizon_s + 0.5 * NAV_BOUND * horizon_s**2 + 1.8  # + half a body
        target_reach = float(np.max(norm(target[:, 0] - tx, target[:, 1] - ty)))
        cost = np.zeros(len(X))
        # Target: never closer than min_gap; the gap near ``distance`` at step ends.
        gap = norm(target[None, :, 0] - X, target[None, :, 1] - Y)
        cost += 100.0 * np.maximum(self.min_gap - gap, 0.0).sum(axis=1)
        ends = np.arange(K - 1, S, K)
        cost += self.gap_weight * np.abs(gap[:, ends] - self.distance).sum(axis=1)
        # Visibility at step ends, from the camera's eye.
        ex = X[:, ends] + self.CAMERA_AHEAD * np.cos(YAW[:, ends])
        ey = Y[:, ends] + self.CAMERA_AHEAD * np.sin(YAW[:, ends])
        gx, gy = target[ends, 0][None, :], target[ends, 1][None, :]
        bearing = np.abs(np.remainder(np.arctan2(gy - ey, gx - ex) - YAW[:, ends] + math.pi, math.tau) - math.pi)
        out_of_view = np.maximum(bearing - (self.half_fov - self.fov_margin), 0.0)
        hidden = sight_blocked(
            ex,
            ey,
            gx,
            gy,
            discs=self._discs,
            boxes=self._boxes,
            origin=(x, y),
            target=(tx, ty),
            reach=reach + self.CAMERA_AHEAD + target_reach,
        )
        cost += self.visibility_weight * (out_of_view + hidden).sum(axis=1) + self.bearing_weight * bearing.sum(axis=1)
        # Obstacles: the body's discs against static and moving obstacles at every sample.
        limit = self.CAR_RADIUS + self.clearance
        static_only, violation = body_violations(
            X,
            Y,
            YAW,
            circles=self.CAR_CIRCLES,
            limit=limit,
            origin=(x, y),
            reach=reach + limit,
            static=self._static,
            movers=movers,
        )
        # The blind plan's cost: the same terms, added in the same order, without the movers' violations.
        speed_only = self.evade == "speed" and bool(movers)
        blind_cost = cost + 100.0 * static_only if blind or speed_only else None
        cost += 100.0 * violation
        later: list[np.ndarray] = []
        # The road.
        if self.road_weight > 0:
            off = self._road(X[:, ends], Y[:, ends])
            later.append(self.road_weight * np.maximum(off - self.road_width, 0.0).sum(axis=1))
        later.append(self.steer_weight * np.abs(self.rollouts.steer_left[:, 0]))
        if self.smooth_weight > 0:
            held_left = -float(obs["steering"][0])  # obs: the paper's convention, + = right
            later.append(self.smooth_weight * np.abs(self.rollouts.steer_left[:, 0] - held_left))
        if self.accel_smooth_weight > 0:
            later.append(self.accel_smooth_weight * np.abs(self.rollouts.accel[:, 0] - float(obs["acceleration"][0])))
        for term in later:
            cost += term
            if blind_cost is not None:
                blind_cost += term
        best = int(np.argmin(cost))
        if speed_only:
            assert blind_cost is not None
            steer = self.rollouts.steer_left[:, 0]
            kept = np.flatnonzero(steer == steer[int(np.argmin(blind_cost))])  # the blind plan's first steering
            pick = int(kept[np.argmin(cost[kept])])
            if violation[pick] == static_only[pick]:  # some speed clears the movers; else the cheapest plan, a swerve
                best = pick
        if not blind:
            return self._first(best), None
        assert blind_cost is not None  # computed whenever the blind plan is asked for
        return self._first(best), self._first(int(np.argmin(blind_cost)))

    def _first(self, best: int) -> np.ndarray:
        """The first action of sequence ``best``."""
        return np.array([self.rollouts.accel[best, 0], -self.rollouts.steer_left[best, 0]], dtype=np.float32)
