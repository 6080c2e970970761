"""The slip-wheel car: METHOD.md section 8's test vectors, physics sanity, edge cases, the env."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import safe_gym  # noqa: F401 - registers the ids
from envs.slip_car import CONTROL_HIGH, CONTROL_LOW, STATE_HIGH, STATE_LOW, dynamics, simulate, sliding

VECTORS = [  # x, u, f, (front sliding, rear sliding): from the paper's code
    ((0, 0, 0, 12, 0, 0), (0, 5600), (12, 0, 0, 2.575255, 0, 0), (False, False)),
    ((0, 0, 0.3, 6, 0.5, -0.4), (0.2, -18794), (5.584259, 2.250789, -0.4, -5.277289, 2.144031, 0.338022),
     (True, True)),
    ((1, 2, -1, 10, -1, 1), (-0.3, 2000), (4.561552, -8.955012, 1, -1.290999, -9.621857, -7.004399), (False, False)),
    ((0, 0, 0, 8, 0, 0), (math.pi / 10, -18794), (8, 0, 0, -5.129949, 0, 0), (True, True)),
    ((0, 0, 0, 3, 0.2, 0.1), (0.05, 0), (3, 0.2, 0.1, -0.089753, -1.837541, -0.563527), (False, False)),
]


def box_samples(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(STATE_LOW, dtype=dtype), torch.tensor(STATE_HIGH, dtype=dtype)
    ulo, uhi = torch.tensor(CONTROL_LOW, dtype=dtype), torch.tensor(CONTROL_HIGH, dtype=dtype)
    return lo + (hi - lo) * torch.rand(n, 6, generator=g, dtype=dtype), \
        ulo + (uhi - ulo) * torch.rand(n, 2, generator=g, dtype=dtype)


@pytest.mark.parametrize("x, u, f, slides", VECTORS)
def test_method_test_vectors(x, u, f, slides):
    x, u = np.array(x, dtype=float), np.array(u, dtype=float)
    assert np.abs(dynamics(x, u) - np.array(f)).max() < 1e-6  # the table's six decimals
    batched = dynamics(torch.from_numpy(x[None]), torch.from_numpy(u[None]))[0].numpy()
    assert np.abs(batched - dynamics(x, u)).max() < 1e-12  # torch and scalar code agree
    assert tuple(bool(s) for s in sliding(x, u)) == slides


def test_straight_line_acceleration_and_braking():
    cruising = np.array([0, 0, 0, 6.0, 0, 0])
    f_drive = dynamics(cruising, np.array([0.0, 5600.0]))
    f_brake = dynamics(cruising, np.array([0.0, -18794.0]))
    f_coast = dynamics(cruising, np.array([0.0, 0.0]))
    assert f_drive[3] > 0 > f_coast[3] > f_brake[3]  # drag slows a coasting car
    assert f_coast[3] == pytest.approx(-(241 + 25.1 * 6) / 1964)
    for f in (f_drive, f_brake, f_coast):  # straight: no lateral motion, no yaw
        assert f[4] == 0 and f[5] == 0 and f[1] == 0
    # Braking to rest: Ux reaches 0 and stays there (drag does not reverse the car).
    x = simulate(cruising, np.array([0.0, -18794.0]), 3.0)
    assert x[3] == 0.0 and 2.0 < x[0] < 6 ** 2 / 2 / 2.0


def test_sliding_front_and_rear():
    # Hard braking while turning fast: both wheels exceed mu Fz and slide.
    x, u = np.array([0, 0, 0, 10.0, 1.0, 1.0]), np.array([0.3, -18794.0])
    assert sliding(x, u) == (True, True)
    # A locked wheel's friction opposes its velocity: the car decelerates.
    assert dynamics(x, u)[3] < 0
    # Gentle driving does not slide.
    assert sliding(np.array([0, 0, 0, 5.0, 0, 0]), np.array([0.02, 500.0])) == (False, False)
    x, u = box_samples(100_000)
    front, rear = sliding(x, u)
    assert 0.25 < front.double().mean() < 0.32 and 0.37 < rear.double().mean() < 0.43  # METHOD: 28.5 %, 40.2 %


def test_steering_is_mirror_symmetric():
    x, u = box_samples(10_000)
    mirror_x = x * torch.tensor([1, -1, -1, 1, -1, -1], dtype=x.dtype)
    mirror_u = u * torch.tensor([-1, 1], dtype=u.dtype)
    f, g = dynamics(x, u), dynamics(mirror_x, mirror_u)
    assert torch.allclose(g, f * torch.tensor([1, -1, -1, 1, -1, -1], dtype=f.dtype), atol=1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_no_nan_anywhere_in_the_box(dtype):
    x, u = box_samples(50_000, dtype=dtype)
    assert torch.isfinite(dynamics(x, u)).all()
    x[:, 3] = 0  # at rest (METHOD.md 8 (a))
    assert torch.isfinite(dynamics(x, u)).all()
    x[:, 4:] = 0  # at rest and not turning: sliding velocity 0
    assert torch.isfinite(dynamics(x, u)).all()
    assert torch.isfinite(simulate(x, u, 0.05)).all()
    corners = torch.tensor([[lo, hi] for lo, hi in zip(CONTROL_LOW, CONTROL_HIGH)], dtype=dtype)
    uc = torch.cartesian_prod(corners[0], corners[1]).repeat(10, 1)
    assert torch.isfinite(simulate(x[:40], uc, 0.05)).all()


def test_env_checks_and_state_round_trip():
    env = gym.make("safe_gym/SlipCar-v0")
    check_env(env.unwrapped)
    from stable_baselines3.common.env_checker import check_env as sb3_check

    sb3_check(env.unwrapped)
    state = [-10.0, 1.0, 0.2, 6.0, 0.1, -0.05]
    obs, _ = env.reset(options={"state": state})
    assert np.allclose(env.unwrapped.state, state, rtol=0, atol=1e-15)  # the heading is wrapped
    a = np.array([0.1, 3000.0], dtype=np.float32)
    first = env.step(a)[0]
    env.reset(options={"state": state})
    assert np.array_equal(env.step(a)[0], first)  # reproducible
    assert np.allclose(env.unwrapped.state, simulate(np.array(state), a.astype(np.float64), 0.05))
    with pytest.raises(ValueError, match="finite"):
        env.step([np.nan, 0.0])
    with pytest.raises(ValueError, match="outside"):
        env.reset(options={"state": [0, 0, 0, -1.0, 0, 0]})


def test_env_reports_failure_and_reaches_the_goal():
    env = gym.make("safe_gym/SlipCar-v0")
    env.reset(options={"state": [-2.8, 0.0, 0.0, 10.0, 0.0, 0.0]})  # 0.3 m from the obstacle at 10 m/s
    info = env.step([0.0, 0.0])[4]
    assert info["failure"] and info["cost"] == 1.0
    env.reset(options={"state": [-10.0, 5.0, 0.0, 6.0, 0.0, 0.0]})
    for _ in range(200):  # the obstacle-blind policy reaches the goal from north of the obstacle
        _, _, terminated, truncated, info = env.step(env.unwrapped.goal_seeking_action())
        if terminated or truncated:
            break
    assert info["goal_reached"] and not info["failure"]


def test_black_box_and_problem():
    env = gym.make("safe_gym/SlipCar-v0")
    problem = safe_gym.problem_from_env(env)
    assert problem.state_dim == 6 and problem.periodic_dims == (2,) and problem.horizon == 1.5
    box = safe_gym.EnvBlackBox(env)
    x, u = box_samples(100)
    nxt, dt = box.step(x, u)
    assert dt == 0.001 and torch.allclose((nxt - x)[:, :2] / dt, dynamics(x, u)[:, :2], atol=1e-2)
