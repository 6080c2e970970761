import math

import pytest
import torch

from reach import Box, ReachProblem


def disc_margin(x):
    return x[:, :2].norm(dim=1) - 1.0


def make_problem(**kw):
    args = dict(state_box=Box((-2, -2, -math.pi), (2, 2, math.pi)), control_box=Box((-1,), (1,)),
                failure_margin=disc_margin, horizon=1.0, periodic_dims=(2,))
    args.update(kw)
    return ReachProblem(**args)


def test_box_validates_bounds():
    with pytest.raises(ValueError, match="low > high"):
        Box((0.0, 1.0), (1.0, 0.0))
    with pytest.raises(ValueError, match="same non-zero length"):
        Box((0.0,), (1.0, 2.0))
    with pytest.raises(ValueError, match="finite"):
        Box((0.0,), (math.inf,))


def test_box_corners_sample_contains():
    box = Box((-1.0, 0.0), (1.0, 2.0))
    corners = box.corners(dtype=torch.float64)
    assert corners.tolist() == [[-1, 0], [1, 0], [-1, 2], [1, 2]]
    x = box.sample(1000, generator=torch.Generator().manual_seed(0))
    assert box.contains(x).all()
    assert not box.contains(torch.tensor([[0.0, 2.5]])).any()
    assert torch.equal(box.sample(5, torch.Generator().manual_seed(3)), box.sample(5, torch.Generator().manual_seed(3)))


def test_problem_validates():
    with pytest.raises(ValueError, match="periodic_dims"):
        make_problem(periodic_dims=(3,))
    with pytest.raises(ValueError, match="horizon"):
        make_problem(horizon=0.0)
    with pytest.raises(ValueError, match="state_names"):
        make_problem(state_names=("a", "b"))


def test_wrap_difference_and_state():
    pr = make_problem()
    dx = torch.tensor([[0.5, -0.5, 2 * math.pi - 0.1], [0.0, 0.0, -2 * math.pi + 0.2]], dtype=torch.float64)
    out = pr.wrap_difference(dx)
    assert torch.allclose(out[:, 2], torch.tensor([-0.1, 0.2], dtype=torch.float64))
    assert torch.equal(out[:, :2], dx[:, :2])  # non-periodic untouched
    x = torch.tensor([[0.0, 0.0, 3 * math.pi / 2]], dtype=torch.float64)
    assert torch.allclose(pr.wrap_state(x)[0, 2], torch.tensor(-math.pi / 2, dtype=torch.float64))


def test_margin_checks_shape_and_values():
    pr = make_problem()
    assert torch.allclose(pr.margin(torch.tensor([[2.0, 0.0, 0.0]])), torch.tensor([1.0]))
    with pytest.raises(ValueError, match=r"x must have shape \[B, 3\]"):
        pr.margin(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="x contains NaN"):
        pr.margin(torch.tensor([[0.0, float("nan"), 0.0]]))
    bad = make_problem(failure_margin=lambda x: x[:, :2])
    with pytest.raises(ValueError, match="one value per state"):
        bad.margin(torch.zeros(3, 3))
