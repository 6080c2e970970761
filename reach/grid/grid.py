"""A regular grid on a box, hj_reachability's lattice: each axis is
linspace(lo, hi, n) with both ends, except periodic axes, which exclude hi
(spacing (hi - lo) / n) because hi is lo again."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np
import torch

from reach._checks import as_batch

__all__ = ["Grid"]

class Grid:
    """Nodes of a box in R^d.

    >>> g = Grid((0.0, -1.0), (1.0, 1.0), shape=(3, 4), periodic_dims=(1,))
    >>> g.spacing
    (0.5, 0.5)
    >>> g.coordinates[1].tolist()
    [-1.0, -0.5, 0.0, 0.5]
    """

    def __init__(self, lo: Sequence[float], hi: Sequence[float], shape: Sequence[int],
                 periodic_dims: Sequence[int] = ()) -> None:
        if any(isinstance(n, bool) or int(n) != n for n in shape):  # 7.5 nodes is a mistake, not 7
            raise ValueError(f"Grid: nodes per axis must be integers, got shape {tuple(shape)}")
        lo, hi, shape = tuple(map(float, lo)), tuple(map(float, hi)), tuple(map(int, shape))
        if not all(map(math.isfinite, lo + hi)):
            raise ValueError(f"Grid: lo and hi must be finite, got {lo} and {hi}")
        if not (len(lo) == len(hi) == len(shape)) or not shape:
            raise ValueError(f"Grid: lo, hi and shape need the same length, got {len(lo)}, {len(hi)}, {len(shape)}")
        if any(n < 3 for n in shape):
            raise ValueError(f"Grid: every axis needs at least 3 nodes, got shape {shape}")
        if any(h <= low for low, h in zip(lo, hi)):
            raise ValueError(f"Grid: need lo < hi on every axis, got {lo} and {hi}")
        periodic = tuple(sorted(set(int(d) for d in periodic_dims)))
        if any(d < 0 or d >= len(shape) for d in periodic):
            raise ValueError(f"Grid: periodic_dims {periodic} out of range for {len(shape)} axes")
        self.lo, self.hi, self.shape, self.periodic_dims = lo, hi, shape, periodic
        self.spacing = tuple((h - low) / (n if d in periodic else n - 1)
                             for d, (low, h, n) in enumerate(zip(lo, hi, shape)))

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n

    def is_periodic(self, axis: int) -> bool:
        return axis in self.periodic_dims

    @property
    def coordinates(self) -> list[torch.Tensor]:
        """Node coordinates of each axis (float64)."""
        return [self.lo[d] + self.spacing[d] * torch.arange(n, dtype=torch.float64) for d, n in enumerate(self.shape)]

    def states(self, start: int = 0, stop: int | None = None, *, device=None, dtype=torch.float32) -> torch.Tensor:
        """Nodes with flat (C-order) indices in [start, stop), as [stop - start, d]."""
        stop = self.size if stop is None else stop
        flat = torch.arange(start, stop, device=device)
        cols = []
        for d in reversed(range(self.ndim)):
            n = self.shape[d]
            cols.append(self.lo[d] + self.spacing[d] * (flat % n).to(torch.float64))
            flat = flat // n
        return torch.stack(cols[::-1], dim=1).to(dtype)

    def chunks(self, chunk_size: int, **kw) -> Iterator[tuple[int, int, torch.Tensor]]:
        """(start, stop, states) over all nodes, ``chunk_size`` at a time."""
        for start in range(0, self.size, chunk_size):
            stop = min(start + chunk_size, self.size)
            yield start, stop, self.states(start, stop, **kw)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, d] -> [B] bool; periodic axes never leave the grid."""
        x = as_batch("x", x, self.ndim)
        inside = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        for d in range(self.ndim):
            if not self.is_periodic(d):
                inside &= (x[:, d] >= self.lo[d]) & (x[:, d] <= self.hi[d])
        return inside

    def interpolate(self, values: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Multilinear interpolation of node values at states x: [B, d] -> [B] (or [B, k]).

        ``values`` has the grid's shape, optionally with a trailing channel axis of
        size k. States outside the box are clamped to it on non-periodic axes (the
        value at the nearest boundary point); ``contains`` says which ones were.
        """
        x = as_batch("x", x, self.ndim)
        channels = values.ndim == self.ndim + 1
        if tuple(values.shape[: self.ndim]) != self.shape:
            raise ValueError(f"values of shape {tuple(values.shape)} do not match the grid {self.shape}")
        flat = values.reshape(self.size, -1)
        x = x.to(flat.dtype)
        lower, upper, weight = [], [], []
        for d in range(self.ndim):
            n = self.shape[d]
            pos = (x[:, d] - self.lo[d]) / self.spacing[d]
            if self.is_periodic(d):
                pos = torch.remainder(pos, n)
                i0 = pos.floor().clamp(0, n - 1)
                i1 = (i0 + 1) % n
            else:
                pos = pos.clamp(0, n - 1)
                i0 = pos.floor().clamp(0, n - 2)
                i1 = i0 + 1
            lower.append(i0.long())
            upper.append(i1.long())
            weight.append((pos - i0)[:, None])
        out = torch.zeros(x.shape[0], flat.shape[1], dtype=flat.dtype, device=flat.device)
        for corner in range(2 ** self.ndim):
            index = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
            w = torch.ones(x.shape[0], 1, dtype=flat.dtype, device=flat.device)
            for d in range(self.ndim):
                take_upper = (corner >> d) & 1
                index = index * self.shape[d] + (upper[d] if take_upper else lower[d])
                w = w * (weight[d] if take_upper else 1 - weight[d])
            out += w * flat[index]
        return out if channels else out[:, 0]

    def interpolate_one(self, values: np.ndarray, x: Sequence[float]):
        """``interpolate`` for one state, in numpy: ~30 us here instead of a batched call's ~1 ms.

        values: [*shape] or [*shape, k] numpy; x: d floats (the same clamping rule).
        Returns a float, or [k].
        """
        pairs, weight = [], []
        for d in range(self.ndim):
            n = self.shape[d]
            pos = (float(x[d]) - self.lo[d]) / self.spacing[d]
            if self.is_periodic(d):
                pos %= n
                i0 = min(int(pos), n - 1)
            else:
                pos = min(max(pos, 0.0), n - 1.0)
                i0 = min(int(pos), n - 2)
            pairs.append((i0, (i0 + 1) % n))
            weight.append(pos - i0)
        wraps = sum(i1 < i0 for i0, i1 in pairs)
        if wraps == 0:  # a basic slice: a view, no copy
            cube = values[tuple(slice(i0, i0 + 2) for i0, _ in pairs)]
        elif wraps == 1:  # one index list among slices keeps its axis in place
            cube = values[tuple([i0, i1] if i1 < i0 else slice(i0, i0 + 2) for i0, i1 in pairs)]
        else:
            cube = values[np.ix_(*pairs)]
        if values.ndim > self.ndim:  # several channels: numpy, one axis at a time
            for w in weight:
                cube = cube[0] + w * (cube[1] - cube[0])
            return cube
        # One channel: Python floats, leading axis first; 2^d corners are too few
        # for numpy's per-call cost to pay off.
        flat = cube.reshape(-1).tolist()
        for w in weight:
            half = len(flat) // 2
            flat = [a + w * (b - a) for a, b in zip(flat[:half], flat[half:])]
        return flat[0]

    def interpolate_many(self, values: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``interpolate`` for a small batch in numpy: values [*shape], x [B, d] -> [B].

        The same clamping rule in a fixed dozen numpy calls whatever d is (the filter asks
        it of a few states to a hundred, where each call's cost, not the arithmetic, is
        the time): the lower node of every axis at once; the 2^d corners' weights as the
        product over axes of a gather from the [2d, B] table of (1 - w, w); their flat
        indices as the lower corner's plus the corners' bits times each axis's step to its
        upper node (back to node 0 across a periodic seam). Arrays keep the batch as their
        inner axis: numpy broadcasts slowly over a short one.
        """
        x = np.asarray(x, dtype=np.float64)
        n, lo, spacing, periodic, last, strides, bits, table = self._lattice()
        pos = (x - lo) / spacing
        pos = np.where(periodic, np.mod(pos, n), np.minimum(np.maximum(pos, 0.0), n - 1.0))
        i0 = np.minimum(pos.astype(np.int64), last)
        w = (pos - i0).T
        factors = np.empty((2 * self.ndim, len(x)))
        factors[0::2], factors[1::2] = 1.0 - w, w
        weight = np.prod(factors[table], axis=0)  # [2^d, B]
        step = np.where(i0 == n - 1, 1 - n, 1) * strides  # float: one BLAS product below, exact to 2^53
        index = (i0 @ strides.astype(np.int64))[None, :] + (bits @ step.T).astype(np.int64)
        return (weight * values.reshape(-1)[index]).sum(axis=0)

    def _lattice(self) -> tuple:
        """``interpolate_many``'s constants: nodes, lo, spacing, the periodic mask, each axis's
        last lower node, the C-order strides (float), the corners' bits [2^d, d] (float, the
        first axis the most significant) and, per axis and corner, its row in (1 - w, w)."""
        if not hasattr(self, "_lattice_arrays"):
            n, d = np.array(self.shape, dtype=np.int64), self.ndim
            periodic = np.array([self.is_periodic(k) for k in range(d)])
            strides = np.array([float(np.prod(self.shape[k + 1:])) for k in range(d)])
            bits = (np.arange(2 ** d)[:, None] >> np.arange(d - 1, -1, -1)) & 1
            self._lattice_arrays = (n, np.array(self.lo), np.array(self.spacing), periodic,
                                    np.where(periodic, n - 1, n - 2), strides, bits.astype(np.float64),
                                    2 * np.arange(d)[:, None] + bits.T)
        return self._lattice_arrays

    def contains_one(self, x: Sequence[float]) -> bool:
        """``contains`` for one state."""
        return all(self.is_periodic(d) or self.lo[d] <= x[d] <= self.hi[d] for d in range(self.ndim))

    def to_json(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi), "shape": list(self.shape),
                "periodic_dims": list(self.periodic_dims)}

    @classmethod
    def from_json(cls, data: dict) -> Grid:
        return cls(data["lo"], data["hi"], data["shape"], data["periodic_dims"])

    def __repr__(self) -> str:
        return f"Grid(lo={self.lo}, hi={self.hi}, shape={self.shape}, periodic_dims={self.periodic_dims})"
