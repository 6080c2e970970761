"""The level-set solver: global Lax-Friedrichs, TVD Runge-Kutta, CFL steps.

In time-to-go tau (tau = 0 at the final time T, where V = l), the avoid BRT's
value obeys V_tau = min(H(x, grad V), 0) under the BRT rule (the Hamiltonian is
clipped at 0, so V only decreases and the tube only grows). Per node the
Lax-Friedrichs numerical Hamiltonian is

    H(x, (p- + p+) / 2) + sum_i alpha_i(x) (p+_i - p-_i) / 2,

with p-, p+ the upwind one-sided derivatives and alpha the estimator's
dissipation bound. The step is dt = cfl / max_x sum_i alpha_i / dx_i, the same
at every step because a time-invariant black box's alpha does not change, and
the last step is cut to land on the horizon. This is hj_reachability's scheme
(METHOD.md section 1.2) so that the two agree node by node.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from reach._digest import tensor_digest
from reach._files import check_file_target, checkpoint_metadata, replace_atomically
from reach.grid.grid import Grid
from reach.grid.upwind import BOUNDARIES, SCHEMES
from reach.grid.value import GridValue
from reach.hamiltonian.base import FrozenHamiltonian, Hamiltonian

__all__ = ["RunSettings", "SolverSettings", "solve", "lax_friedrichs_rate"]

COMPILE_FROM = 2 ** 20  # nodes; below this, compiling costs more than it saves

ACCURACY = {  # hj_reachability's presets
    "low": ("first_order", 1),
    "medium": ("eno2", 2),
    "high": ("weno3", 3),
    "very_high": ("weno5", 3),
}


@dataclass(frozen=True)
class SolverSettings:
    """upwind: a scheme of ``reach.grid.upwind.SCHEMES``; time_order: TVD-RK order
    1-3; cfl: the Courant number; brt: clip the Hamiltonian at 0 (tube, not set);
    boundary: "continuous" or "away_from_zero" (hj_reachability's), see
    ``reach.grid.upwind.pad``."""

    upwind: str = "weno3"
    time_order: int = 3
    cfl: float = 0.75
    brt: bool = True
    boundary: str = "continuous"

    def __post_init__(self) -> None:
        if self.upwind not in SCHEMES:
            raise ValueError(f"upwind must be one of {sorted(SCHEMES)}, got {self.upwind!r}")
        if self.time_order not in (1, 2, 3):
            raise ValueError(f"time_order must be 1, 2 or 3, got {self.time_order}")
        if not 0 < self.cfl <= 1:
            raise ValueError(f"cfl must be in (0, 1], got {self.cfl}")
        if self.boundary not in BOUNDARIES:
            raise ValueError(f"boundary must be one of {BOUNDARIES}, got {self.boundary!r}")

    @classmethod
    def with_accuracy(cls, accuracy: str = "high", **overrides) -> SolverSettings:
        """hj_reachability's named presets: low, medium, high (WENO3 + RK3), very_high (WENO5 + RK3)."""
        if accuracy not in ACCURACY:
            raise ValueError(f"accuracy must be one of {list(ACCURACY)}, got {accuracy!r}")
        upwind, order = ACCURACY[accuracy]
        return replace(cls(upwind=upwind, time_order=order), **overrides)


def lax_friedrichs_rate(values: torch.Tensor, hamiltonian: FrozenHamiltonian, alpha: list,
                        grid: Grid, settings: SolverSettings) -> torch.Tensor:
    """dV/dtau at every node, [*grid.shape]."""
    scheme = SCHEMES[settings.upwind]
    left_right = [scheme(values, axis, grid.spacing[axis], grid.is_periodic(axis), settings.boundary)
                  for axis in range(grid.ndim)]
    h = hamiltonian.hamiltonian([(left + right) / 2 for left, right in left_right])
    for (left, right), a in zip(left_right, alpha):
        h = h + a * (right - left) / 2
    return torch.clamp(h, max=0.0) if settings.brt else h


def _tvd_runge_kutta(values, dt, rate, order):
    """Shu-Osher TVD Runge-Kutta of order 1-3 for V_tau = rate(V)."""
    v1 = values + dt * rate(values)
    if order == 1:
        return v1
    v2 = v1 + dt * rate(v1)
    if order == 2:
        return (values + v2) / 2
    v_half = 0.75 * values + 0.25 * v2
    return values / 3 + (2 / 3) * (v_half + dt * rate(v_half))


class _Stepper:
    """One TVD-RK step, compiled on request; eager, with a warning, if compiling fails."""

    def __init__(self, compile: bool) -> None:
        self.compiled = bool(compile)
        self._step = torch.compile(_tvd_runge_kutta, dynamic=False) if compile else _tvd_runge_kutta

    def __call__(self, *args):
        try:
            return self._step(*args)
        except Exception as e:  # noqa: BLE001 - a compiler failure of any kind means: run eager
            if not self.compiled:
                raise
            warnings.warn(f"torch.compile failed ({type(e).__name__}: {e}); solving eager", stacklevel=3)
            self._step, self.compiled = _tvd_runge_kutta, False
            return self._step(*args)


@dataclass(frozen=True)
class RunSettings:
    """How a solve runs, not what it computes. compile: each Runge-Kutta step through
    torch.compile, several times faster on large grids for tens of seconds of compilation
    once; "auto" compiles grids of COMPILE_FROM nodes or more, and where compilation fails the
    solve warns and runs eager. device, dtype: where and in what V is stepped. chunk_size:
    nodes per call of the Hamiltonian while freezing it. checkpoint: a file the running solve
    is written to, atomically, every ``checkpoint_every`` seconds; a solve finding a matching
    checkpoint resumes from it (a mismatched one raises ValueError)."""

    compile: bool | str = "auto"
    device: str | torch.device | None = None
    dtype: torch.dtype = torch.float32
    chunk_size: int = 2 ** 16
    checkpoint: str | os.PathLike | None = None
    checkpoint_every: float = 60.0


def solve(grid: Grid, hamiltonian: Hamiltonian, initial, horizon: float, *, settings: SolverSettings | None = None,
          times=None, run: RunSettings | None = None, progress: bool = True) -> GridValue:
    """Solve the avoid BRT backward from V(x, T) = l(x) over ``horizon`` seconds.

    grid:        the nodes (``Grid``); hamiltonian: any ``reach.hamiltonian`` estimator.
    initial:     l(x), a callable on [N, n] states, or a tensor of the grid's shape.
    settings:    the scheme (default: ``SolverSettings()``, hj_reachability's "high":
                 WENO3 and third-order TVD-RK; ``SolverSettings.with_accuracy(name)``).
    times:       optional times-to-go in (0, horizon] at which to keep V as slices
                 (the solve lands on each exactly).
    run:         how it runs (``RunSettings``: compilation, device, dtype, checkpoints).
    Returns a GridValue whose ``values`` are V(x, 0) at t = T - horizon.
    """
    run = run or RunSettings()
    if not isinstance(run, RunSettings) or not isinstance(settings or SolverSettings(), SolverSettings):
        raise TypeError("run= takes a reach.grid.RunSettings and settings= a reach.grid.SolverSettings, got "
                        f"{type(run).__name__} and {type(settings).__name__}")
    compile, device, dtype, chunk_size = run.compile, run.device, run.dtype, run.chunk_size
    checkpoint, checkpoint_every = run.checkpoint, run.checkpoint_every
    settings = settings or SolverSettings()
    if not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a positive number of seconds, got {horizon}")
    if hamiltonian.state_dim != grid.ndim:
        raise ValueError(f"the Hamiltonian has {hamiltonian.state_dim} state dimensions, the grid {grid.ndim}")
    stops = sorted({float(t) for t in (times or [])} | {float(horizon)})
    if stops[0] <= 0 or stops[-1] > horizon:
        raise ValueError(f"times must lie in (0, horizon={horizon}], got {sorted(times)}")
    started = time.perf_counter()
    initial_values = _initial_values(grid, initial, device, dtype, chunk_size)
    frozen, alpha, dt_max = _freeze(grid, hamiltonian, settings, horizon, device, dtype, chunk_size)

    def rate(v):
        return lax_friedrichs_rate(v, frozen, alpha, grid, settings)

    stepper = _Stepper(grid.size >= COMPILE_FROM if compile == "auto" else compile)
    fingerprint = _fingerprint(grid, settings, horizon, stops, initial_values, alpha, dtype)
    resumed = _load_checkpoint(checkpoint, fingerprint, initial_values.device) if checkpoint else None
    values, tau, steps, slices = resumed or (initial_values.clone(), 0.0, 0, [])
    setup = time.perf_counter() - started
    last_save = time.perf_counter()
    bar = tqdm(total=horizon, disable=not progress, unit="s", desc="HJ solve", initial=tau,
               bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s [{elapsed}<{remaining}]")
    for stop in stops:
        while tau < stop:
            dt = min(dt_max, stop - tau)
            values = stepper(values, torch.tensor(dt, dtype=dtype, device=values.device), rate, settings.time_order)
            tau = stop if dt == stop - tau else tau + dt
            steps += 1
            bar.update(dt)
            if tau == stop < horizon:  # before any checkpoint, so a resumed solve keeps it
                slices.append((horizon - stop, values.clone()))
            if checkpoint and time.perf_counter() - last_save > checkpoint_every:
                _save_checkpoint(checkpoint, fingerprint, values, tau, steps, slices)
                last_save = time.perf_counter()
    bar.close()
    if checkpoint:
        _save_checkpoint(checkpoint, fingerprint, values, tau, steps, slices)
    info = {"settings": asdict(settings), "steps": steps, "dt": dt_max, "horizon": horizon,
            "seconds": time.perf_counter() - started, "setup_seconds": setup, "compiled": stepper.compiled,
            "dtype": str(dtype).removeprefix("torch."), "hamiltonian": type(hamiltonian).__name__}
    if not slices:
        return GridValue(grid, values, horizon, info=info)
    # Slices in paper time, ascending: V(., 0) (the result), the requested ones, V(., T) = l.
    slices = sorted(slices + [(0.0, values), (horizon, initial_values)], key=lambda s: s[0])
    return GridValue(grid, values, horizon, torch.stack([v for _, v in slices]), [t for t, _ in slices], info)


def _freeze(grid, hamiltonian, settings, horizon, device, dtype, chunk_size):
    """The Hamiltonian frozen at the nodes, its dissipation bound, and the CFL step."""
    frozen = hamiltonian.frozen(grid.states(device=device, dtype=dtype), grid.shape, chunk_size)
    alpha = [a if isinstance(a, float) else a.to(device=device, dtype=dtype) for a in frozen.dissipation()]
    max_speed = float(torch.as_tensor(sum(a / h for a, h in zip(alpha, grid.spacing))).max())
    return frozen, alpha, settings.cfl / max_speed if max_speed > 0 else horizon


def _initial_values(grid, initial, device, dtype, chunk_size) -> torch.Tensor:
    if isinstance(initial, torch.Tensor):
        if tuple(initial.shape) != grid.shape:
            raise ValueError(f"initial values have shape {tuple(initial.shape)}, the grid {grid.shape}")
        values = initial.to(device=device, dtype=dtype).clone()
    elif callable(initial):
        parts = [torch.as_tensor(initial(x)).reshape(-1) for _, _, x in grid.chunks(chunk_size, device=device,
                                                                                    dtype=torch.float64)]
        values = torch.cat(parts).to(device=device, dtype=dtype).reshape(grid.shape)
    else:
        raise ValueError("initial must be a callable l(x) on [N, n] states or a tensor of the grid's shape")
    if not torch.isfinite(values).all():
        raise ValueError("initial values contain NaN or infinity")
    return values


def _fingerprint(grid, settings, horizon, stops, values, alpha, dtype) -> str:
    """What a checkpoint must match to be resumed: the problem, the settings, l and alpha."""
    digest = [tensor_digest(values)] + [tensor_digest(a) for a in alpha]
    return json.dumps({"grid": grid.to_json(), "settings": asdict(settings), "horizon": horizon, "stops": stops,
                       "dtype": str(dtype), "digest": digest}, sort_keys=True)


def _save_checkpoint(path, fingerprint, values, tau, steps, slices) -> None:
    path = Path(path)
    tensors = {"values": values.detach().cpu().contiguous()}
    tensors.update({f"slice_{i}": v.detach().cpu().contiguous() for i, (_, v) in enumerate(slices)})
    meta = {"fingerprint": fingerprint, "tau": repr(tau), "steps": str(steps),
            "slice_times": json.dumps([t for t, _ in slices])}
    replace_atomically(path, lambda tmp: save_file(tensors, str(tmp), metadata=meta))  # old or new, never half


def _load_checkpoint(path, fingerprint, device):
    path = check_file_target(path, "checkpoint")
    if not path.exists():
        return None

    meta = checkpoint_metadata(path, "solver checkpoint")
    if meta.get("fingerprint") != fingerprint:
        raise ValueError(f"checkpoint {path} belongs to another solve (grid, settings, horizon, l or the "
                         f"Hamiltonian differ); delete it or pass another path")
    tensors = load_file(str(path), device=str(device or "cpu"))
    times = json.loads(meta["slice_times"])
    slices = [(t, tensors[f"slice_{i}"]) for i, t in enumerate(times)]
    return tensors["values"], float(meta["tau"]), int(meta["steps"]), slices
