"""Ham-CA: Hamiltonians of control-affine black boxes from a few queries.

For f(x, u) = f0(x) + G(x) u the projection <p, f> is linear in u, so its
maximum over a box is attained at a vertex. ``CornerHamiltonian`` queries all
2^m vertices (the paper's Ham-CA). ``AxisCornerHamiltonian`` is the paper's
scalable remark: from a nominal control, move one coordinate at a time to its
upper bound, read the sign of each coordinate's effect on <p, f>, and assemble
the maximising vertex from those signs, m + 2 queries instead of 2^m.

Both are exact for control-affine systems (up to the black box's own
discretisation) and under-approximate H otherwise, which makes the computed
tube conservative.
"""

from __future__ import annotations

import torch

from reach.blackbox import BlackBox, flow
from reach.hamiltonian.base import Hamiltonian
from reach.hamiltonian.sampled import ProjectedFlowMax, freeze_candidates
from reach.problem import ReachProblem

__all__ = ["AxisCornerHamiltonian", "CornerHamiltonian"]


class CornerHamiltonian(Hamiltonian):
    """Ham-CA: H = max over the 2^m control-box vertices of <p, f^(x, u)>.

    dissipation(x) is the largest |f^_i| over the vertices, which for a
    control-affine system equals max over the box of |f_i(x, u)|. Options as
    for ``ProjectedFlowMax``.
    """

    def __init__(self, blackbox: BlackBox, problem: ReachProblem, *,
                 chunk_size: int = 2 ** 17, compile: bool = False,
                 query_dtype: torch.dtype | None = torch.float64) -> None:
        super().__init__(problem.state_dim, problem.control_dim)
        self.corners = problem.control_box.corners(dtype=torch.float64)
        self.kernel = ProjectedFlowMax(blackbox, problem, chunk_size=chunk_size, compile=compile,
                                       query_dtype=query_dtype)

    def candidate_controls(self) -> torch.Tensor:
        return self.corners

    def _evaluate(self, x, p):
        corners = self.corners.to(x.device, x.dtype)
        h, idx, _ = self.kernel(x, p, corners)
        return h, corners[idx]

    def _dissipation(self, x):
        return self.kernel(x, torch.zeros_like(x), self.corners.to(x.device, x.dtype), abs_max=True)[2]

    def _frozen(self, states, shape, chunk_size):
        k = self.kernel
        return freeze_candidates(self, k.blackbox, k.problem, self.corners, states, shape, chunk_size, k.query_dtype)


class AxisCornerHamiltonian(Hamiltonian):
    """Ham-CA with m + 2 queries per state (the paper's scalable variant).

    nominal: "center" (default) moves each coordinate from the box centre, as
    the paper's code does; "random" draws the nominal control uniformly per
    state from ``seed``, as the paper's text does (then H is random too).
    A coordinate whose move does not lower <p, f> takes its upper bound.
    Queries run in ``query_dtype`` (float64 by default), as for ``ProjectedFlowMax``.
    """

    def __init__(self, blackbox: BlackBox, problem: ReachProblem, *,
                 nominal: str = "center", seed: int = 0,
                 query_dtype: torch.dtype | None = torch.float64) -> None:
        if nominal not in ("center", "random"):
            raise ValueError(f"nominal must be 'center' or 'random', got {nominal!r}")
        super().__init__(problem.state_dim, problem.control_dim)
        self.blackbox, self.problem, self.nominal = blackbox, problem, nominal
        self.query_dtype = query_dtype
        self._generator = torch.Generator().manual_seed(seed)

    def _probe(self, x):
        """Flows at the nominal control and at each one-coordinate move: [B, m+1, n]."""
        b, m = x.shape[0], self.control_dim
        lo, hi = self.problem.control_box.tensors(x.device, x.dtype)
        if self.nominal == "center":
            u0 = ((lo + hi) / 2).expand(b, m)
        else:
            r = torch.rand(b, m, generator=self._generator, dtype=torch.float64).to(x.device, x.dtype)
            u0 = lo + (hi - lo) * r
        moved = u0[:, None, :].repeat(1, m, 1)
        moved[:, torch.arange(m), torch.arange(m)] = hi
        u = torch.cat([u0[:, None, :], moved], dim=1)  # [B, m+1, m]
        f = flow(self.blackbox, self.problem, x.repeat_interleave(m + 1, 0), u.reshape(-1, m))
        return u0, f.reshape(b, m + 1, -1)

    def _evaluate(self, x, p):
        dtype = x.dtype
        x, p = self._cast(x), self._cast(p)
        lo, hi = self.problem.control_box.tensors(x.device, x.dtype)
        _, f = self._probe(x)
        gain = ((f[:, 1:] - f[:, :1]) * p[:, None, :]).sum(-1)  # [B, m]
        u_star = torch.where(gain >= 0, hi, lo)
        h = (flow(self.blackbox, self.problem, x, u_star) * p).sum(-1)
        return h.to(dtype), u_star.to(dtype)

    def _dissipation(self, x):
        # With the control-affine columns G_j = (f_j - f_0) / (hi_j - u0_j), the
        # largest |f_i| over the box is |f_i(centre)| + sum_j |G_ij| r_j.
        dtype = x.dtype
        x = self._cast(x)
        lo, hi = self.problem.control_box.tensors(x.device, x.dtype)
        u0, f = self._probe(x)
        g = (f[:, 1:] - f[:, :1]) / (hi - u0)[:, :, None]  # [B, m, n]
        centre = f[:, 0] + ((((lo + hi) / 2) - u0)[:, :, None] * g).sum(1)
        return (centre.abs() + ((hi - lo) / 2)[None, :, None].mul(g.abs()).sum(1)).to(dtype)

    def _cast(self, t):
        return t if self.query_dtype is None else t.to(self.query_dtype)
