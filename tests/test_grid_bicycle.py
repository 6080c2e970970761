"""The grid solver on the bicycle: estimators agree, and hj_reachability agrees."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import safe_gym
from reach.grid import Grid, RunSettings, SolverSettings, solve
from reach.hamiltonian import CornerHamiltonian, SampledHamiltonian
from reach.hamiltonian.base import compact_columns


def bicycle_grid(problem, shape):
    return Grid(problem.state_box.low, problem.state_box.high, shape, periodic_dims=problem.periodic_dims)


def test_frozen_forms_equal_direct_evaluation(bicycle, bicycle_problem):
    grid = bicycle_grid(bicycle_problem, (5, 5, 4, 6, 3))
    states = grid.states(dtype=torch.float64)
    p = torch.randn(states.shape[0], 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    box = safe_gym.EnvBlackBox(bicycle)
    for h in (safe_gym.reference_hamiltonian(bicycle, bicycle_problem), CornerHamiltonian(box, bicycle_problem),
              SampledHamiltonian(box, bicycle_problem, 16)):
        frozen = h.frozen(states, grid.shape)
        got = frozen.hamiltonian([p[:, i].reshape(grid.shape) for i in range(5)])
        assert torch.allclose(got.reshape(-1), h(states, p), atol=1e-9), type(h).__name__
        alpha = torch.stack([torch.as_tensor(a, dtype=torch.float64).expand(grid.shape).reshape(-1)
                             for a in frozen.dissipation()], 1)
        assert torch.allclose(alpha, h.dissipation(states), atol=1e-9), type(h).__name__


def test_compact_columns_shares_constants_and_repeats():
    a, b = torch.arange(6.0), torch.full((6,), 2.0)
    out = compact_columns([a, b, a.clone(), torch.zeros(6)])
    assert out[0] is a and out[1] == 2.0 and out[2] is a and out[3] == 0.0


def test_ham_ca_solve_equals_the_analytic_solve(paper_bicycle, bicycle_problem):
    bicycle = paper_bicycle
    grid = bicycle_grid(bicycle_problem, (11, 11, 7, 11, 5))
    kw = dict(horizon=0.5, progress=False)
    exact = solve(grid, safe_gym.reference_hamiltonian(bicycle, bicycle_problem), bicycle_problem.failure_margin, **kw)
    ca = solve(grid, CornerHamiltonian(safe_gym.EnvBlackBox(bicycle), bicycle_problem),
               bicycle_problem.failure_margin, **kw)
    assert ca.info["steps"] == exact.info["steps"]
    assert ((ca.values - exact.values) ** 2).mean() < 1e-10
    assert (ca.values - exact.values).abs().max() < 1e-4


def test_bicycle_tube_makes_sense(bicycle, bicycle_problem):
    grid = bicycle_grid(bicycle_problem, (11, 11, 7, 11, 5))
    v = solve(grid, safe_gym.reference_hamiltonian(bicycle, bicycle_problem), bicycle_problem.failure_margin,
              1.0, progress=False)
    x = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0],     # inside the obstacle
                      [-2.8, 0.0, 5.0, 0.0, 0.0],    # 30 cm away, 5 m/s straight at it
                      [-4.5, 4.5, 0.0, 0.0, 0.0]])   # far away and at rest
    values = v.value(x)
    assert values[0] < 0 and values[1] < 0 and values[2] > 0
    assert (v.values <= bicycle_problem.failure_margin(grid.states()).reshape(grid.shape) + 1e-6).all()


def test_agrees_with_hj_reachability_point_by_point(bicycle, bicycle_problem):
    pytest.importorskip("hj_reachability")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from hj_reference import solve_bicycle

    # hj's boundary rule, and 15 nodes on [-5, 5]: no node lies exactly on the
    # obstacle's circle, where that rule's sign(V) switches and float32 rounding
    # decides the pads.
    shape = (15, 15, 9, 15, 7)
    ours = solve(bicycle_grid(bicycle_problem, shape), safe_gym.reference_hamiltonian(bicycle, bicycle_problem),
                 bicycle_problem.failure_margin, 2.0, progress=False, run=RunSettings(compile=False),
                 settings=SolverSettings(boundary="away_from_zero"))
    ref, _ = solve_bicycle(shape, horizon=2.0)
    d = np.abs(ours.values.numpy().astype(np.float64) - ref)
    assert d.max() <= 1e-3 and (d ** 2).mean() <= 1e-8
    mask = np.abs(ref) > 1e-3
    assert (np.sign(ours.values.numpy()[mask]) == np.sign(ref[mask])).all()
