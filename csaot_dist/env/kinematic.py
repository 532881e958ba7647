"""The kinematic decision step (``EnvConfig.physics = "kinematic"``, the default): a ``World``'s substeps
computed in plain Python, the engine asked only for clearances and handed the rest of the step where a
contact may come (``World.step_engine``). It gives the stepped loop's poses, contacts and early ends."""

from __future__ import annotations

import math
from typing import Protocol

import pybullet as p

from csaot_dist.config import EnvConfig
from csaot_dist.env.obstacles import DynamicObstacle
from csaot_dist.env.vehicles import RADIUS, WHEELBASE, Car, PathDriver, Pose


class World(Protocol):
    """What the kinematic step reads and moves of its ``world.World``."""

    client: int
    cfg: EnvConfig
    dt: float
    substeps: int
    tracker: Car
    target: Car
    driver: PathDriver
    dynamic: list[DynamicObstacle]
    static_bodies: list[int]

    def step_engine(self, accel: float, steer_left: float, start: int) -> bool: ...


# Gap (m, surface to surface) below which the engine steps the substep: Bullet reports a contact a
# few cm before the surfaces touch (collision margins, contact breaking threshold) and pushes from there.
NEAR = 0.3
REACH = 10.0  # range of the clearance query; a body beyond it counts as REACH away


def step(world: World, accel: float, steer_left: float) -> bool:
    """The decision step with the engine asked only what it must answer.

    The cars are kinematic (``vehicles``) and nothing else moves them until they touch something,
    so between contacts the engine's integration is the bicycle model's semi-implicit Euler step,
    which is computed here in plain Python, substep by substep, in the stepped loop's order. The
    engine is asked for clearances (``getClosestPoints``) and, from a clearance, each later
    substep's configuration is bounded: a body moved by ``t`` and turned by ``θ`` brings none of its
    points closer than ``|t| + 2·r·|sin(θ/2)|`` (``r``: centre to farthest point). Where a bound
    falls under ``NEAR`` even after a fresh query, the rest of the step is handed to the stepped loop
    (``World.step_engine``) with the engine's bodies at exactly that substep's state, so contacts,
    pushes and the step's early end are the engine's, as before.
    """
    tracker, target, driver, dt, vmax = world.tracker, world.target, world.driver, world.dt, world.cfg.max_speed
    dyn, near, r2 = world.dynamic, NEAR, 2.0 * RADIUS
    sin, cos, tan, hypot = math.sin, math.cos, math.tan, math.hypot
    k_t = tan(steer_left) / WHEELBASE
    tp, gp = tracker.pose(), target.pose()
    x, y, yaw, speed = tp.x, tp.y, tp.yaw, tracker.speed
    gx, gy, gyaw = gp.x, gp.y, gp.yaw
    gv, gsteer = target.speed, target.steer
    clear = None  # the last clearance query: (gaps, poses it was measured at)
    dist_none: list[float] = []
    for k in range(world.substeps):
        # This substep as the stepped loop does it: speed, tracker, target, obstacles, then the engine's
        # contact pass at (cars now, obstacles moved) and the cars' integration.
        v = speed + accel * dt
        v = -vmax if v < -vmax else (vmax if v > vmax else v)
        saved = driver.segment, driver.progress
        gv_k, gsteer_k = driver.command(gx, gy, gyaw)
        dist = [o.distance + o.speed * dt for o in dyn] if dyn else dist_none
        ok = False
        for fresh in (False, True):
            if fresh:
                if clear is not None and clear[1] == (x, y, yaw, gx, gy, gyaw):
                    break  # measured right here already: it is close
                clear = clearance(world, x, y, yaw, gx, gy, gyaw)
            elif clear is None:
                continue
            (static, to_target, dynamic), (x0, y0, yaw0, gx0, gy0, gyaw0) = clear
            tx, ty = x - x0, y - y0
            turn = r2 * abs(sin(0.5 * (yaw - yaw0)))
            ok = (
                static - hypot(tx, ty) - turn >= near
                and to_target - hypot(tx - gx + gx0, ty - gy + gy0) - turn - r2 * abs(sin(0.5 * (gyaw - gyaw0))) >= near
                and (not dyn or dynamic_apart(world, dynamic, dist, tx, ty, turn))
            )
            if ok:
                break
        if not ok:
            # Close to something: the engine takes this substep and the rest, from exactly here.
            driver.segment, driver.progress = saved
            tracker.place(x, y, yaw)
            target.place(gx, gy, gyaw)
            tracker.speed, target.speed, target.steer = speed, gv, gsteer
            for o in dyn:
                o.place()
            return world.step_engine(accel, steer_left, k)
        for o, d in zip(dyn, dist):
            o.distance = d
        speed, gv, gsteer = v, gv_k, gsteer_k
        x, y, yaw = x + v * cos(yaw) * dt, y + v * sin(yaw) * dt, yaw + v * k_t * dt
        gx, gy, gyaw = (gx + gv * cos(gyaw) * dt, gy + gv * sin(gyaw) * dt, gyaw + gv * tan(gsteer) / WHEELBASE * dt)
    # Leave the engine as the stepped loop would: bodies at their poses, cars at their last commands.
    tracker.place(x, y, yaw)
    target.place(gx, gy, gyaw)
    tracker.drive(speed, steer_left, Pose(x, y, yaw))
    target.drive(gv, gsteer, Pose(gx, gy, gyaw))
    for o in dyn:
        o.place()
    return False


def clearance(world: World, x: float, y: float, yaw: float, gx: float, gy: float, gyaw: float) -> tuple:
    """Gaps from the tracker to the scenery (nearest static), the target and each dynamic obstacle,
    with the engine's bodies placed at these poses; and the poses, for the bounds."""
    c, reach = world.client, REACH
    world.tracker.place(x, y, yaw)
    world.target.place(gx, gy, gyaw)
    for o in world.dynamic:
        o.place()

    def gap(body: int) -> float:
        pts = p.getClosestPoints(world.tracker.body, body, reach, physicsClientId=c)
        return min((q[8] for q in pts), default=reach)

    static = min((gap(b) for b in world.static_bodies), default=reach)
    dynamic = [(gap(o.body), *o.pose()) for o in world.dynamic]
    return (static, gap(world.target.body), dynamic), (x, y, yaw, gx, gy, gyaw)


def dynamic_apart(world: World, dynamic: list, dist: list[float], tx: float, ty: float, turn: float) -> bool:
    """Whether each dynamic obstacle, at ``dist`` along its path, stays ``NEAR`` or more from a tracker
    moved by (tx, ty) and a turn worth ``turn`` metres since the clearances ``dynamic`` were measured."""
    for o, d, (gap, ox, oy, oh) in zip(world.dynamic, dist, dynamic, strict=True):
        px, py = o.route.point_at(d)
        turn_o = 2.0 * o.radius * abs(math.sin(0.5 * (o.route.heading_at(d) - oh)))
        if gap - math.hypot(tx - (px - ox), ty - (py - oy)) - turn - turn_o < NEAR:
            return False
    return True
