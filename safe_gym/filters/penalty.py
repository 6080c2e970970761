"""A reward penalty on the steps the safety filter intervenes, as an ordinary wrapper."""

from __future__ import annotations

import gymnasium as gym

from safe_gym.validate import number

__all__ = ["InterventionPenalty"]


class InterventionPenalty(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Subtract ``penalty`` from the reward on steps where the filter inside intervened
    (``info["safety"]["intervened"]``), for training an agent that learns to need it less.

    >>> import gymnasium as gym, safe_gym
    >>> from safe_gym.filters import InterventionPenalty
    >>> env = gym.make("safe_gym/Bicycle-v0")
    >>> cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((9, 9, 5, 9, 5)), verify=False,
    ...                                     progress=False)
    >>> env = InterventionPenalty(safe_gym.SafetyFilterWrapper(env, cert, threshold=0.0), penalty=0.1)
    """

    def __init__(self, env: gym.Env, penalty: float) -> None:
        value = number("penalty (>= 0: a negative one would reward interventions)", penalty, low=0)
        gym.utils.RecordConstructorArgs.__init__(self, penalty=value)
        gym.Wrapper.__init__(self, env)
        self.penalty = value

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "safety" not in info:
            raise RuntimeError("InterventionPenalty goes outside a SafetyFilterWrapper: its info has no 'safety'")
        if info["safety"]["intervened"]:
            reward = reward - self.penalty
        return obs, reward, terminated, truncated, info
