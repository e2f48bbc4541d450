"""Measure the two ways to move the robot: wheel-driven pybullet dynamics vs the kinematic base with collision queries.

``python -m daslam.sim.dynamics_probe`` prints the step cost (per 0.1 s control period) and the pose error after
driving the paper's actions for 20 s against the exact unicycle motion. docs/sim.md records the result.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np
import pybullet

from daslam.shared.config import SimConfig

from .kinematics import integrate
from .world import World

ACTIONS = [(0.5, 0.0), (0.05, 0.3), (0.05, -0.3)]


def _wheeled_robot(client: int, cfg: SimConfig) -> tuple[int, list[int]]:
    r, track = cfg.robot.wheel_radius_m, cfg.robot.track_width_m
    base = pybullet.createCollisionShape(pybullet.GEOM_CYLINDER, radius=0.07, height=0.08,
                                        collisionFramePosition=[0, 0, 0.05], physicsClientId=client)
    wheel = pybullet.createCollisionShape(pybullet.GEOM_CYLINDER, radius=r, height=0.018, physicsClientId=client)
    caster = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=0.01, physicsClientId=client)
    q_wheel = pybullet.getQuaternionFromEuler([math.pi / 2, 0, 0])
    body = pybullet.createMultiBody(
        baseMass=0.8, baseCollisionShapeIndex=base, basePosition=[0, 0, r],
        linkMasses=[0.1, 0.1, 0.05], linkCollisionShapeIndices=[wheel, wheel, caster],
        linkVisualShapeIndices=[-1, -1, -1],
        linkPositions=[[0, track / 2, 0], [0, -track / 2, 0], [-0.06, 0, -(r - 0.01)]],
        linkOrientations=[q_wheel, q_wheel, [0, 0, 0, 1]], linkInertialFramePositions=[[0, 0, 0]] * 3,
        linkInertialFrameOrientations=[[0, 0, 0, 1]] * 3, linkParentIndices=[0, 0, 0],
        linkJointTypes=[pybullet.JOINT_REVOLUTE, pybullet.JOINT_REVOLUTE, pybullet.JOINT_FIXED],
        linkJointAxis=[[0, 0, 1], [0, 0, 1], [0, 0, 1]], physicsClientId=client)
    pybullet.changeDynamics(body, 2, lateralFriction=0.0, physicsClientId=client)
    return body, [0, 1]


def probe_dynamic(cfg: SimConfig, seconds: float = 20.0, hz: int = 240) -> dict:
    client = pybullet.connect(pybullet.DIRECT)
    pybullet.setGravity(0, 0, -9.81, physicsClientId=client)
    pybullet.setTimeStep(1.0 / hz, physicsClientId=client)
    plane = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=client)
    pybullet.createMultiBody(0, plane, physicsClientId=client)
    body, wheels = _wheeled_robot(client, cfg)
    for _ in range(hz // 2):  # settle on the ground
        pybullet.stepSimulation(physicsClientId=client)
    pos, orn = pybullet.getBasePositionAndOrientation(body, physicsClientId=client)
    ideal = (pos[0], pos[1], pybullet.getEulerFromQuaternion(orn)[2])
    r, track = cfg.robot.wheel_radius_m, cfg.robot.track_width_m
    costs, rng = [], np.random.default_rng(0)
    for _ in range(int(seconds / cfg.control_period_s)):
        v, w = ACTIONS[rng.integers(len(ACTIONS))]
        left, right = (v - w * track / 2) / r, (v + w * track / 2) / r
        t0 = time.perf_counter()
        # wheel joints spin about their local z; +y wheel is the left one
        pybullet.setJointMotorControlArray(body, wheels, pybullet.VELOCITY_CONTROL, targetVelocities=[-left, -right],
                                           forces=[5.0, 5.0], physicsClientId=client)
        for _ in range(int(round(cfg.control_period_s * hz))):
            pybullet.stepSimulation(physicsClientId=client)
        costs.append(time.perf_counter() - t0)
        ideal = integrate(ideal, v, w, cfg.control_period_s)
    pos, orn = pybullet.getBasePositionAndOrientation(body, physicsClientId=client)
    pybullet.disconnect(client)
    err = math.hypot(pos[0] - ideal[0], pos[1] - ideal[1])
    return {"final": (pos[0], pos[1], pybullet.getEulerFromQuaternion(orn)[2]), "ideal": ideal, "step_ms_median": 1e3 * statistics.median(costs), "pose_error_m_after": err, "seconds": seconds}


def probe_kinematic(cfg: SimConfig, seconds: float = 20.0) -> dict:
    world = World(cfg)
    solid = np.zeros((400, 400), bool)
    solid[[0, -1], :] = True
    solid[:, [0, -1]] = True
    world.load(solid, 0.05, (-10.0, -10.0))
    rng = np.random.default_rng(0)
    world.reset((0.0, 0.0, 0.0), rng)
    ideal, costs = (0.0, 0.0, 0.0), []
    for _ in range(int(seconds / cfg.control_period_s)):
        v, w = ACTIONS[rng.integers(len(ACTIONS))]
        t0 = time.perf_counter()
        world.step(v, w, rng)
        costs.append(time.perf_counter() - t0)
        ideal = integrate(ideal, v, w, cfg.control_period_s)
    err = math.hypot(world.pose[0] - ideal[0], world.pose[1] - ideal[1])
    world.close()
    return {"step_ms_median": 1e3 * statistics.median(costs), "pose_error_m_after": err, "seconds": seconds}


if __name__ == "__main__":
    cfg = SimConfig()
    for name, fn in (("wheel-driven dynamics (240 Hz)", probe_dynamic), ("kinematic + collision queries", probe_kinematic)):
        r = fn(cfg)
        print(f"{name:34s} step {r['step_ms_median']:.3f} ms (median)   "
              f"pose error vs exact unicycle after {r['seconds']:.0f} s: {r['pose_error_m_after']:.3f} m")
