"""What the learned estimators do before and around the solve: Ham-NN's rounds (collect,
train, solve, augment), MB's ensemble, and learning from visited transitions on envs whose
states cannot be drawn. ``safe_gym.estimators`` calls these through a ``Run``."""

from __future__ import annotations

import contextlib
import tempfile
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import gymnasium as gym
import torch

from reach import ReachProblem
from reach.blackbox import flow
from reach.dataset import CollectSettings, collect
from reach.deepreach.bellman import Recorded
from reach.ensemble import EnsembleSettings, RobustHamiltonian, fit_ensemble, transitions
from reach.ham_nn import (
    GradientLabels,
    HamNNSettings,
    augmentation_data,
    control_from_transitions,
    learn_control,
    learn_from_transitions,
    learn_hamiltonian,
)
from reach.training import FitSettings
from safe_gym.blackbox import EnvBlackBox
from safe_gym.validate import jsonable

__all__ = ["Fitted", "Run"]


@dataclass
class Run:
    """One compute_certificate call as the estimators see it: the env and its black box, the
    problem to solve (horizon applied), the solver, and where and how to work."""

    env: gym.Env
    box: EnvBlackBox
    problem: ReachProblem
    solver: object  # a safe_gym.solvers object, prepared for the problem
    seed: int = 0
    work_dir: Path | None = None
    progress: bool = True
    device: object = None
    visited: object = None  # the env's visited-transition collector, where its states cannot be drawn

    def solve(self, hamiltonian, times=None, tag=None, recorded=None):
        """V for ``hamiltonian`` on the problem's own box (DeepReach widens it itself); FVI and
        D-FVI step the black box, or use ``recorded`` transitions (``reach.deepreach.bellman.Recorded``)."""
        return self.solver.solve(self.problem, hamiltonian, times=times, tag=tag, device=self.device,
                                 progress=self.progress, flows=recorded or self.flows)

    def flows(self, x, u):  # the black box's flows, for DeepReach's FVI and D-FVI objectives
        return flow(self.box, self.problem, x.double(), u.double()).to(x.dtype)

    def domain(self) -> ReachProblem:
        """Where a learned estimator must hold: the solver's box (DeepReach may widen it)."""
        widen = self.solver.widen
        return self.problem if widen is None else replace(self.problem.widened(widen), horizon=self.problem.horizon)

    def quarters(self) -> list[float]:
        """The times-to-go besides t = 0 at which u_psi learns the value's gradients."""
        return [self.problem.horizon * k / 4 for k in (1, 2, 3)]

    def on_device(self, settings):
        """``settings`` (HamNNSettings, EnsembleSettings) with each of its network fits on this
        run's device, where the fit names none of its own."""
        if self.device is None:
            return settings
        fits = {f.name: replace(v, device=str(self.device)) for f in fields(settings)
                if isinstance(v := getattr(settings, f.name), FitSettings) and v.device is None}
        return replace(settings, **fits)

    @contextlib.contextmanager
    def folder(self):
        """work_dir, made; or a temporary folder removed afterwards."""
        if self.work_dir is not None:
            Path(self.work_dir).mkdir(parents=True, exist_ok=True)
            yield Path(self.work_dir)
        else:
            with tempfile.TemporaryDirectory() as wd:
                yield Path(wd)


@dataclass
class Fitted:
    """What an estimator hands back: the solved value, the learned estimator the certificate
    keeps (None for black-box corners), provenance, and the certificate's safe policy."""

    value: object
    learned: object = None
    info: dict | None = None
    policy: dict | None = None
    options: dict | None = None


def learn_visited(run: Run, hs: HamNNSettings, corners_only: bool) -> Fitted:
    """Ham-NN (or Ham-CA's corners) learned from transitions the env's own runs visited."""
    hs = run.on_device(hs)
    if getattr(run.solver, "checkpoint", None) is not None:
        raise ValueError(f"{type(run.env.unwrapped).__name__} learns from visited states and solves after it: "
                         "pass work_dir=, not a solver checkpoint")
    tag = "ham-ca" if corners_only else "ham-nn"
    with run.folder() as wd:
        t0 = time.perf_counter()
        data = run.visited(wd / "transitions", seed=run.seed, progress=run.progress)
        # the env's own count of its collection, where it keeps one, survives a resumed run
        collect_s = data.pop("seconds", None) or time.perf_counter() - t0
        learned, info = learn_from_transitions(data, run.problem, hs, work_dir=wd, corners_only=corners_only,
                                               seed=run.seed, progress=run.progress)
        info.update(settings=jsonable(hs.to_json()), collect_seconds=collect_s)
        t0 = time.perf_counter()
        value = run.solve(learned, tag=wd / f"value_{tag}", recorded=_recorded(run, data))
        info["solve_seconds"] = time.perf_counter() - t0
        if hs.control_data == "gradients":  # u_psi where the safe policy asks it, as for drawn states
            # the labels leave out what DeepReach was told to keep V flat along (its gradient penalty)
            penalty = getattr(getattr(run.solver, "settings", None), "gradient_penalty", None) or ()
            flat = tuple(i for i, w in enumerate(penalty) if w > 0)
            labels = GradientLabels(times=(0.0, *run.quarters()), ignore=flat, corners_only=corners_only)
            learned, u_info = control_from_transitions(learned, data, run.problem, value, hs, labels, work_dir=wd,
                                                       progress=run.progress)
            info.update(u_info)
    return Fitted(value, learned, info)


