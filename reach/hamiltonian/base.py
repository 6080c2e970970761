"""The one interface every Hamiltonian estimator implements.

For an avoid problem the controller maximises, so

    H(x, p) = max_{u in U} <p, f(x, u)>,     u*(x, p) = argmax of the same,

and ``dissipation(x)`` bounds |dH/dp_i| = |f_i| over U, which the grid solver's
Lax-Friedrichs scheme needs for stability.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch

from reach._checks import as_batch, check_same_batch

__all__ = ["Hamiltonian"]


class Hamiltonian(ABC):
    """H(x, p) -> [B], optimal_control(x, p) -> [B, m], dissipation(x) -> [B, n].

    x: [B, n] states, p: [B, n] costates (value gradients). Public methods check
    their inputs (shape, finiteness) and raise ValueError naming the argument;
    subclasses implement the unchecked ``_evaluate`` and ``_dissipation``.
    """

    def __init__(self, state_dim: int, control_dim: int) -> None:
        self.state_dim = int(state_dim)
        self.control_dim = int(control_dim)

    def __call__(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The Hamiltonian H(x, p): [B]."""
        return self.evaluate(x, p)[0]

    def optimal_control(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The maximising control u*(x, p): [B, m]."""
        return self.evaluate(x, p)[1]

    def evaluate(self, x: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(H, u*)`` in one pass: [B] and [B, m]."""
        x, p = self._check(x, p)
        return self._evaluate(x, p)

    def dissipation(self, x: torch.Tensor) -> torch.Tensor:
        """alpha(x): [B, n], alpha_i >= |dH/dp_i| = max over U of |f_i(x, u)|."""
        x = as_batch("x", x, self.state_dim)
        return self._dissipation(x)

    def _check(self, x, p) -> tuple[torch.Tensor, torch.Tensor]:
        x = as_batch("x", x, self.state_dim)
        p = as_batch("p", p, self.state_dim)
        check_same_batch(x=x, p=p)
        if p.dtype != x.dtype or p.device != x.device:
            raise ValueError(f"p ({p.dtype}, {p.device}) must match x ({x.dtype}, {x.device})")
        return x, p

    @abstractmethod
    def _evaluate(self, x: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...

    @abstractmethod
    def _dissipation(self, x: torch.Tensor) -> torch.Tensor: ...
