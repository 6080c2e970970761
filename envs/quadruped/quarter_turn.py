"""The Ant's quarter-turn symmetry: its four legs relabelled one place round the torso.

Why: a travel-frame policy (``envs.quadruped.locomotion``, ``frame="travel"``) must
walk in any direction a from its torso's x axis. The Ant's legs sit at 45, 135,
225 and 315 degrees, and each maps onto the next under a quarter turn, so a walk
at angle a is a walk at a - 90 degrees with the legs renamed. Shown the world
relabelled k = round(a / 90 deg) times, the network only ever sees
|a| <= 45 degrees, where walking straight ahead already beats standing still.

The relabelling keeps the world as it is (positions, world velocities, the floor)
and turns the torso's frame by +90 degrees about its own z: the new leg j is the
old leg j + 1 (the new leg 4 the old leg 1). A hip turns about the torso's z, so
its angle is kept; an ankle's axis, seen from the turned frame, is the new leg's
axis or its negative (from ant.xml: ankle_2's (1, 1, 0) becomes (1, -1, 0), minus
ankle_1's; ankle_3's (-1, 1, 0) becomes ankle_2's (1, 1, 0)), so ankles 1 and 3
take the negated angles of ankles 2 and 4, and the ranges agree. Exact under the
dynamics (a relabelled state stepped with relabelled torques stays the relabelled
successor to 1e-13 over 20 steps; the test asks 1e-8).

The observation map is linear and defined on the observation itself: body-frame
and heading-frame vectors turn by -90 degrees, the joints and torques are renamed,
and the travel features see a - 90 degrees. For a level torso it is the relabelled
state's own proprioception; when the torso tilts, the heading frame of the turned
torso axis differs slightly, which does not matter because training and the
shipped policy use the same map.
"""

from __future__ import annotations

import math

import numpy as np

from envs.quadruped import _signed
from envs.quadruped.body import ACTION_DIM, FULL_DIM, NQ, NV, PROPRIO_DIM

__all__ = ["TRAVEL_OBS_DIM", "act", "action", "action_back", "full_state", "observation", "quarters", "turned"]

TRAVEL_OBS_DIM = PROPRIO_DIM + 5  # proprioception + locomotion.travel_features
# qpos/qvel joint order: hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3, hip_4, ankle_4.
_JOINT_SOURCE = np.array([2, 3, 4, 5, 6, 7, 0, 1])
_JOINT_SIGN = np.array([1.0, -1.0, 1.0, 1.0, 1.0, -1.0, 1.0, 1.0])
# actuator order: hip_4, ankle_4, hip_1, ankle_1, hip_2, ankle_2, hip_3, ankle_3.
_ACTUATOR_SOURCE = np.array([2, 3, 4, 5, 6, 7, 0, 1])
_ACTUATOR_SIGN = np.array([1.0, 1.0, 1.0, -1.0, 1.0, 1.0, 1.0, -1.0])
_HALF = math.sqrt(0.5)


def _turn_xy(v: np.ndarray) -> np.ndarray:
    """A vector's coordinates in a frame turned +90 degrees: (x, y) -> (y, -x)."""
    out = v.copy()
    out[..., 0], out[..., 1] = v[..., 1], -v[..., 0]
    return out


def joints(q) -> np.ndarray:
    return _signed.permute(q, _JOINT_SOURCE, _JOINT_SIGN)


def action(a) -> np.ndarray:
    """Real joint torques (actuator order, [..., 8]) as the relabelled body's."""
    return _signed.torques(a, _ACTUATOR_SOURCE, _ACTUATOR_SIGN)


def _action_back(a: np.ndarray) -> np.ndarray:
    """The inverse of ``action``: the relabelled body's torques as the real ones."""
    out = np.empty_like(a)
    out[..., _ACTUATOR_SOURCE] = a * _ACTUATOR_SIGN
    return out


