"""SB3's idioms under the filter: make_vec_env from the env id and from safe_gym.sb3.filtered,
Monitor's info_keywords, SubprocVecEnv, the SafetyLogger callback's keys, rgb_array rendering."""

import csv
import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import SubprocVecEnv

from safe_gym import SafetyFilterWrapper
from safe_gym.sb3 import SafetyLogger, filtered


@pytest.fixture(scope="module")
def cert_dir(small_certificate, tmp_path_factory):
    return small_certificate.save(tmp_path_factory.mktemp("sb3") / "bike.cert")


def test_make_vec_env_from_the_id_takes_the_filter_as_its_wrapper(small_certificate):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3 asks for render_mode="rgb_array": not a parameter of the guarantee
        venv = make_vec_env("safe_gym/Bicycle-v0", n_envs=2,
                            wrapper_class=lambda e: SafetyFilterWrapper(e, small_certificate))
    venv.reset()
    _, _, _, infos = venv.step(np.zeros((2, 2), np.float32))
    assert all("safety" in info for info in infos)
    assert venv.render_mode == "rgb_array" and venv.get_images()[0].shape == (256, 256, 3)


def test_ppo_trains_through_filtered_envs_and_the_logger_records_the_filter(cert_dir, tmp_path):
    venv = make_vec_env(filtered("safe_gym/Bicycle-v0", cert_dir), n_envs=2, seed=0,
                        monitor_kwargs={"info_keywords": ("safety_episode",)})
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    logger = SafetyLogger()
    model.learn(512, callback=logger)
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    keys = {"safety/interventions_per_step", "safety/correction", "safety/threshold", "safety/failures",
            "safety/steps"}
    assert keys <= set(rows[-1]) and float(rows[-1]["safety/steps"]) == logger.steps >= 512
    assert logger.failures == 0  # the env's own starts, the filter on its defaults
    assert 0 <= float(rows[-1]["safety/interventions_per_step"]) <= 1
    assert float(rows[-1]["safety/threshold"]) == pytest.approx(venv.get_attr("threshold")[0])


def test_subprocess_envs_load_the_certificate_themselves(cert_dir):
    venv = make_vec_env(filtered("safe_gym/Bicycle-v0", cert_dir), n_envs=2, vec_env_cls=SubprocVecEnv,
                        vec_env_kwargs={"start_method": "spawn"})
    try:
        venv.reset()
        _, _, _, infos = venv.step(np.zeros((2, 2), np.float32))
        assert [type(i["safety"]["intervened"]) for i in infos] == [bool, bool]
    finally:
        venv.close()


def test_the_logger_refuses_envs_without_the_filter():
    model = PPO("MlpPolicy", make_vec_env("safe_gym/Bicycle-v0", n_envs=1), n_steps=64, batch_size=64,
                device="cpu")
    with pytest.raises(RuntimeError, match="SafetyFilterWrapper"):
        model.learn(64, callback=SafetyLogger())


@pytest.mark.parametrize("env_id", ["safe_gym/Bicycle-v0", "safe_gym/SlipCar-v0"])
def test_envs_render_rgb_arrays(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (256, 256, 3) and image.dtype == np.uint8 and len(np.unique(image.reshape(-1, 3), 0)) >= 4
    plain = gym.make(env_id)
    plain.reset(seed=0)
    assert plain.render() is None
    with pytest.raises(ValueError, match="renders"):
        gym.make(env_id, render_mode="ansi")