def _recorded(run: Run, data: dict) -> Recorded | None:
    """The visited transitions as FVI's and D-FVI's Bellman targets (None for the HJB residual,
    which does not use them): the recording period is the env's control period."""
    if getattr(run.solver, "objective", "hjb") == "hjb":
        return None
    dt = getattr(run.env.unwrapped, "dt", None)
    if dt is None:
        raise ValueError(f"objective={run.solver.objective!r} steps along recorded flows: "
                         f"{type(run.env.unwrapped).__name__} must state its control period (dt)")
    return Recorded(torch.as_tensor(data["x"], dtype=torch.float32), torch.as_tensor(data["flows"],
                    dtype=torch.float32), float(dt))


def ham_nn_rounds(run: Run, hs: HamNNSettings, compile, backend="local") -> Fitted:
    """Collect, train, solve; then each augmentation round: label at the solved gradients,
    retrain on everything so far, solve again. u_psi is trained once, on the final data."""
    hs = run.on_device(hs)
    if getattr(run.solver, "checkpoint", None) is not None:
        raise ValueError("a solver checkpoint resumes one solve; method='ham-nn' solves per round: pass work_dir=")
    problem = run.domain()  # H_nu must hold wherever the solver asks it: on a widened DeepReach box, learn there
    with run.folder() as wd:
        return _rounds(run, problem, hs, compile, backend, wd)


def _rounds(run: Run, problem: ReachProblem, hs: HamNNSettings, compile, backend, wd: Path) -> Fitted:
    started, box = time.perf_counter(), run.box
    # Compiling the query kernel costs ~20 s once; worth it from some 1e8 queries.
    compile = compile is True or (compile == "auto" and hs.n_states * hs.n_controls >= 10 ** 8)
    labels = CollectSettings(hs.n_states, hs.n_controls, run.seed, chunk_states=hs.chunk_states,
                             refine_steps=hs.refine_steps, face_fraction=hs.face_fraction)
    data = collect(box, problem, labels, out_dir=wd / "data", compile=compile, progress=run.progress, backend=backend)
    # what the data cost: this call's wall time, or the labelling's own clock where a resumed collection makes it more
    seconds = max(time.perf_counter() - started, data.info.get("seconds_total", 0.0))
    info = {"settings": jsonable(hs.to_json()), "collect": dict(data.info, seconds=seconds), "rounds": []}
    value, times = None, (0.0, *run.quarters())  # the gradients' times
    for r in range(hs.augment_rounds + 1):
        last = r == hs.augment_rounds
        if r > 0:
            t0 = time.perf_counter()
            extra = augmentation_data(box, problem, value, hs, run.seed + r, out_dir=wd / f"augment_{r}",
                                      times=times, progress=run.progress, compile=compile, backend=backend)
            data = data.merged(extra)
            info["rounds"][-1]["augment_seconds"] = max(time.perf_counter() - t0, extra.info.get("seconds_total", 0.0))
        estimator, fit_info = learn_hamiltonian(data, problem, hs, work_dir=wd, tag=str(r),
                                                with_control=last and hs.control_data == "dataset", blackbox=box,
                                                progress=run.progress)
        t0 = time.perf_counter()
        needs_times = not last or hs.control_data == "gradients"
        value = run.solve(estimator, run.quarters() if needs_times else None, tag=wd / f"value_{r}")
        info["rounds"].append(dict(fit_info, samples=len(data), solve_seconds=time.perf_counter() - t0))
    if hs.control_data == "gradients":  # u_psi learns where the safe policy will ask it: at the value's gradients
        t0 = time.perf_counter()
        # A grid classifier relabels every sample over its grid: draw one control per state, not n_controls.
        labelled = replace(hs, n_controls=1, refine_steps=0) if hs.control_grid else hs
        control_data = augmentation_data(box, problem, value, labelled, run.seed + hs.augment_rounds + 1,
                                         out_dir=wd / "control_data", times=times, progress=run.progress,
                                         compile=compile, backend=backend)
        collect_s = max(time.perf_counter() - t0, control_data.info.get("seconds_total", 0.0))
        estimator, u_info = learn_control(estimator, control_data, problem, hs, work_dir=wd, blackbox=box,
                                          progress=run.progress)
        info["control"] = dict(u_info, collect_seconds=collect_s)
    return Fitted(value, estimator, info)


