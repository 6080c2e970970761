"""The travel frame of the low-level policy's training env: the command turns a heading
the policy walks along, whatever way the torso faces."""

import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from envs.quadruped.body import ACTION_DIM, PROPRIO_DIM  # noqa: E402
from envs.quadruped.locomotion import (  # noqa: E402
    ALIVE,
    TORSO_RATE_WEIGHT,
    LocomotionEnv,
    travel_features,
    travel_reward,
)
from envs.quadruped.policy import LowLevelPolicy, tracking_error  # noqa: E402


def test_travel_env_passes_the_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(LocomotionEnv(frame="travel"), skip_render_check=True)
    sb3_check_env(LocomotionEnv(frame="travel"))
    assert LocomotionEnv(frame="travel").observation_space.shape == (PROPRIO_DIM + 5,)


def test_the_heading_turns_exactly_at_the_commanded_rate_and_the_policy_sees_it_from_the_torso():
    env = LocomotionEnv(frame="travel", command_period=1e9)
    env.reset(seed=3)
    env.command = np.array([1.0, 0.8])
    start = env.travel
    for _ in range(10):
        obs, _, _, _, info = env.step(np.zeros(ACTION_DIM))
    turned = (info["travel"] - start + math.pi) % (2 * math.pi) - math.pi
    assert turned == pytest.approx(10 * 0.8 * env.body.policy_dt, abs=1e-12)
    a = env.travel - env.body.yaw()
    np.testing.assert_allclose(obs[PROPRIO_DIM:], [math.cos(a), math.sin(a), math.cos(a), math.sin(a), 0.8],
                               atol=1e-6)
    np.testing.assert_allclose(travel_features([2.0, -0.5], 0.3, 0.3), [2.0, 0.0, 1.0, 0.0, -0.5])


def test_travel_spread_bounds_the_reset_heading_around_the_torso():
    env = LocomotionEnv(frame="travel", travel_spread=0.0)
    env.reset(seed=2)
    assert env.travel == env.body.yaw()
    env = LocomotionEnv(frame="travel", travel_spread=0.2)
    for seed in range(5):
        env.reset(seed=seed)
        assert abs(env.travel - env.body.yaw()) <= 0.2


def test_travel_reward_charges_the_speed_errors_along_and_across_the_heading():
    zero = np.zeros(ACTION_DIM)
    heading = 0.7
    along = 1.2 * np.array([math.cos(heading), math.sin(heading)])
    across = 0.4 * np.array([-math.sin(heading), math.cos(heading)])
    on_command = travel_reward(along, heading, [1.2, 0.0], 0.0, 0.0, 0.0, zero, zero)
    assert on_command == pytest.approx(ALIVE)
    assert travel_reward(along + across, heading, [1.2, 0.0], 0.0, 0.0, 0.0, zero, zero) == pytest.approx(ALIVE - 0.4)
    assert travel_reward(0.5 * along, heading, [1.2, 0.0], 0.0, 0.0, 0.0, zero, zero) == pytest.approx(ALIVE - 0.6)
    light = travel_reward(along + across, heading, [1.2, 0.0], 0.0, 0.0, 0.0, zero, zero, across_weight=0.25)
    assert light == pytest.approx(ALIVE - 0.1)
    spinning = travel_reward(along, heading, [1.2, 0.0], 0.0, 0.0, 2.0, zero, zero)
    assert spinning == pytest.approx(ALIVE - 2.0 * TORSO_RATE_WEIGHT)


def test_the_torso_frame_is_unchanged_and_bad_frames_are_refused():
    a, b = LocomotionEnv(), LocomotionEnv(frame="torso")
    np.testing.assert_array_equal(a.reset(seed=1)[0], b.reset(seed=1)[0])
    assert a.observation_space.shape == (PROPRIO_DIM + 2,)
    for kwargs, match in [(dict(frame="world"), "frame must be one of"),
                          (dict(frame="travel", mirror=True), "no mirror"),
                          (dict(frame="travel", commands="turns"), "commands='uniform'"),
                          (dict(frame="travel", travel_spread=-0.1), "travel_spread"),
                          (dict(frame="travel", travel_spread=float("nan")), "travel_spread"),
                          (dict(frame="travel", across_weight=-1.0), "across_weight")]:
        with pytest.raises(ValueError, match=match):
            LocomotionEnv(**kwargs)


