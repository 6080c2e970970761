"""Ham-NN for a black box: collect Algorithm 1's labels, train H_nu (and u_psi), and
the augmentation of the paper's Remark 1, all resumable from a work directory.

    work_dir/data/            the first collection (chunks, manifest)
    work_dir/augment_<r>/     round r's collection at solved value gradients
    work_dir/h_net_<r>.ckpt   H_nu's training checkpoint after r rounds
    work_dir/control_data/    with control_data="gradients": u_psi's labels at the final value's gradients
    work_dir/u_net.ckpt       u_psi's
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from reach import ReachProblem
from reach.blackbox import BlackBox
from reach.dataset import FACE_DEPTH, CollectSettings, Dataset, collect, label_transitions, toward_faces
from reach.hamiltonian.neural import NeuralHamiltonian, calibrate_margin, train_control, train_hamiltonian
from reach.hamiltonian.sampled import ProjectedFlowMax, control_grid
from reach.training import FitSettings, without_default_devices

__all__ = ["GradientLabels", "HamNNSettings", "augmentation_data", "control_from_transitions", "control_grid",
           "gradient_costates", "learn_control", "learn_from_transitions", "learn_hamiltonian"]

CONTROL_DATA = ("dataset", "gradients")


@dataclass(frozen=True)
class HamNNSettings:
    """How Ham-NN is collected and trained (defaults: the paper's bicycle data, 500k
    states x 10k controls, our support-function H_nu, one augmentation round).

    refine_steps: pattern-search rounds polishing each label (0: Algorithm 1 as
    printed; see ``reach.dataset``). face_fraction: the share of drawn states
    moved near the box's faces (``reach.dataset``). margin: a uniform conservative
    shift H_nu - margin |p| of ``NeuralHamiltonian``; calibrated_margin: instead, a
    shift per coordinate, H_nu - sum_i c_i |p_i| with c = calibrated_margin x the
    bound that covers a ``margin_quantile`` share of H_nu's overestimates on the
    held-out samples (``calibrate_margin``; refitted after every training).
    architecture/vertices/hidden/fit: H_nu.
    control_hidden/control_fit: u_psi. control_grid: u_psi's form, 0 a regression
    of the maximising control (the paper's), n >= 2 a classifier of which of the
    n^m controls of a grid over the control box maximises <p, f^(x, u)> (labels
    recomputed through the black box): where two controls tie, steering left or
    right of an obstacle, a regression learns their average, a classifier one of
    them. control_data: where u_psi learns, "dataset" (every sample H_nu saw) or
    "gradients" (``augment_states`` new states at the final solved value's
    gradients over the horizon, where the safe policy queries it; the paper's
    car trains u_psi on value-gradient samples; with a control_grid these are
    drawn with one random control each, since the grid relabels them; for an env
    that gives visited transitions, the visited states at the value's gradients,
    labelled with their recorded flows: ``control_from_transitions``). augment_rounds: Remark 1's rounds (each
    labels ``augment_states`` new uniform states at the solved value's
    gradient times (1 + augment_noise * N(0, 1)), adds them to the data,
    retrains H_nu and solves again).
    """

    n_states: int = 500_000
    n_controls: int = 10_000
    refine_steps: int = 8
    face_fraction: float = 0.3
    margin: float = 0.0
    calibrated_margin: float = 0.0
    margin_quantile: float = 0.999
    chunk_states: int = 10_000
    architecture: str = "support"
    vertices: int = 8
    hidden: tuple[int, ...] = (128, 128, 128)
    fit: FitSettings = field(default_factory=lambda: FitSettings(epochs=100, batch_size=1024, patience=20))
    control_hidden: tuple[int, ...] = (64, 64)
    control_fit: FitSettings = field(default_factory=lambda: FitSettings(epochs=30, batch_size=1000))
    control_grid: int = 0
    control_data: str = "dataset"
    dissipation: str = "network"
    augment_rounds: int = 1
    augment_states: int | None = None
    augment_noise: float = 0.1

    def __post_init__(self) -> None:
        if self.margin < 0 or self.calibrated_margin < 0:
            raise ValueError("margin and calibrated_margin must be >= 0")
        if self.margin and self.calibrated_margin:
            raise ValueError("give a uniform margin or a calibrated_margin, not both")
        if not isinstance(self.control_grid, int) or self.control_grid < 0 or self.control_grid == 1:
            raise ValueError(f"control_grid must be 0 (regression) or >= 2 nodes per axis, got {self.control_grid}")
        if self.control_data not in CONTROL_DATA:
            raise ValueError(f"control_data must be one of {CONTROL_DATA}, got {self.control_data!r}")
        if not 0 < self.margin_quantile < 1:
            raise ValueError(f"margin_quantile must be in (0, 1), got {self.margin_quantile}")

    def to_json(self) -> dict:
        return without_default_devices(asdict(self))


def learn_hamiltonian(data: Dataset, problem: ReachProblem, settings: HamNNSettings, *, work_dir, tag: str,
                      with_control: bool, blackbox: BlackBox | None = None,
                      progress: bool = True) -> tuple[NeuralHamiltonian, dict]:
    """Train H_nu (checkpoint ``work_dir/h_net_<tag>.ckpt``) and, if asked, u_psi on
    the same data (``learn_control``; a ``control_grid`` needs the black box)."""
    work_dir = Path(work_dir)
    started = time.perf_counter()
    h_net, h_hist = train_hamiltonian(data, problem, settings.hidden, settings.fit,
                                      architecture=settings.architecture, vertices=settings.vertices,
                                      checkpoint=work_dir / f"h_net_{tag}.ckpt", progress=progress)
    info = {"h_net": _summary(h_hist), "h_seconds": time.perf_counter() - started + h_hist["resumed_seconds"]}
    flow_bound = data.flow_abs_max.amax(0).tolist()
    estimator = NeuralHamiltonian(h_net, problem.control_box, dissipation=settings.dissipation,
                                  flow_bound=flow_bound, margin=settings.margin)
    if settings.calibrated_margin:
        estimator.margin = calibrate_margin(estimator, data, settings.fit, settings.margin_quantile,
                                            settings.calibrated_margin)
        info["margin"] = estimator.margin
    if with_control:
        estimator, u_info = learn_control(estimator, data, problem, settings, work_dir=work_dir, blackbox=blackbox,
                                          progress=progress)
        info.update(u_info)
    return estimator, info


def learn_control(estimator: NeuralHamiltonian, data: Dataset, problem: ReachProblem, settings: HamNNSettings, *,
                  work_dir, blackbox: BlackBox | None = None, progress: bool = True) -> tuple[NeuralHamiltonian, dict]:
    """``estimator`` with u_psi trained on ``data`` (checkpoint ``work_dir/u_net.ckpt``):
    a regression on the data's maximising controls, or with ``control_grid`` a
    classifier whose labels are the grid's maximisers at the data's (x, p)."""
    started = time.perf_counter()
    Path(work_dir).mkdir(parents=True, exist_ok=True)
    grid = None
    if settings.control_grid:
        if blackbox is None:
            raise ValueError("control_grid needs the black box to label the grid's controls")
        grid = control_grid(problem, settings.control_grid)
        _, best, _ = ProjectedFlowMax(blackbox, problem)(data.x, data.p, grid)
        data = dataclasses.replace(data, u=grid[best])
    u_net, u_hist = train_control(data, problem, settings.control_hidden, settings.control_fit, control_set=grid,
                                  checkpoint=Path(work_dir) / "u_net.ckpt", progress=progress)
    info = {"u_net": _summary(u_hist), "u_seconds": time.perf_counter() - started + u_hist["resumed_seconds"],
            "u_samples": len(data)}
    return estimator.with_control(u_net, None if grid is None else grid.tolist()), info


def _kept(transitions: dict, corners_only: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(controls [K, m], flows [N, K, n]) of the method: all the recorded controls, or Ham-CA's corners."""
    keep = list(transitions["corners"]) if corners_only else list(range(len(transitions["controls"])))
    controls = torch.as_tensor(transitions["controls"], dtype=torch.float64)[keep]
    return controls, torch.as_tensor(transitions["flows"], dtype=torch.float64)[:, keep]


