"""The same code on CUDA: the grid solver, DeepReach and a certificate's value on a GPU agree with
the CPU. Skipped where no GPU is present (this project's CI machines have none; run them where
one is: ``pytest tests/test_cuda.py``)."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

import safe_gym
from reach.deepreach import DeepReachSettings

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")

SHAPE = (9, 9, 5, 9, 5)


def test_the_grid_solver_on_cuda_agrees_with_the_cpu():
    env = gym.make("safe_gym/Bicycle-v0")
    cpu = safe_gym.compute_certificate(env, "analytic", safe_gym.GridSolver(SHAPE, dtype=torch.float64),
                                       verify=False, progress=False)
    gpu = safe_gym.compute_certificate(env, "analytic", safe_gym.GridSolver(SHAPE, dtype=torch.float64),
                                       verify=False, progress=False, device="cuda")
    assert gpu.value_function.values.device.type == "cuda"
    assert torch.allclose(gpu.value_function.values.cpu(), cpu.value_function.values, atol=1e-9)


def test_deepreach_trains_on_cuda():
    env = gym.make("safe_gym/Bicycle-v0")
    settings = DeepReachSettings(width=32, numpoints=256, iterations=20, pretrain_iters=5, counter_end=15)
    cert = safe_gym.compute_certificate(env, "analytic", safe_gym.DeepReachSolver(settings), verify=False,
                                        progress=False, device="cuda")
    x = cert.problem.state_box.sample(64, generator=torch.Generator().manual_seed(0), dtype=torch.float32)
    v = cert.value(x.cuda())
    assert v.shape == (64,) and bool(torch.isfinite(v).all())


def test_ham_nn_trains_on_cuda_and_its_certificate_serves_cpu_states():
    from reach.ham_nn import HamNNSettings
    from reach.training import FitSettings

    hs = HamNNSettings(n_states=2_000, n_controls=16, augment_rounds=0, hidden=(32,), control_hidden=(16,),
                       fit=FitSettings(epochs=2), control_fit=FitSettings(epochs=2))
    env = gym.make("safe_gym/Bicycle-v0")
    cert = safe_gym.compute_certificate(env, safe_gym.HamNN(hs), safe_gym.GridSolver(SHAPE), verify=False,
                                        progress=False, device="cuda")
    assert next(cert.learned.h_net.parameters()).device.type == "cuda"
    x = torch.tensor([[-4.0, 0.0, 2.0, 0.0, 0.0]], dtype=torch.float64)  # a filter's question, on the CPU
    p = torch.tensor([[1.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    h, u = cert.learned(x, p), cert.learned.optimal_control(x, p)
    assert h.device.type == u.device.type == "cpu" and u.shape == (1, 2) and bool(torch.isfinite(h).all())
