"""NeuralValue: DeepReach's value function, V(x, t) = l(x) + tau * c * O(tau, x~).

tau = T - t is the time to go (the network's time input, not normalised), x~
the state scaled from the box to [-1, 1] with each periodic coordinate replaced
by the sine and cosine of its angle, O a SIREN and c the fixed value scale. At
tau = 0 the form gives V = l exactly (the boundary condition holds by
construction, METHOD.md 5.3), and V - l = tau * c * O, so the variational
inequality's obstacle term is read off the network directly.

l is not stored with the weights: a value function is always used with its
problem, which supplies it (``failure_margin=`` here, ``Certificate.bind``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from reach._checks import as_batch
from reach.nets import SIREN

__all__ = ["NeuralValue"]

FORMAT = "safe-gym/neural-value/1"
Margin = Callable[[torch.Tensor], torch.Tensor]


class NeuralValue:
    """The ``reach.value.ValueFunction`` of a trained DeepReach network.

    net:          a SIREN taking [tau, x~] (``input_dim(low, periodic_dims)`` inputs).
    low, high:    the state box; periodic_dims wrap with the box's width as period.
    horizon:      T; ``value(x, t)`` is V at paper time t in [0, T] (t = 0: T to go).
    value_scale:  c in V = l + tau * c * O.
    failure_margin: l(x), [B, n] -> [B] torch; needed by value() and grad().
    """

    def __init__(self, net: SIREN, low: Sequence[float], high: Sequence[float], horizon: float,
                 value_scale: float, periodic_dims: Sequence[int] = (), failure_margin: Margin | None = None,
                 info: dict | None = None) -> None:
        self.low = torch.tensor([float(v) for v in low], dtype=torch.float64)
        self.high = torch.tensor([float(v) for v in high], dtype=torch.float64)
        if self.low.shape != self.high.shape or not bool((self.high > self.low).all()):
            raise ValueError("low and high must have one entry per state and high > low")
        self.periodic_dims = tuple(int(d) for d in periodic_dims)
        expected = input_dim(len(self.low), self.periodic_dims)
        if net.config["in_dim"] != expected:
            raise ValueError(f"the network takes {net.config['in_dim']} inputs, the problem needs {expected}")
        if not (horizon > 0 and value_scale > 0):
            raise ValueError("horizon and value_scale must be positive")
        self.net, self.horizon, self.value_scale = net, float(horizon), float(value_scale)
        self.failure_margin = failure_margin
        self.info = dict(info or {})

    @property
    def state_dim(self) -> int:
        return len(self.low)

    # -- the parameterisation ------------------------------------------------------------

    def features(self, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """The network's inputs [B, d_in] for states x [B, n] (any float dtype) and tau [B]."""
        lo, hi = self.low.to(x.device, x.dtype), self.high.to(x.device, x.dtype)
        scaled = 2 * (x - lo) / (hi - lo) - 1
        cols = [tau[:, None]]
        for i in range(self.state_dim):
            if i in self.periodic_dims:
                angle = 2 * math.pi * (x[:, i] - lo[i]) / (hi[i] - lo[i])
                cols += [torch.sin(angle)[:, None], torch.cos(angle)[:, None]]
            else:
                cols.append(scaled[:, i:i + 1])
        return torch.cat(cols, dim=1)

    def raw(self, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """V(x, tau) = l(x) + tau c O, differentiable in x and tau and the weights: [B]."""
        margin = self._margin()
        dtype = next(self.net.parameters()).dtype
        out = self.net(self.features(x, tau).to(dtype)).to(x.dtype)
        return margin(x).to(x.dtype) + tau * self.value_scale * out

    # -- ValueFunction -------------------------------------------------------------------

    def value(self, x: torch.Tensor, t: float = 0.0, chunk: int = 65536) -> torch.Tensor:
        """x: [B, n] -> [B], V at paper time t (clamped into the box like a grid's value)."""
        x = self._prepare(x)
        tau = self._tau(t)
        with torch.no_grad():
            return torch.cat([self.raw(c, torch.full((len(c),), tau, dtype=c.dtype, device=c.device))
                              for c in x.split(chunk)]) if len(x) else x.new_zeros(0)

    def grad(self, x: torch.Tensor, t: float = 0.0, chunk: int = 65536) -> torch.Tensor:
        """x: [B, n] -> [B, n], dV/dx by automatic differentiation."""
        x = self._prepare(x)
        tau = self._tau(t)
        out = []
        for c in x.split(chunk):
            c = c.detach().requires_grad_(True)
            with torch.enable_grad():
                v = self.raw(c, torch.full((len(c),), tau, dtype=c.dtype, device=c.device))
                out.append(torch.autograd.grad(v.sum(), c)[0])
        return torch.cat(out) if out else x.new_zeros(0, self.state_dim)

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        x = as_batch("x", x, self.state_dim)
        lo, hi = self.low.to(x.device, x.dtype), self.high.to(x.device, x.dtype)
        inside = (x >= lo) & (x <= hi)
        inside[:, list(self.periodic_dims)] = True
        return inside.all(dim=1)

    # -- files ----------------------------------------------------------------------------

    def save(self, path) -> None:
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.net.state_dict().items()}
        meta = {"format": FORMAT, "config": self.net.config, "low": self.low.tolist(), "high": self.high.tolist(),
                "periodic_dims": list(self.periodic_dims), "horizon": self.horizon,
                "value_scale": self.value_scale, "info": self.info}
        save_file(tensors, str(path), metadata={"meta": json.dumps(meta, default=repr)})

    @classmethod
    def load(cls, path, failure_margin: Margin | None = None, device=None) -> NeuralValue:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        try:
            meta = json.loads(header.get("meta", "{}"))
        except json.JSONDecodeError:
            meta = {}
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ValueError(f"{path} is not a saved NeuralValue")
        c = meta["config"]
        net = SIREN(c["in_dim"], c["width"], c["hidden_layers"], c["omega"])
        net.load_state_dict(load_file(str(path)))
        net.requires_grad_(False)
        return cls(net.to(device), meta["low"], meta["high"], meta["horizon"], meta["value_scale"],
                   meta["periodic_dims"], failure_margin, meta.get("info"))

    # -- helpers --------------------------------------------------------------------------

    def _margin(self) -> Margin:
        if self.failure_margin is None:
            raise RuntimeError("this NeuralValue has no failure margin l(x): pass failure_margin= "
                               "(a certificate's bind(env) supplies it)")
        return self.failure_margin

    def _tau(self, t: float) -> float:
        t = float(t)
        if not 0.0 <= t <= self.horizon:
            raise ValueError(f"t must be in [0, {self.horizon}], got {t}")
        return self.horizon - t

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        """Checked, on the network's device, and clamped into the box (periodic dims wrapped)."""
        x = as_batch("x", x, self.state_dim)
        device = next(self.net.parameters()).device
        x = x.to(device)
        lo, hi = self.low.to(device, x.dtype), self.high.to(device, x.dtype)
        clamped = torch.minimum(torch.maximum(x, lo), hi)
        for d in self.periodic_dims:
            clamped[:, d] = x[:, d]  # sin/cos make the wrap exact
        return clamped


def input_dim(state_dim: int, periodic_dims: Sequence[int]) -> int:
    """1 (tau) + one input per state coordinate, two per periodic one."""
    return 1 + state_dim + len(tuple(periodic_dims))