def test_a_travel_policy_is_measured_along_and_across_its_heading_from_headings_round_the_torso():
    rng = np.random.default_rng(0)
    n = PROPRIO_DIM + 5
    policy = LowLevelPolicy(np.zeros(n), np.ones(n), [0.1 * rng.normal(size=(ACTION_DIM, n))], [np.zeros(ACTION_DIM)],
                            meta={"frame": "travel"})
    report = tracking_error(policy, [[0.5, 0.0]], seconds=0.5, settle=0.2, headings=4)
    assert len(report["per_command"]) == 4 and "lateral_error" in report and "yaw_rate_error" not in report
    assert [r["heading"] for r in report["per_command"]] == pytest.approx([0.0, math.pi / 2, math.pi, 1.5 * math.pi])
    assert len(tracking_error(policy, [[0.5, 0.0]], seconds=0.1, settle=0.0)["per_command"]) == 12
    with pytest.raises(ValueError, match="headings"):
        tracking_error(policy, [[0.5, 0.0]], headings=0)
    ok = [r for r in report["per_command"] if not r["fell"]]
    assert ok and all(r["v_error"] >= 0 and r["lateral_error"] >= 0 for r in ok)
    torso = LowLevelPolicy(np.zeros(n - 3), np.ones(n - 3), [0.1 * rng.normal(size=(ACTION_DIM, n - 3))],
                           [np.zeros(ACTION_DIM)])
    report = tracking_error(torso, [[0.5, 0.0], [0.0, 0.5]], seconds=0.5, settle=0.2)
    assert len(report["per_command"]) == 2 and "yaw_rate_error" in report and "lateral_error" not in report


def test_a_travel_run_trains_records_its_frame_and_refuses_the_mirror(tmp_path):
    import json

    from research.quadruped.train_policy import _header_of, train

    model, info = train(512, tmp_path / "a", n_envs=2, progress=False, env_kwargs=dict(frame="travel"))
    assert info["steps"] >= 512 and model.observation_space.shape == (PROPRIO_DIM + 5,)
    assert json.loads(_header_of(tmp_path / "a" / "checkpoint.safetensors")["env"]) == {"frame": "travel"}
    with pytest.raises(ValueError, match="no mirror"):
        train(0, tmp_path / "b", n_envs=2, progress=False, env_kwargs=dict(frame="travel"),
              init=tmp_path / "a" / "checkpoint.safetensors", init_mirrored=True)


def travel_policy(quarter_turns=False, seed=0):
    rng = np.random.default_rng(seed)
    n = PROPRIO_DIM + 5
    return LowLevelPolicy(np.zeros(n), np.ones(n), [0.05 * rng.normal(size=(ACTION_DIM, n))], [np.zeros(ACTION_DIM)],
                          meta={"frame": "travel", "quarter_turns": quarter_turns})


@pytest.mark.parametrize("quarter_turns", [False, True])
def test_the_walker_drives_a_travel_policy_as_its_training_env_does(quarter_turns):
    """Walker and LocomotionEnv from one state, one policy, one command: the same body (up to
    the env's float32 observations) and the same heading, turned at the commanded rate."""
    from envs.quadruped.body import HEADING
    from envs.quadruped.walker import Walker

    policy = travel_policy(quarter_turns)
    walker = Walker(policy)
    assert walker.frame == ("quarters" if quarter_turns else "travel")
    env = LocomotionEnv(frame="travel", command_period=1e9)  # the policy relabels, not the env
    env.reset(seed=3)
    command = np.array([0.8, 0.5])
    env.command, env.travel = command.copy(), env.body.yaw() + 2.0
    env.body.last_command = command.copy()
    full = env.body.get_full()
    full[HEADING] = env.travel
    walker.body.set_full(full)
    walker.walk(command, 6)
    obs = env._obs()
    for _ in range(6):
        obs, *_ = env.step(policy.act(obs))
    np.testing.assert_allclose(walker.body.get_full()[:HEADING], env.body.get_full()[:HEADING], atol=1e-6)
    assert walker.body.heading == pytest.approx(env.travel, abs=1e-12)
    assert walker.body.heading == pytest.approx(full[HEADING] + 6 * 0.05 * 0.5, abs=1e-12)


