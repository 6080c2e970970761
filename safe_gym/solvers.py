"""The solvers compute_certificate takes: the level-set grid and DeepReach, as objects.

``compute_certificate(env, method, solver)`` takes ``solver="grid"`` / ``"deepreach"`` or one of
these objects carrying its own settings::

    compute_certificate(env, solver=GridSolver((21, 21, 11, 21, 7)))
    compute_certificate(env, "ham-nn", DeepReachSolver(DeepReachSettings(iterations=40_000)))

Each knows what it needs of the problem (``prepare``), how it solves a Hamiltonian
(``solve``), how far past the box its estimator must hold (``widen``) and what it
records in the certificate's provenance.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from reach import ReachProblem
from reach.deepreach import DeepReachSettings, train_value
from reach.grid import Grid, RunSettings, SolverSettings, solve
from safe_gym.validate import integer, jsonable

__all__ = ["SOLVERS", "DeepReachSolver", "GridSolver", "as_solver"]

DEFAULT_NODES = 11  # per axis, for envs that suggest no grid


@dataclass(frozen=True)
class GridSolver:
    """The level-set solver on a grid of ``shape`` nodes (default: the env's ``grid_shape``,
    else 11 per axis). accuracy: "high" (WENO3 + TVD-RK3) or a ``SolverSettings`` of its
    own in ``settings``; compile: torch.compile the steps ("auto": large grids only);
    checkpoint: a file the solve resumes from; dtype: the grid's float type."""

    shape: tuple[int, ...] | None = None
    accuracy: str = "high"
    settings: SolverSettings | None = None
    compile: bool | str = "auto"
    checkpoint: str | os.PathLike | None = None
    dtype: torch.dtype = torch.float32
    name = "grid"
    widen = None  # the grid solves on the problem's own box

    def __post_init__(self):
        if self.shape is not None:
            if isinstance(self.shape, (str, bytes)) or np.ndim(self.shape) != 1:
                raise TypeError(f"grid_shape must be a sequence of node counts, got {self.shape!r}")
            for i, n in enumerate(self.shape):
                integer(f"grid_shape[{i}] (nodes)", n, low=3)
            object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        if self.settings is None:
            SolverSettings.with_accuracy(self.accuracy)  # an unknown accuracy fails here, before any query

    def prepare(self, env, problem: ReachProblem) -> GridSolver:
        """This solver with its shape resolved for ``problem`` and its memory checked."""
        shape = self.shape or tuple(getattr(env.unwrapped, "grid_shape", None) or (DEFAULT_NODES,) * problem.state_dim)
        shape = tuple(int(n) for n in shape)
        if len(shape) != problem.state_dim:
            raise ValueError(f"grid_shape {shape} has {len(shape)} axes for a {problem.state_dim}-D state")
        _check_memory(shape, self.dtype)
        return replace(self, shape=shape)

    def solve(self, problem: ReachProblem, hamiltonian, *, times=None, tag=None, device=None, progress=True,
              flows=None):
        grid = Grid(problem.state_box.low, problem.state_box.high, self.shape, periodic_dims=problem.periodic_dims)
        settings = self.settings or SolverSettings.with_accuracy(self.accuracy)
        run = RunSettings(compile=self.compile, device=device, dtype=self.dtype, checkpoint=self.checkpoint)
        return solve(grid, hamiltonian, problem.margin, problem.horizon, settings=settings, times=times, run=run,
                     progress=progress)

    def provenance(self) -> dict:
        return {"solver": "grid", "grid_shape": list(self.shape), "deepreach": None}


@dataclass(frozen=True)
class DeepReachSolver:
    """DeepReach's neural solver (``reach.deepreach``), for state spaces too large for a grid.
    settings: its ``DeepReachSettings`` (network, sampling, curriculum, objective);
    checkpoint: a file the training resumes from (a learned estimator solves more than once:
    give compute_certificate a ``work_dir`` instead, where each solve keeps its own)."""

    settings: DeepReachSettings = field(default_factory=DeepReachSettings)
    checkpoint: str | os.PathLike | None = None
    name = "deepreach"

    def __post_init__(self):
        if not isinstance(self.settings, DeepReachSettings):
            raise TypeError(f"DeepReachSolver takes a reach.deepreach.DeepReachSettings, got {self.settings!r}")

    @property
    def widen(self):
        return self.settings.widen

    @property
    def objective(self) -> str:
        return self.settings.objective

    def prepare(self, env, problem: ReachProblem) -> DeepReachSolver:
        return self

    def solve(self, problem: ReachProblem, hamiltonian, *, times=None, tag=None, device=None, progress=True,
              flows=None):
        ckpt = self.checkpoint if tag is None else Path(tag).with_suffix(".deepreach.ckpt")
        return train_value(problem, hamiltonian, self.settings, checkpoint=ckpt, device=device, progress=progress,
                           flows=flows)

    def provenance(self) -> dict:
        return {"solver": "deepreach", "grid_shape": None, "deepreach": jsonable(self.settings.__dict__)}


SOLVERS = {"grid": GridSolver, "deepreach": DeepReachSolver}


def as_solver(solver) -> GridSolver | DeepReachSolver:
    """A solver object from a name of SOLVERS, a DeepReachSettings, or a solver object."""
    if isinstance(solver, (GridSolver, DeepReachSolver)):
        return solver
    if isinstance(solver, DeepReachSettings):
        return DeepReachSolver(solver)
    if isinstance(solver, str) and solver in SOLVERS:
        return SOLVERS[solver]()
    raise ValueError(f"unknown solver {solver!r}; available: {', '.join(SOLVERS)}, or a GridSolver / "
                     "DeepReachSolver object")


def _check_memory(shape, dtype) -> None:
    """Refuse a grid whose solve cannot fit in this machine's memory (about 16 arrays of the
    grid's size live at once), instead of being killed by the system hours or seconds in."""
    nodes = math.prod(shape)
    need = 16 * nodes * torch.empty((), dtype=dtype).element_size()
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # platforms without sysconf: no check
        return
    if need > have:
        raise ValueError(f"grid_shape {tuple(shape)} has {nodes:,} nodes: its solve needs about {need / 2**30:,.0f} "
                         f"GiB, this machine has {have / 2**30:,.0f} GiB; use fewer nodes or solver='deepreach'")
