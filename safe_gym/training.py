"""Training under the filter: ordinary Gymnasium wrappers that go outside a
``SafetyFilterWrapper`` and shape what an agent learns from (the recipe, measured in
``bench/training.py``: ``ValueObservation(SafeResets(EndOnIntervention(filtered)))``).

``EndOnIntervention`` ends an episode where the filter intervenes: the agent meets the edge of
the safe set as an unfiltered agent meets the failure set (its episode, and the return it was
counting on, ends there), but the step that ends it applied the filter's safe action, so
nothing fails (the early-terminated MDP of Sun et al. 2021, *Safe Exploration by Solving Early
Terminated MDP*). Without it an agent that drives at an obstacle is held at the edge for the
rest of its episode and learns to wait there.

``SafeResets`` starts every episode where the filter calls the state safe (the filter's
guarantee is for those), and, if asked, a share of them anywhere in the certificate's safe set.

``ValueObservation`` shows the agent V's margin over the filter's threshold: where the edge
that now ends its episodes is, which the state alone tells it only after much learning.

``ValueShaping`` adds potential-based shaping with V's margin as the potential: a dense
signal to turn away from the edge before the filter acts, which leaves the optimal policies
of the task as they were (Ng, Harada and Russell 1999).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safe_gym.filter import SafetyFilterWrapper, filter_inside
from safe_gym.validate import integer, number

__all__ = ["EndOnIntervention", "SafeResets", "ValueObservation", "ValueShaping", "inner_filter"]


def inner_filter(env: gym.Env) -> SafetyFilterWrapper:
    """The SafetyFilterWrapper inside ``env``'s wrappers; RuntimeError when there is none."""
    found = filter_inside(env)
    if found is None:
        raise RuntimeError("this wrapper goes outside a safe_gym.SafetyFilterWrapper; the env it wraps has none")
    return found


