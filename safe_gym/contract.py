"""What the package asks of an env, as typed protocols, and what each capability buys.

An env is read through its ``unwrapped`` object. This package's own envs offer the
capabilities themselves; any other Gymnasium env gets them from a few functions through
``safe_gym.adapt`` (``safe_gym.adapter``), without its code being touched.

=====================  ==================================  ===========================================
capability             what the env offers                 what it buys
=====================  ==================================  ===========================================
``SafetyProblem``      ``state_low``, ``state_high``,      a certificate: the analysis box, l(x),
                       ``failure_margin(x)``, ``horizon``  the horizon (``compute_certificate``)
                       (``periodic_dims``, ``state_names``)
``ReadableState``      ``state`` (float64 [n])             a filter that judges the live state
``SettableState``      ``reset(options={"state": x})``     black-box transitions from any state
                       and a step length ``dt``            (env copies), look-ahead filtering,
                                                           verification rollouts, safe resets
``Simulator``          ``simulate(x, u, dt)`` batched,     the same, batched: fast collection,
                       ``sim_dt``                          verification by default
``FullState``          ``partial_state = True``,           for an env whose state does not determine
                       ``full_state``,                     it (the quadruped): the filter predicts
                       ``reset(options={"full_state"})``   from the full state of the live env
``VisitedTransitions`` ``visited_transitions(path, ...)``  learning from visited states where states
                                                           cannot be drawn (the quadruped)
``filter_preset``      a dict of the filter's rules         the filter's own rules for this env where
                       (``admit``, ``intervene``,           its defaults do not suffice (an adapted
                       ``outside``)                         env's ``adapt(..., filter_preset=)``)
=====================  ==================================  ===========================================

The failure margin l(x) > 0 outside the failure set, <= 0 inside, takes a batch [B, n]
(numpy or torch; the adapter gives a user's function numpy alone). An env sets
``info["failure"]`` on a step that entered the failure set (the adapter sets it from l
where the env does not).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

__all__ = ["PROBLEM_FIELDS", "FullState", "ReadableState", "SafetyProblem", "Simulator", "VisitedTransitions",
           "has_full_state", "missing_problem", "require_problem", "visited_transitions"]

# The fields a safety problem cannot do without (``periodic_dims``, ``state_names`` are optional).
PROBLEM_FIELDS = ("state_low", "state_high", "failure_margin", "horizon")


@runtime_checkable
class SafetyProblem(Protocol):
    """The safety problem as plain data: the analysis box, l(x) and the horizon [s]."""

    state_low: Sequence[float]
    state_high: Sequence[float]
    horizon: float

    def failure_margin(self, x: Any) -> Any:
        """l(x): [B, n] -> [B], <= 0 inside the failure set."""


@runtime_checkable
class ReadableState(Protocol):
    """The env's current state, float64 [n]."""

    @property
    def state(self) -> np.ndarray: ...


@runtime_checkable
class Simulator(Protocol):
    """A batched simulator: the state ``dt`` seconds later under constant controls."""

    sim_dt: float

    def simulate(self, x: Any, u: Any, dt: float) -> Any:
        """x [B, n], u [B, m] (torch, or numpy) -> [B, n] of x's type."""


@runtime_checkable
class FullState(Protocol):
    """An env whose ``state`` does not determine it: ``full_state`` does, and
    ``reset(options={"full_state": s})`` restores it."""

    partial_state: bool

    @property
    def full_state(self) -> np.ndarray: ...


@runtime_checkable
class VisitedTransitions(Protocol):
    """An env whose states cannot be drawn at will: it collects transitions along its own runs."""

    def visited_transitions(self, path, seed: int = 0, progress: bool = True) -> dict: ...


def has_full_state(env: gym.Env) -> bool:
    """Whether the env offers the full-state capability (``partial_state`` true, a ``full_state``):
    then its ``state`` does not determine it, and predictions and rollouts start from full states."""
    base = env.unwrapped
    return bool(getattr(base, "partial_state", False)) and hasattr(base, "full_state")


def visited_transitions(env: gym.Env):
    """The env's ``visited_transitions`` method where it offers one (states it cannot be put in at
    will: learn from the transitions of its own runs), else None."""
    return getattr(env.unwrapped, "visited_transitions", None)


def missing_problem(env: gym.Env, given: dict | None = None) -> list[str]:
    """The required problem fields neither the env (unwrapped) nor ``given`` supply."""
    base, given = env.unwrapped, given or {}
    return [k for k in PROBLEM_FIELDS if given.get(k) is None and getattr(base, k, None) is None]


def require_problem(env: gym.Env, called: str, given: dict | None = None) -> None:
    """Raise a ValueError naming what is missing and how to supply it, for the function ``called``."""
    missing = missing_problem(env, given)
    if missing:
        name = type(env.unwrapped).__name__
        raise ValueError(f"{called}: {name} does not describe its safety problem ({', '.join(missing)} missing). "
                         f"Wrap it first: env = safe_gym.adapt(env, {', '.join(k + '=...' for k in missing)}, "
                         "state=..., set_state=...) (docs/envs.md), and pass the adapted env everywhere")
