"""The value-function protocol shared by the grid solver and DeepReach.

Times are the paper's: t in [0, T], with V(x, T) = l(x) and the BRT at the full
horizon being {x : V(x, 0) <= 0}. ``t = 0`` (the default) is the full horizon.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

__all__ = ["ValueFunction"]


@runtime_checkable
class ValueFunction(Protocol):
    """V(x, t) and its spatial gradient, batched; saved without pickle."""

    horizon: float

    def value(self, x: torch.Tensor, t: float = 0.0) -> torch.Tensor:
        """x: [B, n] -> [B]."""
        ...

    def grad(self, x: torch.Tensor, t: float = 0.0) -> torch.Tensor:
        """x: [B, n] -> [B, n], dV/dx."""
        ...

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, n] -> [B] bool: where the function is defined (inside its box)."""
        ...

    def save(self, path) -> None: ...
