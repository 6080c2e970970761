"""highway-env's parking lot through the adapter (skipped where highway-env is not installed)."""

import gymnasium as gym
import numpy as np
import pytest

import safe_gym  # noqa: F401 - registers safe_gym/Parking-v0
from safe_gym.training import EndOnIntervention, SafeResets, ValueObservation

pytest.importorskip("highway_env")
from envs.highway import FRAME, failure_margin  # noqa: E402


@pytest.fixture(scope="module")
def parking():
    return gym.make("safe_gym/Parking-v0")


def test_the_state_reads_back_and_the_black_box_is_highway_envs_own_step(parking):
    base = parking.unwrapped
    x = np.array([3.0, -4.0, 0.7, 2.0])
    parking.reset(seed=0, options={"state": x})
    np.testing.assert_allclose(base.state, x)
    u = np.array([0.5, -0.4], dtype=np.float32)
    predicted = base.simulate(x, u, base.dt)
    parking.step(u)
    np.testing.assert_allclose(base.state, predicted, atol=1e-9)
    assert base.dt == pytest.approx(3 * FRAME)


def test_the_margin_is_positive_only_where_highway_env_reports_no_crash(parking):
    crashes = 0
    for episode in range(4):
        parking.reset(seed=episode)
        for _ in range(150):
            *_, terminated, truncated, info = parking.step(np.array([1.0, 0.3 * (-1) ** episode], np.float32))
            assert info["failure_margin"] <= 0 or not info["crashed"]
            if terminated or truncated:
                break
        crashes += info["crashed"]
    assert crashes >= 2  # full throttle ends in a wall or a parked car


def test_the_margin_of_known_places():
    free = failure_margin(np.array([[0.0, 0.0, 0.0, 0.0]]))[0]
    # at the lot's centre, heading along x: 11.5 m to the parked cars' near ends, less a disc's radius
    assert free == pytest.approx(11.5 - np.hypot(5 / 6, 1.0))
    at_wall = failure_margin(np.array([[33.0, 0.0, 0.0, 0.0]]))[0]
    assert at_wall < 0  # the front disc is inside the wall's margin
    moving = failure_margin(np.array([[0.0, 0.0, 0.0, 3.0]]))[0]
    assert moving == pytest.approx(free - 3.0 * FRAME)


def test_a_goal_env_keeps_its_reward_function_through_adapter_and_filter(parking):
    assert callable(parking.unwrapped.compute_reward)
    obs, _ = parking.reset(seed=1)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}


def test_sac_with_her_trains_through_the_filter(parking):
    from stable_baselines3 import SAC, HerReplayBuffer

    cert = safe_gym.compute_certificate(parking, solver=safe_gym.GridSolver((11, 7, 8, 3)), progress=False,
                                        verify=False)
    with pytest.warns(safe_gym.filters.UnverifiedCertificateWarning):
        filtered = safe_gym.SafetyFilterWrapper(gym.make("safe_gym/Parking-v0", config={"duration": 4}), cert)
    obs, _ = filtered.reset(seed=0)
    assert filtered.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}) < 0  # the goal env's own
    recipe = ValueObservation(SafeResets(EndOnIntervention(filtered)))  # V's margin beside the observation
    obs, _ = recipe.reset(seed=0)
    assert obs["observation"].shape == (7,) and obs["desired_goal"].shape == (6,) and obs in recipe.observation_space
    model = SAC("MultiInputPolicy", recipe, replay_buffer_class=HerReplayBuffer, learning_starts=64,
                batch_size=32, seed=0, device="cpu")
    model.learn(120)
    assert model.replay_buffer.size() > 0


def test_the_parking_lot_filter_looks_three_periods_ahead(parking):
    cert = safe_gym.compute_certificate(parking, solver=safe_gym.GridSolver((11, 7, 8, 3)), progress=False,
                                        verify=False)
    with pytest.warns(safe_gym.filters.UnverifiedCertificateWarning):
        filtered = safe_gym.SafetyFilterWrapper(parking, cert)
    assert filtered.admit.depth == 3 and type(filtered.intervene).__name__ == "NearestAdmissible"
