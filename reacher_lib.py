"""reacher_lib: the 20-arm Reacher in PyBullet, and DDPG to solve it.

One module that reads top to bottom in the order the notebooks teach it:

1. the environment: twenty two-jointed PyBullet arms reaching for circling goals, the baselines
   and the episode loop (`rollout`);
2. the replay buffer;
3. exploration noise;
4. the actor and the critic;
5. target networks and soft updates;
6. the DDPG agent;
7. training and the solve criterion;
8. checking your answers: the checkers each exercise ends with;
9. evaluation, plots and pictures;
10. using it from other code: the course's `UnityEnvironment`, and Gymnasium;
11. where the time goes: the benchmarks;
12. exercises for learners: the notebooks with their solutions taken out;
13. the command line (`python reacher_lib.py --help`).

Each section depends only on those above it.

The task reproduces the Unity ML-Agents "Reacher" (20 agents) of the classic deep-RL course: the
same observation layout (33 floats per arm), the same actions (4 torques per arm in [-1, 1]) and the
same score scale (0.01 per physics step with the hand in the goal, about 40 per episode at most).
"""

from __future__ import annotations

import argparse
import ast
import collections
import contextlib
import copy
import csv
import ctypes
import dataclasses
import dis
import functools
import itertools
import json
import linecache
import math
import operator
import os
import pickle
import platform
import select
import shutil
import shlex
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
import traceback
import warnings
from dataclasses import dataclass
from typing import Callable, Iterator, NamedTuple

import gymnasium
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm
# matplotlib.pyplot is imported in the functions that plot: without it, the command line and the
# physics worker (EnvWorker) start 0.4 s sooner

#: The torch threads a learner takes (`train`, `bench`, and every loop of one's own: importing this
#: module sets torch to it). On two cores, the default update (batch 256, 128 units) made 277 a
#: second on one thread and 323 on two with the cores free, and 185 and 70 beside one busy process
#: per core: a second thread gains a sixth on a quiet machine and loses more than half on a busy
#: one. Matrices this small gain nothing from the many cores of a bigger machine either.
LEARNER_THREADS = 1
torch.set_num_threads(LEARNER_THREADS)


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
    "upper_position": slice(0, 3),  # centre of the upper capsule
    "upper_quaternion": slice(3, 7),  # world rotation, x y z w
    "upper_angular_velocity": slice(7, 10),  # rad/s
    "upper_velocity": slice(10, 13),  # linear velocity of its centre of mass, units/s
    "forearm_position": slice(13, 16),  # centre of the forearm capsule
    "forearm_quaternion": slice(16, 20),
    "forearm_angular_velocity": slice(20, 23),
    "forearm_velocity": slice(23, 26),  # of its centre of mass (the hand's mass pulls it out to 4.45)
    "goal_position": slice(26, 29),
    "hand_position": slice(29, 32),  # live; the original's was a constant
    "goal_speed": slice(32, 33),  # degrees per physics step, signed
}
OBSERVATION_SIZE = OBSERVATION_LAYOUT["goal_speed"].stop  # 33 floats an arm
SEGMENT_FIELDS = ("position", "quaternion", "angular_velocity", "velocity")  # each segment's 13 floats
OBSERVATIONS = ("ours", "original")  # ReacherEnv(observation=...): our axes and live hand, or the original's numbers

#: A typical size of each observation entry, in layout order: positions ~10, speeds ~20, turn
#: rates ~5, quaternions and the goal speed ~1. Divided by it, a network's inputs are of about unit
#: size, which it learns from much faster than from raw speeds of 50.
OBSERVATION_SCALE = np.array([10, 10, 10, 1, 1, 1, 1, 5, 5, 5, 20, 20, 20] * 2 + [10] * 6 + [1], dtype=np.float32)

#: Meaning of the four action entries of an arm, each in [-1, 1] and scaled by `MAX_TORQUE`: as in the
#: original, torques about the world's horizontal axes on the two segments' bodies. The first two
#: reach the shoulder's two axes, the last two the elbow's (see `ReacherEnv.torque_map`).
ACTION_LAYOUT = ("upper segment, world x", "upper segment, world y", "forearm, world x", "forearm, world y")
ACTION_SIZE = len(ACTION_LAYOUT)
JOINTS_PER_ARM = 4  # the shoulder's hinges about x and then the turned y, then the elbow's

# The arm as the original's colliders build it (ML-Agents 0.4.0, distances below the shoulder).
UPPER_LENGTH = 7.0  # shoulder to elbow; the upper capsule spans 1 to 7 (centre 4)
UPPER_CENTRE = 4.0
FOREARM_LENGTH = 6.0  # elbow to the hand's centre; the forearm capsule spans 7 to 13 (centre 10)
FOREARM_CENTRE = 3.0  # from the elbow
CAPSULE_LENGTH = 6.0  # each segment's capsule end to end: 1 to 7 and 7 to 13
SEGMENT_RADIUS = 0.5
SEGMENT_MASS = 1.0
HAND_RADIUS = 1.0  # the hand's sphere collider, radius 0.5 scaled by 2
GOAL_RADIUS = 3.5  # hand and goal touch with centres closer than this: the hand's 1.0 + the goal's 2.5
GOAL_SPEED = 1.0  # the largest goal speed, degrees per physics step
GOAL_ORBIT_RADIUS = 8.0
GOAL_HEIGHT = -1.0  # the goal circles 1 unit below the shoulder
MAX_TORQUE = 150.0  # N*units per unit of action, as in the original
MAX_ANGULAR_SPEED = 7.0  # rad/s: Unity's default cap on each body's world angular speed
ANGULAR_DRAG = 0.05  # Unity's angular drag: each physics step scales a body's angular velocity by 1 - 0.05 * dt
PHYSICS_DT = 0.02  # seconds per physics step
GRAVITY = 9.81  # units/s^2, downwards (Unity's default)
PHYSICS_STEPS_PER_STEP = 4  # the action is held for this many physics steps
STEPS_PER_SECOND = 1 / (PHYSICS_STEPS_PER_STEP * PHYSICS_DT)  # 12.5 decisions a second of the arms' time
MAX_STEPS = 1000  # decision steps per episode, then every arm is truncated
EVALUATION_SEED = 1000  # `evaluate`, `render` and `overestimation` start here: seeds 0 to 999 are for training runs
NUM_ARMS = 20  # the course's version of the task; the original also shipped one arm
REWARD_PER_PHYSICS_STEP = 0.01  # paid for every physics step the hand is inside the goal
SOLVE_THRESHOLD = 30.0  # solved: the mean episode score over SOLVE_WINDOW consecutive episodes reaches this
SOLVE_WINDOW = 100
MAX_EPISODES = 300  # training's default budget (the default agent solves at 100 to 102 on seeds 0-4)
RENDER_MODES = (None, "rgb_array", "human")  # "human" opens PyBullet's window
ARMS_PER_BODY = 25  # arms per PyBullet multibody: its joint-array calls take fewer than 128 joints
ARM_SPACING = 30.0  # shoulders sit on a grid this far apart: reaches are 13, never touching
#: Version of the arm's dynamics (PhysX's step of the original's arm). Checkpoints record it, and
#: one made on another version is refused: its agent learned another arm.
DYNAMICS_VERSION = 2
# Each two-axis joint is two hinges joined by a gimbal ring, which the original does not have: as
# light as PyBullet's solver allows, so that it changes nothing measurable.
_RING_MASS = 1e-3
_RING_INERTIA = 1e-3


def _capsule(radius: float, length: float) -> tuple[float, float, float]:
    """Volume, and inertias about the centre (across, along the axis) at unit density, of a capsule
    `length` long end to end: a cylinder and two half-spheres (whose centres of mass sit 3r/8 from
    their flat faces, with 83/320 m r^2 about them across)."""
    cylinder, half = math.pi * radius**2 * (length - 2 * radius), 2 / 3 * math.pi * radius**3
    offset = (length - 2 * radius) / 2 + 3 * radius / 8
    across = cylinder * (radius**2 / 4 + (length - 2 * radius) ** 2 / 12) + 2 * half * (83 / 320 * radius**2 + offset**2)
    along = cylinder * radius**2 / 2 + 2 * half * 2 / 5 * radius**2
    return cylinder + 2 * half, across, along


def _segment_mass_properties(with_hand: bool) -> tuple[float, np.ndarray]:
    """A segment's centre of mass (distance from its joint) and its inertia diagonal about it.

    Unity gives a rigidbody the centre of mass and inertia of all its colliders at one uniform
    density, scaled to the body's mass. The upper segment is one capsule (radius 0.5, 6 long);
    the forearm is such a capsule from the elbow to the hand's centre plus the hand's sphere of
    radius 1, which holds 48 % of the volume: its centre of mass sits 4.45 from the elbow, with
    3.86 about it across the arm (23.7 about the elbow), against 3.0 and 2.75 for the capsule alone.
    """
    volume, across, along = _capsule(SEGMENT_RADIUS, CAPSULE_LENGTH)
    centre = FOREARM_CENTRE if with_hand else UPPER_CENTRE
    parts = [(volume, centre, across, along)]
    if with_hand:
        sphere = 4 / 3 * math.pi * HAND_RADIUS**3
        parts.append((sphere, FOREARM_LENGTH, 2 / 5 * sphere * HAND_RADIUS**2, 2 / 5 * sphere * HAND_RADIUS**2))
    total = sum(v for v, *_ in parts)
    com = sum(v * at for v, at, *_ in parts) / total
    across = sum(a + v * (at - com) ** 2 for v, at, a, _ in parts) / total  # parallel axes
    along = sum(a for *_, a in parts) / total
    return com, SEGMENT_MASS * np.array([across, across, along])


UPPER_COM, UPPER_INERTIA = _segment_mass_properties(with_hand=False)  # 4.0, (2.75, 2.75, 0.12)
FOREARM_COM, FOREARM_INERTIA = _segment_mass_properties(with_hand=True)  # 4.45, (3.86, 3.86, 0.26)

#: The largest size each observation entry can take, in layout order, from the arm's geometry
#: and the speed cap: segment centres 4 and 10 from the shoulder, the hand 13. The cap bounds each
#: body's turn before the joints answer, not after (PhysX's order): after a step a segment can
#: turn faster than 7 rad/s (11.5 at most in stress runs of full random and bang-bang torques),
#: so turns are bounded by twice the cap, and the centres of mass move at up to that times their
#: reach (4, and 7 + 4.45). The last entry, the goal speed, is bounded by the environment's
#: `goal_speed`. 1 % on top leaves room for rounding (a unit quaternion's entry can come out as
#: 1.0000001). For Gymnasium's spaces.
_TURN_BOUND = 2 * MAX_ANGULAR_SPEED
OBSERVATION_BOUND = 1.01 * np.array(
    [UPPER_CENTRE] * 3 + [1] * 4 + [_TURN_BOUND] * 3 + [_TURN_BOUND * UPPER_COM] * 3
    + [UPPER_LENGTH + FOREARM_CENTRE] * 3 + [1] * 4 + [_TURN_BOUND] * 3
    + [_TURN_BOUND * (UPPER_LENGTH + FOREARM_COM)] * 3
    + [GOAL_ORBIT_RADIUS, GOAL_ORBIT_RADIUS, -GOAL_HEIGHT] + [UPPER_LENGTH + FOREARM_LENGTH] * 3 + [1],
    dtype=np.float32)


def _check_positive_int(value, name: str, minimum: int = 1) -> int:
    """`value` as an int if it is a whole number (not a bool) of at least `minimum`; otherwise a
    ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        expected = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return int(value)


def _check_number(value, name: str, expected: str, ok: Callable[[float], bool] = math.isfinite) -> float:
    """`value` as a float if it is a real number (not a bool) for which `ok` holds; otherwise a
    ValueError saying "`name` must be `expected`". NaN fails every comparison, so it never passes."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not ok(float(value)):
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return float(value)


def _check_seed(seed) -> int | None:
    """`seed` as a plain int (a NumPy integer too), or None."""
    if seed is None:
        return None
    try:
        return operator.index(seed)
    except TypeError:
        raise ValueError(f"seed must be an integer or None, got {seed!r}") from None


def _check_choice(value, name: str, choices: tuple) -> None:
    """A ValueError naming `name` and the allowed `choices` unless `value` is one of them."""
    if not any(value == c and type(value) is type(c) for c in choices):  # True is not 1
        raise ValueError(f"{name} must be {' or '.join(map(repr, choices))}, got {value!r}")


def _check_layer_sizes(value, name: str) -> tuple[int, ...]:
    """`value` as a tuple of ints if it is a non-empty sequence of positive layer sizes."""
    if not isinstance(value, (tuple, list)) or not value \
            or not all(isinstance(h, (int, np.integer)) and not isinstance(h, bool) and h >= 1 for h in value):
        raise ValueError(f"{name} must be a non-empty sequence of positive layer sizes, got {value!r}")
    return tuple(int(h) for h in value)


def _check_goal_radius(value) -> float:
    return _check_number(value, "goal_radius", "> 0", lambda v: 0 < v < math.inf)


def _check_goal_speed(value) -> float:
    return _check_number(value, "goal_speed", ">= 0 (degrees per physics step)", lambda v: 0 <= v < math.inf)


