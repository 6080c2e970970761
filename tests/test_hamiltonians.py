import numpy as np
import pytest
import torch

import safe_gym
from reach import flow
from reach.hamiltonian import (
    AxisCornerHamiltonian,
    CornerHamiltonian,
    GridHamiltonian,
    ProjectedFlowMax,
    SampledHamiltonian,
)


@pytest.fixture
def box(paper_bicycle):
    # Estimators are compared with the analytic equations on the paper's system, where
    # the two must agree exactly (the default envelope saturates on the box faces).
    return safe_gym.EnvBlackBox(paper_bicycle)


@pytest.fixture
def reference(bicycle, bicycle_problem):
    return safe_gym.reference_hamiltonian(bicycle, bicycle_problem)


def relative_error(h, ref):
    return ((h - ref).abs() / ref.abs().clamp_min(1e-12)).max().item()


def test_ham_ca_equals_the_analytic_hamiltonian(box, bicycle_problem, reference, pairs):
    x, p = pairs
    h_ref, u_ref = reference.evaluate(x, p)
    h, u = CornerHamiltonian(box, bicycle_problem).evaluate(x, p)
    assert relative_error(h, h_ref) <= 1e-6
    # The argmax is the analytic one wherever it is determined beyond rounding.
    s = torch.einsum("bn,bnm->bm", p, reference.input_matrix(x))
    clear = (s.abs() > 1e-6).all(dim=1)
    assert clear.float().mean() > 0.99
    assert torch.equal(u[clear], u_ref[clear])


def test_dissipation_is_max_abs_flow(box, bicycle_problem, reference, pairs):
    x, _ = pairs
    alpha = CornerHamiltonian(box, bicycle_problem).dissipation(x)
    assert torch.allclose(alpha, reference.dissipation(x), atol=1e-9)
    # hj_reachability's identity alpha_i = max(|H(e_i)|, |H(-e_i)|), on the exact H.
    eye = torch.eye(5, dtype=x.dtype)
    ident = torch.stack([torch.maximum(reference(x, eye[i].expand_as(x)).abs(),
                                       reference(x, -eye[i].expand_as(x)).abs()) for i in range(5)], -1)
    assert torch.allclose(ident, reference.dissipation(x), atol=1e-12)


@pytest.mark.parametrize("nominal", ["center", "random"])
def test_axis_variant_agrees_with_corners(nominal, box, bicycle_problem, pairs):
    x, p = pairs
    corners = CornerHamiltonian(box, bicycle_problem)
    axis = AxisCornerHamiltonian(box, bicycle_problem, nominal=nominal, seed=1)
    h_c, u_c = corners.evaluate(x, p)
    h_a, u_a = axis.evaluate(x, p)
    assert relative_error(h_a, h_c) <= 1e-6
    assert (u_a == u_c).all(dim=1).float().mean() > 0.99
    assert torch.allclose(axis.dissipation(x), corners.dissipation(x), atol=1e-8)


def test_sampled_approaches_from_below(box, bicycle_problem, reference, pairs):
    x, p = pairs[0][:2000], pairs[1][:2000]
    h_ref = reference(x, p)
    gaps = []
    for k in (1, 10, 100, 1000):
        h = SampledHamiltonian(box, bicycle_problem, k, seed=3)(x, p)
        assert (h <= h_ref + 1e-8).all()
        gaps.append((h_ref - h).mean().item())
    assert all(a > b for a, b in zip(gaps, gaps[1:])), gaps
    assert gaps[-1] < 0.05 * gaps[0]


def test_sampled_is_seeded_and_its_control_is_sampled(box, bicycle_problem, pairs):
    x, p = pairs[0][:500], pairs[1][:500]
    a = SampledHamiltonian(box, bicycle_problem, 64, seed=5)
    b = SampledHamiltonian(box, bicycle_problem, 64, seed=5)
    assert torch.equal(a(x, p), b(x, p))
    u = a.optimal_control(x, p)
    assert (u[:, None, :] == a.controls[None]).all(-1).any(-1).all()


def test_grid_on_a_control_affine_system_is_the_corner_max(box, bicycle_problem, pairs):
    # <p, f(x, u)> is linear in u here, so no node inside the box beats the best corner,
    # and the grid holds every corner.
    x, p = pairs[0][:2000], pairs[1][:2000]
    grid = GridHamiltonian(box, bicycle_problem, nodes=5)
    assert grid.controls.shape == (25, 2)
    assert relative_error(grid(x, p), CornerHamiltonian(box, bicycle_problem)(x, p)) <= 1e-9
    u = grid.optimal_control(x, p)
    assert (u[:, None, :] == grid.controls[None]).all(-1).any(-1).all()
    lo, hi = bicycle_problem.control_box.low, bicycle_problem.control_box.high
    assert set(map(tuple, GridHamiltonian(box, bicycle_problem, nodes=2).controls.tolist())) == {
        (a, b) for a in (lo[0], hi[0]) for b in (lo[1], hi[1])}
    numpy_nodes = GridHamiltonian(box, bicycle_problem, nodes=np.int64(5))
    assert torch.equal(numpy_nodes.controls, grid.controls) and type(numpy_nodes.nodes) is int
    for controls in (torch.zeros(3), torch.zeros(0, 2), torch.zeros(4, 3), torch.full((2, 2), float("nan"))):
        with pytest.raises(ValueError, match="controls must be a finite"):
            SampledHamiltonian(box, bicycle_problem, controls=controls)
    beyond = torch.tensor([[hi[0] + 1.0, lo[1] - 1.0]], dtype=torch.float64)  # the documented rule: kept
    assert torch.equal(SampledHamiltonian(box, bicycle_problem, controls=beyond).controls, beyond)
    for bad in (1, 0, 2.5, True, np.int64(1), "5"):
        with pytest.raises(ValueError, match="integer >= 2 nodes per axis"):
            GridHamiltonian(box, bicycle_problem, nodes=bad)


