"""compute_certificate: black box -> Hamiltonian estimator -> solver -> certificate."""

from __future__ import annotations

import time
import warnings
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import gymnasium as gym
import torch

from reach.deepreach import DeepReachSettings
from reach.ham_nn import HamNNSettings
from safe_gym._version import __version__
from safe_gym.binding import env_parameters, problem_data
from safe_gym.blackbox import EnvBlackBox
from safe_gym.certificate import Certificate
from safe_gym.contract import missing_problem, visited_transitions
from safe_gym.estimators import HamCA, HamNN, Sampled, as_estimator
from safe_gym.fitting import Run
from safe_gym.problem import problem_from_env
from safe_gym.solvers import DeepReachSolver, GridSolver, as_solver
from safe_gym.validate import env_instance, integer, jsonable, number
from safe_gym.verification import VerifySettings
from safe_gym.verification import verify as verified_copy

__all__ = ["VERIFY_SAMPLES", "compute_certificate"]

# Rollouts of compute_certificate's own verification (eps 1e-2 and 1e-3, beta 1e-10) for an env
# that states none (``verify_samples``): with 30,000 the delta at 1e-3 is the third largest V
# among the failing rollouts. The bicycle states the paper's 300,000 (the 197th: a delta 4x
# lower, 0.0705 against 0.314 on its grid, which lets its filter lead a car round the obstacle);
# on the slip car they would take some 6 minutes.
VERIFY_SAMPLES = 30_000


def compute_certificate(env: gym.Env, method="ham-ca", solver="grid", *, horizon: float | None = None,
                        verify: bool | str | VerifySettings = "auto", seed: int = 0, work_dir=None,
                        progress: bool = True, device=None, **problem_overrides) -> Certificate:
    """Compute a reachability certificate for ``env`` from black-box queries.

    method:   the Hamiltonian estimator: a name of ``safe_gym.estimators.METHODS`` ("ham-ca",
              "ham-nn", "mb", ...) or an object of ``safe_gym.estimators`` with its settings
              (``HamNN(HamNNSettings(...))``, ``ModelBased(EnsembleSettings(...))``, ``Sampled(2000)``).
    solver:   "grid" (the level-set solver), "deepreach" (the neural solver, for state spaces too
              large for a grid), or an object of ``safe_gym.solvers`` with its settings
              (``GridSolver((21, 21, 11, 21, 7))``, ``DeepReachSolver(DeepReachSettings(...))``).
    horizon:  seconds (default: the env's).
    verify:   "auto" (the default): verify where rollouts are cheap (an env with its own
              batched ``simulate``), so that the certificate carries a verified threshold; True:
              verify whatever the env; False: leave it unverified (threshold 0; the filter then
              warns). As many rollouts as the env's ``verify_samples`` (the bicycle: 300,000, 50 s
              on 2 cores) or ``VERIFY_SAMPLES`` (30,000), in 2 worker processes; a
              ``VerifySettings``: verify whatever the env, with those settings.
    work_dir: where a learned estimator's data and training checkpoints go (a run given the
              same work_dir resumes; default: a temporary folder, removed afterwards).
    An env that does not describe its problem goes through ``safe_gym.adapt`` (docs/envs.md). The
    remaining keywords replace the problem's fields for this analysis (``state_low=``,
    ``failure_margin=``: another box, another l). The keywords of earlier versions
    (``grid_shape=``, ``ham_nn=``, ``deepreach=``, ``n_controls=``, ...) still work and warn
    (``DeprecationWarning``) with the object that replaces them.
    """
    _check_arguments(env, horizon, seed, verify)
    method, solver, hooks = _legacy(method, solver, seed, problem_overrides)
    estimator, solver = as_estimator(method, seed=seed), as_solver(solver)
    _warn_hooks(env, hooks, problem_overrides)
    started = time.perf_counter()
    if horizon is not None and getattr(env.unwrapped, "horizon", None) is None:
        problem_overrides["horizon"] = horizon  # an env that states none: the problem's, for every binding too
    problem = problem_from_env(env, called="compute_certificate", **problem_overrides)
    horizon = float(horizon if horizon is not None else problem.horizon)
    solver = solver.prepare(env, problem)
    visited = visited_transitions(env)  # FVI and D-FVI then take their targets from its recorded branches
    box = EnvBlackBox(env, **hooks)
    run = Run(env, box, replace(problem, horizon=horizon), solver, seed=seed,
              work_dir=None if work_dir is None else Path(work_dir), progress=progress, device=device, visited=visited)
    fitted = estimator.certify(run)
    provenance = {
        "env_id": env.spec.id if env.spec else type(env.unwrapped).__name__,
        "env_kwargs": env_parameters(env),
        **({"env_identity": env.unwrapped.black_box_identity()}
           if hasattr(env.unwrapped, "black_box_identity") else {}),
        "method": estimator.name, **solver.provenance(), "horizon": horizon,
        "solver_info": jsonable(fitted.value.info), "seed": seed,
        "ham_nn": fitted.info if estimator.name != "mb" else None,
        **({"mb": fitted.info} if estimator.name == "mb" else {}), "package_version": __version__,
        "torch_version": torch.__version__, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "seconds": time.perf_counter() - started,
    }
    cert = Certificate(fitted.value, estimator.name, problem_data(problem), threshold=0.0, provenance=provenance,
                       method_options=fitted.options, learned=fitted.learned, policy=fitted.policy)
    cert.bind(env, **hooks, **problem_overrides)
    cheap = box.path == "simulate" and not getattr(env.unwrapped, "partial_state", False)
    if isinstance(verify, VerifySettings) or verify is True or (verify == "auto" and cheap):
        samples = int(getattr(env.unwrapped, "verify_samples", None) or VERIFY_SAMPLES)
        settings = verify if isinstance(verify, VerifySettings) else VerifySettings(n_samples=samples)
        # worker processes for the env's own simulator; env copies (verify=True elsewhere) stay in process
        cert = verified_copy(cert, env, settings, progress=progress, backend="processes" if cheap else "local")
    return cert


