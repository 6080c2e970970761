import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import safe_gym
from envs import bicycle
from envs.bicycle import BicycleEnv


def test_gymnasium_check_env(bicycle):
    check_env(bicycle.unwrapped, skip_render_check=True)


def test_sb3_check_env():
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_env_checker.check_env(BicycleEnv(), warn=True)


def test_registered_by_import_and_by_module_prefix():
    assert "safe_gym/Bicycle-v0" in gym.registry
    env = gym.make("safe_gym:safe_gym/Bicycle-v0")
    assert isinstance(env.unwrapped, BicycleEnv)
    assert env.spec.max_episode_steps == 200


def test_dynamics_are_the_papers_equations():
    x = torch.tensor([[1.0, -2.0, 3.0, 0.7, -0.3]], dtype=torch.float64)
    u = torch.tensor([[0.5, -1.5]], dtype=torch.float64)
    v, phi, delta = 3.0, 0.7, -0.3
    expected = [v * math.cos(phi), v * math.sin(phi), 0.5, v * math.tan(delta) / 1.0, -1.5]
    assert torch.allclose(bicycle.dynamics(x, u), torch.tensor([expected], dtype=torch.float64))
    assert np.allclose(bicycle.dynamics(x.numpy(), u.numpy()), [expected])


def test_simulate_is_euler_with_sim_dt():
    x = torch.tensor([[1.0, -2.0, 3.0, 0.7, -0.3]], dtype=torch.float64)
    u = torch.tensor([[0.5, -1.5]], dtype=torch.float64)
    one = bicycle.simulate(x, u, 0.001)
    assert torch.allclose(one, x + 0.001 * bicycle.dynamics(x, u), atol=1e-15)
    two = bicycle.simulate(bicycle.simulate(x, u, 0.001), u, 0.001)
    assert torch.equal(bicycle.simulate(x, u, 0.002), two)
    with pytest.raises(ValueError, match="whole multiple"):
        bicycle.simulate(x, u, 0.0015)


def test_simulate_wraps_heading_and_applies_vehicle_limits():
    x = torch.tensor([[0.0, 0.0, 4.999, math.pi - 1e-4, math.pi / 6 - 1e-4]], dtype=torch.float64)
    u = torch.tensor([[2.0, 2.0]], dtype=torch.float64)
    out = bicycle.simulate(x, u, 0.01)
    assert -math.pi <= out[0, 3] < 0  # crossed +pi, wrapped
    assert out[0, 2] == 5.0 and out[0, 4] == pytest.approx(math.pi / 6)
    stopped = bicycle.simulate(torch.tensor([[0.0, 0.0, 0.01, 0.0, 0.0]], dtype=torch.float64),
                               torch.tensor([[-2.0, 0.0]], dtype=torch.float64), 0.05)
    assert stopped[0, 2] == 0.0  # brakes to a stop, never reverses


