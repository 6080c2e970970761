"""The reachability problem an environment describes, as a ``reach.ReachProblem``."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from reach import Box, ReachProblem
from reach.hamiltonian import ControlAffineHamiltonian
from safe_gym.contract import require_problem

__all__ = ["problem_from_env", "reference_hamiltonian"]


class _AsTensor:
    """l(x) as a torch tensor, whatever the env's margin returns (a class, not a
    lambda: a problem must pickle to reach worker processes)."""

    def __init__(self, margin: Callable) -> None:
        self.margin = margin

    def __call__(self, x):
        return torch.as_tensor(self.margin(x))


def problem_from_env(env: gym.Env, *, state_low: Sequence[float] | None = None,
                     state_high: Sequence[float] | None = None,
                     periodic_dims: Sequence[int] | None = None,
                     failure_margin: Callable | None = None, horizon: float | None = None,
                     state_names: Sequence[str] | None = None, called: str = "problem_from_env") -> ReachProblem:
    """Read the env's plain-data safety description; arguments fill in or override it.

    The env (its ``unwrapped``) may define ``state_low``, ``state_high``,
    ``periodic_dims``, ``failure_margin(x)``, ``horizon`` and ``state_names``;
    the control box is its action space. An env nobody here wrote defines none
    of them: give it them with ``safe_gym.adapt`` (``safe_gym.contract``), or pass them as
    arguments here. ``failure_margin`` maps a [B, n] batch to [B] (<= 0 inside the failure
    set). ``called``: the function the user called, for the error that names what is missing.
    """
    base = env.unwrapped
    given = dict(state_low=state_low, state_high=state_high, periodic_dims=periodic_dims,
                 failure_margin=failure_margin, horizon=horizon, state_names=state_names)
    data = {k: v if v is not None else getattr(base, k, None) for k, v in given.items()}
    require_problem(env, called, data)
    space = env.action_space
    bounded = isinstance(space, gym.spaces.Box) and np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
    if not bounded:
        raise ValueError(f"the action space must be a bounded Box (the control box), got {space}")
    margin = data["failure_margin"]
    return ReachProblem(
        state_box=Box(tuple(np.asarray(data["state_low"], dtype=float)),
                      tuple(np.asarray(data["state_high"], dtype=float))),
        control_box=Box(tuple(space.low.astype(float)), tuple(space.high.astype(float))),
        failure_margin=_AsTensor(margin),
        horizon=float(data["horizon"]),
        periodic_dims=tuple(data["periodic_dims"] or ()),
        state_names=None if data["state_names"] is None else tuple(data["state_names"]),
        control_names=getattr(base, "control_names", None),
    )


def reference_hamiltonian(env: gym.Env, problem: ReachProblem) -> ControlAffineHamiltonian:
    """The exact Hamiltonian of an env that publishes its white-box model.

    Needs ``env.unwrapped.drift(x)`` and ``input_matrix(x)`` (x' = f0 + G u);
    for ground truth and tests, never for certificates of black boxes.
    """
    base = env.unwrapped
    if not (hasattr(base, "drift") and hasattr(base, "input_matrix")):
        raise ValueError(f"{type(base).__name__} publishes no white-box model (drift, input_matrix)")
    return ControlAffineHamiltonian(base.drift, base.input_matrix, problem.control_box, problem.state_dim)
