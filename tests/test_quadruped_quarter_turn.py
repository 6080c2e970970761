"""The Ant's quarter-turn symmetry: exact under the dynamics, and the travel-frame
policy and training env that see the heading within 45 degrees of the torso axis."""

import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

import mujoco  # noqa: E402

from envs.quadruped import quarter_turn as qt  # noqa: E402
from envs.quadruped.body import ACTION_DIM, FULL_DIM, PROPRIO_DIM, Body  # noqa: E402
from envs.quadruped.locomotion import LocomotionEnv, travel_features  # noqa: E402
from envs.quadruped.policy import LowLevelPolicy  # noqa: E402

N = qt.TRAVEL_OBS_DIM


def walking_state(seed=0):
    body = Body()
    rng = np.random.default_rng(seed)
    body.stand(rng)
    for _ in range(30):  # a random walk of torques: tilted, moving, off every symmetry
        body.apply(rng.uniform(-1, 1, ACTION_DIM))
    return body.get_full(), rng


def level_state(seed=0):
    """A level torso (the observation map is the relabelled body's own only then), moving."""
    body = Body()
    rng = np.random.default_rng(seed)
    body.stand(rng, noise=0.0)
    body.data.qpos[7:] = rng.uniform(-0.5, 0.5, 8)
    body.data.qvel[:] = 0.3 * rng.standard_normal(14)
    mujoco.mj_forward(body.model, body.data)
    return body.get_full()


def observe(body, travel, command=(1.0, 0.3)):
    return np.concatenate([body.proprioception(), travel_features(command, travel, body.yaw())])


def test_a_relabelled_state_steps_to_the_relabelled_successor():
    full, rng = walking_state()
    a, b = Body(), Body()
    a.set_full(full)
    b.set_full(qt.full_state(full))
    # the same world: every geom where one of the original's is
    np.testing.assert_allclose(np.sort(b.data.geom_xpos, 0), np.sort(a.data.geom_xpos, 0), atol=1e-12)
    assert b.yaw() != pytest.approx(a.yaw(), abs=0.5)
    for _ in range(10):
        u = rng.uniform(-1, 1, ACTION_DIM)
        a.apply(u)
        b.apply(qt.action(u))
        np.testing.assert_allclose(b.get_full(), qt.full_state(a.get_full()), atol=1e-8)


def test_four_quarter_turns_are_the_identity_and_the_maps_check_widths():
    full, rng = walking_state(1)
    four = full
    for _ in range(4):
        four = qt.full_state(four)
    np.testing.assert_allclose(four[7:], full[7:], atol=1e-12)
    np.testing.assert_allclose(np.abs(four[3:7]), np.abs(full[3:7]), atol=1e-12)  # -q: the same rotation
    obs, act = rng.normal(size=(3, N)), rng.normal(size=(3, ACTION_DIM))
    np.testing.assert_allclose(qt.turned(obs, np.array([1, 2, 3])),
                               np.stack([qt.turned(obs[i], i + 1) for i in range(3)]), atol=0)
    np.testing.assert_array_equal(qt.action_back(qt.action(act), 1), act)
    np.testing.assert_allclose(qt.turned(qt.turned(obs, 3), 1), obs, atol=1e-15)
    np.testing.assert_array_equal(qt.turned(obs, 5), qt.turned(obs, 1))  # k is taken mod 4
    np.testing.assert_array_equal(qt.action_back(act, -1), qt.action_back(act, 3))
    with pytest.raises(ValueError, match="travel-frame observation"):
        qt.observation(np.zeros(PROPRIO_DIM + 2))
    with pytest.raises(ValueError, match="full quadruped state"):
        qt.full_state(np.zeros(FULL_DIM - 1))


def test_for_a_level_torso_the_observation_map_is_the_relabelled_bodys_own():
    full = level_state()
    a, b = Body(), Body()
    a.set_full(full)
    b.set_full(qt.full_state(full))
    assert b.yaw() == pytest.approx(a.yaw() + math.pi / 2)
    np.testing.assert_allclose(observe(b, 0.7), qt.observation(observe(a, 0.7)), atol=1e-12)


