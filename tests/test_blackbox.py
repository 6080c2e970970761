import math

import pytest
import torch

from reach import Box, ReachProblem, flow


class Rotor:
    """phi' = u on a periodic heading, as a black box with step dt."""

    state_dim, control_dim = 1, 1

    def __init__(self, dt=0.01, poison=False):
        self.dt, self.poison = dt, poison

    def step(self, x, u):
        out = torch.remainder(x + self.dt * u + math.pi, 2 * math.pi) - math.pi
        if self.poison:
            out = out.clone()
            out[0] = float("nan")
        return out, self.dt


PROBLEM = ReachProblem(Box((-math.pi,), (math.pi,)), Box((-1.0,), (1.0,)), lambda x: x[:, 0], 1.0, periodic_dims=(0,))


def test_flow_wraps_angles_across_pi():
    x = torch.tensor([[math.pi - 0.004], [-math.pi + 0.004]], dtype=torch.float64)
    u = torch.tensor([[1.0], [-1.0]], dtype=torch.float64)
    f = flow(Rotor(), PROBLEM, x, u)  # both cross +-pi within the step
    assert torch.allclose(f, u, atol=1e-9), f


def test_flow_without_wrapping_would_jump():
    unwrapped = ReachProblem(PROBLEM.state_box, PROBLEM.control_box, PROBLEM.failure_margin, 1.0)
    x = torch.tensor([[math.pi - 0.004]], dtype=torch.float64)
    f = flow(Rotor(), unwrapped, x, torch.ones(1, 1, dtype=torch.float64))
    assert f.item() < -600  # the 2*pi/dt artefact the periodic rule removes


def test_flow_rejects_bad_input_and_bad_output():
    box = Rotor()
    with pytest.raises(ValueError, match=r"u must have shape \[B, 1\]"):
        flow(box, PROBLEM, torch.zeros(3, 1), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="batch sizes differ"):
        flow(box, PROBLEM, torch.zeros(3, 1), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="u contains NaN"):
        flow(box, PROBLEM, torch.zeros(2, 1), torch.tensor([[0.0], [float("nan")]]))
    with pytest.raises(RuntimeError, match="non-finite states"):
        flow(Rotor(poison=True), PROBLEM, torch.zeros(2, 1), torch.zeros(2, 1))