def learn_from_transitions(transitions: dict, problem: ReachProblem, settings: HamNNSettings, *, work_dir,
                           corners_only: bool = False, costates: int = 4, seed: int = 0,
                           progress: bool = True) -> tuple[NeuralHamiltonian, dict]:
    """Ham-NN (or, ``corners_only``, Ham-CA) from recorded flows of a finite control
    set, for envs whose states are visited rather than drawn (``visited_transitions``:
    x [N, n], flows [N, K, n], controls [K, m], corners). Each state gets
    ``costates`` unit costates (``reach.dataset.label_transitions``); H_nu is the
    support function of K learned velocity vectors (exact for K controls), u_psi a
    classifier over the controls on the same samples; with ``control_data="gradients"``
    no u_psi yet (``control_from_transitions`` trains it once the value is solved)."""
    work_dir = Path(work_dir)
    controls, flows = _kept(transitions, corners_only)
    data = label_transitions(torch.as_tensor(transitions["x"]), flows, controls, costates, seed)
    tag = "ca" if corners_only else "nn"
    started = time.perf_counter()
    h_net, h_hist = train_hamiltonian(data, problem, settings.hidden, settings.fit, architecture="support",
                                      vertices=len(controls), checkpoint=work_dir / f"h_net_{tag}.ckpt",
                                      progress=progress)
    info = {"samples": len(data), "controls": controls.tolist(), "h_net": _summary(h_hist),
            "h_seconds": time.perf_counter() - started + h_hist["resumed_seconds"]}
    u_net = None
    if settings.control_data == "dataset":
        started = time.perf_counter()
        u_net, u_hist = train_control(data, problem, settings.control_hidden, settings.control_fit,
                                      control_set=controls, checkpoint=work_dir / f"u_net_{tag}.ckpt",
                                      progress=progress)
        info.update(u_net=_summary(u_hist), u_seconds=time.perf_counter() - started + u_hist["resumed_seconds"])
    estimator = NeuralHamiltonian(h_net, problem.control_box, u_net, dissipation=settings.dissipation,
                                  flow_bound=data.flow_abs_max.amax(0).tolist(), margin=settings.margin,
                                  control_set=controls.tolist())
    if settings.calibrated_margin:
        estimator.margin = calibrate_margin(estimator, data, settings.fit, settings.margin_quantile,
                                            settings.calibrated_margin)
        info["margin"] = estimator.margin
    return estimator, info