def test_envelope_is_the_analysis_box(bicycle_problem):
    # From anywhere in the box, under any control, speed and steering stay in the
    # box; inside it by more than one step's change, a step is a plain Euler step of f.
    box = bicycle_problem.state_box
    for u in bicycle_problem.control_box.corners(dtype=torch.float64):
        x = box.sample(2000, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        x = torch.cat([x, box.corners(dtype=torch.float64)])
        uu = u.expand(len(x), 2)
        got = bicycle.simulate(x, uu, 0.001)
        assert box.contains(torch.cat([torch.zeros(len(x), 2, dtype=x.dtype), got[:, 2:]], 1)).all()
        lo, hi = box.tensors(dtype=torch.float64)
        interior = ((x[:, 2:] - lo[2:] > 0.002) & (hi[2:] - x[:, 2:] > 0.002)).all(1)
        want = bicycle_problem.wrap_state(x + 0.001 * bicycle.dynamics(x, uu))
        assert torch.allclose(got[interior], want[interior], atol=1e-12)


def test_drift_and_input_matrix_reassemble_f():
    x = torch.randn(50, 5, dtype=torch.float64)
    u = torch.randn(50, 2, dtype=torch.float64)
    f = bicycle.drift(x) + (bicycle.input_matrix(x) @ u[:, :, None])[:, :, 0]
    assert torch.allclose(f, bicycle.dynamics(x, u))


def test_reset_to_state_and_read_back(bicycle):
    x = [-3.0, 1.0, 2.0, 3 * math.pi / 2, 0.1]
    obs, info = bicycle.reset(options={"state": x})
    state = bicycle.unwrapped.state
    assert state.dtype == np.float64 and state[3] == pytest.approx(-math.pi / 2)
    state[0] = 99.0  # a copy: the env is untouched
    assert bicycle.unwrapped.state[0] == -3.0
    assert obs.dtype == np.float32 and info["cost"] == 0.0
    with pytest.raises(ValueError, match="5 finite numbers"):
        bicycle.reset(options={"state": [0.0, 0.0, float("nan"), 0.0, 0.0]})
    with pytest.raises(ValueError, match="outside the vehicle's range"):
        bicycle.reset(options={"state": [0.0, 0.0, 9.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="outside the vehicle's range"):
        bicycle.reset(options={"state": [0.0, 11.0, 1.0, 0.0, 0.0]})


def test_step_advances_control_dt_and_matches_simulate():
    env = BicycleEnv(control_dt=0.05)
    x0 = np.array([-4.0, 1.0, 1.5, 0.2, 0.05])
    env.reset(options={"state": x0})
    env.step(np.array([1.0, -0.5], dtype=np.float32))
    batched = bicycle.simulate(torch.tensor(x0[None]), torch.tensor([[1.0, -0.5]], dtype=torch.float64), 0.05)
    assert np.allclose(env.state, batched[0].numpy(), atol=1e-12)


def test_cost_failure_and_termination():
    env = BicycleEnv()
    env.reset(options={"state": [-2.55, 0.0, 2.0, 0.0, 0.0]})  # 5 cm from the disc, heading in
    _, _, terminated, _, info = env.step([0.0, 0.0])
    assert info["failure"] and info["cost"] == 1.0 and info["failure_margin"] <= 0 and terminated
    env = BicycleEnv(terminate_on_failure=False)
    env.reset(options={"state": [-2.55, 0.0, 2.0, 0.0, 0.0]})
    _, _, terminated, _, info = env.step([0.0, 0.0])
    assert info["cost"] == 1.0 and not terminated


def test_goal_reward_and_arena():
    env = BicycleEnv()
    env.reset(options={"state": [3.0, 0.0, 1.0, 0.0, 0.0]})
    _, reward, terminated, _, info = env.step([0.0, 0.0])
    assert not info["goal_reached"] and reward == pytest.approx(0.05 - 0.01)
    env.reset(options={"state": [3.48, 0.0, 1.0, 0.0, 0.0]})
    _, reward, terminated, _, info = env.step([0.0, 0.0])
    assert info["goal_reached"] and terminated and reward > 10
    env.reset(options={"state": [4.98, -3.0, 1.0, 0.0, 0.0]})
    *_, terminated, _, info = env.step([0.0, 0.0])
    assert info["out_of_arena"] and terminated


def test_actions_are_clipped_and_nan_raises():
    env = BicycleEnv()
    env.reset(options={"state": [-4.0, 0.0, 1.0, 0.0, 0.0]})
    env.step([100.0, 0.0])
    assert env.state[2] == pytest.approx(1.0 + 2.0 * 0.05)
    with pytest.raises(ValueError, match="2 finite numbers"):
        env.step([float("nan"), 0.0])


def test_problem_description_is_plain_data(bicycle):
    base = bicycle.unwrapped
    assert base.state_low.tolist() == [-5, -5, 0, -math.pi, -math.pi / 6]
    assert base.periodic_dims == (3,) and base.horizon == 2.0 and base.sim_dt == 0.001
    x = np.array([[3.0, 4.0, 0, 0, 0], [0, 0, 0, 0, 0]])
    assert np.allclose(base.failure_margin(x), [2.5, -2.5])
    assert torch.allclose(base.failure_margin(torch.tensor(x)), torch.tensor([2.5, -2.5], dtype=torch.float64))


def test_random_agent_runs_an_episode(bicycle):
    bicycle.action_space.seed(0)
    bicycle.reset(seed=0)
    steps = 0
    while True:
        *_, terminated, truncated, _ = bicycle.step(bicycle.action_space.sample())
        steps += 1
        if terminated or truncated:
            break
    assert 1 <= steps <= 200


def test_seeded_resets_repeat():
    a, b = BicycleEnv(), BicycleEnv()
    assert np.array_equal(a.reset(seed=3)[0], b.reset(seed=3)[0])
    assert safe_gym.__version__


def test_a_numpy_batch_takes_every_step_at_once_and_agrees_with_the_loop():
    """simulate on a numpy batch (the filter's candidates) runs _euler_batch: the torch loop's
    numbers to the last bits (the heading is wrapped once, at the end), speed and steering
    limits included, and each state as the scalar code steps it."""
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-5, 5, 300), rng.uniform(-5, 5, 300), rng.uniform(0, 5, 300),
                         rng.uniform(-math.pi, math.pi, 300), rng.uniform(-0.52, 0.52, 300)])
    x[:4, 2], x[4:8, 4] = 4.99, 0.52  # at the limits
    x[8] = [0.0, 0.0, 3.0, math.pi - 1e-3, 0.3]  # turning left across pi
    u = rng.uniform(-2, 2, (300, 2))
    u[:8] = 2.0
    batch = bicycle.simulate(x, u, 0.05)
    loop = bicycle.simulate(torch.tensor(x), torch.tensor(u), 0.05).numpy()
    scalar = np.stack([bicycle.simulate(a, b, 0.05) for a, b in zip(x, u)])
    for other in (loop, scalar):
        diff = batch - other
        diff[:, 3] = (diff[:, 3] + math.pi) % (2 * math.pi) - math.pi
        assert np.abs(diff).max() < 1e-12
    assert (batch[:4, 2] == 5.0).all() and np.allclose(batch[4:8, 4], math.pi / 6)
    assert -math.pi <= batch[8, 3] < 0  # crossed pi, wrapped


