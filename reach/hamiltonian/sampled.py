"""Brute force over sampled controls: H(x, p) ~ max_k <p, f^(x, u_k)>.

``ProjectedFlowMax`` is the fused kernel under the sampled and corner
estimators and under dataset labelling (Algorithm 1): for each state, query the
black box at every candidate control and keep the largest projection of the
flow on p. Queries are laid out column-major ([N, n] with unit stride along N),
so a compiled simulator reads and writes contiguous columns and vectorises.
"""

from __future__ import annotations

import numbers
import warnings

import torch

from reach._checks import as_batch, check_finite, check_same_batch
from reach.blackbox import BlackBox, flow_columns
from reach.hamiltonian.base import FrozenHamiltonian, Hamiltonian, compact_columns
from reach.problem import ReachProblem

__all__ = ["GridHamiltonian", "ProjectedFlowMax", "SampledHamiltonian", "candidate_flows", "control_grid"]

FROZEN_BYTES = 4 * 2 ** 30  # flows cached per state above this fall back to chunked evaluation


class ProjectedFlowMax:
    """max_k <p, f^(x, u_k)> over candidate controls, chunked to stay in cache.

    Every (state, control) pair is one real black-box query; nothing about the
    system's structure is used. Queries run in ``query_dtype`` (float64 by
    default: a flow is a difference quotient over a millisecond step, and float32
    states lose three to four digits to it); results come back in x's dtype.
    ``compile=True`` runs each chunk through
    ``torch.compile`` (one static shape; the last chunk is padded) and falls
    back to eager, with a warning, where compilation is unavailable.
    """

    def __init__(self, blackbox: BlackBox, problem: ReachProblem, *,
                 chunk_size: int = 2 ** 17, compile: bool = False,
                 query_dtype: torch.dtype | None = torch.float64) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        self.blackbox = blackbox
        self.problem = problem
        self.chunk_size = int(chunk_size)
        self.query_dtype = query_dtype
        self._kernel = torch.compile(self._chunk, dynamic=False) if compile else self._chunk
        self.compiled = compile

    def __call__(self, x: torch.Tensor, p: torch.Tensor, controls: torch.Tensor, *,
                 abs_max: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """x, p: [B, n]; controls: [K, m] shared by all states, or [B, K, m] per state.

        Returns ``(h, index, flow_abs_max)``: h [B] the largest projection, index [B]
        the maximising k, and, when ``abs_max``, [B, n] the largest |f^_i| over k.
        """
        n, m = self.problem.state_dim, self.problem.control_dim
        x = as_batch("x", x, n)
        p = as_batch("p", p, n)
        check_same_batch(x=x, p=p)
        check_finite("controls", controls)
        shared = controls.ndim == 2
        batch_ok = shared or controls.shape[0] == x.shape[0]
        if controls.shape[-1] != m or controls.ndim not in (2, 3) or not batch_ok:
            raise ValueError(f"controls must have shape [K, {m}] or [{x.shape[0]}, K, {m}], "
                             f"got {tuple(controls.shape)}")
        out_dtype = x.dtype
        if self.query_dtype is not None:
            x, p = x.to(self.query_dtype), p.to(self.query_dtype)
        controls = controls.to(x.dtype)
        k = controls.shape[-2]
        per = max(1, self.chunk_size // k)
        # Shared controls: one column-major block of per*K queries, reused by every chunk.
        block = controls.t().repeat(1, per).t() if shared else None
        outs = []
        for i in range(0, x.shape[0], per):
            xc, pc = x[i:i + per], p[i:i + per]
            cc = None if shared else controls[i:i + per]
            rows = xc.shape[0]
            if self.compiled and rows < per:  # keep the compiled shape static
                xc, pc = _pad(xc, per), _pad(pc, per)
                cc = None if shared else _pad(cc, per)
            uq = block[: xc.shape[0] * k] if shared else cc.permute(2, 0, 1).reshape(m, -1).t()
            h, idx, amax = self._run(xc, pc, uq, abs_max)
            outs.append((h[:rows], idx[:rows], None if amax is None else amax[:rows]))
        h = torch.cat([o[0] for o in outs]).to(out_dtype)
        idx = torch.cat([o[1] for o in outs])
        amax = torch.cat([o[2] for o in outs]).to(out_dtype) if abs_max else None
        return h, idx, amax

    def _run(self, xc, pc, uq, abs_max):
        try:
            return self._kernel(xc, pc, uq, abs_max)
        except Exception as e:  # noqa: BLE001 - any compiler failure means: run eager
            if self._kernel is self._chunk:
                raise
            warnings.warn(f"torch.compile failed ({type(e).__name__}: {e}); running eager", stacklevel=3)
            self._kernel, self.compiled = self._chunk, False
            return self._chunk(xc, pc, uq, abs_max)

    def _chunk(self, xc, pc, uq, abs_max: bool):
        rows, n = xc.shape
        k = uq.shape[0] // rows
        # Each state repeated over its K controls, column-major: [rows*K, n].
        xq = xc.t()[:, :, None].expand(n, rows, k).reshape(n, rows * k).t()
        f = [c.reshape(rows, k) for c in flow_columns(self.blackbox, self.problem, xq, uq)]
        h, idx = sum(c * pc[:, i:i + 1] for i, c in enumerate(f)).max(-1)
        return h, idx, (torch.stack([c.abs().amax(1) for c in f], -1) if abs_max else None)


def candidate_flows(blackbox: BlackBox, problem: ReachProblem, states: torch.Tensor, controls: torch.Tensor,
                    *, chunk_size: int = 2 ** 17, query_dtype: torch.dtype | None = torch.float64) -> torch.Tensor:
    """Flows of every state under every control: states [N, n], controls [K, m] -> [K, n, N].

    Returned in the states' dtype; queried in ``query_dtype``. Laid out so that
    each (control, coordinate) pair is one contiguous [N] vector.
    """
    k, n = controls.shape[0], problem.state_dim
    out = torch.empty(k, n, states.shape[0], dtype=states.dtype, device=states.device)
    per = max(1, chunk_size // k)
    q = query_dtype or states.dtype
    for i in range(0, states.shape[0], per):
        x = states[i:i + per].to(q)
        rows = x.shape[0]
        u = controls.to(x.device, q).repeat(rows, 1)
        cols = flow_columns(blackbox, problem, x.repeat_interleave(k, 0), u)
        out[:, :, i:i + rows] = torch.stack(cols, 0).reshape(n, rows, k).permute(2, 0, 1).to(states.dtype)
    return out


class FrozenCandidates(FrozenHamiltonian):
    """max_k <p, F_k> with the flows F of K candidate controls cached per state."""

    def __init__(self, flows: torch.Tensor, shape: tuple[int, ...]):
        k, n = flows.shape[:2]
        cols = compact_columns([flows[c, i].reshape(shape) for c in range(k) for i in range(n)])
        self.flows = [cols[c * n:(c + 1) * n] for c in range(k)]
        self.alpha = compact_columns([flows[:, i].abs().amax(0).reshape(shape) for i in range(n)])

    def hamiltonian(self, p):
        h = None
        for f in self.flows:
            proj = sum((pi * fi for pi, fi in zip(p[1:], f[1:])), p[0] * f[0])
            h = proj if h is None else torch.maximum(h, proj)
        return h

    def dissipation(self):
        return self.alpha


def freeze_candidates(h: Hamiltonian, blackbox, problem, controls, states, shape, chunk_size, query_dtype):
    """The cached form when K * n * N values fit in ``FROZEN_BYTES``, else the chunked one."""
    if controls.shape[0] * states.numel() * states.element_size() > FROZEN_BYTES:
        return Hamiltonian._frozen(h, states, shape, chunk_size)
    flows = candidate_flows(blackbox, problem, states, controls.to(states.device),
                            chunk_size=max(chunk_size, controls.shape[0]), query_dtype=query_dtype)
    return FrozenCandidates(flows, shape)


def _pad(t: torch.Tensor, rows: int) -> torch.Tensor:
    """Extend t along dim 0 to ``rows`` by repeating its last row."""
    return torch.cat([t, t[-1:].expand(rows - t.shape[0], *t.shape[1:])])


class SampledHamiltonian(Hamiltonian):
    """H over a fixed set of K controls drawn uniformly from the control box.

    The set is drawn once from ``seed`` (in float64 on the CPU, so every device
    sees the same controls), which makes H a deterministic function of (x, p).
    Sets for growing K with the same seed are nested, so H approaches the true
    Hamiltonian from below. ``dissipation`` is the largest |f^_i| over the same
    set: a lower bound on max over U of |f_i|. ``controls`` [K, m] replaces the
    drawn set with a fixed one (GridHamiltonian's grid, or a user's): it must be
    finite with K >= 1, else ValueError; controls outside the box are kept, for a
    set meant to probe past it. Options as for ``ProjectedFlowMax``.
    """

    def __init__(self, blackbox: BlackBox, problem: ReachProblem, n_controls: int = 1000, *,
                 seed: int = 0, chunk_size: int = 2 ** 17, compile: bool = False,
                 query_dtype: torch.dtype | None = torch.float64, controls: torch.Tensor | None = None) -> None:
        super().__init__(problem.state_dim, problem.control_dim)
        if controls is None:  # else the caller's fixed set, checked below like the drawn one
            if n_controls < 1:
                raise ValueError(f"n_controls must be positive, got {n_controls}")
            gen = torch.Generator().manual_seed(seed)
            controls = problem.control_box.sample(n_controls, generator=gen, dtype=torch.float64)
        controls = torch.as_tensor(controls, dtype=torch.float64)
        if controls.ndim != 2 or controls.shape[0] < 1 or controls.shape[1] != problem.control_dim \
                or not bool(torch.isfinite(controls).all()):
            raise ValueError(f"controls must be a finite [K >= 1, {problem.control_dim}] set, "
                             f"got shape {tuple(controls.shape)}")
        self.controls = controls
        self.kernel = ProjectedFlowMax(blackbox, problem, chunk_size=chunk_size, compile=compile,
                                       query_dtype=query_dtype)

    def _evaluate(self, x, p):
        controls = self.controls.to(x.device, x.dtype)
        h, idx, _ = self.kernel(x, p, controls)
        return h, controls[idx]

    def _dissipation(self, x):
        return self.kernel(x, torch.zeros_like(x), self.controls.to(x.device, x.dtype), abs_max=True)[2]

    def _frozen(self, states, shape, chunk_size):
        k = self.kernel
        return freeze_candidates(self, k.blackbox, k.problem, self.controls, states, shape, chunk_size, k.query_dtype)


def control_grid(problem: ReachProblem, nodes: int) -> torch.Tensor:
    """[nodes^m, m] float64: the grid over the control box, corners included."""
    # any integer type (a numpy one from an array of settings), not a bool or a float
    if isinstance(nodes, bool) or not isinstance(nodes, numbers.Integral) or nodes < 2:
        raise ValueError(f"a control grid needs an integer >= 2 nodes per axis, got {nodes!r}")
    nodes = int(nodes)
    lo, hi = problem.control_box.low, problem.control_box.high
    axes = [torch.linspace(a, b, nodes, dtype=torch.float64) for a, b in zip(lo, hi)]
    return torch.cartesian_prod(*axes).reshape(-1, len(axes))


class GridHamiltonian(SampledHamiltonian):
    """H over the fixed grid of ``nodes`` per control axis, corners included: the
    maximiser a Ham-NN classifier u_psi is trained to pick (``HamNNSettings.control_grid``),
    here found by querying the black box at every node, so no classification error.

    Costs nodes^m black-box queries per state, against u_psi's one forward pass: the
    choice for a black box as cheap as a closed-form step (verifying the car from 300k
    states took about three times u_psi's time here)."""

    def __init__(self, blackbox: BlackBox, problem: ReachProblem, nodes: int = 15, *,
                 chunk_size: int = 2 ** 17, compile: bool = False,
                 query_dtype: torch.dtype | None = torch.float64) -> None:
        super().__init__(blackbox, problem, chunk_size=chunk_size, compile=compile, query_dtype=query_dtype,
                         controls=control_grid(problem, nodes))
        self.nodes = int(nodes)
