"""Stable-Baselines3 under the filter: an env factory for ``make_vec_env`` and a callback that
puts the filter's figures in SB3's logger.

>>> from stable_baselines3 import PPO
>>> from stable_baselines3.common.env_util import make_vec_env
>>> from safe_gym.sb3 import SafetyLogger, filtered
>>> venv = make_vec_env(filtered("safe_gym/Bicycle-v0", "bike.cert"), n_envs=2,
...                     monitor_kwargs={"info_keywords": ("safety_episode",)})  # doctest: +SKIP
>>> PPO("MlpPolicy", venv).learn(100_000, callback=SafetyLogger())              # doctest: +SKIP

``filtered`` loads the certificate inside each worker (no certificate or simulator is
pickled across processes, so ``SubprocVecEnv`` works as ``DummyVecEnv`` does), and, given to
``make_vec_env`` as its env, puts SB3's ``Monitor`` outside the filter, where it sees the
filter's ``info["safety_episode"]``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch

from safe_gym.certificate import Certificate
from safe_gym.filter import SafetyFilterWrapper

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError as e:  # the sb3 extra
    raise ImportError("safe_gym.sb3 needs Stable-Baselines3: pip install 'safe-gym-reach[sb3]'") from e

__all__ = ["AppliedActions", "SafetyLogger", "filtered"]


def filtered(env_id: str, certificate: str | os.PathLike, *, env_kwargs: dict | None = None,
             **filter_options) -> Callable[..., gym.Env]:
    """A factory ``make()`` -> ``SafetyFilterWrapper(gym.make(env_id, **env_kwargs), cert)``
    with the certificate folder loaded (and checked) in the process that makes the env. ``make_vec_env``
    calls it once per env; its keywords (``env_kwargs=`` of ``make_vec_env``) reach gym.make."""
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a registered Gymnasium id, got {type(env_id).__name__}")
    base = dict(env_kwargs or {})

    def make(**kwargs) -> gym.Env:
        import safe_gym  # noqa: F401 - registers the ids in a fresh worker

        env = gym.make(env_id, **{**base, **kwargs})
        return SafetyFilterWrapper(env, Certificate.load(certificate, env=env), **filter_options)

    return make


class SafetyLogger(BaseCallback):
    """Log the filter's figures to SB3's logger (TensorBoard, CSV, stdout as configured) at the
    end of each rollout: ``safety/interventions_per_step``, ``safety/correction`` (mean
    ||applied - proposed|| over the action box's widths, 0 where the agent's action passed),
    ``safety/threshold``, and the totals since training began ``safety/failures`` (steps that
    touched the failure set: ``info["cost"] > 0``) and ``safety/steps``. The totals are also
    attributes (``failures``, ``steps``, ``interventions``) for a script to read afterwards.
    Works with any VecEnv whose envs are ``SafetyFilterWrapper`` s (or wrap one)."""

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.failures = self.steps = self.interventions = 0
        self._window = [0, 0, 0.0]  # steps, interventions, summed correction
        self._threshold = math.nan

    def _on_training_start(self) -> None:
        space = self.training_env.action_space
        self._width = np.where(space.high > space.low, space.high - space.low, 1.0).astype(np.float64)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            safety = _safety(info)
            self.steps += 1
            self.failures += float(info.get("cost", 0.0)) > 0
            self._window[0] += 1
            if safety["intervened"]:
                self.interventions += 1
                self._window[1] += 1
                gap = (np.asarray(safety["applied_action"], np.float64) - np.asarray(safety["agent_action"],
                                                                                     np.float64)) / self._width
                self._window[2] += float(np.linalg.norm(gap))
            self._threshold = float(safety["threshold"])
        return True

    def _on_rollout_end(self) -> None:
        steps, interventions, correction = self._window
        if steps:
            self.logger.record("safety/interventions_per_step", interventions / steps)
            self.logger.record("safety/correction", correction / steps)
        self.logger.record("safety/threshold", self._threshold)
        self.logger.record("safety/failures", self.failures)
        self.logger.record("safety/steps", self.steps)
        self._window = [0, 0, 0.0]


class AppliedActions(BaseCallback):
    """Store the action the filter applied, not the one the agent proposed, in the algorithm's
    buffer on the steps it intervened, so that the policy learns from what was executed (the
    transition in the buffer is then the one that happened).

    PPO, A2C (on-policy): the rollout buffer's action and its log-probability under the policy
    that collected it, recomputed for the applied action. SAC, TD3 (off-policy): the replay
    buffer's action, scaled as SB3 scales it. Steps the filter passed are left as they are. Put
    it in the same ``callback=`` list as ``SafetyLogger``; other than Box actions: TypeError."""

    def _on_training_start(self) -> None:
        space = self.training_env.action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"AppliedActions writes Box actions into SB3's buffers, got an action space {space}")

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        rows = [i for i, info in enumerate(infos) if _safety(info)["intervened"]]
        if not rows:
            return True
        applied = np.stack([np.asarray(infos[i]["safety"]["applied_action"], np.float32) for i in rows])
        policy = self.model.policy
        if "buffer_actions" in self.locals:  # off-policy: the buffer holds actions scaled to [-1, 1]
            self.locals["buffer_actions"][rows] = policy.scale_action(applied)
            return True
        if policy.squash_output:
            applied = policy.scale_action(applied)
        self.locals["actions"][rows] = applied.reshape(self.locals["actions"][rows].shape)
        obs = self.locals["obs_tensor"]
        obs = {k: v[rows] for k, v in obs.items()} if isinstance(obs, dict) else obs[rows]
        with torch.no_grad():
            _, log_prob, _ = policy.evaluate_actions(obs, torch.as_tensor(applied, device=policy.device))
        self.locals["log_probs"][rows] = log_prob
        return True


def _safety(info: dict) -> dict:
    safety = info.get("safety")
    if safety is None:
        raise RuntimeError("the safe_gym.sb3 callbacks need a SafetyFilterWrapper in each env: an info has no "
                           "'safety'")
    return safety
