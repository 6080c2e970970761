"""Registers the ``safe_gym/...`` environment ids with Gymnasium.

Runs on ``import safe_gym``. Gymnasium 1.x has no entry-point plugin loading;
its replacement is the module prefix, ``gym.make("safe_gym:safe_gym/Bicycle-v0")``,
which imports this package (and so registers) before looking the id up.
"""

from __future__ import annotations

import gymnasium as gym

ENVS = {
    "safe_gym/Bicycle-v0": dict(entry_point="envs.bicycle:BicycleEnv", max_episode_steps=200),
    "safe_gym/SlipCar-v0": dict(entry_point="envs.slip_car:SlipCarEnv", max_episode_steps=200),
    "safe_gym/Quadruped-v0": dict(entry_point="envs.quadruped.env:QuadrupedEnv", max_episode_steps=300),
    # highway-env's parking lot through safe_gym.adapt (needs highway-env; its own time limit applies).
    "safe_gym/Parking-v0": dict(entry_point="safe_gym.parking:make"),
}


def register_envs() -> None:
    """Register every id in ``ENVS`` that is not registered yet."""
    for env_id, spec in ENVS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, **spec)
