import gymnasium as gym
import pytest
import torch

import safe_gym


@pytest.fixture
def bicycle():
    return gym.make("safe_gym/Bicycle-v0")


@pytest.fixture
def bicycle_problem(bicycle):
    return safe_gym.problem_from_env(bicycle)


@pytest.fixture
def pairs(bicycle_problem):
    """10,000 random (x, p): states uniform in the box, costates normal, float64."""
    gen = torch.Generator().manual_seed(7)
    x = bicycle_problem.state_box.sample(10_000, generator=gen, dtype=torch.float64)
    p = torch.randn(10_000, 5, generator=gen, dtype=torch.float64)
    return x, p
