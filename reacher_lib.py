"""reacher_lib: the 20-arm Reacher in PyBullet, and DDPG to solve it.

One module that reads top to bottom in the order the notebooks teach it:

1. the environment: twenty two-jointed PyBullet arms reaching for circling goals;
2. benchmarks and the command line.

The task reproduces the Unity ML-Agents "Reacher" (20 agents) of the classic deep-RL course: the
same observation layout (33 floats per arm), the same actions (4 torques per arm in [-1, 1]) and the
same score scale (0.01 per physics step with the hand in the goal, about 40 per episode at most).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import math
import os
import sys
import time
from typing import Callable, Iterator

import numpy as np


@contextlib.contextmanager
def _quiet_c_output() -> Iterator[None]:
    """Send what C code prints to file descriptors 1 and 2 to /dev/null while the block runs.

    PyBullet prints a build banner on import and `argv[0]=` lines on connect straight from C, past
    Python's `sys.stdout`; in a notebook they would land in the cell output and break strict nbval.
    """
    libc = ctypes.CDLL(None)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        libc.fflush(None)  # C's stdout is block-buffered in a pipe: flush it while it is /dev/null
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


with _quiet_c_output():
    import pybullet as pb


# ---------------------------------------------------------------------------
# 1. The environment: twenty PyBullet arms
# ---------------------------------------------------------------------------

#: Where each quantity sits in an arm's 33-float observation, in the original's order.
#: Positions are relative to the arm's shoulder, velocities are in world axes.
OBSERVATION_LAYOUT: dict[str, slice] = {
    "upper_position": slice(0, 3),  # centre of the upper segment
    "upper_quaternion": slice(3, 7),  # world rotation, x y z w
    "upper_angular_velocity": slice(7, 10),  # rad/s
    "upper_velocity": slice(10, 13),  # linear velocity of its centre, units/s
    "forearm_position": slice(13, 16),
    "forearm_quaternion": slice(16, 20),
    "forearm_angular_velocity": slice(20, 23),
    "forearm_velocity": slice(23, 26),
    "goal_position": slice(26, 29),
    "hand_position": slice(29, 32),  # live; the original's was a constant
    "goal_speed": slice(32, 33),  # degrees per physics step, signed
}

#: Meaning of the four action entries of an arm, each in [-1, 1] and scaled by `MAX_TORQUE`.
ACTION_LAYOUT = ("shoulder axis 1 (x)", "shoulder axis 2 (y)", "elbow axis 1 (x)", "elbow axis 2 (y)")

UPPER_LENGTH = 7.0  # shoulder to elbow; the capsule spans 6 of it (0.5 of joint gap at each end)
FOREARM_LENGTH = 6.0  # elbow to the hand's centre
SEGMENT_RADIUS = 0.5
SEGMENT_MASS = 1.0
HAND_RADIUS = 0.5
GOAL_ORBIT_RADIUS = 8.0
GOAL_HEIGHT = -1.0  # the goal circles 1 unit below the shoulder
MAX_TORQUE = 150.0  # N*units per unit of action, as in the original
MAX_JOINT_SPEED = 7.0  # rad/s, Unity's default cap on a body's angular velocity
PHYSICS_DT = 0.02  # seconds per physics step
PHYSICS_STEPS_PER_STEP = 4  # the action is held for this many physics steps
MAX_STEPS = 1000  # decision steps per episode, then every arm is truncated
REWARD_PER_PHYSICS_STEP = 0.01  # paid for every physics step the hand is inside the goal
ARM_SPACING = 30.0  # shoulders sit on a grid this far apart: reaches are 13, never touching
# Each two-axis joint is two hinges joined by a light gimbal ring. The ring's inertia keeps the
# gimbal-lock pose (segment along the first hinge axis) from spinning the segment about its own
# axis at huge rates; it adds under 2 % to the inertia the arm's ordinary swings see.
_RING_MASS = 0.05
_RING_INERTIA = 1.0


class ReacherEnv:
    """Twenty (or `num_arms`) two-jointed arms that must keep their hands inside circling goals.

    Each arm hangs from a fixed shoulder: an upper segment and a forearm, capsules of radius 0.5
    and mass 1, with a hand sphere at the forearm's tip, 13 units below the shoulder at rest.
    Shoulder and elbow each turn about the two axes perpendicular to the hanging arm (no twist),
    driven by torques `action * MAX_TORQUE`. A goal sphere circles each shoulder on a horizontal
    circle of radius 8, 1 unit below it, at a speed drawn per arm at reset.

    Shapes (n = num_arms):
        reset()  -> obs (n, 33) float32, info dict
        step(actions (n, 4)) -> obs (n, 33), reward (n,), terminated (n,), truncated (n,), info

    One `step` holds the action for 4 physics steps of 0.02 s; each physics step with the hand's
    centre within `goal_radius` of the goal's centre pays 0.01, so a step pays 0 to 0.04 and an
    episode of 1000 steps at most 40. After 1000 steps every arm is truncated (a time limit, not a
    terminal state: `terminated` is always False).
    """

    observation_size = 33
    action_size = 4
    max_steps = MAX_STEPS

    def __init__(
        self,
        num_arms: int = 20,
        *,
        seed: int | None = None,
        goal_radius: float = 3.5,
        goal_speed: float = 1.0,
        render_mode: str | None = None,
    ) -> None:
        if not isinstance(num_arms, (int, np.integer)) or num_arms < 1:
            raise ValueError(f"num_arms must be a positive integer, got {num_arms!r}")
        if not goal_radius > 0:
            raise ValueError(f"goal_radius must be > 0, got {goal_radius!r}")
        if not goal_speed >= 0:
            raise ValueError(f"goal_speed must be >= 0 (degrees per physics step), got {goal_speed!r}")
        if render_mode not in (None, "rgb_array", "human"):
            raise ValueError(f"render_mode must be None, 'rgb_array' or 'human', got {render_mode!r}")
        self.num_arms = int(num_arms)
        self.goal_radius = float(goal_radius)
        self.goal_speed = float(goal_speed)
        self.render_mode = render_mode
        self._rng = np.random.default_rng(seed)
        with _quiet_c_output():
            self._client = pb.connect(pb.GUI if render_mode == "human" else pb.DIRECT)
        self._build_scene()
        self._steps: int | None = None  # None until reset

    # -- building the scene --------------------------------------------------------------------

    def _build_scene(self) -> None:
        """All arms as branches of one fixed multibody, so each state read is one PyBullet call."""
        c = self._client
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(PHYSICS_DT, physicsClientId=c)
        n = self.num_arms
        cols = math.ceil(math.sqrt(n))
        grid = np.array([(i % cols, i // cols) for i in range(n)], dtype=np.float64) * ARM_SPACING
        self._shoulders = np.column_stack([grid, np.zeros(n)])  # (n, 3) world positions

        def capsule(centre_z: float) -> tuple[int, int]:
            height = 6.0 - 2 * SEGMENT_RADIUS
            col = pb.createCollisionShape(pb.GEOM_CAPSULE, radius=SEGMENT_RADIUS, height=height,
                                          collisionFramePosition=[0, 0, centre_z], physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_CAPSULE, radius=SEGMENT_RADIUS, length=height,
                                       visualFramePosition=[0, 0, centre_z],
                                       rgbaColor=[0.85, 0.85, 0.9, 1], physicsClientId=c)
            return col, vis

        upper_col, upper_vis = capsule(-UPPER_LENGTH / 2)
        fore_col, _ = capsule(-FOREARM_LENGTH / 2)
        fore_vis = pb.createVisualShapeArray(
            shapeTypes=[pb.GEOM_CAPSULE, pb.GEOM_SPHERE], radii=[SEGMENT_RADIUS, HAND_RADIUS + 0.15],
            lengths=[6.0 - 2 * SEGMENT_RADIUS, 0],
            visualFramePositions=[[0, 0, -FOREARM_LENGTH / 2], [0, 0, -FOREARM_LENGTH]],
            rgbaColors=[[0.85, 0.85, 0.9, 1], [0.2, 0.3, 0.9, 1]], physicsClientId=c)
        ring_vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.6, rgbaColor=[0.3, 0.3, 0.3, 1],
                                        physicsClientId=c)
        links: dict[str, list] = {k: [] for k in ("mass", "col", "vis", "pos", "inertial", "parent", "axis")}
        for arm in range(n):
            first = 4 * arm  # link indices of this arm: ring, upper, ring, forearm
            for mass, col, vis, pos, inertial, parent, axis in (
                (_RING_MASS, -1, ring_vis, self._shoulders[arm], 0.0, 0, [1, 0, 0]),
                (SEGMENT_MASS, upper_col, upper_vis, [0, 0, 0], -UPPER_LENGTH / 2, first + 1, [0, 1, 0]),
                (_RING_MASS, -1, ring_vis, [0, 0, -UPPER_LENGTH], 0.0, first + 2, [1, 0, 0]),
                (SEGMENT_MASS, fore_col, fore_vis, [0, 0, 0], -FOREARM_LENGTH / 2, first + 3, [0, 1, 0]),
            ):
                for key, value in zip(links, (mass, col, vis, list(pos), [0, 0, inertial], parent, axis)):
                    links[key].append(value)
        self._body = pb.createMultiBody(
            baseMass=0, basePosition=[0, 0, 0],
            linkMasses=links["mass"], linkCollisionShapeIndices=links["col"],
            linkVisualShapeIndices=links["vis"], linkPositions=links["pos"],
            linkOrientations=[[0, 0, 0, 1]] * (4 * n), linkInertialFramePositions=links["inertial"],
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * (4 * n), linkParentIndices=links["parent"],
            linkJointTypes=[pb.JOINT_REVOLUTE] * (4 * n), linkJointAxis=links["axis"], physicsClientId=c)
        self._joints = list(range(4 * n))
        # Arms never touch each other and nothing else is in the scene: no collision detection.
        for link in [-1, *self._joints]:
            pb.setCollisionFilterGroupMask(self._body, link, 0, 0, physicsClientId=c)
            pb.changeDynamics(self._body, link, linearDamping=0.0, angularDamping=0.05,
                              maxJointVelocity=MAX_JOINT_SPEED, physicsClientId=c)
        for ring in self._joints[0::2]:
            pb.changeDynamics(self._body, ring, localInertiaDiagonal=[_RING_INERTIA] * 3, physicsClientId=c)
        # Joints come with a velocity motor that would brake them; switch it off for torque control.
        pb.setJointMotorControlArray(self._body, self._joints, pb.VELOCITY_CONTROL,
                                     forces=[0.0] * (4 * n), physicsClientId=c)
        self._segments = [*self._joints[1::4], *self._joints[3::4]]  # uppers, then forearms
        self._forearms = self._joints[3::4]
        self._goal_bodies: list[int] = []  # made by the first picture: they would slow the physics

    # -- the episode ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        """Hang every arm straight down at rest and draw each goal's start angle and speed.

        `seed` reseeds the environment's own generator (as in Gymnasium); without it the draws go
        on from the generator's current state.
        """
        self._check_open()
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        n = self.num_arms
        zeros = [[0.0]] * (4 * n)
        pb.resetJointStatesMultiDof(self._body, self._joints, zeros, zeros, physicsClientId=self._client)
        start = self._rng.uniform(0.0, 360.0, n)  # degrees
        self._goal_rate = self._rng.uniform(-self.goal_speed, self.goal_speed, n)  # degrees per physics step
        # The goals' whole paths, relative to the shoulders, one row per physics step of the episode.
        ticks = np.arange(self.max_steps * PHYSICS_STEPS_PER_STEP + 1)[:, None]
        angle = np.radians(start + self._goal_rate * ticks)
        self._goal_path = np.stack([GOAL_ORBIT_RADIUS * np.cos(angle), GOAL_ORBIT_RADIUS * np.sin(angle),
                                    np.full_like(angle, GOAL_HEIGHT)], axis=-1)  # (4001, n, 3)
        self._physics_steps = 0
        self._steps = 0
        segments = self._read_segments()
        return self._observe(segments, self._hand_from_forearm(segments[n:])), {}

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Apply `actions` (num_arms, 4) for 4 physics steps; return obs, reward, terminated, truncated, info."""
        self._check_open()
        if self._steps is None:
            raise RuntimeError("call reset() before step()")
        if self._steps >= self.max_steps:
            raise RuntimeError(f"the episode ended after {self.max_steps} steps: call reset() to start another")
        actions = self._check_actions(actions)
        torques = (np.clip(actions, -1.0, 1.0) * MAX_TORQUE).ravel().tolist()
        body, joints, c, substeps = self._body, self._joints, self._client, PHYSICS_STEPS_PER_STEP
        hands = np.empty((substeps, self.num_arms, 3))
        for k in range(substeps):
            # PyBullet clears motor torques after every physics step: apply them each time.
            pb.setJointMotorControlArray(body, joints, pb.TORQUE_CONTROL, forces=torques, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
            if k < substeps - 1:  # the last physics step's hand comes with the full state read below
                hands[k] = self._hand_positions()
        self._physics_steps += substeps
        self._steps += 1
        segments = self._read_segments()
        hands[-1] = self._hand_from_forearm(segments[self.num_arms:])
        goals = self._goal_path[self._physics_steps - substeps + 1:self._physics_steps + 1]
        distance = np.linalg.norm(hands - goals, axis=2)  # (substeps, num_arms)
        reward = REWARD_PER_PHYSICS_STEP * (distance < self.goal_radius).sum(axis=0)
        if self.render_mode == "human":
            self._place_goals()
        terminated = np.zeros(self.num_arms, dtype=bool)  # reaching is never over early
        truncated = np.full(self.num_arms, self._steps >= self.max_steps)
        return self._observe(segments, hands[-1]), reward, terminated, truncated, {"goal_distance": distance[-1]}

    def _check_actions(self, actions) -> np.ndarray:
        expected = (self.num_arms, self.action_size)
        try:
            actions = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"actions must be a numeric array of shape {expected}: {exc}") from None
        if actions.shape != expected:
            raise ValueError(f"actions must have shape {expected} (arms, torques), got {actions.shape}")
        if not np.isfinite(actions).all():
            raise ValueError(f"actions of shape {expected} must be finite, got NaN or inf")
        return actions

    def _check_open(self) -> None:
        if self._client is None:
            raise RuntimeError("this ReacherEnv is closed")

    # -- reading the state ---------------------------------------------------------------------

    def _hand_positions(self) -> np.ndarray:
        """Hand centres relative to the shoulders, (num_arms, 3), from a read of the forearms alone."""
        states = pb.getLinkStates(self._body, self._forearms, computeForwardKinematics=1,
                                  physicsClientId=self._client)
        return self._hand_from_forearm(np.array([s[0] + s[4] for s in states]))

    def _hand_from_forearm(self, forearm: np.ndarray) -> np.ndarray:
        """The hand lies as far beyond the forearm's centre (columns 0-2) as the elbow (columns
        -3:) lies before it."""
        return 2 * forearm[:, 0:3] - forearm[:, -3:] - self._shoulders

    def _read_segments(self) -> np.ndarray:
        """World state of every segment, (2 * num_arms, 16): uppers, then forearms; per row the
        centre, quaternion x y z w, angular velocity, velocity, and joint-side end."""
        # Without computeForwardKinematics PyBullet returns the poses of one physics step ago.
        states = pb.getLinkStates(self._body, self._segments, computeLinkVelocity=1,
                                  computeForwardKinematics=1, physicsClientId=self._client)
        return np.array([s[0] + s[1] + s[7] + s[6] + s[4] for s in states])

    def _observe(self, segments: np.ndarray, hand: np.ndarray) -> np.ndarray:
        """The (num_arms, 33) float32 observation, laid out as OBSERVATION_LAYOUT says."""
        n = self.num_arms
        obs = np.empty((n, self.observation_size), dtype=np.float32)
        obs[:, 0:13] = segments[:n, :13]
        obs[:, 13:26] = segments[n:, :13]
        obs[:, 0:3] -= self._shoulders
        obs[:, 13:16] -= self._shoulders
        obs[:, 26:29] = self._goal_path[self._physics_steps]
        obs[:, 29:32] = hand
        obs[:, 32] = self._goal_rate
        return obs

    def joint_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint angles (rad) and speeds (rad/s), each (num_arms, 4) in action order: the arms' model."""
        self._check_open()
        states = pb.getJointStates(self._body, self._joints, physicsClientId=self._client)
        q = np.array([s[0] for s in states]).reshape(self.num_arms, 4)
        qd = np.array([s[1] for s in states]).reshape(self.num_arms, 4)
        return q, qd

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Joint torques (num_arms, 4) that give accelerations `qdd` at angles `q` and speeds `qd`."""
        self._check_open()
        tau = pb.calculateInverseDynamics(self._body, np.ravel(q).tolist(), np.ravel(qd).tolist(),
                                          np.ravel(qdd).tolist(), physicsClientId=self._client)
        return np.reshape(tau, (self.num_arms, 4))

    # -- pictures and lifetime -----------------------------------------------------------------

    def render(self, width: int = 640, height: int = 480) -> np.ndarray:
        """An RGB image (height, width, 3) uint8 of the arms and goals, from PyBullet's software renderer."""
        self._check_open()
        c = self._client
        self._place_goals()
        centre = (self._shoulders.min(axis=0) + self._shoulders.max(axis=0)) / 2 + [0, 0, -5]
        extent = float(np.ptp(self._shoulders[:, :2], axis=0).max()) + 2 * ARM_SPACING
        view = pb.computeViewMatrixFromYawPitchRoll(centre.tolist(), distance=1.05 * extent, yaw=20,
                                                    pitch=-50, roll=0, upAxisIndex=2, physicsClientId=c)
        proj = pb.computeProjectionMatrixFOV(fov=45, aspect=width / height, nearVal=1.0,
                                             farVal=4 * extent, physicsClientId=c)
        with _quiet_c_output():
            _, _, rgba, _, _ = pb.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER,
                                                 physicsClientId=c)
        return np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3].copy()

    def _place_goals(self) -> None:
        """Move the goal spheres (visual only, made on first use) to where the goals are now."""
        c = self._client
        if not self._goal_bodies:
            goal_vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=self.goal_radius - HAND_RADIUS,
                                            rgbaColor=[0.1, 0.8, 0.2, 0.6], physicsClientId=c)
            self._goal_bodies = [pb.createMultiBody(baseMass=0, baseVisualShapeIndex=goal_vis,
                                                    basePosition=shoulder.tolist(), physicsClientId=c)
                                 for shoulder in self._shoulders]
            # a floor under the hanging hands, so the picture has depth
            low, high = self._shoulders.min(axis=0), self._shoulders.max(axis=0)
            half = (high - low) / 2 + ARM_SPACING / 2
            floor = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[half[0], half[1], 0.1],
                                         rgbaColor=[0.75, 0.72, 0.68, 1], physicsClientId=c)
            pb.createMultiBody(baseMass=0, baseVisualShapeIndex=floor, physicsClientId=c,
                               basePosition=[*((low + high) / 2)[:2], -UPPER_LENGTH - FOREARM_LENGTH - 3])
        if self._steps is not None:
            goals = self._shoulders + self._goal_path[self._physics_steps]
            for body, goal in zip(self._goal_bodies, goals):
                pb.resetBasePositionAndOrientation(body, goal.tolist(), [0, 0, 0, 1], physicsClientId=c)

    def close(self) -> None:
        """Disconnect from PyBullet. Closing twice is harmless."""
        if self._client is not None:
            pb.disconnect(physicsClientId=self._client)
            self._client = None

    def __enter__(self) -> "ReacherEnv":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_client", None) is not None and pb.isConnected(self._client):
            pb.disconnect(physicsClientId=self._client)



