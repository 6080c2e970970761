"""The training recipe's pieces: EndOnIntervention, SafeResets (safe_gym.training) and the
AppliedActions callback (safe_gym.sb3), on the bicycle's tiny certificate."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO, SAC

import safe_gym
from safe_gym.sb3 import AppliedActions, SafetyLogger
from safe_gym.training import EndOnIntervention, SafeResets, ValueObservation

TOWARDS_OBSTACLE = [-2.9, 0.0, 4.0, 0.0, 0.0]
AWAY = [-4.0, 0.0, 1.0, np.pi, 0.0]


def filtered(cert):
    return safe_gym.SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), cert)


def test_an_intervention_ends_the_episode_after_the_safe_action(small_certificate):
    env = EndOnIntervention(filtered(small_certificate), penalty=0.5)
    env.reset(options={"state": TOWARDS_OBSTACLE})
    _, reward, terminated, truncated, info = env.step([2.0, 0.0])
    assert info["safety"]["intervened"] and terminated and not truncated and info["ended_by_filter"]
    assert info["cost"] == 0.0
    assert not np.allclose(info["safety"]["applied_action"], [2.0, 0.0])
    plain = filtered(small_certificate)
    plain.reset(options={"state": TOWARDS_OBSTACLE})
    assert reward == pytest.approx(plain.step([2.0, 0.0])[1] - 0.5)


def test_a_passed_step_goes_on(small_certificate):
    env = EndOnIntervention(filtered(small_certificate))
    env.reset(options={"state": AWAY})
    _, _, terminated, _, info = env.step([0.0, 0.0])
    assert not info["safety"]["intervened"] and not terminated and info["ended_by_filter"] is False


def test_after_n_interventions_in_a_row(small_certificate):
    env = EndOnIntervention(filtered(small_certificate), after=3)
    env.reset(options={"state": TOWARDS_OBSTACLE})
    ends = []
    for _ in range(3):
        _, _, terminated, _, info = env.step([2.0, 0.0])
        assert info["safety"]["intervened"]
        ends.append(terminated)
    assert ends == [False, False, True]
    with pytest.raises(ValueError, match="after"):
        EndOnIntervention(filtered(small_certificate), after=0)


def test_the_value_observation_is_the_margin_over_the_threshold(small_certificate):
    env = ValueObservation(filtered(small_certificate))
    obs, _ = env.reset(options={"state": AWAY})
    assert env.observation_space.shape == (6,) and env.observation_space.contains(obs)
    margin = small_certificate.value_at(np.array(AWAY)) - env.filter.threshold
    assert obs[-1] == pytest.approx(margin, abs=1e-5)
    obs, *_ = env.step([0.0, 0.0])
    assert obs[-1] == pytest.approx(small_certificate.value_at(env.unwrapped.state) - env.filter.threshold, abs=1e-5)
    assert np.allclose(obs[:5], env.unwrapped.state, atol=1e-5)


@pytest.mark.parametrize("make", [EndOnIntervention, SafeResets, ValueObservation])
def test_the_episode_wrappers_need_a_filter_inside(make):
    with pytest.raises(RuntimeError, match="outside a safe_gym.SafetyFilterWrapper"):
        make(gym.make("safe_gym/Bicycle-v0"))


def test_bad_settings_are_refused(small_certificate):
    with pytest.raises(ValueError, match="penalty"):
        EndOnIntervention(filtered(small_certificate), penalty=-1)
    with pytest.raises(ValueError, match="spread"):
        SafeResets(filtered(small_certificate), spread=1.5)
    with pytest.raises(TypeError, match="margin"):
        SafeResets(filtered(small_certificate), margin=None)


def test_spread_starts_clear_the_threshold_by_the_margin_and_follow_the_seed(small_certificate):
    env = SafeResets(filtered(small_certificate), spread=1.0, margin=0.2)
    starts = []
    for seed in (3, None, None, 3):
        env.reset(seed=seed)
        starts.append(env.unwrapped.state)
    values = [small_certificate.value_at(x) for x in starts]
    assert min(values) >= env.filter.threshold + 0.2
    assert not np.allclose(starts[0], starts[1]) and np.allclose(starts[0], starts[3])
    low = np.asarray(small_certificate.problem_data["state_low"])
    assert np.all(np.asarray(starts) >= low - 1e-9)


def test_the_envs_own_starts_are_drawn_again_until_safe(small_certificate):
    env = SafeResets(filtered(small_certificate), spread=0.0)
    for seed in range(20):
        env.reset(seed=seed)
        x = env.unwrapped.state
        assert -4.5 <= x[0] <= -3.5 and small_certificate.value_at(x) >= env.filter.threshold
    env.reset(options={"state": TOWARDS_OBSTACLE})  # options pass as they are
    assert np.allclose(env.unwrapped.state, TOWARDS_OBSTACLE)


def test_no_safe_start_is_an_error_not_a_loop(small_certificate):
    env = SafeResets(filtered(small_certificate), spread=1.0, margin=1e6, tries=5)
    with pytest.raises(RuntimeError, match="none of 5 states"):
        env.reset(seed=0)


class Recorder(AppliedActions):
    """AppliedActions that also keeps, per intervened step, what it wrote and where."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def _on_step(self):
        ok = super()._on_step()
        for i, info in enumerate(self.locals["infos"]):
            if info["safety"]["intervened"]:
                buffer = getattr(self.model, "rollout_buffer", None) or self.model.replay_buffer
                applied = np.asarray(info["safety"]["applied_action"], np.float32)
                log_prob = None
                if "obs_tensor" in self.locals:  # the policy that collects it, asked directly
                    with torch.no_grad():
                        dist = self.model.policy.get_distribution(self.locals["obs_tensor"][i:i + 1])
                        log_prob = float(dist.log_prob(torch.as_tensor(applied[None])))
                self.seen.append((buffer.pos, i, applied, log_prob))
        return ok


