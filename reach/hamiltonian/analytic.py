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

from reach.hamiltonian.base import Hamiltonian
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

    def _dissipation(self, x):
        lo, hi = self.control_box.tensors(x.device, x.dtype)
        g = self.input_matrix(x)
        centre_flow = self.drift(x) + g @ ((lo + hi) / 2)
        return centre_flow.abs() + g.abs() @ ((hi - lo) / 2)
