"""compute_certificate: black box -> Hamiltonian estimator -> solver -> certificate."""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import time
import warnings
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from reach.blackbox import flow
from reach.dataset import collect
from reach.deepreach import DeepReachSettings, train_value
from reach.ensemble import EnsembleSettings, RobustHamiltonian, fit_ensemble, transitions
from reach.grid import Grid, SolverSettings, solve
from reach.ham_nn import (
    HamNNSettings,
    augmentation_data,
    control_from_transitions,
    learn_control,
    learn_from_transitions,
    learn_hamiltonian,
)
from safe_gym._version import __version__
from safe_gym.blackbox import EnvBlackBox
from safe_gym.certificate import Certificate, _jsonable, env_parameters, problem_data
from safe_gym.contract import missing_problem, visited_transitions
from safe_gym.estimators import METHODS, make_estimator
from safe_gym.problem import problem_from_env
from safe_gym.validate import env_instance, integer, number
from safe_gym.verification import VerifySettings
from safe_gym.verification import verify as verified_copy

__all__ = ["VERIFY_SAMPLES", "compute_certificate"]

SOLVERS = ("grid", "deepreach")
DEFAULT_NODES = 11  # per axis, for envs that suggest no grid
# Rollouts of compute_certificate's own verification (eps 1e-2 and 1e-3, beta 1e-10): with
# 30,000 the delta at 1e-3 is the third largest V among the failing rollouts.
VERIFY_SAMPLES = 30_000


