"""The one interface every Hamiltonian estimator implements.

For an avoid problem the controller maximises, so

    H(x, p) = max_{u in U} <p, f(x, u)>,     u*(x, p) = argmax of the same,

and ``dissipation(x)`` bounds |dH/dp_i| = |f_i| over U, which the grid solver's
Lax-Friedrichs scheme needs for stability.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch

from reach._checks import as_batch, check_same_batch

__all__ = ["FrozenHamiltonian", "Hamiltonian", "compact_columns"]


def compact_columns(columns: Sequence[torch.Tensor]) -> list[torch.Tensor | float]:
    """Columns with constants replaced by Python floats and repeats by one shared tensor.

    A frozen Hamiltonian reads its cached columns at every node at every stage
    of a solve, so memory traffic is its cost: a column that is the same number
    everywhere (a control's own rate, an entry of G) or equal to another column
    (a coordinate no control affects) need not be read twice.
    """
    out: list[torch.Tensor | float] = []
    kept: list[torch.Tensor] = []
    for col in columns:
        first = col.reshape(-1)[0]
        if bool((col == first).all()):
            out.append(float(first))
            continue
        same = next((k for k in kept if torch.equal(k, col)), None)
        if same is None:
            kept.append(col)
        out.append(col if same is None else same)
    return out


class FrozenHamiltonian(ABC):
    """H at a fixed set of states laid out in some shape S (a grid, say).

    Costates come as n tensors of shape S (one per state dimension) and H comes
    back in shape S. Whatever depends on the states alone (a black box's flows,
    a model's drift) is computed once, when freezing: a grid solve evaluates H
    at the same nodes hundreds of times. Pure tensor code, so torch.compile can
    fuse it into the solver's stencil kernel.
    """

    @abstractmethod
    def hamiltonian(self, p: Sequence[torch.Tensor]) -> torch.Tensor: ...

    @abstractmethod
    def dissipation(self) -> list[torch.Tensor | float]:
        """alpha_i >= |dH/dp_i| at every state: n tensors of shape S (or floats, where constant)."""


class _EvaluateInChunks(FrozenHamiltonian):
    """The generic frozen form: call the estimator on chunks of states."""

    def __init__(self, hamiltonian: Hamiltonian, states: torch.Tensor, shape: tuple[int, ...], chunk_size: int):
        self.h, self.states, self.shape, self.chunk_size = hamiltonian, states, shape, chunk_size

    def hamiltonian(self, p):
        flat = torch.stack([q.reshape(-1) for q in p], dim=1)
        out = [self.h._evaluate(self.states[i:i + self.chunk_size], flat[i:i + self.chunk_size])[0]
               for i in range(0, flat.shape[0], self.chunk_size)]
        return torch.cat(out).reshape(self.shape)

    def dissipation(self):
        alpha = torch.cat([self.h._dissipation(self.states[i:i + self.chunk_size])
                           for i in range(0, self.states.shape[0], self.chunk_size)])
        return [a.reshape(self.shape) for a in alpha.unbind(1)]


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

    def candidate_controls(self) -> torch.Tensor | None:
        """[K, m] controls, the same at every state, among which ``optimal_control``
        picks the best <p, f^>; None when the candidates depend on the state or
        are drawn afresh. Lets a caller choose the safe action for one state cheaply."""
        return None

    def evaluate(self, x: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(H, u*)`` in one pass: [B] and [B, m]."""
        x, p = self._check(x, p)
        return self._evaluate(x, p)

    def dissipation(self, x: torch.Tensor) -> torch.Tensor:
        """alpha(x): [B, n], alpha_i >= |dH/dp_i| = max over U of |f_i(x, u)|."""
        x = as_batch("x", x, self.state_dim)
        return self._dissipation(x)

    def frozen(self, states: torch.Tensor, shape: Sequence[int] | None = None,
               chunk_size: int = 2 ** 16) -> FrozenHamiltonian:
        """H restricted to ``states`` [N, n], reshaped to ``shape`` (default [N]).

        Estimators with state-only parts override this to compute them once;
        the default evaluates the estimator on chunks of ``chunk_size`` states.
        """
        states = as_batch("states", states, self.state_dim)
        shape = (states.shape[0],) if shape is None else tuple(shape)
        if torch.Size(shape).numel() != states.shape[0]:
            raise ValueError(f"shape {shape} does not hold {states.shape[0]} states")
        return self._frozen(states, shape, chunk_size)

    def _frozen(self, states, shape, chunk_size) -> FrozenHamiltonian:
        return _EvaluateInChunks(self, states, shape, chunk_size)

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