class EndOnIntervention(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """End the episode (``terminated=True``) on the ``after``-th step in a row (default 1) where
    the filter inside intervened, with ``penalty`` (>= 0, default 0) off each intervened step's
    reward. The step itself applied the filter's action; ``info["ended_by_filter"]`` says that
    it was the filter that ended it.

    >>> import gymnasium as gym, safe_gym
    >>> from safe_gym.training import EndOnIntervention
    >>> env = gym.make("safe_gym/Bicycle-v0")
    >>> cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((9, 9, 5, 9, 5)), progress=False)
    >>> env = EndOnIntervention(safe_gym.SafetyFilterWrapper(env, cert))
    >>> _ = env.reset(options={"state": [-2.9, 0.0, 4.0, 0.0, 0.0]})  # fast, heading for the obstacle
    >>> _, _, terminated, _, info = env.step([2.0, 0.0])
    >>> terminated, info["ended_by_filter"], info["cost"]
    (True, True, 0.0)
    """

    def __init__(self, env: gym.Env, penalty: float = 0.0, after: int = 1) -> None:
        value = number("penalty (>= 0: a negative one would reward interventions)", penalty, low=0)
        after = integer("after", after, low=1)
        gym.utils.RecordConstructorArgs.__init__(self, penalty=value, after=after)
        gym.Wrapper.__init__(self, env)
        inner_filter(env)
        self.penalty, self.after, self._run = value, after, 0

    def reset(self, **kwargs):
        self._run = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        intervened = bool(info["safety"]["intervened"])
        self._run = self._run + 1 if intervened else 0
        ended = self._run >= self.after and not terminated
        if intervened:
            reward = reward - self.penalty
        info["ended_by_filter"] = ended
        return obs, reward, terminated or ended, truncated, info


class SafeResets(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Start each episode where the filter inside calls the state safe.

    A share ``spread`` (in [0, 1], default 0) of the episodes starts from a state drawn
    uniformly in the certificate's box whose value clears the filter's threshold by ``margin``
    (default 0.1, in l's units: the verification bounds the share of safe states whose rollout
    fails, not each one, and those lie at the edge); the env takes it as
    ``reset(options={"state": x})``. The other episodes start from the env's own starts, drawn
    again while the value there is below the threshold. A reset given ``options`` passes them
    on as they are. Nothing is found in ``tries`` draws: RuntimeError.
    """

    def __init__(self, env: gym.Env, spread: float = 0.0, margin: float = 0.1, tries: int = 1000) -> None:
        spread = number("spread", spread, low=0, high=1)
        margin = number("margin", margin, low=0)
        tries = integer("tries", tries, low=1)
        gym.utils.RecordConstructorArgs.__init__(self, spread=spread, margin=margin, tries=tries)
        gym.Wrapper.__init__(self, env)
        self.filter = inner_filter(env)
        self.spread, self.margin, self.tries = spread, margin, tries
        data = self.filter.certificate.problem_data
        self._low, self._high = np.asarray(data["state_low"], float), np.asarray(data["state_high"], float)
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if options:
            return self.env.reset(seed=seed, options=options)
        if self._rng.random() < self.spread:
            return self.env.reset(seed=seed, options={"state": self._spread_start()})
        cert, threshold = self.filter.certificate, self.filter.threshold
        for attempt in range(self.tries):
            obs, info = self.env.reset(seed=seed if attempt == 0 else None)
            if cert.value_at(self.filter.look.read_state()) >= threshold:
                return obs, info
        raise RuntimeError(f"none of {self.tries} of the env's own starts is in the filter's safe set "
                           f"(V >= {threshold:g})")

    def _spread_start(self) -> np.ndarray:
        cert, bar = self.filter.certificate, self.filter.threshold + self.margin
        for _ in range(self.tries):
            x = self._rng.uniform(self._low, self._high)
            if cert.value_at(x) >= bar:
                return x
        raise RuntimeError(f"none of {self.tries} states drawn in the certificate's box has V >= {bar:g}")


class ValueObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Append V(x) - threshold of the filter inside (the state's margin over the edge of the safe
    set, clipped to [-10, 10]) to a Box observation, or to the ``"observation"`` entry of a goal
    env's Dict (HER's goals stay as they are): the agent sees how near the filter is. The
    trained agent is then deployed with the same wrappers."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        self.filter = inner_filter(env)
        space = env.observation_space
        self._key = "observation" if isinstance(space, gym.spaces.Dict) and "observation" in space.spaces else None
        flat = space[self._key] if self._key else space
        if not isinstance(flat, gym.spaces.Box) or len(flat.shape) != 1:
            raise TypeError(f"ValueObservation appends to a flat Box observation (or a Dict's 'observation'), "
                            f"got {space}")
        longer = gym.spaces.Box(np.append(flat.low, -10.0).astype(flat.dtype),
                                np.append(flat.high, 10.0).astype(flat.dtype), dtype=flat.dtype)
        self.observation_space = gym.spaces.Dict({**space.spaces, self._key: longer}) if self._key else longer

    def observation(self, observation):
        f = self.filter
        margin = float(np.clip(f.certificate.value_at(f.look.read_state()) - f.threshold, -10.0, 10.0))
        if self._key is None:
            return np.append(observation, margin).astype(self.observation_space.dtype)
        space = self.observation_space[self._key]
        return {**observation, self._key: np.append(observation[self._key], margin).astype(space.dtype)}


class ValueShaping(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Add gamma Phi(x') - Phi(x) to each reward, Phi(x) = scale min(V(x) - threshold, cap): steps
    that approach the edge of the filter's safe set cost, steps away from it earn, and the
    sum over an episode telescopes, so the task's optimal policies stay optimal (potential-based
    shaping). ``gamma``: the agent's discount (SB3's default 0.99); ``cap`` [V's units]: how far
    from the edge the potential stops growing; ``scale``: reward per unit of V."""

    def __init__(self, env: gym.Env, scale: float = 1.0, cap: float = 1.0, gamma: float = 0.99) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, scale=scale, cap=cap, gamma=gamma)
        gym.Wrapper.__init__(self, env)
        self.filter = inner_filter(env)
        self.scale, self.cap = number("scale", scale, low=0), number("cap", cap, low=0)
        self.gamma = number("gamma", gamma, low=0)
        if self.gamma > 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self._potential = 0.0

    def potential(self) -> float:
        f = self.filter
        return self.scale * min(f.certificate.value_at(f.look.read_state()) - f.threshold, self.cap)

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self._potential = self.potential()
        return out

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        before, self._potential = self._potential, self.potential()
        return obs, float(reward) + self.gamma * self._potential - before, terminated, truncated, info
