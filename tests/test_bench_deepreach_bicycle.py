"""bench/deepreach_bicycle.py's steering widening: the lock on the paper's nodes, the truth read back."""

import math
import sys
from pathlib import Path

import pytest
import torch

import safe_gym
from reach.grid import Grid

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from deepreach_bicycle import steering_nodes, wide_steering_truth  # noqa: E402


@pytest.fixture
def paper_problem(paper_bicycle):
    return safe_gym.problem_from_env(paper_bicycle)


def test_steering_lock_rounds_to_the_paper_spacing(paper_problem):
    spacing = (math.pi / 3) / 10  # 11 nodes on [-pi/6, pi/6]
    assert steering_nodes(paper_problem, (31, 31, 21, 51, 11), None) == pytest.approx((math.pi / 6, 0))
    lock, extra = steering_nodes(paper_problem, (31, 31, 21, 51, 11), 1.0)
    assert extra == 5 and lock == pytest.approx(math.pi / 6 + 5 * spacing)
    # below the box, at pi/2, NaN, and 1.55, which rounds to the node at pi/2
    for bad in (0.3, math.pi / 2, float("nan"), 1.55):
        with pytest.raises(ValueError, match="steering-lock"):
            steering_nodes(paper_problem, (31, 31, 21, 51, 11), bad)
    with pytest.raises(ValueError, match="2 steering nodes"):
        steering_nodes(paper_problem, (31, 31, 21, 51, 1), 1.0)


def test_wide_truth_is_read_at_the_paper_nodes(paper_bicycle, paper_problem):
    shape = (7, 7, 4, 9, 5)
    lock, extra = steering_nodes(paper_problem, shape, math.pi / 3)
    assert extra == 2
    values, seconds = wide_steering_truth(paper_bicycle, paper_problem, shape, lock, extra)
    assert tuple(values.shape) == shape and seconds > 0 and torch.isfinite(values).all()
    # the avoid value never exceeds the failure margin at the same state
    box = paper_problem.state_box
    grid = Grid(box.low, box.high, shape, periodic_dims=paper_problem.periodic_dims)
    margin = paper_problem.failure_margin(grid.states(dtype=torch.float64)).reshape(shape)
    assert (values.double() <= margin + 1e-6).all()
    # it is not the paper box's solution: near the steering faces the wide grid sees past them
    paper = safe_gym.compute_certificate(paper_bicycle, "analytic", safe_gym.GridSolver(shape),
                                         progress=False).value_function.values
    assert not torch.allclose(values, paper.double(), atol=1e-4)