def test_quarters_bring_the_heading_within_45_degrees_of_the_torso_axis():
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(200, N))
    a = rng.uniform(-math.pi, math.pi, 200)
    obs[:, PROPRIO_DIM + 2], obs[:, PROPRIO_DIM + 3] = np.cos(a), np.sin(a)
    seen = qt.turned(obs, qt.quarters(obs))
    a_seen = np.arctan2(seen[:, PROPRIO_DIM + 3], seen[:, PROPRIO_DIM + 2])
    assert np.all(np.abs(a_seen) <= math.pi / 4 + 1e-12)
    steps = (a - a_seen) / (math.pi / 2)  # a whole number of quarter turns
    np.testing.assert_allclose(steps, np.rint(steps), atol=1e-9)
    assert qt.quarters(obs[0]).shape == ()


def test_a_quarter_turn_policy_acts_the_same_whichever_way_the_legs_are_labelled():
    """The relabelled body is the same robot: a policy with quarter turns gives it the
    relabelled torques, so both move the same (a level torso, where the map is exact)."""
    rng = np.random.default_rng(3)
    policy = LowLevelPolicy(rng.normal(size=N), rng.uniform(0.5, 2, N), [0.3 * rng.normal(size=(16, N)),
                            0.3 * rng.normal(size=(ACTION_DIM, 16))], [rng.normal(size=16), rng.normal(size=8)],
                            meta={"frame": "travel", "quarter_turns": True})
    full = level_state(4)
    a, b = Body(), Body()
    a.set_full(full)
    b.set_full(qt.full_state(full))
    travel = a.yaw() + 0.3  # 17 degrees from a's torso axis, -73 from b's: not at a boundary
    oa, ob = observe(a, travel), observe(b, travel)
    assert (qt.quarters(oa), qt.quarters(ob)) == (0, 3)
    np.testing.assert_allclose(policy.act(ob), qt.action(policy.act(oa)), atol=1e-12)
    batch = policy.act(np.stack([oa, ob]))
    np.testing.assert_allclose(batch[1], qt.action(batch[0]), atol=1e-12)


def test_the_quarter_turn_env_shows_headings_within_45_degrees_and_moves_the_real_joints():
    env = LocomotionEnv(frame="travel", quarter_turns=True)
    plain = LocomotionEnv(frame="travel")
    obs, _ = env.reset(seed=5)
    raw, _ = plain.reset(seed=5)
    rng = np.random.default_rng(5)
    for _ in range(40):
        k = qt.quarters(raw)
        np.testing.assert_allclose(obs, qt.turned(raw, k).astype(np.float32), atol=1e-6)
        a_seen = math.atan2(obs[PROPRIO_DIM + 3], obs[PROPRIO_DIM + 2])
        assert abs(a_seen) <= math.pi / 4 + 1e-6
        u = rng.uniform(-1, 1, ACTION_DIM)
        obs, reward, *_ = env.step(u)
        raw, plain_reward, *_ = plain.step(qt.action_back(u, k))
        assert reward == pytest.approx(plain_reward, abs=1e-9)
    with pytest.raises(ValueError, match="frame='travel'"):
        LocomotionEnv(quarter_turns=True)


def test_a_quarter_turn_run_records_the_option(tmp_path):
    import json

    from research.quadruped.train_policy import _header_of, train

    train(256, tmp_path / "q", n_envs=2, progress=False, env_kwargs=dict(frame="travel", quarter_turns=True))
    header = _header_of(tmp_path / "q" / "checkpoint.safetensors")
    assert json.loads(header["env"]) == {"frame": "travel", "quarter_turns": True}


def test_the_autoencoder_reads_a_relabelled_body_as_the_same_robot():
    """Under a quarter-turn policy x_c does not depend on how the legs are labelled."""
    from envs.quadruped.body import HEADING
    from envs.quadruped.latent import feature_count, features, rigid_part

    full, _ = walking_state(6)
    full[HEADING] = 2.5
    body = Body()
    same = features(body, full, "quarters"), features(body, qt.full_state(full), "quarters")
    assert same[0].shape == (feature_count("quarters"),)
    np.testing.assert_allclose(same[0][:-2], same[1][:-2], atol=1e-12)  # contacts, command, legs
    # a = psi - yaw: the turned torso axis's yaw is 90 degrees on only for a level torso
    np.testing.assert_allclose(same[0][-2:], same[1][-2:], atol=1e-3)
    np.testing.assert_allclose(rigid_part(full, "quarters"), rigid_part(qt.full_state(full), "quarters"), atol=1e-12)
    a = math.atan2(same[0][-1], same[0][-2])
    assert abs(a) <= math.pi / 4 and not np.allclose(features(body, full, "travel")[-2:], same[0][-2:])
    with pytest.raises(ValueError, match="frame must be one of"):
        features(body, full, "sideways")