def model_based(run: Run, settings: EnsembleSettings) -> Fitted:
    """MB: transitions drawn in the (solver's) box, the ensemble fitted, the robust
    Hamiltonian solved. Its safe policy is the black box's own corners (METHOD.md 7.3)."""
    settings = run.on_device(settings)
    if run.visited is not None:
        return model_based_visited(run, settings)
    problem, started = run.domain(), time.perf_counter()
    x, u, f = transitions(run.box, problem, settings.n_samples, seed=run.seed)
    collect_s = time.perf_counter() - started
    work_dir = None if run.work_dir is None else Path(run.work_dir)
    if work_dir is not None:
        work_dir.mkdir(parents=True, exist_ok=True)
    ensemble = fit_ensemble(x, u, f, problem, settings, seed=run.seed, work_dir=work_dir, progress=run.progress)
    if work_dir is not None:
        ensemble.save(work_dir)
    t0 = time.perf_counter()
    value = run.solve(RobustHamiltonian(ensemble, problem, settings.disturbance),
                      tag=None if work_dir is None else work_dir / "value_mb")
    info = dict(ensemble.info, collect_seconds=collect_s, solve_seconds=time.perf_counter() - t0)
    return Fitted(value, None, info, policy={"method": "ham-ca", "options": {}})


def model_based_visited(run: Run, settings: EnsembleSettings) -> Fitted:
    """MB where states are visited, not drawn (the quadruped): the ensemble fitted to the recorded
    branches, each visited state under each recorded control, its positions (the coordinates the
    env names px and py) shifted uniformly in [-2, 2] (the flows do not depend on where the body
    is; the paper's augmentation), the robust Hamiltonian solved. The safe policy is Ham-CA's
    corners learned from the same transitions at the solved value's gradients, as Ham-CA's on
    such an env (``learn_visited``)."""
    if getattr(run.solver, "checkpoint", None) is not None:
        raise ValueError(f"{type(run.env.unwrapped).__name__} learns from visited states and solves after it: "
                         "pass work_dir=, not a solver checkpoint")
    hs = run.on_device(HamNNSettings(control_data="gradients"))  # u_psi once, at the solved value's gradients
    with run.folder() as wd:
        started = time.perf_counter()
        data = run.visited(wd / "transitions", seed=run.seed, progress=run.progress)
        collect_s = data.pop("seconds", None) or time.perf_counter() - started
        x = torch.as_tensor(data["x"], dtype=torch.float64)
        controls = torch.as_tensor(data["controls"], dtype=torch.float64)
        xs, us = x.repeat_interleave(len(controls), 0), controls.repeat(len(x), 1)
        names = tuple(getattr(run.env.unwrapped, "state_names", ()) or ())
        where = [i for i, name in enumerate(names) if name in ("px", "py")]
        gen = torch.Generator().manual_seed(run.seed)
        shift = torch.rand(len(xs), len(where), generator=gen, dtype=torch.float64)
        xs[:, where] += 4.0 * shift - 2.0
        flows = torch.as_tensor(data["flows"], dtype=torch.float64).reshape(len(xs), -1)
        ensemble = fit_ensemble(xs, us, flows, run.problem, settings, seed=run.seed, work_dir=wd,
                                progress=run.progress)
        ensemble.save(wd)
        t0 = time.perf_counter()
        value = run.solve(RobustHamiltonian(ensemble, run.problem, settings.disturbance), tag=wd / "value_mb")
        solve_s = time.perf_counter() - t0
        corners, h_info = learn_from_transitions(data, run.problem, hs, work_dir=wd, corners_only=True,
                                                 seed=run.seed, progress=run.progress)
        labels = GradientLabels(times=(0.0, *run.quarters()), corners_only=True)
        learned, u_info = control_from_transitions(corners, data, run.problem, value, hs, labels, work_dir=wd,
                                                   progress=run.progress)
    info = dict(ensemble.info, collect_seconds=collect_s, solve_seconds=solve_s, policy="ham-ca corners, learned",
                samples=h_info["samples"], h_seconds=h_info["h_seconds"], **u_info)
    return Fitted(value, learned, info)
