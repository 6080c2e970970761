"""``GridValue``: a grid solve as a ``reach.value.ValueFunction``."""

from __future__ import annotations

import json
import os

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from reach._checks import as_batch
from reach._files import replace_atomically
from reach.grid.grid import Grid
from reach.grid.upwind import first_order

__all__ = ["GridValue"]

FORMAT = "safe-gym/GridValue/1"


class GridValue:
    """Values of V on a grid, interpolated multilinearly between nodes.

    values: [*grid.shape], V(x, 0), the value at the full horizon.
    slices: optional [k, *grid.shape], V(x, t) at the paper times ``slice_times``
            (ascending); ``value(x, t)`` interpolates linearly between them.
    The gradient is the multilinear interpolant of nodal central differences
    (the mean of the one-sided first-order differences, with the solver's
    boundary rule). States outside the box are clamped to it; ``contains``
    reports which were inside, so a filter can treat the others as unsafe.
    """

    def __init__(self, grid: Grid, values: torch.Tensor, horizon: float,
                 slices: torch.Tensor | None = None, slice_times: list[float] | None = None,
                 info: dict | None = None) -> None:
        if tuple(values.shape) != grid.shape:
            raise ValueError(f"values have shape {tuple(values.shape)}, the grid {grid.shape}")
        if (slices is None) != (slice_times is None) or (
                slices is not None and (slices.shape[0] != len(slice_times) or tuple(slices.shape[1:]) != grid.shape)):
            raise ValueError("slices [k, *grid.shape] and k slice_times go together")
        if slice_times is not None and list(slice_times) != sorted(slice_times):
            raise ValueError("slice_times must be ascending")
        self.grid, self.values, self.horizon = grid, values, float(horizon)
        self.slices, self.slice_times = slices, None if slice_times is None else [float(t) for t in slice_times]
        self.info = dict(info or {})
        self._grads: dict[float, torch.Tensor] = {}
        self._arrays: dict[str, np.ndarray] = {}

    def _at(self, t: float) -> torch.Tensor:
        if t == 0.0:
            return self.values
        if self.slices is None:
            raise ValueError("this GridValue holds only the full-horizon values (t = 0); solve with times= for more")
        times = self.slice_times
        if not times[0] <= t <= times[-1]:
            raise ValueError(f"t = {t} s is outside the saved slices [{times[0]}, {times[-1]}]")
        k = max(i for i, s in enumerate(times) if s <= t)
        if times[k] == t or k == len(times) - 1:
            return self.slices[k]
        w = (t - times[k]) / (times[k + 1] - times[k])
        return (1 - w) * self.slices[k] + w * self.slices[k + 1]

    def value(self, x: torch.Tensor, t: float = 0.0) -> torch.Tensor:
        """V(x, t): x [B, n] -> [B], in the values' dtype."""
        return self.grid.interpolate(self._at(t), x)

    __call__ = value

    def grad(self, x: torch.Tensor, t: float = 0.0) -> torch.Tensor:
        """dV/dx at x: [B, n] -> [B, n]."""
        return self.grid.interpolate(self._gradient_field(t), x)

    def value_one(self, state) -> float:
        """V(state, 0) for one state (n floats), fast: the safety filter's per-step call."""
        return self.grid.interpolate_one(self._numpy("values", self.values), state)

    def value_many(self, states: np.ndarray) -> np.ndarray:
        """V(x, 0) at a small batch of states [B, n] (numpy) -> [B]: a filter's candidate states."""
        return self.grid.interpolate_many(self._numpy("values", self.values), states)

    def grad_one(self, state) -> np.ndarray:
        """dV/dx at one state, [n] numpy."""
        return self.grid.interpolate_one(self._numpy("grad", self._gradient_field(0.0)), state)

    def _gradient_field(self, t: float) -> torch.Tensor:
        if t not in self._grads:
            v = self._at(t)
            cols = []
            for axis in range(self.grid.ndim):
                left, right = first_order(v, axis, self.grid.spacing[axis], self.grid.is_periodic(axis))
                cols.append((left + right) / 2)
            self._grads[t] = torch.stack(cols, -1)
        return self._grads[t]

    def _numpy(self, key: str, tensor: torch.Tensor) -> np.ndarray:
        if key not in self._arrays:
            self._arrays[key] = tensor.detach().cpu().numpy()
        return self._arrays[key]

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, n] -> [B] bool, inside the grid's box (periodic axes always are)."""
        return self.grid.contains(as_batch("x", x, self.grid.ndim))

    def save(self, path: str | os.PathLike) -> None:
        """One safetensors file; the grid and solve settings ride in its JSON header."""
        tensors = {"values": self.values.detach().cpu().contiguous()}
        if self.slices is not None:
            tensors["slices"] = self.slices.detach().cpu().contiguous()
        meta = {"format": FORMAT, "grid": json.dumps(self.grid.to_json()), "horizon": repr(self.horizon),
                "slice_times": json.dumps(self.slice_times), "info": json.dumps(self.info)}
        replace_atomically(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))

    @classmethod
    def load(cls, path: str | os.PathLike, device=None) -> GridValue:
        """Read a file written by ``save``; raises ValueError if it is not one."""
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
        except Exception as e:  # noqa: BLE001 - any parse failure: not our file
            raise ValueError(f"{path} is not a readable safetensors file: {e}") from None
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path} is not a GridValue file (format {meta.get('format')!r})")
        tensors = load_file(str(path), device=str(device or "cpu"))
        times = json.loads(meta["slice_times"])
        return cls(Grid.from_json(json.loads(meta["grid"])), tensors["values"], float(meta["horizon"]),
                   tensors.get("slices"), times, json.loads(meta["info"]))