def observation(obs) -> np.ndarray:
    """A travel-frame observation [..., TRAVEL_OBS_DIM] as the relabelled body sees it."""
    obs = np.asarray(obs, np.float64)
    if obs.shape[-1] != TRAVEL_OBS_DIM:
        raise ValueError(f"a travel-frame observation has {TRAVEL_OBS_DIM} numbers, got {obs.shape}")
    out = obs.copy()
    for part in (slice(1, 4), slice(4, 7), slice(7, 10)):  # gravity, velocity, angular velocity
        out[..., part] = _turn_xy(obs[..., part])
    out[..., 10:18] = joints(obs[..., 10:18])
    out[..., 18:26] = joints(obs[..., 18:26])
    out[..., 26:34] = action(obs[..., 26:34])
    f = PROPRIO_DIM  # v cos a, v sin a, cos a, sin a: a -> a - 90 degrees
    out[..., f:f + 2] = _turn_xy(obs[..., f:f + 2])
    out[..., f + 2:f + 4] = _turn_xy(obs[..., f + 2:f + 4])
    return out


def full_state(full) -> np.ndarray:
    """A full state (``Body.get_full``) with its legs relabelled one quarter turn."""
    full = np.asarray(full, np.float64)
    if full.shape[-1] != FULL_DIM:
        raise ValueError(f"a full quadruped state has {FULL_DIM} numbers, got {full.shape}")
    out = full.copy()
    w, x, y, z = (full[..., 3 + i] for i in range(4))  # q * (cos 45, 0, 0, sin 45)
    out[..., 3:7] = _HALF * np.stack([w - z, x + y, y - x, z + w], -1)
    out[..., 7:NQ] = joints(full[..., 7:NQ])
    out[..., NQ + 3:NQ + 6] = _turn_xy(full[..., NQ + 3:NQ + 6])  # body-frame angular velocity
    out[..., NQ + 6:NQ + NV] = joints(full[..., NQ + 6:NQ + NV])
    out[..., NQ + NV:NQ + NV + ACTION_DIM] = action(full[..., NQ + NV:NQ + NV + ACTION_DIM])
    return out


def quarters(obs) -> np.ndarray:
    """How many relabellings bring the travel heading a (features 2, 3: cos a, sin a)
    within 45 degrees of the torso axis: round(a / 90 deg) mod 4, per observation."""
    obs = np.asarray(obs, np.float64)
    a = np.arctan2(obs[..., PROPRIO_DIM + 3], obs[..., PROPRIO_DIM + 2])
    return np.mod(np.rint(a / (math.pi / 2)), 4).astype(int)


def _powers(f, n: int) -> np.ndarray:
    """[4, n, n]: the linear map f applied 0-3 times, as matrices acting on row vectors."""
    out = [np.eye(n)]
    for _ in range(3):
        out.append(f(out[-1]))
    return np.stack(out)


# The maps' powers, precomputed: a policy step pays one small matrix product (the
# elementwise maps cost more than the physics step's third).
_OBS_POWERS = _powers(observation, TRAVEL_OBS_DIM)
_BACK_POWERS = _powers(_action_back, ACTION_DIM)


def _apply(powers: np.ndarray, x, k) -> np.ndarray:
    x, k = np.asarray(x, np.float64), np.mod(np.asarray(k, int), 4)  # four quarter turns: the identity
    if k.ndim == 0:
        return x @ powers[k]
    return np.einsum("...i,...ij->...j", x, powers[k])


def turned(obs, k) -> np.ndarray:
    """Travel-frame observations relabelled k times (k per observation, any whole number:
    taken mod 4, since four relabellings give the same observation back)."""
    return _apply(_OBS_POWERS, obs, k)


def action_back(a, k) -> np.ndarray:
    """Torques of a body relabelled k times as the real joints' torques."""
    return _apply(_BACK_POWERS, a, k)


def act(net, obs) -> np.ndarray:
    """Run ``net`` (observations -> torques, batched) on each observation relabelled
    ``quarters(obs)`` times and map its torques back to the real joints."""
    k = quarters(obs)
    return action_back(net(turned(obs, k)), k)
