"""The simulated world of one environment: its own PyBullet DIRECT client, the map's bodies, and
one decision step of physics followed by the sensors.

A decision step is ``control_period`` seconds of physics in ``round(control_period·physics_hz)``
substeps. Each substep the tracker's speed integrates the acceleration command, both cars get their
velocities (see ``vehicles``), dynamic obstacles move, the engine steps, and a contact of the
tracker with any body ends the step early (the episode ends on a collision anyway). Then the
camera renders once and the LIDAR scans once. With ``EnvConfig.physics = "kinematic"`` (the default)
the same substeps are computed in Python and the engine steps only those near a contact (see
``env.kinematic``); ``"stepped"`` runs every substep through the engine.

``reset`` draws the episode's variation from the env's seeded generator: the tracker's start jitter
(``EnvConfig.start_jitter``) and, when ``EnvConfig.randomize`` is on, the target's speed scale, the
tracker's start shift along and across its heading, and each dynamic obstacle's starting point on
its path; then, when ``EnvConfig.route_start`` is on, whether and where along the route the episode
starts, and whether it is an encounter start, one placed to meet a dynamic obstacle where its beat crosses
the route (``episode_params`` records what was drawn). With both off nothing beyond the jitter is
drawn, so an episode is exactly what it was before either existed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as p

from csaot_dist.config import EnvConfig
from csaot_dist.env import kinematic, obstacles, paths, scenery
from csaot_dist.env.camera import Camera, bbox_from_mask, choose_renderer
from csaot_dist.env.lidar import Lidar
from csaot_dist.env.maps import MapSpec
from csaot_dist.env.vehicles import LENGTH, Car, PathDriver, Pose

TRACKER_RGBA = (0.15, 0.35, 0.85, 1.0)
TARGET_RGBA = (0.85, 0.12, 0.1, 1.0)
CAMERA_HEIGHT = 0.8  # the height of the cars' centres, so a target straight ahead is centred vertically
GROUND_MARGIN = 60.0  # metres of ground beyond the map's extent, so the camera sees ground, not sky, below the horizon
# Closest start (centre to centre, along the tracker's start heading) that ``randomize.start_along`` may
# move the tracker to behind the target's start: one car length plus 0.4 m, so the 3.6 m bodies never
# overlap at reset even with the start jitter's sideways part taken away (a 3 m centre gap would).
MIN_START_GAP = LENGTH + 0.4


@dataclass
class Sensed:
    """Everything one decision step observes, the privileged ground truth included."""

    frame: np.ndarray  # uint8 H×W×3
    bbox: np.ndarray | None  # normalised (x_l, y_l, x_r, y_r) of the target, None if not visible
    obstacle_distance: float
    collision: bool
    tracker: Pose
    target: Pose
    tracker_speed: float
    # Per dynamic obstacle (map order): whether any of its pixels is in the frame (the segmentation mask).
    dynamic_in_view: tuple[bool, ...] = ()
    dynamic_bbox: np.ndarray | None = None  # normalised box around every dynamic obstacle's pixels, None if none
    dynamic_state: tuple[tuple[float, float, float, float], ...] = ()  # per dynamic obstacle: x, y, heading, speed
    lidar: np.ndarray | None = None  # float32 [rays]: each ray's range / lidar_range (1: nothing hit), ray 0 ahead
    # On a collision, what the tracker touches: sorted kinds among "mover", "static", "target".
    collided_with: tuple[str, ...] = ()

    @property
    def target_distance(self) -> float:
        return math.hypot(self.target.x - self.tracker.x, self.target.y - self.tracker.y)


class World:
    def __init__(self, spec: MapSpec, cfg: EnvConfig) -> None:
        self.spec, self.cfg = spec, cfg
        self.client = p.connect(p.DIRECT)
        try:
            self._build()
        except BaseException:
            p.disconnect(self.client)
            raise
        # engine_substeps: substeps that went through stepSimulation (all of them with physics: stepped).
        self.timings = {"physics_s": 0.0, "render_s": 0.0, "lidar_s": 0.0, "steps": 0, "engine_substeps": 0}
        self.episode_params: dict[str, object] = {}  # what the last reset drew (see ``reset``)

    def _build(self) -> None:
        c, cfg, spec = self.client, self.cfg, self.spec
        self.dt = 1.0 / cfg.physics_hz
        self.substeps = max(1, round(cfg.control_period * cfg.physics_hz))
        p.setGravity(0, 0, 0, physicsClientId=c)
        p.setTimeStep(self.dt, physicsClientId=c)
        # Before any body exists: the EGL plugin only draws visual shapes created after it loaded.
        flag, self._egl = choose_renderer(c, cfg.renderer)
        self.renderer = "egl" if self._egl is not None else "tiny"

        route = spec.target_path()
        xy = np.vstack([route.points, [spec.tracker.start[:2]]])
        scenery.create_ground(c, float(np.abs(xy).max()) + GROUND_MARGIN)
        scenery.create_road(c, route)
        self.static_bodies = static = [obstacles.create_static(c, o) for o in spec.static_obstacles]
        self.dynamic = [obstacles.DynamicObstacle(c, o) for o in spec.dynamic_obstacles]

        self.tracker = Car(c, TRACKER_RGBA)
        self.target = Car(c, TARGET_RGBA)
        self.driver = PathDriver(self.target, route, spec.target.speed)
        # (obstacle index, arc length on the route, arc length on its beat) per crossing, for encounter starts.
        self._crossings = [
            (i, s_r, s_o) for i, o in enumerate(self.dynamic) for s_r, s_o in paths.crossings(route, o.route)
        ]
        # The scripted target must never be derailed by scenery; only the tracker can hit it.
        for body in static + [o.body for o in self.dynamic]:
            p.setCollisionFilterPair(self.target.body, body, -1, -1, 0, physicsClientId=c)
        # What a contact's other body is, for ``Sensed.collided_with`` (the ground and road have no collision shape).
        self._body_kind = {b: "static" for b in static} | {o.body: "mover" for o in self.dynamic}
        self._body_kind[self.target.body] = "target"
        self._hit: tuple[str, ...] = ()  # the kinds behind the last contact found, read by _sense

        self.camera = Camera(c, cfg.frame_size, cfg.camera_fov, flag)
        self.chase = Camera(c, cfg.render_size, 60.0, flag)
        self.lidar = Lidar(c, cfg.lidar_rays, cfg.lidar_range)

    # ------------------------------------------------------------------------------------ episode
    def reset(self, rng: np.random.Generator) -> Sensed:
        j = self.cfg.start_jitter
        dx, dy, dyaw = rng.uniform(-j, j), rng.uniform(-j, j), rng.uniform(-j, j) * 0.1
        r = self.cfg.randomize
        scale, u, phases = 1.0, np.zeros(3), [0.0] * len(self.dynamic)
        if r.enabled:
            # Always the same draws in the same order, so turning one option on leaves the others' values.
            u = rng.uniform(-1.0, 1.0, size=3)
            f = rng.uniform(0.0, 1.0, size=len(self.dynamic))
            scale = 1.0 + r.target_speed * float(u[0])
            if r.obstacle_phase:
                phases = [float(fi) * o.route.length for fi, o in zip(f, self.dynamic, strict=True)]
        cruise = self.spec.target.speed * scale
        for o, phase in zip(self.dynamic, phases, strict=True):
            o.reset(phase)
        rs = self.cfg.route_start
        # Drawn after everything else and only when on, so that configs without it keep their episodes.
        route_s, encounter = None, None
        if rs.probability > 0 and rng.uniform() < rs.probability:
            # Drawn only when on and the map has a crossing, so that other configs keep their episodes.
            meet = rs.encounter > 0 and bool(self._crossings) and rng.uniform() < rs.encounter
            for _ in range(self.ROUTE_START_TRIES):  # a start inside an obstacle or the target is drawn again
                if meet:
                    route_s, encounter = self._encounter(rng, cruise)
                else:
                    route_s = float(rng.uniform(0.0, rs.max_fraction)) * self.driver.route.length
                along, across = self._place(route_s, cruise, dx, dy, dyaw, u)
                collision = self._tracker_in_contact()
                if not collision:
                    break
            else:
                route_s, encounter = None, None
                for o, phase in zip(self.dynamic, phases, strict=True):  # undo the encounter's phasing
                    o.reset(phase)
        if encounter is not None:
            phases = list(phases)
            phases[encounter["obstacle"]] = encounter["phase"]
        if route_s is None:
            along, across = self._place(None, cruise, dx, dy, dyaw, u)
            collision = self._tracker_in_contact()
        self.episode_params = {
            "start_jitter": [float(dx), float(dy), float(dyaw)],
            "target_speed_scale": scale,
            "target_speed": self.driver.cruise,
            "start_along": along,
            "start_across": across,
            "obstacle_phase": phases,
            "route_start": route_s,
            "encounter": encounter,
        }
        return self._sense(collision=collision)

    ROUTE_START_TRIES = 8

    def _encounter(self, rng: np.random.Generator, cruise: float) -> tuple[float, dict]:
        """Draw an encounter start (``route_start.encounter``): a crossing of a dynamic obstacle's beat with
        the route, the lead in seconds until the tracker gets there and the obstacle's offset from it then;
        phase that obstacle to match. Returns the target's arc length and what was drawn."""
        rs = self.cfg.route_start
        i, s_route, s_beat = self._crossings[int(rng.integers(len(self._crossings)))]
        lead = float(rng.uniform(*rs.encounter_lead))
        offset = float(rng.uniform(-rs.encounter_spread, rs.encounter_spread))
        o = self.dynamic[i]
        phase = o.route.wrap(s_beat + offset - o.speed * lead)
        o.reset(phase)
        # The tracker starts ``gap`` behind the target and cruises at about the target's speed.
        route_s = min(max(s_route - cruise * lead + rs.gap, 0.0), self.driver.route.length)
        return route_s, {"obstacle": i, "crossing": s_route, "lead": lead, "offset": offset, "phase": phase}

    def _place(
        self, route_s: float | None, cruise: float, dx: float, dy: float, dyaw: float, u: np.ndarray
    ) -> tuple[float, float]:
        """Put the target at arc length ``route_s`` of its route (None: the map's start), cruising at
        ``cruise`` m/s, and the tracker behind it (the map's start, or ``route_start.gap`` back along the
        route facing the target), then jitter and randomise the tracker's start; returns the (along,
        across) shift applied."""
        route, r = self.driver.route, self.cfg.randomize
        self.driver.reset(cruise, start=route_s or 0.0)
        tx, ty = route.point_at(route_s or 0.0)
        if route_s is None:
            x, y, yaw = self.spec.tracker.start
        else:
            back = route_s - self.cfg.route_start.gap
            if route.loop or back >= 0:
                x, y = route.point_at(back)
            else:  # an open route's start: extend its first segment backwards
                h = route.heading_at(0.0)
                x, y = route.points[0, 0] + back * math.cos(h), route.points[0, 1] + back * math.sin(h)
            yaw = math.atan2(ty - y, tx - x)  # facing the target: it is in view from the first frame
        x, y = x + dx, y + dy
        along, across = r.start_along * float(u[1]), r.start_across * float(u[2])
        c, s = math.cos(yaw), math.sin(yaw)
        gap = (tx - x) * c + (ty - y) * s  # to the target, along the start heading
        along = min(along, max(gap - MIN_START_GAP, 0.0))  # stay behind the target
        x, y = x + along * c - across * s, y + along * s + across * c
        self.tracker.reset(x, y, yaw + dyaw, min(self.spec.tracker.speed, self.cfg.max_speed))
        return along, across

    def _tracker_in_contact(self) -> bool:
        # One zero-length collision pass so that contacts reflect the new poses.
        p.performCollisionDetection(physicsClientId=self.client)
        return self._contact(p.getContactPoints(bodyA=self.tracker.body, physicsClientId=self.client))

    def _contact(self, points: Sequence[tuple]) -> bool:
        """Whether the tracker's contact points hold any; on a contact keeps the bodies' kinds for ``Sensed.collided_with``
        (only a colliding step reads them, so the substeps without a contact skip the work)."""
        if points:
            self._hit = tuple(sorted({self._body_kind.get(q[2], "other") for q in points}))
        return bool(points)

    def step(self, accel: float, steer_left: float) -> Sensed:
        """Drive the tracker for one decision step: ``accel`` m/s², front-wheel angle ``steer_left`` rad (+ = left)."""
        t0 = time.perf_counter()
        if self.cfg.physics == "kinematic":
            collision = kinematic.step(self, accel, steer_left)
        else:
            collision = self.step_engine(accel, steer_left, 0)
        self.timings["physics_s"] += time.perf_counter() - t0
        self.timings["steps"] += 1
        return self._sense(collision)

    def step_engine(self, accel: float, steer_left: float, start: int) -> bool:
        """Substeps ``start``… of the decision step, each through the engine; True on a contact."""
        c, tracker, dt, vmax = self.client, self.tracker, self.dt, self.cfg.max_speed
        for _ in range(start, self.substeps):
            self.timings["engine_substeps"] += 1
            speed = min(max(tracker.speed + accel * dt, -vmax), vmax)
            tracker.drive(speed, steer_left, tracker.pose())
            self.driver.drive()
            for o in self.dynamic:
                o.move(dt)
            p.stepSimulation(physicsClientId=c)
            if self._contact(p.getContactPoints(bodyA=tracker.body, physicsClientId=c)):
                return True
        return False

    def _sense(self, collision: bool) -> Sensed:
        t0 = time.perf_counter()
        tr = self.tracker.pose()
        ahead = LENGTH / 2 + 0.1  # just in front of the bumper, so the camera never sees its own car
        eye = (tr.x + ahead * math.cos(tr.yaw), tr.y + ahead * math.sin(tr.yaw), CAMERA_HEIGHT)
        look = (eye[0] + math.cos(tr.yaw), eye[1] + math.sin(tr.yaw), CAMERA_HEIGHT)
        frame, seg = self.camera.capture(eye, look)
        bbox = bbox_from_mask(seg == self.target.body)
        masks = [seg == o.body for o in self.dynamic]
        in_view = tuple(bool(m.any()) for m in masks)
        dynamic_bbox = bbox_from_mask(np.logical_or.reduce(masks)) if any(in_view) else None
        t1 = time.perf_counter()
        distance = self.lidar.scan(tr.x, tr.y, tr.yaw)
        self.timings["render_s"] += t1 - t0
        self.timings["lidar_s"] += time.perf_counter() - t1
        return Sensed(
            frame,
            bbox,
            distance,
            collision,
            tr,
            self.target.pose(),
            self.tracker.speed,
            in_view,
            dynamic_bbox,
            tuple((*o.pose(), o.speed) for o in self.dynamic),
            self.lidar.ranges.copy(),
            self._hit if collision else (),
        )

    def render_chase(self) -> np.ndarray:
        """A third-person view from behind and above the tracker."""
        tr = self.tracker.pose()
        c, s = math.cos(tr.yaw), math.sin(tr.yaw)
        eye = (tr.x - 10.0 * c, tr.y - 10.0 * s, 6.0)
        look = (tr.x + 6.0 * c, tr.y + 6.0 * s, 0.5)
        return self.chase.capture(eye, look, segmentation=False)[0]

    def close(self) -> None:
        if self.client < 0:
            return
        if self._egl is not None:
            p.unloadPlugin(self._egl, physicsClientId=self.client)
        p.disconnect(self.client)
        self.client = -1
