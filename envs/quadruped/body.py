"""The quadruped's body: Gymnasium's MuJoCo Ant, read and written as plain arrays.

Why the Ant: it installs offline with ``gymnasium[mujoco]`` (its XML ships inside
Gymnasium's wheel; we load it from there and commit no copy), its capsule
geometry steps 0.05 s of physics in about 0.44 ms here, and PPO on these 2 cores
learned to walk forward on command in 1.7M steps (about 35 minutes). The body
is 1.2 m across the feet; its torso is a sphere of radius 0.25 m, eight hinge
joints (hip and ankle per leg), torques in [-1, 1] x 150.

Frames. ``yaw`` is the heading of the torso's x axis in the ground plane;
``v_x``, ``v_y`` are the torso's velocity in the heading frame (the ground plane
turned by yaw: v_x forward, v_y to the left), ``yaw_rate`` the world-z angular
velocity. A tracking command is (v_x, yaw_rate).

A full state, ``FULL_DIM`` = 40 numbers: qpos (15: torso position, quaternion
w x y z, 8 joint angles), qvel (14: world linear velocity, body angular
velocity, 8 joint rates) and the policy's memory: its last action (8), the travel
heading (1, at ``HEADING``: the world direction a travel-frame policy walks along,
see ``envs.quadruped.locomotion``; a torso-frame policy leaves it alone) and the last
command (2). Setting it and stepping is deterministic (MuJoCo is).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import mujoco
import numpy as np

__all__ = ["ACTION_DIM", "FULL_DIM", "HEADING", "PROPRIO_DIM", "Body", "heading_frame_velocity", "model_fingerprint",
           "model_path", "yaw_of"]

ACTION_DIM = 8
NQ, NV = 15, 14
MEMORY = ACTION_DIM + 1 + 2  # last action, travel heading, last command
FULL_DIM = NQ + NV + MEMORY
HEADING = NQ + NV + ACTION_DIM  # the travel heading's index in a full state
PROPRIO_DIM = 1 + 3 + 3 + 3 + 8 + 8 + ACTION_DIM  # z, gravity, velocity, angular velocity, q, qdot, last action
FEET = ("left_ankle_geom", "right_ankle_geom", "third_ankle_geom", "fourth_ankle_geom")
HEALTHY_Z = (0.26, 1.0)  # torso height outside this: fallen (or jumping), as Gymnasium's Ant
UPRIGHT = 0.3  # the torso's z axis must keep this component along world z


def model_path() -> Path:
    """ant.xml inside the installed Gymnasium (``pip install gymnasium[mujoco]``)."""
    import gymnasium

    path = Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "ant.xml"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: install gymnasium[mujoco] (safe-gym-reach[mujoco])")
    return path


def model_fingerprint() -> str:
    """16 hex digits of sha256 over ant.xml's bytes: a Gymnasium release that edits the body
    makes another black box."""
    return hashlib.sha256(model_path().read_bytes()).hexdigest()[:16]


def yaw_of(quat) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def heading_frame_velocity(yaw: float, vx_world: float, vy_world: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return c * vx_world + s * vy_world, -s * vx_world + c * vy_world


class Body:
    """One MuJoCo model and data; ``frame_skip`` physics steps of 0.01 s per policy step."""

    def __init__(self, frame_skip: int = 5) -> None:
        self.model = mujoco.MjModel.from_xml_path(str(model_path()))
        self.data = mujoco.MjData(self.model)
        self.frame_skip = int(frame_skip)
        self.policy_dt = self.frame_skip * float(self.model.opt.timestep)
        self.last_action = np.zeros(ACTION_DIM)
        self.last_command = np.zeros(2)
        self.heading = 0.0
        floor = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self._floor = floor
        self._feet = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in FEET]
        self._rot = np.zeros(9)

    # -- the full state ---------------------------------------------------------------

    def get_full(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel, self.last_action, [self.heading], self.last_command])

    def set_full(self, full) -> None:
        full = np.asarray(full, dtype=np.float64)
        if full.shape != (FULL_DIM,) or not np.all(np.isfinite(full)):
            raise ValueError(f"a full quadruped state is {FULL_DIM} finite numbers, got shape {full.shape}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = full[:NQ]
        self.data.qpos[3:7] /= max(np.linalg.norm(full[3:7]), 1e-12)
        self.data.qvel[:] = full[NQ:NQ + NV]
        self.last_action = full[NQ + NV:NQ + NV + ACTION_DIM].copy()
        self.heading = float(full[HEADING])
        self.last_command = full[HEADING + 1:].copy()
        mujoco.mj_forward(self.model, self.data)

    def floor_gap(self) -> float:
        """Height of the body's lowest point above the floor (negative: inside it), at the
        state set last; the Ant's geoms are spheres and capsules."""
        lowest = math.inf
        for g in range(self.model.ngeom):
            if g == self._floor:
                continue
            radius, half = self.model.geom_size[g, 0], self.model.geom_size[g, 1]
            reach = radius
            if self.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
                reach += half * abs(self.data.geom_xmat[g, 8])  # the axis' z component
            elif self.model.geom_type[g] != mujoco.mjtGeom.mjGEOM_SPHERE:
                raise ValueError(f"floor_gap knows spheres and capsules; geom {g} is neither")
            lowest = min(lowest, self.data.geom_xpos[g, 2] - reach)
        return float(lowest - self.data.geom_xpos[self._floor, 2])

    def stand(self, rng: np.random.Generator, noise: float = 0.1) -> None:
        """Gymnasium's Ant reset: the model's initial pose (torso 0.75 m up, dropping onto
        its legs) with uniform noise on qpos and normal noise on qvel."""
        full = np.zeros(FULL_DIM)
        full[:NQ] = self.model.qpos0 + rng.uniform(-noise, noise, NQ)
        full[NQ:NQ + NV] = noise * rng.standard_normal(NV)
        self.set_full(full)

    # -- stepping ---------------------------------------------------------------------

    def apply(self, action) -> None:
        """Hold joint torques ``action`` (clipped to [-1, 1]) for one policy step."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        self.last_action = action

    # -- what the policy and the reach state read ------------------------------------

    def rotation(self) -> np.ndarray:
        mujoco.mju_quat2Mat(self._rot, self.data.qpos[3:7])
        return self._rot.reshape(3, 3)

    def yaw(self) -> float:
        return yaw_of(self.data.qpos[3:7])

    def twist(self) -> tuple[float, float, float]:
        """(v_x, v_y) in the heading frame and the world-z yaw rate."""
        yaw = self.yaw()
        vx, vy = heading_frame_velocity(yaw, self.data.qvel[0], self.data.qvel[1])
        yaw_rate = float(self.rotation()[2] @ self.data.qvel[3:6])  # body angular velocity -> world z
        return vx, vy, yaw_rate

    def contacts(self) -> np.ndarray:
        """1.0 for each foot (lower leg) touching the floor."""
        out = np.zeros(len(self._feet))
        n = self.data.ncon
        if n:  # the contact list's geom pairs as one array: a loop over its structs costs ~0.4 ms
            pairs = self.data.contact.geom[:n]
            floor = pairs == self._floor
            other = np.where(floor[:, 0], pairs[:, 1], pairs[:, 0])[floor.any(axis=1)]
            out[np.isin(self._feet, other)] = 1.0
        return out

    def proprioception(self) -> np.ndarray:
        """What the low-level policy sees besides its command (``PROPRIO_DIM`` numbers)."""
        rot = self.rotation()
        yaw = self.yaw()
        c, s = math.cos(yaw), math.sin(yaw)
        heading = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        velocity = heading @ self.data.qvel[0:3]
        gravity = -rot[2]  # world -z in the body frame: rot's last row is body axes' z components
        angular = heading @ (rot @ self.data.qvel[3:6])
        return np.concatenate([[self.data.qpos[2]], gravity, velocity, angular, self.data.qpos[7:],
                               0.1 * self.data.qvel[6:], self.last_action])

    def fallen(self) -> bool:
        z = self.data.qpos[2]
        return bool(not (HEALTHY_Z[0] <= z <= HEALTHY_Z[1]) or self.rotation()[2, 2] < UPRIGHT)