@dataclass(frozen=True)
class GradientLabels:
    """Which labels ``control_from_transitions`` makes: the value's gradient at each of ``times``
    at every visited state, over the recorded controls (``corners_only``: Ham-CA's corners alone).

    ``ignore``: coordinates whose gradient components the labels leave out (u_psi still sees
    the whole gradient): those the value was trained flat along (a DeepReach gradient
    penalty), where what is left of dV/dx_i is noise that their flows, the fastest of the
    state, would turn into the label (the quadruped's yaw rate, the last command, moves 20/s
    when the command turns about)."""

    times: tuple[float, ...] = (0.0,)
    ignore: tuple[int, ...] = ()
    corners_only: bool = False


def control_from_transitions(estimator: NeuralHamiltonian, transitions: dict, problem: ReachProblem, value,
                             settings: HamNNSettings, labels: GradientLabels | None = None, *, work_dir,
                             progress: bool = True) -> tuple[NeuralHamiltonian, dict]:
    """``estimator`` with u_psi trained where the safe policy asks it: at every visited
    state, the solved value's gradient at each of ``labels.times``, labelled with the recorded
    flows (argmax_k <grad V, f_k>: exact for the K controls; checkpoint
    ``work_dir/u_net_<tag>_gradients.ckpt``). Random unit costates, which H_nu learns
    from, rarely point where grad V does (the positions' components dominate it)."""
    labels = labels or GradientLabels()
    if not isinstance(labels, GradientLabels):
        raise TypeError(f"labels must be a reach.ham_nn.GradientLabels, got {type(labels).__name__}")
    times, ignore, corners_only = labels.times, labels.ignore, labels.corners_only
    started = time.perf_counter()
    Path(work_dir).mkdir(parents=True, exist_ok=True)
    controls, flows = _kept(transitions, corners_only)
    x = torch.as_tensor(transitions["x"], dtype=torch.float64)
    if any(isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < x.shape[1] for i in ignore):
        raise ValueError(f"ignore must hold coordinate indices in [0, {x.shape[1]}), got {tuple(ignore)}")
    kept = torch.ones(x.shape[1], dtype=torch.float64)
    kept[list(ignore)] = 0.0
    parts = {"x": [], "p": [], "p_norm": [], "h": [], "u": [], "flow_abs_max": []}
    for t in times:
        g = torch.cat([value.grad(c, t).double() for c in x.split(65536)])
        norm = torch.linalg.vector_norm(g, dim=1)
        ok = (norm > 1e-9) & (torch.linalg.vector_norm(g * kept, dim=1) > 1e-9)  # flat: no direction to label
        p = g[ok] / norm[ok, None]
        h, idx = torch.einsum("bkn,bn->bk", flows[ok], p * kept).max(1)
        for key, part in zip(parts, (x[ok], p, norm[ok], h, controls[idx], flows[ok].abs().amax(1))):
            parts[key].append(part)
    if not sum(len(part) for part in parts["x"]):
        raise ValueError("the value's gradient vanishes on the kept coordinates at every visited state: "
                         "no direction to label u_psi with")
    data = Dataset(**{key: torch.cat(part) for key, part in parts.items()}, settings={"times": list(times)})
    tag = "ca" if corners_only else "nn"
    u_net, u_hist = train_control(data, problem, settings.control_hidden, settings.control_fit, control_set=controls,
                                  checkpoint=Path(work_dir) / f"u_net_{tag}_gradients.ckpt", progress=progress)
    info = {"u_net": _summary(u_hist), "u_samples": len(data), "u_times": list(times), "u_ignored": list(ignore),
            "u_seconds": time.perf_counter() - started + u_hist["resumed_seconds"]}
    return estimator.with_control(u_net, controls.tolist()), info


