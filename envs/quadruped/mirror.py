"""The Ant's left-right mirror: its states, observations and actions reflected in the
torso's x-z plane.

Why: PPO on these 2 cores learns to turn one way at a time (a try with turn-only
commands learned right turns in 0.9M steps and no left turns). The body is
mirror-symmetric, so a policy that has learned to turn left turns right by
acting on the mirrored world: for r^c < 0 it sees ``observation(obs)`` and its
action is applied as ``action(a)``. Training through the same map
(``envs.quadruped.locomotion.MirroredCommands``) means the network only ever
sees r^c >= 0, with both turning directions' experience.

The map, from ant.xml: legs 1 (front left, +x+y) and 4 (+x-y) swap, and legs 2
(-x+y) and 3 (-x-y). A hip turns about the body's z axis, so its angle changes
sign; an ankle's axis maps onto the partner ankle's axis with the angle kept
(ankle_1's axis (-1, 1, 0) reflects to (-1, -1, 0), and a reflection reverses a
rotation's sense: +phi about (1, 1, 0), ankle_4's axis; the ranges agree).
Polar vectors (positions, velocities, gravity in the body frame) flip their y;
pseudo-vectors (angular velocities) flip x and z.
"""

from __future__ import annotations

import numpy as np

from envs.quadruped import _signed
from envs.quadruped.body import ACTION_DIM, FULL_DIM, HEADING, NQ, NV, PROPRIO_DIM

__all__ = ["action", "full_state", "observation"]

# qpos/qvel joint order: hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4.
_JOINT_SOURCE = np.array([6, 7, 4, 5, 2, 3, 0, 1])
_JOINT_SIGN = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
# actuator order: hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3.
_ACTUATOR_SOURCE = np.array([2, 3, 0, 1, 6, 7, 4, 5])
_ACTUATOR_SIGN = _JOINT_SIGN
_POLAR = np.array([1.0, -1.0, 1.0])
_PSEUDO = np.array([-1.0, 1.0, -1.0])


def joints(q) -> np.ndarray:
    return _signed.permute(q, _JOINT_SOURCE, _JOINT_SIGN)


def action(a) -> np.ndarray:
    """Joint torques (actuator order, [..., 8]) mirrored; the map is its own inverse."""
    return _signed.torques(a, _ACTUATOR_SOURCE, _ACTUATOR_SIGN)


def observation(obs) -> np.ndarray:
    """A policy observation [..., PROPRIO_DIM + 2] (``Body.proprioception`` + command) mirrored."""
    obs = np.asarray(obs, np.float64)
    if obs.shape[-1] != PROPRIO_DIM + 2:
        raise ValueError(f"a policy observation has {PROPRIO_DIM + 2} numbers, got {obs.shape}")
    out = obs.copy()
    out[..., 1:4] = obs[..., 1:4] * _POLAR      # gravity in the body frame
    out[..., 4:7] = obs[..., 4:7] * _POLAR      # velocity in the heading frame
    out[..., 7:10] = obs[..., 7:10] * _PSEUDO   # angular velocity in the heading frame
    out[..., 10:18] = joints(obs[..., 10:18])
    out[..., 18:26] = joints(obs[..., 18:26])
    out[..., 26:34] = action(obs[..., 26:34])
    out[..., 35] = -obs[..., 35]                # the commanded yaw rate
    return out


def full_state(full) -> np.ndarray:
    """A full state (``Body.get_full``) mirrored in the world's x-z plane."""
    full = np.asarray(full, np.float64)
    if full.shape[-1] != FULL_DIM:
        raise ValueError(f"a full quadruped state has {FULL_DIM} numbers, got {full.shape}")
    out = full.copy()
    out[..., 0:3] = full[..., 0:3] * _POLAR
    w, x, y, z = (full[..., 3 + i] for i in range(4))
    out[..., 3:7] = np.stack([w, -x, y, -z], -1)  # M R M: the rotation axis as a pseudo-vector
    out[..., 7:NQ] = joints(full[..., 7:NQ])
    out[..., NQ:NQ + 3] = full[..., NQ:NQ + 3] * _POLAR        # world linear velocity
    out[..., NQ + 3:NQ + 6] = full[..., NQ + 3:NQ + 6] * _PSEUDO  # body angular velocity
    out[..., NQ + 6:NQ + NV] = joints(full[..., NQ + 6:NQ + NV])
    out[..., NQ + NV:NQ + NV + ACTION_DIM] = action(full[..., NQ + NV:NQ + NV + ACTION_DIM])
    out[..., HEADING] = -full[..., HEADING]  # a world direction, as the yaw
    out[..., -1] = -full[..., -1]
    return out
