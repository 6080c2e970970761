"""Gymnasium's MountainCarContinuous-v0 kept off the left end of the valley (position >= -1.1) and
under a speed limit (|velocity| <= 0.05), certified and filtered.

    python examples/mountain_car.py  # certify (a few minutes here), then filter a random agent
"""

import gymnasium as gym
import numpy as np

import safe_gym
from safe_gym.filters import Lookahead

# The env's filter preset: look 5 steps ahead, not the default 2: at the left limit gravity pushes the car back
# only slowly, and 2 steps ahead see too late that a slow drift left cannot be stopped short of it
# (random agents from 1,000 starts called safe, three draws of starts: 7-11 failures at depth 2,
# 1 at depth 3, none at 5; every failure crossed -1.1 by less than 2 mm).
FILTER = {"admit": Lookahead(depth=5)}

def set_state(car, x):
    """Put the car in x = (position, velocity); it observes its state as it is."""
    car.state = np.array(x)
    return np.array(x, dtype=np.float32)


def failure_margin(x):
    """l > 0 while position > -1.1 and |velocity| < 0.05 (velocity scaled to position's units)."""
    return np.minimum(x[:, 0] + 1.1, (0.05 - np.abs(x[:, 1])) * 10.0)


def make_env(**kwargs):
    return safe_gym.adapt(
        gym.make("MountainCarContinuous-v0", **kwargs),
        state=lambda car: car.state,
        set_state=set_state,
        failure_margin=failure_margin,
        state_low=[-1.2, -0.07], state_high=[0.6, 0.07],  # the env's own limits
        horizon=60.0,
        dt=1.0,  # the env has no clock: one step is one unit of time
        filter_preset=FILTER,  # SafetyFilterWrapper(env, cert) applies it
    )


if __name__ == "__main__":
    env = make_env()
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((91, 71)), verify=True)
    starts = cert.safe_states(100)
    print(safe_gym.evaluate(env, "random", certificate=cert, initial_states=starts, episodes=100))