class ReacherEnv:
    """Twenty (or `num_arms`) two-jointed arms that must keep their hands inside circling goals.

    Each arm hangs from a fixed shoulder: an upper segment and a forearm, capsules of radius 0.5
    and mass 1, the forearm carrying the hand's sphere (radius 1) at its tip, 13 units below the
    shoulder at rest. Shoulder and elbow each turn about the two axes perpendicular to the hanging
    arm (no twist), driven by torques `action * MAX_TORQUE` about the world's x and y on each
    segment. Each physics step is PhysX's, as the original's was: every segment first moves as a
    free body, carrying the velocity it had (the push through its inertia, gravity, an angular drag
    of 0.05), its turn is capped at 7 rad/s, and only then do the joints answer, projecting those
    motions onto the ones they allow (`_physx_joint_torques`). A goal sphere circles each
    shoulder on a horizontal circle of radius 8, 1 unit below it, at a speed drawn per arm at reset.

    `observation="original"` returns the original's numbers instead of ours: Unity's axes (y up,
    left-handed), quaternions on its rest value (1, -0, -0, -4.37e-08), the hand entry its constant
    (0, 1, 0), its goal speed's sign; actions are then read in its sense too. `UnityEnvironment`
    uses it, so that code and weights made for the original run unchanged.

    Shapes (n = num_arms):
        reset()  -> obs (n, 33) float32, info dict
        step(actions (n, 4)) -> obs (n, 33), reward (n,), terminated (n,), truncated (n,), info

    One `step` holds the action for 4 physics steps of 0.02 s; each physics step with the hand's
    centre within `goal_radius` of the goal's centre pays 0.01, so a step pays 0 to 0.04 and an
    episode of 1000 steps at most 40. After 1000 steps every arm is truncated (a time limit, not a
    terminal state: `terminated` is always False).
    """

    observation_size = OBSERVATION_SIZE
    action_size = ACTION_SIZE
    observation_scale = OBSERVATION_SCALE

    def __init__(
        self,
        num_arms: int = NUM_ARMS,
        *,
        seed: int | None = None,
        goal_radius: float = GOAL_RADIUS,
        goal_speed: float = GOAL_SPEED,
        render_mode: str | None = None,
        max_steps: int = MAX_STEPS,
        observation: str = "ours",
    ) -> None:
        self.num_arms = _check_positive_int(num_arms, "num_arms")
        _check_choice(observation, "observation", OBSERVATIONS)
        self.observation = observation
        self.goal_radius = _check_goal_radius(goal_radius)
        self.goal_speed = goal_speed  # checked by its setter
        _check_choice(render_mode, "render_mode", RENDER_MODES)
        self.max_steps = _check_positive_int(max_steps, "max_steps")  # 1000 in the original; fewer for quick tests
        self.render_mode = render_mode
        self.step_seconds = 0.0  # time spent in `step` since the environment was made: a hook for timing
        self.np_random = np.random.default_rng(seed)
        with _quiet_c_output():
            self._client = pb.connect(pb.GUI if render_mode == "human" else pb.DIRECT)
        self._build_scene()
        self._q = self._qd = np.zeros((self.num_arms, JOINTS_PER_ARM))  # joint angles and speeds: the state
        self._poses = np.zeros((2, _POSE_SIZE, self.num_arms))  # the last physics step's and now (`_pose_into`)
        self._pose_factors = np.ones((JOINTS_PER_ARM, 3, self.num_arms))
        self._start_pose()
        self._in_goal = np.zeros(self.num_arms, dtype=bool)
        self._steps: int | None = None  # None until reset

    @property
    def goal_speed(self) -> float:
        """The largest goal speed, degrees per physics step; each episode draws each arm's in +-it."""
        return self._goal_speed

    @goal_speed.setter
    def goal_speed(self, value: float) -> None:
        self._goal_speed = _check_goal_speed(value)

    @property
    def np_random(self) -> np.random.Generator:
        """The generator each reset draws the goals' start angles and speeds from (Gymnasium's name)."""
        return self._rng

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        if not isinstance(value, np.random.Generator):
            raise ValueError(f"np_random must be a numpy.random.Generator, got {type(value).__name__}")
        self._rng = value

    def __getstate__(self) -> dict:
        """What a copy in another process needs (pickle, `EnvWorker`): the settings and the generator.
        A copy has its own PyBullet world and starts before its first reset."""
        return {"num_arms": self.num_arms, "goal_radius": self.goal_radius, "goal_speed": self.goal_speed,
                "render_mode": self.render_mode, "max_steps": self.max_steps, "observation": self.observation,
                "np_random": self.np_random}

    def __setstate__(self, state: dict) -> None:
        settings = dict(state)
        generator = settings.pop("np_random")
        self.__init__(**settings)
        self.np_random = generator

    # -- building the scene --------------------------------------------------------------------

    def _build_scene(self) -> None:
        """The arms as branches of fixed multibodies, up to ARMS_PER_BODY a body, so that the
        torques and each state read are one PyBullet call per body (one for the task's 20 arms)."""
        c = self._client
        pb.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        pb.setTimeStep(PHYSICS_DT, physicsClientId=c)
        n = self.num_arms
        cols = math.ceil(math.sqrt(n))
        grid = np.array([(i % cols, i // cols) for i in range(n)], dtype=np.float64) * ARM_SPACING
        self._shoulders = np.column_stack([grid, np.zeros(n)])  # (n, 3) world positions
        groups = [range(start, min(n, start + ARMS_PER_BODY)) for start in range(0, n, ARMS_PER_BODY)]
        self._bodies = [self._build_arms(arms) for arms in groups]
        self._joints = [list(range(JOINTS_PER_ARM * len(arms))) for arms in groups]  # per body
        self._arm_slices = [slice(arms.start, arms.stop) for arms in groups]  # each body's rows of an (n, ...) array
        self._zeros = [0.0] * JOINTS_PER_ARM * n  # no acceleration, for `_velocity_torques`
        self._joint_spans = [slice(JOINTS_PER_ARM * s.start, JOINTS_PER_ARM * s.stop) for s in self._arm_slices]
        self._goal_bodies: list[int] = []  # made by the first picture: they would slow the physics

    def _build_arms(self, arms: range) -> int:
        """One fixed multibody holding `arms` as branches, torque-driven; returns its id.

        Each arm is four links: a ring and the upper segment (the shoulder's hinges about x, then
        the turned y), a ring and the forearm (the elbow's). Every link frame starts turned 180
        degrees about x, as the original's capsules are, so a hanging segment reads the quaternion
        (1, 0, 0, 0); its +z runs down the segment. The second hinge turns about the frame's -y,
        which is the world's +y at rest. No collision shapes (nothing ever touches): the masses and
        inertias are the original's, set explicitly.
        """
        c = self._client
        colour = [0.9, 0.55, 0.15, 1]  # segments orange, the hand blue
        cylinder = CAPSULE_LENGTH - 2 * SEGMENT_RADIUS  # PyBullet's capsule length leaves out the ends
        upper_vis = pb.createVisualShape(pb.GEOM_CAPSULE, radius=SEGMENT_RADIUS, length=cylinder,
                                         visualFramePosition=[0, 0, UPPER_CENTRE], rgbaColor=colour,
                                         physicsClientId=c)
        fore_vis = pb.createVisualShapeArray(
            shapeTypes=[pb.GEOM_CAPSULE, pb.GEOM_SPHERE], radii=[SEGMENT_RADIUS, HAND_RADIUS],
            lengths=[cylinder, 0], visualFramePositions=[[0, 0, FOREARM_CENTRE], [0, 0, FOREARM_LENGTH]],
            rgbaColors=[colour, [0.15, 0.35, 0.95, 1]], physicsClientId=c)
        turned, x_axis, y_down = [1, 0, 0, 0], [1, 0, 0], [0, -1, 0]
        links: dict[str, list] = {k: [] for k in ("mass", "vis", "pos", "orn", "com", "parent", "axis", "inertia")}
        for i, arm in enumerate(arms):
            first = JOINTS_PER_ARM * i  # link indices of this arm: ring, upper, ring, forearm
            for row in (
                (_RING_MASS, -1, self._shoulders[arm], turned, 0.0, 0, x_axis, _RING_INERTIA),
                (SEGMENT_MASS, upper_vis, [0, 0, 0], [0, 0, 0, 1], UPPER_COM, first + 1, y_down, UPPER_INERTIA),
                (_RING_MASS, -1, [0, 0, UPPER_LENGTH], [0, 0, 0, 1], 0.0, first + 2, x_axis, _RING_INERTIA),
                (SEGMENT_MASS, fore_vis, [0, 0, 0], [0, 0, 0, 1], FOREARM_COM, first + 3, y_down, FOREARM_INERTIA),
            ):
                for key, value in zip(links, row):
                    links[key].append(value)
        count = JOINTS_PER_ARM * len(arms)
        body = pb.createMultiBody(
            baseMass=0, basePosition=[0, 0, 0],
            linkMasses=links["mass"], linkCollisionShapeIndices=[-1] * count,
            linkVisualShapeIndices=links["vis"], linkPositions=[list(p) for p in links["pos"]],
            linkOrientations=links["orn"], linkInertialFramePositions=[[0, 0, z] for z in links["com"]],
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * count, linkParentIndices=links["parent"],
            linkJointTypes=[pb.JOINT_REVOLUTE] * count, linkJointAxis=links["axis"], physicsClientId=c)
        joints = list(range(count))
        for link, inertia in zip(joints, links["inertia"]):
            pb.changeDynamics(body, link, localInertiaDiagonal=np.broadcast_to(inertia, 3).tolist(),
                              physicsClientId=c)
        # PyBullet's own drag on a multibody is quadratic in the speed; the original's is linear, so
        # it is switched off here and applied as a torque on each body (`_free_turn`).
        pb.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=c)
        # Joints come with a velocity motor that would brake them; switch it off for torque control.
        pb.setJointMotorControlArray(body, joints, pb.VELOCITY_CONTROL, forces=[0.0] * count, physicsClientId=c)
        return body

    # -- the episode ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict]:
        """Hang every arm straight down at rest and draw each goal's start angle and speed.

        `seed` reseeds the environment's own generator (as in Gymnasium); without it the draws go
        on from the generator's current state.
        """
        self._check_open()
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        n = self.num_arms
        self._q, self._qd = np.zeros((n, JOINTS_PER_ARM)), np.zeros((n, JOINTS_PER_ARM))
        self._start_pose()
        self._write_joint_states()
        start = self.np_random.integers(0, 360, n).astype(np.float64)  # whole degrees, as Random.Range(0, 360)
        self._goal_rate = self.np_random.uniform(-self.goal_speed, self.goal_speed, n)  # degrees per physics step
        # The goals' whole paths, relative to the shoulders, one row per physics step of the episode.
        ticks = np.arange(self.max_steps * PHYSICS_STEPS_PER_STEP + 1)[:, None]
        angle = np.radians(start + self._goal_rate * ticks)
        self._goal_path = np.stack([GOAL_ORBIT_RADIUS * np.cos(angle), GOAL_ORBIT_RADIUS * np.sin(angle),
                                    np.full_like(angle, GOAL_HEIGHT)], axis=-1)  # (4001, n, 3)
        self._physics_steps = 0
        self._steps = 0
        return self._observe(), {}

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        """Apply `actions` (num_arms, 4) for 4 physics steps; return obs, reward, terminated, truncated, info."""
        start = time.perf_counter()
        self._check_open()
        if self._steps is None:
            raise RuntimeError("call reset() before step()")
        if self._steps >= self.max_steps:
            raise RuntimeError(f"the episode ended after {self.max_steps} steps: call reset() to start another")
        actions = MAX_TORQUE * np.clip(self._check_actions(actions), -1.0, 1.0)
        if self.observation == "original":
            actions = -actions  # Unity's torque (x, 0, z) is (-x, -z, 0) in our axes
        drive = _Drive.of(_action_torques(actions))
        substeps = PHYSICS_STEPS_PER_STEP
        hands = np.empty((substeps, 3, self.num_arms))
        for k in range(substeps):
            self._physics_step(drive)
            hands[k] = self._poses[1, _HAND]
        self._physics_steps += substeps
        self._steps += 1
        goals = self._goal_path[self._physics_steps - substeps + 1:self._physics_steps + 1]
        hands -= goals.transpose(0, 2, 1)
        squared = (hands * hands).sum(axis=1)  # (substeps, num_arms)
        reward = REWARD_PER_PHYSICS_STEP * (squared < self.goal_radius**2).sum(axis=0)
        distance = np.sqrt(squared[-1])
        self._in_goal = distance < self.goal_radius
        if self.render_mode == "human":
            self._place_goals()
        terminated = np.zeros(self.num_arms, dtype=bool)  # reaching is never over early
        truncated = np.full(self.num_arms, self._steps >= self.max_steps)
        obs = self._observe()
        self.step_seconds += time.perf_counter() - start
        return obs, reward, terminated, truncated, {"goal_distance": distance}

    def _physics_step(self, drive: "_Drive") -> None:
        """One physics step of PHYSICS_DT as PhysX takes it (`_physx_joint_torques`, computed by
        `_fast_joint_torques`), for the step's world pushes on the bodies. The pushes are about the
        world's axes, so their map to the joints follows the pose."""
        self._pybullet_step(_fast_joint_torques(self._poses, self._qd, drive))

    def _pybullet_step(self, torques: np.ndarray) -> None:
        """Give PyBullet joint torques (n, 4) plus the ones that cancel its own gravity and velocity
        products, step, and read the arms' state and pose back."""
        self._write_torques(torques + self._velocity_torques())
        pb.stepSimulation(physicsClientId=self._client)
        self._read_joint_states()
        self._poses[0] = self._poses[1]
        _pose_into(self._poses[1], self._pose_factors, self._q)

    def _start_pose(self) -> None:
        """Take `_q` as the pose of the last physics step and of now: a start from rest."""
        _pose_into(self._poses[1], self._pose_factors, self._q)
        self._poses[0] = self._poses[1]
        self._q_before = self._q

    def bare_physics_step(self, joint_torques: np.ndarray, read_state: bool = False) -> None:
        """Set joint torques (num_arms, 4) and advance PyBullet one physics step, and nothing else:
        no drag, speed cap, reward or observation. The cost any torque-driven PyBullet simulation of
        these bodies must pay, for the benchmark; `reset()` before using `step` again.

        With `read_state`, also read every joint's state, as the speed cap must after every
        physics step (it needs each body's turn): the floor under any capped simulation through
        PyBullet's Python calls, before any arithmetic of its own."""
        self._check_open()
        self._steps = None  # the arms' model no longer matches the bodies
        self._write_torques(np.asarray(joint_torques, dtype=np.float64))
        pb.stepSimulation(physicsClientId=self._client)
        if read_state:
            self._read_joint_states()

    def torque_map(self) -> np.ndarray:
        """(num_arms, 4, 4) matrices B with joint torques = MAX_TORQUE * B @ action, for the current pose.

        As in the original, an action is two torques about the world's horizontal axes x and y:
        actions 0-1 on the upper segment's body, 2-3 on the forearm's. A torque on a body reaches a
        joint as its component along that joint's axis (and the forearm's reaches the shoulder as
        well, as an outside push on the whole arm would). The map follows the pose physics step
        by physics step, as the original's pushes about fixed world axes do.
        """
        self._check_open()
        return _torque_map(self._q)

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

    # -- talking to PyBullet: one call per body for each ----------------------------------------

    def _write_torques(self, torques: np.ndarray) -> None:
        for body, joints, arms in zip(self._bodies, self._joints, self._arm_slices):
            pb.setJointMotorControlArray(body, joints, pb.TORQUE_CONTROL, forces=torques[arms].ravel().tolist(),
                                         physicsClientId=self._client)

    def _read_joint_states(self) -> None:
        """Read the state into `_q` and `_qd`, and as PyBullet's lists for `_velocity_torques`."""
        self._q_before = self._q
        self._angles, self._speeds = [], []
        for body, joints in zip(self._bodies, self._joints):
            states = pb.getJointStates(body, joints, physicsClientId=self._client)
            self._angles += map(_ANGLE, states)
            self._speeds += map(_SPEED, states)
        self._q = np.array(self._angles).reshape(self.num_arms, JOINTS_PER_ARM)
        self._qd = np.array(self._speeds).reshape(self.num_arms, JOINTS_PER_ARM)

    def _write_joint_states(self) -> None:
        self._angles, self._speeds = self._q.ravel().tolist(), self._qd.ravel().tolist()
        for body, joints, arms in zip(self._bodies, self._joints, self._arm_slices):
            pb.resetJointStatesMultiDof(body, joints, self._q[arms].reshape(-1, 1).tolist(),
                                        self._qd[arms].reshape(-1, 1).tolist(), physicsClientId=self._client)

    def _observe(self) -> np.ndarray:
        """The (num_arms, 33) float32 observation, laid out as OBSERVATION_LAYOUT says."""
        L = OBSERVATION_LAYOUT
        original = self.observation == "original"
        obs = np.empty((self.num_arms, self.observation_size), dtype=np.float32)
        rest_turn = -UNITY_HALF_TURN if original else math.pi
        for segment, fields in zip(("upper", "forearm"), _segment_states(self._q, self._qd, self._poses[1], rest_turn)):
            for name, value in zip(SEGMENT_FIELDS, fields):
                obs[:, L[f"{segment}_{name}"]] = value
        obs[:, L["goal_position"]] = self._goal_path[self._physics_steps]
        obs[:, L["hand_position"]] = self._poses[1, _HAND].T
        obs[:, L["goal_speed"]] = self._goal_rate[:, None]
        return _in_unity_axes(obs) if original else obs

    def joint_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Joint angles (rad) and speeds (rad/s), each (num_arms, 4) in action order: the arms' model."""
        self._check_open()
        return self._q.copy(), self._qd.copy()

    def set_joint_states(self, q, qd) -> np.ndarray:
        """Put the arms at joint angles `q` and speeds `qd`, each (num_arms, 4) in action order, in
        the episode under way (the goals go on); return the observation there. For experiments:
        what one push does from a chosen pose."""
        self._check_open()
        if self._steps is None:
            raise RuntimeError("call reset() before set_joint_states()")
        expected = (self.num_arms, JOINTS_PER_ARM)
        q, qd = (np.asarray(x, dtype=np.float64) for x in (q, qd))
        if q.shape != expected or qd.shape != expected or not (np.isfinite(q).all() and np.isfinite(qd).all()):
            raise ValueError(f"q and qd must be finite arrays of shape {expected} (arms, joints), "
                             f"got {q.shape} and {qd.shape}")
        self._q, self._qd = q.copy(), qd.copy()
        self._start_pose()
        self._write_joint_states()
        return self._observe()

    def segment_dynamics(self) -> dict[str, dict[str, object]]:
        """Mass, centre of mass (distance from the segment's joint) and inertia diagonal about it
        (across, across, along) of the first arm's upper segment and forearm, as PyBullet holds them."""
        self._check_open()
        out = {}
        for name, link in (("upper", 1), ("forearm", 3)):
            mass, _, inertia, com, *_ = pb.getDynamicsInfo(self._bodies[0], link, physicsClientId=self._client)
            out[name] = {"mass": mass, "centre_of_mass": com[2], "inertia": tuple(inertia)}
        return out

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Joint torques (num_arms, 4) that give accelerations `qdd` at angles `q` and speeds `qd`."""
        self._check_open()
        return self._inverse_dynamics(*(np.asarray(x, dtype=np.float64).ravel().tolist() for x in (q, qd, qdd)))

    def _inverse_dynamics(self, angles: list[float], speeds: list[float], accelerations: list[float]) -> np.ndarray:
        """`inverse_dynamics` for the arms' angles, speeds and accelerations as PyBullet's lists."""
        tau = []
        for body, span in zip(self._bodies, self._joint_spans):
            tau += pb.calculateInverseDynamics(body, angles[span], speeds[span], accelerations[span],
                                               physicsClientId=self._client)
        return np.array(tau).reshape(self.num_arms, JOINTS_PER_ARM)

    def _velocity_torques(self) -> np.ndarray:
        """The torques that hold the arms against PyBullet's gravity and velocity products now:
        the inverse dynamics for no acceleration."""
        return self._inverse_dynamics(self._angles, self._speeds, self._zeros)

    # -- pictures and lifetime -----------------------------------------------------------------

    def render(self, width: int = 640, height: int = 480, arm: int | None = 0) -> np.ndarray:
        """An RGB image (height, width, 3) uint8 from PyBullet's software renderer: arm `arm` (the
        first by default) close up, from a little above and from the grid's middle, so that the
        first arm, at the grid's corner, stands alone; with `arm=None`, all the arms from afar.

        Segments are orange, hands blue, each shoulder a dark ball on a stub it hangs from; a goal
        is red while its hand is outside it and turns green while the hand is in it, as the
        original's goals did; a dark ring marks each goal's path.
        """
        self._check_open()
        self._place_goals()
        middle = (self._shoulders.min(axis=0) + self._shoulders.max(axis=0)) / 2
        if arm is None:
            extent = float(np.ptp(self._shoulders[:, :2], axis=0).max()) + 2 * ARM_SPACING
            return self._camera(width, height, target=middle + [0, 0, -5], distance=1.05 * extent, yaw=20, pitch=-50)
        if isinstance(arm, bool) or not isinstance(arm, (int, np.integer)) or not 0 <= arm < self.num_arms:
            raise ValueError(f"arm must be None or an arm's number from 0 to {self.num_arms - 1}, got {arm!r}")
        outward = self._shoulders[arm, :2] - middle[:2]
        yaw = math.degrees(math.atan2(-outward[0], outward[1])) if outward.any() else 135.0  # looking outward
        # A long lens from afar: the goal's whole path fills the frame's width, little perspective.
        reach = GOAL_ORBIT_RADIUS + self.goal_radius - HAND_RADIUS + 0.5
        distance = 45.0
        fov = math.degrees(2 * math.atan(reach / distance * height / width))
        return self._camera(width, height, target=self._shoulders[arm] + [0, 0, GOAL_HEIGHT - 1.2], distance=distance,
                            yaw=yaw, pitch=-18, fov=fov)

    def _camera(self, width: int, height: int, target, distance: float, yaw: float, pitch: float,
                fov: float = 45.0) -> np.ndarray:
        c = self._client
        view = pb.computeViewMatrixFromYawPitchRoll(list(map(float, target)), distance=distance, yaw=yaw,
                                                    pitch=pitch, roll=0, upAxisIndex=2, physicsClientId=c)
        proj = pb.computeProjectionMatrixFOV(fov=fov, aspect=width / height, nearVal=1.0, farVal=4 * distance,
                                             physicsClientId=c)
        with _quiet_c_output():
            _, _, rgba, _, _ = pb.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER,
                                                 physicsClientId=c)
        return np.reshape(np.asarray(rgba, dtype=np.uint8), (height, width, 4))[:, :, :3].copy()

    def _place_goals(self) -> None:
        """Move the goal spheres to where the goals are now, coloured by whether the hand is in them."""
        c = self._client
        if not self._goal_bodies:
            self._build_picture_scene()
        if self._steps is None:
            return
        goals = self._shoulders + self._goal_path[self._physics_steps]
        in_goal = self._in_goal if self._steps else np.zeros(self.num_arms, dtype=bool)
        for body, goal, inside in zip(self._goal_bodies, goals, in_goal):
            pb.resetBasePositionAndOrientation(body, goal.tolist(), [0, 0, 0, 1], physicsClientId=c)
            pb.changeVisualShape(body, -1, rgbaColor=[0.1, 0.85, 0.2, 0.7] if inside else [0.9, 0.15, 0.1, 0.5],
                                 physicsClientId=c)

    def _build_picture_scene(self) -> None:
        """Goal spheres, the shoulders' mounts and a floor under the hanging hands (visual only),
        made for the first picture only: in the physics scene they would slow every step."""
        c = self._client
        goal_vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=self.goal_radius - HAND_RADIUS,
                                        rgbaColor=[0.9, 0.15, 0.1, 0.5], physicsClientId=c)
        self._goal_bodies = [pb.createMultiBody(baseMass=0, baseVisualShapeIndex=goal_vis,
                                                basePosition=shoulder.tolist(), physicsClientId=c)
                             for shoulder in self._shoulders]
        angles = np.linspace(0, 2 * np.pi, 64, endpoint=False)  # each goal's path: a thin flat ring
        rim = [[r * np.cos(a), r * np.sin(a), 0.0] for a in angles for r in (GOAL_ORBIT_RADIUS - 0.2, GOAL_ORBIT_RADIUS + 0.2)]
        quads = [(2 * i, 2 * i + 1, (2 * i + 3) % 128, (2 * i + 2) % 128) for i in range(64)]
        ring_vis = pb.createVisualShape(pb.GEOM_MESH, vertices=rim, rgbaColor=[0.2, 0.2, 0.2, 1], physicsClientId=c,
                                        indices=[i for a, b, d, e in quads for i in (a, b, d, a, d, e, a, d, b, a, e, d)])
        mount = pb.createVisualShapeArray([pb.GEOM_SPHERE, pb.GEOM_CYLINDER], radii=[0.9, 0.35], lengths=[0, 3],
                                          visualFramePositions=[[0, 0, 0], [0, 0, 1.5]], physicsClientId=c,
                                          rgbaColors=[[0.25, 0.25, 0.28, 1]] * 2)  # a shoulder, and the stub it hangs from
        for shoulder in self._shoulders:
            pb.createMultiBody(baseMass=0, baseVisualShapeIndex=ring_vis, physicsClientId=c,
                               basePosition=(shoulder + [0, 0, GOAL_HEIGHT]).tolist())
            pb.createMultiBody(baseMass=0, baseVisualShapeIndex=mount, basePosition=shoulder.tolist(), physicsClientId=c)
        low, high = self._shoulders.min(axis=0), self._shoulders.max(axis=0)
        half = (high - low) / 2 + 1.5 * ARM_SPACING
        floor = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[half[0], half[1], 0.1],
                                     rgbaColor=[0.62, 0.66, 0.7, 1], physicsClientId=c)
        pb.createMultiBody(baseMass=0, baseVisualShapeIndex=floor, physicsClientId=c,
                           basePosition=[*((low + high) / 2)[:2], -3 * (UPPER_LENGTH + FOREARM_LENGTH)])  # below a close-up's frame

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


# -- the arm's kinematics, all arms at once ------------------------------------------------------
#
# Joint angles q (n, 4) in action order: the shoulder's hinges about the world's x and then the
# turned y, the elbow's about the upper segment's x and then the turned y. A segment's hinge frame
# K (Rx(q0) Ry(q1) for the upper segment, K_upper Rx(q2) Ry(q3) for the forearm) hangs along its
# -z; the body the original reports is K turned 180 degrees about x. Vectors are (3, n) arrays.

class _ArmFrames(NamedTuple):
    """The arms' pose as the physics step needs it, world directions in arrays (3, ..., n): the
    joints' four axes, the two segments' long axes (pointing up the segment, from the hand towards
    the shoulder), and the Jacobian that maps joint speeds to the bodies' motion in this pose."""
    axes: np.ndarray  # (3, 4, n): the axis of each joint, in action order
    upper_z: np.ndarray  # (3, n)
    forearm_z: np.ndarray  # (3, n)
    long_axes: np.ndarray  # (2, 3, n): upper_z and forearm_z
    jacobian: np.ndarray  # (4, 3, 4, n): see `_jacobian`


_ANGLE, _SPEED = operator.itemgetter(0), operator.itemgetter(1)  # of a PyBullet joint state


def _arm_frames(q: np.ndarray) -> _ArmFrames:
    (c0, c1, c2, c3), (s0, s1, s2, s3) = np.cos(q).T, np.sin(q).T
    axes = np.zeros((3, JOINTS_PER_ARM, len(q)))
    axes[0, 0] = 1.0  # the world's x
    axes[1, 1], axes[2, 1] = c0, s0  # the shoulder's second axis, Rx(q0) y
    axes[0, 2], axes[1, 2], axes[2, 2] = c1, s0 * s1, -c0 * s1  # the upper segment's hinge frame's x
    x, y, z = axes[:, 2], axes[:, 1], np.array([s1, -s0 * c1, c0 * c1])
    axes[:, 3] = c2 * y + s2 * z
    long_axes = np.array([z, s3 * x - s2 * c3 * y + c2 * c3 * z])
    return _ArmFrames(axes, long_axes[0], long_axes[1], long_axes, _jacobian(axes, *long_axes))


_MOVING_AXES = np.array([0, 1, 0, 1, 2, 3])  # the joint of each column of `arms` in `_jacobian`


def _jacobian(axes: np.ndarray, upper_z: np.ndarray, forearm_z: np.ndarray) -> np.ndarray:
    """J (4, 3, 4, n): row blocks v, w of the upper segment, then v, w of the forearm (v the
    velocity of the centre of mass, w the turn, world axes), one column per joint, so that a
    body's motion is the sum over joints j of J[:, :, j] qd[:, j]. A joint turning about axis a
    through pivot p moves each body beyond it by w = a and v = a x (c - p), c the body's centre
    of mass: the shoulder moves both bodies, the elbow the forearm."""
    n = upper_z.shape[-1]
    from_elbow = -FOREARM_COM * forearm_z  # the forearm's centre of mass from the elbow
    arms = np.empty((3, 6, n))  # c - p, for each joint and body it moves
    arms[:, :2] = (-UPPER_COM * upper_z)[:, None]
    arms[:, 2:4] = (-UPPER_LENGTH * upper_z + from_elbow)[:, None]
    arms[:, 4:] = from_elbow[:, None]
    moves = _cross(axes[:, _MOVING_AXES], arms)
    jacobian = np.zeros((4, 3, JOINTS_PER_ARM, n))
    jacobian[0, :, :2], jacobian[1, :, :2] = moves[:, :2], axes[:, :2]
    jacobian[2], jacobian[3] = moves[:, 2:], axes
    return jacobian


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u x v for vectors (3, ...): written out, four times faster than np.cross on 20 arms."""
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]])


def _hand_positions(frames: _ArmFrames) -> np.ndarray:
    """Hand centres (n, 3) relative to the shoulders."""
    return -(UPPER_LENGTH * frames.upper_z + FOREARM_LENGTH * frames.forearm_z).T


def _action_torques(actions: np.ndarray) -> np.ndarray:
    """World torques (2, 3, n) on the upper segment and on the forearm for actions (n, 4), already
    times MAX_TORQUE: about the world's x and y, entries 0-1 on the upper segment, 2-3 on the forearm."""
    pushes = np.zeros((2, 3, len(actions)))
    pushes[:, :2] = actions.T.reshape(2, 2, -1)
    return pushes


# -- PhysX's step, in its order (PhysX 3.4's DyBodyCoreIntegrator.h: how it steps a body) --------
#
# A body's motion is a (4, 3, n) array of row blocks, as J's rows: the upper segment's velocity v
# (of its centre of mass) and turn w (its angular velocity), then the forearm's; world axes, one
# column per arm. `_VELOCITIES` and `_TURNS` pick the v and the w rows of both bodies, (2, 3, n)
# each. The pushes are the actions' torques on the two bodies, world axes, (2, 3, n).

_VELOCITIES, _TURNS = slice(0, None, 2), slice(1, None, 2)

# The two bodies' inertias about their centres of mass, across and along the segment, (2, 1, 1):
# in the world I = across Id + (along - across) z z^T, I^-1 = Id / across + (1 / along - 1 / across) z z^T.
_ACROSS = np.array([UPPER_INERTIA[0], FOREARM_INERTIA[0]])[:, None, None]
_ALONG = np.array([UPPER_INERTIA[2], FOREARM_INERTIA[2]])[:, None, None]
_ALONG_EXTRA, _ALONG_EXTRA_INVERSE = _ALONG - _ACROSS, 1 / _ALONG - 1 / _ACROSS
_DRAG_PER_STEP = 1.0 - ANGULAR_DRAG * PHYSICS_DT  # the factor on a body's turn each physics step
_AT_REST = 1e-300  # the smallest squared turn the cap divides by: a body at rest is not capped


def _physx_joint_torques(before: _ArmFrames, frames: _ArmFrames, qd: np.ndarray, pushes: np.ndarray) -> np.ndarray:
    """Joint torques (n, 4) that make one PyBullet step PhysX's step of the arms, for world pushes
    (2, 3, n) on the two bodies, joint speeds qd (n, 4), and the poses of the last step (`before`)
    and of now (`frames`).

    PhysX holds each body's own motion, which its last physics step left compatible with the
    joints of the pose before: V = J_before qd. Then, in its order: (1) the push through each
    body's world inertia and (2) gravity and the drag, the free bodies' motion (`_free_turn`);
    (3) the speed cap (`_speed_cap`); (4) the projection onto the joints (`_projection_torques`).
    Two things follow. A segment's inertia along its long axis is 15-23 times smaller than across
    it, so a push with a part along a tilted segment spins it up along its axis; the cap shortens
    the whole turn, swing included, and the joint takes the spin out. And the part of V that the
    new pose's joints cannot hold (a fast swing's velocity points off its circle a physics step
    later) is lost: fast motion is damped, by about (w dt)^2 of its energy each physics step.
    """
    carried = _body_motion(before.jacobian, qd)
    now = _body_motion(frames.jacobian, qd)
    z = frames.long_axes
    free_turn = _speed_cap(_free_turn(carried[_TURNS], pushes, z))
    return _projection_torques(frames.jacobian, carried, now, free_turn, z)


def _body_motion(jacobian: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """The bodies' motion (4, 3, n), J qd, for joint speeds qd (n, 4) in the pose of `jacobian`."""
    return (jacobian * qd.T).sum(axis=2)


def _free_turn(turn: np.ndarray, pushes: np.ndarray, z: np.ndarray) -> np.ndarray:
    """PhysX's steps 1 and 2 for the turns (2, 3, n): each body as if it were free, the push through
    its full world inertia, w + dt I^-1 push, then the angular drag. Gravity, step 2 for the
    velocities, only moves the centres of mass: it enters `_projection_torques` as a force."""
    return (turn + PHYSICS_DT * _inverse_inertia_times(pushes, z)) * _DRAG_PER_STEP


def _speed_cap(turn: np.ndarray) -> np.ndarray:
    """PhysX's step 3: each body's turn (2, 3, n) shortened to MAX_ANGULAR_SPEED where it is longer,
    the whole vector, its spin along the segment included."""
    squared = np.maximum((turn * turn).sum(axis=1), _AT_REST)
    return turn * np.sqrt(np.minimum(1.0, MAX_ANGULAR_SPEED**2 / squared))[:, None]


def _projection_torques(jacobian: np.ndarray, carried: np.ndarray, now: np.ndarray, free_turn: np.ndarray,
                        z: np.ndarray) -> np.ndarray:
    """PhysX's step 4 as joint torques (n, 4) for PyBullet: the joint solver's answer, the
    projection of the free bodies' motion U onto the motions the joints allow now, joint speeds
    qd' = M^-1 J^T Mb U (Mb the bodies' masses and inertias, M = J^T Mb J, the kinetic-energy
    projection). PyBullet's step takes qd to qd + dt M^-1 torque (once its own velocity products
    and gravity are cancelled), so it supplies M^-1: the torque J^T Mb (U - J qd) / dt lands it
    exactly on qd'.

    `carried` is the motion the bodies hold from the last physics step, `now` the bodies' motion
    that the joint speeds give in the pose of now (J qd); U is `carried` with the free turns and gravity, so that a body's force is
    m (v - J qd) / dt + m g (g = (0, 0, -GRAVITY)), and its torque I (w_free - J qd) / dt.
    """
    wrenches = np.empty_like(now)  # force at the centre of mass and torque, each body: Mb (U - J qd) / dt
    wrenches[_TURNS] = _inertia_times(free_turn - now[_TURNS], z) / PHYSICS_DT
    wrenches[_VELOCITIES] = SEGMENT_MASS / PHYSICS_DT * (carried[_VELOCITIES] - now[_VELOCITIES])
    wrenches[_VELOCITIES, 2] -= SEGMENT_MASS * GRAVITY
    return (jacobian * wrenches[:, :, None]).sum(axis=(0, 1)).T  # J^T wrenches


def _inertia_times(turn: np.ndarray, z: np.ndarray) -> np.ndarray:
    """I w for turns w (2, 3, n) of the two bodies, whose long axes are z (2, 3, n), world axes."""
    return _ACROSS * turn + _ALONG_EXTRA * (z * turn).sum(axis=1)[:, None] * z


def _inverse_inertia_times(torque: np.ndarray, z: np.ndarray) -> np.ndarray:
    """I^-1 t for torques t (2, 3, n) on the two bodies, whose long axes are z (2, 3, n)."""
    return torque / _ACROSS + _ALONG_EXTRA_INVERSE * (z * torque).sum(axis=1)[:, None] * z


# -- the same step in few array operations ------------------------------------------------------
#
# The named steps above build each pose's Jacobian out of axes and cross products: some 120 NumPy
# calls a physics step on arrays of 20 numbers, whose own cost, not their arithmetic, was most of
# the environment's time. The environment steps with the two functions below instead, the same
# formulas in about 30 calls. `tests/test_env.py` holds them to the named steps within 1e-9 over
# 300 strong steps.
#
# The pose in ten calls: every entry of the Jacobian, of the long axes and of the hand's position
# is a chain of the joints' rotations applied to constants, so it is a sum of products of one of
# (1, cos q, sin q) for each joint, 3^4 = 81 products at most. The 81 poses with angles in
# {0, pi/2, pi} fix the coefficients: read off `_arm_frames` at import, they give its entries to
# 1e-14, and 71 of the products take part.


def _pose_entries(q: np.ndarray) -> np.ndarray:
    """(n, 57) for angles q (n, 4), from `_arm_frames`: the Jacobian (`_jacobian`) by joint, each
    joint's column as the upper segment's v and w and the forearm's, then zu, zf and the hand."""
    frames = _arm_frames(q)
    jacobian = frames.jacobian.transpose(3, 2, 0, 1).reshape(len(q), -1)
    return np.concatenate([jacobian, frames.upper_z.T, frames.forearm_z.T, _hand_positions(frames)], axis=1)


def _trig_products(q: np.ndarray) -> np.ndarray:
    """(n, 81): every product of one of (1, cos q_j, sin q_j) for each joint j."""
    t = np.stack([np.ones_like(q), np.cos(q), np.sin(q)], axis=1)  # (n, 3, joint)
    return np.einsum("ni,nj,nk,nl->nijkl", *t.transpose(2, 0, 1)).reshape(len(q), -1)


def _pose_terms() -> tuple[np.ndarray, np.ndarray]:
    """The products `_pose_entries` is made of: for each, the factor it takes of each joint (4,
    terms: rows of `_pose_into`'s factors, 3 per joint), and the matrix (57, terms) that sums them."""
    grid = np.array(np.meshgrid(*[[0.0, math.pi / 2, math.pi]] * JOINTS_PER_ARM, indexing="ij")).reshape(4, -1).T
    coefficients = np.linalg.solve(_trig_products(grid), _pose_entries(grid))
    coefficients[np.abs(coefficients) < 1e-12] = 0.0
    used = np.flatnonzero(coefficients.any(axis=1))
    factors = np.array(np.unravel_index(used, (3,) * JOINTS_PER_ARM))  # each joint's 1, cos or sin
    return factors + 3 * np.arange(JOINTS_PER_ARM)[:, None], coefficients[used].T.copy()


_TERM_FACTORS, _TERM_MATRIX = _pose_terms()
_POSE_SIZE = _TERM_MATRIX.shape[0]
_JACOBIAN, _LONG_AXES, _HAND = slice(0, 48), slice(48, 54), slice(54, 57)


def _pose_into(out: np.ndarray, factors: np.ndarray, q: np.ndarray) -> None:
    """Write `_pose_entries(q).T` into `out` (57, n), with `factors` (4, 3, n) whose [:, 0] is 1."""
    np.cos(q.T, out=factors[:, 1])
    np.sin(q.T, out=factors[:, 2])
    flat = factors.reshape(3 * JOINTS_PER_ARM, -1)
    f0, f1, f2, f3 = _TERM_FACTORS
    products = flat.take(f0, 0) * flat.take(f1, 0)
    products *= flat.take(f2, 0)
    products *= flat.take(f3, 0)
    np.matmul(_TERM_MATRIX, products, out=out)


def _pose_motion(pose: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """The bodies' motion (..., 4, 3, n), v and w of each as `_body_motion`, for joint speeds qd
    (n, 4) in `pose` (..., 57, n)."""
    jacobian = pose[..., _JACOBIAN, :].reshape(pose.shape[:-2] + (JOINTS_PER_ARM, 12, -1))
    return (jacobian * qd.T[:, None]).sum(axis=-3).reshape(pose.shape[:-2] + (4, 3, -1))


class _Drive(NamedTuple):
    """An environment step's world pushes (2, 3, n) on the bodies, and as `_fast_joint_torques` takes them."""
    pushes: np.ndarray
    along: np.ndarray  # dt * push
    free: np.ndarray  # dt * push / across, after the drag: a free body's turn from the push's part across it

    @classmethod
    def of(cls, pushes: np.ndarray) -> "_Drive":
        along = PHYSICS_DT * pushes
        return cls(pushes, along, along * (_DRAG_PER_STEP / _ACROSS))


_FREE_ALONG = (_DRAG_PER_STEP * _ALONG_EXTRA_INVERSE)[:, :, 0]  # (2, 1)


def _fast_joint_torques(poses: np.ndarray, qd: np.ndarray, drive: _Drive) -> np.ndarray:
    """`_physx_joint_torques` for poses (2, 57, n) (before, now), joint speeds qd (n, 4) and the
    step's pushes: joint torques (n, 4) for PyBullet, before its own forces are cancelled."""
    motion = _pose_motion(poses, qd)  # (pose, v and w of each body, 3, n): carried, now
    z = poses[1, _LONG_AXES].reshape(2, 3, -1)
    free = (z * drive.along).sum(axis=1)
    free *= _FREE_ALONG
    free = free[:, None] * z
    free += drive.free
    free += _DRAG_PER_STEP * motion[0, _TURNS]
    scale = (free * free).sum(axis=1)  # the speed cap
    np.maximum(scale, _AT_REST, out=scale)
    np.divide(MAX_ANGULAR_SPEED**2, scale, out=scale)
    np.minimum(scale, 1.0, out=scale)
    free *= np.sqrt(scale, out=scale)[:, None]
    free -= motion[1, _TURNS]  # the turn the joints take out
    wrenches = np.empty_like(motion[1])  # times dt
    along = (z * free).sum(axis=1)
    along *= _ALONG_EXTRA[:, :, 0]
    np.multiply(along[:, None], z, out=wrenches[_TURNS])
    wrenches[_TURNS] += _ACROSS * free
    np.subtract(motion[0, _VELOCITIES], motion[1, _VELOCITIES], out=wrenches[_VELOCITIES])
    wrenches[_VELOCITIES, 2] -= PHYSICS_DT * GRAVITY
    wrenches[_VELOCITIES] *= SEGMENT_MASS
    jacobian = poses[1, _JACOBIAN].reshape(JOINTS_PER_ARM, 12, -1)
    torques = (jacobian * wrenches.reshape(12, -1)).sum(axis=1)
    torques *= 1.0 / PHYSICS_DT
    return torques.T


def _torque_map(q: np.ndarray) -> np.ndarray:
    """(n, 4, 4) matrices B with joint torques = B @ (world torques x, y on the upper segment, then
    on the forearm), at angles q: a torque on a body reaches a joint as its component along the
    joint's axis (J's turn rows, transposed)."""
    return _arm_frames(q).jacobian[[1, 1, 3, 3], [0, 1, 0, 1]].transpose(2, 1, 0)


_HINGE_SIGNS = np.array([1.0, -1.0, 1.0, -1.0])  # a body turns by Rx(q0) Ry(-q1), then Rx(q2) Ry(-q3)
# p r = L(p) r for quaternions x y z w: the rows of L as entries of p, and their signs
_LEFT_PRODUCT = np.array([[3, 2, 1, 0], [2, 3, 0, 1], [1, 0, 3, 2], [0, 1, 2, 3]]).ravel()
_LEFT_SIGNS = np.array([[1, -1, 1, 1], [1, 1, -1, 1], [-1, 1, 1, 1], [-1, -1, -1, 1]], dtype=np.float64).ravel()


def _segment_quaternions(q: np.ndarray, rest_turn: float) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions (n, 4), x y z w, of the upper segment's body, K Rx(rest_turn) = Rx(q0 + rest_turn)
    Ry(-q1), and of the forearm's, that times Rx(q2) Ry(-q3): the observation's."""
    half = q * _HINGE_SIGNS
    half[:, 0] += rest_turn
    half *= 0.5
    c, s = np.cos(half), np.sin(half)
    ca, cb, sa, sb = c[:, 0::2], c[:, 1::2], s[:, 0::2], s[:, 1::2]  # (n, 2): the shoulder, the elbow
    upper, elbow = np.stack([sa * cb, ca * sb, sa * sb, ca * cb], axis=-1).transpose(1, 0, 2)  # Rx(a) Ry(b)
    left = (upper[:, _LEFT_PRODUCT] * _LEFT_SIGNS).reshape(-1, 4, 4)
    return upper, (left @ elbow[:, :, None])[:, :, 0]


def _segment_states(q: np.ndarray, qd: np.ndarray, pose: np.ndarray, rest_turn: float = math.pi
                    ) -> tuple[tuple, tuple]:
    """(position, quaternion, angular velocity, velocity) of the upper segment and of the forearm,
    in the observation's meaning (SEGMENT_FIELDS), each (n, 3) or (n, 4), positions relative to
    the shoulder, velocities of the centres of mass, at angles q and speeds qd in `pose` (57, n,
    `_pose_into`). A body is its hinge frame turned by `rest_turn` about x: pi, or the original's
    float32 half turn."""
    v_upper, spin_upper, v_forearm, spin_forearm = _pose_motion(pose, qd).transpose(0, 2, 1)
    upper_z, forearm_z = pose[_LONG_AXES].reshape(2, 3, -1)
    elbow = -UPPER_LENGTH * upper_z
    turn_upper, turn_forearm = _segment_quaternions(q, rest_turn)
    upper = ((-UPPER_CENTRE * upper_z).T, turn_upper, spin_upper, v_upper)
    forearm = ((elbow - FOREARM_CENTRE * forearm_z).T, turn_forearm, spin_forearm, v_forearm)
    return upper, forearm


#: The original's rest rotation, Unity's Quaternion.Euler(180, 0, 0) in float32: a turn of
#: float32(pi) = pi + 8.7e-8, whose w reads -4.37e-08 in every course notebook's first observation.
UNITY_HALF_TURN = float(np.float32(math.pi))


def _unity_map() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index, sign and zero arrays (33,) that write our observation as the original's numbers.

    Unity is y up and left-handed: a position or a velocity (x, y, z) of ours reads (x, z, y)
    there; a turn reads as the mirrored turn with its sense reversed, so angular velocities read
    (-x, -z, -y) and quaternions (x, y, z, w) read (-x, -z, -y, w). The goal turns from +x to +y
    here, which mirrored is the original's other sense of turning: its speed changes sign.
    """
    kinds = {"quaternion": ([0, 2, 1, 3], [-1, -1, -1, 1]), "angular_velocity": ([0, 2, 1], [-1, -1, -1]),
             "goal_speed": ([0], [-1])}
    size = OBSERVATION_SIZE
    index, sign, zero = np.arange(size), np.ones(size, dtype=np.float32), np.zeros(size, dtype=np.float32)
    for name, where in OBSERVATION_LAYOUT.items():
        order, signs = next((kind for end, kind in kinds.items() if name.endswith(end)), ([0, 2, 1], [1, 1, 1]))
        index[where] = where.start + np.array(order)
        sign[where] = signs
        if name.endswith("quaternion"):
            zero[where.start + 1:where.start + 3] = -0.0  # where the original printed -0 (y, z at rest)
    # + 0.0 turns the -0.0 that a sign flip leaves into 0.0; + -0.0 keeps a zero's sign
    return index, sign, zero


_UNITY_INDEX, _UNITY_SIGN, _UNITY_ZERO = _unity_map()
UNITY_HAND = np.array([0.0, 1.0, 0.0], dtype=np.float32)  # the original's hand entry: its place on the forearm, constant


def _in_unity_axes(obs: np.ndarray) -> np.ndarray:
    """Observations (n, 33) of ours, quaternions already on the original's rest turn, as the
    original returned them: Unity's axes, its goal sense and its constant hand entry."""
    out = obs[:, _UNITY_INDEX] * _UNITY_SIGN + _UNITY_ZERO
    out[:, OBSERVATION_LAYOUT["hand_position"]] = UNITY_HAND
    return out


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


def arm_forward_kinematics(q: np.ndarray) -> np.ndarray:
    """Hand positions (..., 3) relative to the shoulders for joint angles q (..., 4) in action order."""
    q = np.asarray(q, dtype=np.float64)
    return _hand_positions(_arm_frames(q.reshape(-1, JOINTS_PER_ARM))).reshape(q.shape[:-1] + (3,))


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


def scripted_policy(env: ReacherEnv, stiffness: float = 10.0) -> Callable[[np.ndarray], np.ndarray]:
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
        joint_torques = env.inverse_dynamics(q, qd, qdd) / MAX_TORQUE
        # actions whose joint torques are these (least squares where the map is singular)
        actions = np.einsum("nij,nj->ni", np.linalg.pinv(env.torque_map(), rcond=0.1), joint_torques)
        return np.clip(actions, -1.0, 1.0)

    return act


def random_policy(env: ReacherEnv, seed: int | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """Uniform random actions in [-1, 1] for every arm, from a generator of its own."""
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, (env.num_arms, env.action_size))


class Transition(NamedTuple):
    """One step of every arm: what the policy saw and did, and what came of it."""

    obs: np.ndarray  # (n, 33)
    actions: np.ndarray  # (n, 4)
    rewards: np.ndarray  # (n,)
    next_obs: np.ndarray  # (n, 33)
    terminated: np.ndarray  # (n,) bool
    truncated: np.ndarray  # (n,) bool


def rollout(env: ReacherEnv, policy: Callable[[np.ndarray], np.ndarray], seed: int | None = None,
            steps: int | None = None) -> Iterator[Transition]:
    """One episode of `policy` (obs -> actions) on `env`, or its first `steps` steps, a step at a time.

    The one episode loop of reacher_lib: evaluation, recording, training and the benchmarks all
    run it. It resets `env` (with `seed`) and stops when every arm's episode has ended.
    """
    obs, _ = env.reset(seed=seed)
    for _ in range(env.max_steps if steps is None else _check_positive_int(steps, "steps")):
        actions = policy(obs)
        next_obs, rewards, terminated, truncated, _ = env.step(actions)
        yield Transition(obs, actions, rewards, next_obs, terminated, truncated)
        if (terminated | truncated).all():
            return
        obs = next_obs


def evaluate(env: ReacherEnv, policy: Callable[[np.ndarray], np.ndarray], episodes: int = 1,
             seed: int | None = None) -> np.ndarray:
    """Run `policy` (obs -> actions) for whole episodes; return the arm scores, (episodes, num_arms).

    An arm's score is the undiscounted sum of its rewards over the episode; the episode's score
    is their mean over arms. `seed` seeds the first reset, later episodes follow from it.
    """
    scores = np.zeros((_check_positive_int(episodes, "episodes"), env.num_arms))
    for episode, row in enumerate(scores):
        for step in rollout(env, policy, seed=seed if episode == 0 else None):
            row += step.rewards
    return scores


# ---------------------------------------------------------------------------
# 2. The replay buffer
# ---------------------------------------------------------------------------


class Batch(NamedTuple):
    """A minibatch of transitions, float32 tensors with the batch axis first.

    obs (B, 33), actions (B, 4), rewards (B,), next_obs (B, 33), terminated (B,) in {0.0, 1.0},
    discounts (B,): what the value of next_obs is worth at obs (gamma ** n for an n-step return).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    discounts: torch.Tensor


class ReplayBuffer:
    """A fixed-size ring buffer of transitions, preallocated as NumPy arrays.

    `add` stores one transition per arm (the leading axis is the arms); once full, each new
    transition overwrites the oldest. `sample` draws a minibatch uniformly, with replacement,
    from the buffer's own generator. Sampling uncorrelated old and new experience is what lets a
    neural network learn from it: consecutive steps of one arm are nearly the same.
    """

    def __init__(self, capacity: int, obs_size: int, action_size: int, seed: int | None = None) -> None:
        for name, value in (("capacity", capacity), ("obs_size", obs_size), ("action_size", action_size)):
            _check_positive_int(value, name)
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_size), dtype=np.float32)
        self.actions = np.zeros((capacity, action_size), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_size), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.discounts = np.zeros(capacity, dtype=np.float32)
        self._next = 0  # where the next transition goes
        self._size = 0
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self._size

    def add(self, obs, actions, rewards, next_obs, terminated, discounts) -> None:
        """Store one transition per arm: obs (n, 33), actions (n, 4), rewards (n,), next_obs (n, 33),
        terminated (n,), discounts (n,) (gamma for a one-step transition; see `NStepReturns`).

        Only `terminated` stops bootstrapping. An episode cut by the time limit is truncated, not
        terminated: store `terminated=False` there, or the critic learns that the world ends.
        """
        obs, next_obs = np.asarray(obs, dtype=np.float32), np.asarray(next_obs, dtype=np.float32)
        arms = obs.shape[0] if obs.ndim == 2 else -1
        expected = {"obs": (arms, self.obs.shape[1]), "actions": (arms, self.actions.shape[1]),
                    "rewards": (arms,), "next_obs": (arms, self.obs.shape[1]), "terminated": (arms,),
                    "discounts": (arms,)}
        given = {"obs": obs, "actions": np.asarray(actions, dtype=np.float32),
                 "rewards": np.asarray(rewards, dtype=np.float32), "next_obs": next_obs,
                 "terminated": np.asarray(terminated, dtype=np.float32),
                 "discounts": np.asarray(discounts, dtype=np.float32)}
        if given["discounts"].ndim == 0:  # one discount for every arm
            given["discounts"] = np.full(max(arms, 0), given["discounts"])
        for name, array in given.items():
            if arms < 1 or array.shape != expected[name]:
                raise ValueError(f"{name} must have shape {expected[name]} (one row per arm), got {array.shape}")
        end = self._next + arms
        index = slice(self._next, end) if end <= self.capacity else np.arange(self._next, end) % self.capacity
        for name, array in given.items():
            getattr(self, name)[index] = array
        self._next = (self._next + arms) % self.capacity
        self._size = min(self._size + arms, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        """`batch_size` transitions drawn uniformly with replacement, as a `Batch` of tensors."""
        _check_positive_int(batch_size, "batch_size")
        if batch_size > self._size:
            raise ValueError(f"cannot sample {batch_size} transitions: the buffer holds {self._size}")
        return self.gather(self.draw(batch_size))

    def draw(self, batch_size: int, size: int | None = None) -> np.ndarray:
        """The slots of a minibatch: `batch_size` of the first `size` (default: those filled), drawn
        uniformly with replacement, as `sample` draws them."""
        return self._rng.integers(0, self._size if size is None else size, batch_size)

    def gather(self, index: np.ndarray) -> Batch:
        """The transitions in slots `index`, as a `Batch` of tensors."""
        return Batch(*(torch.from_numpy(getattr(self, name)[index]) for name in Batch._fields))

    def next_slots(self, arms: int) -> tuple[np.ndarray, int]:
        """Where the next `add` of `arms` transitions writes, and how many the buffer then holds."""
        return (self._next + np.arange(arms)) % self.capacity, min(self._size + arms, self.capacity)


class NStepReturns:
    """Turns each arm's steps into n-step transitions for the replay buffer: the one place that
    knows what an n-step return is.

    push(obs, actions, rewards, next_obs, terminated), once per step for all arms, returns None
    for the first n - 1 steps of an episode and from then on the transition that began n steps
    ago: (s_t, a_t, R, s_(t+n), terminated, discount) with R = r_t + gamma r_(t+1) + ... +
    gamma^(n-1) r_(t+n-1) and discount gamma^n, the weight of the value of s_(t+n) at s_t. Nothing
    counts after an arm's terminal step, and `terminated` says whether there was one. The last
    n - 1 steps of an episode are not returned: call `reset` when an episode starts.
    """

    def __init__(self, n: int, gamma: float) -> None:
        self.n = _check_positive_int(n, "n")
        self.gamma = _check_number(gamma, "gamma", "in [0, 1]", lambda v: 0 <= v <= 1)
        self._recent: collections.deque = collections.deque(maxlen=self.n)

    def reset(self) -> None:
        """Forget the episode so far: windows do not reach across episodes."""
        self._recent.clear()

    def returns_next(self) -> bool:
        """Whether the next `push` returns a transition (from the episode's n-th step on)."""
        return len(self._recent) + 1 >= self.n

    def push(self, obs, actions, rewards, next_obs, terminated) -> tuple | None:
        self._recent.append((obs, actions, np.asarray(rewards, dtype=np.float64), np.asarray(terminated, dtype=bool)))
        if len(self._recent) < self.n:
            return None
        first_obs, first_actions, first_rewards, first_done = self._recent[0]
        returns, alive = np.zeros_like(first_rewards), np.ones_like(first_done)
        for k, (_, _, reward, done) in enumerate(self._recent):
            returns += alive * self.gamma**k * reward
            alive &= ~done
        return first_obs, first_actions, returns, next_obs, ~alive, np.full(len(returns), self.gamma**self.n)


# ---------------------------------------------------------------------------
# 3. Exploration noise
# ---------------------------------------------------------------------------


OU_THETA = 0.15  # the OU process's pull back to its mean, per step (the DDPG paper's)
NOISE_SIGMA = 0.2  # the scale of the noise's Gaussian draws (the DDPG paper's)


def _check_theta(value, name: str) -> float:
    return _check_number(value, name, "in (0, 1]", lambda v: 0 < v <= 1)


def _check_sigma(value, name: str) -> float:
    return _check_number(value, name, ">= 0", lambda v: 0 <= v < math.inf)


class OUNoise:
    """Ornstein-Uhlenbeck noise: x <- x + theta * (mu - x) + sigma * N(0, 1), per entry of `shape`.

    With `shape=(num_arms, 4)` every arm and every action gets its own independent process. The
    process is pulled back toward `mu` (theta) and kicked by Gaussian increments (sigma), so
    consecutive samples are correlated: an arm pushed one way keeps being pushed that way for a
    while, which explores a heavy arm better than independent jitter.
    Its stationary spread is sigma / sqrt(1 - (1 - theta)**2), about 1.9 * sigma at theta 0.15.
    """

    def __init__(self, shape: tuple[int, ...], mu: float = 0.0, theta: float = OU_THETA, sigma: float = NOISE_SIGMA,
                 seed: int | None = None) -> None:
        self.shape = tuple(shape)
        self.mu, self.theta, self.sigma = float(mu), _check_theta(theta, "theta"), _check_sigma(sigma, "sigma")
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        """Start every process again at mu (at the start of an episode)."""
        self.state = np.full(self.shape, self.mu)

    def sample(self) -> np.ndarray:
        """One step of every process; returns a copy of the new state, `shape`."""
        # Gaussian increments: the course code's uniform [0, 1) draws made the noise drift positive.
        self.state += self.theta * (self.mu - self.state) + self.sigma * self.rng.standard_normal(self.shape)
        return self.state.copy()


class CourseOUNoise(OUNoise):
    """The course code's OU noise, kept to show its defect: increments drawn uniform in [0, 1)
    (`random.random()`) instead of standard normal, so the process drifts to about +0.67 at the
    defaults and pushes every arm one way. `DDPGConfig(noise="course")`; never use it to learn."""

    def sample(self) -> np.ndarray:
        self.state += self.theta * (self.mu - self.state) + self.sigma * self.rng.random(self.shape)
        return self.state.copy()


class GaussianNoise:
    """Independent Gaussian noise N(0, sigma^2) per entry of `shape`, every sample afresh."""

    def __init__(self, shape: tuple[int, ...], sigma: float = NOISE_SIGMA, seed: int | None = None) -> None:
        self.shape, self.sigma = tuple(shape), _check_sigma(sigma, "sigma")
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        """Nothing to reset: the samples carry no memory."""

    def sample(self) -> np.ndarray:
        return self.sigma * self.rng.standard_normal(self.shape)


# ---------------------------------------------------------------------------
# 4. The actor and the critic
# ---------------------------------------------------------------------------


def _linear(fan_in: int, fan_out: int, bound: float | None, generator: torch.Generator) -> nn.Linear:
    """A linear layer initialised as in the DDPG paper: weights and biases uniform in +-bound,
    where bound defaults to 1/sqrt(fan_in), fan_in being the layer's number of inputs."""
    layer = torch.nn.utils.skip_init(nn.Linear, fan_in, fan_out)  # no draw from the global generator
    bound = 1.0 / math.sqrt(fan_in) if bound is None else bound
    with torch.no_grad():
        layer.weight.uniform_(-bound, bound, generator=generator)
        layer.bias.uniform_(-bound, bound, generator=generator)
    return layer


def _generator(seed: int | None) -> torch.Generator:
    generator = torch.Generator()
    generator.manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
    return generator


def _obs_scale(obs_scale, obs_size: int) -> torch.Tensor:
    """The divisor of a network's inputs: ones, or a positive array of obs_size entries."""
    if obs_scale is None:
        return torch.ones(obs_size)
    scale = torch.as_tensor(np.asarray(obs_scale, dtype=np.float32))
    if scale.shape != (obs_size,) or not bool((scale > 0).all()):
        raise ValueError(f"obs_scale must hold {obs_size} positive numbers, got shape {tuple(scale.shape)}")
    return scale


HIDDEN_SIZES = (128, 128)  # the default hidden layers of the actor and of the critic


def _start_network(network: nn.Module, obs_size: int, hidden, obs_scale, seed: int | None
                   ) -> tuple[tuple[int, ...], torch.Generator]:
    """What the actor and the critic share: give `network` its input divisor (the `obs_scale`
    buffer, saved with it); return the checked layer sizes and the generator its weights come from."""
    network.register_buffer("obs_scale", _obs_scale(obs_scale, obs_size))
    return _check_layer_sizes(hidden, "hidden"), _generator(seed)


class Actor(nn.Module):
    """The policy mu(s): observations (B, obs_size) -> actions (B, action_size) in [-1, 1].

    obs / obs_scale -> [Linear -> (BatchNorm) -> ReLU] per hidden size -> Linear -> tanh. The last
    layer starts uniform in +-3e-3, so the first actions are near 0 and the tanh is not saturated.
    """

    def __init__(self, obs_size: int, action_size: int, hidden: tuple[int, ...] = HIDDEN_SIZES,
                 batch_norm: bool = False, obs_scale=None, seed: int | None = None) -> None:
        super().__init__()
        hidden, generator = _start_network(self, obs_size, hidden, obs_scale, seed)
        self.hidden = nn.ModuleList(_linear(i, o, None, generator) for i, o in zip((obs_size, *hidden), hidden))
        self.norms = nn.ModuleList(nn.BatchNorm1d(h) for h in hidden) if batch_norm else None
        self.out = _linear(hidden[-1], action_size, 3e-3, generator)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs / self.obs_scale
        for i, layer in enumerate(self.hidden):
            x = F.linear(x, layer.weight, layer.bias)  # F.linear: less overhead than calling the module
            if self.norms is not None:
                x = self.norms[i](x)
            x = F.relu(x)
        return torch.tanh(F.linear(x, self.out.weight, self.out.bias))


class Critic(nn.Module):
    """The action value Q(s, a): obs (B, obs_size), actions (B, action_size) -> (B, 1).

    As in the DDPG paper the action joins after the first layer: obs / obs_scale -> Linear ->
    (BatchNorm) -> ReLU, then [that, action] -> [Linear -> ReLU] per further hidden size -> Linear.
    With `layer_norm`, every hidden Linear is followed by a LayerNorm (DroQ's critic): each
    sample's features are rescaled to mean 0 and spread 1, which keeps a critic that learns many
    times from few transitions from running away (its weights start at 1 and 0: no random draw).
    """

    def __init__(self, obs_size: int, action_size: int, hidden: tuple[int, ...] = HIDDEN_SIZES,
                 batch_norm: bool = False, obs_scale=None, seed: int | None = None, layer_norm: bool = False) -> None:
        super().__init__()
        hidden, generator = _start_network(self, obs_size, hidden, obs_scale, seed)
        fan_ins = (obs_size, hidden[0] + action_size, *hidden[1:-1])
        self.hidden = nn.ModuleList(_linear(i, o, None, generator) for i, o in zip(fan_ins, hidden))
        self.norm = nn.BatchNorm1d(hidden[0]) if batch_norm else None
        self.layer_norms = nn.ModuleList(nn.LayerNorm(h) for h in hidden) if layer_norm else None
        self.out = _linear(hidden[-1] + (action_size if len(hidden) == 1 else 0), 1, 3e-3, generator)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        first, *rest = self.hidden
        x = self._normed(0, F.linear(obs / self.obs_scale, first.weight, first.bias))
        if self.norm is not None:
            x = self.norm(x)
        x = torch.cat([F.relu(x), actions], dim=1)  # the action joins here
        for i, layer in enumerate(rest, start=1):
            x = F.relu(self._normed(i, F.linear(x, layer.weight, layer.bias)))
        return F.linear(x, self.out.weight, self.out.bias)

    def _normed(self, i: int, x: torch.Tensor) -> torch.Tensor:
        return x if self.layer_norms is None else self.layer_norms[i](x)


def td_target(rewards: torch.Tensor, next_q: torch.Tensor, terminated: torch.Tensor, discounts) -> torch.Tensor:
    """The critic's target y = r + discount * (1 - terminated) * Q'(s', mu'(s')), every tensor (B,).

    For a one-step transition the discount is gamma; for an n-step one r is the n rewards'
    discounted sum and the discount gamma ** n (see `NStepReturns`). A float discount serves every
    transition alike. A truncated (time-limited) transition has terminated = 0: it still bootstraps.
    """
    return rewards + discounts * (1.0 - terminated) * next_q


# ---------------------------------------------------------------------------
# 5. Target networks and soft updates
# ---------------------------------------------------------------------------


def soft_update(local: nn.Module, target: nn.Module, tau: float) -> None:
    """theta_target <- tau * theta_local + (1 - tau) * theta_target, in place, without gradients.

    Floating-point buffers (batch-norm running statistics) are averaged the same way; the target
    follows the local network with a lag of about 1 / tau updates.
    """
    _polyak(_TensorPairs.of([(local, target)]), _check_number(tau, "tau", "in [0, 1]", lambda v: 0 <= v <= 1))


def hard_update(local: nn.Module, target: nn.Module) -> None:
    """theta_target <- theta_local: make the target an exact copy (soft_update with tau = 1)."""
    soft_update(local, target, 1.0)


class _TensorPairs(NamedTuple):
    """The tensors of target networks, each with the local network's tensor it follows.

    Pairing walks the modules, which is slow next to the update itself: the agent pairs once.
    """

    targets: list  # floating-point parameters and buffers of the targets
    sources: list  # the local networks' tensors, in the same order
    counters: list  # (target, local) integer buffers, such as batch norm's num_batches_tracked

    @classmethod
    def of(cls, networks: list[tuple[nn.Module, nn.Module]]) -> "_TensorPairs":
        """Pairs for every (local, target) in `networks`."""
        pairs = [(t, l) for local, target in networks for t, l in
                 zip([*target.parameters(), *target.buffers()], [*local.parameters(), *local.buffers()])]
        floats = [(t, l) for t, l in pairs if t.is_floating_point()]
        return cls([t for t, _ in floats], [l for _, l in floats], [(t, l) for t, l in pairs if not t.is_floating_point()])


def _polyak(pairs: _TensorPairs, tau: float) -> None:
    with torch.no_grad():
        if pairs.targets:
            torch._foreach_lerp_(pairs.targets, pairs.sources, tau)  # t + tau * (l - t), every tensor at once
        for t, l in pairs.counters:
            t.copy_(l)


# ---------------------------------------------------------------------------
# 6. The DDPG agent
# ---------------------------------------------------------------------------


@dataclass
class DDPGConfig:
    """Everything that sets how a DDPGAgent learns; `help(DDPGConfig)` shows each field below."""

    buffer_size: int = 1_000_000
    """Transitions the replay buffer keeps; the oldest are overwritten first."""
    batch_size: int = 256
    """Transitions per learning update."""
    gamma: float = 0.99
    """Discount of future reward per step, in [0, 1]: 0.99 looks about 100 steps (8 s) ahead."""
    tau: float = 5e-3
    """Polyak weight of the soft update: target <- tau * local + (1 - tau) * target, in (0, 1]."""
    lr_actor: float = 1e-3
    """Adam learning rate of the actor."""
    lr_critic: float = 1e-3
    """Adam learning rate of the critic."""
    weight_decay: float = 0.0
    """L2 weight decay of the critic's optimiser (the DDPG paper used 1e-2)."""
    action_l2: float = 3e-3
    """Weight of a penalty on the actor's mean squared action in its loss (OpenAI Baselines' HER
    calls it action_l2); 0 is plain DDPG. It keeps the actor off the +-1 bounds, where tanh's
    gradient vanishes and a saturated actor stops learning (notebook 10 shows a seed that does)."""
    actor_hidden: tuple[int, ...] = HIDDEN_SIZES
    """Hidden layer sizes of the actor."""
    critic_hidden: tuple[int, ...] = HIDDEN_SIZES
    """Hidden layer sizes of the critic; the action joins after the first."""
    batch_norm: bool = False
    """Batch normalisation after the first layer of both networks (and every hidden layer of the actor)."""
    critic_layer_norm: bool = False
    """Layer normalisation after each of the critic's hidden layers (DroQ's critic), meant to steady a
    critic that takes many updates per transition; off by default, and no recorded run uses it."""
    noise: str = "ou"
    """Exploration noise: 'ou' (Ornstein-Uhlenbeck), 'gaussian', or 'course' (the course code's
    drifting OU noise, `CourseOUNoise`: only to see what its defect does)."""
    noise_sigma: float = NOISE_SIGMA
    """Scale of the noise's Gaussian draws at the first episode."""
    noise_theta: float = OU_THETA
    """Pull of the OU process back toward 0, per step, in (0, 1]."""
    noise_decay: float = 0.97
    """Factor on noise_sigma per episode, in (0, 1]: sigma in episode e (from 1) is noise_sigma * noise_decay**(e - 1)."""
    noise_sigma_min: float = 0.05
    """Floor under the decayed noise scale."""
    n_step: int = 3
    """Rewards summed before bootstrapping (n-step returns, as D4PG uses); 1 is plain DDPG."""
    learn_every: int = 1
    """Environment steps between learning phases."""
    learn_times: int = 1
    """Learning updates per learning phase (some course solutions made 10 every 20 steps)."""
    learn_slowdown: int | None = 30
    """Every this many episodes, learn half as often (learn_every doubles, up to learn_every_max):
    updates matter most while the buffer is small, and cost most once the policy is good. None: never."""
    learn_every_max: int = 16
    """The largest learn_every that learn_slowdown reaches."""
    grad_clip: float | None = 1.0
    """Largest L2 norm of the critic's gradient per update; None for no clipping."""
    warmup_steps: int = 1000
    """Environment steps at the start with uniform random actions and no learning."""
    twin_critics: bool = False
    """TD3's clipped double Q: two critics, and the TD target takes the smaller of their targets."""
    target_noise: float = 0.0
    """TD3's target policy smoothing: std of the Gaussian noise on the target actor's actions (0: off)."""
    target_noise_clip: float = 0.5
    """Largest size of that target noise."""
    policy_delay: int = 1
    """TD3's delayed policy updates: the actor and the targets learn once per this many critic updates."""
    input_scaling: bool = True
    """Divide the networks' inputs by the environment's `observation_scale` (`DDPGAgent.for_env`);
    False feeds them raw (speeds of 50 next to quaternions of 1): only to see what scaling buys."""
    truncation_as_terminal: bool = False
    """True repeats the course code's mistake: a transition cut by the time limit is stored as
    terminal, so the critic learns that the world ends at step 1000. Only to see what it costs."""

    def __post_init__(self) -> None:
        def check(field: str, expected: str, ok: Callable[[float], bool]) -> None:
            _check_number(getattr(self, field), f"DDPGConfig.{field}", expected, ok)

        for field in ("buffer_size", "batch_size", "n_step", "learn_every", "learn_times", "policy_delay",
                      "learn_every_max"):
            _check_positive_int(getattr(self, field), f"DDPGConfig.{field}")
        _check_positive_int(self.warmup_steps, "DDPGConfig.warmup_steps", minimum=0)
        if self.learn_slowdown is not None:
            _check_positive_int(self.learn_slowdown, "DDPGConfig.learn_slowdown (None or an integer)")
        check("gamma", "in [0, 1]", lambda v: 0 <= v <= 1)
        check("tau", "in (0, 1]", lambda v: 0 < v <= 1)
        for field in ("lr_actor", "lr_critic", "target_noise_clip"):
            check(field, "> 0", lambda v: 0 < v < math.inf)
        for field in ("weight_decay", "action_l2", "noise_sigma_min", "target_noise"):
            check(field, ">= 0", lambda v: 0 <= v < math.inf)
        _check_sigma(self.noise_sigma, "DDPGConfig.noise_sigma")
        _check_theta(self.noise_theta, "DDPGConfig.noise_theta")
        check("noise_decay", "in (0, 1]", lambda v: 0 < v <= 1)
        if self.grad_clip is not None:
            check("grad_clip", "None or > 0", lambda v: 0 < v < math.inf)
        for field in ("actor_hidden", "critic_hidden"):
            setattr(self, field, _check_layer_sizes(getattr(self, field), f"DDPGConfig.{field}"))
        _check_choice(self.noise, "DDPGConfig.noise", ("ou", "gaussian", "course"))
        for field in ("twin_critics", "batch_norm", "critic_layer_norm", "input_scaling", "truncation_as_terminal"):
            _check_choice(getattr(self, field), f"DDPGConfig.{field}", (False, True))

    def noise_scale(self, episode: int) -> float:
        """The noise's sigma in episode `episode` (counted from 1, as the scores are): noise_sigma *
        noise_decay ** (episode - 1), down to its floor."""
        return max(self.noise_sigma_min, self.noise_sigma * self.noise_decay ** (episode - 1))

    def learning_interval(self, episode: int) -> int:
        """Environment steps between learning phases in episode `episode` (counted from 1): learn_every
        in the first learn_slowdown episodes, then twice as many steps every learn_slowdown episodes."""
        if self.learn_slowdown is None:
            return self.learn_every
        doublings = (episode - 1) // self.learn_slowdown
        return max(self.learn_every, min(self.learn_every_max, self.learn_every * 2**doublings))


def _with_field_docs(cls: type) -> type:
    """`cls` (a dataclass) with the docstring under each of its fields added to its own, so that
    help() shows them: Python keeps no docstring of an attribute. Only the class's own lines are
    parsed (inspect.getsource would parse the whole module, a quarter of a second at every import)."""
    lines = linecache.getlines(sys.modules[cls.__module__].__file__)
    start = lines.index(f"class {cls.__name__}:\n")
    end = next(i for i in range(start + 1, len(lines)) if lines[i][:1] not in ("", " ", "\n"))
    body = ast.parse("".join(lines[start:end])).body[0].body
    docs = {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)}
    cls.__doc__ += "\n\nFields (default):\n\n" + "\n".join(
        textwrap.fill(f"{f.name} ({f.default!r}): {docs[f.name]}", 96, subsequent_indent="    ")
        for f in dataclasses.fields(cls))
    return cls


DDPGConfig = _with_field_docs(DDPGConfig)


#: The best of the settings measured for one arm, which `train --arms 1` uses: one arm learns per
#: transition as twenty arms do when it gets what they get per transition. A warm-up of 20,000
#: random transitions (twenty arms' 1,000 steps), the noise decayed per transition as it is with
#: twenty arms (0.97 an episode of 20 arms is 0.9985 an episode of one), and an update every 20
#: steps: one per 20 transitions, never slowing down (a seed that learns late still gets them).
#: More updates per transition learn slower from one arm's transitions, and fewer learn slower
#: too (an observation of the runs that chose these settings; notebooks/REFERENCE.md's one-arm
#: section has the three runs of the final settings).
ONE_ARM_MAX_EPISODES = 1500  # `train --arms 1`'s default budget
ONE_ARM_SETTINGS = {"noise_decay": 0.9985, "warmup_steps": 20_000, "learn_every": 20, "learn_slowdown": None}


def _exploration_noise(config: DDPGConfig, shape: tuple[int, int], seed: int):
    """The noise `config.noise` names, for actions of `shape`."""
    if config.noise == "gaussian":
        return GaussianNoise(shape, sigma=config.noise_sigma, seed=seed)
    kind = CourseOUNoise if config.noise == "course" else OUNoise
    return kind(shape, theta=config.noise_theta, sigma=config.noise_sigma, seed=seed)


class DDPGAgent:
    """Deep Deterministic Policy Gradient for many arms that share one actor, one critic and one buffer.

    act(obs (n, 33)) -> actions (n, 4), all arms in one forward pass; step(obs, actions, rewards,
    next_obs, terminated) stores the n transitions and learns when `learns_at` says; learn(batch) is
    one update: `learn_critic`, `learn_actor`, `update_targets`. `obs_scale` (for the Reacher,
    OBSERVATION_SCALE) divides the networks' inputs; `critics` holds one critic, or two (TD3).
    """

    #: The agent's generators, seeded from its seed in this order (one added at the end leaves the others' draws).
    GENERATORS = ("actor", "critic", "buffer", "noise", "warmup", "second_critic", "target_smoothing")

    def __init__(self, obs_size: int, action_size: int, num_arms: int, config: DDPGConfig | None = None,
                 seed: int | None = None, obs_scale=None) -> None:
        self.config = c = DDPGConfig() if config is None else config
        self.obs_size, self.action_size, self.num_arms = obs_size, action_size, num_arms
        self.seed = _check_seed(seed)  # checkpoints record it: a resumed run keeps it
        seeds = dict(zip(self.GENERATORS, (int(s.generate_state(1)[0]) for s in
                                           np.random.SeedSequence(seed).spawn(len(self.GENERATORS)))))
        # the networks: a target starts as an exact copy of its network
        nets = dict(batch_norm=c.batch_norm, obs_scale=obs_scale)
        self.actor_local, self.actor_target = (Actor(obs_size, action_size, c.actor_hidden, seed=seeds["actor"], **nets)
                                               for _ in range(2))
        critic_seeds = [seeds["critic"], seeds["second_critic"]][:2 if c.twin_critics else 1]
        self.critics, self.critic_targets = (nn.ModuleList(Critic(obs_size, action_size, c.critic_hidden, seed=s,
                                                                  layer_norm=c.critic_layer_norm, **nets)
                                                           for s in critic_seeds) for _ in range(2))
        networks = [*zip(self.critics, self.critic_targets), (self.actor_local, self.actor_target)]
        for local, target in networks:
            hard_update(local, target)
        self._target_pairs = _TensorPairs.of(networks)  # one soft update moves every target
        # fused: one kernel per step for all parameters instead of a loop over them
        self._actor_params, self._critic_params = list(self.actor_local.parameters()), list(self.critics.parameters())
        self.actor_optimizer = torch.optim.Adam(self._actor_params, lr=c.lr_actor, fused=True)
        self.critic_optimizer = torch.optim.Adam(self._critic_params, lr=c.lr_critic, weight_decay=c.weight_decay,
                                                 fused=True)
        # experience, exploration and the generators they draw from
        self.buffer = ReplayBuffer(c.buffer_size, obs_size, action_size, seed=seeds["buffer"])
        self.n_step_returns = NStepReturns(c.n_step, c.gamma)
        self.noise = _exploration_noise(c, (num_arms, action_size), seeds["noise"])
        self._warmup_rng = np.random.default_rng(seeds["warmup"])
        self._smoothing_rng = _generator(seeds["target_smoothing"])  # TD3's noise on the target's actions
        # counters and schedules
        self.steps = 0  # environment steps stored
        self.updates = 0  # learning updates done
        self.episodes = 0  # calls of `reset`
        self.learning_interval = c.learning_interval(1)  # steps between learning phases, this episode
        self.learn_seconds = 0.0  # time spent learning in `step`: a hook for timing
        self.last_actor_loss = 0.0  # the actor's loss at its last step (TD3's policy_delay skips some updates)
        self._batch_q: tuple[Batch, torch.Tensor] | None = None  # the last critic_loss's Q(s, a), for `mean_q`

    def reset(self) -> None:
        """Start an episode: set this episode's noise scale and learning interval, restart the noise."""
        self.episodes += 1
        self.noise.sigma = self.config.noise_scale(self.episodes)
        self.learning_interval = self.config.learning_interval(self.episodes)
        self.noise.reset()
        self.n_step_returns.reset()

    def act(self, obs, explore: bool = True) -> np.ndarray:
        """Actions (n, 4) in [-1, 1] for observations (n, 33); with `explore`, plus noise (uniform
        random actions during the first `warmup_steps`)."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.obs_size:
            raise ValueError(f"obs must have shape (arms, {self.obs_size}), got {obs.shape}")
        if explore and obs.shape[0] != self.num_arms:
            raise ValueError(f"exploring needs one row per arm, ({self.num_arms}, {self.obs_size}); got {obs.shape}")
        if explore and self.steps < self.config.warmup_steps:
            return self._warmup_rng.uniform(-1.0, 1.0, (self.num_arms, self.action_size)).astype(np.float32)
        if self.config.batch_norm:
            self.actor_local.eval()  # batch norm uses its running statistics when acting
        with torch.no_grad():
            actions = self.actor_local(torch.from_numpy(obs)).numpy()
        if self.config.batch_norm:
            self.actor_local.train()
        if explore:
            actions = actions + self.noise.sample()
        return np.clip(actions, -1.0, 1.0).astype(np.float32)

    def step(self, obs, actions, rewards, next_obs, terminated, truncated=None) -> dict[str, float] | None:
        """Store the arms' step (`store`); when `learns_at` says, make `learn_times` updates on
        minibatches sampled from the buffer. Returns the last update's losses, if there was one."""
        self.store(obs, actions, rewards, next_obs, terminated, truncated)
        if not self.learns_at(self.steps, len(self.buffer)):
            return None
        start, losses = time.perf_counter(), None
        for _ in range(self.config.learn_times):
            losses = self.learn(self.buffer.sample(self.config.batch_size))
        self.learn_seconds += time.perf_counter() - start
        return losses

    def store(self, obs, actions, rewards, next_obs, terminated, truncated=None) -> None:
        """Put the arms' step in the buffer as n-step transitions (`NStepReturns`) and count it.
        `truncated` matters only with `truncation_as_terminal` (the course's mistake, for comparison)."""
        if self.config.truncation_as_terminal and truncated is not None:
            terminated = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        transition = self.n_step_returns.push(obs, actions, rewards, next_obs, terminated)
        if transition is not None:
            self.buffer.add(*transition)
        self.steps += 1

    def learns_at(self, steps: int, buffered: int) -> bool:
        """Whether `step` learns at step `steps` with `buffered` transitions: after warm-up, each learning_interval."""
        c = self.config
        return steps > c.warmup_steps and buffered >= c.batch_size and steps % self.learning_interval == 0

    # -- one update, in its named steps ------------------------------------------------------------

    def learn(self, batch: Batch) -> dict[str, float]:
        """One DDPG update from a minibatch: the critic's step, then the actor's on the updated
        critic, then the targets'. With TD3's `policy_delay` the actor and the targets learn once
        per that many updates. Returns {'critic_loss': ..., 'actor_loss': ..., 'mean_q': ...}."""
        critic_loss, mean_q = self.learn_critic(batch)
        if self.updates % self.config.policy_delay == 0:
            self.last_actor_loss = self.learn_actor(batch)
            self.update_targets()
        return {"critic_loss": critic_loss, "actor_loss": self.last_actor_loss, "mean_q": mean_q}

    def learn_critic(self, batch: Batch) -> tuple[float, float]:
        """The critics' step down `critic_loss`; returns the loss and `mean_q` of the batch."""
        loss = self.critic_loss(batch)
        mean_q = self.mean_q(batch)
        self.step_critic(loss)
        return loss.item(), mean_q

    def critic_loss(self, batch: Batch) -> torch.Tensor:
        """Sum over the critics of the mean of (Q(s, a) - y)^2, y the batch's `target_values`."""
        target = self.target_values(batch)
        q = [critic(batch.obs, batch.actions).squeeze(1) for critic in self.critics]
        self._batch_q = batch, q[0].detach()
        losses = [F.mse_loss(x, target) for x in q]
        return sum(losses[1:], losses[0])

    def target_values(self, batch: Batch, noise: torch.Tensor | None = None) -> torch.Tensor:
        """The TD target y (B,), without gradient: r + discount * (1 - terminated) * the smaller of the
        target critics' Q'(s', a'), a' = mu'(s') plus `noise` (standard normal; drawn here when None and
        target_noise > 0) times target_noise, clipped to +-target_noise_clip, a' clipped to [-1, 1]."""
        c = self.config
        with torch.no_grad():
            next_actions = self.actor_target(batch.next_obs)
            if noise is None and c.target_noise > 0:  # TD3: smooth the target over nearby actions
                noise = torch.randn(next_actions.shape, generator=self._smoothing_rng)
            if noise is not None:
                smoothing = (noise * c.target_noise).clamp(-c.target_noise_clip, c.target_noise_clip)
                next_actions = (next_actions + smoothing).clamp(-1, 1)
            # TD3: with two critics, the smaller estimate counters the critic's optimism
            next_q = functools.reduce(torch.minimum, [target(batch.next_obs, next_actions).squeeze(1)
                                                      for target in self.critic_targets])
            return td_target(batch.rewards, next_q, batch.terminated, batch.discounts)

    def mean_q(self, batch: Batch) -> float:
        """The first critic's mean Q(s, a) of the batch (CleanRL's qf1_values), from `critic_loss` if it just saw it."""
        if self._batch_q is not None and self._batch_q[0] is batch:
            return self._batch_q[1].mean().item()
        with torch.no_grad():  # a critic_loss of one's own
            return self.critics[0](batch.obs, batch.actions).mean().item()

    def step_critic(self, loss: torch.Tensor) -> None:
        """One step of the critics' optimiser down `loss`, the gradient's norm clipped to grad_clip."""
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.grad_clip is not None:
            nn.utils.clip_grad_norm_(self._critic_params, self.config.grad_clip, foreach=True)
        self.critic_optimizer.step()
        self.updates += 1

    def learn_actor(self, batch: Batch) -> float:
        """The actor's step down `actor_loss`; returns the loss."""
        loss = self.actor_loss(batch)
        self.actor_optimizer.zero_grad(set_to_none=True)
        loss.backward(inputs=self._actor_params)  # the actor's gradient only: the critic is not learning here
        self.actor_optimizer.step()
        return loss.item()

    def actor_loss(self, batch: Batch) -> torch.Tensor:
        """-mean Q(s, mu(s)) of the first critic, plus action_l2 * mean(mu(s)**2): descending it
        climbs the deterministic policy gradient while the penalty keeps the actions off their bounds."""
        actions = self.actor_local(batch.obs)
        loss = -self.critics[0](batch.obs, actions).mean()
        if self.config.action_l2:
            loss = loss + self.config.action_l2 * (actions ** 2).mean()
        return loss

    def update_targets(self) -> None:
        """Move every target network tau of the way toward its network (`soft_update`, all at once)."""
        _polyak(self._target_pairs, self.config.tau)

    # -- checkpoints (their format: `_agent_state`, after the class) ------------------------------

    def state_dict(self, optimizers: bool = True) -> dict:
        """Networks, optimisers (unless `optimizers=False`), noise and counters: all but the replay buffer."""
        return _agent_state(self, optimizers)

    def load_state_dict(self, state: dict) -> None:
        """Load what `state_dict` gave (or a training run's checkpoint, which holds it)."""
        _load_agent_state(self, state)

    def save(self, path: str | os.PathLike, optimizers: bool = True) -> None:
        """Write a checkpoint atomically: to a temporary file first, then renamed over `path`."""
        _atomic_torch_save(self.state_dict(optimizers), path)

    def load(self, path: str | os.PathLike) -> None:
        """Load a checkpoint written by `save` or by `train` (tensors only: loading cannot run code)."""
        state = _load_checkpoint(path)
        with _naming(path):
            self.load_state_dict(state)

    @classmethod
    def for_env(cls, env: ReacherEnv, config: DDPGConfig | None = None, seed: int | None = None) -> "DDPGAgent":
        """An agent sized for `env`; its inputs scaled by `env.observation_scale` if `config.input_scaling`."""
        config = DDPGConfig() if config is None else config
        return cls(env.observation_size, env.action_size, env.num_arms, config, seed=seed,
                   obs_scale=env.observation_scale if config.input_scaling else None)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, seed: int | None = None) -> "DDPGAgent":
        """A new agent with the sizes and config stored in the checkpoint at `path`, loaded from it;
        its generators start from `seed`, or else from the seed the checkpoint records (its
        replay buffer starts empty: checkpoints do not hold it)."""
        return _agent_from_checkpoint(cls, path, seed)


# -- the agent's checkpoints: its file format is written and read here alone ----------------------

AGENT_FORMAT = "reacher_lib.DDPGAgent/2"  # 2: critics as lists


@contextlib.contextmanager
def _naming(path: str | os.PathLike) -> Iterator[None]:
    """A ValueError raised inside says which file it is about."""
    try:
        yield
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def _agent_from_checkpoint(cls: type, path: str | os.PathLike, seed: int | None) -> "DDPGAgent":
    """`DDPGAgent.from_checkpoint`."""
    state = _load_checkpoint(path)
    with _naming(path):
        _check_agent_state(state)
        seed = state.get("seed") if seed is None else seed  # None: a checkpoint that holds no seed
        # A checkpoint whose config has no action_l2 was trained without the penalty.
        agent = cls(*state["sizes"], DDPGConfig(**{"action_l2": 0.0, **state["config"]}), seed=seed)
        agent.load_state_dict(state)
    return agent


def _agent_state(agent: "DDPGAgent", optimizers: bool) -> dict:
    """`DDPGAgent.state_dict`."""
    state = {
        "format": AGENT_FORMAT,
        "dynamics": DYNAMICS_VERSION,
        "sizes": [agent.obs_size, agent.action_size, agent.num_arms],
        "config": dataclasses.asdict(agent.config),
        "actor_local": agent.actor_local.state_dict(), "actor_target": agent.actor_target.state_dict(),
        "critics": [m.state_dict() for m in agent.critics],
        "critic_targets": [m.state_dict() for m in agent.critic_targets],
        "noise_state": torch.as_tensor(getattr(agent.noise, "state", np.zeros(0))),
        "counters": [agent.steps, agent.updates, agent.episodes],
        "seed": agent.seed,
    }
    if optimizers:  # without them half the size: enough to act, evaluate, or train on with fresh optimisers
        state.update(actor_optimizer=agent.actor_optimizer.state_dict(),
                     critic_optimizer=agent.critic_optimizer.state_dict())
    return state


def _load_agent_state(agent: "DDPGAgent", state: dict) -> None:
    """`DDPGAgent.load_state_dict`."""
    _check_agent_state(state, [agent.obs_size, agent.action_size, agent.num_arms], len(agent.critics))
    try:
        agent.actor_local.load_state_dict(state["actor_local"])
        agent.actor_target.load_state_dict(state["actor_target"])
        for modules, key in ((agent.critics, "critics"), (agent.critic_targets, "critic_targets")):
            for module, saved in zip(modules, state[key], strict=True):
                module.load_state_dict(saved)
    except RuntimeError as exc:  # torch names the tensors whose shapes differ
        lines = str(exc).splitlines()
        raise ValueError("the checkpoint's network shapes do not match this agent's: "
                         + " ".join(line.strip() for line in lines[1:3])) from None
    if "actor_optimizer" in state:
        agent.actor_optimizer.load_state_dict(state["actor_optimizer"])
        agent.critic_optimizer.load_state_dict(state["critic_optimizer"])
    if hasattr(agent.noise, "state") and state["noise_state"].shape == agent.noise.state.shape:
        agent.noise.state = state["noise_state"].numpy().copy()
    agent.steps, agent.updates, agent.episodes = (int(v) for v in state["counters"])
    agent.learning_interval = agent.config.learning_interval(max(1, agent.episodes))


def _check_agent_state(state: dict, sizes: list[int] | None = None, critics: int | None = None) -> None:
    """A ValueError saying why `state` is not a DDPGAgent's of this format and dynamics, or (given
    them) not one for these sizes (obs_size, action_size, num_arms) and number of critics."""
    if not isinstance(state, dict) or state.get("format") != AGENT_FORMAT:
        older = isinstance(state, dict) and str(state.get("format", "")).startswith("reacher_lib.")
        raise ValueError("the checkpoint was written by an older reacher_lib: retrain it with"
                         " `python reacher_lib.py train`" if older else "not a reacher_lib DDPGAgent checkpoint")
    if state.get("dynamics", 0) != DYNAMICS_VERSION:
        raise ValueError(f"the checkpoint was trained on the Reacher's dynamics version {state.get('dynamics', 0)};"
                         f" this reacher_lib simulates version {DYNAMICS_VERSION} (the original's arm, in PhysX's order): retrain"
                         " it with `python reacher_lib.py train`")
    if sizes is not None and list(state["sizes"]) != sizes:
        raise ValueError(f"the checkpoint is for (obs_size, action_size, num_arms) = {tuple(state['sizes'])},"
                         f" this agent has {tuple(sizes)}")
    if critics is not None and len(state["critics"]) != critics:
        raise ValueError(f"the checkpoint has {len(state['critics'])} critic(s), this agent"
                         f" {critics}: was it saved with another DDPGConfig (twin_critics)?")


def _atomic_torch_save(obj, path: str | os.PathLike) -> None:
    """torch.save `obj` to `path` so that a crash leaves either the old file or the new one, whole."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pt", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes files private; a checkpoint is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _load_checkpoint(path: str | os.PathLike) -> dict:
    """The dict in a reacher_lib checkpoint file, read as tensors and plain data only."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        with warnings.catch_warnings():  # e.g. torch's note on a pickle protocol it does not expect
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # not a torch file, or it holds objects beyond tensors and plain data
        raise ValueError(f"{path} is not a reacher_lib checkpoint ({type(exc).__name__})") from None
    if not isinstance(state, dict) or "format" not in state:
        raise ValueError(f"{path} is not a reacher_lib checkpoint")
    return state


# ---------------------------------------------------------------------------
# 7. Training and the solve criterion
# ---------------------------------------------------------------------------


class ScoreTracker:
    """The course's solve criterion, kept episode by episode.

    `add(arm_scores)` takes one episode's arm scores (the undiscounted sum of each arm's rewards)
    and records their mean, the episode score. The environment is solved at the episode that
    completes the first window of `window` consecutive episodes whose mean score is at least
    `threshold`: `solved_at` is that episode's number, counted from 1, so 100 is the earliest
    possible with the default window. (Some reports print `solved_at - 100`, the number of
    episodes before the winning window.)
    """

    def __init__(self, threshold: float = SOLVE_THRESHOLD, window: int = SOLVE_WINDOW) -> None:
        self.threshold = _check_number(threshold, "threshold", "a finite number")
        self.window = _check_positive_int(window, "window")
        self.episode_scores: list[float] = []
        self.window_means: list[float] = []  # mean of the last `window` episodes (fewer at first)
        self.solved_at: int | None = None

    def add(self, arm_scores) -> float:
        """Record one episode; returns its score, the mean over arms."""
        arm_scores = np.asarray(arm_scores, dtype=np.float64)
        if arm_scores.ndim != 1 or arm_scores.size == 0 or not np.isfinite(arm_scores).all():
            raise ValueError(f"arm_scores must be a non-empty 1-D array of finite scores, got shape {arm_scores.shape}")
        score = float(arm_scores.mean())
        self.episode_scores.append(score)
        recent = self.episode_scores[-self.window:]
        self.window_means.append(float(np.mean(recent)))
        if self.solved_at is None and len(recent) == self.window and self.window_means[-1] >= self.threshold:
            self.solved_at = len(self.episode_scores)
        return score

    @property
    def episodes(self) -> int:
        return len(self.episode_scores)


#: The parts of each training episode's time that `train` records (`TrainingHistory.timings`, the
#: `*_seconds` columns of scores.csv): the whole episode; the arms' physics (`env.step`, in whichever
#: process steps them); this process acting, learning (ahead too) and storing; and the overlapped
#: loop's (0 in the sequential one): this process sending the worker its requests and waiting for
#: the replies, and the worker waiting for requests (with its wait before the episode).
TIMED_PARTS = ("episode", "physics", "act", "learn", "store", "send", "wait", "worker_idle")


@dataclass
class TrainingHistory:
    """What `train` did: one row per episode, and the totals."""

    arm_scores: np.ndarray
    """(episodes, num_arms): each arm's undiscounted episode score."""
    episode_scores: np.ndarray
    """(episodes,): the mean over arms."""
    window_means: np.ndarray
    """(episodes,): the mean of the last `window` episode scores (of fewer, before `window`)."""
    solved_at: int | None
    """Number of the episode completing the first window with a mean >= threshold, or None."""
    wall_seconds: float
    """Time spent training, in seconds (over every run when resumed)."""
    env_steps: int
    """Environment steps taken (each moves every arm)."""
    updates: int
    """Learning updates done."""
    interrupted: bool = False
    """True if training stopped at Ctrl-C."""
    physics_seconds: float = 0.0
    """Time spent in the environment's `step` (over every run when resumed): a part of
    wall_seconds, or with `overlap` the worker's busy time, which ran alongside the learning."""
    window: int = SOLVE_WINDOW
    """The number of episodes the solve criterion averages."""
    peak_memory_mib: float | None = None
    """The training process's peak resident memory plus its physics worker's, MiB (None where the
    OS does not say)."""
    critic_losses: np.ndarray | None = None
    """(episodes,): the mean critic loss of the episode's updates (NaN in an episode without any)."""
    mean_q: np.ndarray | None = None
    """(episodes,): the mean, over the episode's updates, of the first critic's mean Q(s, a) of
    each sampled batch (NaN in an episode without updates): what the critic believes the
    transitions are worth, to set against the return the arms collect."""
    timings: np.ndarray | None = None
    """(episodes, len(TIMED_PARTS)): the seconds of each part of each episode (NaN where unknown)."""

    def write_csv(self, path: str | os.PathLike) -> None:
        """One row per episode: its number, score, window mean, every arm's score, the episode's
        mean critic loss and mean Q, and the seconds of each of its TIMED_PARTS."""
        n = len(self.episode_scores)
        losses = np.full(n, np.nan) if self.critic_losses is None else self.critic_losses
        mean_q = np.full(n, np.nan) if self.mean_q is None else self.mean_q
        timings = np.full((n, len(TIMED_PARTS)), np.nan) if self.timings is None else self.timings
        with open(path, "w") as f:
            f.write("episode,score,window_mean," + ",".join(f"arm_{i}" for i in range(self.arm_scores.shape[1]))
                    + ",critic_loss,mean_q," + ",".join(f"{part}_seconds" for part in TIMED_PARTS) + "\n")
            for i, (row, score, mean, loss, q, seconds) in enumerate(zip(self.arm_scores, self.episode_scores,
                                                                         self.window_means, losses, mean_q, timings)):
                f.write(f"{i + 1},{score:.4f},{mean:.4f}," + ",".join(f"{v:.2f}" for v in row) + f",{loss:.6g},{q:.6g},"
                        + ",".join(f"{v:.4f}" for v in seconds) + "\n")

    def summary(self) -> dict:
        """The run's totals as plain numbers, for `summary.json`: with the timings, each part's
        seconds, the time between episodes (checkpoints, the progress bar), and the two sides of the
        run: this process's busy time (all but its waiting for the worker) and the physics' (the
        worker's, all but its waiting; this process's physics in the sequential loop)."""
        return {**self._totals(), **self._sides()}

    def _sides(self) -> dict:
        if self.timings is None or not len(self.timings) or np.isnan(self.timings).any():
            return {}
        total = dict(zip(TIMED_PARTS, self.timings.sum(axis=0)))
        learner = self.wall_seconds - total["wait"]
        physics = self.wall_seconds - total["worker_idle"] if total["worker_idle"] else total["physics"]
        return {**{f"{part}_seconds": round(float(total[part]), 1) for part in TIMED_PARTS[2:]},
                "between_episodes_seconds": round(self.wall_seconds - float(total["episode"]), 1),
                "main_busy_seconds": round(learner, 1), "physics_busy_seconds": round(physics, 1)}

    def _totals(self) -> dict:
        return {
            "solved_at": self.solved_at, "episodes": len(self.episode_scores),
            "final_window_mean": float(self.window_means[-1]) if len(self.window_means) else None,
            "wall_seconds": round(self.wall_seconds, 1), "env_steps": self.env_steps, "updates": self.updates,
            "interrupted": self.interrupted, "physics_seconds": round(self.physics_seconds, 1),
            "physics_share": round(self.physics_seconds / max(self.wall_seconds, 1e-9), 3),
            "window": self.window, "peak_memory_mib": self.peak_memory_mib,
        }

    def write_summary(self, path: str | os.PathLike, **about) -> None:
        """`summary()` and what else is given (`about`: the seed, the command, ...) as a JSON file."""
        with open(path, "w") as f:
            json.dump({**self.summary(), **about}, f, indent=2)


# -- the overlapped loop: the physics in a second process ------------------------------------------


_SPIN_SECONDS = 0.005  # how long the training process and its worker poll for the other's message before sleeping


@contextlib.contextmanager
def _ctrl_c_held() -> Iterator[None]:
    """Hold Ctrl-C back until the block is done: a KeyboardInterrupt in the middle of a message
    would leave the pipe out of step, and the training process and its worker each waiting for the
    other. The block's own handler notes the signal; the one before it gets it as the block ends.

    A Python handler, not a signal mask: a mask holds the signal back from one thread only, and
    torch's threads would take it, and Python raise it in the main thread all the same.
    """
    # only the main thread may set handlers, and one that C code installed could not be put back
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is None:
        yield
        return
    caught = []
    before = signal.signal(signal.SIGINT, lambda number, frame: caught.append(number))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, before)
        if caught:
            signal.raise_signal(signal.SIGINT)  # to the handler before: KeyboardInterrupt, as a rule


def _send_message(fd: int, message) -> None:
    """Write one pickled message to a pipe, its length first: one system call, however it is read."""
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    view = memoryview(len(data).to_bytes(8, "little") + data)
    while view:
        view = view[os.write(fd, view):]


def _receive_message(fd: int, spin_seconds: float = 0.0):
    """Read one message `_send_message` wrote; EOFError if the other end has closed.

    `spin_seconds`: first poll the pipe for that long instead of sleeping in `read`. Waking a
    sleeping process costs far more than a step's messages (about 0.4 ms a step, measured on a
    2-core virtual machine), so a process that waits with a core of its own spins a little.
    """
    deadline = time.perf_counter() + spin_seconds
    if os.name != "nt":  # Windows' select takes sockets only: there it sleeps at once
        while time.perf_counter() < deadline and not select.select([fd], [], [], 0)[0]:
            pass

    def exactly(count: int) -> bytes:
        parts = []
        while count:
            part = os.read(fd, count)
            if not part:
                raise EOFError("the pipe closed")
            parts.append(part)
            count -= len(part)
        return b"".join(parts)

    return pickle.loads(exactly(int.from_bytes(exactly(8), "little")))


def _env_worker() -> None:
    """The worker process (`EnvWorker`): makes the environment it is sent, then resets and steps it
    as the training process asks, reading requests from stdin and answering on stdout.

    Every request gets one reply: ("ok", result, (seconds in env.step so far, seconds waiting for
    a request so far)) or ("error", the exception, ...). It ends on "close" (replying with its
    generator) or when stdin closes.
    """
    inbox, outbox = 0, os.dup(1)
    os.dup2(2, 1)  # anything C code prints goes to stderr, not into the replies
    try:
        state = _receive_message(inbox)
    except EOFError:
        return
    env = ReacherEnv.__new__(ReacherEnv)
    env.__setstate__(state)
    idle = 0.0
    with env:
        while True:
            start = time.perf_counter()
            try:
                command, value = _receive_message(inbox, spin_seconds=_SPIN_SECONDS)
            except EOFError:  # the training process has gone
                return
            idle += time.perf_counter() - start
            if command == "close":
                return _send_message(outbox, ("ok", env.np_random, (env.step_seconds, idle)))
            try:
                result = env.reset(seed=value)[0] if command == "reset" else env.step(value)[:4]
            except Exception as exc:  # noqa: BLE001 (raised again in the training process)
                _send_message(outbox, ("error", exc, (env.step_seconds, idle)))
            else:
                _send_message(outbox, ("ok", result, (env.step_seconds, idle)))


class EnvWorker:
    """A copy of a ReacherEnv stepping in its own process, so that this process can learn while the
    arms take a step: the overlapped training loop, `train(..., overlap=True)`.

    step_async(actions) starts a step and step_wait() returns (obs, reward, terminated, truncated),
    as in Gymnasium's AsyncVectorEnv; `rollout(policy, while_stepping=...)` is `rollout`, with
    `while_stepping(steps_left)` run while each step's physics runs. The copy starts from the
    environment's settings and generator (`ReacherEnv.__getstate__`); `close()` ends the process
    and leaves the copy's generator in `np_random`. A worker that dies raises RuntimeError on the
    next reply.

    The worker is a fresh Python (`subprocess`) that imports this file, not a `multiprocessing`
    child: that would run a learner's script again unless it had an `if __name__ == "__main__"` guard.
    """

    def __init__(self, env: ReacherEnv) -> None:
        if env.render_mode == "human":
            raise ValueError("overlap=True steps a copy of the environment in another process, where no window"
                             " can show it: train a human-rendered environment with overlap=False")
        # this very file, whatever its name and wherever it is (a learner's copy, a renamed one); once
        # its environment is closed it exits at once, without the interpreter's teardown (0.4 s with torch)
        code = ("import os, signal, sys, importlib.util as u; signal.signal(signal.SIGINT, signal.SIG_IGN);"
                " spec = u.spec_from_file_location('reacher_lib', sys.argv[1]); module = u.module_from_spec(spec);"
                " sys.modules['reacher_lib'] = module; spec.loader.exec_module(module); module._env_worker();"
                " sys.stderr.flush(); os._exit(0)")
        here = os.path.abspath(__file__)
        # its own session: Ctrl-C at a terminal is the training process's to handle, and it closes us
        self.process = subprocess.Popen([sys.executable, "-c", code, here], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, bufsize=0, start_new_session=os.name == "posix")
        self.step_seconds = 0.0  # the worker's time in env.step: the physics' share of the run
        self.idle_seconds = 0.0  # the worker's time waiting for a request: the run's time it had nothing to do
        self.send_seconds = 0.0  # this process's time sending requests
        self.wait_seconds = 0.0  # this process's time waiting for the worker's replies
        self.np_random: np.random.Generator | None = None  # the copy's generator, once closed
        self.max_steps = env.max_steps  # an episode's steps
        self._waiting = 0  # requests sent whose replies have not been read
        self._closed = False
        self._write(env.__getstate__())

    def _write(self, message) -> None:
        try:
            _send_message(self.process.stdin.fileno(), message)
        except (BrokenPipeError, ConnectionError, OSError):
            raise self._died() from None

    def _send(self, command: str, value=None) -> None:
        if self._closed:
            raise RuntimeError("this EnvWorker is closed")
        start = time.perf_counter()
        with _ctrl_c_held():  # a message half written would leave the worker waiting for its rest
            self._write((command, value))
            self._waiting += 1
        self.send_seconds += time.perf_counter() - start

    def _receive(self):
        start = time.perf_counter()
        try:
            with _ctrl_c_held():  # a message half read would leave its rest to be read as the next one's length
                status, result, (self.step_seconds, self.idle_seconds) = _receive_message(
                    self.process.stdout.fileno(), _SPIN_SECONDS)
                self._waiting -= 1
        except (EOFError, ConnectionError, pickle.UnpicklingError):
            self._waiting = 0
            raise self._died() from None
        finally:
            self.wait_seconds += time.perf_counter() - start
        if status == "error":
            raise result
        return result

    def _died(self) -> RuntimeError:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=5.0)
        return RuntimeError(f"the physics worker process (pid {self.process.pid}) died (exit code"
                            f" {self.process.poll()}): the run cannot go on; its error, if any, is printed above;"
                            " overlap=False runs the physics in this process")

    def reset(self, seed: int | None = None) -> np.ndarray:
        while self._waiting:  # the step of an episode left unfinished
            self._receive()
        self._send("reset", seed)
        return self._receive()

    def step_async(self, actions) -> None:
        self._send("step", actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self._receive()

    def rollout(self, policy: Callable[[np.ndarray], np.ndarray], seed: int | None = None,
                while_stepping: Callable[[int], bool] | None = None) -> Iterator[Transition]:
        """One episode as `rollout` yields it, step for step, calling `while_stepping(steps_left)`
        (`train`: `HeadStart.learn_ahead`; `steps_left`: the episode's steps after this one) while
        each step's physics runs in the worker. When that returns True, the arms get their next
        actions before the step is yielded, so that they move while the caller stores it: `policy`
        must then need nothing of what the caller does with the step."""
        obs = self.reset(seed)
        actions = policy(obs)
        self.step_async(actions)
        for number in itertools.count(1):
            early = while_stepping(self.max_steps - number) if while_stepping is not None else False
            next_obs, rewards, terminated, truncated = self.step_wait()
            step = Transition(obs, actions, rewards, next_obs, terminated, truncated)
            if (terminated | truncated).all():
                yield step
                return
            if early:  # the next step under way first, then this one to the caller
                actions = policy(next_obs)
                self.step_async(actions)
                yield step
            else:
                yield step
                actions = policy(next_obs)
                self.step_async(actions)
            obs = next_obs

    def close(self) -> None:
        """End the worker process (waiting for a step under way first); safe to call twice."""
        if self._closed:
            return
        try:
            while self._waiting:  # a step still under way, after Ctrl-C or an error
                with contextlib.suppress(ValueError, RuntimeError):  # its error is not the one to report
                    self._receive()
            self._send("close")
            self.np_random = self._receive()
        except Exception:  # noqa: BLE001 (it had died, or the pipe broke: nothing to hand back)
            pass
        finally:
            self._closed = True
            for stream in (self.process.stdin, self.process.stdout):
                with contextlib.suppress(OSError):
                    stream.close()
            try:
                self.process.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()

    def __enter__(self) -> "EnvWorker":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


class _Ahead(NamedTuple):
    """What the head start did for the agent's coming step `step`: its updates `done`, the minibatch
    `index` drawn for the next one, the last update's `losses`; or, for an update it began early,
    that update's `batch`, its critic's `loss` and `mean_q`, and whether the critic has `stepped`."""

    step: int
    done: int = 0
    index: np.ndarray | None = None
    losses: dict[str, float] | None = None
    batch: Batch | None = None
    loss: torch.Tensor | None = None
    mean_q: float = math.nan
    stepped: bool = False


class HeadStart:
    """The overlapped loop's head start: while the worker steps the arms, the learning that storing
    the step will ask of the agent, done before it, through the agent's own steps.

    `learn_ahead(steps_left)` runs while the arms take a step (`EnvWorker.rollout`): each update
    that the step will schedule (`agent.learns_at`) whose minibatch, drawn now, holds none of the
    transitions the step will store. A step that schedules none does a part of the critic's work of
    the episode's next update, once its minibatch is all stored: its loss (`agent.critic_loss`),
    then at the next such step its optimiser step (`agent.step_critic`); its actor's step waits for
    the update's own step (the critic is not used in acting). `step(...)` then stores the step
    through the agent (`agent.store`) and does the updates left. Every update, minibatch and draw is
    the one `agent.step` alone makes, in the same order: only the time differs.
    """

    def __init__(self, agent: DDPGAgent) -> None:
        self.agent = agent
        self.learn_seconds = 0.0  # the time spent learning, ahead or not
        self.ahead: _Ahead | None = None
        # the critic's parts early only where the agent's update is the library's
        self.in_parts = type(agent).learn is DDPGAgent.learn and type(agent).learn_critic is DDPGAgent.learn_critic

    @classmethod
    def for_agent(cls, agent) -> "HeadStart | None":
        """A head start for `agent`, or None for an agent whose step or buffer is not the library's
        (then `step` does all the learning, after the physics)."""
        if not isinstance(agent, DDPGAgent) or type(agent).step is not DDPGAgent.step:
            return None
        return cls(agent) if type(agent.buffer) is ReplayBuffer else None

    def reset(self) -> None:
        """Start an episode (`agent.reset`); no update begun early is left from the last one."""
        if self.ahead is not None and self.ahead.batch is not None:
            raise RuntimeError("an update was begun early for a step of the episode that ended:"
                               " learn_ahead(steps_left) must say how many steps the episode has left")
        self.ahead = None
        self.agent.reset()

    def learn_ahead(self, steps_left: int = 0) -> bool:
        """While the arms take the agent's coming step, learn what can be learnt before it is stored;
        `steps_left`: the episode's steps after it. Returns True when acting on the coming
        observation needs nothing that storing the step does (its updates all done and the warm-up
        over: `act` then decides as it would after `step`), so that the loop may send the arms their
        next actions first."""
        agent, c, pending, self.ahead = self.agent, self.agent.config, self.ahead, None
        coming, ready = agent.steps + 1, agent.n_step_returns.returns_next()
        slots, buffered = agent.buffer.next_slots(agent.num_arms if ready else 0)
        start = time.perf_counter()
        if not agent.learns_at(coming, buffered):
            if ready and c.learn_times == 1 and self.in_parts:
                self.ahead = self._critic_part(pending, coming, steps_left)
                if self.ahead is not None:
                    self.learn_seconds += time.perf_counter() - start
            return agent.steps >= c.warmup_steps
        done, index, losses = self._begun(pending, coming)
        while done < c.learn_times:
            index = agent.buffer.draw(c.batch_size, buffered) if index is None else index
            if np.isin(index, slots).any():  # it needs the coming step: `step` learns from it
                break
            losses, index, done = agent.learn(agent.buffer.gather(index)), None, done + 1
        self.ahead = _Ahead(coming, done, index, losses)
        self.learn_seconds += time.perf_counter() - start
        return done == c.learn_times

    def step(self, obs, actions, rewards, next_obs, terminated, truncated=None) -> dict[str, float] | None:
        """`agent.step`: store the step through the agent, then make the updates it schedules that
        `learn_ahead` left. Returns the last update's losses, if there was one."""
        agent, c = self.agent, self.agent.config
        agent.store(obs, actions, rewards, next_obs, terminated, truncated)
        if not agent.learns_at(agent.steps, len(agent.buffer)):
            return None
        start, ahead, self.ahead = time.perf_counter(), self.ahead, None
        done, index, losses = self._begun(ahead, agent.steps)
        for _ in range(done, c.learn_times):
            losses = agent.learn(agent.buffer.sample(c.batch_size) if index is None else agent.buffer.gather(index))
            index = None
        self.learn_seconds += time.perf_counter() - start
        return losses

    def _begun(self, ahead: _Ahead | None, step: int) -> tuple[int, np.ndarray | None, dict | None]:
        """What was begun for `step`: the updates done, a minibatch drawn for the next, the last
        losses; an update begun in parts is finished now."""
        if ahead is None or ahead.step != step:
            return 0, None, None
        if ahead.batch is not None:
            return 1, None, self._finish(ahead)
        return ahead.done, ahead.index, ahead.losses

    def _critic_part(self, pending: _Ahead | None, coming: int, steps_left: int) -> _Ahead | None:
        """While the arms take step `coming`, which learns nothing: draw the minibatch of the
        episode's next update, unless `pending` holds it, and once its transitions are all stored,
        do the next of its critic's parts. Called only while every step stores a transition per arm
        (`NStepReturns.returns_next`)."""
        agent = self.agent
        if pending is None:
            then = coming - coming % agent.learning_interval + agent.learning_interval
            if then - coming > steps_left:  # the episode ends first
                return None
            _, buffered = agent.buffer.next_slots((then - agent.steps) * agent.num_arms)
            if not agent.learns_at(then, buffered):
                return None
            pending = _Ahead(then, index=agent.buffer.draw(agent.config.batch_size, buffered))
        if pending.batch is None:
            slots, _ = agent.buffer.next_slots((pending.step - agent.steps) * agent.num_arms)  # still to come
            if np.isin(pending.index, slots).any():
                return pending
            batch = agent.buffer.gather(pending.index)
            loss = agent.critic_loss(batch)
            return _Ahead(pending.step, batch=batch, loss=loss, mean_q=agent.mean_q(batch))
        if not pending.stepped:
            agent.step_critic(pending.loss)
            return pending._replace(stepped=True)
        return pending

    def _finish(self, begun: _Ahead) -> dict[str, float]:
        """The rest of an update begun in parts, as `agent.learn` ends it."""
        agent = self.agent
        if not begun.stepped:
            agent.step_critic(begun.loss)
        if agent.updates % agent.config.policy_delay == 0:
            agent.last_actor_loss = agent.learn_actor(begun.batch)
            agent.update_targets()
        return {"critic_loss": begun.loss.item(), "actor_loss": agent.last_actor_loss, "mean_q": begun.mean_q}


def _resume_run(checkpoint: str | os.PathLike | None, agent: DDPGAgent, tracker: ScoreTracker
                ) -> tuple[list[np.ndarray], dict, list[float], list[float], list[np.ndarray]]:
    """Load the training run in `checkpoint` into `agent` and `tracker`; return the run so far: its
    arm scores per episode, its totals (wall and physics seconds, environment steps), the mean
    critic loss and Q of each episode, and each episode's timings."""
    if checkpoint is None:
        raise ValueError("resume=True needs the checkpoint to resume from")
    agent_state, before = _read_training_checkpoint(checkpoint)
    agent.load_state_dict(agent_state)
    arm_rows = list(before.pop("arm_scores"))
    for row in arm_rows:
        tracker.add(row)
    return (arm_rows, before, list(before.pop("critic_losses")), list(before.pop("mean_q")),
            list(before.pop("timings")))


def _training_rollout(env: ReacherEnv, worker: EnvWorker | None, head_start: HeadStart | None) -> Callable:
    """How a training episode moves the arms: `rollout` in this process, or the worker's, with the
    head start (if any) learning while each step's physics runs."""
    if worker is None:
        return functools.partial(rollout, env)
    return functools.partial(worker.rollout, while_stepping=head_start.learn_ahead if head_start else None)


def _clocks(learner, physics, acting: float = 0.0, storing: float = 0.0) -> np.ndarray:
    """The running totals whose differences over an episode are its TIMED_PARTS (acting and
    storing, which `_train_episode` times itself, as given)."""
    return np.array([time.perf_counter(), physics.step_seconds, acting, learner.learn_seconds, storing,
                     *(getattr(physics, name, 0.0) for name in ("send_seconds", "wait_seconds", "idle_seconds"))])


def _train_episode(episode: Callable, agent: DDPGAgent, learner, num_arms: int, number: int,
                   checkpoint: str | os.PathLike | None, physics) -> tuple[np.ndarray, float, float, np.ndarray]:
    """One training episode (`number`, from 1): every step the arms act on the agent's noisy
    actions, and the `learner` (the agent, or its head start) stores the transitions and learns on
    the agent's schedule. Returns the arms' scores, the episode's mean critic loss and mean Q over
    its updates (NaN without updates), and the seconds of each of its TIMED_PARTS (`physics`: the
    env or worker that steps the arms). A NaN or inf loss raises a RuntimeError."""
    before = _clocks(learner, physics)
    acting = storing = 0.0

    def act(obs: np.ndarray) -> np.ndarray:
        nonlocal acting
        start = time.perf_counter()
        actions = agent.act(obs)
        acting += time.perf_counter() - start
        return actions

    learner.reset()
    arm_scores, sums, learned = np.zeros(num_arms), np.zeros(2), 0
    for step in episode(act):
        start, learning = time.perf_counter(), learner.learn_seconds
        losses = learner.step(*step)
        storing += time.perf_counter() - start - (learner.learn_seconds - learning)
        if losses is not None:
            if not all(math.isfinite(v) for v in losses.values()):
                kept = f"; the last good checkpoint is {checkpoint}" if checkpoint is not None else ""
                raise RuntimeError(f"a loss became {losses} in episode {number}: training diverged (try smaller"
                                   f" learning rates){kept}")
            sums += losses["critic_loss"], losses.get("mean_q", math.nan)
            learned += 1
        arm_scores += step.rewards
    critic_loss, mean_q = sums / learned if learned else (math.nan, math.nan)
    return arm_scores, float(critic_loss), float(mean_q), _clocks(learner, physics, acting, storing) - before


def train(env: ReacherEnv, agent: DDPGAgent, max_episodes: int = MAX_EPISODES, *,
          threshold: float = SOLVE_THRESHOLD, window: int = SOLVE_WINDOW, stop_when_solved: bool = True,
          checkpoint: str | os.PathLike | None = None, checkpoint_every: int = 10, resume: bool = False,
          progress: bool = True, overlap: bool = True, torch_threads: int | None = None) -> TrainingHistory:
    """Train `agent` on `env` for up to `max_episodes` episodes; stop when solved unless told to go on.

    Every step, all arms act in one forward pass and their transitions go to the one shared
    buffer. With `overlap` (the default) a copy of `env` steps in a worker process (`EnvWorker`)
    while this one learns: while the arms take step t, the head start (`HeadStart`) does the
    updates that step t will schedule whose minibatches do not hold its transitions, and the rest
    once it is stored; a step that schedules none does a part of the critic's work of the
    episode's next update. Every update and draw is the plain loop's, so both loops make the
    same run from the same seeds (with the same torch threads); only the time differs.
    `overlap=False` is the plain loop, one thing at a time (`rollout`), as the notebooks teach it.

    With `checkpoint`, the agent and the scores are saved there every `checkpoint_every`
    episodes, at the end, and at Ctrl-C (which stops cleanly and returns what there is);
    `resume=True` continues from that file. A NaN or inf loss stops training with a RuntimeError
    and leaves the last good checkpoint in place. The agent learns with `torch_threads` torch
    threads (default `learner_threads`), and torch's own setting is restored at the end.
    """
    for name, value in (("max_episodes", max_episodes), ("checkpoint_every", checkpoint_every)):
        _check_positive_int(value, name)
    if torch_threads is not None:
        _check_positive_int(torch_threads, "torch_threads")
    if (env.num_arms, env.observation_size, env.action_size) != (agent.num_arms, agent.obs_size, agent.action_size):
        raise ValueError(f"the agent is for {agent.num_arms} arms of ({agent.obs_size} obs, {agent.action_size}"
                         f" actions), the environment has {env.num_arms} of ({env.observation_size}, {env.action_size})")
    _check_choice(overlap, "overlap", (False, True))
    tracker = ScoreTracker(threshold, window)
    arm_rows, before, critic_losses, mean_q = [], {"wall_seconds": 0.0, "physics_seconds": 0.0, "env_steps": 0}, [], []
    timings = []
    if resume:
        arm_rows, before, critic_losses, mean_q, timings = _resume_run(checkpoint, agent, tracker)
    worker = EnvWorker(env) if overlap else None
    threads = torch.get_num_threads()  # restored at the end
    torch.set_num_threads(torch_threads or learner_threads(overlap))
    physics = worker or env  # whichever steps the arms keeps the time spent in env.step
    head_start = HeadStart.for_agent(agent) if overlap else None  # learns while the worker steps the arms
    episode, learner = _training_rollout(env, worker, head_start), head_start or agent  # learner: stores, learns
    start, physics_start, steps_start = time.perf_counter(), physics.step_seconds, agent.steps

    def history(interrupted: bool = False) -> TrainingHistory:
        return TrainingHistory(np.array(arm_rows).reshape(len(arm_rows), env.num_arms),
                               np.array(tracker.episode_scores), np.array(tracker.window_means), tracker.solved_at,
                               before["wall_seconds"] + time.perf_counter() - start,
                               before["env_steps"] + agent.steps - steps_start, agent.updates, interrupted,
                               before["physics_seconds"] + physics.step_seconds - physics_start,
                               tracker.window, _peak_memory_mib(), np.array(critic_losses), np.array(mean_q),
                               np.array(timings).reshape(len(timings), len(TIMED_PARTS)))

    def save() -> None:
        if checkpoint is not None:
            _write_training_checkpoint(checkpoint, agent, history())

    bar = tqdm(total=max_episodes, initial=tracker.episodes, disable=not progress, unit="episode")
    try:
        while tracker.episodes < max_episodes and not (stop_when_solved and tracker.solved_at):
            arm_scores, critic_loss, q, seconds = _train_episode(episode, agent, learner, env.num_arms,
                                                                 tracker.episodes + 1, checkpoint, physics)
            timings.append(seconds)
            critic_losses.append(critic_loss)
            mean_q.append(q)
            arm_rows.append(arm_scores)
            score = tracker.add(arm_scores)
            bar.update(1)
            bar.set_postfix(score=f"{score:.2f}", window=f"{tracker.window_means[-1]:.2f}")
            if tracker.episodes % checkpoint_every == 0:
                save()
    except KeyboardInterrupt:
        agent.episodes = tracker.episodes  # the unfinished episode does not count (nor decay the noise)
        _end_worker(worker, env)
        save()
        return history(interrupted=True)
    finally:
        bar.close()
        _end_worker(worker, env)
        torch.set_num_threads(threads)
    save()
    return history()


def learner_threads(overlap: bool) -> int:
    """The torch threads `train` learns with unless told otherwise: LEARNER_THREADS in both loops.
    Overlapped, the worker has a core of its own; a learner with more threads than the cores left
    would spin-wait against it (two programs busy-waiting for the same cores slow each other down
    many times over)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(LEARNER_THREADS, cores - 1 if overlap else cores))


def _end_worker(worker: EnvWorker | None, env: ReacherEnv) -> None:
    """Close the worker (on every way out of `train`) and carry its generator back to `env`, so that
    training again goes on with new goals as it would have without the worker."""
    if worker is not None:
        worker.close()
        if worker.np_random is not None:
            env.np_random = worker.np_random


# -- a training run's checkpoint: the agent's, with the run's scores and totals --------------------


def _write_training_checkpoint(path: str | os.PathLike, agent: DDPGAgent, history: TrainingHistory) -> None:
    """The agent's checkpoint (so that `DDPGAgent.load` reads it) plus a "training" entry."""
    _atomic_torch_save({**agent.state_dict(), "training": {
        "arm_scores": torch.as_tensor(history.arm_scores), "wall_seconds": history.wall_seconds,
        "physics_seconds": history.physics_seconds, "env_steps": history.env_steps,
        "critic_losses": torch.as_tensor(history.critic_losses), "mean_q": torch.as_tensor(history.mean_q),
        "timings": torch.as_tensor(history.timings)}}, path)


def _read_training_checkpoint(path: str | os.PathLike) -> tuple[dict, dict]:
    """(the agent's state, the run's totals with its arm scores as an array) of a training checkpoint."""
    state = _load_checkpoint(path)
    if "training" not in state:
        raise ValueError(f"{path} holds an agent, not a training run: nothing to resume")
    run = dict(state["training"])
    run["arm_scores"] = run["arm_scores"].numpy()
    episodes = len(run["arm_scores"])
    for name, shape in (("critic_losses", episodes), ("mean_q", episodes), ("timings", (episodes, len(TIMED_PARTS)))):
        run[name] = run[name].numpy() if name in run else np.full(shape, np.nan)  # a checkpoint without them: unknown
    return state, run


def _peak_memory_mib() -> float | None:
    """This process's peak resident memory so far plus that of the largest child process it has
    waited for (the overlapped loop's worker, once it has ended), in MiB; None where the OS does
    not say."""
    try:
        import resource
    except ImportError:  # Windows
        return None
    peak = sum(resource.getrusage(who).ru_maxrss for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return round(peak / (2**20 if sys.platform == "darwin" else 2**10), 1)  # KiB on Linux, bytes on macOS


# ---------------------------------------------------------------------------
# 8. Checking your answers: the exercises' checkers
# ---------------------------------------------------------------------------
#
# Each notebook's exercise ends with a call to one of these: it runs your code on cases whose
# answer is known, and says what is wrong in the words of the lesson (the common mistakes have
# their own messages). `_exercise` runs the checks and raises one CheckFailed naming the first
# that fails.

NOT_WRITTEN = "not written yet"  # how a blank left by `python reacher_lib.py exercises` starts its message


class CheckFailed(AssertionError):
    """What a checker found wrong, in words. Jupyter shows it as that one line, without frames
    from inside the checker, where the mistake was noticed and not made: IPython asks an exception
    for `_render_traceback_`. If the learner's code raised, its own frames (those outside this
    module) come first. Plain Python and pytest print the usual traceback."""

    def _render_traceback_(self) -> list[str]:
        cause = self.__cause__
        frames = [] if cause is None else [frame for frame in traceback.extract_tb(cause.__traceback__)
                                           if os.path.abspath(frame.filename) != os.path.abspath(__file__)]
        header = ["Traceback (most recent call last; the checker's frames left out):"] if frames else []
        entries = [entry.rstrip("\n") for entry in traceback.format_list(frames)]
        return [*header, *entries, f"{type(self).__name__}: {self}"]


def _unwrapped(answer):
    """The function inside a bound method, a classmethod or a functools.partial; else `answer`."""
    answer = getattr(answer, "func", answer)
    return getattr(answer, "__func__", answer)


def _fingerprint(code) -> tuple:
    """What a code object computes, whatever file and line holds it: a copy of this module under
    another name has the same fingerprints (Python's own == of code objects compares lines too)."""
    return code.co_qualname, code.co_code, code.co_names, code.co_varnames


@functools.cache
def _library_prints() -> dict:
    """This module's functions and methods, by fingerprint."""
    found = {}
    for thing in [v for v in globals().values() if getattr(v, "__module__", None) == __name__]:
        for member in vars(thing).values() if isinstance(thing, type) else (thing,):
            if hasattr(_unwrapped(member), "__code__"):
                found[_fingerprint(_unwrapped(member).__code__)] = _unwrapped(member)
    return found


def _library_own(answer):
    """This module's own function, class or method that `answer` is (bound or not, inside a
    functools.partial, or copied from this file under another name) or, for a class, builds on;
    None for the learner's own."""
    answer = _unwrapped(answer)
    if __name__ == "__main__":
        return None
    for candidate in answer.__mro__[:-1] if isinstance(answer, type) else (answer,):
        if getattr(candidate, "__module__", None) == __name__:
            return candidate
        for member in vars(candidate).values() if isinstance(candidate, type) else (candidate,):
            code = getattr(_unwrapped(member), "__code__", None)
            if code is not None and (copied := _library_prints().get(_fingerprint(code))) is not None:
                return copied
    return None


class _LibraryCalled(BaseException):
    """Raised inside a learner's answer that called the library's implementation of what it was
    asked to write (a BaseException, so that no `except Exception` on the way stops it)."""


def _code_objects(*implementations) -> frozenset:
    """The code objects of functions, methods and partials, of every function defined in a class,
    and those a frozenset already holds."""
    codes = set()
    for thing in implementations:
        if isinstance(thing, frozenset):
            codes |= thing
            continue
        if isinstance(thing, type):
            codes |= _code_objects(*(_unwrapped(v) for v in vars(thing).values() if callable(_unwrapped(v))))
            continue
        thing = _unwrapped(thing)
        if hasattr(thing, "__code__"):
            codes.add(thing.__code__)
    return frozenset(codes)


class _Refusing:
    """While a check runs inside `with _Refusing(codes):`, a call of any of `codes` (the library's
    implementations of the exercise) made by the learner's code raises _LibraryCalled, however the
    learner reached it: a module attribute, a name imported or captured earlier, a private helper,
    a method of the library's agent, a copy of this file under another name. A call is the learner's if a frame outside this module lies
    between it and the `with`; the checker's own calls of its references pass. Python's trace hook
    (`sys.settrace`) sees every Python call; it is put back as it was afterwards."""

    def __init__(self, codes: frozenset, counted: frozenset = frozenset()) -> None:
        self.codes, self.counted, self.calls = codes, counted, 0  # calls: of the `counted` codes
        self.names, self.prints = {c.co_qualname for c in codes}, {_fingerprint(c) for c in codes}  # copies too
        self.refused: str | None = None  # the first refused call, kept should the learner's code catch it

    def __enter__(self) -> "_Refusing":
        self.checker, self.previous = sys._getframe(1), sys.gettrace()
        watched, seen, names, prints = self.codes | self.counted, self._seen, self.names, self.prints

        def watch(frame, event, arg):  # on every Python call while the check runs: kept short
            code = frame.f_code
            if code in watched or code.co_qualname in names and _fingerprint(code) in prints:
                seen(frame)

        self.watch = watch if watched else None
        if watched:
            sys.settrace(watch)
            threading.settrace(watch)  # and threads the answer starts
        return self

    def __exit__(self, *exc) -> None:
        # switched off, and not by a refusal: by the learner's code
        self.tampered = self.watch is not None and self.refused is None and sys.gettrace() is not self.watch
        sys.settrace(self.previous)
        if self.watch is not None:
            threading.settrace(None)

    def _seen(self, frame) -> None:
        if not _starts(frame):  # a generator resumed or closed: its start was watched
            return
        if frame.f_code in self.counted:
            self.calls += 1
        else:
            caller = frame.f_back
            while caller is not None and caller is not self.checker:
                if caller.f_code.co_filename != __file__:
                    self.refused = self.refused or frame.f_code.co_qualname
                    raise _LibraryCalled(self.refused)
                caller = caller.f_back


_RESUME = dis.opmap["RESUME"]  # the instruction that starts a function's code, and resumes a generator's


def _starts(frame) -> bool:
    """Whether a traced call of `frame` is its code's start (RESUME with the argument 0), not a
    generator resumed after a yield or closed."""
    code, at = frame.f_code.co_code, frame.f_lasti
    return code[at] == _RESUME and code[at + 1] & 3 == 0


def _exercise(name: str, checks: list[tuple[str, Callable[[], str | None]]], answer=None,
              library: tuple = (), write: str = "write yours") -> None:
    """Run an exercise's checks in order on the learner's `answer`; each returns None when right,
    else what is wrong.

    Raises CheckFailed (an AssertionError) on the first wrong answer, saying in words what is
    wrong; prints one line when everything is right. A blank left by `python reacher_lib.py
    exercises` (its `raise NotImplementedError`) is "not written yet", said once. The library's
    own function in place of the answer is refused before any check runs, and an answer that calls
    any of `library` (the library's implementations of what the exercise writes: functions,
    methods, classes) while a check runs (`_Refusing`); `write` says what to do instead.
    """
    own, given = _library_own(answer), _unwrapped(answer)
    if own is not None:
        what = ("that is" if own is given else "that is a copy of" if not isinstance(given, type) else
                f"{given.__qualname__} builds on")
        raise CheckFailed(f"{name}: {what} `reacher_lib`'s own {own.__qualname__}; {write}")
    refused = _code_objects(*library)
    for what, check in checks:
        watch, error = _Refusing(refused), None
        try:
            with watch:
                problem = check()
        except _LibraryCalled as called:  # by a watch of the check's own (the capstone's run)
            problem, watch.refused = None, watch.refused or str(called)
        except Exception as exc:  # a checker's verdict (AssertionError), a blank, or the learner's code crashed
            problem, error = None, exc
        if watch.refused is not None:  # raised in their code, even where it caught the refusal
            raise CheckFailed(f"{name}: your answer calls `reacher_lib`'s own {watch.refused}; {write}") from None
        if watch.tampered:
            raise CheckFailed(f"{name}: your answer switched off the checker's watch on its calls (sys.settrace);"
                              f" {write}")
        if isinstance(error, AssertionError):
            raise error
        if isinstance(error, NotImplementedError):
            blank = str(error) or "replace raise NotImplementedError by your code"
            raise CheckFailed(f"{name}: {blank if blank.startswith(NOT_WRITTEN) else f'{NOT_WRITTEN}: {blank}'}"
                              ) from None
        if error is not None:  # the learner's code crashed: say where, in their words
            raise CheckFailed(f"{name}: {what}: it raised {type(error).__name__}: {error}") from error
        if problem:
            raise CheckFailed(f"{name}: {what}: {problem}")
    print(f"{name}: all {len(checks)} checks passed" if len(checks) > 1 else f"{name}: the check passed")


def check_replay_buffer(buffer_class: type) -> None:
    """Check a learner's ring buffer class against `ReplayBuffer`'s behaviour.

    `buffer_class(capacity, obs_size, action_size, seed)` must offer `add(obs, actions, rewards,
    next_obs, terminated, discounts)` for a batch of arms, `sample(batch_size)` returning a Batch of float32
    tensors, and `len()`. Raises AssertionError saying what is wrong.
    """
    def filled(capacity: int, count: int, seed: int = 0):
        buffer = buffer_class(capacity, 3, 2, seed)
        for start in range(1, count + 1, 20):  # transition k holds k in every field, from 1: an empty row reads 0
            ids = np.arange(start, start + 20, dtype=np.float32)
            buffer.add(np.repeat(ids[:, None], 3, 1), np.repeat(ids[:, None], 2, 1), ids,
                       np.repeat(ids[:, None], 3, 1) + 0.5, np.zeros(20), np.full(20, 0.99))
        return buffer

    def counts() -> str | None:
        buffer = filled(100, 40)
        if len(buffer) != 40:
            return f"after adding 2 x 20 arms to an empty buffer, len() is {len(buffer)}, expected 40"
        return None

    def wraps() -> str | None:
        buffer = filled(50, 80)
        if len(buffer) != 50:
            return f"after 80 transitions into a buffer of capacity 50, len() is {len(buffer)}, expected 50"
        seen = set()
        for _ in range(20):
            seen.update(np.asarray(buffer.sample(50).rewards).astype(int).tolist())
        if min(seen) < 31:
            return (f"transition {min(seen)} was sampled, but only the newest 50 (31 to 80) should be left:"
                    " a full buffer must overwrite its oldest entries")
        if len(seen) < 40:
            return f"sampling 1000 times from 50 stored transitions found only {len(seen)} different ones"
        return None

    def filling() -> str | None:
        buffer = filled(100, 40)
        rewards = np.concatenate([np.asarray(buffer.sample(40).rewards) for _ in range(50)])
        if (rewards == 0).any():
            return ("a buffer holding 40 of its 100 rows sampled an empty row: while it fills, draw rows"
                    " only from the len() rows that hold transitions, not from the whole capacity")
        if len(set(rewards.astype(int).tolist())) < 35:
            return "sampling 2000 times from 40 stored transitions missed some: draw uniformly from all of them"
        draws = [len(set(np.asarray(buffer.sample(40).rewards).astype(int).tolist())) for _ in range(10)]
        if min(draws) == 40:  # with replacement, 40 draws from 40 rows repeat some (all differ once in 10^16)
            return ("sample(40) from 40 rows drew every row once, ten times: that is drawing without replacement;"
                    " a minibatch's rows are drawn with it, each independently of the others")
        return None

    def batch_shape() -> str | None:
        batch = filled(100, 100).sample(32)
        for name, shape in (("obs", (32, 3)), ("actions", (32, 2)), ("rewards", (32,)),
                            ("next_obs", (32, 3)), ("terminated", (32,)), ("discounts", (32,))):
            value = getattr(batch, name, None)
            if not isinstance(value, torch.Tensor):
                return f"sample(32).{name} should be a torch tensor, got {type(value).__name__}"
            if tuple(value.shape) != shape or value.dtype != torch.float32:
                return f"sample(32).{name} should be float32 of shape {shape}, got {value.dtype} {tuple(value.shape)}"
        if not torch.equal(batch.obs[:, 0], batch.rewards) or not torch.equal(batch.next_obs[:, 0], batch.rewards + 0.5):
            return "the fields of one sampled row come from different transitions: use one index for all"
        return None

    def too_many() -> str | None:
        try:
            filled(100, 20).sample(21)
        except ValueError:
            return None
        return "sample(21) from a buffer holding 20 should raise ValueError"

    def seeded() -> str | None:
        a, b = filled(100, 100, seed=7).sample(16), filled(100, 100, seed=7).sample(16)
        if not torch.equal(a.rewards, b.rewards):
            return ("two buffers with the same seed sampled differently: draw the rows with self.rng, the generator"
                    " __init__ made from the seed")
        return None

    _exercise("check_replay_buffer", [("counting", counts), ("sampling while it fills", filling),
                                      ("wrapping around", wraps), ("the sampled batch", batch_shape),
                                      ("sampling too many", too_many), ("seeding", seeded)], buffer_class,
              (ReplayBuffer,), "write the ring buffer yourself")


def check_ou_step(ou_step: Callable) -> None:
    """Check a learner's `ou_step(state, mu, theta, sigma, rng) -> new_state`, one step of notebook
    03's OU process for every entry of `state`, its noise drawn from `rng`. Raises AssertionError
    saying what is wrong.
    """
    def pull() -> str | None:
        state = np.array([[1.0, -2.0], [0.5, 0.0]])
        got = np.asarray(ou_step(state.copy(), 0.0, 0.15, 0.0, np.random.default_rng(0)))
        want = state + 0.15 * (0.0 - state)
        if got.shape != state.shape:
            return f"the new state has shape {got.shape}, expected the state's shape {state.shape}"
        if not np.allclose(got, want):
            return (f"with sigma = 0 (no noise) the step from {state.tolist()} should be {want.tolist()}, got"
                    f" {np.round(got, 3).tolist()}: the noise, scaled by sigma, vanishes, and a step only pulls the"
                    " state toward mu, by theta of the way")
        return None

    def toward_mu() -> str | None:
        got = float(np.asarray(ou_step(np.array([0.0]), 2.0, 0.5, 0.0, np.random.default_rng(0)))[0])
        return None if np.isclose(got, 1.0) else f"from 0 toward mu = 2 with theta 0.5 the state should be 1, got {got}"

    def statistics() -> str | None:
        rng = np.random.default_rng(1)
        state = np.zeros((20, 4))
        samples = []
        for _ in range(3000):
            state = np.asarray(ou_step(state, 0.0, 0.15, 0.2, rng), dtype=float)
            samples.append(state.copy())
        samples = np.array(samples[300:])
        if abs(samples.mean()) > 0.05:
            return (f"the noise drifts: its long-run mean is {samples.mean():.2f}, not 0, so every step kicks the"
                    " same way on average, as the course code's uniform draws in [0, 1) did")
        spread, want = samples.std(), 0.2 / math.sqrt(1 - 0.85**2)
        if not 0.85 * want < spread < 1.15 * want:
            return f"the long-run spread is {spread:.3f}, expected about {want:.3f}: are the draws standard normal?"
        corr = np.corrcoef(samples.reshape(len(samples), -1).T)[~np.eye(80, dtype=bool)]
        if np.abs(corr).max() > 0.3:
            return "different arms or actions move together: draw an independent number for every entry"
        return None

    def fresh() -> str | None:
        rng, state = np.random.default_rng(3), np.zeros((20, 4))
        first, second = (np.asarray(ou_step(state.copy(), 0.0, 0.15, 0.2, rng)) for _ in range(2))
        if np.array_equal(first, second):
            return ("two calls with one generator gave the same noise: draw new numbers from `rng` on every call"
                    " (a generator made inside the step repeats the same numbers)")
        return None

    def from_rng() -> str | None:
        state = np.linspace(-1, 1, 80).reshape(20, 4)
        got = [np.asarray(ou_step(state.copy(), 0.0, 0.15, 0.2, np.random.default_rng(5))) for _ in range(2)]
        if not np.array_equal(got[0], got[1]):
            return ("two calls with generators of the same seed gave different noise: draw from the `rng`"
                    " you are given (np.random's global functions ignore it)")
        want = state + 0.15 * (0.0 - state) + 0.2 * np.random.default_rng(5).standard_normal(state.shape)
        if not np.allclose(got[0], want):
            return ("the noise is not the `rng`'s standard normal draws, one per entry of the state in its"
                    " order: a generator of the same seed gave other numbers")
        return None

    _exercise("check_ou_step", [("the pull toward mu", pull), ("a mu other than 0", toward_mu),
                                ("fresh noise every step", fresh), ("the noise", statistics),
                                ("drawing from rng", from_rng)], ou_step,
              (OUNoise.sample, CourseOUNoise.sample, GaussianNoise.sample), "write the step yourself")


def _n_step_target(r: torch.Tensor, done: torch.Tensor, q: torch.Tensor, gamma, discount_rewards: bool = True,
                   stop_rewards: bool = True, stop_bootstrap: bool = True, bootstrap=None,
                   terminal_reward: bool = True) -> torch.Tensor:
    """`check_td_target`'s reference, the n-step target written out; each keyword, set the other
    way, is one classic mistake (`_TD_TARGET_MISTAKES`)."""
    alive, y = torch.ones(len(q)), torch.zeros(len(q))
    for k in range(r.shape[1]):
        still = alive * (1.0 - done[:, k])
        y = y + ((alive if terminal_reward else still) if stop_rewards else 1.0) * (gamma**k if discount_rewards else 1.0) * r[:, k]
        alive = still
    return y + (alive if stop_bootstrap else 1.0) * (gamma ** r.shape[1] if bootstrap is None else bootstrap) * q


#: Each mistaken target, as `_n_step_target`'s keywords ("gamma": the bootstrap discounted once), and its message.
_TD_TARGET_MISTAKES = [
    (dict(stop_bootstrap=False), "a window that reaches a terminal state must not bootstrap: after the end"
                                 " nothing follows, so the value n steps on belongs to no future of it"),
    (dict(stop_rewards=False), "rewards after an episode's terminal step belong to the next episode, not to"
                               " this transition's return"),
    (dict(discount_rewards=False), "the window's rewards were added undiscounted: reward k is worth gamma^k r_k"),
    (dict(terminal_reward=False), "the reward of the step that ends the episode still counts: it was earned"
                                  " before the end (with n = 1 the terminal transition's y is its reward r, not 0)"),
    ("gamma", "the value n steps on is discounted n times: gamma ** n, not gamma"),
]
_TD_TARGETS = (td_target, _n_step_target)  # the library's TD targets: the TD target's exercise refuses them


def check_td_target(fn: Callable) -> None:
    """Check a learner's n-step TD target `fn(rewards, next_q, terminated, gamma) -> y`, in
    `td_target`'s order.

    rewards and terminated are (B, n) tensors: the n rewards of each transition's window and
    whether each of its steps ended the episode; next_q (B,) is the target networks' value of the
    state n steps on; gamma a number, or a (B,) tensor of each transition's own discount. y (B,) =
    sum over k of gamma^k r_k, counting rewards up to and including the first terminal step, plus
    gamma^n next_q if no step of the window was terminal. With n = 1 it is the one-step target
    r + gamma (1 - terminated) next_q. The checker writes the formula out itself, so that an edit
    of the library cannot change what a learner is graded against. Raises AssertionError saying
    what is wrong.
    """
    per_row = ("a (B,) gamma is one discount per row: row i's reward k is worth gamma[i] ** k. A (B,) tensor"
               " raised to the powers of an (n,) tensor pairs row i with power i, or fails when B and n"
               " differ: the rows' discounts met the window's columns")

    def call(*args) -> tuple[object, Exception | None]:
        """The learner's answer and the error it raised, if any (a blank's NotImplementedError goes on up)."""
        try:
            return fn(*(a.clone() if torch.is_tensor(a) else a for a in args)), None
        except NotImplementedError:
            raise
        except Exception as exc:
            return None, exc

    def right(got, want: torch.Tensor) -> bool:
        return torch.is_tensor(got) and got.shape == want.shape and torch.allclose(got.float(), want)

    def case(r: list, done: list, gamma: float | torch.Tensor, meaning: str) -> Callable[[], str | None]:
        def check() -> str | None:
            rewards, terminated = torch.tensor(r), torch.tensor(done)
            q = torch.tensor([10.0, -4.0, 3.0, 1.0])
            want, hint = _n_step_target(rewards, terminated, q, gamma), f". {per_row}" if torch.is_tensor(gamma) else ""
            got, error = call(rewards, q, terminated, gamma)
            if not right(got, want) and right(call(rewards, terminated, q, gamma)[0], want):
                return (f"{meaning}: the arguments come in td_target's order, (rewards, next_q, terminated, gamma):"
                        " yours reads the second as terminated and the third as next_q")
            if error is not None:  # shown with the learner's own frames, as `_exercise` shows a crash
                raise CheckFailed(f"check_td_target: {meaning}: it raised {type(error).__name__}: {error}{hint}") from error
            if not torch.is_tensor(got):
                return f"{meaning}: return y as a torch tensor of shape (4,), got {type(got).__name__}"
            if tuple(got.shape) != (4,):
                return f"{meaning}: y should have shape (4,), one target per transition, got {tuple(got.shape)}{hint}"
            if right(got, want):
                return None
            for change, message in _TD_TARGET_MISTAKES:
                change = dict(bootstrap=gamma) if change == "gamma" else change
                if right(got, _n_step_target(rewards, terminated, q, gamma, **change)):
                    return f"{meaning}: {message}"
            return f"{meaning}: expected {want.numpy().round(4).tolist()}, got {got.detach().numpy().round(4).tolist()}{hint}"
        return check

    one_step = [[1.0], [0.5], [0.0], [2.0]]
    window = [[1.0, 0.5, 2.0], [0.0, 1.0, 1.0], [0.5, 0.5, 0.5], [2.0, 0.0, 1.0]]
    _exercise("check_td_target", [
        ("one step, nothing terminated", case(one_step, [[0.0]] * 4, 0.9, "n = 1, no terminal state")),
        ("one step, terminal states", case(one_step, [[1.0], [0.0], [1.0], [0.0]], 0.9, "n = 1, transitions 0 and 2 terminal")),
        ("three steps, nothing terminated", case(window, [[0.0] * 3] * 4, 0.9, "n = 3, no terminal state")),
        ("three steps, terminal states", case(window, [[0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 0, 0]], 0.5,
                                              "n = 3, gamma 0.5, terminal states inside the windows")),
        ("one step, each transition's own discount", case(
            one_step, [[0.0], [1.0], [0.0], [0.0]], torch.tensor([0.97, 0.9, 0.5, 0.99]),
            "n = 1, gamma a (4,) tensor of each transition's discount, as the capstone passes it")),
        ("three steps, each transition's own discount", case(
            window, [[0, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 0]], torch.tensor([0.9, 0.5, 0.8, 0.99]),
            "n = 3, gamma a (4,) tensor")),
    ], fn, (*_TD_TARGETS, DDPGAgent), "write the sum yourself")


def check_soft_update(fn: Callable) -> None:
    """Check a learner's `fn(local, target, tau)` against `soft_update`.

    It must move every target parameter to tau * local + (1 - tau) * target, in place, without
    touching the local network and without recording gradients. Raises AssertionError saying what
    is wrong.
    """
    def nets() -> tuple[nn.Module, nn.Module]:
        return Actor(5, 2, hidden=(4,), seed=0), Actor(5, 2, hidden=(4,), seed=1)

    def formula(tau: float) -> Callable[[], str | None]:
        def check() -> str | None:
            local, target = nets()
            before = [p.detach().clone() for p in target.parameters()]
            local_before = [p.detach().clone() for p in local.parameters()]
            try:
                fn(local, target, tau)
            except RuntimeError as exc:
                if "in-place" in str(exc):
                    return ("torch refused an in-place change of a parameter that requires gradients: autograd"
                            " would record the update as part of the network's computation")
                raise
            if any(not torch.equal(p, b) for p, b in zip(local.parameters(), local_before)):
                return "the local network changed: only the target should move (are local and target swapped?)"
            for p, b, l in zip(target.parameters(), before, local.parameters()):
                want = tau * l + (1 - tau) * b
                if torch.allclose(p, (1 - tau) * l + tau * b) and not torch.allclose(p, want):
                    return f"with tau = {tau} the target moved {1 - tau:g} of the way: tau weighs the local network"
                if not torch.allclose(p, want):
                    return f"with tau = {tau} a target parameter should be tau * local + (1 - tau) * target"
            return None
        return check

    def in_place() -> str | None:
        local, target = nets()
        params = list(target.parameters())
        storage = [p.data_ptr() for p in params]
        fn(local, target, 0.5)
        if any(a is not b for a, b in zip(params, target.parameters())) or storage != [p.data_ptr() for p in params]:
            return ("the target's parameters were replaced by new tensors: whatever holds the old ones (the agent's"
                    " list of the tensors it soft-updates) keeps the old values; change the tensors in place")
        if any(p.grad_fn is not None or not p.requires_grad for p in target.parameters()):
            return ("the target's parameters now carry autograd history: the update was recorded as a computation,"
                    " so every later loss would backpropagate through all the updates before it")
        return None

    _exercise("check_soft_update", [("tau = 0.1", formula(0.1)), ("tau = 1 (a copy)", formula(1.0)),
                                    ("tau = 0 (no change)", formula(0.0)), ("in place, no gradients", in_place)], fn,
              (soft_update, hard_update, _polyak, DDPGAgent), "write the formula yourself")


def check_critic_forward(fn: Callable) -> None:
    """Check a learner's `fn(critic, obs, actions) -> q`, the value (B, 1) that a `Critic` of two
    hidden layers computes, written from its parts (`critic.obs_scale`, `critic.hidden`,
    `critic.out`). Raises AssertionError saying what is wrong.
    """
    critic = Critic(5, 2, hidden=(8, 6), obs_scale=np.array([10.0, 10.0, 1.0, 1.0, 5.0]), seed=0)
    with torch.no_grad():
        critic.out.weight.mul_(300.0)  # a trained critic's size: a new one's last layer keeps q near 0
        critic.out.bias.fill_(-0.05)
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.normal(size=(16, 5)) * np.array([10.0, 10.0, 1.0, 1.0, 5.0]), dtype=torch.float32)
    actions = torch.as_tensor(rng.uniform(-1, 1, (16, 2)), dtype=torch.float32)
    first, second = critic.hidden

    def value(scale=True, relu_first=True, join="after", relu_joined=False, last=lambda q: q) -> torch.Tensor:
        with torch.no_grad():
            x = first(obs / critic.obs_scale if scale else obs)
            x = F.relu(x) if relu_first else x
            x = torch.cat([x, actions] if join == "after" else [actions, x], dim=1)
            x = F.relu(x) if relu_joined else x
            return last(critic.out(F.relu(second(x))))

    mistakes = [
        (dict(scale=False), "the observation goes in raw: the first layer was made for it divided by"
                            " critic.obs_scale (notebook 04's inputs of a common size)"),
        (dict(relu_first=False, relu_joined=True), "the ReLU came after the action joined: it belongs to the"
                                                   " first layer's features, and after the join it also cuts"
                                                   " every negative action to 0"),
        (dict(relu_joined=True), "a ReLU after the action joined cuts every negative action to 0: only the"
                                 " first layer's features pass one"),
        (dict(relu_first=False), "the first layer's features pass a ReLU before the action joins them"),
        (dict(join="before"), "the action joined in front of the features: the second layer's weights expect"
                              " the features first and the action after them, so each met the wrong input"),
        (dict(last=F.relu), "Q came out of a ReLU: a value can be negative, so the last layer has no activation"),
        (dict(last=torch.tanh), "Q came out of a tanh: that bounds it to [-1, 1], and a value is any real number"),
    ]
    want = value()

    def forward() -> str | None:
        try:
            q = fn(critic, obs.clone(), actions.clone())
        except RuntimeError as exc:
            if "shapes cannot be multiplied" in str(exc):
                return (f"a layer met an input of the wrong width ({exc}): the first layer takes the"
                        f" observation alone, {critic.hidden[0].in_features} numbers, and the second the first's"
                        f" {critic.hidden[0].out_features} features with the {actions.shape[1]} actions")
            raise
        if not isinstance(q, torch.Tensor):
            return f"return q as a torch tensor of shape (16, 1), got {type(q).__name__}"
        if tuple(q.shape) != (16, 1):
            return f"q should have shape (16, 1), one value a row as the critic returns it, got {tuple(q.shape)}"
        if torch.allclose(q, want, atol=1e-5):
            return None
        for change, message in mistakes:
            if torch.allclose(q, value(**change), atol=1e-5):
                return message
        return "q is not the critic's value, and no classic mistake gives it: compare each layer with the lesson's"

    def gradients() -> str | None:
        critic.zero_grad(set_to_none=True)
        q = fn(critic, obs, actions)
        if not q.requires_grad:
            return "q carries no gradient (detached, or computed without it): the critic's loss could not train it"
        q.sum().backward()
        if any(p.grad is None for p in critic.parameters()):
            return "q must come from the critic's own layers, so that the critic's loss can train them"
        return None

    _exercise("check_critic_forward", [("the value of 16 states and actions", forward),
                                       ("the gradient reaches every layer", gradients)], fn,
              (Critic,), "write the forward pass yourself")


def _loss_exercise_agent(action_l2: float = 0.0, **td3) -> tuple[DDPGAgent, Batch]:
    """A small agent whose target networks differ from its networks, and a batch of 64 transitions
    with some terminal ones and discounts of both gamma^3 and gamma, for the loss checkers; `td3`:
    DDPGConfig's TD3 fields."""
    config = DDPGConfig(actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=64, buffer_size=64, warmup_steps=0,
                        action_l2=action_l2, **td3)
    agent = DDPGAgent(ReacherEnv.observation_size, ReacherEnv.action_size, 4, config, seed=0,
                      obs_scale=OBSERVATION_SCALE)
    other = DDPGAgent(ReacherEnv.observation_size, ReacherEnv.action_size, 4, config, seed=1,
                      obs_scale=OBSERVATION_SCALE)
    hard_update(other.actor_local, agent.actor_target)  # targets that visibly differ from the networks
    for critic, target in zip(other.critics, agent.critic_targets):
        hard_update(critic, target)
    with torch.no_grad():  # and outputs of a trained network's size: a new one's last layer keeps them near 0
        for network in (agent.actor_local, agent.actor_target, *agent.critics, *agent.critic_targets):
            network.out.weight.mul_(200.0)
            network.out.bias.mul_(200.0)
    rng = np.random.default_rng(0)
    size = (64, ReacherEnv.observation_size)
    batch = Batch(torch.as_tensor(rng.normal(size=size) * OBSERVATION_SCALE, dtype=torch.float32),
                  torch.as_tensor(rng.uniform(-1, 1, (64, ReacherEnv.action_size)), dtype=torch.float32),
                  torch.as_tensor(rng.choice([0.0, 0.04, 0.1], 64), dtype=torch.float32),
                  torch.as_tensor(rng.normal(size=size) * OBSERVATION_SCALE, dtype=torch.float32),
                  torch.as_tensor(rng.random(64) < 0.25, dtype=torch.float32),
                  torch.as_tensor(np.where(rng.random(64) < 0.5, config.gamma**3, config.gamma), dtype=torch.float32))
    return agent, batch


def _matching(got: float, want: float, mistakes: list[tuple[float, str]], terms: str) -> str | None:
    """None if `got` is `want`; else the message of the first mistake whose value it is, or else
    the formula's `terms`, to compare one by one."""
    if math.isclose(got, want, rel_tol=1e-4, abs_tol=1e-9):
        return None
    for wrong, message in mistakes:
        if math.isclose(got, wrong, rel_tol=1e-4, abs_tol=1e-9):
            return message
    return f"expected {want:.6g} on the checker's batch, got {got:.6g}, which no classic mistake gives: check {terms}"


def _parameters_changed(modules: list[nn.Module], before: list[torch.Tensor]) -> bool:
    return any(not torch.equal(p, b) for p, b in zip([p for m in modules for p in m.parameters()], before))


def _snapshot(modules: list[nn.Module]) -> list[torch.Tensor]:
    return [p.detach().clone() for m in modules for p in m.parameters()]


def check_critic_loss(fn: Callable) -> None:
    """Check a learner's `fn(agent, batch) -> loss`, the critic's loss, on a real batch.

    loss = mean over the batch of (Q(s, a) - y)^2 with y = r + discount * (1 - terminated) *
    Q'(s', mu'(s')) from the target networks (`agent.critic_targets[0]`, `agent.actor_target`),
    without gradient, and each transition's own discount (`batch.discounts`). The reference is
    written out here, not taken from `DDPGAgent.critic_loss`. Raises AssertionError saying what is wrong.
    """
    agent, batch = _loss_exercise_agent()
    critic, target_critic, actor, target_actor = agent.critics[0], agent.critic_targets[0], agent.actor_local, agent.actor_target
    obs, actions, rewards, next_obs, terminated, discounts = batch

    def loss_with(critic_next, actor_next, discount, done=terminated, mean=True, broadcast=False,
                  terminal_reward=True) -> float:
        with torch.no_grad():
            y = rewards + discount * (1 - done) * critic_next(next_obs, actor_next(next_obs)).squeeze(1)
            if not terminal_reward:
                y = (1 - done) * (rewards + discount * critic_next(next_obs, actor_next(next_obs)).squeeze(1))
            q = critic(obs, actions)
            error = (q - y if broadcast else q.squeeze(1) - y) ** 2  # (B, 1) - (B,) is (B, B)
            return float(error.mean() if mean else error.sum())

    gamma, n = agent.config.gamma, agent.config.n_step
    mistakes = [
        (loss_with(critic, actor, discounts), "y must come from the target networks (agent.critic_targets[0] and"
                                              " agent.actor_target), which change slowly, not from the networks being trained"),
        (loss_with(target_critic, actor, discounts), "the next action in y came from the actor being trained: y is the target networks' estimate,"
                                                     " its next action the target actor's, which changes slowly"),
        (loss_with(target_critic, target_actor, discounts, done=torch.zeros_like(terminated)),
         "a terminal transition bootstrapped: after a terminal state nothing follows, so its y is its reward alone"),
        (loss_with(target_critic, target_actor, discounts, done=1 - terminated),
         "bootstrapping is switched the wrong way: the terminal transitions bootstrapped and the others did not"),
        (loss_with(target_critic, target_actor, gamma), "use each transition's own discount, batch.discounts (gamma**3"
                                                        " for a 3-step transition), not gamma"),
        (loss_with(target_critic, target_actor, gamma**n), "use each transition's own discount, batch.discounts, not"
                                                           " gamma ** n_step for all"),
        (loss_with(target_critic, target_actor, discounts, mean=False), "average the squared errors over the batch (mean, not sum)"),
        (loss_with(target_critic, target_actor, discounts, broadcast=True),
         "shapes: the critic returns Q(s, a) of shape (B, 1) and y has shape (B,), and (B, 1) - (B,) broadcasts"
         " to (B, B), every Q against every transition's target: the mean of B * B squared errors, B - 1 of"
         " every B of them wrong"),
        (loss_with(target_critic, target_actor, discounts, terminal_reward=False),
         "the reward of the step that ends the episode still counts: y = r + discount (1 - terminated) Q',"
         " not (1 - terminated) (r + discount Q')"),
    ]
    want = loss_with(target_critic, target_actor, discounts)
    networks = [critic, target_critic, actor, target_actor]

    def value() -> str | None:
        before = _snapshot(networks)
        loss = fn(agent, batch)
        if not isinstance(loss, torch.Tensor) or loss.dim() != 0:
            return f"return the loss as a scalar tensor (a 0-dimensional torch tensor), got {type(loss).__name__}" \
                   + (f" of shape {tuple(loss.shape)}" if isinstance(loss, torch.Tensor) else "")
        if _parameters_changed(networks, before):
            return "computing the loss changed the networks' weights: return the loss, `learn` does the optimiser's step"
        return _matching(float(loss.detach()), want, mistakes,
                         "each term against the formula: Q(s, a) of the critic being trained on the stored actions,"
                         " squeezed to (B,); y from the target networks with each transition's discount and"
                         " (1 - terminated), without gradient; the mean of the squared differences")

    def gradients() -> str | None:
        for m in networks:
            m.zero_grad(set_to_none=True)
        fn(agent, batch).backward()
        if any(p.grad is not None for m in (target_critic, target_actor) for p in m.parameters()):
            return ("the loss sends gradients into the target networks: y is a fixed label, and a gradient through"
                    " it would move the critic's own target")
        if any(p.grad is None for p in critic.parameters()):
            return "no gradient reaches the critic being trained: its Q(s, a) of the stored actions is what the loss fits"
        for m in networks:
            m.zero_grad(set_to_none=True)
        return None

    _exercise("check_critic_loss", [("the loss on a real batch", value), ("where the gradients go", gradients)], fn,
              (DDPGAgent, *_LIBRARY_UPDATE), "write the loss yourself")


def check_actor_loss(fn: Callable) -> None:
    """Check a learner's `fn(agent, batch) -> loss`, the actor's loss, on a real batch.

    loss = -mean over the batch of Q(s, mu(s)), the critic (`agent.critics[0]`) valuing the actor's
    (`agent.actor_local`) own actions, plus `agent.config.action_l2` * mean(mu(s)**2): minimising
    it climbs the deterministic policy gradient, while the penalty keeps the actions off +-1, where
    tanh passes almost none of dQ/da. Tried on an agent with action_l2 = 0 (plain DDPG) and on one
    with the default. The reference is written out here. Raises AssertionError saying what is wrong.
    """
    def loss_on(agent: DDPGAgent, batch: Batch) -> Callable[[], str | None]:
        critic, target_critic, actor, target_actor = (agent.critics[0], agent.critic_targets[0], agent.actor_local,
                                                      agent.actor_target)
        weight = agent.config.action_l2

        def loss_of(q_net, policy, sign=-1.0, mean=True, penalty=1.0) -> float:
            with torch.no_grad():
                actions = policy(batch.obs)
                q = q_net(batch.obs, actions).squeeze(1)
                return float(sign * (q.mean() if mean else q.sum()) + penalty * weight * (actions ** 2).mean())

        want = loss_of(critic, actor)
        with torch.no_grad():
            with_batch_actions = float(-critic(batch.obs, batch.actions).mean() + weight * (batch.actions ** 2).mean())
        mistakes = [
            (loss_of(critic, actor, sign=1.0), "the sign: the actor should maximise Q, so its loss is -Q(s, mu(s))"),
            (with_batch_actions, "the critic valued the batch's stored actions: the actor is judged by its own actions,"
                                 " which the gradient flows back through"),
            (loss_of(target_critic, actor), "the actor learns from the critic being trained, agent.critics[0], not its target"),
            (loss_of(critic, target_actor), "the loss must be of the actor being trained, agent.actor_local, not its target"),
            (loss_of(critic, actor, mean=False), "average over the batch (mean, not sum)"),
            (loss_of(critic, actor, penalty=0.0), f"this agent has agent.config.action_l2 = {weight:g}: the loss lacks the"
             " penalty on the actions' size, which keeps them off +-1, where tanh passes almost none of the"
             " critic's gradient"),
            (loss_of(critic, actor, penalty=-1.0), "the penalty was subtracted from the loss: minimised, it then pushes"
             " the actions toward +-1 instead of away from them"),
            (loss_of(critic, actor, penalty=float(batch.actions.shape[1])),
             "the penalty was summed over each action's 4 entries: as a mean over the batch and the entries it"
             " is 4 times weaker, the weight action_l2 is for"),
        ]
        networks = [critic, target_critic, actor, target_actor]

        def value() -> str | None:
            critics_before = _snapshot([critic, target_critic])
            for m in networks:
                m.zero_grad(set_to_none=True)
            loss = fn(agent, batch)
            if not isinstance(loss, torch.Tensor) or loss.dim() != 0:
                return f"return the loss as a scalar tensor (a 0-dimensional torch tensor), got {type(loss).__name__}"
            if _parameters_changed([critic, target_critic], critics_before):
                return ("the critic's weights changed while computing the actor's loss: an optimiser was stepped"
                        " on it. Return the loss; `learn` steps the actor's optimiser alone")
            if any(p.grad is not None for m in (critic, target_critic) for p in m.parameters()):
                return ("the actor's loss sent gradients into the critic (backward() was called on it): return the"
                        " loss and let `learn` take gradients for the actor's weights only")
            return _matching(float(loss.detach()), want, mistakes,
                             "each term against the formula: the actor's own actions for the batch's states; the"
                             " trained critic's Q of them; minus its mean, plus action_l2 times the mean of the"
                             " squared actions")
        return value

    plain_agent, batch = _loss_exercise_agent()
    penalised_agent, _ = _loss_exercise_agent(action_l2=DDPGConfig().action_l2)

    def gradients() -> str | None:
        loss = fn(plain_agent, batch)
        grads = torch.autograd.grad(loss, list(plain_agent.actor_local.parameters()), allow_unused=True)
        if any(g is None for g in grads):
            return "no gradient reaches the actor's weights: the loss must be computed through the actor's own actions"
        return None

    _exercise("check_actor_loss", [("the loss of plain DDPG (action_l2 = 0)", loss_on(plain_agent, batch)),
                                   ("the loss with the penalty on the actions", loss_on(penalised_agent, batch)),
                                   ("the actor's gradient", gradients)], fn,
              (DDPGAgent, *_LIBRARY_UPDATE), "write the loss yourself")


# -- `check_learn`: the DDPG update, and the classic mistakes in it, each by name -----------------


# The reference is the agent's own update, `DDPGAgent.learn`; each mistake changes one of its steps.


def _unzeroed(optimizer: torch.optim.Optimizer) -> None:
    """`optimizer` no longer zeroes its gradients: backward() then adds to those it holds."""
    optimizer.zero_grad = lambda set_to_none=True: None


def _critic_not_zeroed(agent: DDPGAgent, batch: Batch) -> None:
    _unzeroed(agent.critic_optimizer)
    agent.learn(batch)


def _actor_not_zeroed(agent: DDPGAgent, batch: Batch) -> None:
    _unzeroed(agent.actor_optimizer)
    agent.learn(batch)


def _critic_not_clipped(agent: DDPGAgent, batch: Batch) -> None:
    agent.config = dataclasses.replace(agent.config, grad_clip=None)
    agent.learn(batch)


def _both_losses_in_one_backward(agent: DDPGAgent, batch: Batch) -> None:
    agent.actor_optimizer.zero_grad()
    agent.step_critic(agent.critic_loss(batch) + agent.actor_loss(batch))  # the actor's gradient reaches both
    agent.actor_optimizer.step()
    agent.update_targets()


def _actor_step_steps_the_critic(agent: DDPGAgent, batch: Batch) -> None:
    agent.learn_critic(batch)
    agent.actor_optimizer.zero_grad()
    agent.actor_loss(batch).backward()  # into the critic's gradients too
    agent.actor_optimizer.step()
    agent.critic_optimizer.step()
    agent.update_targets()


def _targets_first(agent: DDPGAgent, batch: Batch) -> None:
    agent.update_targets()
    agent.learn_critic(batch)
    agent.learn_actor(batch)


def _actor_first(agent: DDPGAgent, batch: Batch) -> None:
    agent.learn_actor(batch)
    agent.learn_critic(batch)
    agent.update_targets()


def _targets_left_behind(agent: DDPGAgent, batch: Batch) -> None:
    agent.learn_critic(batch)
    agent.learn_actor(batch)


#: Each mistaken update, and what `check_learn` says when a learner's update leaves the same weights.
_LEARN_MISTAKES = [
    (_critic_not_zeroed, "the critic's optimiser was not zeroed: backward() adds to the gradients already held,"
                         " so the last update's gradient was added to this one's"),
    (_actor_not_zeroed, "the actor's optimiser was not zeroed: backward() adds to the gradients already held,"
                        " so the last update's gradient was added to this one's"),
    (_both_losses_in_one_backward, "the actor's loss stepped the critic: one backward() of both losses gave the"
                                   " critic the actor's gradient too, which pushes Q up wherever the actor goes"),
    (_actor_step_steps_the_critic, "the actor's loss stepped the critic: the actor's backward() leaves gradients"
                                   " in the critic too, and a critic step after it follows them"),
    (_targets_first, "the targets moved before the networks learned: they followed the weights of before this"
                     " update, one update behind"),
    (_actor_first, "the actor stepped before the critic: it climbed the critic of before this update; the DDPG"
                   " paper steps the critic first and the actor on the updated one"),
    (_critic_not_clipped, "the critic's gradient was not clipped: its norm went into the step unbounded, where"
                          " the update bounds it by agent.config.grad_clip"),
    (_targets_left_behind, "the targets did not move: without the soft update they keep their first weights, and"
                           " the TD target with them"),
]
#: The library's learning outside the agent (the mistakes, the overlapped loop's head start) and its
#: training loops: an update exercise refuses them
_LIBRARY_UPDATE = (*(mistake for mistake, _ in _LEARN_MISTAKES), HeadStart, train, _train_episode)


def _agent_methods_but(*allowed) -> frozenset:
    """The code of every DDPGAgent method but `allowed`: what an exercise that lets the learner
    call those parts of the agent refuses."""
    return _code_objects(DDPGAgent) - _code_objects(*allowed)


def _learning_networks(agent: DDPGAgent) -> list[nn.Module]:
    return [agent.critics[0], agent.actor_local, agent.critic_targets[0], agent.actor_target]


def _weights(agent: DDPGAgent) -> list[torch.Tensor]:
    return [p.detach().clone() for m in _learning_networks(agent) for p in m.parameters()]


def _copy_with_gradients(agent: DDPGAgent) -> DDPGAgent:
    """A deep copy of `agent` to update once; deepcopy drops a Parameter's .grad, so they are copied too."""
    copied = copy.deepcopy(agent)
    for mine, theirs in zip([p for m in _learning_networks(copied) for p in m.parameters()],
                            [p for m in _learning_networks(agent) for p in m.parameters()]):
        mine.grad = None if theirs.grad is None else theirs.grad.clone()
    return copied


def _same_weights(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.allclose(x, y, rtol=1e-4, atol=1e-7) for x, y in zip(a, b))


def _differing_networks(agent: DDPGAgent, got: list[torch.Tensor], want: list[torch.Tensor]) -> str:
    """Which of the four networks' weights in `got` (as `_weights` lists them) differ from `want`'s,
    in words: 'the actor and the actor's target are'."""
    names = ("the critic", "the actor", "the critic's target", "the actor's target")
    sizes = [len(list(m.parameters())) for m in _learning_networks(agent)]
    starts = np.cumsum([0, *sizes])
    differ = [name for name, a, b in zip(names, starts, starts[1:]) if not _same_weights(got[a:b], want[a:b])]
    return (" and ".join(differ) or "the weights") + (" is" if len(differ) == 1 else " are")


def _check_update(name: str, update: Callable, answer: Callable, library: tuple, returns: str) -> None:
    """The update checkers' shared check: `update(agent, batch)` runs the learner's `answer` on a
    real batch of an agent that has learned before (its optimisers hold state and its weights the
    last update's gradients, as in training) and returns its losses as a dict, or None when
    `answer` returned something else than `returns` says; the weights it leaves are compared with
    DDPG's update and with each classic mistake's."""
    agent, batch = _loss_exercise_agent()
    agent.learn(batch)  # an update before: Adam's state and the weights' .grad as training leaves them

    def after(step: Callable) -> list[torch.Tensor]:
        copied = _copy_with_gradients(agent)
        step(copied, batch)
        return _weights(copied)

    def result() -> str | None:
        copied = _copy_with_gradients(agent)
        losses = update(copied, batch)
        if losses is None:
            return f"return {returns}"
        if not all(isinstance(losses[k], (int, float)) and math.isfinite(losses[k]) for k in ("critic_loss",
                                                                                            "actor_loss")):
            return "the losses must be finite Python numbers, not tensors"
        got, want = _weights(copied), after(DDPGAgent.learn)
        if _same_weights(got, want):
            return None
        if _same_weights(got, _weights(agent)):
            return "nothing changed: the update must step the critic, the actor and the targets"
        for mistake, message in _LEARN_MISTAKES:
            if _same_weights(got, after(mistake)):
                return message
        return (f"after your update {_differing_networks(copied, got, want)} not DDPG's update, and no classic"
                " mistake leaves these weights: compare each step with the lesson's, in its order")

    _exercise(name, [("one update on a real batch", result)], answer, library, "write the update yourself")


def check_learn(fn: Callable) -> None:
    """Check a learner's `fn(agent, batch) -> {'critic_loss': float, 'actor_loss': float}`, one
    DDPG update through the agent's parts, on a real batch.

    In order: the critic steps on `agent.critic_loss(batch)` (its optimiser zeroed, the gradient's
    norm clipped to `agent.config.grad_clip`), then the actor on `agent.actor_loss(batch)` of the
    updated critic, stepping the actor's weights alone, then the targets follow
    (`agent.update_targets()`). The classic mistakes are named by the weights they leave; the
    library's own update is refused. Raises AssertionError saying what is wrong.
    """
    def update(agent: DDPGAgent, batch: Batch) -> dict | None:
        losses = fn(agent, batch)
        return losses if isinstance(losses, dict) and {"critic_loss", "actor_loss"} <= set(losses) else None

    _check_update("check_learn", update, fn, (*_LIBRARY_UPDATE, _agent_methods_but(
        DDPGAgent.critic_loss, DDPGAgent.target_values, DDPGAgent.actor_loss, DDPGAgent.update_targets)),
                  "the two losses as numbers in a dict with the keys 'critic_loss' and 'actor_loss'")


def check_ddpg_update(fn: Callable) -> None:
    """Check a learner's DDPG update in plain code, `fn(actor, critic, actor_target, critic_target,
    actor_optimizer, critic_optimizer, batch, tau, action_l2, grad_clip) -> (critic_loss,
    actor_loss)`, written from the four networks and two optimisers alone: it must leave the
    weights `check_learn`'s update leaves, without the agent's losses or soft update and without
    the library's `soft_update` or TD target. Raises AssertionError saying what is wrong.
    """
    def update(agent: DDPGAgent, batch: Batch) -> dict | None:
        c = agent.config
        losses = fn(agent.actor_local, agent.critics[0], agent.actor_target, agent.critic_targets[0],
                    agent.actor_optimizer, agent.critic_optimizer, batch, c.tau, c.action_l2, c.grad_clip)
        return dict(zip(("critic_loss", "actor_loss"), losses)) if isinstance(losses, tuple) and len(losses) == 2 \
            else None

    _check_update("check_ddpg_update", update, fn,
                  (*_LIBRARY_UPDATE, DDPGAgent, soft_update, hard_update, _polyak, *_TD_TARGETS),
                  "the two losses as a pair of numbers, (critic_loss, actor_loss)")


class _RewardTally:
    """`env` as the learner's episode loop sees it, counting the steps and adding up each arm's
    rewards as they pass: the capstone's scores come from the run, not from what the loop returns."""

    def __init__(self, env: ReacherEnv) -> None:
        self.env, self.steps, self.sums = env, 0, np.zeros(env.num_arms)

    def __getattr__(self, name: str):
        return getattr(self.env, name)

    def reset(self, *args, **kwargs):
        self.steps, self.sums = 0, np.zeros(self.env.num_arms)
        return self.env.reset(*args, **kwargs)

    def step(self, actions):
        result = self.env.step(actions)
        self.steps += 1
        self.sums += result[1]
        return result


def check_capstone(env: ReacherEnv, agent: DDPGAgent, run_episode: Callable, td_target: Callable,
                   episodes: int = 10) -> list[float]:
    """Train `agent` for `episodes` episodes of your `run_episode(env, agent) -> score` on `env`,
    and check the capstone; returns the episode scores (mean over arms), as the run paid them.

    The agent's buffer, noise, update (`learn`), critic and actor losses and soft update must be
    your own, and your critic's loss must call `td_target`, your TD target; while the episodes run,
    a call into the library's versions of those pieces, or of its training loop, is refused. Each
    episode must run to the time limit and return the mean over arms of their summed rewards; no
    transition may be stored as terminal (the Reacher never ends early: a terminal one is the time
    limit mistaken for the end of the world); and the agent must learn: its last two episodes'
    mean above 3 and three times its first two's (random actions score 0.1). Raises AssertionError
    saying what is wrong.
    """
    episodes = _check_positive_int(episodes, "episodes", 6)
    scores: list[float] = []
    refused = (ReplayBuffer, OUNoise.sample, CourseOUNoise.sample, GaussianNoise.sample, *_TD_TARGETS,
               soft_update, hard_update, _polyak, *_LIBRARY_UPDATE, DDPGAgent.learn, DDPGAgent.learn_critic,
               DDPGAgent.critic_loss, DDPGAgent.step_critic, DDPGAgent.learn_actor, DDPGAgent.actor_loss,
               DDPGAgent.update_targets, rollout, evaluate)

    def yours() -> str | None:
        if _library_own(type(agent.buffer)) is not None:
            return f"agent.buffer is a {type(agent.buffer).__name__}, the library's or built on it: make it your own"
        if _library_own(type(agent.noise).sample) is not None:
            return f"agent.noise samples with the library's {type(agent.noise).sample.__qualname__}: use your OU step"
        for method in ("learn", "critic_loss", "actor_loss", "update_targets"):
            if _library_own(getattr(type(agent), method)) is not None:
                return f"{type(agent).__name__}.{method} is still the library's: override it with yours"
        if _library_own(td_target) is not None:
            return f"td_target is `reacher_lib`'s own {td_target.__qualname__}: pass yours"
        return None

    def the_run() -> str | None:
        if not callable(td_target) or not hasattr(td_target, "__code__"):
            return "pass your TD target function itself, as the cell does"
        tally = _RewardTally(env)
        with _Refusing(_code_objects(*refused), counted=_code_objects(td_target)) as watch:
            for episode in range(1, episodes + 1):
                score = run_episode(tally, agent)
                if tally.steps != env.max_steps:
                    return (f"episode {episode} took {tally.steps} steps; an episode lasts until the time limit"
                            f" truncates it, {env.max_steps} steps")
                if np.ndim(score) != 0 or not isinstance(score, (int, float, np.number)):
                    return (f"episode {episode}: run_episode returned {type(score).__name__} of shape"
                            f" {np.shape(score)}; the score is one number, the mean over the arms")
                paid = float(tally.sums.mean())
                if not math.isclose(float(score), paid, rel_tol=1e-5, abs_tol=1e-6):
                    return (f"episode {episode}: run_episode returned {float(score):.4f}, but the arms' rewards in it"
                            f" add up to {paid:.4f} on average: the score is the mean over arms of each arm's sum")
                scores.append(paid)
                print(f"episode {episode:2d}: score {paid:.2f}  ({agent.updates:,} updates so far)")
        if watch.refused:  # the learner's code caught the refusal
            raise _LibraryCalled(watch.refused)
        if not watch.calls and agent.updates:
            return (f"{type(agent).__name__}.critic_loss never called {td_target.__name__}: y is the TD target,"
                    " and the capstone computes it with yours")
        return None

    def never_terminal() -> str | None:
        stored = np.asarray(getattr(agent.buffer, "terminated", np.zeros(0)))[:len(agent.buffer)]
        if len(agent.buffer) == 0:
            return "the buffer is empty: the loop never gave the agent its transitions (agent.step)"
        if stored.any():
            return (f"{int(stored.sum())} transitions were stored as terminal, but no Reacher episode ends early:"
                    " the time limit is not a terminal state (notebook 02)")
        return None

    def learned() -> str | None:
        first, last = np.mean(scores[:2]), np.mean(scores[-2:])
        if not (last > 3.0 and last > 3.0 * first):
            return (f"the last two episodes scored {last:.2f} on average, the first two {first:.2f}: it did not"
                    " learn yet. Check each piece with its checker again")
        return None

    _exercise("check_capstone", [("the pieces are yours", yours), ("the run", the_run),
                                 ("no terminal transitions", never_terminal), ("it learned", learned)], run_episode,
              write="write your own")
    return scores


def check_td3_target(fn: Callable) -> None:
    """Check a learner's `fn(agent, batch, noise) -> y`, TD3's target, on a real batch.

    y = r + discount * (1 - terminated) * min(Q'1(s', a'), Q'2(s', a')), both from
    `agent.critic_targets`, a' = clip(mu'(s') + clip(noise * target_noise, +-target_noise_clip), -1, 1)
    with mu' `agent.actor_target` and `noise` the checker's standard normal draw; every tensor (B,),
    without gradient. The checker's agent makes each classic mistake change y: its targets differ
    from its networks, its two critics disagree, its target actor acts at its bounds and its noise
    often reaches the clip. The reference is `DDPGAgent.target_values`. Raises AssertionError
    saying what is wrong.
    """
    agent, batch = _loss_exercise_agent(twin_critics=True, target_noise=0.3, target_noise_clip=0.4)
    with torch.no_grad():  # a target actor near its bounds, where the noise pushes a' past them
        agent.actor_target.out.weight.mul_(5.0)
    noise = torch.randn((len(batch.rewards), agent.action_size), generator=_generator(0))
    c, obs, rewards, terminated, discounts = agent.config, batch.next_obs, batch.rewards, batch.terminated, batch.discounts

    def y_with(critics=agent.critic_targets, actor=agent.actor_target, pick=torch.minimum, scale=c.target_noise,
               clip=c.target_noise_clip, bounds=1.0, discount=discounts, done=terminated) -> torch.Tensor:
        with torch.no_grad():
            a = (actor(obs) + (noise * scale).clamp(-clip, clip)).clamp(-bounds, bounds)
            return rewards + discount * (1 - done) * functools.reduce(pick, [q(obs, a).squeeze(1) for q in critics])

    one = "one target critic's value for both: take the smaller of the two at each transition"
    mistakes = [
        (y_with(pick=torch.maximum), "the larger of the two target critics: TD3 takes the smaller, so that one"
                                     " critic's optimism does not become the other's target"),
        (y_with(critics=agent.critics), "the values came from the critics being trained (agent.critics): y is the"
                                        " target critics' estimate (agent.critic_targets), which changes slowly"),
        (y_with(actor=agent.actor_local), "the next action came from the actor being trained: a' starts from"
                                          " agent.actor_target's action"),
        (y_with(scale=0.0), "no smoothing in a': add the noise, scaled and clipped, to the target actor's action"),
        (y_with(scale=1.0), "the noise is a standard normal draw: scale it by agent.config.target_noise"),
        (y_with(clip=math.inf), "the noise was not clipped: clip it to plus or minus agent.config.target_noise_clip,"
                                " so that a' stays near the target actor's action"),
        (y_with(bounds=math.inf), "a' was left outside [-1, 1]: clip the noisy action to the range an action has"),
        (y_with(critics=agent.critic_targets[:1]), one), (y_with(critics=agent.critic_targets[1:]), one),
        (y_with(done=torch.zeros_like(terminated)), "a terminal transition bootstrapped: its y is its reward alone"),
        (y_with(discount=c.gamma), "use each transition's own discount, batch.discounts, not gamma"),
    ]
    want = agent.target_values(batch, noise)
    networks = [*agent.critics, *agent.critic_targets, agent.actor_local, agent.actor_target]

    def target() -> str | None:
        before, given = _snapshot(networks), noise.clone()
        y = fn(agent, batch, given)
        if not isinstance(y, torch.Tensor) or y.shape != want.shape:
            return (f"return y as a tensor of shape (B,) = {tuple(want.shape)}, got "
                    + (f"shape {tuple(y.shape)}: squeeze the critics' (B, 1)" if isinstance(y, torch.Tensor)
                       else type(y).__name__))
        if not torch.equal(given, noise):
            return "your answer changed `noise` in place: compute with it, and leave it as it came"
        if _parameters_changed(networks, before):
            return "computing y changed the networks' weights: y is read from them, not learned"
        if y.requires_grad:
            return "y carries a gradient: compute it under torch.no_grad(), it is a fixed label for the critics"
        if not torch.allclose(y, fn(agent, batch, noise.clone())):
            return "y changed between two calls with the same noise: use the `noise` given, not a draw of your own"
        if torch.allclose(y, want, rtol=1e-4, atol=1e-6):
            return None
        for wrong, message in mistakes:
            if torch.allclose(y, wrong, rtol=1e-4, atol=1e-6):
                return message
        return ("y is not TD3's target on the checker's batch, and no classic mistake gives it: check each"
                " part against the lesson's, in order")

    _exercise("check_td3_target", [("the target on a real batch", target)], fn, (DDPGAgent, *_LIBRARY_UPDATE,
              *_TD_TARGETS), "write the target yourself")


# ---------------------------------------------------------------------------
# 9. Evaluation, plots and pictures
# ---------------------------------------------------------------------------


def greedy_policy(agent: DDPGAgent) -> Callable[[np.ndarray], np.ndarray]:
    """The agent's actor without exploration noise, as a callable obs -> actions."""
    return lambda obs: agent.act(obs, explore=False)


def measure_overestimation(agent: DDPGAgent, episodes: int = 10, horizon: int = 700, seed: int = EVALUATION_SEED
                           ) -> dict[str, np.ndarray]:
    """How far the agent's critic lies above what its actor collects (Fujimoto et al. 2018, figure 1).

    In each of `episodes` episodes (goals seeded seed, seed + 1, ...) the agent first explores as its
    training left it, with its last noise, for a number of steps drawn uniformly from [0, MAX_STEPS):
    it reaches the kind of state its buffer holds. There the first critic's Q(s, mu(s)) is read for
    every arm; then the actor plays on without noise for `horizon` steps and collects
    sum_k gamma^k r_k, what Q(s, mu(s)) estimates (but for a share gamma^horizon of it, 0.1 % at
    700). Returns {"episode", "start", "arm", "q", "returns"}, arrays of one entry per arm and episode.
    """
    rng, gamma = np.random.default_rng(seed), agent.config.gamma
    found: dict[str, list] = {"episode": [], "start": [], "arm": [], "q": [], "returns": []}
    with ReacherEnv(agent.num_arms, max_steps=MAX_STEPS + _check_positive_int(horizon, "horizon")) as env:
        for episode in range(_check_positive_int(episodes, "episodes")):
            start = int(rng.integers(MAX_STEPS))
            agent.reset()
            obs, _ = env.reset(seed=seed + episode)
            for _ in range(start):
                obs = env.step(agent.act(obs))[0]
            with torch.no_grad():
                q = agent.critics[0](torch.from_numpy(obs), torch.from_numpy(agent.act(obs, explore=False)))
            returns, discount = np.zeros(agent.num_arms), 1.0
            for _ in range(horizon):
                obs, rewards = env.step(agent.act(obs, explore=False))[:2]
                returns += discount * rewards
                discount *= gamma
            for key, value in zip(found, (episode, start, np.arange(agent.num_arms), q.squeeze(1).numpy(), returns)):
                found[key].append(np.broadcast_to(value, (agent.num_arms,)))
    return {key: np.concatenate(values) for key, values in found.items()}


def plot_scores(history: TrainingHistory | ScoreTracker, threshold: float = SOLVE_THRESHOLD, ax=None):
    """Episode scores, their trailing window mean, the solve threshold and the solving episode.

    The window's mean starts at the episode that fills the window (100); before it, a thinner line
    is the mean of the episodes so far, which the solve criterion does not count."""
    import matplotlib.pyplot as plt
    ax = ax or plt.figure(figsize=(8, 4)).gca()
    scores, means = np.asarray(history.episode_scores), np.asarray(history.window_means)
    episodes, full = np.arange(1, len(scores) + 1), history.window - 1  # index of the first full window
    ax.plot(episodes, scores, color="tab:blue", alpha=0.6, label="episode score (mean over arms)")
    if full > 0 and len(means):
        ax.plot(episodes[:full + 1], means[:full + 1], color="tab:orange", lw=1, ls="--",
                label=f"mean so far (fewer than {history.window} episodes)")
    if len(means) > full:
        ax.plot(episodes[full:], means[full:], color="tab:orange", lw=2, marker="o", markevery=[0], ms=5,
                label=f"mean of the last {history.window} episodes")  # the dot: the first full window
    ax.axhline(threshold, color="green", ls="--", label=f"solved: +{threshold:g}")
    if history.solved_at:
        ax.axvline(history.solved_at, color="grey", ls=":", label=f"solved at episode {history.solved_at}")
    ax.set_xlabel("episode")
    ax.set_ylabel("score")
    ax.legend(loc="lower right")
    return ax


def record_episode(env: ReacherEnv, policy: Callable[[np.ndarray], np.ndarray], seed: int | None = None,
                   steps: int | None = None, every: int = 5, width: int = 560, height: int = 320,
                   start: int = 0) -> dict:
    """Run one episode (or its first `steps`); return rendered frames (`env.render`, one each
    `every` steps from step `start`) and, per step, hand and goal positions relative to their
    shoulders, each (steps, num_arms, 3)."""
    every = _check_positive_int(every, "every")
    start = _check_positive_int(start, "start", minimum=0)
    frames, hands, goals, scores = [], [], [], np.zeros(env.num_arms)

    def watched(obs: np.ndarray) -> np.ndarray:  # a picture of what the policy sees, every `every` steps
        if len(hands) >= start and (len(hands) - start) % every == 0:
            frames.append(env.render(width, height))
        return policy(obs)

    L = OBSERVATION_LAYOUT
    for step in rollout(env, watched, seed=seed, steps=steps):
        scores += step.rewards
        hands.append(step.next_obs[:, L["hand_position"]])
        goals.append(step.next_obs[:, L["goal_position"]])
    return {"frames": frames, "hand": np.array(hands), "goal": np.array(goals), "scores": scores}


def save_gif(frames: list[np.ndarray], path: str | os.PathLike, fps: int = 12) -> None:
    """Write frames (RGB uint8 arrays) as an animated GIF, through matplotlib's Pillow writer."""
    import matplotlib.pyplot as plt
    from matplotlib import animation

    if not frames:
        raise ValueError("no frames to save")
    height, width = frames[0].shape[:2]
    fig = plt.figure(figsize=(width / 100, height / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.axis("off")
    image = ax.imshow(frames[0])

    def show(frame):
        image.set_data(frame)
        return (image,)

    animation.FuncAnimation(fig, show, frames=frames, blit=True).save(
        os.fspath(path), writer=animation.PillowWriter(fps=fps))
    plt.close(fig)


def plot_networks(config: DDPGConfig | None = None, obs_size: int = OBSERVATION_SIZE, action_size: int = ACTION_SIZE,
                  ax=None):
    """A picture of the actor and the critic of `config` (the default's if None): their layers and
    sizes, where the action enters the critic, and where each loss's gradient flows. Returns the axes."""
    import matplotlib.pyplot as plt
    config = config or DDPGConfig()
    ax = ax or plt.figure(figsize=(11, 4.4)).gca()
    ax.set_xlim(0, 11)
    ax.set_ylim(0, 4.4)
    ax.axis("off")

    def box(x, y, text, color, width=1.42):
        ax.add_patch(plt.Rectangle((x - width / 2, y - 0.3), width, 0.6, facecolor=color, edgecolor="black", lw=1))
        ax.text(x, y, text, ha="center", va="center", fontsize=7)

    def arrow(x0, y0, x1, y1, **style):
        ax.annotate("", xy=(x1, y1), xytext=(x0, y0), arrowprops=dict(arrowstyle="->", lw=1.2, **style))

    scale = "divided by\nOBSERVATION_SCALE" if config.input_scaling else "raw: not scaled"
    norm = ", batch norm" if config.batch_norm else ""
    a_sizes = [*config.actor_hidden]
    c_first, *c_rest = config.critic_hidden
    actor = [f"observation s\n({obs_size})", scale] + [f"linear {n} + relu{norm if i == 0 else ''}" for i, n in enumerate(a_sizes)] \
        + [f"linear {action_size} + tanh", f"action mu(s)\n({action_size}, in [-1, 1])"]
    critic = [f"observation s\n({obs_size})", scale, f"linear {c_first} + relu{norm}",
              f"join the action\n({c_first} + {action_size} = {c_first + action_size})"] \
        + [f"linear {n} + relu" for n in c_rest] + ["linear 1", "Q(s, a)"]
    for row, (y, layers, color, name) in enumerate(((3.5, actor, "#fde3c8", "actor"), (1.2, critic, "#d6e6f5", "critic"))):
        xs = np.linspace(0.9, 10.1, len(layers))
        ax.text(0.05, y + 0.55, name, fontsize=10, weight="bold")
        for i, (x, text) in enumerate(zip(xs, layers)):
            box(x, y, text, "white" if i in (0, len(layers) - 1) else color)
            if i:
                arrow(xs[i - 1] + 0.71, y, x - 0.71, y)
        if row == 0:
            actor_out = xs[-1]
        else:
            join = xs[3]
    arrow(actor_out, 3.2, join + 0.25, 1.5, color="tab:orange")  # the actor's action into the critic (for its loss)
    ax.text((actor_out + join) / 2 - 0.9, 2.35, "a = mu(s) for the actor's loss;\nthe batch's a for the critic's",
            fontsize=8, color="tab:orange", ha="right")
    ax.text(10.1, 0.45, "critic's loss (Q - y)^2: steps the critic", fontsize=8, color="tab:blue", ha="right")
    ax.text(5.5, 0.1, "actor's loss -Q(s, mu(s)): its gradient flows back through the critic (not stepped) into the"
            " action, then through the actor, whose weights alone step", fontsize=8, color="tab:red", ha="center")
    arrow(join - 0.25, 1.5, actor_out - 0.45, 3.2, color="tab:red", ls="--")
    return ax


def plot_hand_paths(recording: dict, arms: tuple[int, ...] = (0, 1, 2), axes=None):
    """Top views of the hands' paths against their goals' paths, one panel per arm (every goal
    circles its own shoulder on the same radius-8 ring, so on one panel they would lie on each
    other). Returns the axes."""
    import matplotlib.pyplot as plt
    if axes is None:
        _, axes = plt.subplots(1, len(arms), figsize=(3.6 * len(arms), 3.8), squeeze=False)
        axes = axes[0]
    for ax, arm in zip(axes, arms):
        ax.plot(recording["goal"][:, arm, 0], recording["goal"][:, arm, 1], color="tab:red", ls="--", lw=1,
                label="goal")
        ax.plot(recording["hand"][:, arm, 0], recording["hand"][:, arm, 1], color="tab:blue", lw=1.5, label="hand")
        ax.plot(*recording["hand"][0, arm, :2], "o", color="tab:blue", ms=4)  # where the hand starts
        ax.set_aspect("equal")
        ax.set_title(f"arm {arm}")
        ax.set_xlabel("x relative to the shoulder")
    axes[0].set_ylabel("y")
    axes[0].legend(fontsize=8, loc="upper right")
    return axes


# ---------------------------------------------------------------------------
# 10. Using it from other code: the course's UnityEnvironment, and Gymnasium
# ---------------------------------------------------------------------------

BRAIN_NAME = "ReacherBrain"


@dataclass(frozen=True)
class BrainParameters:
    """What the old `env.brains[brain_name]` described: the sizes of one arm's inputs and outputs."""

    brain_name: str = BRAIN_NAME
    vector_observation_space_size: int = ReacherEnv.observation_size
    num_stacked_vector_observations: int = 1
    vector_observation_space_type: str = "continuous"
    vector_action_space_size: int = ReacherEnv.action_size
    vector_action_space_type: str = "continuous"
    vector_action_descriptions: tuple[str, ...] = ("", "", "", "")
    number_visual_observations: int = 0
    camera_resolutions: tuple = ()

    def __str__(self) -> str:
        return (f"Unity brain name: {self.brain_name}\n"
                f"        Number of Visual Observations (per agent): {self.number_visual_observations}\n"
                f"        Vector Observation space type: {self.vector_observation_space_type}\n"
                f"        Vector Observation space size (per agent): {self.vector_observation_space_size}\n"
                f"        Number of stacked Vector Observation: {self.num_stacked_vector_observations}\n"
                f"        Vector Action space type: {self.vector_action_space_type}\n"
                f"        Vector Action space size (per agent): {self.vector_action_space_size}")


@dataclass
class BrainInfo:
    """What the old `env.reset(...)[brain_name]` and `env.step(...)[brain_name]` returned.

    vector_observations (n, 33) float64 (of float32 values, as unityagents gave them); rewards,
    local_done and max_reached are lists with one entry per arm; `max_reached` says the episode
    ended at the time limit (always, here).
    """

    vector_observations: np.ndarray
    rewards: list[float]
    local_done: list[bool]
    max_reached: list[bool]
    agents: list[int]
    previous_vector_actions: np.ndarray


class UnityEnvironment:
    """A drop-in for `unityagents.UnityEnvironment` on the Reacher: change the import, keep the code.

        from reacher_lib import UnityEnvironment   # was: from unityagents import UnityEnvironment
        env = UnityEnvironment(file_name="Reacher.app")   # the file is not needed, and ignored
        brain_name = env.brain_names[0]
        env_info = env.reset(train_mode=True)[brain_name]
        env_info = env.step(actions)[brain_name]   # actions (20, 4), flat (80,), or a list

    It returns what the original returned, entry for entry (`ReacherEnv(observation="original")`):
    Unity's axes (y up, left-handed), quaternions continuous from the rest value (1, -0, -0,
    -4.37e-08), the hand entry the constant (0, 1, 0), the goal speed in the original's sense of
    turning, and it takes actions in the original's sense, so that code and weights written for
    the original run unchanged. The old constructor's arguments are accepted; `seed` seeds the goals. After the episode's 1000th
    step every `local_done` is True; a `step` after that starts a new episode, as Unity's agents
    did, though course loops call `reset` themselves. `num_agents` and `max_steps` are new.
    """

    def __init__(self, file_name: str | None = None, worker_id: int = 0, base_port: int = 5005,
                 curriculum=None, seed: int = 0, docker_training: bool = False, no_graphics: bool = True,
                 *, num_agents: int = NUM_ARMS, max_steps: int = MAX_STEPS) -> None:
        if file_name is not None:
            print(f"reacher_lib: no Unity binary is needed, {file_name!r} is ignored: the Reacher runs in PyBullet")
        if curriculum is not None:
            raise ValueError("curriculum files are not supported: the Reacher has no lessons")
        self._env = ReacherEnv(num_agents, seed=seed, max_steps=max_steps, observation="original")
        self._agents = list(range(num_agents))
        self._previous = np.zeros((num_agents, ReacherEnv.action_size), dtype=np.float32)
        self._ended = True
        self.academy_name = "Academy"
        self.brain_names = [BRAIN_NAME]
        self.external_brain_names = [BRAIN_NAME]
        self.brains = {BRAIN_NAME: BrainParameters()}
        self.number_brains = self.number_external_brains = 1

    @property
    def reacher(self) -> ReacherEnv:
        """The ReacherEnv underneath, for `render()` and the rest of reacher_lib."""
        return self._env

    def reset(self, train_mode: bool = True, config: dict | None = None, lesson=None) -> dict[str, BrainInfo]:
        """Start an episode. `train_mode` is accepted and changes nothing (there is no window to
        slow down for); `config` may set "goal_speed", the largest goal speed in degrees per
        physics step (1.0 by default), as the Reacher's reset parameter did."""
        config = dict(config or {})
        unknown = sorted(set(config) - {"goal_speed"})
        if unknown:
            raise ValueError(f"unsupported reset parameters {unknown}: only 'goal_speed' is reproduced")
        if "goal_speed" in config:
            self._env.goal_speed = config["goal_speed"]  # ReacherEnv checks it
        obs, _ = self._env.reset()
        self._ended = False
        self._previous[:] = 0.0
        n = self._env.num_arms
        return {BRAIN_NAME: self._info(obs, [0.0] * n, [False] * n)}

    def step(self, vector_action=None, memory=None, text_action=None) -> dict[str, BrainInfo]:
        """Apply one action per arm for one step (4 physics steps): (n, 4), flat (n * 4,), a nested
        list, or {brain_name: actions}."""
        if isinstance(vector_action, dict):
            if set(vector_action) != {BRAIN_NAME}:
                raise ValueError(f"actions by brain must be keyed by {BRAIN_NAME!r}, got {sorted(vector_action)}")
            vector_action = vector_action[BRAIN_NAME]
        if memory is not None or text_action is not None:
            raise ValueError("memories and text actions are not supported: the Reacher takes vector actions only")
        n, size = self._env.num_arms, self._env.action_size
        if vector_action is None:
            raise ValueError(f"step needs actions: an array of shape ({n}, {size}) or ({n * size},)")
        try:
            actions = np.asarray(vector_action, dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"actions must be numbers, shaped ({n}, {size}) or ({n * size},): {exc}") from None
        if actions.size != n * size or actions.ndim > 2:
            raise ValueError(f"actions must have shape ({n}, {size}) or ({n * size},), got {actions.shape}")
        actions = actions.reshape(n, size)
        if self._ended:
            self._env.reset()  # Unity's agents started over by themselves after their last step
        obs, reward, terminated, truncated, _ = self._env.step(actions)
        self._previous[:] = actions
        done = terminated | truncated
        self._ended = bool(done.all())
        return {BRAIN_NAME: self._info(obs, reward.tolist(), done.tolist(), truncated.tolist())}

    def _info(self, obs: np.ndarray, rewards: list, done: list, max_reached: list | None = None) -> BrainInfo:
        # unityagents made its arrays from protobuf's float32 values, as float64
        return BrainInfo(obs.astype(np.float64), rewards, done, list(done) if max_reached is None else max_reached,
                         list(self._agents), self._previous.copy())

    def close(self) -> None:
        """Close the environment. Closing twice is harmless."""
        self._env.close()

    def __str__(self) -> str:
        return (f"Unity Academy name: {self.academy_name} (reacher_lib, PyBullet)\n"
                f"        Number of Brains: {self.number_brains}\n"
                f"        Number of External Brains : {self.number_external_brains}\n"
                f"{self.brains[BRAIN_NAME]}")


GYMNASIUM_RENDER_MODES = (None, "rgb_array")  # Gymnasium's wrappers draw pictures; PyBullet's window is ReacherEnv's


class ReacherVectorEnv(gymnasium.vector.VectorEnv):
    """The arms as a Gymnasium vector environment: one sub-environment per arm, stepped together.

    observations (num_envs, 33) float32, actions (num_envs, 4) in [-1, 1], rewards (num_envs,).
    All arms end together after `max_steps` (truncated, never terminated). Autoreset is
    Gymnasium's default, next-step: the `step` after the last one ignores its actions, starts a new
    episode and returns its first observations, zero rewards and no ends.
    """

    metadata = {"autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"],
                "render_fps": STEPS_PER_SECOND}

    def __init__(self, num_envs: int = NUM_ARMS, *, render_mode: str | None = None, goal_radius: float = GOAL_RADIUS,
                 goal_speed: float = GOAL_SPEED, max_steps: int = MAX_STEPS) -> None:
        _check_choice(render_mode, "render_mode", GYMNASIUM_RENDER_MODES)
        self._env = ReacherEnv(num_envs, goal_radius=goal_radius, goal_speed=goal_speed,
                               render_mode=render_mode, max_steps=max_steps)
        self.num_envs = self._env.num_arms
        self.render_mode = render_mode
        self.single_observation_space = _observation_space(self._env.goal_speed)
        self.single_action_space = gymnasium.spaces.Box(-1.0, 1.0, (ReacherEnv.action_size,), np.float32)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self._autoreset = False

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """Start an episode for every arm; an integer `seed` makes it (and the episodes after) repeatable."""
        if seed is not None and not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer or None (one scene holds all arms), got {seed!r}")
        super().reset(seed=seed)
        self._autoreset = False
        return self._env.reset(seed=seed)

    def step(self, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        if self._autoreset:
            obs, info = self._env.reset()
            self._autoreset = False
            ends = np.zeros(self.num_envs, dtype=bool)
            return obs, np.zeros(self.num_envs), ends, ends.copy(), info
        obs, reward, terminated, truncated, info = self._env.step(actions)
        self._autoreset = bool((terminated | truncated).any())  # every arm ends at the same step
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """One picture of all the arms (they share one scene), with render_mode='rgb_array'."""
        return self._env.render() if self.render_mode == "rgb_array" else None

    def close_extras(self, **kwargs) -> None:
        self._env.close()


class ReacherArmEnv(gymnasium.Env):
    """One arm of the Reacher as a `gymnasium.Env`: `gymnasium.make("reacher_lib/Reacher-v2")`.

    observation (33,) float32, action (4,) in [-1, 1], reward 0 to 0.04 per step, truncated after
    `max_steps` (1000) steps, never terminated. For many arms at once use `ReacherVectorEnv` or
    `gymnasium.make_vec("reacher_lib/Reacher-v2", num_envs=20, vectorization_mode="vector_entry_point")`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": STEPS_PER_SECOND}

    def __init__(self, render_mode: str | None = None, *, goal_radius: float = GOAL_RADIUS, goal_speed: float = GOAL_SPEED,
                 max_steps: int = MAX_STEPS) -> None:
        _check_choice(render_mode, "render_mode", GYMNASIUM_RENDER_MODES)
        self.render_mode = render_mode
        self._env = ReacherEnv(1, goal_radius=goal_radius, goal_speed=goal_speed, render_mode=render_mode,
                               max_steps=max_steps)
        self.observation_space = _observation_space(self._env.goal_speed)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (ReacherEnv.action_size,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)  # seeds self.np_random, from which each episode's goal is drawn
        obs, info = self._env.reset(seed=int(self.np_random.integers(2**63)))
        return obs[0], info

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        obs, reward, terminated, truncated, info = self._env.step(action[None])
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), \
            {"goal_distance": float(info["goal_distance"][0])}

    def render(self) -> np.ndarray | None:
        return self._env.render() if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self._env.close()


def _observation_space(goal_speed: float) -> gymnasium.spaces.Box:
    """One arm's observations as a Box: within +-OBSERVATION_BOUND, the goal speed within +-goal_speed."""
    bound = OBSERVATION_BOUND.copy()
    bound[-1] = goal_speed
    return gymnasium.spaces.Box(-bound, bound, dtype=np.float32)


GYMNASIUM_ID = f"reacher_lib/Reacher-v{DYNAMICS_VERSION}"  # Gymnasium's version is the dynamics' version
if GYMNASIUM_ID not in gymnasium.registry:  # importing twice (a notebook's reload) registers once
    gymnasium.register(GYMNASIUM_ID, entry_point="reacher_lib:ReacherArmEnv",
                       vector_entry_point="reacher_lib:ReacherVectorEnv")


# ---------------------------------------------------------------------------
# 11. Where the time goes: the benchmarks behind `python reacher_lib.py bench`
# ---------------------------------------------------------------------------


def benchmark_environment(num_arms: int = NUM_ARMS, steps: int = MAX_STEPS, repeats: int = 5) -> dict:
    """Time `steps` environment steps, and bare PyBullet stepping of the same bodies, in one run.

    The two are timed alternately, `repeats` times each; the times are the best runs (the least
    disturbed by other work on the machine) and the ratio is the median of the repeats' ratios. The
    bare run is what any torque-driven PyBullet simulation of these bodies must do: set the same
    torques and call `stepSimulation`, 4 times per environment step (`ReacherEnv.bare_physics_step`);
    `read_over_bare` adds reading the joints' state after each physics step, which the speed cap
    needs (each body's turn) and the reward too (the hands): the floor under `env_over_bare` here.
    The actions are held fixed and large, so the arms flail against the speed cap throughout.
    """
    with ReacherEnv(num_arms, seed=0, max_steps=steps) as env:
        actions = random_policy(env, seed=0)(None) * 0.5
        torques = MAX_TORQUE * actions

        def run_env() -> None:
            for _ in rollout(env, lambda obs: actions):
                pass

        def run_bare(read_state: bool = False) -> None:
            env.reset()
            for _ in range(steps * PHYSICS_STEPS_PER_STEP):
                env.bare_physics_step(torques, read_state)

        runs = (run_env, run_bare, functools.partial(run_bare, read_state=True))
        times = np.array([[_best_time(run, 1) for run in runs] for _ in range(repeats)])
    env_seconds, bare_seconds, _ = times.min(axis=0)
    return {
        "num_arms": num_arms,
        "steps": steps,
        "env_steps_per_second": steps / env_seconds,
        "arm_steps_per_second": steps * num_arms / env_seconds,
        "episode_seconds": env_seconds * MAX_STEPS / steps,
        "bare_physics_steps_per_second": steps * PHYSICS_STEPS_PER_STEP / bare_seconds,
        "env_over_bare": float(np.median(times[:, 0] / times[:, 1])),
        "read_over_bare": float(np.median(times[:, 2] / times[:, 1])),
    }


def _best_time(fn: Callable[[], None], repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _timed_steps(env: ReacherEnv, agent: DDPGAgent, steps: int) -> dict[str, float]:
    """Seconds spent in physics (env.step), acting, storing and learning over `steps` steps of the
    training loop, starting a new episode when one ends; timed through the environment's
    `step_seconds` and the agent's `learn_seconds`."""
    seconds = dict.fromkeys(("physics", "act", "store", "learn"), 0.0)

    def timed_act(obs: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        actions = agent.act(obs)
        seconds["act"] += time.perf_counter() - start
        return actions

    start, physics, learn = time.perf_counter(), env.step_seconds, agent.learn_seconds
    while steps > 0:
        agent.reset()
        for step in rollout(env, timed_act, steps=min(steps, env.max_steps)):
            agent.step(*step)
            steps -= 1
    seconds["physics"] = env.step_seconds - physics
    seconds["learn"] = agent.learn_seconds - learn
    seconds["store"] = time.perf_counter() - start - seconds["physics"] - seconds["act"] - seconds["learn"]
    return seconds


def benchmark_learner(config: DDPGConfig | None = None, updates: int = 300, repeats: int = 3,
                      threads: int | None = None) -> dict:
    """Learning updates per second and the time of one `act` for 20 arms, at `config` (the default),
    with `threads` torch threads (torch's setting if None)."""
    with _torch_threads(threads or torch.get_num_threads()):
        return _timed_learner(dataclasses.replace(DDPGConfig() if config is None else config, warmup_steps=0),
                              updates, repeats)


def _timed_learner(config: DDPGConfig, updates: int, repeats: int) -> dict:
    """`benchmark_learner`'s measurements (warmup_steps 0: `act` uses the actor)."""
    rng, n, obs_size, action_size = np.random.default_rng(0), NUM_ARMS, ReacherEnv.observation_size, ReacherEnv.action_size
    agent = DDPGAgent(obs_size, action_size, n, config, seed=0, obs_scale=OBSERVATION_SCALE)
    for _ in range(max(1, config.batch_size // n + 1)):
        agent.buffer.add(rng.normal(size=(n, obs_size)), rng.uniform(-1, 1, (n, action_size)),
                         rng.uniform(0, 0.04, n), rng.normal(size=(n, obs_size)), np.zeros(n, dtype=bool), config.gamma)
    batches = [agent.buffer.sample(config.batch_size) for _ in range(updates)]
    update_seconds = _best_time(lambda: [agent.learn(b) for b in batches], repeats) / updates
    obs = rng.normal(size=(n, obs_size)).astype(np.float32)
    act_seconds = _best_time(lambda: [agent.act(obs) for _ in range(1000)], repeats) / 1000
    sample_seconds = _best_time(lambda: [agent.buffer.sample(config.batch_size) for _ in range(1000)], repeats) / 1000
    return {"updates_per_second": 1 / update_seconds, "update_ms": 1e3 * update_seconds,
            "sample_ms": 1e3 * sample_seconds, "act_ms": 1e3 * act_seconds, "torch_threads": torch.get_num_threads()}


def benchmark_training(config: DDPGConfig | None = None, seed: int = 0, max_steps: int = MAX_STEPS) -> dict:
    """The training loop's time split into physics, acting, storing and learning, for the warm-up,
    the first learning episode (the most updates) and a late one (the fewest, once learn_slowdown
    has slowed learning to its floor); and what 100 episodes (the fewest that can solve) cost."""
    config = DDPGConfig() if config is None else config

    def split(seconds: dict[str, float], updates: int) -> dict:
        total = sum(seconds.values())
        return {"episode_seconds": total, **{f"{k}_seconds": v for k, v in seconds.items()},
                "physics_share": seconds["physics"] / total if total else 0.0, "updates": updates}

    episodes = SOLVE_WINDOW  # the fewest that can solve
    slowest = max(range(1, episodes + 1), key=lambda e: (config.learning_interval(e), -e))  # the first with the fewest updates
    with ReacherEnv(NUM_ARMS, seed=seed, max_steps=max_steps) as env:
        agent = DDPGAgent.for_env(env, config, seed=seed)
        warmup_episodes = math.ceil(config.warmup_steps / env.max_steps)
        warmup = split(_timed_steps(env, agent, warmup_episodes * env.max_steps), 0)
        before = agent.updates
        early = split(_timed_steps(env, agent, env.max_steps), agent.updates - before)
        # The late episode: an agent that learns at that episode's interval, from the same buffer.
        late_agent = DDPGAgent.for_env(env, dataclasses.replace(config, learn_every=config.learning_interval(slowest),
                                                                learn_slowdown=None, warmup_steps=0), seed=seed)
        late_agent.buffer = agent.buffer
        late = split(_timed_steps(env, late_agent, env.max_steps), late_agent.updates)
    # the warm-up, then per episode the late one's cost without learning, plus its updates
    per_update = early["learn_seconds"] / max(early["updates"], 1)
    base = late["episode_seconds"] - late["learn_seconds"]
    updates = [env.max_steps // config.learning_interval(e) * config.learn_times
               for e in range(warmup_episodes + 1, episodes + 1)]
    seconds = warmup["episode_seconds"] * warmup_episodes + base * len(updates) + per_update * sum(updates)
    physics = warmup["physics_seconds"] * warmup_episodes + late["physics_seconds"] * len(updates)
    scale = MAX_STEPS / max_steps
    return {"warmup": warmup, "early": early, "late": late, "late_episode": slowest,
            "updates_for_100_episodes": sum(updates), "minutes_for_100_episodes": scale * seconds / 60,
            "physics_share_for_100_episodes": physics / seconds}


@contextlib.contextmanager
def _torch_threads(count: int) -> Iterator[None]:
    saved = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(saved)


def _episode_seconds(env: ReacherEnv, agent: DDPGAgent, overlap: bool) -> float:
    """Wall seconds of an agent's second training episode (act, step, store, learn), in the
    overlapped loop or the sequential one. The first, untimed, does what a run's first does: it
    fills the buffer with an episode's transitions (the agent's warm-up must last it) and starts the
    worker, whose first episode is slower than those after it."""
    with EnvWorker(env) if overlap else contextlib.nullcontext() as worker, _torch_threads(learner_threads(overlap)):
        head_start = HeadStart.for_agent(agent) if overlap else None
        learner, episode = head_start or agent, _training_rollout(env, worker, head_start)
        for _ in range(2):
            start = time.perf_counter()
            learner.reset()
            for step in episode(agent.act):
                learner.step(*step)
        return time.perf_counter() - start


def benchmark_loops(config: DDPGConfig | None = None, seed: int = 0, max_steps: int = MAX_STEPS) -> dict:
    """The overlapped and the sequential training loop side by side, in one run: a warm-up episode
    and a learning episode at each learning interval that `config`'s schedule reaches within 100
    episodes, each timed in both loops, one after the other, after a warm-up episode of its own
    (`_episode_seconds`); and what 100 episodes cost each way."""
    config = DDPGConfig() if config is None else config
    with ReacherEnv(NUM_ARMS, seed=seed, max_steps=max_steps) as env:
        warmup_episodes = math.ceil(config.warmup_steps / env.max_steps)
        schedule = [config.learning_interval(e) for e in range(warmup_episodes + 1, SOLVE_WINDOW + 1)]
        cases = {"warm-up": dataclasses.replace(config, warmup_steps=2 * env.max_steps + 1)}
        for interval in sorted(set(schedule)):
            cases[f"learn every {interval}"] = dataclasses.replace(config, learn_every=interval, learn_slowdown=None,
                                                                   warmup_steps=env.max_steps)
        rows = []
        for name, case in cases.items():
            seconds = {}
            for overlap in (True, False):  # the same agent and arms each way, timed one after the other
                env.reset(seed=seed)
                seconds[overlap] = _episode_seconds(env, DDPGAgent.for_env(env, case, seed=seed), overlap)
            rows.append({"episode": name, "overlapped_seconds": seconds[True], "sequential_seconds": seconds[False],
                         "ratio": seconds[True] / seconds[False]})
        start = time.perf_counter()
        with EnvWorker(env) as worker:
            worker.reset()
        worker_start = time.perf_counter() - start
    cost = {row["episode"]: row for row in rows}
    scale = MAX_STEPS / max_steps
    totals = {}
    for loop in ("overlapped", "sequential"):
        seconds = warmup_episodes * cost["warm-up"][f"{loop}_seconds"] + sum(
            cost[f"learn every {i}"][f"{loop}_seconds"] for i in schedule)
        totals[loop] = scale * seconds + (worker_start if loop == "overlapped" else 0.0)
    return {"episodes": rows, "worker_start_seconds": worker_start,
            "overlapped_minutes_for_100_episodes": totals["overlapped"] / 60,
            "sequential_minutes_for_100_episodes": totals["sequential"] / 60,
            "ratio_for_100_episodes": totals["overlapped"] / totals["sequential"],
            "torch_threads": {"overlapped": learner_threads(True), "sequential": learner_threads(False)}}


SCALING_ARMS = (1, 5, 20, 50, 100)  # the arm counts of `bench`'s scaling table


def benchmark_scaling(arm_counts: tuple[int, ...] = SCALING_ARMS, steps: int = 200) -> list[dict]:
    """The cost of a 1000-step episode for each number of arms: the environment, and the learner
    (acting, storing and the 1000 updates), measured over `steps` steps and scaled up."""
    rows = []
    for n in arm_counts:
        with ReacherEnv(n, seed=0) as env:
            agent = DDPGAgent.for_env(env, DDPGConfig(warmup_steps=0, learn_slowdown=None), seed=0)
            _timed_steps(env, agent, math.ceil(2 * agent.config.batch_size / n) + agent.config.n_step)  # to learn from
            seconds = _timed_steps(env, agent, steps)
        scale = MAX_STEPS / steps
        rows.append({"num_arms": n, "env_episode_seconds": scale * seconds["physics"],
                     "learner_episode_seconds": scale * (seconds["act"] + seconds["store"] + seconds["learn"]),
                     "arm_steps_per_second": steps * n / seconds["physics"]})
    return rows


def plot_scaling(rows: list[dict], ax=None):
    """Seconds per 1000-step episode against the number of arms, environment and learner apart."""
    import matplotlib.pyplot as plt
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 3.6))
    arms = [r["num_arms"] for r in rows]
    ax.plot(arms, [r["env_episode_seconds"] for r in rows], "o-", label="environment (physics and reads)")
    ax.plot(arms, [r["learner_episode_seconds"] for r in rows], "s-", label="learner (act, store, 1000 updates)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(arms, [str(a) for a in arms])
    plain = plt.FuncFormatter(lambda seconds, _: f"{seconds:g}")  # 0.6, 2, 4 rather than 6 x 10^-1
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.set_xlabel("arms")
    ax.set_ylabel("seconds per episode")
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    return ax


# ---------------------------------------------------------------------------
# 12. Exercises for learners: the notebooks with their solutions taken out
# ---------------------------------------------------------------------------

#: nbgrader's markers around each solution in the shipped notebooks (a teacher's nbgrader takes them as they are)
SOLUTION_MARKERS = ("### BEGIN SOLUTION", "### END SOLUTION")
MODULE_FOLDER = os.path.dirname(os.path.abspath(__file__))
NOTEBOOKS = os.path.join(MODULE_FOLDER, "notebooks")
#: How a shipped notebook imports the module, from one folder up; a learner's copy imports its own copy
SHIPPED_IMPORT = 'sys.path.insert(0, "..")'
LEARNER_IMPORT = 'sys.path.insert(0, ".")  # reacher_lib.py lives in this folder'


#: What a written answer's cell says in the learner's copy
ANSWER_STUB = "*Your answer here.*"


#: The learner's folder's front page (the package's README speaks of the clone, its answers included)
LEARNER_README = """# DDPG on the 20-arm Reacher: your course

First install what the notebooks need, once, in a virtual environment of Python 3.11, 3.12 or
3.13, on Linux, macOS or Windows: `pip install -r requirements.txt` (a CPU torch and a pybullet
wheel; the file says which each platform gets).

Then open `00_start_here.ipynb` (`jupyter lab 00_start_here.ipynb`) and go through the notebooks
in order. Each answer you write replaces a `raise NotImplementedError("not written yet: ...")`
that says what to write; the checker in the cell below it says what is right and what is wrong.
A written question's answer goes where it says *Your answer here.*

`reacher_lib.py`, beside the notebooks, is the library they import; `REFERENCE.md` has the task
in full and every command (`python reacher_lib.py train`, `evaluate`, `render`, ...).
"""


def blank_solutions(source: str, markdown: bool = False) -> str:
    """`source` with each solution between SOLUTION_MARKERS replaced by a `raise NotImplementedError`
    that says what to write: the comment line just above the solution's first marker, if any. In a
    markdown cell (`markdown=True`, a written answer) the solution becomes ANSWER_STUB."""
    begin, end = SOLUTION_MARKERS
    lines, out, inside = source.split("\n"), [], False
    for number, line in enumerate(lines, 1):
        if line.strip() == begin:
            if inside:
                raise ValueError(f"line {number}: {begin} inside a solution")
            inside = True
            above = out[-1].strip() if out else ""
            hint = above.lstrip("# ").rstrip() if above.startswith("#") else "this part"
            indent = line[:len(line) - len(line.lstrip())]
            out.append(ANSWER_STUB if markdown else f"{indent}raise NotImplementedError({f'{NOT_WRITTEN}: {hint}'!r})")
        elif line.strip() == end:
            if not inside:
                raise ValueError(f"line {number}: {end} without {begin}")
            inside = False
        elif not inside:
            out.append(line)
    if inside:
        raise ValueError(f"a solution has {begin} but no {end}")
    return "\n".join(out)


def _import_from_here(source: str) -> str:
    """`source` with a shipped notebook's import line (SHIPPED_IMPORT and its comment) made LEARNER_IMPORT."""
    lines = source.split("\n")
    for i, line in enumerate(lines):
        if line.strip().startswith(SHIPPED_IMPORT):
            lines[i] = line[:len(line) - len(line.lstrip())] + LEARNER_IMPORT
    return "\n".join(lines)


#: REFERENCE.md's sections that the learner's copy leaves out: for teachers, and on the package's own tests
NOT_FOR_LEARNERS = ("## For teachers", "## The tests")


def _for_learners(reference: str) -> str:
    """REFERENCE.md's text without its NOT_FOR_LEARNERS sections (each ends at the next "## "
    heading) and without the contents lines that link to them."""
    for heading in NOT_FOR_LEARNERS:
        start = reference.index(heading)
        end = reference.find("\n## ", start + len(heading))
        reference = reference[:start] + ("" if end < 0 else reference[end + 1:])
    anchors = [f"(#{heading[3:].lower().replace(' ', '-')})" for heading in NOT_FOR_LEARNERS]
    return "\n".join(line for line in reference.rstrip("\n").split("\n")
                     if not any(anchor in line for anchor in anchors)) + "\n"


def write_exercises(out: str | os.PathLike, notebooks: str | os.PathLike = NOTEBOOKS) -> list[str]:
    """Write the learner's folder `out`, which runs wherever it is moved, zipped or handed out:
    every notebook of `notebooks`, importing a copy of this reacher_lib.py that lies beside them (with
    requirements.txt, and LEARNER_README as its README.md); in those that hold answers (code, or a
    written question's) the answers are blanked (`blank_solutions`) and the outputs cleared, as
    nbgrader's release clears them, and the others keep their outputs to read; the pictures and
    data the notebooks open (the shipped agent, the GIF, the recorded runs), so that every link
    between them works; and REFERENCE.md without its sections for teachers and maintainers.
    Returns the paths of the notebooks with code exercises."""
    os.makedirs(out, exist_ok=True)
    written = []
    for name in sorted(os.listdir(notebooks)):
        source_path = os.path.join(notebooks, name)
        if name.startswith(".") or name in ("__pycache__", "runs"):  # runs/: what running the notebooks wrote
            continue
        if name == "REFERENCE.md":  # the learner's reference, without the teachers' and maintainers' sections
            with open(source_path) as f, open(os.path.join(out, name), "w") as copy:
                copy.write(_for_learners(f.read()))
            continue
        if not name.endswith(".ipynb"):  # the notebooks' pictures and data
            if os.path.isdir(source_path):
                shutil.copytree(source_path, os.path.join(out, name), dirs_exist_ok=True)
            else:
                shutil.copy2(source_path, out)
            continue
        with open(source_path) as f:
            notebook = json.load(f)
        cells = notebook["cells"]
        answers = [cell["cell_type"] for cell in cells if SOLUTION_MARKERS[0] in "".join(cell["source"])]
        exercises = "code" in answers
        for cell in cells:
            source = "".join(cell["source"])
            if cell["cell_type"] == "markdown" and SOLUTION_MARKERS[0] in source:  # a written question's answer
                cell["source"] = blank_solutions(source, markdown=True).splitlines(keepends=True)
            if cell["cell_type"] != "code":
                continue
            if answers:  # a question may ask to predict what the outputs show: they come after it
                source = blank_solutions(source)
                cell["outputs"], cell["execution_count"] = [], None
            cell["source"] = _import_from_here(source).splitlines(keepends=True)
        path = os.path.join(out, name)
        with open(path, "w") as f:
            json.dump(notebook, f, indent=1, ensure_ascii=False)
            f.write("\n")
        if exercises:
            written.append(path)
    shutil.copyfile(os.path.abspath(__file__), os.path.join(out, "reacher_lib.py"))  # the name the notebooks import
    if os.path.isfile(os.path.join(MODULE_FOLDER, "requirements.txt")):  # what to install
        shutil.copy2(os.path.join(MODULE_FOLDER, "requirements.txt"), out)
    with open(os.path.join(out, "README.md"), "w") as f:
        f.write(LEARNER_README)
    return written


# ---------------------------------------------------------------------------
# 13. The command line
# ---------------------------------------------------------------------------


#: The trained agent shipped with the package (see notebooks/trained_agent.md for how it was made);
#: a learner's exercises folder holds it beside its copy of the module.
SHIPPED_CHECKPOINT = os.path.join(NOTEBOOKS if os.path.isdir(NOTEBOOKS) else MODULE_FOLDER, "trained_agent.pt")


def machine() -> dict:
    """What made a run, as its summary.json records it: the processor, its cores, the system and
    the versions that compute the arithmetic. Another processor or version may make another run of
    the same seed (where its kernels differ in the last digits, which a hundred episodes amplify)."""
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):  # Linux: the name, and on x86 which generation bears it
        with open("/proc/cpuinfo") as f:
            pairs = (line.split(":", 1) for line in itertools.takewhile(str.strip, f) if ":" in line)  # the first CPU's
            fields = {key.strip(): value.strip() for key, value in pairs}
        cpu = fields.get("model name", cpu)
        if "cpu family" in fields and "model" in fields:
            cpu += f" (family {fields['cpu family']}, model {fields['model']})"
    return {"cpu": cpu, "cores": os.cpu_count(), "system": f"{platform.system()} {platform.machine()}",
            "python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "pybullet": _distribution_version("pybullet", "pybullet-arm64")}


def _distribution_version(*names: str) -> str | None:
    """The installed version of the first of the distributions `names` that is installed."""
    import importlib.metadata
    for name in names:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            return importlib.metadata.version(name)
    return None


def _command(*words: str) -> str:
    """The shell line that runs this module with `words`, each quoted as the shell needs."""
    return " ".join(["python reacher_lib.py", *map(shlex.quote, words)])


def _recorded_budget(folder: str) -> int | None:
    """The episode budget of the run in `folder`, from its summary.json; None if it records none."""
    try:
        with open(os.path.join(folder, "summary.json")) as f:
            return json.load(f).get("max_episodes")
    except (OSError, ValueError):
        return None


def _run_to_train(args: argparse.Namespace) -> tuple[DDPGConfig, int, int, int]:
    """The configuration, arms, seed and episode budget of the run to train: the command line's,
    or with `--resume` the run's own, as its checkpoint and summary.json record them."""
    config, arms, seed = args.config, args.arms or NUM_ARMS, 0 if args.seed is None else args.seed
    budget = args.max_episodes
    if args.resume:
        try:
            saved = DDPGAgent.from_checkpoint(os.path.join(args.resume, "checkpoint.pt"))
        except (OSError, ValueError) as exc:
            sys.exit(f"reacher_lib.py: train --resume: nothing to resume: {exc}")
        config, arms = saved.config, saved.num_arms
        seed = saved.seed if saved.seed is not None else 0  # 0: the default of runs that did not record it
        budget = budget or _recorded_budget(args.resume)
    return config, arms, seed, budget or (ONE_ARM_MAX_EPISODES if arms == 1 else MAX_EPISODES)


def _cmd_train(args: argparse.Namespace) -> None:
    out = args.resume or args.out
    checkpoint = os.path.join(out, "checkpoint.pt")
    config, arms, seed, budget = _run_to_train(args)
    _make_writable_folder(out, "train")
    with ReacherEnv(arms, seed=seed) as env:
        agent = DDPGAgent.for_env(env, config, seed=seed)
        try:
            history = train(env, agent, budget, checkpoint=checkpoint, resume=bool(args.resume),
                            progress=not args.quiet, overlap=not args.no_overlap, torch_threads=args.threads)
        except ValueError as exc:  # for example a checkpoint of another configuration or arm
            sys.exit(f"reacher_lib.py: train: {exc}")
        agent.save(os.path.join(out, "agent.pt"), optimizers=False)  # the trained agent alone, small
    history.write_csv(os.path.join(out, "scores.csv"))
    _save_figure(plot_scores(history), os.path.join(out, "scores.png"))
    history.write_summary(os.path.join(out, "summary.json"), seed=seed, num_arms=arms, max_episodes=budget,
                          overlap=not args.no_overlap, config=dataclasses.asdict(config),
                          torch_threads=args.threads or learner_threads(not args.no_overlap), resumed=bool(args.resume),
                          command=" ".join(["python reacher_lib.py", *args.argv]), machine=machine())
    solved = f"solved at episode {history.solved_at}" if history.solved_at else "not solved"
    episodes = len(history.episode_scores)
    window = f", last {min(history.window, episodes)}-episode mean {history.window_means[-1]:.2f}" if episodes else ""
    print(f"{solved}: {episodes} episodes, {history.wall_seconds / 60:.1f} minutes{window}; wrote {out}/")
    agent_path = os.path.join(out, "agent.pt")
    print(f"score your agent without noise: {_command('evaluate', agent_path)}")
    print(f"watch it: {_command('render', agent_path, '--out', os.path.join(out, 'arms.gif'))}")
    if history.interrupted:  # Ctrl-C: everything is saved; tell the shell it was interrupted
        print(f"interrupted: continue with `{_command('train', '--resume', out)}`", file=sys.stderr)
        sys.exit(130)


def _make_writable_folder(folder: str, command: str) -> None:
    """Make `folder` if it is missing; exit with one line now, not after minutes of work, if it takes no files."""
    try:
        os.makedirs(folder, exist_ok=True)
        _check_writable(folder)
    except OSError as exc:
        sys.exit(f"reacher_lib.py: {command}: cannot write to {folder}: {exc.strerror or exc}")


def _save_figure(ax, path: str) -> None:
    import matplotlib.pyplot as plt
    ax.figure.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(ax.figure)


def _check_writable(folder: str) -> None:
    """Raise OSError now, rather than after minutes of training, if `folder` takes no files."""
    with tempfile.NamedTemporaryFile(dir=folder):
        pass


def _load_agent(path: str) -> DDPGAgent:
    try:
        return DDPGAgent.from_checkpoint(path)
    except (OSError, ValueError) as exc:
        sys.exit(f"reacher_lib.py: {exc}")


def _progress(what: str, total: int, unit: str, quiet: bool) -> tqdm:
    """The progress bar of a command that runs for more than a few seconds, on stderr."""
    return tqdm(desc=what, total=total, unit=unit, disable=quiet, file=sys.stderr, dynamic_ncols=True)


def _ticking(policy: Callable[[np.ndarray], np.ndarray], bar: tqdm) -> Callable[[np.ndarray], np.ndarray]:
    """`policy`, moving `bar` on by one at each step it takes."""
    def policy_with_progress(obs: np.ndarray) -> np.ndarray:
        bar.update()
        return policy(obs)
    return policy_with_progress


def _cmd_evaluate(args: argparse.Namespace) -> None:
    agent = _load_agent(args.checkpoint)
    with ReacherEnv(agent.num_arms, seed=args.seed) as env, \
            _progress("evaluate", args.episodes * env.max_steps, "step", args.quiet) as bar:
        scores = evaluate(env, _ticking(greedy_policy(agent), bar), args.episodes, seed=args.seed).mean(axis=1)
    result = {"checkpoint": args.checkpoint, "episodes": args.episodes, "seed": args.seed,
              "mean_score": float(scores.mean()), "std_score": float(scores.std()),
              "min_score": float(scores.min()), "max_score": float(scores.max())}
    if args.json:
        print(json.dumps(result))
        return
    which = "the shipped agent" if os.path.abspath(args.checkpoint) == SHIPPED_CHECKPOINT else args.checkpoint
    print(f"{which}, {args.episodes} episode(s), {agent.num_arms} arms, seed {args.seed}: mean score"
          f" {result['mean_score']:.2f} +- {result['std_score']:.2f} (from {result['min_score']:.2f}"
          f" to {result['max_score']:.2f})")


def _cmd_overestimation(args: argparse.Namespace) -> None:
    paths = [run if run.endswith(".pt") else os.path.join(run, "agent.pt") for run in args.runs]
    agents = [_load_agent(path) for path in paths]  # every file read before minutes of work
    _make_writable_folder(os.path.dirname(os.path.abspath(args.out)), "overestimation")
    rows = []
    with _progress("overestimation", len(agents), "agent", args.quiet) as bar:
        for run, agent in zip(args.runs, agents):
            found = measure_overestimation(agent, args.episodes, args.horizon, args.seed)
            rows += [(run, *row) for row in zip(*found.values())]
            bias = found["q"] - found["returns"]
            bar.write(f"{run}: Q {found['q'].mean():.3f}, return {found['returns'].mean():.3f}, Q - return"
                      f" {bias.mean():+.3f} ({100 * bias.mean() / found['returns'].mean():+.0f} %)")
            bar.update()
    with open(args.out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["run", "episode", "start", "arm", "q", "return"])
        writer.writerows((run, e, s, a, f"{q:.6f}", f"{g:.6f}") for run, e, s, a, q, g in rows)
    with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
        json.dump({"command": " ".join(["python reacher_lib.py", *args.argv]), "episodes": args.episodes,
                   "horizon": args.horizon, "seed": args.seed, "machine": machine()}, f, indent=2)
    print(f"wrote {args.out} ({len(rows)} states) and its command beside it")


def _cmd_render(args: argparse.Namespace) -> None:
    agent = _load_agent(args.checkpoint)
    _make_writable_folder(os.path.dirname(os.path.abspath(args.out)), "render")
    with ReacherEnv(agent.num_arms, seed=args.seed) as env, \
            _progress("render", min(args.steps, env.max_steps), "step", args.quiet) as bar:
        recording = record_episode(env, _ticking(greedy_policy(agent), bar), seed=args.seed, steps=args.steps,
                                   every=args.every, start=args.start)
        steps, episode_steps = len(recording["hand"]), env.max_steps
    save_gif(recording["frames"], args.out)
    most = steps * PHYSICS_STEPS_PER_STEP * REWARD_PER_PHYSICS_STEP  # the hand in its goal all the time
    score = recording["scores"].mean()
    print(f"wrote {args.out}: {len(recording['frames'])} frames, steps 1 to {steps} of {episode_steps}; mean score"
          f" {score:.2f} of at most {most:.4g} in them ({score * episode_steps / steps:.1f} an episode at that rate)")


def _cmd_baselines(args: argparse.Namespace) -> None:
    with ReacherEnv(args.arms, seed=args.seed) as env, \
            _progress("baselines", 2 * args.episodes * env.max_steps, "step", args.quiet) as bar:
        policies = {"random": random_policy(env, seed=args.seed), "scripted": scripted_policy(env)}
        rows = {}
        for name, policy in policies.items():
            bar.set_description(f"baselines: {name}")
            rows[name] = evaluate(env, _ticking(policy, bar), args.episodes, seed=args.seed)
    summary = {name: {"mean_score": float(s.mean()), "min_arm": float(s.min()), "max_arm": float(s.max())}
               for name, s in rows.items()}
    if args.json:
        print(json.dumps(summary))
        return
    print(f"{args.episodes} episode(s), {args.arms} arms, seed {args.seed}")
    for name, row in summary.items():
        print(f"  {name:9s} mean score {row['mean_score']:6.2f}  (arms from {row['min_arm']:.2f} to {row['max_arm']:.2f})")


# -- the recorded runs that the notebooks read, made again by the commands they hold ---------------

#: The recorded run whose agent is the shipped one, notebooks/trained_agent.pt.
SHIPPED_RUN = os.path.join("default_runs", "seed0")


def recorded_runs(notebooks: str = NOTEBOOKS) -> list[str]:
    """The recorded runs under `notebooks`, as folders relative to it: each holds a summary.json
    whose "command" made it."""
    return sorted(os.path.relpath(here, notebooks) for here, _, files in os.walk(notebooks) if "summary.json" in files)


def _recorded_command(folder: str) -> list[str]:
    """The `train` command that `folder`'s summary.json holds, as the words after `reacher_lib.py`
    (with --quiet: a progress bar changes nothing a run computes)."""
    with open(os.path.join(folder, "summary.json")) as f:
        words = shlex.split(json.load(f).get("command", ""))
    if words[:3] != ["python", "reacher_lib.py", "train"]:
        raise ValueError(f"{folder}/summary.json: expected a command `python reacher_lib.py train ...`, got {' '.join(words)!r}")
    return words[2:] if "--quiet" in words else [*words[2:], "--quiet"]


def _output_folder(words: list[str]) -> str:
    """Where the `train` command `words` writes its run: its --out, or train's default."""
    for i, word in enumerate(words):
        if word == "--out" and i + 1 < len(words):
            return words[i + 1]
        if word.startswith("--out="):
            return word[len("--out="):]
    return "runs/train"


def record_runs(runs: list[str], jobs: int = 2, notebooks: str = NOTEBOOKS, root: str = MODULE_FOLDER,
                say: Callable[[str], None] = print) -> list[str]:
    """Make the recorded runs `runs` (folders relative to `notebooks`) again, each by the command its
    summary.json holds, run from `root` (where reacher_lib.py lies), `jobs` at a time; copy each
    run's scores.csv and summary.json over the recorded ones, and its agent.pt where the folder
    kept one (and over trained_agent.pt for SHIPPED_RUN). A run that fails stops no other: its
    folder keeps its recorded files, and RuntimeError names it at the end. Returns the runs made."""
    recorder = _Recorder({run: _recorded_command(os.path.join(notebooks, run)) for run in runs}, notebooks, root, say)
    try:
        while recorder.pending or recorder.running:
            while len(recorder.running) < jobs and (run := recorder.next_ready()) is not None:
                recorder.start(run)
            time.sleep(0.2)
            recorder.take_in_the_ended()
    finally:  # Ctrl-C or an error here: no run goes on without us
        recorder.stop_all()
    if recorder.failed:
        raise RuntimeError(f"these runs failed and kept their recorded files: {', '.join(recorder.failed)}")
    return recorder.made


class _Recorder:
    """`record_runs`' bookkeeping: the runs waiting, the runs running (process, log, output folder,
    start time), and those made again or failed."""

    def __init__(self, commands: dict[str, list[str]], notebooks: str, root: str, say: Callable[[str], None]) -> None:
        self.commands, self.notebooks, self.root, self.say = commands, notebooks, root, say
        self.pending, self.running, self.made, self.failed = list(commands), {}, [], []

    def _out(self, run: str) -> str:
        return os.path.join(self.root, _output_folder(self.commands[run]))

    def next_ready(self) -> str | None:
        """Take the first waiting run whose output folder no running run writes to: two runs of one
        command (one run recorded in two folders) are made one after the other."""
        busy = {out for _, _, out, _ in self.running.values()}
        run = next((run for run in self.pending if self._out(run) not in busy), None)
        if run is not None:
            self.pending.remove(run)
        return run

    def start(self, run: str) -> None:
        out = self._out(run)
        os.makedirs(out, exist_ok=True)
        log = open(os.path.join(out, "record.log"), "w")
        process = subprocess.Popen([sys.executable, "reacher_lib.py", *self.commands[run]], cwd=self.root,
                                   stdout=log, stderr=subprocess.STDOUT)
        self.running[run] = (process, log, out, time.perf_counter())
        self.say(f"record: {run}: {_command(*self.commands[run])}")

    def take_in_the_ended(self) -> None:
        for run, (process, log, out, start) in list(self.running.items()):
            if process.poll() is None:
                continue
            log.close()
            del self.running[run]
            if process.returncode != 0:
                self.failed.append(run)
                self.say(f"record: {run} failed (exit {process.returncode}); its output: {os.path.join(out, 'record.log')}")
                continue
            _copy_recorded_run(out, self.notebooks, run)
            self.made.append(run)
            with open(os.path.join(out, "summary.json")) as f:
                solved = json.load(f)["solved_at"]
            self.say(f"record: {run} made again in {(time.perf_counter() - start) / 60:.1f} minutes:"
                     f" {'solved at ' + str(solved) if solved else 'not solved'}")

    def stop_all(self) -> None:
        for process, log, *_ in self.running.values():
            process.terminate()
            process.wait()
            log.close()


def _copy_recorded_run(out: str, notebooks: str, run: str) -> None:
    """A run's files from `out` into its recorded folder `run` under `notebooks`: scores.csv and
    summary.json, agent.pt where the folder kept one, and for SHIPPED_RUN the shipped agent."""
    folder = os.path.join(notebooks, run)
    names = ["scores.csv", "summary.json"] + (["agent.pt"] if os.path.isfile(os.path.join(folder, "agent.pt")) else [])
    for name in names:
        shutil.copy2(os.path.join(out, name), os.path.join(folder, name))
    if run == SHIPPED_RUN:
        shutil.copy2(os.path.join(out, "agent.pt"), os.path.join(notebooks, "trained_agent.pt"))


def _cmd_record(args: argparse.Namespace) -> None:
    every = recorded_runs()
    if args.list:
        for run in every:
            print(f"{run}: {_command(*_recorded_command(os.path.join(NOTEBOOKS, run)))}")
        return
    def under(run: str, name: str) -> bool:  # the run `name`, or one of the group `name`
        return os.path.join(run, "").startswith(os.path.join(os.path.normpath(name), ""))

    chosen = [run for run in every if not args.runs or any(under(run, name) for name in args.runs)]
    unknown = [name for name in args.runs if not any(under(run, name) for run in every)]
    if unknown:
        args.command_parser.error(f"no recorded run under notebooks/ is {', '.join(unknown)}: see `record --list`")
    try:
        made = record_runs(chosen, jobs=args.jobs)
    except RuntimeError as exc:
        sys.exit(f"reacher_lib.py: record: {exc}")
    print(f"record: made {len(made)} run(s) again: {', '.join(made)}")


def _run_benchmarks(args: argparse.Namespace) -> dict:
    """`bench`'s measurements, one after the other, with a bar that names the one running, and the
    summary that the speed of a solve is judged by (`bench_summary`)."""
    parts = {"environment": lambda: benchmark_environment(args.arms, args.steps, args.repeats),
             "learner": lambda: benchmark_learner(repeats=args.repeats),
             "learner_threads": lambda: {str(count): benchmark_learner(repeats=args.repeats, threads=count)
                                         for count in (1, 2)},
             "training": benchmark_training,
             "loops": benchmark_loops,
             "scaling": lambda: benchmark_scaling(tuple(args.scaling))}
    result = {}
    with _progress("bench", len(parts), "part", args.quiet) as bar:
        for name, measure in parts.items():
            bar.set_description(f"bench: {name}")
            result[name] = measure()
            bar.update()
    return {"summary": bench_summary(result), **result}


def bench_summary(result: dict, notebooks: str = NOTEBOOKS) -> dict:
    """What the speed of a solve is judged by, from `bench`'s parts: the environment against bare
    PyBullet (and the floor of reading the joints), the learner's updates a second on one and on two
    torch threads and one update's milliseconds on one, and 100 episodes' projected minutes in each
    loop; and from the recorded default runs (notebooks/default_runs, None without them): the
    updates a solve (their median), each loop's minutes, the overlapped run's time over the
    sequential one of the same seed, and over the larger of its two sides (the physics' busy time
    and this process's, as its summary.json has them). Medians over the seeds."""
    runs = {}
    for run in recorded_runs(notebooks) if os.path.isdir(notebooks) else []:
        if run.startswith("default_runs" + os.sep):
            with open(os.path.join(notebooks, run, "summary.json")) as f:
                summary = json.load(f)
            runs[summary.get("overlap", False), summary.get("seed")] = summary

    def median(values: list) -> float | None:
        return float(np.median(values)) if values else None

    pairs = [(runs[True, seed], runs[False, seed]) for overlap, seed in runs if overlap and (False, seed) in runs]
    sides = [r["wall_seconds"] / max(r["main_busy_seconds"], r["physics_busy_seconds"])
             for (overlap, _), r in runs.items() if overlap and "main_busy_seconds" in r]
    loops = result["loops"]
    return {"env_over_bare": result["environment"]["env_over_bare"],
            "read_over_bare": result["environment"]["read_over_bare"],
            "updates_per_second": {f"{count} thread{'s' * (count != '1')}": learner["updates_per_second"]
                                   for count, learner in result["learner_threads"].items()},
            "update_ms_1_thread": 1e3 / result["learner_threads"]["1"]["updates_per_second"],
            "minutes_for_100_episodes": {loop: loops[f"{loop}_minutes_for_100_episodes"]
                                         for loop in ("overlapped", "sequential")},
            "recorded_default_runs": {
                "updates_per_solve": median([r["updates"] for r in runs.values()]),
                "minutes": {loop: median([r["wall_seconds"] / 60 for (overlap, _), r in runs.items() if overlap == flag])
                            for loop, flag in (("overlapped", True), ("sequential", False))},
                "overlapped_over_sequential": median([o["wall_seconds"] / q["wall_seconds"] for o, q in pairs]),
                "overlapped_over_its_larger_side": median(sides)}}


def _print_bench(result: dict, repeats: int) -> None:
    """What `bench` measured, as tables."""
    env, learner, split = result["environment"], result["learner"], result["training"]
    print(f"environment, {env['num_arms']} arms, best of {repeats} runs of {env['steps']} steps:")
    print(f"  {env['env_steps_per_second']:8.0f} steps/s   {env['arm_steps_per_second']:8.0f} arm-steps/s"
          f"   {env['episode_seconds']:.2f} s per 1000-step episode")
    print(f"  bare PyBullet: {env['bare_physics_steps_per_second']:8.0f} physics steps/s;"
          f" the environment takes {env['env_over_bare']:.2f}x the bare physics time")
    print(f"  bare PyBullet reading every joint's state after each physics step (the speed cap's floor):"
          f" {env['read_over_bare']:.2f}x")
    print(f"learner, default DDPGConfig, {learner['torch_threads']} torch threads:")
    print(f"  {learner['updates_per_second']:8.0f} updates/s ({learner['update_ms']:.2f} ms each, of which"
          f" sampling the batch {learner['sample_ms']:.2f} ms);  act for 20 arms {learner['act_ms']:.3f} ms")
    print("training, default DDPGConfig, seconds per episode:")
    for name, label in (("warmup", "warm-up"), ("early", "first learning"), ("late", f"episode {split['late_episode']}")):
        part = split[name]
        print(f"  {label:15s} {part['episode_seconds']:5.2f} s: physics {part['physics_seconds']:.2f}"
              f" ({100 * part['physics_share']:2.0f} %), act {part['act_seconds']:.2f}, store {part['store_seconds']:.2f},"
              f" learn {part['learn_seconds']:.2f} ({part['updates']} updates)")
    print(f"  100 episodes: {split['minutes_for_100_episodes']:.1f} min, {split['updates_for_100_episodes']:,} updates,"
          f" physics {100 * split['physics_share_for_100_episodes']:.0f} % of the time")
    loops = result["loops"]
    threads = loops["torch_threads"]
    print(f"the two training loops, default DDPGConfig, seconds per episode (torch threads: overlapped"
          f" {threads['overlapped']}, sequential {threads['sequential']}):")
    print("  episode              overlapped   sequential   ratio")
    for row in loops["episodes"]:
        print(f"  {row['episode']:18s}   {row['overlapped_seconds']:10.2f}   {row['sequential_seconds']:10.2f}"
              f"   {row['ratio']:5.2f}")
    print(f"  100 episodes: overlapped {loops['overlapped_minutes_for_100_episodes']:.1f} min (worker start"
          f" {loops['worker_start_seconds']:.1f} s), sequential {loops['sequential_minutes_for_100_episodes']:.1f} min:"
          f" {loops['ratio_for_100_episodes']:.2f}x")
    print("scaling, seconds per 1000-step episode:")
    print("   arms   environment   learner   arm-steps/s")
    for row in result["scaling"]:
        print(f"  {row['num_arms']:5d}   {row['env_episode_seconds']:11.2f}   {row['learner_episode_seconds']:7.2f}"
              f"   {row['arm_steps_per_second']:11.0f}")
    summary = result["summary"]
    rates = ", ".join(f"{rate:.0f} on {threads}" for threads, rate in summary["updates_per_second"].items())
    print(f"summary: the environment {summary['env_over_bare']:.2f}x bare PyBullet (reading the joints"
          f" {summary['read_over_bare']:.2f}x); updates/s {rates} ({summary['update_ms_1_thread']:.2f} ms an update"
          f" on 1); 100 episodes {summary['minutes_for_100_episodes']['overlapped']:.1f} min overlapped,"
          f" {summary['minutes_for_100_episodes']['sequential']:.1f} sequential")
    recorded = summary["recorded_default_runs"]
    if recorded["updates_per_solve"] is not None:
        def figure(value, form: str) -> str:
            return "unknown" if value is None else format(value, form)
        print(f"the recorded default runs (medians): {recorded['updates_per_solve']:,.0f} updates a solve;"
              f" {figure(recorded['minutes']['overlapped'], '.2f')} min overlapped,"
              f" {figure(recorded['minutes']['sequential'], '.2f')} sequential; overlapped over sequential"
              f" {figure(recorded['overlapped_over_sequential'], '.2f')}, over its larger side"
              f" {figure(recorded['overlapped_over_its_larger_side'], '.2f')}")


def _cmd_bench(args: argparse.Namespace) -> None:
    if args.plot:  # a path that takes no file is said now, not after the run
        _make_writable_folder(os.path.dirname(os.path.abspath(args.plot)), "bench --plot")
    result = _run_benchmarks(args)
    if args.plot:
        ax = plot_scaling(result["scaling"])
        ax.set_title("reacher_lib bench: one episode's cost")
        _save_figure(ax, args.plot)
    if args.json:
        print(json.dumps(result))
        return
    _print_bench(result, args.repeats)
    if args.plot:
        print(f"plot: {args.plot}")


def _cmd_exercises(args: argparse.Namespace) -> None:
    if not os.path.isdir(NOTEBOOKS):
        sys.exit(f"reacher_lib.py: exercises: no notebooks/ beside {os.path.abspath(__file__)}: write the exercises"
                 " from the clone, whose notebooks hold the solutions")
    out, notebooks = os.path.realpath(args.out), os.path.realpath(NOTEBOOKS)
    if out == os.path.realpath(MODULE_FOLDER) or os.path.commonpath([out, notebooks]) == notebooks:
        sys.exit(f"reacher_lib.py: exercises: --out {args.out} would write over the clone's own notebooks and module:"
                 " give a folder of its own")
    _make_writable_folder(args.out, "exercises")
    paths = write_exercises(args.out)
    print(f"wrote {args.out}/, every notebook with its pictures and data and a copy of reacher_lib.py; these"
          f" {len(paths)} have their solutions taken out:")
    for path in paths:
        print(f"  {os.path.basename(path)}")
    print(f"open them with `jupyter lab {args.out}`; each checker tells you what is right and what is not;"
          " the folder runs wherever it is moved")


def _config_setting(text: str) -> tuple[str, object]:
    """FIELD=VALUE for `train --set`: the value read as a Python literal (1, 0.5, None, (64, 64)), else text."""
    field, sep, value = text.partition("=")
    fields = [f.name for f in dataclasses.fields(DDPGConfig)]
    if not sep or field not in fields:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE with FIELD one of DDPGConfig's: {', '.join(fields)};"
                                         f" got {text!r}")
    try:
        return field, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return field, value  # a word, such as noise=gaussian


def _steps_from(text: str) -> int:
    """argparse's type for a step to start from: a whole number, 0 or more."""
    try:
        return _check_positive_int(int(text), "N", minimum=0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of steps, 0 or more, got {text!r}") from None


def _positive_int(text: str) -> int:
    try:
        return _check_positive_int(int(text), "the value")
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None


def _seed(text: str) -> int:
    """A seed: a whole number from 0 up (NumPy's generators, which draw the goals, take no negative one)."""
    try:
        return _check_positive_int(int(text), "the seed", minimum=0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a seed, a whole number from 0 up, got {text!r}") from None


def _file_ending(suffix: str) -> Callable[[str], str]:
    """An argparse type: a file name ending in `suffix`, the format the command writes."""
    def file_name(text: str) -> str:
        if not text.lower().endswith(suffix) or len(os.path.basename(text)) <= len(suffix):
            raise argparse.ArgumentTypeError(f"expected a file name ending in {suffix}, got {text!r}")
        return text
    return file_name


MAX_TRAINING_ARMS = 100  # `train --arms`: the benchmarks' largest count; more is possible from Python


def _arm_count(text: str) -> int:
    value = _positive_int(text)
    if value > MAX_TRAINING_ARMS:
        raise argparse.ArgumentTypeError(f"expected 1 to {MAX_TRAINING_ARMS} arms, got {text!r}")
    return value


def _add_train_command(commands) -> None:
    train_cmd = commands.add_parser("train", help="train DDPG on the 20 arms until solved")
    train_cmd.add_argument("--seed", type=_seed, metavar="S",
                           help="seeds the networks, the noise, the replay and the goals (default: 0)")
    train_cmd.add_argument("--max-episodes", type=_positive_int, metavar="N",
                           help=f"stop here if not solved before (default: {MAX_EPISODES}, one arm"
                           f" {ONE_ARM_MAX_EPISODES}; with --resume, the run's own)")
    one_arm = " ".join(f"--set {field}={value}" for field, value in ONE_ARM_SETTINGS.items())
    train_cmd.add_argument("--arms", type=_arm_count, metavar="N",
                           help=f"arms to train on, 1 to {MAX_TRAINING_ARMS} (default: {NUM_ARMS}); the solve"
                           " criterion is the same: 100 episodes of the mean over arms. One arm learns with"
                           f" ONE_ARM_SETTINGS, as if given {one_arm} (notebooks/REFERENCE.md, one arm); a --set of"
                           " yours goes on top")
    train_cmd.add_argument("--out", default="runs/train", metavar="DIR", help="folder for checkpoint.pt, agent.pt,"
                           " scores.csv, scores.png and summary.json (default: %(default)s)")
    train_cmd.add_argument("--quiet", action="store_true", help="no progress bar (default: one on stderr)")
    train_cmd.add_argument("--set", type=_config_setting, action="append", default=[], metavar="FIELD=VALUE",
                           help="change one DDPGConfig field, e.g. --set n_step=1 --set noise=gaussian (repeatable;"
                           " default: none, DDPGConfig's defaults)")
    train_cmd.add_argument("--threads", type=_positive_int, metavar="N", help="torch threads for the learner (default:"
                           " LEARNER_THREADS, 1: on two cores a second thread made updates a sixth faster on a quiet"
                           " machine and 2.7 times slower beside one busy process per core)")
    train_cmd.add_argument("--no-overlap", action="store_true", help="step the arms in this process, one thing at"
                           " a time, as the notebooks teach (default: the arms step in a second process while the"
                           " agent learns; both make the same run from the same seed)")
    train_cmd.add_argument("--resume", metavar="DIR", help="continue the run in DIR from DIR/checkpoint.pt"
                           " (an interrupted or finished `train --out DIR`), with the run's own DDPGConfig, arms,"
                           " seed and --max-episodes; the replay buffer starts empty (checkpoints do not hold it)"
                           " (default: a new run)")
    train_cmd.set_defaults(run=_cmd_train, command_parser=train_cmd)


def _add_agent_commands(commands) -> None:
    """`evaluate`, `overestimation` and `render`: what a trained agent does."""
    checkpoint = dict(nargs="?", default=SHIPPED_CHECKPOINT, help="a checkpoint from `train` (its agent.pt) or"
                      " `DDPGAgent.save` (default: the shipped agent, notebooks/trained_agent.pt)")
    seed = dict(type=_seed, default=EVALUATION_SEED, metavar="S",
                help="seeds the episodes' goals (default: %(default)s)")
    quiet = dict(action="store_true", help="no progress bar (default: one on stderr)")
    evaluate_cmd = commands.add_parser("evaluate", help="score a trained agent without exploration noise")
    evaluate_cmd.add_argument("checkpoint", **checkpoint)
    evaluate_cmd.add_argument("--episodes", type=_positive_int, default=5, metavar="N",
                              help="greedy episodes to play (default: %(default)s)")
    evaluate_cmd.add_argument("--seed", **seed)
    evaluate_cmd.add_argument("--json", action="store_true", help="print one JSON object (default: a line of text)")
    evaluate_cmd.add_argument("--quiet", **quiet)
    evaluate_cmd.set_defaults(run=_cmd_evaluate)
    over = commands.add_parser("overestimation", help="the critic's Q against the discounted return its actor"
                               " then collects, at states its training reaches (for TD3's notebook)")
    over.add_argument("runs", nargs="+", metavar="RUN", help="run folders holding an agent.pt, or checkpoints")
    over.add_argument("--out", type=_file_ending(".csv"), required=True, metavar="FILE.csv",
                      help="the CSV to write, one row per state; its command goes beside it in FILE.json (required)")
    over.add_argument("--episodes", type=_positive_int, default=10, metavar="N",
                      help="episodes per agent, each giving one state per arm (default: %(default)s)")
    over.add_argument("--horizon", type=_positive_int, default=700, metavar="N",
                      help="steps of each discounted return (default: %(default)s)")
    over.add_argument("--seed", **seed)
    over.add_argument("--quiet", **quiet)
    over.set_defaults(run=_cmd_overestimation)
    render_cmd = commands.add_parser("render", help="save an animated GIF of a trained agent's arms")
    render_cmd.add_argument("checkpoint", **checkpoint)
    render_cmd.add_argument("--out", type=_file_ending(".gif"), required=True, metavar="FILE.gif",
                            help="the GIF file to write (required)")
    render_cmd.add_argument("--steps", type=_positive_int, default=250, metavar="N",
                            help=f"steps to record, at {STEPS_PER_SECOND:g} a second (default: %(default)s, 20 s)")
    render_cmd.add_argument("--every", type=_positive_int, default=5, metavar="N",
                            help="keep every N-th step as a frame of the GIF (default: %(default)s)")
    render_cmd.add_argument("--start", type=_steps_from, default=0, metavar="N",
                            help="the first frame at step N: the arm rises from hanging straight down, below the"
                                 " frame, in its first 10 steps (default: %(default)s)")
    render_cmd.add_argument("--seed", **seed)
    render_cmd.add_argument("--quiet", **quiet)
    render_cmd.set_defaults(run=_cmd_render)


def _add_other_commands(commands) -> None:
    """`baselines`, `bench` and `exercises`."""
    baselines = commands.add_parser("baselines", help="score the random and the scripted policy")
    baselines.add_argument("--episodes", type=_positive_int, default=5, metavar="N",
                           help="episodes per policy (default: %(default)s)")
    baselines.add_argument("--arms", type=_positive_int, default=NUM_ARMS, metavar="N",
                           help="arms to score them on (default: %(default)s)")
    baselines.add_argument("--seed", type=_seed, default=0, metavar="S",
                           help="seeds the goals and the random policy (default: %(default)s)")
    baselines.add_argument("--json", action="store_true", help="print one JSON object (default: lines of text)")
    baselines.add_argument("--quiet", action="store_true", help="no progress bar (default: one on stderr)")
    baselines.set_defaults(run=_cmd_baselines)
    bench = commands.add_parser("bench", help="measure the environment, the learner, training's time split, and scaling")
    bench.add_argument("--arms", type=_positive_int, default=NUM_ARMS, metavar="N",
                       help="arms in the environment's timing (default: %(default)s)")
    bench.add_argument("--steps", type=_positive_int, default=MAX_STEPS, metavar="N",
                       help="environment steps per timed run (default: %(default)s)")
    bench.add_argument("--repeats", type=_positive_int, default=5, metavar="N", help="timed runs of the"
                       " environment and the learner; the best and the median ratio count (default: %(default)s)")
    bench.add_argument("--json", action="store_true", help="print one JSON object (default: tables of text)")
    bench.add_argument("--scaling", type=_positive_int, nargs="+", default=list(SCALING_ARMS), metavar="ARMS",
                       help=f"arm counts for the scaling table (default: {' '.join(map(str, SCALING_ARMS))})")
    bench.add_argument("--plot", type=_file_ending(".png"), metavar="FILE.png",
                       help="save the scaling plot to this PNG file (default: no plot)")
    bench.add_argument("--quiet", action="store_true",
                       help="no progress bar (default: one on stderr, a step per part)")
    bench.set_defaults(run=_cmd_bench)
    exercises = commands.add_parser("exercises", help="write the notebooks with their solutions taken out, to do yourself")
    exercises.add_argument("--out", default="exercises", metavar="DIR",
                           help="the folder to write them to (default: %(default)s)")
    exercises.set_defaults(run=_cmd_exercises)
    record = commands.add_parser("record", help="make the notebooks' recorded runs again, each by the command its"
                                 " summary.json holds (for teachers and maintainers)")
    record.add_argument("runs", nargs="*", metavar="RUN", help="run folders under notebooks/, or a group of them such"
                        " as failure_modes or default_runs (default: every recorded run)")
    record.add_argument("--jobs", type=_positive_int, default=2, metavar="N",
                        help="runs at a time (default: %(default)s, for 2 cores and commands of one torch thread)")
    record.add_argument("--list", action="store_true", help="list the recorded runs and their commands and make none"
                        " (default: make them)")
    record.set_defaults(run=_cmd_record, command_parser=record)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reacher_lib.py", description=__doc__.splitlines()[0],
                                     epilog="`python reacher_lib.py COMMAND --help` lists the command's options,"
                                     " each with its default")
    commands = parser.add_subparsers(dest="command", required=True)
    _add_train_command(commands)
    _add_agent_commands(commands)
    _add_other_commands(commands)
    return parser


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    if args.command == "train":  # what needs all of train's options at once, said with train's usage
        if args.resume and (args.set or args.arms or args.seed is not None):
            args.command_parser.error("--resume continues the run with its own DDPGConfig, arms and seed: drop"
                                      " --set, --arms and --seed")
        settings = ONE_ARM_SETTINGS if args.arms == 1 else {}
        try:
            args.config = DDPGConfig(**{**settings, **dict(args.set)})
        except (ValueError, TypeError) as exc:
            args.command_parser.error(f"--set: {exc}")
    args.run(args)


if __name__ == "__main__":
    main()
