"""The Ant's left-right mirror: exact under the dynamics, its own inverse, and the
mirrored policy and training env built on it."""

import numpy as np
import pytest

pytest.importorskip("mujoco")

from envs.quadruped import mirror  # noqa: E402
from envs.quadruped.body import ACTION_DIM, FULL_DIM, PROPRIO_DIM, Body  # noqa: E402
from envs.quadruped.locomotion import COMMAND_HIGH, COMMAND_LOW, LocomotionEnv, draw_command  # noqa: E402
from envs.quadruped.policy import LowLevelPolicy  # noqa: E402


def observe(body):
    return np.concatenate([body.proprioception(), body.last_command])


def walking_state(seed=0):
    body = Body()
    rng = np.random.default_rng(seed)
    body.stand(rng)
    body.last_command = np.array([0.8, 0.4])
    for _ in range(30):  # off the ground's symmetry: a random walk of torques
        body.apply(rng.uniform(-1, 1, ACTION_DIM))
    return body.get_full(), rng


def test_the_mirror_of_a_state_steps_to_the_mirror_of_its_successor():
    full, rng = walking_state()
    a, b = Body(), Body()
    a.set_full(full)
    b.set_full(mirror.full_state(full))
    np.testing.assert_allclose(observe(b), mirror.observation(observe(a)), atol=1e-12)
    for _ in range(10):
        u = rng.uniform(-1, 1, ACTION_DIM)
        a.apply(u)
        b.apply(mirror.action(u))
        np.testing.assert_allclose(b.get_full(), mirror.full_state(a.get_full()), atol=1e-8)
    (vx, vy, r), (mvx, mvy, mr) = a.twist(), b.twist()
    assert abs(r) > 0.05 and (mvx, mvy, mr) == pytest.approx((vx, -vy, -r), abs=1e-8)


def test_the_mirror_is_its_own_inverse_and_checks_widths():
    rng = np.random.default_rng(1)
    obs, act, full = rng.normal(size=(3, PROPRIO_DIM + 2)), rng.normal(size=ACTION_DIM), rng.normal(size=FULL_DIM)
    np.testing.assert_array_equal(mirror.observation(mirror.observation(obs)), obs)
    np.testing.assert_array_equal(mirror.action(mirror.action(act)), act)
    np.testing.assert_array_equal(mirror.full_state(mirror.full_state(full)), full)
    assert mirror.observation(obs)[0, -1] == -obs[0, -1]
    with pytest.raises(ValueError, match="policy observation"):
        mirror.observation(np.zeros(PROPRIO_DIM))
    with pytest.raises(ValueError, match="full quadruped state"):
        mirror.full_state(np.zeros(FULL_DIM - 1))


def test_a_mirrored_policy_turns_right_as_the_mirror_of_turning_left():
    rng = np.random.default_rng(2)
    n = PROPRIO_DIM + 2
    args = (rng.normal(size=n), rng.uniform(0.5, 2, n), [0.3 * rng.normal(size=(16, n)),
            0.3 * rng.normal(size=(ACTION_DIM, 16))], [np.zeros(16), np.zeros(ACTION_DIM)])
    plain, mirrored = LowLevelPolicy(*args), LowLevelPolicy(*args, meta={"mirror": True})
    obs = rng.normal(size=(6, n))
    obs[:3, -1], obs[3:, -1] = -0.7, 0.4
    out = mirrored.act(obs)
    np.testing.assert_allclose(out[3:], plain.act(obs[3:]), atol=1e-12)  # r^c >= 0: the network itself
    np.testing.assert_allclose(out[:3], mirror.action(plain.act(mirror.observation(obs[:3]))))
    np.testing.assert_allclose(mirrored.act(obs[0]), out[0])  # one observation as a batch row


def test_the_mirrored_training_env_shows_the_network_left_turns_only():
    env = LocomotionEnv(mirror=True, commands="turns")
    obs, _ = env.reset(seed=3)
    turned_right = 0
    for _ in range(200):
        obs, *_ = env.step(env.action_space.sample())
        assert obs[-1] >= 0
        turned_right += env.command[1] < 0
        real = np.concatenate([env.body.proprioception(), env.command])
        expect = mirror.observation(real) if env.command[1] < 0 else real
        np.testing.assert_allclose(obs, expect.astype(np.float32))
    assert turned_right > 0  # the sequence drew a right turn