def compute_certificate(env: gym.Env, method: str | EnsembleSettings = "ham-ca", solver: str = "grid", *,
                        grid_shape: tuple[int, ...] | None = None, horizon: float | None = None,
                        accuracy: str = "high", settings: SolverSettings | None = None, seed: int = 0,
                        n_controls: int = 1000, compile: bool | str = "auto", checkpoint=None,
                        progress: bool = True, device=None, dtype=torch.float32,
                        ham_nn: HamNNSettings | None = None, augment_rounds: int | None = None, work_dir=None,
                        deepreach: DeepReachSettings | None = None, set_state=None, get_state=None,
                        verify: bool | str = "auto", **problem_overrides) -> Certificate:
    """Compute a reachability certificate for ``env`` from black-box queries.

    method:      a Hamiltonian estimator of ``safe_gym.estimators.METHODS`` ("ham-ca", ...);
                 "mb" (the paper's model-based baseline) takes its settings as the method
                 itself: ``method=reach.ensemble.EnsembleSettings(...)``.
    solver:      "grid" (the level-set solver) or "deepreach" (the neural solver,
                 for state spaces too large for a grid; ``deepreach`` holds its
                 ``reach.deepreach.DeepReachSettings``, and its training resumes
                 from ``checkpoint`` (one file) or, with method="ham-nn", from
                 ``work_dir``).
    grid_shape:  nodes per state axis (default: the env's ``grid_shape``, else 11 each; grid only).
    horizon:     seconds (default: the env's).
    ham_nn:      for method="ham-nn": data, training and augmentation settings
                 (``reach.ham_nn.HamNNSettings``); ``augment_rounds`` overrides
                 its number of Remark-1 rounds; work_dir: where its data and
                 training checkpoints go (a run given the same work_dir resumes;
                 default: a temporary directory, removed afterwards).
    verify:      "auto" (the default): verify with ``VERIFY_SAMPLES`` rollouts where they are
                 cheap (an env with its own batched ``simulate``: seconds on the bicycle), so
                 that the certificate carries a verified threshold; True: verify whatever the
                 env; False: leave it unverified (threshold 0; the filter then warns).
    An env that does not describe its problem goes through ``safe_gym.adapt`` (docs/envs.md). The
    remaining keywords (``state_low=``, ``failure_margin=``, ...) and the ``set_state``/``get_state``
    hooks, the older way to describe it, still work and warn (``DeprecationWarning``): they
    describe the problem to this call only. On an env that describes its problem, the keywords
    replace its fields for this analysis (another box, another l) without a warning.
    """
    mb = method if isinstance(method, EnsembleSettings) else EnsembleSettings() if method == "mb" else None
    method = "mb" if mb is not None else method
    _check_arguments(env, method, solver, grid_shape, horizon, seed, n_controls, augment_rounds, verify)
    _warn_hooks(env, set_state, get_state, problem_overrides)
    started = time.perf_counter()
    if horizon is not None and getattr(env.unwrapped, "horizon", None) is None:
        problem_overrides["horizon"] = horizon  # an env that states none: the problem's, for every binding too
    problem = problem_from_env(env, called="compute_certificate", **problem_overrides)
    horizon = float(horizon if horizon is not None else problem.horizon)
    shape = tuple(int(n) for n in grid_shape) if grid_shape is not None else tuple(
        getattr(env.unwrapped, "grid_shape", None) or (DEFAULT_NODES,) * problem.state_dim)
    if len(shape) != problem.state_dim:
        raise ValueError(f"grid_shape {shape} has {len(shape)} axes for a {problem.state_dim}-D state")
    if solver == "grid":
        _check_memory(shape, dtype)
    box = EnvBlackBox(env, set_state=set_state, get_state=get_state)
    grid = Grid(problem.state_box.low, problem.state_box.high, shape, periodic_dims=problem.periodic_dims)
    settings = settings or SolverSettings.with_accuracy(accuracy)

    def box_flows(x, u):  # the black box's flows, for DeepReach's FVI and D-FVI objectives
        return flow(box, problem, x.double(), u.double()).to(x.dtype)

    def solve_with(estimator, times=None, tag=None):
        if solver == "deepreach":
            ckpt = checkpoint if tag is None else Path(tag).with_suffix(".deepreach.ckpt")
            return train_value(replace(problem, horizon=horizon), estimator, deepreach, checkpoint=ckpt,
                               device=device, progress=progress, flows=box_flows)
        return solve(grid, estimator, problem.margin, horizon, settings=settings, compile=compile, times=times,
                     checkpoint=checkpoint, progress=progress, device=device, dtype=dtype)

    learned, learned_info = None, None
    visited = visited_transitions(env)
    if visited is not None and deepreach is not None and deepreach.objective != "hjb":
        raise ValueError(f"objective={deepreach.objective!r} steps the black box from drawn states; "
                         f"{type(env.unwrapped).__name__}'s states cannot be drawn (it learns from visited ones): "
                         "use objective='hjb'")
    if visited is not None and method == "mb":
        raise ValueError(f"method='mb' fits its ensemble to transitions from drawn states; "
                         f"{type(env.unwrapped).__name__}'s states cannot be drawn (it learns from visited ones)")
    if visited is not None and method in ("ham-nn", "ham-ca"):
        # States that cannot be drawn (the quadruped's): learn from visited ones.
        if checkpoint is not None:
            raise ValueError(f"method={method!r} on {type(env.unwrapped).__name__} learns from visited states "
                             "and solves after it: pass work_dir=, not checkpoint=")
        hs = ham_nn or HamNNSettings()
        if work_dir is not None:
            Path(work_dir).mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory() if work_dir is None else contextlib.nullcontext(work_dir) as wd:
            t0 = time.perf_counter()
            transitions = visited(Path(wd) / "transitions", seed=seed, progress=progress)
            # the env's own count of its collection, where it keeps one, survives a resumed run
            collect_s = transitions.pop("seconds", None) or time.perf_counter() - t0
            learned, learned_info = learn_from_transitions(transitions, problem, hs, work_dir=wd,
                                                           corners_only=method == "ham-ca", seed=seed,
                                                           progress=progress)
            learned_info.update(settings=_jsonable(hs.to_json()), collect_seconds=collect_s)
            t0 = time.perf_counter()
            value = solve_with(learned, tag=Path(wd) / f"value_{method}")
            learned_info["solve_seconds"] = time.perf_counter() - t0
            if hs.control_data == "gradients":  # u_psi where the safe policy asks it, as for drawn states
                quarter = [horizon * k / 4 for k in (1, 2, 3)]
                # the labels leave out what DeepReach was told to keep V flat along (its gradient penalty)
                penalty = (deepreach.gradient_penalty if solver == "deepreach" and deepreach else None) or ()
                flat = tuple(i for i, w in enumerate(penalty) if w > 0)
                learned, u_info = control_from_transitions(learned, transitions, problem, value, hs, work_dir=wd,
                                                           corners_only=method == "ham-ca", times=(0.0, *quarter),
                                                           ignore=flat, progress=progress)
                learned_info.update(u_info)
    elif method == "ham-nn":
        if checkpoint is not None:
            raise ValueError("checkpoint= resumes one solve; method='ham-nn' solves per round: pass work_dir=")
        hs = ham_nn or HamNNSettings()
        if augment_rounds is not None:
            hs = replace(hs, augment_rounds=int(augment_rounds))
        if work_dir is not None:
            Path(work_dir).mkdir(parents=True, exist_ok=True)
        # H_nu must hold wherever the solver asks it: on a widened DeepReach box, learn there.
        widen = deepreach.widen if solver == "deepreach" and deepreach is not None else None
        domain = replace(problem if widen is None else problem.widened(widen), horizon=horizon)
        with tempfile.TemporaryDirectory() if work_dir is None else contextlib.nullcontext(work_dir) as wd:
            value, learned, learned_info = _ham_nn(box, domain, hs, seed, Path(wd), solve_with, compile, progress)
    elif method == "mb":
        widen = deepreach.widen if solver == "deepreach" and deepreach is not None else None
        domain = replace(problem if widen is None else problem.widened(widen), horizon=horizon)
        value, learned_info = _model_based(box, domain, mb, seed, work_dir, solve_with, progress)
    else:
        value = solve_with(make_estimator(method, env, problem, box, seed=seed, n_controls=n_controls))
    provenance = {
        "env_id": env.spec.id if env.spec else type(env.unwrapped).__name__,
        "env_kwargs": env_parameters(env),
        **({"env_identity": env.unwrapped.black_box_identity()}
           if hasattr(env.unwrapped, "black_box_identity") else {}),
        "method": method, "solver": solver, "grid_shape": list(shape) if solver == "grid" else None,
        "deepreach": _jsonable((deepreach or DeepReachSettings()).__dict__) if solver == "deepreach" else None,
        "horizon": horizon,
        "solver_info": _jsonable(value.info), "seed": seed, "ham_nn": learned_info if method != "mb" else None,
        **({"mb": learned_info} if method == "mb" else {}), "package_version": __version__,
        "torch_version": torch.__version__, "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "seconds": time.perf_counter() - started,
    }
    options = {"seed": seed, "n_controls": n_controls} if method == "sampled" else {}
    # MB's safe policy is the black box's own corners (the paper's, METHOD.md 7.3), as Ham-CA's
    cert = Certificate(value, method, problem_data(problem), threshold=0.0, provenance=provenance,
                       method_options=options, learned=learned,
                       policy={"method": "ham-ca", "options": {}} if method == "mb" else None)
    cert.bind(env, set_state=set_state, get_state=get_state, **problem_overrides)
    cheap = box.path == "simulate" and not getattr(env.unwrapped, "partial_state", False)
    if verify is True or (verify == "auto" and cheap):
        cert = verified_copy(cert, env, VerifySettings(n_samples=VERIFY_SAMPLES), progress=progress)
    return cert