def augmentation_data(blackbox: BlackBox, problem: ReachProblem, value, settings: HamNNSettings, seed: int, *,
                      out_dir, times=(0.0,), progress: bool = True, compile: bool = False,
                      backend="local") -> Dataset:
    """Labels at new uniform states whose costates are the solved value's gradients
    at the given times (the states split evenly among them), perturbed
    multiplicatively (METHOD.md 2.4). States where the gradient vanishes (the
    value is flat there) are skipped: they carry no direction. ``backend``: collect's."""
    n = settings.augment_states or settings.n_states
    states, gradients = gradient_costates(problem, value, settings, seed, times)
    labels = CollectSettings(n, settings.n_controls, seed + 1, chunk_states=settings.chunk_states,
                             refine_steps=settings.refine_steps)
    return collect(blackbox, problem, labels, out_dir=out_dir, states=states, gradients=gradients, compile=compile,
                   progress=progress, backend=backend)


def gradient_costates(problem: ReachProblem, value, settings: HamNNSettings, seed: int,
                      times=(0.0,)) -> tuple[torch.Tensor, torch.Tensor]:
    """``augment_states`` (default ``n_states``) uniform states, some moved toward
    the faces, and the value's gradients there at ``times`` (split evenly), each
    times (1 + augment_noise N(0, 1)) per coordinate: (states, costates) [n, n_x]."""
    n = settings.augment_states or settings.n_states
    gen = torch.Generator().manual_seed(seed + 7919)
    kept_x, kept_p = [], []
    while sum(len(x) for x in kept_x) < n:
        x = problem.state_box.sample(n, generator=gen, dtype=torch.float64)
        if settings.face_fraction > 0:
            x = toward_faces(x, problem, settings.face_fraction, FACE_DEPTH, gen)
        groups = torch.arange(n) * len(times) // n
        g = torch.cat([value.grad(x[groups == k], t).double() for k, t in enumerate(times)])
        x = torch.cat([x[groups == k] for k in range(len(times))])
        g = g * (1 + settings.augment_noise * torch.randn(g.shape, generator=gen, dtype=torch.float64))
        ok = torch.linalg.vector_norm(g, dim=1) > 1e-9
        kept_x.append(x[ok])
        kept_p.append(g[ok])
    order = torch.randperm(n, generator=gen)  # mix the times across chunks
    return torch.cat(kept_x)[:n][order], torch.cat(kept_p)[:n][order]


def _summary(history: dict) -> dict:
    return {k: history[k] for k in ("best_val_loss", "best_epoch", "epochs_run", "n_train", "n_val")}
