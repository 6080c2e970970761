"""The reachability problem as plain data: state and control boxes, periodic
dimensions, the failure margin l(x) and the horizon T."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from reach._checks import as_batch

__all__ = ["Box", "ReachProblem"]


@dataclass(frozen=True)
class Box:
    """An axis-aligned box ``{x : low <= x <= high}`` in R^d.

    ``low`` and ``high`` are tuples of floats of equal length with ``low <= high``.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]

    def __post_init__(self) -> None:
        low = tuple(float(v) for v in self.low)
        high = tuple(float(v) for v in self.high)
        if len(low) != len(high) or not low:
            raise ValueError(f"Box: low and high need the same non-zero length, got {len(low)} and {len(high)}")
        for i, (lo, hi) in enumerate(zip(low, high)):
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"Box: bounds must be finite, dimension {i} has [{lo}, {hi}]")
            if lo > hi:
                raise ValueError(f"Box: low > high in dimension {i}: {lo} > {hi}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def dim(self) -> int:
        return len(self.low)

    def tensors(self, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """``(low, high)`` as tensors of shape [d]."""
        return (torch.tensor(self.low, device=device, dtype=dtype),
                torch.tensor(self.high, device=device, dtype=dtype))

    def center(self, device=None, dtype=torch.float32) -> torch.Tensor:
        lo, hi = self.tensors(device, dtype)
        return (lo + hi) / 2

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, d] -> [B] bool, True where every coordinate lies in the box."""
        x = as_batch("x", x, self.dim)
        lo, hi = self.tensors(x.device, x.dtype)
        return ((x >= lo) & (x <= hi)).all(dim=-1)

    def sample(self, n: int, generator: torch.Generator | None = None,
               device=None, dtype=torch.float32) -> torch.Tensor:
        """n points drawn uniformly and independently per dimension: [n, d]."""
        lo, hi = self.tensors(device, dtype)
        r = torch.rand(n, self.dim, generator=generator, device=device, dtype=dtype)
        return lo + (hi - lo) * r

    def corners(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """The 2^d vertices, [2^d, d]; vertex k takes ``high`` in dimension i when
        bit i of k is set."""
        lo, hi = self.tensors(device, dtype)
        k = torch.arange(2 ** self.dim, device=device)
        bits = ((k[:, None] >> torch.arange(self.dim, device=device)) & 1).bool()
        return torch.where(bits, hi, lo)


@dataclass(frozen=True)
class ReachProblem:
    """An avoid problem: keep ``l(x(t)) > 0`` for t in [0, horizon].

    state_box:      the region of interest (the grid box), Box of dim n.
    control_box:    the admissible controls U, Box of dim m.
    failure_margin: l(x): [B, n] tensor -> [B] tensor, <= 0 inside the failure set.
    horizon:        T in seconds.
    periodic_dims:  state dimensions that wrap; their period is the box width
                    (e.g. a heading on [-pi, pi]).
    """

    state_box: Box
    control_box: Box
    failure_margin: Callable[[torch.Tensor], torch.Tensor] = field(compare=False)
    horizon: float
    periodic_dims: tuple[int, ...] = ()
    state_names: tuple[str, ...] | None = None
    control_names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        n = self.state_box.dim
        dims = tuple(int(d) for d in self.periodic_dims)
        if any(d < 0 or d >= n for d in dims) or len(set(dims)) != len(dims):
            raise ValueError(f"ReachProblem: periodic_dims {dims} must be distinct indices in [0, {n})")
        object.__setattr__(self, "periodic_dims", dims)
        if not (math.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"ReachProblem: horizon must be a positive number of seconds, got {self.horizon}")
        for d in dims:
            if self.state_box.high[d] <= self.state_box.low[d]:
                raise ValueError(f"ReachProblem: periodic dimension {d} needs a box of positive width")
        for name, names, dim in (("state_names", self.state_names, n),
                                 ("control_names", self.control_names, self.control_box.dim)):
            if names is not None and len(names) != dim:
                raise ValueError(f"ReachProblem: {name} has {len(names)} entries for {dim} dimensions")

    @property
    def state_dim(self) -> int:
        return self.state_box.dim

    @property
    def control_dim(self) -> int:
        return self.control_box.dim

    @property
    def periods(self) -> tuple[float, ...]:
        """The period of each periodic dimension, in the order of ``periodic_dims``."""
        return tuple(self.state_box.high[d] - self.state_box.low[d] for d in self.periodic_dims)

    def widened(self, by) -> ReachProblem:
        """The same problem on a box extended by ``by[i] >= 0`` past both faces of each
        coordinate (0 on periodic ones): a solver's domain that holds trajectories
        leaving the region of interest through an outflow face."""
        by = tuple(float(b) for b in by)
        if len(by) != self.state_dim or not all(math.isfinite(b) and b >= 0 for b in by):
            raise ValueError(f"widen by one finite amount >= 0 per state coordinate ({self.state_dim}), got {by}")
        if any(by[d] for d in self.periodic_dims):
            raise ValueError(f"periodic coordinates {self.periodic_dims} cannot be widened, got {by}")
        box = Box(tuple(lo - b for lo, b in zip(self.state_box.low, by)),
                  tuple(hi + b for hi, b in zip(self.state_box.high, by)))
        return dataclasses.replace(self, state_box=box)

    def wrap_difference(self, dx: torch.Tensor) -> torch.Tensor:
        """Map differences of periodic coordinates into [-P/2, P/2): dx [..., n]."""
        if not self.periodic_dims:
            return dx
        # Stacking on a new leading axis and moving it last keeps each column
        # contiguous, which lets torch.compile vectorise whoever reads them.
        return torch.stack(self.wrap_difference_columns(list(dx.unbind(-1))), 0).movedim(0, -1)

    def wrap_difference_columns(self, cols: list[torch.Tensor]) -> list[torch.Tensor]:
        """``wrap_difference`` on a list of n columns [...] (no stacking)."""
        cols = list(cols)
        for d, period in zip(self.periodic_dims, self.periods):
            cols[d] = torch.remainder(cols[d] + period / 2, period) - period / 2
        return cols

    def wrap_state(self, x: torch.Tensor) -> torch.Tensor:
        """Map periodic coordinates of states x [..., n] into [low, high)."""
        if not self.periodic_dims:
            return x
        cols = list(x.unbind(-1))
        for d, period in zip(self.periodic_dims, self.periods):
            lo = self.state_box.low[d]
            cols[d] = torch.remainder(cols[d] - lo, period) + lo
        return torch.stack(cols, 0).movedim(0, -1)

    def margin(self, x: torch.Tensor) -> torch.Tensor:
        """l(x) for x: [B, n], checked: returns [B]."""
        x = as_batch("x", x, self.state_dim)
        out = torch.as_tensor(self.failure_margin(x))
        if out.shape != x.shape[:1]:
            raise ValueError(f"failure_margin returned shape {tuple(out.shape)} for {x.shape[0]} states; "
                             f"it must return one value per state")
        return out
