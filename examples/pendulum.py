"""Gymnasium's Pendulum-v1 kept out of a band of angles (|theta| >= 2 rad), certified and filtered.

    python examples/pendulum.py      # certify (about 3 minutes here), then filter a random agent
"""

import gymnasium as gym
import numpy as np

import safe_gym
from safe_gym.filters import Lookahead

# The env's filter preset: look 10 control periods (0.5 s) ahead, not the default 2. The pendulum's
# viable band round the upright is thin, and 0.1 s ahead sees too late that a swing cannot be
# stopped inside it (from 100 starts called safe, a random agent failed 28 times at depth 2, 3 at 5,
# none at 10).
FILTER = {"admit": Lookahead(depth=10)}


def set_state(pendulum, x):
    """Put the pendulum in x = (theta, theta dot); return what it would observe there."""
    pendulum.state = x
    return np.array([np.cos(x[0]), np.sin(x[0]), x[1]], dtype=np.float32)


def make_env(**kwargs):
    return safe_gym.adapt(
        gym.make("Pendulum-v1", **kwargs),
        state=lambda pendulum: pendulum.state,
        set_state=set_state,
        failure_margin=lambda x: 2.0 - np.abs(x[:, 0]),  # l > 0 while |theta| < 2 rad
        state_low=[-np.pi, -8.0], state_high=[np.pi, 8.0],  # theta [rad], theta dot [rad/s]
        periodic_dims=(0,),  # theta is an angle
        horizon=2.0,  # seconds; the step length is Pendulum's own dt (0.05 s)
        filter_preset=FILTER,  # SafetyFilterWrapper(env, cert) applies it
    )


if __name__ == "__main__":
    env = make_env()
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((61, 61)), verify=True)
    starts = cert.safe_states(100)  # where the filter's guarantee holds
    print(safe_gym.evaluate(env, "random", certificate=cert, initial_states=starts, episodes=100))
