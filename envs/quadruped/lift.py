"""A full MuJoCo state from a condensed one, the legs drawn as the paper's verification
draws them (METHOD.md 9: standing pose, joint angles scaled by U[0.5, 1.5] and kept in
the joints' ranges, joint rates zero). Shared by ``Quadruped-v0`` (``reset(options=
{"state": x_c})``, hence every verification rollout) and the training env's drawn
starts (``LocomotionEnv(drawn_starts=...)``), so that a policy can be trained on the
states it is verified from.
"""

from __future__ import annotations

import math

import numpy as np

from envs.quadruped.body import FULL_DIM, HEADING, NQ, Body

__all__ = ["LEG_SCALE", "lift"]

LEG_SCALE = (0.5, 1.5)  # joint angles of a drawn state: standing pose x U[0.5, 1.5]
FRAMES = ("torso", "travel", "quarters")  # a policy's frame (Walker.frame); the last two draw alike


def lift(body: Body, x, rng: np.random.Generator, frame: str = "torso") -> np.ndarray:
    """The full state (40 numbers) with x's torso position, heading and velocities
    (x = x_c, 8 numbers; its z is not read) and drawn legs, the torso at the model's
    standing height, raised where a drawn foot would be inside the floor. ``frame``:
    the policy's; under "travel" x's heading and velocities are the travel heading's,
    x's yaw rate is the last commanded one, and the torso's yaw is drawn uniformly
    round the heading (the torso's direction is part of the legs' state then).
    Leaves ``body`` in the returned state."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (8,) or not np.all(np.isfinite(x)):
        raise ValueError(f"a quadruped state x_c is 8 finite numbers, got {x}")
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES} (the policy's), got {frame!r}")
    model = body.model
    stand = model.numeric("init_qpos").data  # the model's standing pose, torso 0.55 m up
    full = np.zeros(FULL_DIM)
    full[:NQ] = stand
    full[0:2] = x[0:2]
    legs = stand[7:] * rng.uniform(*LEG_SCALE, NQ - 7)
    full[7:NQ] = np.clip(legs, model.jnt_range[1:, 0], model.jnt_range[1:, 1])
    c, s = math.cos(x[2]), math.sin(x[2])
    full[NQ:NQ + 2] = [c * x[3] - s * x[4], s * x[3] + c * x[4]]
    yaw = x[2]
    if frame == "torso":
        full[NQ + 5] = x[5]  # body z = world z for an upright torso
    else:
        yaw = x[2] + rng.uniform(-math.pi, math.pi)
        full[HEADING], full[-1] = x[2], x[5]
    full[3:7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    # Scaled legs reach below the standing feet (a foot inside the floor in 96 % of the
    # draws, by more than 5 cm in 80 %): raise the torso until the lowest point touches it,
    # so that no drawn state starts inside the ground (the contact solver would launch it).
    body.set_full(full)
    full[2] -= min(0.0, body.floor_gap())
    body.set_full(full)
    return full
