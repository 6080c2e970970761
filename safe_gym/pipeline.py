"""compute_certificate: black box -> Hamiltonian estimator -> solver -> certificate."""

from __future__ import annotations

import time
from datetime import datetime, timezone

import gymnasium as gym
import torch

from reach.grid import Grid, SolverSettings, solve
from safe_gym._version import __version__
from safe_gym.blackbox import EnvBlackBox
from safe_gym.certificate import Certificate, _jsonable, problem_data
from safe_gym.estimators import make_estimator
from safe_gym.problem import problem_from_env

__all__ = ["compute_certificate"]

SOLVERS = ("grid",)
DEFAULT_NODES = 11  # per axis, for envs that suggest no grid


def compute_certificate(env: gym.Env, method: str = "ham-ca", solver: str = "grid", *,
                        grid_shape: tuple[int, ...] | None = None, horizon: float | None = None,
                        accuracy: str = "high", settings: SolverSettings | None = None, seed: int = 0,
                        n_controls: int = 1000, compile: bool | str = "auto", checkpoint=None,
                        progress: bool = True, device=None, dtype=torch.float32,
                        set_state=None, get_state=None, **problem_overrides) -> Certificate:
    """Compute a reachability certificate for ``env`` from black-box queries.

    method:      a Hamiltonian estimator of ``safe_gym.estimators.METHODS`` ("ham-ca", ...).
    solver:      "grid" (the level-set solver; DeepReach follows for high dimensions).
    grid_shape:  nodes per state axis (default: the env's ``grid_shape``, else 11 each).
    horizon:     seconds (default: the env's).
    Remaining keywords (``state_low=``, ``failure_margin=``, ...) and the
    ``set_state``/``get_state`` hooks are for envs that do not describe their
    problem (see ``problem_from_env`` and ``EnvBlackBox``).
    The certificate's threshold is 0 until it is verified.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; available: {', '.join(SOLVERS)}")
    started = time.perf_counter()
    problem = problem_from_env(env, **problem_overrides)
    horizon = float(horizon if horizon is not None else problem.horizon)
    shape = tuple(grid_shape or getattr(env.unwrapped, "grid_shape", None) or (DEFAULT_NODES,) * problem.state_dim)
    if len(shape) != problem.state_dim:
        raise ValueError(f"grid_shape {shape} has {len(shape)} axes for a {problem.state_dim}-D state")
    box = EnvBlackBox(env, set_state=set_state, get_state=get_state)
    estimator = make_estimator(method, env, problem, box, seed=seed, n_controls=n_controls)
    grid = Grid(problem.state_box.low, problem.state_box.high, shape, periodic_dims=problem.periodic_dims)
    settings = settings or SolverSettings.with_accuracy(accuracy)
    value = solve(grid, estimator, problem.margin, horizon, settings=settings, compile=compile,
                  checkpoint=checkpoint, progress=progress, device=device, dtype=dtype)
    provenance = {
        "env_id": env.spec.id if env.spec else type(env.unwrapped).__name__,
        "env_kwargs": _jsonable(env.spec.kwargs) if env.spec else {},
        "method": method, "solver": solver, "grid_shape": list(shape), "horizon": horizon,
        "solver_info": _jsonable(value.info), "seed": seed, "package_version": __version__,
        "torch_version": torch.__version__, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "seconds": time.perf_counter() - started,
    }
    options = {"seed": seed, "n_controls": n_controls} if method == "sampled" else {}
    cert = Certificate(value, method, problem_data(problem), threshold=0.0, provenance=provenance,
                       method_options=options)
    return cert.bind(env, set_state=set_state, get_state=get_state, **problem_overrides)
