"""``safe_gym/Parking-v0``: highway-env's parking lot through ``safe_gym.adapt`` (``envs.highway``).

    >>> import gymnasium as gym, safe_gym                       # doctest: +SKIP
    >>> env = gym.make("safe_gym/Parking-v0")                   # needs pip install safe-gym-reach[highway]
"""

from __future__ import annotations

import gymnasium as gym

from safe_gym.adapter import AdaptedEnv, adapt

__all__ = ["HORIZON", "make"]

HORIZON = 2.0  # seconds: stopping from 5 m/s takes 1 s at highway-env's 5 m/s^2


def make(render_mode: str | None = None, config: dict | None = None) -> AdaptedEnv:
    """highway-env's ``parking-v0`` with a fixed layout of parked cars, the ego car's state
    (x, y, heading, speed), its failure margin, and its own kinematics as the batched black box.
    ``config``: highway-env's, over ``{"vehicles_count": 0}`` (the layout places the parked cars)."""
    try:
        import highway_env  # noqa: F401 - registers parking-v0
    except ImportError as e:
        raise ImportError("safe_gym/Parking-v0 needs highway-env: pip install 'safe-gym-reach[highway]'") from e
    from envs.highway import (
        FRAME,
        STATE_HIGH,
        STATE_LOW,
        FixedLayout,
        VehicleProbe,
        ego_state,
        failure_margin,
        set_ego_state,
    )

    inner = FixedLayout(gym.make("parking-v0", render_mode=render_mode, config={"vehicles_count": 0, **(config or {})}))
    frequency = inner.unwrapped.config["policy_frequency"]
    probe = VehicleProbe(inner.unwrapped)
    return adapt(inner, state=ego_state, set_state=set_ego_state, failure_margin=failure_margin,
                 state_low=STATE_LOW, state_high=STATE_HIGH, periodic_dims=(2,), horizon=HORIZON,
                 dt=1.0 / frequency, simulate=probe.simulate, sim_dt=FRAME,
                 state_names=("x", "y", "heading", "speed"))