def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles folded into [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _hinge_angles(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (a, b) of two hinges, about x then the turned y, that point -z along `direction` (..., 3).

    Rx(a) Ry(b) (0, 0, -1) = (-sin b, sin a cos b, -cos a cos b); b is taken in [-pi/2, pi/2].
    """
    b = np.arcsin(np.clip(-direction[..., 0], -1.0, 1.0))
    a = np.arctan2(direction[..., 1], -direction[..., 2])
    return a, b


def _rotate_into_upper_frame(v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(Rx(a) Ry(b))^T v for vectors v (..., 3): a world direction seen from the upper segment."""
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    x, y, z = v[..., 0], v[..., 1] * ca + v[..., 2] * sa, -v[..., 1] * sa + v[..., 2] * ca  # Rx(a)^T
    return np.stack([x * cb - z * sb, y, x * sb + z * cb], axis=-1)  # then Ry(b)^T


def _hinge_pair(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rx(a) Ry(b) v for vectors v (..., 3)."""
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    x, y, z = v[..., 0] * cb + v[..., 2] * sb, v[..., 1], -v[..., 0] * sb + v[..., 2] * cb  # Ry(b)
    return np.stack([x, y * ca - z * sa, y * sa + z * ca], axis=-1)  # then Rx(a)


def arm_forward_kinematics(q: np.ndarray) -> np.ndarray:
    """Hand positions (n, 3) relative to the shoulders for joint angles q (n, 4) in action order."""
    q = np.asarray(q, dtype=np.float64)
    down = np.zeros(q.shape[:-1] + (3,))
    down[..., 2] = -1.0
    forearm = _hinge_pair(q[..., 2], q[..., 3], FOREARM_LENGTH * down)  # in the upper segment's frame
    return _hinge_pair(q[..., 0], q[..., 1], UPPER_LENGTH * down + forearm)


def arm_inverse_kinematics(target: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Joint angles (n, 4) that put each hand at `target` (n, 3), relative to its shoulder.

    Four joints for three coordinates leave one free choice: how far the elbow swivels about the
    shoulder-hand line. Among 24 swivels we take the one farthest from gimbal lock (a segment lying
    along its joint's first hinge axis), with a small preference for staying near `reference`.
    """
    target = np.asarray(target, dtype=np.float64)
    reach = np.linalg.norm(target, axis=1, keepdims=True)
    lo, hi = UPPER_LENGTH - FOREARM_LENGTH + 1e-3, UPPER_LENGTH + FOREARM_LENGTH - 1e-3
    along = target / np.maximum(reach, 1e-9)
    reach = np.clip(reach, lo, hi)
    # The elbow lies on a circle about the shoulder-hand line.
    centre_dist = (UPPER_LENGTH**2 - FOREARM_LENGTH**2 + reach**2) / (2 * reach)
    radius = np.sqrt(np.maximum(UPPER_LENGTH**2 - centre_dist**2, 0.0))
    down = np.array([0.0, 0.0, -1.0]) + along[:, 2:3] * along  # -z minus its part along the line
    down = np.where(np.linalg.norm(down, axis=1, keepdims=True) < 1e-6, [1.0, 0.0, 0.0], down)
    down /= np.linalg.norm(down, axis=1, keepdims=True)
    side = np.cross(along, down)
    swivel = np.linspace(-np.pi, np.pi, 24, endpoint=False)[:, None, None]  # (24, 1, 1)
    elbow = centre_dist * along + radius * (np.cos(swivel) * down + np.sin(swivel) * side)  # (24, n, 3)
    hand = along * reach
    q1, q2 = _hinge_angles(elbow / UPPER_LENGTH)
    q3, q4 = _hinge_angles(_rotate_into_upper_frame((hand - elbow) / FOREARM_LENGTH, q1, q2))
    q = np.stack([q1, q2, q3, q4], axis=-1)  # (24, n, 4)
    score = np.minimum(np.cos(q2), np.cos(q4))
    if reference is not None:
        score = score - 0.2 * np.abs(_wrap(q - reference)).sum(axis=-1)
    best = score.argmax(axis=0)
    return q[best, np.arange(len(target))]


def scripted_policy(env: ReacherEnv, stiffness: float = 40.0) -> Callable[[np.ndarray], np.ndarray]:
    """A hand-written controller for `env`: inverse kinematics, then computed-torque PD control.

    It reads the goal from the observation and the joints from the env's model, finds the joint
    angles that put each hand on its goal now and a moment later (so it knows how fast to move),
    and asks the arms' inverse dynamics for the torques that track them, gravity included. It
    shows that the task can be solved and that a solved score is near 40; it is not learned.
    """
    damping = 2.0 * math.sqrt(stiffness)  # critically damped
    lead = PHYSICS_STEPS_PER_STEP * PHYSICS_DT  # seconds

    def act(obs: np.ndarray) -> np.ndarray:
        q, qd = env.joint_states()
        goal = obs[:, OBSERVATION_LAYOUT["goal_position"]].astype(np.float64)
        turn = np.radians(obs[:, OBSERVATION_LAYOUT["goal_speed"]][:, 0].astype(np.float64)) * lead / PHYSICS_DT
        cos, sin = np.cos(turn), np.sin(turn)
        goal_next = np.column_stack([cos * goal[:, 0] - sin * goal[:, 1], sin * goal[:, 0] + cos * goal[:, 1],
                                     goal[:, 2]])
        q_goal = arm_inverse_kinematics(goal, reference=q)
        q_next = arm_inverse_kinematics(goal_next, reference=q_goal)
        qd_goal = _wrap(q_next - q_goal) / lead
        qdd = stiffness * _wrap(q_goal - q) + damping * (qd_goal - qd)
        return np.clip(env.inverse_dynamics(q, qd, qdd) / MAX_TORQUE, -1.0, 1.0)

    return act


def random_policy(env: ReacherEnv, seed: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """Uniform random actions in [-1, 1] for every arm, from a generator of its own."""
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, (env.num_arms, env.action_size))


def evaluate(env: ReacherEnv, policy: Callable[[np.ndarray], np.ndarray], episodes: int = 1,
             seed: int | None = None) -> np.ndarray:
    """Run `policy` (obs -> actions) for whole episodes; return the arm scores, (episodes, num_arms).

    An arm's score is the undiscounted sum of its rewards over the episode; the episode's score
    is their mean over arms. `seed` seeds the first reset, later episodes follow from it.
    """
    if not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    scores = np.zeros((episodes, env.num_arms))
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        for _ in range(env.max_steps):
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            scores[episode] += reward
            if (terminated | truncated).all():
                break
    return scores


def benchmark_environment(num_arms: int = 20, steps: int = 1000, repeats: int = 5) -> dict:
    """Time `steps` environment steps, and bare PyBullet stepping of the same bodies, in one run.

    Both are the best of `repeats` runs (the least disturbed by other work on the machine). The
    bare run is what any torque-driven PyBullet simulation of these bodies must do: set the same
    torques and call `stepSimulation`, 4 times per environment step, with no state reads.
    """
    with ReacherEnv(num_arms, seed=0) as env:
        actions = random_policy(env, seed=0)(None) * 0.5

        def run_env() -> None:
            env.reset()
            for _ in range(steps):
                env.step(actions)

        torques = (actions * MAX_TORQUE).ravel().tolist()

        def run_bare() -> None:
            env.reset()
            for _ in range(steps * PHYSICS_STEPS_PER_STEP):
                pb.setJointMotorControlArray(env._body, env._joints, pb.TORQUE_CONTROL, forces=torques,
                                             physicsClientId=env._client)
                pb.stepSimulation(physicsClientId=env._client)

        env_seconds = _best_time(run_env, repeats)
        bare_seconds = _best_time(run_bare, repeats)
    return {
        "num_arms": num_arms,
        "steps": steps,
        "env_steps_per_second": steps / env_seconds,
        "arm_steps_per_second": steps * num_arms / env_seconds,
        "episode_seconds": env_seconds * MAX_STEPS / steps,
        "bare_physics_steps_per_second": steps * PHYSICS_STEPS_PER_STEP / bare_seconds,
        "env_over_bare": env_seconds / bare_seconds,
    }


def _best_time(fn: Callable[[], None], repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


# ---------------------------------------------------------------------------
# 9. The command line
# ---------------------------------------------------------------------------


def _cmd_baselines(args: argparse.Namespace) -> None:
    with ReacherEnv(args.arms, seed=args.seed) as env:
        rows = {
            "random": evaluate(env, random_policy(env, seed=args.seed), args.episodes, seed=args.seed),
            "scripted": evaluate(env, scripted_policy(env), args.episodes, seed=args.seed),
        }
    summary = {name: {"mean_score": float(s.mean()), "min_arm": float(s.min()), "max_arm": float(s.max())}
               for name, s in rows.items()}
    if args.json:
        print(json.dumps(summary))
        return
    print(f"{args.episodes} episode(s), {args.arms} arms, seed {args.seed}")
    for name, row in summary.items():
        print(f"  {name:9s} mean score {row['mean_score']:6.2f}  (arms from {row['min_arm']:.2f} to {row['max_arm']:.2f})")


def _cmd_bench(args: argparse.Namespace) -> None:
    result = benchmark_environment(args.arms, args.steps, args.repeats)
    if args.json:
        print(json.dumps(result))
        return
    print(f"environment, {result['num_arms']} arms, best of {args.repeats} runs of {result['steps']} steps:")
    print(f"  {result['env_steps_per_second']:8.0f} steps/s   {result['arm_steps_per_second']:8.0f} arm-steps/s"
          f"   {result['episode_seconds']:.2f} s per 1000-step episode")
    print(f"  bare PyBullet: {result['bare_physics_steps_per_second']:8.0f} physics steps/s;"
          f" the environment takes {result['env_over_bare']:.2f}x the bare physics time")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reacher_lib.py", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    baselines = commands.add_parser("baselines", help="score the random and the scripted policy")
    baselines.add_argument("--episodes", type=_positive_int, default=1)
    baselines.add_argument("--arms", type=_positive_int, default=20)
    baselines.add_argument("--seed", type=int, default=0)
    baselines.add_argument("--json", action="store_true", help="print one JSON object")
    baselines.set_defaults(run=_cmd_baselines)
    bench = commands.add_parser("bench", help="measure the environment's speed against bare PyBullet")
    bench.add_argument("--arms", type=_positive_int, default=20)
    bench.add_argument("--steps", type=_positive_int, default=1000)
    bench.add_argument("--repeats", type=_positive_int, default=5)
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.set_defaults(run=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.run(args)


if __name__ == "__main__":
    main()