def test_the_turns_command_mix():
    rng = np.random.default_rng(4)
    c = np.array([draw_command(rng, COMMAND_LOW, COMMAND_HIGH, "turns") for _ in range(4000)])
    in_place = (c[:, 0] == 0) & (c[:, 1] != 0)
    straight = (c[:, 1] == 0) & (c[:, 0] != 0)
    assert np.mean(np.all(c == 0, 1)) == pytest.approx(0.1, abs=0.02)
    assert np.mean(in_place) == pytest.approx(0.35, abs=0.03)
    assert np.mean(straight) == pytest.approx(0.2, abs=0.03)
    assert np.all(np.abs(c[in_place, 1]) >= 0.3) and np.all((c >= COMMAND_LOW) & (c <= COMMAND_HIGH))
    assert abs(np.mean(c[in_place, 1] > 0) - 0.5) < 0.06
    c = np.array([draw_command(rng, COMMAND_LOW, COMMAND_HIGH, "in_place") for _ in range(1000)])
    assert np.all(c[:, 0] == 0) and np.mean(np.abs(c[:, 1]) >= 0.3) == pytest.approx(0.9, abs=0.03)
    with pytest.raises(ValueError, match="uniform"):
        LocomotionEnv(commands="spin")


def test_policy_training_resumes_checks_its_settings_and_warm_starts(tmp_path):
    import torch

    from research.quadruped.train_policy import actor, train

    kwargs = dict(mirror=True, commands="turns", yaw_weight=1.0)
    model, info = train(512, tmp_path / "a", n_envs=2, progress=False, env_kwargs=kwargs)
    assert info["steps"] == 512
    model, info = train(1024, tmp_path / "a", n_envs=2, progress=False, env_kwargs=kwargs)
    assert info["steps"] == 1024  # resumed from the checkpoint at 512
    with pytest.raises(ValueError, match="other settings"):
        train(1536, tmp_path / "a", n_envs=2, progress=False, env_kwargs=dict(kwargs, yaw_weight=0.5))
    from research.quadruped.train_policy import ENV_DEFAULTS, _header_of

    train(512, tmp_path / "c", n_envs=2, progress=False)
    assert "env" not in _header_of(tmp_path / "c" / "checkpoint.safetensors")  # as before the options existed
    _, info = train(1024, tmp_path / "c", n_envs=2, progress=False, env_kwargs=ENV_DEFAULTS)
    assert info["steps"] == 1024  # the defaults, spelt out, resume it
    warm, info = train(0, tmp_path / "b", n_envs=2, progress=False, init=tmp_path / "a" / "checkpoint.safetensors")
    assert info["steps"] == 0
    for p, q in zip(warm.policy.parameters(), model.policy.parameters()):
        assert torch.equal(p, q)
    obs = np.random.default_rng(5).normal(size=(4, PROPRIO_DIM + 2))
    np.testing.assert_array_equal(actor(warm).act(obs), actor(model).act(obs))


class Constant:
    def __init__(self, value):
        self.value = np.asarray(value, np.float64)

    def act(self, obs):
        return self.value.copy()