def _ham_nn(box, problem, hs: HamNNSettings, seed: int, work_dir: Path, solve_with, compile, progress):
    """Collect, train, solve; then each augmentation round: label at the solved
    gradients, retrain on everything so far, solve again. u_psi is trained once,
    on the final data. Returns (value, estimator, info for the provenance)."""
    started = time.perf_counter()
    # Compiling the query kernel costs ~20 s once; worth it from some 1e8 queries.
    compile = compile is True or (compile == "auto" and hs.n_states * hs.n_controls >= 10 ** 8)
    data = collect(box, problem, hs.n_states, hs.n_controls, seed, out_dir=work_dir / "data",
                   chunk_states=hs.chunk_states, refine_steps=hs.refine_steps, face_fraction=hs.face_fraction,
                   compile=compile,
                   progress=progress)
    # what the data cost: this call's wall time, or the labelling's own clock where a resumed collection makes it more
    seconds = max(time.perf_counter() - started, data.info.get("seconds_total", 0.0))
    info = {"settings": _jsonable(hs.to_json()), "collect": dict(data.info, seconds=seconds), "rounds": []}
    value = None
    quarter = [problem.horizon * k / 4 for k in (1, 2, 3)]  # the gradients' times, besides t = 0
    for r in range(hs.augment_rounds + 1):
        last = r == hs.augment_rounds
        if r > 0:
            t0 = time.perf_counter()
            extra = augmentation_data(box, problem, value, hs, seed + r, out_dir=work_dir / f"augment_{r}",
                                      times=(0.0, *quarter), progress=progress, compile=compile)
            data = data.merged(extra)
            info["rounds"][-1]["augment_seconds"] = max(time.perf_counter() - t0, extra.info.get("seconds_total", 0.0))
        estimator, fit_info = learn_hamiltonian(data, problem, hs, work_dir=work_dir, tag=str(r),
                                                with_control=last and hs.control_data == "dataset", blackbox=box,
                                                progress=progress)
        t0 = time.perf_counter()
        needs_times = not last or hs.control_data == "gradients"
        value = solve_with(estimator, quarter if needs_times else None, tag=work_dir / f"value_{r}")
        info["rounds"].append(dict(fit_info, samples=len(data), solve_seconds=time.perf_counter() - t0))
    if hs.control_data == "gradients":  # u_psi learns where the safe policy will ask it: at the value's gradients
        t0 = time.perf_counter()
        # A grid classifier relabels every sample over its grid: draw one control per state, not n_controls.
        labelled = replace(hs, n_controls=1, refine_steps=0) if hs.control_grid else hs
        control_data = augmentation_data(box, problem, value, labelled, seed + hs.augment_rounds + 1,
                                         out_dir=work_dir / "control_data", times=(0.0, *quarter), progress=progress,
                                         compile=compile)
        collect_s = max(time.perf_counter() - t0, control_data.info.get("seconds_total", 0.0))
        estimator, u_info = learn_control(estimator, control_data, problem, hs, work_dir=work_dir, blackbox=box,
                                          progress=progress)
        info["control"] = dict(u_info, collect_seconds=collect_s)
    return value, estimator, info


