"""White-box reference Hamiltonian of a control-affine system with box controls.

For f(x, u) = f0(x) + G(x) u and U = [lo, hi]^m, the maximum of the linear
function <p, f> over the box is attained coordinate by coordinate:

    H = <p, f0> + sum_j (c_j s_j + r_j |s_j|),   s = G^T p,
    u*_j = hi_j if s_j >= 0 else lo_j,

with c the box centre and r its half-width. Used as ground truth in tests and
benchmarks; the black-box estimators never see f0 or G.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from reach.hamiltonian.base import FrozenHamiltonian, Hamiltonian, compact_columns
from reach.problem import Box

__all__ = ["ControlAffineHamiltonian"]


class ControlAffineHamiltonian(Hamiltonian):
    """Exact H, u* and dissipation of x' = f0(x) + G(x) u, u in ``control_box``.

    drift:        f0, [B, n] -> [B, n].
    input_matrix: G, [B, n] -> [B, n, m].
    """

    def __init__(self, drift: Callable[[torch.Tensor], torch.Tensor],
                 input_matrix: Callable[[torch.Tensor], torch.Tensor],
                 control_box: Box, state_dim: int) -> None:
        super().__init__(state_dim, control_box.dim)
        self.drift = drift
        self.input_matrix = input_matrix
        self.control_box = control_box

    def _evaluate(self, x, p):
        lo, hi = self.control_box.tensors(x.device, x.dtype)
        s = torch.einsum("bn,bnm->bm", p, self.input_matrix(x))
        h = (p * self.drift(x)).sum(-1) + (s * (lo + hi) / 2).sum(-1) + (s.abs() * (hi - lo) / 2).sum(-1)
        return h, torch.where(s >= 0, hi, lo)

    def _frozen(self, states, shape, chunk_size):
        return _FrozenControlAffine(self, states, shape, chunk_size)

    def _dissipation(self, x):
        lo, hi = self.control_box.tensors(x.device, x.dtype)
        g = self.input_matrix(x)
        centre_flow = self.drift(x) + g @ ((lo + hi) / 2)
        return centre_flow.abs() + g.abs() @ ((hi - lo) / 2)


class _FrozenControlAffine(FrozenHamiltonian):
    """f0 and G evaluated once at the states, kept as [*shape] columns."""

    def __init__(self, h: ControlAffineHamiltonian, states, shape, chunk_size):
        f0, g, alpha = [], [], []
        for i in range(0, states.shape[0], chunk_size):
            x = states[i:i + chunk_size]
            f0.append(h.drift(x))
            g.append(h.input_matrix(x))
            alpha.append(h._dissipation(x))
        f0, g, alpha = torch.cat(f0), torch.cat(g), torch.cat(alpha)
        n, m = g.shape[1], g.shape[2]
        cols = compact_columns([f0[:, i].reshape(shape).contiguous() for i in range(n)]
                               + [g[:, i, j].reshape(shape).contiguous() for i in range(n) for j in range(m)])
        self.f0 = cols[:n]
        self.g = [cols[n + i * m: n + (i + 1) * m] for i in range(n)]
        self.alpha = compact_columns([alpha[:, i].reshape(shape).contiguous() for i in range(n)])
        lo, hi = h.control_box.low, h.control_box.high
        self.centre = [(a + b) / 2 for a, b in zip(lo, hi)]
        self.radius = [(b - a) / 2 for a, b in zip(lo, hi)]

    def hamiltonian(self, p):
        h = _dot(p, self.f0)
        for j, (c, r) in enumerate(zip(self.centre, self.radius)):
            s = _dot(p, [gi[j] for gi in self.g])
            if not isinstance(s, float):
                h = h + c * s + r * s.abs()
        return h

    def dissipation(self):
        return self.alpha


def _dot(p, cols):
    """sum_i p_i * cols_i, skipping the columns that are exactly zero."""
    terms = [pi * c for pi, c in zip(p, cols) if not (isinstance(c, float) and c == 0.0)]
    return sum(terms[1:], terms[0]) if terms else 0.0
