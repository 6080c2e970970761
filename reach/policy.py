"""Safe policies: from a value function and a Hamiltonian estimator, or (later)
from a learned controller u_psi. One interface: ``policy(x, t) -> u``."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from reach._checks import as_batch
from reach.hamiltonian.base import Hamiltonian
from reach.value import ValueFunction

__all__ = ["Policy", "ValueGradientPolicy"]


@runtime_checkable
class Policy(Protocol):
    """x: [B, n] states, t: paper time (0 = the full horizon) -> [B, m] controls."""

    control_dim: int

    def __call__(self, x: torch.Tensor, t: float = 0.0) -> torch.Tensor: ...


class ValueGradientPolicy:
    """u*(x) = argmax over the estimator's candidate controls of <grad V(x, t), f^(x, u)>.

    For Ham-CA that is the control-box vertex that pushes V up fastest: the
    optimal control of the HJB equation the value function solves.
    """

    def __init__(self, value: ValueFunction, hamiltonian: Hamiltonian) -> None:
        self.value, self.hamiltonian = value, hamiltonian
        self.control_dim = hamiltonian.control_dim

    def __call__(self, x: torch.Tensor, t: float = 0.0) -> torch.Tensor:
        x = as_batch("x", x, self.hamiltonian.state_dim)
        p = self.value.grad(x, t).to(x.dtype)
        return self.hamiltonian.optimal_control(x, p)