def test_zero_costate_gives_zero_hamiltonian(box, bicycle_problem, pairs):
    x = pairs[0][:100]
    assert torch.equal(CornerHamiltonian(box, bicycle_problem)(x, torch.zeros_like(x)), torch.zeros(100, dtype=x.dtype))


def test_float32_inputs_are_queried_in_float64(box, bicycle_problem, reference, pairs):
    x, p = pairs[0][:2000], pairs[1][:2000]
    h32 = CornerHamiltonian(box, bicycle_problem)(x.float(), p.float())
    assert h32.dtype == torch.float32
    h_ref = reference(x.float().double(), p.float().double())
    assert (h32.double() - h_ref).abs().max() < 1e-5 * h_ref.abs().max()


def test_kernel_per_state_controls_match_brute_force(box, bicycle_problem, pairs):
    x, p = pairs[0][:37], pairs[1][:37]
    gen = torch.Generator().manual_seed(0)
    u = bicycle_problem.control_box.sample(37 * 50, generator=gen, dtype=torch.float64).reshape(37, 50, 2)
    kernel = ProjectedFlowMax(box, bicycle_problem, chunk_size=200)  # 4 states per chunk, ragged end
    h, idx, amax = kernel(x, p, u, abs_max=True)
    flows = flow(box, bicycle_problem, x.repeat_interleave(50, 0), u.reshape(-1, 2)).reshape(37, 50, 5)
    proj = (flows * p[:, None]).sum(-1)
    assert torch.allclose(h, proj.max(1).values) and torch.equal(idx, proj.argmax(1))
    assert torch.allclose(amax, flows.abs().amax(1))


def test_compiled_kernel_matches_eager(box, bicycle_problem, pairs):
    x, p = pairs[0][:300], pairs[1][:300]
    u = bicycle_problem.control_box.sample(64, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    eager = ProjectedFlowMax(box, bicycle_problem, chunk_size=64 * 32)
    compiled = ProjectedFlowMax(box, bicycle_problem, chunk_size=64 * 32, compile=True)
    h_e, i_e, _ = eager(x, p, u)
    h_c, i_c, _ = compiled(x, p, u)  # 300 is not a multiple of 32: the last chunk is padded
    assert torch.allclose(h_e, h_c, rtol=1e-12, atol=1e-12) and torch.equal(i_e, i_c)


@pytest.mark.parametrize("make", [
    lambda b, pr: CornerHamiltonian(b, pr),
    lambda b, pr: AxisCornerHamiltonian(b, pr),
    lambda b, pr: SampledHamiltonian(b, pr, 8),
    lambda b, pr: GridHamiltonian(b, pr, 3),
])
def test_bad_inputs_raise_naming_the_argument(make, box, bicycle_problem):
    h = make(box, bicycle_problem)
    x, p = torch.zeros(4, 5), torch.ones(4, 5)
    with pytest.raises(ValueError, match=r"x must have shape \[B, 5\]"):
        h(torch.zeros(4, 4), p)
    with pytest.raises(ValueError, match=r"p must have shape \[B, 5\]"):
        h(x, torch.ones(5))
    with pytest.raises(ValueError, match="batch sizes differ"):
        h(x, torch.ones(3, 5))
    bad = x.clone()
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN or infinite values \\(first at row 2\\)"):
        h(bad, p)
    with pytest.raises(ValueError, match="p contains NaN"):
        h.optimal_control(x, p * float("inf"))
    with pytest.raises(ValueError, match="x contains NaN"):
        h.dissipation(bad)


def test_kernel_rejects_bad_controls(box, bicycle_problem):
    kernel = ProjectedFlowMax(box, bicycle_problem)
    x = torch.zeros(3, 5, dtype=torch.float64)
    with pytest.raises(ValueError, match="controls must have shape"):
        kernel(x, x, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="controls contains NaN"):
        kernel(x, x, torch.full((4, 2), float("nan")))
    with pytest.raises(ValueError, match="chunk_size"):
        ProjectedFlowMax(box, bicycle_problem, chunk_size=0)
    with pytest.raises(ValueError, match="nominal"):
        AxisCornerHamiltonian(box, bicycle_problem, nominal="zero")