def test_a_travel_run_starts_from_the_walker_and_fits_its_critic_first(tmp_path):

    import torch

    from envs.quadruped.policy import POLICY_FILE
    from research.quadruped.train_policy import _header_of, actor, make_model, train, walker_start

    walker = LowLevelPolicy.load()
    model = make_model(2, 0, "dummy", dict(frame="travel"))
    walker_start(model, walker)
    env = LocomotionEnv(frame="travel")
    env.reset(seed=0)
    env.command, env.travel = np.array([1.0, 0.3]), env.body.yaw()  # a = 0: the walker's own command
    np.testing.assert_allclose(actor(model).act(env._obs()),
                               walker.act(np.concatenate([env.body.proprioception(), env.command])), atol=1e-6)
    kwargs = dict(n_envs=2, progress=False, env_kwargs=dict(frame="travel", quarter_turns=True))
    model, _ = train(1024, tmp_path / "w", init_walker=POLICY_FILE, critic_warmup=2048, learning_rate=5e-5,
                     fixed_normaliser=True, **kwargs)
    np.testing.assert_array_equal(model.get_env().obs_rms.mean[:PROPRIO_DIM], walker.mean[:PROPRIO_DIM])
    assert model.learning_rate == 5e-5
    trained = actor(model)
    for w, w0 in zip(trained.weights[1:], walker.weights[1:]):  # the actor frozen, the critic learning
        np.testing.assert_array_equal(w, w0)
    assert torch.all(model.policy.log_std == -1.0)
    header = _header_of(tmp_path / "w" / "checkpoint.safetensors")
    assert header["init_walker"] == str(POLICY_FILE) and header["critic_warmup"] == 2048
    assert header["fixed_normaliser"] and header["settings"]["learning_rate"] == 5e-5
    with pytest.raises(ValueError, match="other settings"):  # a resume at another learning rate
        train(2048, tmp_path / "w", init_walker=POLICY_FILE, critic_warmup=2048, fixed_normaliser=True, **kwargs)
    with pytest.raises(ValueError, match="learning_rate"):
        train(0, tmp_path / "d", learning_rate=0.0, **kwargs)
    with pytest.raises(ValueError, match="travel-frame run"):
        train(0, tmp_path / "t", n_envs=2, progress=False, init_walker=POLICY_FILE)
    with pytest.raises(ValueError, match="give one"):
        train(0, tmp_path / "b", init=tmp_path / "w" / "checkpoint.safetensors", init_walker=POLICY_FILE, **kwargs)
    with pytest.raises(ValueError, match="critic_warmup"):
        train(0, tmp_path / "c", critic_warmup=-1, **kwargs)


def test_quadruped_v0_under_a_travel_policy_reads_the_travel_heading():
    from envs.quadruped.env import QuadrupedEnv
    from envs.quadruped.latent import Autoencoder, feature_count

    env = QuadrupedEnv(policy=travel_policy(True), encoder=Autoencoder(feature_count("quarters")))
    x = np.array([-1.0, 0.5, 2.0, 0.6, -0.1, 0.3, 0.0, 0.0])
    env.reset(seed=0, options={"state": x})
    np.testing.assert_allclose(env.state[:6], x[:6], atol=1e-12)  # heading, speeds along it, its rate
    env.step(np.array([1.0, -0.5]))
    assert env.state[2] == pytest.approx(2.0 - 0.5 * 0.1, abs=1e-12) and env.state[5] == -0.5
    with pytest.raises(ValueError, match="22 features"):
        QuadrupedEnv(policy=travel_policy(), encoder=Autoencoder())


