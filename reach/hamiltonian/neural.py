"""Ham-NN: a network H_nu learns the Hamiltonian for unit costates,

    H^(x, p) = |p| * H_nu(x, p / |p|)       (H is positively 1-homogeneous in p),

from Algorithm 1's labels (``reach.dataset``), and a network u_psi learns the
maximising control. Two forms of H_nu:

- "support" (default): ``reach.nets.SupportNet``, H_nu(x, p) = max_k <p, g_k(x)>
  with K velocity vectors learned as functions of x alone. Every Hamiltonian
  is the support function of the convex hull of its velocity set, so this form
  is convex and homogeneous in p by construction and the network only has to
  learn smooth functions of the state; on a grid the vectors are computed once
  per node and a solve costs what Ham-CA's does.
- "mlp": the paper's MLP on [x, p^] -> 1.

u_psi is an MLP on [x, p^] predicting controls normalised to [-10, 10] per
coordinate (METHOD.md 2.5), un-normalised and clipped to the box at use.
Networks see states scaled from the problem's box, periodic coordinates as cos/sin.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from reach.hamiltonian.base import FrozenHamiltonian, Hamiltonian
from reach.hamiltonian.sampled import FrozenCandidates
from reach.nets import MLP, SupportNet, load_net, save_net
from reach.problem import Box, ReachProblem
from reach.training import FitSettings, fit, validation_split

if TYPE_CHECKING:
    from reach.dataset import Dataset

__all__ = ["ARCHITECTURES", "NeuralHamiltonian", "calibrate_margin", "margin_weights", "normalise_controls",
           "train_control", "train_hamiltonian", "unnormalise_controls"]

TINY = 1e-12  # |p| below this is p = 0, where H = 0 (the bicycle's l has p = 0 at the origin)
DISSIPATION = ("network", "dataset")
ARCHITECTURES = ("support", "mlp")


def normalise_controls(u: torch.Tensor, box: Box) -> torch.Tensor:
    """[B, m] controls in the box -> [-10, 10] per coordinate."""
    lo, hi = box.tensors(u.device, u.dtype)
    return 20 * (u - (lo + hi) / 2) / (hi - lo)


def unnormalise_controls(z: torch.Tensor, box: Box) -> torch.Tensor:
    """The inverse of ``normalise_controls``."""
    lo, hi = box.tensors(z.device, z.dtype)
    return z * (hi - lo) / 20 + (lo + hi) / 2


class NeuralHamiltonian(Hamiltonian):
    """Ham-NN as a ``Hamiltonian``: H from H_nu, u* from u_psi.

    h_net:       a SupportNet of the state (n), or an MLP [x, p^] (2n) -> 1.
    u_net:       MLP [x, p^] (2n) -> m normalised controls, or None (then
                 ``optimal_control`` raises); with ``control_set`` [K, m] (a finite
                 set, the quadruped's six commands) a classifier [x, p^] -> K
                 logits whose argmax picks the control.
    margin:      a conservative shift (the controller's Hamiltonian lowered, so
                 the tube can only grow), to keep the learned tube on the safe
                 side of the fit's error: a number c >= 0 gives H^ - c |p|, a
                 sequence of n numbers c_i >= 0 gives H^ - sum_i c_i |p_i| (one
                 bound per coordinate, as ``calibrate_margin`` fits them).
    dissipation: "network": alpha_i(x) = max(|H_nu(x, e_i)|, |H_nu(x, -e_i)|),
                 which for the true H is exactly max over U of |f_i| (METHOD.md 4);
                 "dataset": the constant ``flow_bound`` [n], the largest |f^_i|
                 any query of the dataset saw (a bound for the whole box as sampled).
    """

    def __init__(self, h_net: SupportNet | MLP, control_box: Box, u_net: MLP | None = None, *,
                 dissipation: str = "network", flow_bound: Sequence[float] | None = None,
                 margin: float | Sequence[float] = 0.0, control_set: Sequence[Sequence[float]] | None = None) -> None:
        self.support = isinstance(h_net, SupportNet)
        n2 = 2 * h_net.n if self.support else h_net.config["in_dim"]
        if not self.support and (n2 % 2 or h_net.config["out_dim"] != 1):
            raise ValueError(f"h_net must map [x, p] (2n inputs) to 1 output, got {n2} -> {h_net.config['out_dim']}")
        super().__init__(n2 // 2, control_box.dim)
        self.margin = _check_margin(margin, self.state_dim)
        self.control_set = None if control_set is None else [[float(v) for v in u] for u in control_set]
        outputs = control_box.dim if control_set is None else len(self.control_set)
        if control_set is not None and any(len(u) != control_box.dim for u in self.control_set):
            raise ValueError(f"control_set must hold controls of {control_box.dim} numbers")
        if u_net is not None and (u_net.config["in_dim"] != n2 or u_net.config["out_dim"] != outputs):
            raise ValueError(f"u_net must map {n2} inputs to {outputs} outputs")
        if dissipation not in DISSIPATION:
            raise ValueError(f"dissipation must be one of {DISSIPATION}, got {dissipation!r}")
        if dissipation == "dataset" and (flow_bound is None or len(flow_bound) != self.state_dim):
            raise ValueError(f"dissipation='dataset' needs flow_bound, {self.state_dim} numbers")
        self.h_net, self.u_net, self.control_box = h_net.eval(), None if u_net is None else u_net.eval(), control_box
        self.dissipation_mode = dissipation
        self.flow_bound = None if flow_bound is None else [float(b) for b in flow_bound]
        for net in (self.h_net, self.u_net):
            if net is not None:
                net.requires_grad_(False)  # frozen: gradients still flow to the inputs (DeepReach's p)

    # -- the estimator ------------------------------------------------------------------

    def __call__(self, x, p):
        x, p = self._check(x, p)
        return self._h(x, p)

    def optimal_control(self, x, p):
        x, p = self._check(x, p)
        return self._u(x, p)

    def _evaluate(self, x, p):
        return self._h(x, p), self._u(x, p)

    def with_control(self, u_net: MLP, control_set: Sequence[Sequence[float]] | None = None) -> NeuralHamiltonian:
        """The same H^ (networks, margin, dissipation) with u_psi ``u_net``."""
        return NeuralHamiltonian(self.h_net, self.control_box, u_net, dissipation=self.dissipation_mode,
                                 flow_bound=self.flow_bound, margin=self.margin, control_set=control_set)

    def _h(self, x, p):
        h = self._h_net(x, p)
        if isinstance(self.margin, list):
            return h - p.abs() @ torch.tensor(self.margin, dtype=p.dtype, device=p.device)
        return h - self.margin * torch.linalg.vector_norm(p, dim=1) if self.margin else h

    def _h_net(self, x, p):
        if self.support:  # homogeneous by construction: H(x, 0) = 0 exactly
            return self.h_net(x.to(*self._on), p.to(*self._on)).to(x.device, x.dtype)
        norm = torch.linalg.vector_norm(p, dim=1)
        unit = p / torch.clamp(norm, min=TINY)[:, None]
        h = self.h_net(torch.cat([x, unit], dim=1).to(*self._on)).squeeze(1).to(x.device, x.dtype)
        return torch.where(norm > TINY, norm * h, torch.zeros_like(h))

    def _u(self, x, p):
        if self.u_net is None:
            raise RuntimeError("this Ham-NN estimator has no u_psi network (train one with train_control)")
        norm = torch.linalg.vector_norm(p, dim=1)
        unit = p / torch.clamp(norm, min=TINY)[:, None]
        z = self.u_net(torch.cat([x, unit], dim=1).to(*self._on)).to(x.device, x.dtype)
        if self.control_set is not None:
            return torch.tensor(self.control_set, dtype=x.dtype, device=x.device)[z.argmax(1)]
        u = unnormalise_controls(z, self.control_box)
        lo, hi = self.control_box.tensors(x.device, x.dtype)
        return torch.minimum(torch.maximum(u, lo), hi)

    def _dissipation(self, x):  # |d(c |p|)/dp_i| <= c, |d(sum c_j |p_j|)/dp_i| <= c_i
        margin = torch.tensor(self.margin, dtype=x.dtype, device=x.device)
        return self._net_dissipation(x) + margin

    def _net_dissipation(self, x):
        if self.dissipation_mode == "dataset":
            return torch.tensor(self.flow_bound, dtype=x.dtype, device=x.device).expand(x.shape[0], -1)
        if self.support:  # max_k |g_k,i|, the same as max(|H(e_i)|, |H(-e_i)|)
            return self.h_net.vertices(x.to(*self._on)).abs().amax(1).to(x.device, x.dtype)
        n = self.state_dim
        out = []
        for i in range(n):
            e = torch.zeros(x.shape[0], n, dtype=x.dtype, device=x.device)
            e[:, i] = 1.0
            up, down = self._h_net(x, e), self._h_net(x, -e)
            out.append(torch.maximum(up.abs(), down.abs()))
        return torch.stack(out, 1)

    @property
    def _on(self) -> tuple:
        """(device, dtype) of the networks: inputs go there, results come back to the caller's
        device (networks trained on a GPU serve a filter on the CPU, and the other way round)."""
        weight = next(self.h_net.parameters())
        return weight.device, weight.dtype

    def _frozen(self, states, shape, chunk_size):
        if not self.support:
            return _FrozenNeural(self, states, shape, chunk_size)
        with torch.no_grad():  # the velocity vectors at every node, once: [K, n, N]
            g = torch.cat([self.h_net.vertices(states[i:i + chunk_size].to(*self._on))
                           for i in range(0, len(states), chunk_size)]).to(states.device, states.dtype)
        frozen = FrozenCandidates(g.permute(1, 2, 0).contiguous(), shape)
        if self.dissipation_mode == "dataset":
            frozen.alpha = list(self.flow_bound)
        return _Shifted(frozen, self.margin) if self.margin else frozen

    # -- files ----------------------------------------------------------------------------

    def save(self, directory) -> list[str]:
        """h_net.safetensors (and u_net.safetensors) in ``directory``; returns the file names."""
        directory = Path(directory)
        meta = {"control_low": list(self.control_box.low), "control_high": list(self.control_box.high),
                "dissipation": self.dissipation_mode, "flow_bound": self.flow_bound, "margin": self.margin,
                "control_set": self.control_set}
        save_net(self.h_net, directory / "h_net.safetensors", **meta)
        names = ["h_net.safetensors"]
        if self.u_net is not None:
            save_net(self.u_net, directory / "u_net.safetensors")
            names.append("u_net.safetensors")
        return names

    @classmethod
    def load(cls, directory, device=None) -> NeuralHamiltonian:
        directory = Path(directory)
        h_net, meta = load_net(directory / "h_net.safetensors", device)
        u_path = directory / "u_net.safetensors"
        u_net = load_net(u_path, device)[0] if u_path.exists() else None
        box = Box(tuple(meta["control_low"]), tuple(meta["control_high"]))
        return cls(h_net, box, u_net, dissipation=meta["dissipation"], flow_bound=meta["flow_bound"],
                   margin=meta.get("margin", 0.0), control_set=meta.get("control_set"))


def _check_margin(margin, n: int) -> float | list[float]:
    if isinstance(margin, (int, float)):
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {margin}")
        return float(margin)
    values = [float(c) for c in margin]
    if len(values) != n or not all(math.isfinite(c) and c >= 0 for c in values):
        raise ValueError(f"a margin per coordinate must be {n} finite numbers >= 0, got {values}")
    return values


class _Shifted(FrozenHamiltonian):
    """A frozen H lowered by c |p| or by sum_i c_i |p_i| (pure tensor code: it
    compiles with the stencil)."""

    def __init__(self, inner: FrozenHamiltonian, margin: float | list[float]):
        self.inner, self.margin = inner, margin

    def hamiltonian(self, p):
        if isinstance(self.margin, list):
            return self.inner.hamiltonian(p) - sum(c * q.abs() for c, q in zip(self.margin, p))
        return self.inner.hamiltonian(p) - self.margin * torch.sqrt(sum(q * q for q in p))

    def dissipation(self):
        per_axis = self.margin if isinstance(self.margin, list) else [self.margin] * len(self.inner.dissipation())
        return [a + c for a, c in zip(self.inner.dissipation(), per_axis)]


class _FrozenNeural(FrozenHamiltonian):
    """H_nu at the grid's nodes, evaluated in chunks outside torch.compile (the
    solver's compiled stencil breaks its graph here: a network over millions of
    nodes runs best as plain matrix products, chunk by chunk, in cache)."""

    def __init__(self, h: NeuralHamiltonian, states, shape, chunk_size):
        self.h, self.states, self.shape, self.chunk_size = h, states, shape, chunk_size
        with torch.no_grad():
            alpha = torch.cat([h._dissipation(states[i:i + chunk_size]) for i in range(0, len(states), chunk_size)])
        self.alpha = [a.reshape(shape) for a in alpha.unbind(1)]

    @torch.compiler.disable
    def hamiltonian(self, p):
        flat = torch.stack([q.reshape(-1) for q in p], dim=1)
        with torch.no_grad():
            out = [self.h._h(self.states[i:i + self.chunk_size], flat[i:i + self.chunk_size])
                   for i in range(0, flat.shape[0], self.chunk_size)]
        return torch.cat(out).reshape(self.shape)

    def dissipation(self):
        return self.alpha


def _inputs(data: Dataset) -> torch.Tensor:
    return torch.cat([data.x, data.p], dim=1).float()


def _net(problem: ReachProblem, out_dim: int, hidden: Sequence[int], seed: int) -> MLP:
    n = problem.state_dim
    low = list(problem.state_box.low) + [-1.0] * n
    high = list(problem.state_box.high) + [1.0] * n
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return MLP(2 * n, out_dim, hidden, low=low, high=high, periodic=problem.periodic_dims)


class _OnJoinedInputs(torch.nn.Module):
    """A SupportNet fed [x, p] as one tensor, for the generic fitting loop."""

    def __init__(self, net: SupportNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, z):
        return self.net(z[:, :self.net.n], z[:, self.net.n:])[:, None]


def train_hamiltonian(data: Dataset, problem: ReachProblem, hidden: Sequence[int] = (128, 128, 128),
                      settings: FitSettings | None = None, *, architecture: str = "support", vertices: int = 8,
                      loss: str = "mse", checkpoint=None, progress: bool = True) -> tuple[SupportNet | MLP, dict]:
    """Fit H_nu to the labels: returns (h_net, history).

    architecture: "support" (K = ``vertices`` learned velocity vectors) or
    "mlp" (the paper's). The residual of each sample is taken in unnormalised
    units, |p| (H_nu - H_bar) (|p| = 1 for drawn costates; a value gradient's
    norm after augmentation), so the fit weighs samples by how much they move
    the value. loss: "mse" or "l1".
    """
    if loss not in ("mse", "l1"):
        raise ValueError(f"loss must be 'mse' or 'l1', got {loss!r}")
    if architecture not in ARCHITECTURES:
        raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")
    settings = settings or FitSettings()
    if architecture == "mlp":
        net = model = _net(problem, 1, hidden, settings.seed)
    else:
        scale = torch.clamp(data.flow_abs_max.amax(0), min=1e-6).tolist()
        with torch.random.fork_rng():
            torch.manual_seed(settings.seed)
            net = SupportNet(problem.state_dim, vertices, hidden, low=problem.state_box.low,
                             high=problem.state_box.high, periodic=problem.periodic_dims, scale=scale)
        model = _OnJoinedInputs(net)

    def per_sample(pred, target, weight):
        r = (pred.squeeze(1) - target) * weight
        return r * r if loss == "mse" else r.abs()

    history = fit(model, _inputs(data), data.h.float(), per_sample, settings, data.p_norm.float(),
                  checkpoint=checkpoint, progress=progress, desc="H_nu")
    return net, history


def train_control(data: Dataset, problem: ReachProblem, hidden: Sequence[int] = (64, 64),
                  settings: FitSettings | None = None, *, control_set=None, checkpoint=None,
                  progress: bool = True) -> tuple[MLP, dict]:
    """Fit u_psi to the maximising controls (normalised to [-10, 10], MAE as in the
    paper), or with ``control_set`` [K, m] a classifier of which of the K controls
    maximises (cross-entropy; every label must be one of them)."""
    settings = settings or FitSettings()
    if control_set is None:
        net = _net(problem, problem.control_dim, hidden, settings.seed + 1)
        target = normalise_controls(data.u, problem.control_box).float()

        def per_sample(pred, target, weight):
            return (pred - target).abs().sum(1) * weight
    else:
        options = torch.as_tensor(control_set, dtype=torch.float64)
        match = (data.u.double()[:, None, :] - options[None]).abs().amax(2) < 1e-9  # [N, K]
        if not bool(match.any(1).all()):
            raise ValueError("every label of the dataset must be one of control_set's controls")
        net = _net(problem, len(options), hidden, settings.seed + 1)
        target = match.float().argmax(1)[:, None].float()

        def per_sample(pred, target, weight):
            return torch.nn.functional.cross_entropy(pred, target[:, 0].long(), reduction="none") * weight

    history = fit(net, _inputs(data), target, per_sample, settings, None, checkpoint=checkpoint, progress=progress,
                  desc="u_psi")
    return net, history


def margin_weights(residuals: torch.Tensor, p_abs: torch.Tensor, quantile: float = 0.999,
                   iterations: int = 2000) -> list[float]:
    """The c >= 0 (one per coordinate) of the bound  residual <= sum_i c_i |p_i|
    that holds for a ``quantile`` share of the samples: a quantile regression
    (pinball loss, full-batch Adam, deterministic) of residuals [N] on |p| [N, n].

    An overestimate of a support-type H is <p, e> for the error e of the
    velocity vector it picked, at most sum_i |e_i| |p_i|; weights per coordinate
    follow coordinates whose flow is learned well (a control rate, say) with a
    smaller shift than a uniform c |p| would."""
    if not 0 < quantile < 1:
        raise ValueError(f"quantile must be in (0, 1), got {quantile}")
    if residuals.ndim != 1 or p_abs.ndim != 2 or p_abs.shape[0] != residuals.shape[0]:
        raise ValueError(f"residuals [N] and p_abs [N, n] must share N, got {tuple(residuals.shape)} and "
                         f"{tuple(p_abs.shape)}")
    r, a = residuals.detach().double(), p_abs.detach().double()
    if not (bool(torch.isfinite(r).all()) and bool(torch.isfinite(a).all())):
        raise ValueError("residuals and p_abs must be finite")
    scale = max(float(r.abs().max()), 1e-12)  # the weights' natural size, for a well-scaled search
    raw = torch.zeros(a.shape[1], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([raw], lr=0.05)
    with torch.enable_grad():
        for _ in range(iterations):
            excess = r - a @ (torch.nn.functional.softplus(raw) * scale)
            loss = torch.maximum(quantile * excess, (quantile - 1) * excess).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return (torch.nn.functional.softplus(raw.detach()) * scale).tolist()


def calibrate_margin(estimator: NeuralHamiltonian, data: Dataset, fit_settings: FitSettings,
                     quantile: float = 0.999, scale: float = 1.0) -> list[float]:
    """``scale`` x the per-coordinate margin covering a ``quantile`` share of the
    overestimates H_nu(x, p) - H_bar on the samples ``fit`` held out (unit costates;
    an unshifted ``estimator`` trained with ``fit_settings`` on ``data``)."""
    held_out, _ = validation_split(len(data), fit_settings)
    x, p = data.x[held_out], data.p[held_out]
    with torch.no_grad():
        h = torch.cat([estimator._h_net(x[i:i + 65536], p[i:i + 65536]) for i in range(0, len(x), 65536)])
    return [scale * c for c in margin_weights(h.double() - data.h[held_out].double(), p.abs(), quantile)]