def test_the_gated_teacher_routes_by_the_command_and_distillation_fits_it(tmp_path):
    from research.quadruped.distill import GatedTeacher, collect, distill
    from research.quadruped.train_policy import actor, train

    walker, turner = Constant(np.linspace(-0.8, 0.8, ACTION_DIM)), Constant(np.full(ACTION_DIM, 0.6))
    teacher = GatedTeacher(walker, turner)
    obs = np.zeros(PROPRIO_DIM + 2)
    obs[-2:] = [0.0, 1.0]
    assert np.array_equal(teacher.act(obs), turner.value)
    obs[-2:] = [1.5, 0.2]
    assert np.array_equal(teacher.act(obs), walker.value)
    by_speed = GatedTeacher(walker, turner, turn_below=0.3)
    obs[-2:] = [0.2, 0.0]
    assert np.array_equal(by_speed.act(obs), turner.value) and np.array_equal(teacher.act(obs), walker.value)
    obs[-2:] = [0.5, 1.0]
    assert np.array_equal(by_speed.act(obs), walker.value) and np.array_equal(teacher.act(obs), turner.value)
    x, y, _ = collect(teacher, None, 300, seed=0, command_period=0.5)
    assert x.shape == (300, PROPRIO_DIM + 2) and y.shape == (300, ACTION_DIM) and np.all(x[:, -1] >= 0)
    # the labels are the teacher's actions as the network must give them: mirrored for right turns
    labels = {tuple(np.round(v, 9)) for v in (walker.value, turner.value, mirror.action(walker.value),
                                             mirror.action(turner.value))}
    assert {tuple(np.round(v, 9)) for v in y} <= labels and len({tuple(v) for v in y}) >= 3
    x_plain, y_plain, _ = collect(teacher, None, 300, seed=0, command_period=0.5, mirrored_student=False)
    assert np.any(x_plain[:, -1] < 0)  # a plain student sees right turns, and the teacher's own actions
    assert {tuple(np.round(v, 9)) for v in y_plain} <= {tuple(np.round(v, 9)) for v in (walker.value, turner.value)}
    base, _ = train(512, tmp_path / "base", n_envs=2, progress=False)
    untrained = np.mean((actor(base).act(x) - y) ** 2)
    model, report = distill(teacher, tmp_path / "base" / "checkpoint.safetensors", rounds=2, steps=300, epochs=20,
                            progress=False)
    assert [r["samples"] for r in report] == [300, 600] and report[1]["driver"] == "student"
    assert report[-1]["mse"] < 0.2 * untrained  # a piecewise-constant teacher, learned
    # the exported actor is the fitted network, normalisation included: the first round's
    # runs (teacher-driven, seed 0) are half the fitted data, so their error is at most twice the fit's
    x0, y0, _ = collect(teacher, None, 300, seed=0)
    assert np.mean((actor(model).act(x0) - y0) ** 2) <= 2.01 * report[-1]["mse"]


def test_a_mirrored_model_acts_as_the_mirror_image_of_the_original(tmp_path):
    from research.quadruped.train_policy import actor, train

    model, _ = train(512, tmp_path / "a", n_envs=2, progress=False)
    ckpt = tmp_path / "a" / "checkpoint.safetensors"
    mirrored, _ = train(0, tmp_path / "b", n_envs=2, progress=False, init=ckpt, init_mirrored=True)
    obs = np.random.default_rng(6).normal(size=(5, PROPRIO_DIM + 2))
    expect = mirror.action(actor(model).act(mirror.observation(obs)))
    np.testing.assert_allclose(actor(mirrored).act(obs), expect, atol=1e-5)


def test_bad_options_and_files_get_clear_errors(tmp_path):
    from research.quadruped.distill import distill
    from research.quadruped.train_policy import train

    with pytest.raises(ValueError, match="joint torques"):
        mirror.action(np.zeros(ACTION_DIM + 1))
    for kwargs, match in [(dict(yaw_weight=float("nan")), "yaw_weight"), (dict(yaw_weight=-1.0), "yaw_weight"),
                          (dict(command_period=0.0), "command_period"),
                          (dict(command_low=(0.0, 0.0), commands="turns"), "reach -0.3 and 0.3"),
                          (dict(command_low=(0.0, np.nan)), "command box"), (dict(command_low=(0.0,)), "command box")]:
        with pytest.raises(ValueError, match=match):
            LocomotionEnv(**kwargs)
    policy_file = tmp_path / "p.safetensors"
    LowLevelPolicy(np.zeros(4), np.ones(4), [np.ones((2, 4))], [np.zeros(2)]).save(policy_file)
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    for init, error in [(policy_file, ValueError), (tmp_path / "junk.safetensors", ValueError),
                        (tmp_path / "missing.safetensors", FileNotFoundError)]:
        with pytest.raises(error, match="train_policy checkpoint"):
            train(0, tmp_path / "run", n_envs=2, progress=False, init=init)
    with pytest.raises(ValueError, match="rounds, steps and epochs"):
        distill(None, tmp_path / "missing.safetensors", rounds=0)


def test_the_policy_module_runs_without_mujoco():
    """The shipped actor is numpy: importing it must not import MuJoCo (the mirror, which
    needs the body's layout, is imported only when a mirrored policy acts)."""
    import subprocess
    import sys

    code = "import sys, envs.quadruped.policy; print('mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