# The keywords of earlier versions, and the object each now goes into.
_SOLVER_KEYWORDS = {"grid_shape": "shape", "accuracy": "accuracy", "settings": "settings", "compile": "compile",
                    "checkpoint": "checkpoint", "dtype": "dtype"}
_LEGACY = (*_SOLVER_KEYWORDS, "deepreach", "ham_nn", "augment_rounds", "n_controls", "set_state", "get_state")


def _legacy(method, solver, seed, kwargs: dict):
    """Fold the keywords of earlier versions into estimator and solver objects, with a
    DeprecationWarning naming the new form. Returns (method, solver, the state hooks)."""
    old = {k: kwargs.pop(k) for k in _LEGACY if k in kwargs}
    hooks = {k: old.pop(k) for k in ("set_state", "get_state") if old.get(k) is not None}
    old = {k: v for k, v in old.items() if v is not None}
    if not old:
        return method, solver, hooks
    name = method if isinstance(method, str) else None
    if "n_controls" in old and name == "sampled":
        method = Sampled(n_controls=old["n_controls"], seed=seed)
    elif "n_controls" in old:
        integer("n_controls", old["n_controls"], low=1)
    if {"ham_nn", "augment_rounds", "compile"} & set(old):
        hs = old.get("ham_nn") or HamNNSettings()
        if "augment_rounds" in old:
            hs = replace(hs, augment_rounds=integer("augment_rounds", old["augment_rounds"], low=0))
        if name == "ham-nn":  # compile= went to the labels' kernel and the grid's steps alike
            method = HamNN(hs, compile=old.get("compile", "auto"))
        elif name == "ham-ca" and "ham_nn" in old:
            method = HamCA(settings=hs)
    if solver == "deepreach":
        solver = DeepReachSolver(old.get("deepreach") or DeepReachSettings(), checkpoint=old.get("checkpoint"))
    elif solver == "grid":
        solver = GridSolver(**{_SOLVER_KEYWORDS[k]: v for k, v in old.items() if k in _SOLVER_KEYWORDS})
    warnings.warn(f"compute_certificate({', '.join(k + '=' for k in old)}) is deprecated: pass the estimator and "
                  "the solver as objects with their settings, method=HamNN(HamNNSettings(...)) or Sampled(n_controls), "
                  "solver=GridSolver(shape, accuracy=..., compile=..., checkpoint=...) or "
                  "DeepReachSolver(DeepReachSettings(...)) (safe_gym.estimators, safe_gym.solvers)",
                  DeprecationWarning, stacklevel=3)
    return method, solver, hooks


def _check_arguments(env, horizon, seed, verify) -> None:
    """compute_certificate's own arguments, refused before any query of the env."""
    env_instance("env", env)
    if not isinstance(verify, VerifySettings) and verify not in (True, False, "auto"):
        raise ValueError(f"verify must be True, False, 'auto' or a safe_gym.VerifySettings, got {verify!r}")
    if horizon is not None:
        number("horizon (seconds)", horizon, low=0, low_open=True)
    integer("seed", seed, low=0)
    samples = getattr(env.unwrapped, "verify_samples", None)
    if samples is not None:
        integer(f"{type(env.unwrapped).__name__}.verify_samples (verification rollouts)", samples, low=1)


def _warn_hooks(env, hooks: dict, overrides) -> None:
    """The keyword hooks describe the env to one call; the adapted env describes it to all."""
    used = [k for k in ("set_state", "get_state") if k in hooks]
    if missing_problem(env):  # the keywords stand in for a problem the env does not state
        used += sorted(overrides)
    if used:
        warnings.warn(f"compute_certificate({', '.join(k + '=' for k in used)}) is deprecated: describe the env "
                      "once with safe_gym.adapt(env, state=..., set_state=..., failure_margin=..., state_low=..., "
                      "state_high=..., horizon=...) and pass the adapted env here, to the filter and to evaluate "
                      "(docs/envs.md)", DeprecationWarning, stacklevel=3)