def test_a_long_hold_in_closed_form_is_the_envs_own_steps():
    """simulate_held steps only through the steering and speed ramps and reads the rest of a
    hold in closed form (sums of cosines of an arithmetic sequence): over 4 s, the full-lock
    turns of the bicycle's filter and a straight run included, the states the env's own step
    reaches period by period, to 1e-10 m."""
    rng = np.random.default_rng(2)
    x = np.column_stack([rng.uniform(-3, 3, 12), rng.uniform(-3, 3, 12), rng.uniform(0.2, 5, 12),
                         rng.uniform(-math.pi, math.pi, 12), rng.uniform(-0.5, 0.5, 12)])
    u = np.tile([[0.0, 2.0], [0.0, -2.0]], (6, 1))
    u[10], u[11] = [0.0, 0.0], [1.0, 2.0]  # a held steering angle; speeding up while turning
    x[9, 4], u[9] = 0.0, [0.0, 0.0]  # straight on: no ramp, no turn
    assert bicycle._ramp(x[:10], u[:10], 4000, 0.001, (0.0, 5.0), math.pi / 6) < 600  # the closed form holds most
    assert bicycle._ramp(x[9:10], u[9:10], 4000, 0.001, (0.0, 5.0), math.pi / 6) == 0
    path = BicycleEnv().simulate_held(x, u, 0.05, 80)
    env = BicycleEnv()
    for i in range(12):
        env.reset(options={"state": x[i]})
        for k in range(80):
            env.step(u[i].astype(np.float32))
            diff = path[k, i] - env.state
            diff[3] = (diff[3] + math.pi) % (2 * math.pi) - math.pi
            assert np.abs(diff).max() < 1e-10, (i, k, diff)
    assert bicycle._ramp(x[:1], np.full((1, 2), np.nan), 50, 0.001, (0.0, 5.0), 0.5) == 50  # NaN: step by step


def test_a_held_control_gives_the_states_of_simulate_period_by_period():
    """simulate_held (the filter's judge of a hold at every period's end) in one batch: the
    states simulate reaches called once per period, limits and the heading's wrap included."""
    rng = np.random.default_rng(1)
    x = np.column_stack([rng.uniform(-5, 5, 40), rng.uniform(-5, 5, 40), rng.uniform(0, 5, 40),
                         rng.uniform(-math.pi, math.pi, 40), rng.uniform(-0.52, 0.52, 40)])
    u = rng.uniform(-2, 2, (40, 2))
    x[:4, 2], u[:4] = 4.0, 2.0  # into the speed and steering limits
    path = BicycleEnv().simulate_held(x, u, 0.05, 30)
    assert path.shape == (30, 40, 5)
    now = x
    for k in range(30):
        now = bicycle.simulate(now, u, 0.05)
        diff = path[k] - now
        diff[:, 3] = (diff[:, 3] + math.pi) % (2 * math.pi) - math.pi
        assert np.abs(diff).max() < 1e-12
    assert (path[-1, :4, 2] == 5.0).all() and (np.abs(path[:, :, 3]) <= math.pi).all()
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="periods must be a whole number"):
            BicycleEnv().simulate_held(x, u, 0.05, bad)


def test_the_fused_one_state_loop_gives_the_generic_loops_numbers():
    b = bicycle
    rng = np.random.default_rng(3)
    ops = b.ops_for(0.0)
    for _ in range(200):
        x, (a, w) = rng.uniform(b.STATE_LOW, b.STATE_HIGH), rng.uniform(-2, 2, 2)
        cols, lowest = x.tolist(), math.inf
        for _ in range(50):
            cols = b._euler(cols, a, w, 0.001, ops, 1.0)
            lowest = min(lowest, b._margin(cols[0], cols[1]))
        fused, fused_lowest = b._euler_run(x.tolist(), a, w, 0.001, 50, 1.0, b.SPEED_RANGE, b.STEERING_LOCK)
        assert fused == cols and fused_lowest == lowest  # bit for bit
        assert b.simulate(x, np.array([a, w]), 0.05).tolist() == cols
