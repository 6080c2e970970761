"""DeepReach: train a NeuralValue on the HJB variational inequality (METHOD.md 5).

In time to go tau, the avoid value satisfies max(dV/dtau - H(x, grad V), V - l) = 0
(the paper's min{D_t V + H, l - V} = 0 with t = T - tau). Each iteration draws
``numpoints`` states uniformly in the box (or a share of them in a focus
sub-box, ``focus_low``/``focus_high``) and times tau under the curriculum
(tau = 0 during ``pretrain_iters``, then uniform in [0, T * min((k + 1) /
counter_end, 1)] at post-pretraining iteration k), and minimises the mean of
|max(dV/dtau - H(x, grad V), V - l)| (the paper's code sums over the batch;
under Adam the two differ only through its epsilon), plus an optional
``gradient_penalty`` on dV/dx. H is any estimator
(analytic, Ham-CA, Ham-NN); autograd carries the loss through H into the
costate p = grad V, and the estimator's own parameters stay frozen. Adam, the
learning rate decayed by ``lr_decay`` every iteration.

Seeded (the sampling generator and the network's initialisation) and
checkpointed every ``checkpoint_every`` iterations, atomically, with the
sampling generator's state, so an interrupted training resumes to the same
weights as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from tqdm.auto import tqdm

from reach._files import check_file_target
from reach.deepreach.bellman import BellmanObjective, Recorded, box_projection
from reach.deepreach.value import NeuralValue, input_dim
from reach.hamiltonian.base import Hamiltonian
from reach.hamiltonian.sampled import control_grid
from reach.nets import SIREN
from reach.problem import ReachProblem
from reach.training import load_checkpoint, save_checkpoint

__all__ = ["OBJECTIVES", "DeepReachSettings", "hjb_residual", "train_value"]

OBJECTIVES = ("hjb", "fvi", "dfvi")  # DeepReach's residual; the paper's value-iteration baselines


@dataclass(frozen=True)
class DeepReachSettings:
    """The network and the schedule. Defaults: the paper's car (SIREN 3x256,
    10k points, 1k pretraining iterations, 100k of curriculum, Adam 2e-5).

    iterations counts every iteration, pretraining included. value_scale: c in
    V = l + tau c O; None takes max |l| over 10k uniform states / 0.02 (the
    paper's car: 7 / 0.02 = 350), so O stays of order 0.02.

    focus_low, focus_high: a sub-box of the problem's box where a share
    ``focus_fraction`` of each iteration's states is drawn (the rest uniform in
    the whole box). Why: a box widened so that fast trajectories stay inside
    it (the bicycle's outflow) would otherwise spend most samples where the
    value is not needed. None (default): all states uniform.

    gradient_penalty: one weight lambda_i >= 0 per state coordinate; the loss
    gains mean(sum_i lambda_i (dV/dx_i)^2). Why: along a coordinate whose
    learned flows point both ways under the controls (the quadruped's gait
    latent and its fast velocities), a steep gradient makes H(x, grad V) >= 0,
    and V = l then satisfies the residual almost everywhere: a PINN cannot tell
    that spurious solution from the viscosity one. Penalising the gradient
    there removes it. None (default): no penalty.

    widen: one amount >= 0 per state coordinate (0 on periodic ones): the
    network is trained on the problem's box extended by it past both faces
    (``ReachProblem.widened``), and, unless a focus box is given, a share
    ``focus_fraction`` of each iteration's states is drawn in the problem's own
    box. Why: a state near an outflow face (the car's lateral speed, which a
    slide carries past +-2 m/s) has its value decided outside the box, where
    an unwidened network is never trained; the NeuralValue then answers, and
    clamps, on the widened box. None (default): the problem's box.

    objective: "hjb" (default): the HJB variational inequality's residual, DeepReach. "fvi" and
    "dfvi": the paper's value-iteration baselines (``reach.deepreach.bellman``): the network is
    fitted to the Bellman target of one black-box step of ``bellman_dt`` seconds under each node
    of a ``bellman_nodes``^m grid over the control box (the paper's car: 6 x 6, 2 ms), D-FVI
    discounted by ``gamma`` annealed from its first to its last value (the paper: 0.99 -> 0.999;
    its code keeps 0.9). They need the black box's flows (``train_value(flows=...)``;
    ``compute_certificate`` passes the env's). The same network, sampling and curriculum.
    """

    width: int = 256
    hidden_layers: int = 3
    omega: float = 30.0
    numpoints: int = 10_000
    pretrain_iters: int = 1000
    counter_end: int = 100_000
    iterations: int = 101_000
    lr: float = 2e-5
    lr_decay: float = 0.999995
    value_scale: float | None = None
    checkpoint_every: int = 1000
    seed: int = 0
    focus_low: tuple[float, ...] | None = None
    focus_high: tuple[float, ...] | None = None
    focus_fraction: float = 0.75
    gradient_penalty: tuple[float, ...] | None = None
    widen: tuple[float, ...] | None = None
    objective: str = "hjb"
    bellman_dt: float = 0.002
    bellman_nodes: int = 6
    gamma: tuple[float, float] = (0.99, 0.999)

    def __post_init__(self) -> None:
        if min(self.width, self.numpoints, self.counter_end, self.iterations, self.checkpoint_every) < 1:
            raise ValueError("width, numpoints, counter_end, iterations and checkpoint_every must be positive")
        if self.pretrain_iters < 0 or self.hidden_layers < 0:
            raise ValueError("pretrain_iters and hidden_layers must be >= 0")
        if not (self.lr > 0 and 0 < self.lr_decay <= 1):
            raise ValueError("lr must be positive and lr_decay in (0, 1]")
        if self.value_scale is not None and not self.value_scale > 0:
            raise ValueError("value_scale must be positive")
        if (self.focus_low is None) != (self.focus_high is None):
            raise ValueError("focus_low and focus_high go together")
        if not 0 < self.focus_fraction <= 1:
            raise ValueError("focus_fraction must be in (0, 1]")
        if self.gradient_penalty is not None:
            object.__setattr__(self, "gradient_penalty", tuple(float(v) for v in self.gradient_penalty))
            if not all(math.isfinite(v) and v >= 0 for v in self.gradient_penalty):
                raise ValueError("gradient_penalty weights must be finite and >= 0")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if not (self.bellman_dt > 0 and isinstance(self.bellman_nodes, int) and self.bellman_nodes >= 2):
            raise ValueError("bellman_dt must be a positive number of seconds and bellman_nodes an integer >= 2")
        try:
            object.__setattr__(self, "gamma", tuple(float(g) for g in self.gamma))
        except TypeError:
            raise ValueError(f"gamma is a (first, last) pair in (0, 1), got {self.gamma!r}") from None
        if len(self.gamma) != 2 or not all(0 < g < 1 for g in self.gamma):
            raise ValueError(f"gamma is a (first, last) pair in (0, 1), got {self.gamma!r}")
        if self.widen is not None:
            object.__setattr__(self, "widen", tuple(float(v) for v in self.widen))
            if not all(math.isfinite(v) and v >= 0 for v in self.widen):
                raise ValueError("widen amounts must be finite and >= 0")
        if self.focus_low is not None:
            object.__setattr__(self, "focus_low", tuple(float(v) for v in self.focus_low))
            object.__setattr__(self, "focus_high", tuple(float(v) for v in self.focus_high))


def hjb_residual(value: NeuralValue, hamiltonian: Hamiltonian, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """max(dV/dtau - H(x, grad_x V), V - l) at each (x, tau): [B], differentiable in the weights."""
    return _residual_and_gradient(value, hamiltonian, x, tau)[0]


def _residual_and_gradient(value, hamiltonian, x, tau) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.detach().requires_grad_(True)
    tau = tau.detach().requires_grad_(True)
    v = value.raw(x, tau)
    dv_dx, dv_dtau = torch.autograd.grad(v.sum(), (x, tau), create_graph=True)
    h = hamiltonian(x, dv_dx)
    obstacle = v - value.failure_margin(x).to(v.dtype)  # = tau c O
    return torch.maximum(dv_dtau - h, obstacle), dv_dx


def _loss(value, hamiltonian, x, tau, penalty) -> torch.Tensor:
    residual, dv_dx = _residual_and_gradient(value, hamiltonian, x, tau)
    loss = residual.abs().mean()
    if penalty is not None:
        loss = loss + (penalty * dv_dx ** 2).sum(dim=1).mean()
    return loss


def train_value(problem: ReachProblem, hamiltonian: Hamiltonian | None, settings: DeepReachSettings | None = None,
                *, checkpoint=None, device=None, progress: bool = True, callback=None,
                flows=None) -> NeuralValue:
    """Train DeepReach's value network for ``problem`` with the estimator ``hamiltonian``.

    checkpoint: a file path; training resumes from it (and raises ValueError if it
    belongs to other settings). device: where the network and the sampled states
    live (the estimator must accept tensors there). callback(iteration, loss), if
    given, is called after every iteration. flows(x [B, n], u [B, m]) -> [B, n]: the black
    box's flows, for ``settings.objective`` "fvi" or "dfvi" (then ``hamiltonian`` is not
    used), or ``reach.deepreach.bellman.Recorded`` transitions, whose states the network then
    trains on (an env whose states cannot be drawn). Returns the NeuralValue (float32).
    """
    s = settings or DeepReachSettings()
    device = torch.device(device or "cpu")
    if s.widen is not None:  # train on the widened box, focused on the problem's own
        if s.focus_low is None:
            s = replace(s, focus_low=problem.state_box.low, focus_high=problem.state_box.high)
        problem = problem.widened(s.widen)
    torch.manual_seed(s.seed)  # the network's initialisation
    net = SIREN(input_dim(problem.state_dim, problem.periodic_dims), s.width, s.hidden_layers, s.omega).to(device)
    scale = s.value_scale or _auto_scale(problem)
    value = NeuralValue(net, problem.state_box.low, problem.state_box.high, problem.horizon, scale,
                        problem.periodic_dims, failure_margin=problem.margin)
    opt = torch.optim.Adam(net.parameters(), lr=s.lr)
    gen = torch.Generator(device=device).manual_seed(s.seed)
    tag = json.dumps({"settings": _tagged(s), "value_scale": scale, "box": [problem.state_box.low,
                      problem.state_box.high], "horizon": problem.horizon}, sort_keys=True, default=repr)
    objective = _bellman(problem, s, flows, hamiltonian)
    state = {"iteration": 0, "losses": [], "seconds": 0.0}
    if checkpoint is not None:
        check_file_target(checkpoint, "checkpoint")  # before the training, not at its first save
    if checkpoint is not None and Path(checkpoint).exists():
        state, extra = load_checkpoint(checkpoint, tag, net, opt)
        gen.set_state(extra["generator"].to(gen.get_state().device))
    draw = _sampler(problem, s, gen, device)
    penalty = None
    if s.gradient_penalty is not None:
        if len(s.gradient_penalty) != problem.state_dim:
            raise ValueError(f"gradient_penalty has {len(s.gradient_penalty)} weights for {problem.state_dim} states")
        penalty = torch.tensor(s.gradient_penalty, device=device, dtype=torch.float32)
    bar = tqdm(total=s.iterations, initial=state["iteration"], disable=not progress, desc="DeepReach", unit="it")
    started, window = time.perf_counter() - state["seconds"], []
    while state["iteration"] < s.iterations:
        k = state["iteration"]
        for group in opt.param_groups:
            group["lr"] = s.lr * s.lr_decay ** k
        x = objective.draw(s.numpoints, gen, device) if getattr(objective, "draws", False) else draw()
        tau = _curriculum(s, k, problem.horizon, gen, device)
        if k < s.pretrain_iters:  # tau = 0: drive O(0, x) to 0 (V = l holds by construction)
            loss = net(value.features(x, tau)).abs().mean()
        elif objective is not None:
            done = (k - s.pretrain_iters) / max(s.iterations - s.pretrain_iters - 1, 1)
            loss = objective.loss(value, x, tau, done)
        else:
            loss = _loss(value, hamiltonian, x, tau, penalty)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        state["iteration"] = k + 1
        window.append(float(loss.detach()))
        if callback is not None:
            callback(k, window[-1])
        bar.update(1)
        if state["iteration"] % s.checkpoint_every == 0 or state["iteration"] == s.iterations:
            state["losses"].append([state["iteration"], sum(window) / len(window)])
            bar.set_postfix_str(f"loss {state['losses'][-1][1]:.3g}")
            window = []
            state["seconds"] = time.perf_counter() - started
            if checkpoint is not None:
                save_checkpoint(checkpoint, tag, net, opt, state, {"generator": gen.get_state()})
    bar.close()
    net.requires_grad_(False)
    value.info = {"settings": asdict(s), "value_scale": scale, "losses": state["losses"],
                  "seconds": time.perf_counter() - started}
    return value


def _bellman(problem: ReachProblem, s: DeepReachSettings, flows, hamiltonian):
    """FVI's or D-FVI's objective for these settings; None for the HJB residual."""
    if s.objective == "hjb":
        if hamiltonian is None:
            raise ValueError("objective='hjb' needs a Hamiltonian estimator (hamiltonian=None is for FVI and D-FVI)")
        return None
    if flows is None:
        raise ValueError(f"objective={s.objective!r} steps the black box: pass flows= (compute_certificate passes "
                         "the env's)")
    if s.gradient_penalty is not None:
        raise ValueError("gradient_penalty is a term of the HJB objective; FVI and D-FVI take none")
    controls = None if isinstance(flows, Recorded) else control_grid(problem, s.bellman_nodes)
    return BellmanObjective(flows, controls, s.bellman_dt, s.gamma if s.objective == "dfvi" else None,
                            box_projection(problem))


def _tagged(s: DeepReachSettings) -> dict:
    """The settings a checkpoint is tied to. The focus, penalty and widening options are left out when
    unused, so a checkpoint written before they existed still resumes."""
    tagged = asdict(s)
    if s.focus_low is None:
        for key in ("focus_low", "focus_high", "focus_fraction"):
            del tagged[key]
    if s.gradient_penalty is None:
        del tagged["gradient_penalty"]
    if s.widen is None:
        del tagged["widen"]
    if s.objective == "hjb":
        for key in ("objective", "bellman_dt", "bellman_nodes", "gamma"):
            del tagged[key]
    elif s.objective == "fvi":
        del tagged["gamma"]  # FVI does not discount: a gamma given does not change its training
    return tagged


def _sampler(problem: ReachProblem, s: DeepReachSettings, gen, device):
    """A function drawing one iteration's states: uniform, or part in the focus box."""
    lo, hi = problem.state_box.tensors(device, torch.float32)
    if s.focus_low is None:
        return lambda: lo + (hi - lo) * torch.rand(s.numpoints, problem.state_dim, generator=gen, device=device)
    flo, fhi = (torch.tensor(b, device=device, dtype=torch.float32) for b in (s.focus_low, s.focus_high))
    if flo.shape != lo.shape or fhi.shape != lo.shape or not bool(((flo >= lo) & (fhi <= hi) & (flo < fhi)).all()):
        raise ValueError(f"the focus box [{s.focus_low}, {s.focus_high}] must lie inside the problem's box "
                         f"[{problem.state_box.low}, {problem.state_box.high}] with low < high")
    n_focus = round(s.focus_fraction * s.numpoints)

    def draw() -> torch.Tensor:
        u = torch.rand(s.numpoints, problem.state_dim, generator=gen, device=device)
        return torch.cat([flo + (fhi - flo) * u[:n_focus], lo + (hi - lo) * u[n_focus:]])
    return draw


def _curriculum(s: DeepReachSettings, k: int, horizon: float, gen, device) -> torch.Tensor:
    if k < s.pretrain_iters:
        return torch.zeros(s.numpoints, device=device)
    reach = horizon * min((k - s.pretrain_iters + 1) / s.counter_end, 1.0)
    return reach * torch.rand(s.numpoints, generator=gen, device=device)


def _auto_scale(problem: ReachProblem) -> float:
    x = problem.state_box.sample(10_000, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    return float(problem.margin(x).abs().max()) / 0.02

