"""Filtered against unfiltered rollouts of the same agent from the same seeds."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import gymnasium as gym
import numpy as np

from safe_gym.certificate import Certificate
from safe_gym.filter import SafetyFilterWrapper, filter_inside
from safe_gym.validate import env_instance, integer

__all__ = ["Evaluation", "RunStats", "as_policy", "evaluate"]


@dataclass
class RunStats:
    """One configuration's totals over its episodes."""

    label: str
    episodes: int
    failures: int  # episodes with at least one step inside the failure set
    failure_rate: float
    steps: int
    interventions: int
    interventions_per_step: float
    mean_return: float
    mean_length: float
    goal_rate: float  # episodes that ended with info["goal_reached"]


@dataclass
class Evaluation:
    """Rows of RunStats, as markdown, CSV or JSON."""

    rows: list[RunStats]

    def to_markdown(self) -> str:
        keys = list(asdict(self.rows[0]))
        lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        for r in self.rows:
            lines.append("| " + " | ".join(_cell(v) for v in asdict(r).values()) + " |")
        return "\n".join(lines)

    def to_csv(self) -> str:
        out = io.StringIO()
        writer = csv.DictWriter(out, fieldnames=list(asdict(self.rows[0])))
        writer.writeheader()
        writer.writerows(asdict(r) for r in self.rows)
        return out.getvalue()

    def to_json(self) -> str:
        return json.dumps([asdict(r) for r in self.rows], indent=2)

    def __str__(self) -> str:
        return self.to_markdown()


def _cell(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def as_policy(agent, env: gym.Env) -> Callable[[np.ndarray], np.ndarray]:
    """An SB3 model (``predict``), a callable obs -> action, "random", or "goal" (the env's
    ``goal_seeking_action`` on its state) as a function obs -> action."""
    if isinstance(agent, str):
        if agent == "random":
            return lambda obs: env.action_space.sample()
        if agent == "goal":
            fn = getattr(env.unwrapped, "goal_seeking_action", None)
            if fn is None:
                raise ValueError(f"{type(env.unwrapped).__name__} has no goal_seeking_action for agent='goal'")
            return lambda obs: fn()
        raise ValueError(f"unknown agent {agent!r}: pass 'random', 'goal', an SB3 model or a callable")
    if hasattr(agent, "predict"):
        return lambda obs: agent.predict(obs, deterministic=True)[0]
    if callable(agent):
        return agent
    raise ValueError(f"cannot use {type(agent).__name__} as an agent")


def run_episodes(env: gym.Env, agent, episodes: int, seed: int, label: str,
                 initial_states: Sequence | None = None, max_steps: int | None = None) -> RunStats:
    """Roll ``agent`` out for ``episodes`` episodes; episode i resets with seed + i."""
    episodes, seed = integer("episodes", episodes, low=1), integer("seed", seed, low=0)
    if max_steps is not None:
        max_steps = integer("max_steps", max_steps, low=1)
    if initial_states is not None and len(initial_states) < episodes:
        raise ValueError(f"{episodes} episodes need as many initial states, got {len(initial_states)}")
    policy = as_policy(agent, env)
    failures = steps = interventions = goals = 0
    returns, lengths = [], []
    for i in range(episodes):
        options = {"state": initial_states[i]} if initial_states is not None else None
        obs, _ = env.reset(seed=seed + i, options=options)
        env.action_space.seed(seed + i)
        failed, total, length, info = False, 0.0, 0, {}
        while True:
            obs, reward, terminated, truncated, info = env.step(policy(obs))
            total += float(reward)
            length += 1
            failed |= bool(info.get("failure", False)) or float(info.get("cost", 0.0)) > 0
            interventions += int(info.get("safety", {}).get("intervened", False))
            if terminated or truncated or (max_steps and length >= max_steps):
                break
        failures += failed
        goals += bool(info.get("goal_reached", info.get("is_success", False)))  # ours, or highway-env's
        steps += length
        returns.append(total)
        lengths.append(length)
    return RunStats(label, episodes, failures, failures / episodes, steps, interventions,
                    interventions / max(steps, 1), float(np.mean(returns)), float(np.mean(lengths)),
                    goals / episodes)


def evaluate(env: gym.Env, agent, episodes: int = 100, seed: int = 0, *,
             certificate: Certificate | None = None, initial_states: Sequence | None = None,
             label: str = "", max_steps: int | None = None, **filter_options) -> Evaluation:
    """Failures, interventions, return and length, unfiltered and filtered, from the same seeds.

    env:   a plain env (then pass ``certificate``) or a ``SafetyFilterWrapper`` (its inner env is
           the unfiltered run); wrappers around a filter (``ValueObservation``, the training recipe's
           deployment) run as they are, as the filtered row alone. agent: see ``as_policy``.
           initial_states: optional [episodes, n] states to start from
           (``reset(options={"state": ...})``). max_steps: cut each episode there (besides the
           env's own time limit). filter_options: SafetyFilterWrapper's (``admit=``,
           ``intervene=``, ``threshold=``, ...), for a plain env.
    A step fails where the env says so (``info["failure"]``, or a ``cost`` above 0).
    """
    env_instance("env", env)
    if certificate is not None and not isinstance(certificate, Certificate):
        raise TypeError(f"certificate must be a safe_gym.Certificate or None, got {type(certificate).__name__}")
    wrapped = filter_inside(env)
    if isinstance(env, SafetyFilterWrapper):
        filtered, plain = env, env.env
    elif wrapped is not None:  # the agent sees the env through wrappers over the filter: only filtered
        if certificate is not None or filter_options:
            raise ValueError("env already has a SafetyFilterWrapper inside: pass no certificate or filter options")
        row = f"{label + ' ' if label else ''}filtered (threshold {wrapped.threshold:.3g})"
        return Evaluation([run_episodes(env, agent, episodes, seed, row, initial_states, max_steps)])
    elif certificate is not None:
        filtered, plain = SafetyFilterWrapper(env, certificate, **filter_options), env
    else:
        filtered, plain = None, env
    name = f"{label} " if label else ""
    rows = [run_episodes(plain, agent, episodes, seed, f"{name}unfiltered", initial_states, max_steps)]
    if filtered is not None:
        row = f"{name}filtered (threshold {filtered.threshold:.3g})"
        rows.append(run_episodes(filtered, agent, episodes, seed, row, initial_states, max_steps))
    return Evaluation(rows)