def test_ppo_buffer_holds_the_applied_action_and_its_log_probability(small_certificate):
    env = EndOnIntervention(filtered(small_certificate))
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=0, device="cpu")
    recorder = Recorder()
    model.learn(256, callback=recorder)  # one rollout: the buffer is full and not yet overwritten
    buf = model.rollout_buffer
    assert recorder.seen, "the filter never intervened: the test shows nothing"
    assert buf.generator_ready  # the update flattened the buffer: row pos * n_envs + env
    for pos, env_index, applied, log_prob in recorder.seen:
        row = pos * model.n_envs + env_index
        np.testing.assert_allclose(buf.actions[row], applied, atol=1e-6)
        assert buf.log_probs[row].item() == pytest.approx(log_prob, abs=1e-4)


def test_sac_replay_buffer_holds_the_applied_action(small_certificate):
    env = EndOnIntervention(filtered(small_certificate))
    model = SAC("MlpPolicy", env, learning_starts=150, buffer_size=1000, seed=0, device="cpu")
    recorder = Recorder()
    model.learn(200, callback=recorder)
    assert recorder.seen
    for pos, env_index, applied, _ in recorder.seen:
        stored = model.replay_buffer.actions[pos, env_index]
        np.testing.assert_allclose(model.policy.unscale_action(stored), applied, atol=1e-5)


def test_a_short_training_on_the_recipe_records_no_failure(small_certificate):
    env = SafeResets(EndOnIntervention(filtered(small_certificate)))
    logger = SafetyLogger()
    PPO("MlpPolicy", env, n_steps=512, batch_size=64, n_epochs=1, seed=1, device="cpu").learn(
        2048, callback=[AppliedActions(), logger])
    assert logger.steps >= 2048 and logger.failures == 0 and logger.interventions > 0


def test_evaluate_runs_a_recipe_deployment_as_the_filtered_row(small_certificate):
    deployed = ValueObservation(filtered(small_certificate))
    table = safe_gym.evaluate(deployed, lambda obs: np.zeros(2, np.float32), episodes=2)
    assert [r.label.split(" ")[0] for r in table.rows] == ["filtered"] and table.rows[0].failures == 0
    with pytest.raises(ValueError, match="already has a SafetyFilterWrapper"):
        safe_gym.evaluate(deployed, "random", episodes=2, certificate=small_certificate)


def test_applied_actions_refuses_what_is_not_a_box():
    model = PPO("MlpPolicy", gym.make("CartPole-v1"), n_steps=64, batch_size=32, device="cpu")
    with pytest.raises(TypeError, match="Box actions"):
        model.learn(64, callback=AppliedActions())


def test_value_shaping_adds_the_discounted_change_of_vs_margin(small_certificate):
    from safe_gym.training import ValueShaping

    plain = filtered(small_certificate)
    env = ValueShaping(plain, scale=2.0, cap=1.0, gamma=0.9)
    start = [-3.6, 0.0, 2.0, 0.0, 0.0]  # heading at the obstacle: V falls step by step
    env.reset(seed=0, options={"state": start})
    cert, thr = plain.certificate, plain.threshold
    before = 2.0 * min(cert.value_at(plain.unwrapped.state) - thr, 1.0)
    _, shaped, *_ = env.step(np.array([1.0, 0.0], dtype=np.float32))
    after = 2.0 * min(cert.value_at(plain.unwrapped.state) - thr, 1.0)
    plain.reset(seed=0, options={"state": start})
    _, reward, *_ = plain.step(np.array([1.0, 0.0], dtype=np.float32))
    assert shaped == pytest.approx(reward + 0.9 * after - before)
    assert after < before  # approaching the edge costs
    with pytest.raises(ValueError, match="gamma"):
        ValueShaping(plain, gamma=1.5)
