"""MB, the paper's model-based baseline (METHOD.md 7.2): an ensemble of control-affine
networks f^(x, u) = f1(x) + f2(x) u fitted to black-box transitions, and the robust
Hamiltonian that charges the ensemble's disagreement as a disturbance,

    H^(x, p) = max over the control box's corners u of  sum_i p_i mu_i(x, u) - |p_i| d_i(x, u),

mu and sigma the ensemble's mean and (unbiased) standard deviation, d = k sigma (the
paper: k = 1 for the car, 3 for the quadruped). Where the models agree the robust H is the
model's; where they do not, the tube grows: an estimator that knows what it does not know.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from reach._checks import as_batch, check_same_batch
from reach._files import check_file_target, replace_atomically
from reach.blackbox import BlackBox, flow
from reach.hamiltonian.base import FrozenHamiltonian, Hamiltonian
from reach.problem import ReachProblem
from reach.training import FitSettings, fit, without_default_devices

__all__ = ["ControlAffineNet", "Ensemble", "EnsembleSettings", "RobustHamiltonian", "fit_ensemble", "transitions"]

ENSEMBLE_FILE = "mb_ensemble.safetensors"


@dataclass(frozen=True)
class EnsembleSettings:
    """n_models control-affine nets of hidden ``width``, each fitted (``fit``: summed MSE on
    standardised flows) to a random ``subset`` of ``n_samples`` transitions drawn uniformly in
    the state and control boxes; ``disturbance`` k in d = k sigma."""

    n_models: int = 5
    width: int = 64
    n_samples: int = 200_000
    subset: float = 0.6
    disturbance: float = 1.0
    fit: FitSettings = field(default_factory=lambda: FitSettings(epochs=30, batch_size=1000, lr=1e-3, patience=5))

    def __post_init__(self) -> None:
        if self.n_models < 2:
            raise ValueError(f"n_models must be at least 2 (sigma is the ensemble's spread), got {self.n_models}")
        if self.width < 1 or self.n_samples < 10:
            raise ValueError(f"width must be positive and n_samples at least 10, got {self.width}, {self.n_samples}")
        if not 0 < self.subset <= 1:
            raise ValueError(f"subset must be in (0, 1], got {self.subset}")
        if not self.disturbance >= 0:
            raise ValueError(f"disturbance must be >= 0, got {self.disturbance}")

    def to_json(self) -> dict:
        return without_default_devices(asdict(self))


def _mlp(n_in: int, width: int, n_out: int) -> nn.Sequential:
    """Linear -> ReLU -> BN -> Linear -> ReLU -> BN -> Linear (the paper's CAFCNet parts)."""
    return nn.Sequential(nn.Linear(n_in, width), nn.ReLU(), nn.BatchNorm1d(width), nn.Linear(width, width),
                         nn.ReLU(), nn.BatchNorm1d(width), nn.Linear(width, n_out))


class ControlAffineNet(nn.Module):
    """f^(x, u) = f1(x) + f2(x) u on inputs [B, n + m] (state, then control).

    States enter standardised, angles as (cos, sin); controls scaled to [-1, 1] over the
    control box; the output is the flow standardised by (f_mean, f_std), so that every
    coordinate weighs alike in the loss. ``flows(x, u)`` gives it in state units per second.
    """

    def __init__(self, n: int, m: int, width: int, state_mean, state_std, control_low, control_high,
                 f_mean, f_std, periodic=()) -> None:
        super().__init__()
        self.n, self.m, self.width, self.periodic = int(n), int(m), int(width), tuple(int(i) for i in periodic)
        self.plain = [i for i in range(n) if i not in self.periodic]
        for name, value in (("state_mean", state_mean), ("state_std", state_std), ("control_low", control_low),
                            ("control_high", control_high), ("f_mean", f_mean), ("f_std", f_std)):
            self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32).clone())
        n_in = len(self.plain) + 2 * len(self.periodic)
        self.drift, self.gain = _mlp(n_in, width, n), _mlp(n_in, width, n * m)

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        plain = (x[:, self.plain] - self.state_mean[self.plain]) / self.state_std[self.plain]
        angles = x[:, list(self.periodic)]
        return torch.cat([plain, torch.cos(angles), torch.sin(angles)], 1)

    def forward(self, xu: torch.Tensor) -> torch.Tensor:
        x, u = xu[:, :self.n], xu[:, self.n:]
        u = 2 * (u - self.control_low) / (self.control_high - self.control_low) - 1
        z = self._features(x)
        return self.drift(z) + (self.gain(z).view(-1, self.n, self.m) @ u[:, :, None])[:, :, 0]

    def flows(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """f^(x, u) [B, n] in state units per second (evaluation mode)."""
        return self(torch.cat([x, u], 1)) * self.f_std + self.f_mean

    def config(self) -> dict:
        return {"n": self.n, "m": self.m, "width": self.width, "periodic": list(self.periodic)}


class Ensemble:
    """The fitted models; ``moments(x, u)``: the mean and unbiased std of their flows."""

    def __init__(self, nets: list[ControlAffineNet], info: dict | None = None) -> None:
        if len(nets) < 2:
            raise ValueError("an ensemble needs at least 2 models")
        self.nets, self.info = nets, dict(info or {})
        for net in nets:
            net.eval()

    @torch.no_grad()
    def moments(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, sigma) [B, n] each at x [B, n], u [B, m], in x's dtype."""
        on = next(self.nets[0].parameters()).device  # where they were fitted; results come back to x's
        preds = torch.stack([net.flows(x.to(on, torch.float32), u.to(on, torch.float32)) for net in self.nets])
        return preds.mean(0).to(x.device, x.dtype), preds.std(0, unbiased=True).to(x.device, x.dtype)

    def save(self, folder) -> str:
        """The models in one safetensors file in ``folder`` (written atomically); its name."""
        tensors = {f"{k}.{name}": v.detach().cpu().contiguous() for k, net in enumerate(self.nets)
                   for name, v in net.state_dict().items()}
        meta = {"config": json.dumps(self.nets[0].config()), "n_models": str(len(self.nets)),
                "info": json.dumps(self.info)}
        Path(folder).mkdir(parents=True, exist_ok=True)
        replace_atomically(Path(folder) / ENSEMBLE_FILE, lambda tmp: save_file(tensors, str(tmp), metadata=meta))
        return ENSEMBLE_FILE

    @classmethod
    def load(cls, folder) -> Ensemble:
        """The models ``save`` wrote in ``folder``; ValueError for a file that is not one."""
        path = check_file_target(Path(folder) / ENSEMBLE_FILE, "ensemble file")
        if not path.is_file():
            raise ValueError(f"{path} does not exist: no ensemble was saved in {folder}")
        try:
            with safe_open(str(path), "pt") as f:
                meta = f.metadata() or {}
            tensors, config, n_models = load_file(str(path)), json.loads(meta["config"]), int(meta["n_models"])
        except Exception as e:  # noqa: BLE001 - whatever the parser says of a file that is not ours
            raise ValueError(f"{path} is not an ensemble file written by Ensemble.save ({e})") from None
        nets = []
        for k in range(n_models):
            own = {name[len(f"{k}."):]: v for name, v in tensors.items() if name.startswith(f"{k}.")}
            net = ControlAffineNet(config["n"], config["m"], config["width"], own["state_mean"], own["state_std"],
                                   own["control_low"], own["control_high"], own["f_mean"], own["f_std"],
                                   config["periodic"])
            net.load_state_dict(own)
            nets.append(net)
        return cls(nets, json.loads(meta["info"]))


def transitions(blackbox: BlackBox, problem: ReachProblem, n: int, seed: int = 0,
                batch: int = 65536) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(x [n, n_x], u [n, m], f^ [n, n_x]): states and controls drawn uniformly in their boxes
    (seeded), flows through the black box; float64."""
    gen = torch.Generator().manual_seed(seed)
    x = problem.state_box.sample(n, generator=gen, dtype=torch.float64)
    u = problem.control_box.sample(n, generator=gen, dtype=torch.float64)
    f = torch.cat([flow(blackbox, problem, x[i:i + batch], u[i:i + batch]) for i in range(0, n, batch)])
    return x, u, f


def fit_ensemble(x: torch.Tensor, u: torch.Tensor, f: torch.Tensor, problem: ReachProblem,
                 settings: EnsembleSettings | None = None, *, seed: int = 0, work_dir=None,
                 progress: bool = True) -> Ensemble:
    """``settings.n_models`` ControlAffineNets, model k on its own random subset of the
    transitions (seed + k). ``work_dir``: each fit checkpoints there (a stopped run resumes)."""
    s = settings or EnsembleSettings()
    x, f = as_batch("x", x, problem.state_dim), as_batch("f", f, problem.state_dim)
    u = as_batch("u", u, problem.control_dim)
    check_same_batch(x=x, u=u, f=f)
    if len(x) < 10:
        raise ValueError(f"fit_ensemble needs at least 10 transitions, got {len(x)}")
    started = time.perf_counter()
    x, u, f = x.float(), u.float(), f.float()
    clo, chi = problem.control_box.tensors(dtype=torch.float32)
    f_mean, f_std = f.mean(0), f.std(0).clamp_min(1e-6)
    s_mean, s_std = x.mean(0), x.std(0).clamp_min(1e-6)
    inputs, targets = torch.cat([x, u], 1), (f - f_mean) / f_std
    nets, fits = [], []
    for k in range(s.n_models):
        torch.manual_seed(seed + k)
        net = ControlAffineNet(problem.state_dim, problem.control_dim, s.width, s_mean, s_std, clo, chi, f_mean,
                               f_std, problem.periodic_dims)
        own = max(2, int(s.subset * len(x)))  # this model's share of the transitions
        rows = torch.randperm(len(x), generator=torch.Generator().manual_seed(seed + k))[:own]
        ckpt = None if work_dir is None else Path(work_dir) / f"mb_model_{k}.ckpt"
        history = fit(net, inputs[rows], targets[rows], _summed_mse, replace(s.fit, seed=seed + k), checkpoint=ckpt,
                      progress=progress, desc=f"MB model {k + 1}/{s.n_models}")
        fits.append({"best_val_loss": history["best_val_loss"], "epochs_run": history["epochs_run"],
                     "seconds": history["seconds"]})
        nets.append(net)
    info = {"settings": s.to_json(), "fits": fits, "seconds": time.perf_counter() - started,
            "fit_seconds": sum(h["seconds"] for h in fits)}
    return Ensemble(nets, info)


def _summed_mse(pred, target, weight):
    return ((pred - target) ** 2).sum(-1) * weight


class RobustHamiltonian(Hamiltonian):
    """The robust H^ above over the control box's 2^m corners; u* the maximising corner;
    dissipation the largest |mu_i| + d_i over the corners."""

    def __init__(self, ensemble: Ensemble, problem: ReachProblem, disturbance: float = 1.0) -> None:
        super().__init__(problem.state_dim, problem.control_dim)
        if not disturbance >= 0:
            raise ValueError(f"disturbance must be >= 0, got {disturbance}")
        self.ensemble, self.problem, self.disturbance = ensemble, problem, float(disturbance)
        self.corners = problem.control_box.corners(dtype=torch.float64)

    def candidate_controls(self) -> torch.Tensor:
        return self.corners

    def corner_moments(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, d) [K, B, n] at the K corners: the flows' mean and the disturbance bound."""
        k, b = len(self.corners), x.shape[0]
        u = self.corners.to(x.device, x.dtype).repeat_interleave(b, 0)
        mu, sigma = self.ensemble.moments(x.repeat(k, 1), u)
        return mu.view(k, b, -1), self.disturbance * sigma.view(k, b, -1)

    def _evaluate(self, x, p):
        mu, d = self.corner_moments(x)
        scores = (p[None] * mu).sum(-1) - (p.abs()[None] * d).sum(-1)  # [K, B]
        h, idx = scores.max(0)
        return h, self.corners.to(x.device, x.dtype)[idx]

    def _dissipation(self, x):
        mu, d = self.corner_moments(x)
        return (mu.abs() + d).amax(0)

    def _frozen(self, states, shape, chunk_size):
        return _FrozenRobust(self, states, shape, chunk_size)


class _FrozenRobust(FrozenHamiltonian):
    """The ensemble run once at the solver's nodes: per corner, mu and d there."""

    def __init__(self, h: RobustHamiltonian, states, shape, chunk_size):
        parts = [h.corner_moments(states[i:i + chunk_size]) for i in range(0, states.shape[0], chunk_size)]
        mu, d = torch.cat([p[0] for p in parts], 1), torch.cat([p[1] for p in parts], 1)
        self.shape = tuple(shape)
        self.mu = [[mu[k, :, i].reshape(shape) for i in range(h.state_dim)] for k in range(len(mu))]
        self.d = [[d[k, :, i].reshape(shape) for i in range(h.state_dim)] for k in range(len(d))]
        self.alpha = [(mu[:, :, i].abs() + d[:, :, i]).amax(0).reshape(shape) for i in range(h.state_dim)]

    def hamiltonian(self, p):
        best = None
        for mu, d in zip(self.mu, self.d):
            score = sum(q * m - q.abs() * e for q, m, e in zip(p, mu, d))
            best = score if best is None else torch.maximum(best, score)
        return best

    def dissipation(self):
        return list(self.alpha)
