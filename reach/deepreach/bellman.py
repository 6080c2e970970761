"""The paper's value-iteration baselines for DeepReach's network: FVI and D-FVI.

Instead of the HJB variational inequality's residual, the network is fitted to a Bellman target
built from one short step of the black box under each control of a fixed set:

    y(x, tau) = min{ l(x), max_u V(x + h f(x, u), tau - h) },   h = min(dt, tau)

FVI's loss is mean |V(x, tau) - y|; D-FVI's, mean |V(x, tau) - ((1 - gamma) l(x) + gamma y)|.
The target is the live network (no gradient is stopped through it: a full residual gradient, as
the paper's code does). Where tau < dt the step is the time left, so at tau = 0 the target is
min(l(x), l(x)) = l(x), which the exact parameterisation already holds (the paper's code instead
puts 0 in place of max V while its curriculum window is shorter than dt).

gamma: D-FVI's discount, a number or (first, last) annealed linearly over the iterations after
pre-training; the paper anneals 0.99 -> 0.999 (its code keeps 0.9). The next states are put into
the training box before the network sees them (``box_projection``: periodic coordinates wrapped,
the others clamped), where a value function answers for a state outside its box.

Where states cannot be drawn (the quadruped: its x_c leaves the legs out), the target is built
from recorded transitions instead (``Recorded``): the training states are the visited ones, the
controls those each was branched under (the paper's six commands), f their recorded flows, and
the step the recording period.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from reach.deepreach.value import NeuralValue
from reach.problem import ReachProblem

__all__ = ["BellmanObjective", "Recorded", "bellman_target", "box_projection", "target_from_flows"]

Flows = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x [B, n], u [B, m]) -> f [B, n]


def box_projection(problem: ReachProblem) -> Callable[[torch.Tensor], torch.Tensor]:
    """Next states into the problem's box: periodic coordinates wrapped (``wrap_state``), the others
    clamped to it (as a value function clamps a state outside its box; the paper's quadruped
    targets clamp)."""
    lo, hi = torch.tensor(problem.state_box.low), torch.tensor(problem.state_box.high)
    free = torch.ones(len(lo), dtype=torch.bool)
    free[list(problem.periodic_dims)] = False

    def project(x: torch.Tensor) -> torch.Tensor:
        a, b = lo.to(x.device, x.dtype), hi.to(x.device, x.dtype)
        return torch.where(free.to(x.device), torch.minimum(torch.maximum(x, a), b), problem.wrap_state(x))
    return project


@dataclass(frozen=True)
class Recorded:
    """Transitions recorded where states cannot be drawn: x [N, n] visited states, flows
    [N, K, n] = (x'_k - x) / dt under each of the K controls every state was branched under,
    dt the recording period in seconds."""

    x: torch.Tensor
    flows: torch.Tensor
    dt: float

    def __post_init__(self) -> None:
        x, f = self.x, self.flows
        if x.ndim != 2 or f.ndim != 3 or f.shape[0] != x.shape[0] or f.shape[2] != x.shape[1] or not len(x):
            raise ValueError(f"recorded transitions are x [N, n] and flows [N, K, n], got {tuple(x.shape)} and "
                             f"{tuple(f.shape)}")
        if not (isinstance(self.dt, (int, float)) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        if not (torch.isfinite(x).all() and torch.isfinite(f).all()):
            raise ValueError("recorded transitions hold NaN or infinite states or flows")


def bellman_target(value: Callable, margin: Callable, flows: Flows, controls: torch.Tensor, x: torch.Tensor,
                   tau: torch.Tensor, dt: float, project: Callable | None = None) -> torch.Tensor:
    """y = min(l(x), max_k V(x + h f(x, u_k), tau - h)), h = min(dt, tau): [B].

    value(x [N, n], tau [N]) -> [N] (differentiable; the target keeps its gradient);
    margin(x) -> l [B]; flows(x, u) -> [B, n] for paired rows; controls [K, m]; project: where
    the next states go before V sees them (``box_projection``), None for as they are.
    """
    b, k = len(x), len(controls)
    xs = x.detach().repeat_interleave(k, 0)
    us = controls.to(x.device, x.dtype).repeat(b, 1)
    f = flows(xs, us).to(x.dtype).reshape(b, k, -1)
    return target_from_flows(value, margin, x, f, tau, dt, project)


def target_from_flows(value: Callable, margin: Callable, x: torch.Tensor, f: torch.Tensor, tau: torch.Tensor,
                      dt: float, project: Callable | None = None) -> torch.Tensor:
    """``bellman_target`` from the flows f [B, K, n] of each state under the K controls."""
    b, k = f.shape[:2]
    h = torch.clamp(tau, max=dt)
    hs = h.detach().repeat_interleave(k, 0)
    nxt = x.detach().repeat_interleave(k, 0) + hs[:, None] * f.reshape(b * k, -1).to(x.dtype)
    after = value(nxt if project is None else project(nxt), (tau.detach() - h.detach()).repeat_interleave(k, 0))
    best = after.reshape(b, k).amax(dim=1)
    return torch.minimum(margin(x).to(best.dtype), best)


@dataclass
class BellmanObjective:
    """FVI (gamma None) or D-FVI's loss for ``reach.deepreach.train_value(objective=...)``.
    ``flows`` is the black box's (x, u) -> f, under each of ``controls``, or ``Recorded``
    transitions (then the training draws its states from them: ``draw``, and ``controls`` is
    unused)."""

    flows: Flows | Recorded
    controls: torch.Tensor
    dt: float = 0.002
    gamma: float | tuple[float, float] | None = None
    project: Callable | None = None

    @property
    def draws(self) -> bool:
        """Whether the training states are the recorded ones (``draw``), not drawn in the box."""
        return isinstance(self.flows, Recorded)

    def draw(self, n: int, generator: torch.Generator, device) -> torch.Tensor:
        """n recorded states, drawn with replacement; ``loss`` takes their flows."""
        rows = torch.randint(len(self.flows.x), (n,), generator=generator, device=generator.device).cpu()
        self._drawn = self.flows.flows[rows].to(device, torch.float32)
        return self.flows.x[rows].to(device, torch.float32)

    def __post_init__(self) -> None:
        if isinstance(self.flows, Recorded):  # the recording's step and controls
            self.dt, self.controls = self.flows.dt, None
        if not self.dt > 0:
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        if not self.draws:
            self.controls = torch.as_tensor(self.controls, dtype=torch.float64)
            if self.controls.ndim != 2 or not len(self.controls):
                raise ValueError(f"controls must be [K, m] with K >= 1, got shape {tuple(self.controls.shape)}")
        if self.gamma is not None:
            ends = self.gamma if isinstance(self.gamma, tuple) else (self.gamma, self.gamma)
            if len(ends) != 2 or not all(0 < g < 1 for g in ends):
                raise ValueError(f"gamma must be in (0, 1), or a (first, last) pair of such, got {self.gamma!r}")

    def discount(self, progress: float) -> float | None:
        """gamma at ``progress`` in [0, 1] of the training after pre-training (None for FVI)."""
        if self.gamma is None or not isinstance(self.gamma, tuple):
            return self.gamma
        first, last = self.gamma
        return first + (last - first) * min(max(progress, 0.0), 1.0)

    def loss(self, value: NeuralValue, x: torch.Tensor, tau: torch.Tensor, progress: float) -> torch.Tensor:
        margin = value.failure_margin
        if self.draws:  # x are the states ``draw`` gave last
            y = target_from_flows(value.raw, margin, x, self._drawn, tau, self.dt, self.project)
        else:
            y = bellman_target(value.raw, margin, self.flows, self.controls, x, tau, self.dt, self.project)
        gamma = self.discount(progress)
        if gamma is not None:
            y = (1 - gamma) * margin(x).to(y.dtype) + gamma * y
        return (value.raw(x, tau) - y).abs().mean()
