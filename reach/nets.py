"""Small networks for the learned parts (H_nu, u_psi), saved without pickle.

An ``MLP`` carries its own input encoding, so a saved network is all a user
needs to evaluate it: inputs listed as ``scaled`` are mapped from [low, high]
to [-1, 1], inputs listed as ``periodic`` enter as (cos, sin) pairs (a heading
is the same at -pi and pi), the rest pass unchanged.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence

import torch
from safetensors.torch import load_file, save_file
from torch import nn

__all__ = ["MLP", "SIREN", "SupportNet", "load_net", "save_net"]

ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh}


class MLP(nn.Module):
    """in_dim -> hidden ReLU layers -> out_dim, with the input encoding above.

    low, high: [in_dim] ranges of the inputs (used for the scaled ones);
    periodic: indices of angle inputs. x: [B, in_dim] -> [B, out_dim].
    """

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int] = (64, 64), *,
                 low: Sequence[float] | None = None, high: Sequence[float] | None = None,
                 periodic: Sequence[int] = (), activation: str = "relu") -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        if in_dim < 1 or out_dim < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"layer sizes must be positive, got in {in_dim}, hidden {list(hidden)}, out {out_dim}")
        low = [-1.0] * in_dim if low is None else [float(v) for v in low]
        high = [1.0] * in_dim if high is None else [float(v) for v in high]
        if len(low) != in_dim or len(high) != in_dim or any(not h > lo for lo, h in zip(low, high)):
            raise ValueError(f"low and high must be {in_dim} numbers with high > low")
        periodic = sorted({int(i) for i in periodic})
        if any(not 0 <= i < in_dim for i in periodic):
            raise ValueError(f"periodic indices {periodic} out of range for {in_dim} inputs")
        self.config = {"kind": "mlp", "in_dim": in_dim, "out_dim": out_dim, "hidden": [int(h) for h in hidden],
                       "low": low, "high": high, "periodic": periodic,
                       "activation": activation}
        plain = [i for i in range(in_dim) if i not in periodic]
        self.register_buffer("plain", torch.tensor(plain, dtype=torch.long), persistent=False)
        self.register_buffer("angles", torch.tensor(periodic, dtype=torch.long), persistent=False)
        lo, hi = torch.tensor(low)[plain], torch.tensor(high)[plain]
        self.register_buffer("center", (lo + hi) / 2, persistent=False)
        self.register_buffer("half_width", (hi - lo) / 2, persistent=False)
        sizes = [len(plain) + 2 * len(periodic), *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
        layers.append(nn.Linear(sizes[-1], out_dim))
        self.layers = nn.Sequential(*layers)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """[B, in_dim] -> [B, features]: scaled inputs, then cos and sin of the angles."""
        z = (x[:, self.plain] - self.center) / self.half_width
        if self.angles.numel():
            a = x[:, self.angles]
            z = torch.cat([z, torch.cos(a), torch.sin(a)], dim=1)
        return z

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(self.encode(x))


class SupportNet(nn.Module):
    """H(x, p) = max_k <p, g_k(x)>: the support function of K learned velocity
    vectors g_1(x), ..., g_K(x) (an MLP of x with K n outputs).

    Every Hamiltonian max_u <p, f(x, u)> is the support function of the convex
    hull of the velocity set {f(x, u) : u in U}, so this form is exactly convex
    and positively 1-homogeneous in p, and it is exact with K = 2^m for a
    control-affine system on a box of controls. ``scale`` [n] sets the units of
    the outputs (the largest flow seen per coordinate), so the MLP works at O(1).
    The kinks of H in p come from the max over vertices, so the vertices
    themselves are smooth in x: a smooth activation (SiLU) fits them far better
    than ReLU's pieces.
    Config of the MLP as for ``MLP`` (inputs: the state, n of them).
    """

    def __init__(self, state_dim: int, vertices: int = 8, hidden: Sequence[int] = (64, 64), *,
                 low: Sequence[float] | None = None, high: Sequence[float] | None = None,
                 periodic: Sequence[int] = (), scale: Sequence[float] | None = None,
                 activation: str = "silu") -> None:
        super().__init__()
        if vertices < 1:
            raise ValueError(f"vertices must be positive, got {vertices}")
        scale = [1.0] * state_dim if scale is None else [float(s) for s in scale]
        if len(scale) != state_dim or any(not s > 0 for s in scale):
            raise ValueError(f"scale must be {state_dim} positive numbers, got {scale}")
        self.vertices_net = MLP(state_dim, vertices * state_dim, hidden, low=low, high=high, periodic=periodic,
                                activation=activation)
        self.config = {"kind": "support", "state_dim": state_dim, "vertices": vertices,
                       "mlp": self.vertices_net.config, "scale": scale}
        self.register_buffer("scale", torch.tensor(scale), persistent=False)
        with torch.no_grad():  # start the vertices spread out, so that each wins somewhere
            last = self.vertices_net.layers[-1]
            last.bias.copy_(torch.randn(vertices * state_dim) * 0.5)
        self.n, self.k = state_dim, vertices

    def vertices(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, n] -> [B, K, n] the velocity vectors g_k(x)."""
        return self.vertices_net(x).reshape(-1, self.k, self.n) * self.scale

    def forward(self, x: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """x, p: [B, n] -> [B]."""
        return (self.vertices(x) * p[:, None, :]).sum(-1).amax(-1)


class SIREN(nn.Module):
    """Sine-activated MLP (DeepReach's value network, METHOD.md 5.1).

    in_dim -> width, sin(omega * .), then ``hidden_layers`` more width -> width
    with sin(omega * .), then a linear width -> 1. Initialisation: every weight
    U(+-sqrt(6 / fan_in) / omega), the first layer's then U(+-1 / fan_in);
    biases as torch's Linear. x: [B, in_dim] -> [B].
    """

    def __init__(self, in_dim: int, width: int = 256, hidden_layers: int = 3, omega: float = 30.0) -> None:
        super().__init__()
        if in_dim < 1 or width < 1 or hidden_layers < 0 or not omega > 0:
            raise ValueError("in_dim and width must be positive, hidden_layers >= 0, omega > 0")
        self.config = {"kind": "siren", "in_dim": in_dim, "width": width, "hidden_layers": hidden_layers,
                       "omega": float(omega)}
        self.omega = float(omega)
        sizes = [in_dim] + [width] * (hidden_layers + 1)
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.out = nn.Linear(width, 1)
        with torch.no_grad():
            for layer in [*self.hidden, self.out]:
                bound = math.sqrt(6 / layer.in_features) / self.omega
                layer.weight.uniform_(-bound, bound)
            first = self.hidden[0]
            first.weight.uniform_(-1 / first.in_features, 1 / first.in_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.hidden:
            x = torch.sin(self.omega * layer(x))
        return self.out(x).squeeze(-1)


def save_net(model: MLP | SupportNet, path, **metadata) -> None:
    """Weights as safetensors, the architecture (and any JSON-able metadata) in its header."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(tensors, str(path), metadata={"config": json.dumps(model.config),
                                            "metadata": json.dumps(metadata)})


def _build(config: dict) -> MLP | SupportNet | SIREN:
    if config.get("kind") == "siren":
        return SIREN(config["in_dim"], config["width"], config["hidden_layers"], config["omega"])
    if config.get("kind") == "support":
        mlp = config["mlp"]
        return SupportNet(config["state_dim"], config["vertices"], mlp["hidden"], low=mlp["low"], high=mlp["high"],
                          periodic=mlp["periodic"], scale=config["scale"], activation=mlp["activation"])
    return MLP(config["in_dim"], config["out_dim"], config["hidden"], low=config["low"], high=config["high"],
               periodic=config["periodic"], activation=config["activation"])


def load_net(path, device=None) -> tuple[MLP | SupportNet, dict]:
    """(model, metadata) from ``save_net``'s file; no pickle involved."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        header = f.metadata() or {}
    if "config" not in header:
        raise ValueError(f"{path} is not a saved network (no architecture in its header)")
    model = _build(json.loads(header["config"]))
    model.load_state_dict(load_file(str(path)))
    return model.to(device), json.loads(header.get("metadata", "{}"))
