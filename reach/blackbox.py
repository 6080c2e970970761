"""The black-box protocol and the flow estimate f^(x, u) = wrap(x_next - x) / dt.

A black box is anything that, given states x [B, n] and controls u [B, m],
returns the states one step later and the step length. ``reach`` never sees
equations; everything it knows about the dynamics comes through ``step``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import torch

from reach._checks import as_batch, check_finite, check_same_batch
from reach.problem import ReachProblem

__all__ = ["BlackBox", "flow", "flow_columns", "flow_one"]


@runtime_checkable
class BlackBox(Protocol):
    """Batched transitions of a dynamical system.

    ``step(x, u)`` takes x: [B, n] and u: [B, m] (same dtype and device) and
    returns ``(x_next, dt)``: x_next [B, n], the state dt seconds later under the
    constant control u. Each row is an independent query.
    """

    state_dim: int
    control_dim: int

    def step(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, float]: ...


def flow_columns(blackbox: BlackBox, problem: ReachProblem, x: torch.Tensor, u: torch.Tensor) -> list[torch.Tensor]:
    """``flow`` as a list of n columns [B], without input checks: for fused inner
    loops that have checked their inputs and reduce over the columns directly."""
    x_next, dt = blackbox.step(x, u)
    diff = problem.wrap_difference_columns([a - b for a, b in zip(x_next.unbind(-1), x.unbind(-1))])
    return [d / dt for d in diff]


def flow(blackbox: BlackBox, problem: ReachProblem, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Finite-difference flow of the black box: [B, n] in state units per second.

    x: [B, n] states, u: [B, m] controls. Periodic coordinates of x_next - x are
    wrapped into half a period, so a heading that crosses +-pi gives its true
    small change, not 2*pi/dt. Raises ValueError for bad shapes or non-finite
    inputs and RuntimeError when the black box returns non-finite states.
    """
    x = as_batch("x", x, problem.state_dim)
    u = as_batch("u", u, problem.control_dim)
    check_same_batch(x=x, u=u)
    x_next, dt = blackbox.step(x, u)
    if x_next.shape != x.shape:
        raise RuntimeError(f"black box returned shape {tuple(x_next.shape)} for states of shape {tuple(x.shape)}")
    if not dt > 0:
        raise RuntimeError(f"black box returned a non-positive step dt={dt}")
    try:
        check_finite("x_next", x_next)
    except ValueError as e:
        raise RuntimeError(f"black box returned non-finite states: {e}") from None
    return problem.wrap_difference(x_next - x) / dt


def flow_one(blackbox, problem: ReachProblem, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``flow`` for one state in numpy, for per-step callers (the safety filter).

    Needs a black box with ``step_one(x [n], u [m]) -> x_next [n]`` and a step
    length ``dt``; x [n], u [m] float64 -> [n]. Inputs are not checked.
    """
    diff = blackbox.step_one(x, u) - x
    for d, period in zip(problem.periodic_dims, problem.periods):
        diff[d] = (diff[d] + period / 2) % period - period / 2
    return diff / blackbox.dt