def test_quadruped_v0_takes_its_policy_and_autoencoder_as_files(tmp_path):
    import gymnasium as gym

    from envs.quadruped.latent import Autoencoder, feature_count

    travel_policy(True).save(tmp_path / "p.safetensors")
    Autoencoder(feature_count("quarters")).save(tmp_path / "z.safetensors")
    env = gym.make("safe_gym/Quadruped-v0", policy=str(tmp_path / "p.safetensors"), encoder=tmp_path / "z.safetensors")
    assert env.unwrapped.frame == "quarters" and env.reset(seed=0)[0].shape == (8,)


def test_drawn_starts_begin_episodes_where_the_verification_draws_its_states():
    from envs.quadruped.body import HEADING
    from envs.quadruped.env import STATE_HIGH, STATE_LOW

    box = [list(STATE_LOW), list(STATE_HIGH)]
    env = LocomotionEnv(frame="travel", quarter_turns=True, drawn_starts=1.0, drawn_box=box)
    speeds = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        full = env.body.get_full()
        assert env.travel == full[HEADING] and env.body.floor_gap() >= -1e-9
        along, across = along_across_of(full, env.travel)
        assert STATE_LOW[3] <= along <= STATE_HIGH[3] and STATE_LOW[4] <= across <= STATE_HIGH[4]
        assert np.all(full[21:29] == 0.0)  # the joints still
        speeds.append(along)
        assert np.isfinite(obs).all() and env.step(np.zeros(ACTION_DIM))[0].shape == obs.shape
    assert np.std(speeds) > 0.1  # moving, at drawn speeds
    standing = LocomotionEnv(frame="travel", drawn_starts=0.0)
    standing.reset(seed=0)
    assert np.linalg.norm(standing.body.get_full()[15:17]) < 0.5  # the standing reset's noise only
    for bad in (dict(drawn_starts=0.5), dict(drawn_starts=1.5, drawn_box=box),
                dict(drawn_starts=0.5, drawn_box=[STATE_HIGH, STATE_LOW])):
        with pytest.raises(ValueError, match="drawn"):
            LocomotionEnv(frame="travel", **bad)


def along_across_of(full, travel):
    from envs.quadruped.locomotion import along_across

    return np.array(along_across(full[15:17], travel))


def test_a_shipped_policy_can_be_fine_tuned_from_its_file(tmp_path):
    from envs.quadruped.policy import POLICY_FILE, TRAVEL_POLICY_FILE
    from research.quadruped.train_policy import _header_of, actor, train

    shipped = LowLevelPolicy.load(TRAVEL_POLICY_FILE)
    kwargs = dict(n_envs=2, progress=False, env_kwargs=dict(frame="travel", quarter_turns=True))
    model, _ = train(512, tmp_path / "w", init_policy=TRAVEL_POLICY_FILE, critic_warmup=1024, **kwargs)
    started = actor(model)
    for w, w0 in zip(started.weights, shipped.weights):  # frozen through the critic's warm-up
        np.testing.assert_array_equal(w, w0)
    obs = np.random.default_rng(0).normal(size=(4, shipped.obs_dim))
    np.testing.assert_allclose(started._net(obs), shipped._net(obs), atol=0.05)  # the normaliser barely moved
    assert _header_of(tmp_path / "w" / "checkpoint.safetensors")["init_policy"] == str(TRAVEL_POLICY_FILE)
    with pytest.raises(ValueError, match="init-policy takes"):  # a walker into a travel run
        train(0, tmp_path / "a", init_policy=POLICY_FILE, **kwargs)
    with pytest.raises(ValueError, match="give one"):
        train(0, tmp_path / "b", init_policy=TRAVEL_POLICY_FILE, init_walker=POLICY_FILE, **kwargs)