def _model_based(box, problem, settings: EnsembleSettings, seed: int, work_dir, solve_with, progress):
    """MB: transitions drawn in the (solver's) box, the ensemble fitted, the robust
    Hamiltonian solved. Returns (value, info for the provenance)."""
    started = time.perf_counter()
    x, u, f = transitions(box, problem, settings.n_samples, seed=seed)
    collect_s = time.perf_counter() - started
    if work_dir is not None:
        Path(work_dir).mkdir(parents=True, exist_ok=True)
    ensemble = fit_ensemble(x, u, f, problem, settings, seed=seed, work_dir=work_dir, progress=progress)
    if work_dir is not None:
        ensemble.save(work_dir)
    t0 = time.perf_counter()
    value = solve_with(RobustHamiltonian(ensemble, problem, settings.disturbance),
                       tag=None if work_dir is None else Path(work_dir) / "value_mb")
    info = dict(ensemble.info, collect_seconds=collect_s, solve_seconds=time.perf_counter() - t0)
    return value, info


def _check_arguments(env, method, solver, grid_shape, horizon, seed, n_controls, augment_rounds, verify) -> None:
    """compute_certificate's arguments, refused before any query of the env."""
    env_instance("env", env)
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; available: {', '.join(SOLVERS)}")
    if verify not in (True, False, "auto"):
        raise ValueError(f"verify must be True, False or 'auto', got {verify!r}")
    if grid_shape is not None:
        if isinstance(grid_shape, (str, bytes)) or np.ndim(grid_shape) != 1:
            raise TypeError(f"grid_shape must be a sequence of node counts, got {grid_shape!r}")
        for i, n in enumerate(grid_shape):
            integer(f"grid_shape[{i}] (nodes)", n, low=3)
    if horizon is not None:
        number("horizon (seconds)", horizon, low=0, low_open=True)
    integer("seed", seed, low=0)
    integer("n_controls", n_controls, low=1)
    if augment_rounds is not None:
        integer("augment_rounds", augment_rounds, low=0)


def _warn_hooks(env, set_state, get_state, overrides) -> None:
    """The keyword hooks describe the env to one call; the adapted env describes it to all."""
    used = [k for k, v in (("set_state", set_state), ("get_state", get_state)) if v is not None]
    if missing_problem(env):  # the keywords stand in for a problem the env does not state
        used += sorted(overrides)
    if used:
        warnings.warn(f"compute_certificate({', '.join(k + '=' for k in used)}) is deprecated: describe the env "
                      "once with safe_gym.adapt(env, state=..., set_state=..., failure_margin=..., state_low=..., "
                      "state_high=..., horizon=...) and pass the adapted env here, to the filter and to evaluate "
                      "(docs/envs.md)", DeprecationWarning, stacklevel=3)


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

