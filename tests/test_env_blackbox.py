import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_gym
from envs.bicycle import BicycleEnv
from reach import flow


def test_fast_path_is_simulate_at_sim_dt(bicycle):
    box = safe_gym.EnvBlackBox(bicycle)
    assert box.path == "simulate" and box.dt == 0.001 and (box.state_dim, box.control_dim) == (5, 2)


@pytest.mark.parametrize("control_dt", [0.001, 0.05])
def test_both_paths_give_the_same_transitions(control_dt, bicycle_problem):
    env = gym.make("safe_gym/Bicycle-v0", control_dt=control_dt)
    fast = safe_gym.EnvBlackBox(env, dt=control_dt)
    general = safe_gym.EnvBlackBox(env, path="copies")
    assert general.path == "copies" and general.dt == control_dt
    gen = torch.Generator().manual_seed(1)
    x = bicycle_problem.state_box.sample(200, generator=gen, dtype=torch.float64)
    # controls representable in float32, the action space's dtype
    u = bicycle_problem.control_box.sample(200, generator=gen).to(torch.float64)
    a, dt_a = fast.step(x, u)
    b, dt_b = general.step(x, u)
    assert dt_a == dt_b == control_dt
    assert torch.allclose(a, b, rtol=0, atol=1e-12)
    assert torch.allclose(flow(fast, bicycle_problem, x, u), flow(general, bicycle_problem, x, u), atol=1e-8)


def test_general_path_works_for_gymnasium_pendulum_with_hooks():
    env = gym.make("Pendulum-v1")

    def set_state(e, x):
        e.reset()
        e.state = np.array(x)

    box = safe_gym.EnvBlackBox(env, set_state=set_state, get_state=lambda e: e.state)
    assert (box.path, box.state_dim, box.control_dim, box.dt) == ("copies", 2, 1, 0.05)
    x = torch.tensor([[0.3, -1.0], [math.pi - 0.01, 2.0]], dtype=torch.float64)
    u = torch.tensor([[1.5], [-0.5]], dtype=torch.float64)
    x_next, _ = box.step(x, u)
    g, dt = 10.0, 0.05  # Pendulum-v1: m = l = 1
    thdot = x[:, 1] + (3 * g / 2 * torch.sin(x[:, 0]) + 3.0 * u[:, 0]) * dt
    assert torch.allclose(x_next[:, 1], thdot, atol=1e-6)
    assert torch.allclose(x_next[:, 0], x[:, 0] + thdot * dt, atol=1e-6)

    problem = safe_gym.problem_from_env(env, state_low=(-math.pi, -8.0), state_high=(math.pi, 8.0),
                                        periodic_dims=(0,), horizon=1.0,
                                        failure_margin=lambda s: 0.5 - s[:, 0].abs())
    assert problem.control_box.low == (-2.0,) and problem.periodic_dims == (0,)
    f = flow(box, problem, x, u)
    assert torch.allclose(f[:, 0], thdot, atol=1e-5)  # the second state crosses pi: wrapped


def test_problem_from_env_names_what_is_missing():
    with pytest.raises(ValueError, match="state_low, state_high, failure_margin, horizon"):
        safe_gym.problem_from_env(gym.make("Pendulum-v1"))


def test_problem_from_env_overrides(bicycle):
    pr = safe_gym.problem_from_env(bicycle, horizon=1.0)
    assert pr.horizon == 1.0 and pr.state_names == ("px", "py", "v", "phi", "delta")


def test_bad_arguments():
    env = BicycleEnv(control_dt=0.05)
    with pytest.raises(ValueError, match="path must be"):
        safe_gym.EnvBlackBox(env, path="fast")
    with pytest.raises(ValueError, match="dt cannot be"):
        safe_gym.EnvBlackBox(env, path="copies", dt=0.01)
    with pytest.raises(ValueError, match="no simulate"):
        safe_gym.EnvBlackBox(gym.make("Pendulum-v1"), path="simulate")
    with pytest.raises(ValueError, match="1-D Box action space"):
        safe_gym.EnvBlackBox(gym.make("CartPole-v1"))


def test_worker_processes_give_the_same_transitions(bicycle, bicycle_problem):
    one = safe_gym.EnvBlackBox(bicycle, path="copies")
    pool = safe_gym.EnvBlackBox(bicycle, path="copies", workers=2)
    gen = torch.Generator().manual_seed(0)
    x = bicycle_problem.state_box.sample(12, generator=gen, dtype=torch.float64)
    u = bicycle_problem.control_box.sample(12, generator=gen).to(torch.float64)
    try:
        assert torch.equal(pool.step(x, u)[0], one.step(x, u)[0])
    finally:
        pool.close()
    with pytest.raises(ValueError, match="workers"):
        safe_gym.EnvBlackBox(bicycle, path="copies", workers=0)
