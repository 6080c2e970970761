"""The quadruped's body and the env its low-level policy is trained in."""

from dataclasses import replace

import numpy as np
import pytest

from safe_gym.filters import CertificateAction, Lookahead, PreferredHold, SafestHold, ValueCheck

mujoco = pytest.importorskip("mujoco")

from envs.quadruped.body import FULL_DIM, PROPRIO_DIM, Body, heading_frame_velocity, yaw_of  # noqa: E402
from envs.quadruped.locomotion import LocomotionEnv  # noqa: E402
from envs.quadruped.policy import LowLevelPolicy  # noqa: E402


def test_set_step_read_is_reproducible_bit_for_bit():
    body = Body()
    body.stand(np.random.default_rng(0))
    for _ in range(10):
        body.apply(np.sin(np.arange(8.0)))
    start = body.get_full()
    assert start.shape == (FULL_DIM,)
    actions = np.random.default_rng(1).uniform(-1, 1, (20, 8))
    runs = []
    for _ in range(2):
        other = Body()
        other.set_full(start)
        for a in actions:
            other.apply(a)
        runs.append(other.get_full())
    assert np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[0], start)
    np.testing.assert_array_equal(runs[0][-11:-3], actions[-1])  # the policy's memory travels with the state


def test_set_full_rejects_bad_states():
    body = Body()
    with pytest.raises(ValueError, match="40"):
        body.set_full(np.zeros(5))
    bad = np.zeros(FULL_DIM)
    bad[0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        body.set_full(bad)


def test_frames_yaw_and_heading_velocity():
    yaw = 0.7
    quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    assert yaw_of(quat) == pytest.approx(yaw)
    vx, vy = heading_frame_velocity(yaw, np.cos(yaw) * 2.0, np.sin(yaw) * 2.0)
    assert vx == pytest.approx(2.0) and vy == pytest.approx(0.0, abs=1e-12)
    body = Body()
    full = np.zeros(FULL_DIM)
    full[:15] = [0, 0, 0.55, *quat, 0, 1, 0, -1, 0, -1, 0, 1]
    full[15:18] = [np.cos(yaw) * 0.5, np.sin(yaw) * 0.5, 0.0]  # 0.5 m/s along the heading
    full[20] = 0.3  # body-z angular velocity = yaw rate for an upright torso
    body.set_full(full)
    twist = body.twist()
    assert twist == pytest.approx((0.5, 0.0, 0.3))
    assert body.proprioception().shape == (PROPRIO_DIM,) and not body.fallen()


def test_the_body_falls_when_tipped_over():
    body = Body()
    full = np.zeros(FULL_DIM)
    full[:15] = [0, 0, 0.55, 0.0, 1.0, 0.0, 0.0, 0, 1, 0, -1, 0, -1, 0, 1]  # upside down
    body.set_full(full)
    assert body.fallen()


def test_locomotion_env_passes_the_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(LocomotionEnv(), skip_render_check=True)
    sb3_check_env(LocomotionEnv())


def test_rest_on_a_zero_command_earns_the_full_reward_and_a_fall_ends_the_episode():
    env = LocomotionEnv()
    env.reset(seed=0)
    env.command = np.zeros(2)
    for _ in range(40):  # the reset drops the body onto its legs: let it settle
        env.step(np.zeros(8))
    total = sum(env.step(np.zeros(8))[1] for _ in range(20))
    assert 38 < total <= 40  # near 2 a step for a body at rest on a zero command
    full = env.body.get_full()
    full[3:7] = [0.0, 1.0, 0.0, 0.0]
    env.body.set_full(full)
    _, reward, terminated, _, _ = env.step(np.zeros(8))
    assert terminated and reward < -5


def test_policy_file_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    weights, biases = [rng.normal(size=(6, 4)), rng.normal(size=(2, 6))], [rng.normal(size=6), rng.normal(size=2)]
    policy = LowLevelPolicy(rng.normal(size=4), rng.uniform(0.5, 2, 4), weights, biases, meta={"note": "x"})
    policy.save(tmp_path / "p.safetensors")
    loaded = LowLevelPolicy.load(tmp_path / "p.safetensors")
    obs = rng.normal(size=(5, 4))
    np.testing.assert_array_equal(loaded.act(obs), policy.act(obs))
    assert loaded.meta == {"note": "x"} and np.all(np.abs(loaded.act(obs)) <= 1)
    with pytest.raises(FileNotFoundError, match="train_policy"):
        LowLevelPolicy.load(tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match="finite"):
        policy.act(np.full(4, np.nan))
    with pytest.raises(ValueError, match=r"\[4\]"):
        policy.act(np.zeros(5))
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="junk.safetensors is not a saved low-level policy"):
        LowLevelPolicy.load(tmp_path / "junk.safetensors")
    from envs.quadruped.latent import Autoencoder

    with pytest.raises(ValueError, match="p.safetensors is not a saved autoencoder"):
        Autoencoder.load(tmp_path / "p.safetensors")


def random_policy(path, seed=0):
    """A small untrained actor of the right shape (no training in the tests)."""
    from envs.quadruped.body import ACTION_DIM

    rng = np.random.default_rng(seed)
    n = PROPRIO_DIM + 2
    LowLevelPolicy(np.zeros(n), np.ones(n), [0.3 * rng.normal(size=(16, n)), 0.3 * rng.normal(size=(ACTION_DIM, 16))],
                   [np.zeros(16), np.zeros(ACTION_DIM)]).save(path)
    return path


def test_pool_transitions_equal_in_process_ones(tmp_path):
    from envs.quadruped.walker import Walker, transitions

    path = random_policy(tmp_path / "p.safetensors")
    walker = Walker(LowLevelPolicy.load(path))
    rng = np.random.default_rng(0)
    starts, commands = [], rng.uniform([0, -1], [1.5, 1], (6, 2))
    for _ in range(6):
        walker.body.stand(rng)
        walker.walk([0.5, 0.0], 4)
        starts.append(walker.body.get_full())
    here = np.stack([walker.transition(f, c, walker.policy_steps(0.1)) for f, c in zip(starts, commands)])
    there = transitions(np.stack(starts), commands, 0.1, workers=2, policy_path=path)
    np.testing.assert_array_equal(here, there)
    with pytest.raises(ValueError, match="commands"):
        transitions(np.stack(starts), commands[:2], policy_path=path)


def test_visits_resume_to_the_same_collection(tmp_path):
    from safetensors import safe_open

    from envs.quadruped.visits import COMMANDS, VisitSettings, collect_visits, collection_seconds, load_visits

    path = random_policy(tmp_path / "p.safetensors")
    settings = VisitSettings(n_chunks=2, runs_per_chunk=1, steps_per_run=4, seed=1)
    args = dict(workers=2, policy_path=path, progress=False)
    first = collect_visits(tmp_path / "v", settings, **args)
    (tmp_path / "v" / "visits_00001.safetensors").unlink()  # an interrupted collection
    again = collect_visits(tmp_path / "v", settings, **args)
    assert all(np.array_equal(first[k], again[k]) for k in first)
    chunk = [float(safe_open(str(tmp_path / "v" / f"visits_0000{c}.safetensors"), "np").metadata()["seconds"])
             for c in (0, 1)]
    # the resumed collection's cost counts the chunk it found on disk, not only the one it redid
    assert min(chunk) > 0 and collection_seconds(tmp_path / "v", workers=2) == pytest.approx(sum(chunk) / 2)
    assert first["next"].shape[1:] == (len(COMMANDS), FULL_DIM) and len(first["full"]) == len(first["command"])
    with pytest.raises(ValueError, match="other settings"):
        collect_visits(tmp_path / "v", replace(settings, seed=2), **args)
    with pytest.raises(TypeError, match="VisitSettings"):
        collect_visits(tmp_path / "v", {"seed": 1}, **args)
    for bad in (dict(n_chunks=0), dict(steps_per_run=2.5), dict(seed=-1), dict(dt=0.0), dict(period=float("nan"))):
        with pytest.raises(ValueError):
            VisitSettings(**bad)
    assert len(load_visits(tmp_path / "v")["full"]) == len(first["full"])


def test_condensed_state_reads_the_torso_and_the_autoencoder_trains(tmp_path):
    from envs.quadruped.latent import Autoencoder, condensed, features, rigid_part, train_autoencoder

    body = Body()
    rng = np.random.default_rng(0)
    fulls = []
    for _ in range(30):
        body.stand(rng)
        for _ in range(3):
            body.apply(rng.uniform(-1, 1, 8))
        fulls.append(body.get_full())
    for f, rigid in zip(fulls, rigid_part(np.stack(fulls))):
        body.set_full(f)
        assert rigid[:2] == pytest.approx(f[:2]) and rigid[2] == pytest.approx(body.yaw())
        assert rigid[3:] == pytest.approx(body.twist())
    x = np.stack([features(body, f) for f in fulls])
    model, info = train_autoencoder(x, x[:, None, :].repeat(2, 1), epochs=40, batch=10, progress=False)
    assert info["loss"][-1] < info["loss"][2]  # it learns once the joints come in
    model.save(tmp_path / "ae.safetensors", trained_on=len(x))
    loaded = Autoencoder.load(tmp_path / "ae.safetensors")
    np.testing.assert_array_equal(loaded.encode(x), model.encode(x))
    assert loaded.meta == {"trained_on": 30} and condensed(body, loaded, fulls[0]).shape == (8,)


@pytest.fixture(scope="module")
def small_env(tmp_path_factory):
    """Quadruped-v0's env with an untrained policy and autoencoder (no shipped files needed)."""
    from envs.quadruped.env import QuadrupedEnv
    from envs.quadruped.latent import Autoencoder

    path = random_policy(tmp_path_factory.mktemp("q") / "p.safetensors")
    return QuadrupedEnv(policy=LowLevelPolicy.load(path), encoder=Autoencoder().eval(),
                        visits={"n_chunks": 2, "runs_per_chunk": 1, "steps_per_run": 15})


def test_quadruped_env_passes_the_checkers(small_env):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(small_env, skip_render_check=True)
    sb3_check_env(small_env, warn=False)


def test_quadruped_full_state_set_step_read_is_bit_exact(small_env):
    small_env.reset(seed=3)
    for _ in range(3):
        small_env.step(np.array([1.0, 0.5], np.float32))
    full = small_env.full_state
    runs = []
    for _ in range(2):
        small_env.reset(options={"full_state": full})
        obs = [small_env.step(np.array([0.8, -0.3], np.float32))[0] for _ in range(4)]
        runs.append((np.stack(obs), small_env.full_state))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_a_state_set_from_x_c_never_starts_inside_the_floor(small_env):
    body = small_env.unwrapped.walker.body
    stand = body.model.numeric("init_qpos").data[2]
    raised = 0
    for seed in range(12):
        small_env.reset(seed=seed, options={"state": np.array([0.0, 0.0, 0.3, 0.5, 0.0, 0.0, 0.0, 0.0])})
        gap = body.floor_gap()
        assert gap >= -1e-9  # touching or above, never inside
        z = body.data.qpos[2]
        assert z >= stand - 1e-12  # raised, never lowered
        raised += z > stand + 1e-6
        if z > stand + 1e-6:
            assert gap == pytest.approx(0.0, abs=1e-9)  # raised just until the lowest point touches
    assert raised > 0
    from envs.quadruped.lift import lift

    for bad, match in ((dict(x=np.full(8, np.nan)), "8 finite"), (dict(x=np.zeros(7)), "8 finite"),
                       (dict(x=np.zeros(8), frame="world"), "frame")):
        with pytest.raises(ValueError, match=match):
            lift(body, rng=np.random.default_rng(0), **bad)


def test_quadruped_state_from_x_c_sets_the_torso_and_failures_are_reported(small_env):
    x = np.array([1.0, -0.5, 0.7, 0.8, 0.1, -0.3, 0.0, 0.0])
    obs, _ = small_env.reset(seed=0, options={"state": x})
    np.testing.assert_allclose(obs[:6], x[:6], atol=1e-6)
    assert small_env.failure_margin(x) == pytest.approx(np.hypot(1.0, 0.5) - 0.5)
    inside = np.array([0.2, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0])
    small_env.reset(options={"state": inside})
    _, reward, terminated, _, info = small_env.step(np.zeros(2, np.float32))
    assert terminated and info["failure"] and info["cost"] == 1.0 and reward < 0
    with pytest.raises(ValueError, match="8 finite"):
        small_env.reset(options={"state": np.zeros(3)})
    small_env.reset(seed=0)
    for bad in ([np.nan, 0.0], [1.0, 0.0, 0.0]):
        with pytest.raises(ValueError, match="2 finite"):
            small_env.step(np.array(bad, np.float32))


def test_quadruped_black_box_over_full_states_in_worker_processes(small_env):
    import torch

    import safe_gym
    from envs.quadruped.env import get_full_state, set_full_state

    states = []
    small_env.reset(seed=1)
    for k in range(6):
        small_env.step(np.array([1.0, 0.2 * k - 0.5], np.float32))
        states.append(small_env.full_state)
    x = torch.tensor(np.stack(states))
    u = torch.tensor([[1.2, 0.3]] * 6, dtype=torch.float64)
    one = safe_gym.EnvBlackBox(small_env, set_state=set_full_state, get_state=get_full_state)
    pool = safe_gym.EnvBlackBox(small_env, set_state=set_full_state, get_state=get_full_state, workers=2)
    try:
        assert one.dt == 0.1 and one.state_dim == FULL_DIM
        assert torch.equal(one.step(x, u)[0], pool.step(x, u)[0])
    finally:
        pool.close()


class ConstantCommand:
    """A policy for the rollout test (module level: it travels to worker processes)."""

    control_dim = 2

    def __call__(self, x, t=0.0):
        import torch

        return torch.tensor([[1.5, 0.0]], dtype=torch.float64).expand(len(x), 2)


def test_verification_rollouts_run_through_env_copies(small_env):
    import torch

    from safe_gym.verification import CopyRollouts, env_rollouts

    starts = torch.tensor([[-1.2, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0], [1.5, 1.5, 2.0, 0.2, 0.0, 0.3, 0.0, 0.0],
                           [-1.0, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    margin = small_env.failure_margin
    threads = torch.get_num_threads()
    rollouts = CopyRollouts(steps=5, margin=margin, seed=4, batch=2)
    x0, cost = env_rollouts(small_env, ConstantCommand(), starts, rollouts, workers=1)
    assert torch.get_num_threads() == threads  # run in this process on one thread, the caller's given back
    x0_pool, cost_pool = env_rollouts(small_env, ConstantCommand(), starts, rollouts, workers=2)
    assert torch.equal(x0, x0_pool) and torch.equal(cost, cost_pool)
    np.testing.assert_allclose(x0[:, :6].numpy(), starts[:, :6].numpy(), atol=1e-6)
    for i, start in enumerate(starts):  # the same rollout by hand
        small_env.reset(seed=4 + i, options={"state": start.numpy()})
        lowest = float(margin(small_env.state))
        for _ in range(5):
            _, _, done, _, info = small_env.step(np.array([1.5, 0.0], np.float32))
            lowest = -1e9 if info["fell"] else min(lowest, float(margin(small_env.state)))
            if done:
                break
        assert cost[i].item() == pytest.approx(lowest)


def test_env_rollouts_resume_from_their_checkpoint(small_env, tmp_path):
    """Through env copies (safe_gym.rollout_log), batch by batch: kept, read back, refused."""
    import torch

    from safe_gym import verification

    env = small_env
    starts = torch.tensor([[-1.2, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0], [1.5, 1.5, 2.0, 0.2, 0.0, 0.3, 0.0, 0.0],
                           [-1.0, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    rollouts = verification.CopyRollouts(steps=3, seed=4, batch=2)
    x0, cost = verification.env_rollouts(env, ConstantCommand(), starts, rollouts, workers=1)
    path = tmp_path / "r.safetensors"
    kept = verification.env_rollouts(env, ConstantCommand(), starts, rollouts, workers=1, checkpoint=path, key="k")
    assert torch.equal(kept[0], x0) and torch.equal(kept[1], cost)

    class Refusing(ConstantCommand):
        def __call__(self, x, t=0.0):
            raise AssertionError("no rollout should run: they are all kept")

    back = verification.env_rollouts(env, Refusing(), starts, rollouts, workers=1, checkpoint=path, key="k")
    assert torch.equal(back[0], x0) and torch.equal(back[1], cost)
    with pytest.raises(ValueError, match="another verification"):
        verification.env_rollouts(env, ConstantCommand(), starts, rollouts, workers=1, checkpoint=path, key="other")
    with pytest.raises(ValueError, match="key="):
        verification.env_rollouts(env, ConstantCommand(), starts, rollouts, workers=1, checkpoint=path)
    with pytest.raises(ValueError, match="margin"):
        verification.env_rollouts(env, ConstantCommand(), starts, replace(rollouts, margin=env.failure_margin),
                                  workers=1, checkpoint=path, key="k")
    with pytest.raises(TypeError, match="CopyRollouts"):
        verification.env_rollouts(env, ConstantCommand(), starts, 3)
    for bad in (dict(steps=0), dict(batch=0), dict(steps=2.5)):
        with pytest.raises((TypeError, ValueError), match="steps|batch"):
            verification.env_rollouts(env, ConstantCommand(), starts, replace(rollouts, **bad), workers=1)


def test_falls_are_violations_or_judged_by_l_alone(small_env, monkeypatch):
    import torch

    from envs.quadruped.walker import Walker
    from safe_gym.verification import FELL, CopyRollouts, env_rollouts

    starts = torch.tensor([[-1.2, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0], [1.5, 1.5, 2.0, 0.2, 0.0, 0.3, 0.0, 0.0]],
                          dtype=torch.float64)
    real_walk = Walker.walk
    monkeypatch.setattr(Walker, "walk", lambda self, c, n: real_walk(self, c, n) or True)  # every step falls
    margin = small_env.failure_margin
    rollouts = CopyRollouts(steps=3, margin=margin, seed=4)
    _, violation = env_rollouts(small_env, ConstantCommand(), starts, rollouts, workers=1)
    _, by_l = env_rollouts(small_env, ConstantCommand(), starts, replace(rollouts, falls="margin"), workers=1)
    assert (violation == FELL).all()
    for i, start in enumerate(starts):  # l at the start and after the one step that fell
        small_env.reset(seed=4 + i, options={"state": start.numpy()})
        before = float(margin(small_env.state))
        small_env.step(np.array([1.5, 0.0], np.float32))
        assert by_l[i].item() == pytest.approx(min(before, float(margin(small_env.state))))
    _, both = env_rollouts(small_env, ConstantCommand(), starts, replace(rollouts, falls=("violation", "margin")),
                           workers=1)  # both rules from one set of rollouts
    assert torch.equal(both["violation"], violation) and torch.equal(both["margin"], by_l)
    for bad in ("ignore", (), ("margin", "ignore"), None):
        with pytest.raises(ValueError, match="falls"):
            env_rollouts(small_env, ConstantCommand(), starts, replace(rollouts, falls=bad))


def test_the_guard_replaces_a_command_that_falls_in_the_rollouts(small_env, monkeypatch):
    """Where the safe policy's command, held for the guard's periods, falls, the rollout
    applies the nearest candidate that does not: here every hold of (1.5, 0) falls, so a
    guarded rollout is the rollout of (1.5, -1), the nearest of the others."""
    import torch

    from envs.quadruped.walker import Walker
    from safe_gym.verification import FELL, CopyRollouts, env_rollouts

    starts = torch.tensor([[-1.2, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0], [1.5, 1.5, 2.0, 0.2, 0.0, 0.3, 0.0, 0.0]],
                          dtype=torch.float64)
    real_walk = Walker.walk
    monkeypatch.setattr(Walker, "walk", lambda self, c, n: real_walk(self, c, n) or bool(np.allclose(c, [1.5, 0.0])))
    margin = small_env.failure_margin
    candidates = np.array([[0.0, 0.0], [1.5, 0.0], [1.5, -1.0]], np.float32)
    rollouts = CopyRollouts(steps=3, margin=margin, seed=4)
    _, plain = env_rollouts(small_env, ConstantCommand(), starts, rollouts, workers=1)
    _, guarded = env_rollouts(small_env, ConstantCommand(), starts, replace(rollouts, guard=2, candidates=candidates),
                              workers=1)
    assert (plain == FELL).all() and (guarded > FELL).all()
    for i, start in enumerate(starts):  # the same rollout by hand, under (1.5, -1)
        small_env.reset(seed=4 + i, options={"state": start.numpy()})
        lowest = float(margin(small_env.state))
        for _ in range(3):
            small_env.step(np.array([1.5, -1.0], np.float32))
            lowest = min(lowest, float(margin(small_env.state)))
        assert guarded[i].item() == pytest.approx(lowest)
    with pytest.raises(ValueError, match="candidate"):
        env_rollouts(small_env, ConstantCommand(), starts, replace(rollouts, guard=2))


@pytest.mark.parametrize("method, control_data", [("ham-ca", "dataset"), ("ham-nn", "dataset"),
                                                  ("ham-nn", "gradients")])
def test_a_quadruped_certificate_from_visited_states_end_to_end(small_env, tmp_path, method, control_data):
    import safe_gym
    from reach.deepreach import DeepReachSettings
    from reach.ham_nn import HamNNSettings
    from reach.training import FitSettings
    from safe_gym.verification import VerifySettings, verify

    fit = FitSettings(epochs=2, batch_size=64)
    hs = HamNNSettings(hidden=(16,), fit=fit, control_hidden=(16,), control_fit=fit, control_data=control_data)
    dr = DeepReachSettings(width=16, numpoints=64, iterations=6, pretrain_iters=2, counter_end=4, checkpoint_every=3)
    cert = safe_gym.compute_certificate(small_env,
                                        {"ham-nn": safe_gym.HamNN(hs), "ham-ca": safe_gym.HamCA(settings=hs)}[method],
                                        safe_gym.DeepReachSolver(dr), work_dir=tmp_path / "w", progress=False)
    info = cert.provenance["ham_nn"]
    assert len(info["controls"]) == (4 if method == "ham-ca" else 6) and info["samples"] > 0
    # u_psi at the solved value's gradients: the visited states once per time (0 and the quarters)
    assert ("u_times" in info) == (control_data == "gradients") and info["u_net"]["n_train"] > 0
    if control_data == "gradients":
        assert info["u_times"] == [0.0, 0.25, 0.5, 0.75] and 0 < info["u_samples"] <= 4 * info["samples"] // 4
    x = np.array([1.0, 1.0, 0.3, 0.5, 0.0, 0.0, 0.0, 0.0])
    assert np.isfinite(cert.value_at(x))
    action = cert.safe_action_at(x).tolist()
    assert action in [list(map(float, c)) for c in info["controls"]]
    cert = verify(cert, small_env, VerifySettings(n_samples=40, epsilons=(0.2,), beta=0.01), progress=False)
    assert cert.verification[0].samples == 40 and cert.provenance["verification"]["hold_steps"] == 1
    cert.save(tmp_path / "c")
    loaded = safe_gym.Certificate.load(tmp_path / "c", env=small_env)
    assert loaded.value_at(x) == pytest.approx(cert.value_at(x))
    assert cert.provenance["env_identity"] == small_env.black_box_identity()


def test_a_certificate_refuses_an_env_that_runs_another_policy_or_autoencoder(small_env, tmp_path):
    """The env's arguments do not name a default file's contents; the identity does."""
    import safe_gym
    from envs.quadruped.env import QuadrupedEnv
    from envs.quadruped.latent import Autoencoder
    from reach.deepreach import DeepReachSettings
    from reach.ham_nn import HamNNSettings
    from reach.training import FitSettings

    fit = FitSettings(epochs=1, batch_size=64)
    hs = HamNNSettings(hidden=(8,), fit=fit, control_hidden=(8,), control_fit=fit)
    dr = DeepReachSettings(width=8, numpoints=32, iterations=2, pretrain_iters=1, counter_end=1)
    cert = safe_gym.compute_certificate(small_env, safe_gym.HamCA(settings=hs), safe_gym.DeepReachSolver(dr),
                                        work_dir=tmp_path / "w", progress=False)
    cert.save(tmp_path / "c")
    same = QuadrupedEnv(policy=LowLevelPolicy.load(random_policy(tmp_path / "same.safetensors")),
                        encoder=small_env.encoder)  # the same weights from another file: the same black box
    safe_gym.Certificate.load(tmp_path / "c", env=same)
    other_policy = QuadrupedEnv(policy=LowLevelPolicy.load(random_policy(tmp_path / "p2.safetensors", seed=1)),
                                encoder=small_env.encoder)
    with pytest.raises(ValueError, match=r"another black box: its policy"):
        safe_gym.Certificate.load(tmp_path / "c", env=other_policy)
    fresh = Autoencoder().eval()  # fresh random weights
    with pytest.raises(ValueError, match=r"another black box: its encoder"):
        safe_gym.Certificate.load(tmp_path / "c", env=QuadrupedEnv(policy=small_env.walker.policy,
                                                                    encoder=fresh))
    assert set(cert.provenance["env_identity"]) == {"policy", "encoder", "body"}
    identity = dict(cert.provenance["env_identity"])
    cert.provenance["env_identity"] = dict(identity, body="0" * 16)  # another ant.xml
    with pytest.raises(ValueError, match=r"another black box: its body"):
        cert.bind(small_env)
    cert.provenance["env_identity"] = {k: v for k, v in identity.items() if k != "body"}  # from before bodies
    with pytest.warns(UserWarning, match="records no body"):
        cert.bind(small_env)
    cert.provenance["env_identity"] = "6e180e9ca55503e0"  # not a table: a clear error, not an AttributeError
    with pytest.raises(ValueError, match="env_identity is not"):
        cert.bind(small_env)
    del cert.provenance["env_identity"]  # a certificate from before identities: loads, with a warning
    cert.save(tmp_path / "old")
    with pytest.warns(UserWarning, match="no black-box identity"):
        safe_gym.Certificate.load(tmp_path / "old", env=small_env)


def test_the_shipped_policy_walks_forward_on_a_forward_command():
    """Loaded from the package, no training: 2 s of a 1 m/s command from a standing start
    cover more than 1 m along the heading (measured: 1.50-1.64 m over five seeds)."""
    from envs.quadruped.walker import Walker

    walker = Walker()  # the packaged policy
    for seed in range(3):
        walker.body.stand(np.random.default_rng(seed))
        walker.walk([0.0, 0.0], 20)
        start, yaw = walker.body.data.qpos[:2].copy(), walker.body.yaw()
        assert not walker.walk([1.0, 0.0], 40)
        moved = walker.body.data.qpos[:2] - start
        assert moved @ np.array([np.cos(yaw), np.sin(yaw)]) > 1.0


def test_quadruped_v0_makes_from_the_shipped_files():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import safe_gym  # noqa: F401  (registers the ids)

    env = gym.make("safe_gym/Quadruped-v0")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8,) and env.unwrapped.state_low[6:] == tuple(env.unwrapped.encoder.meta["z_low"])


def test_a_field_is_filtered_in_the_frame_of_the_obstacle_whose_box_holds_the_robot(small_env, tmp_path):
    import warnings

    import safe_gym
    from envs.quadruped.env import FIELD, QuadrupedEnv, failure_margin, field_spacing, obstacle_frame_state
    from reach.deepreach import DeepReachSettings
    from reach.ham_nn import HamNNSettings
    from reach.training import FitSettings

    centres = np.array(FIELD)
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1)[np.triu_indices(len(centres), 1)]
    assert gaps.min() > field_spacing() > 2 * 2.0  # apart enough, and the boxes (half-width 2) are disjoint
    field = QuadrupedEnv(obstacles=FIELD, goal=(14.0, 0.0), policy=small_env.walker.policy,
                         encoder=small_env.encoder)
    x = np.array([5.0, 1.5, 0.3, 0.5, 0.0, 0.0, 0.0, 0.0])
    field.reset(options={"state": x})
    local = obstacle_frame_state(field)
    np.testing.assert_allclose(local[:2], field.state[:2] - centres[1])  # the second obstacle's frame
    np.testing.assert_array_equal(local[2:], field.state[2:])
    assert failure_margin(local) == pytest.approx(field.failure_margin(field.state))

    fit = FitSettings(epochs=1, batch_size=64)
    hs = HamNNSettings(hidden=(8,), fit=fit, control_hidden=(8,), control_fit=fit)
    dr = DeepReachSettings(width=8, numpoints=32, iterations=2, pretrain_iters=1, counter_end=1)
    cert = safe_gym.compute_certificate(small_env, safe_gym.HamCA(settings=hs), safe_gym.DeepReachSolver(dr),
                                        work_dir=tmp_path / "w", progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the field's env arguments differ from the one obstacle's on purpose
        cert.bind(field, get_state=obstacle_frame_state, failure_margin=failure_margin)
    filtered = safe_gym.SafetyFilterWrapper(field, cert, threshold=1e9, get_state=obstacle_frame_state,
                                            outside="pass", admit=ValueCheck(), intervene=CertificateAction())
    filtered.reset(options={"state": x})
    _, _, _, _, info = filtered.step(np.array([1.5, 0.0], np.float32))
    assert not info["safety"]["outside"] and info["safety"]["intervened"]  # inside the second obstacle's box
    assert info["safety"]["value"] == pytest.approx(cert.value_at(local))


def test_the_shipped_travel_policy_walks_along_its_heading_whichever_way_the_torso_faces():
    """Loaded from the package: settled 1 s with the heading round the torso (on its axis,
    45 degrees off it where the legs' relabelling switches, sideways, behind), 2 s of 1 m/s
    cover more than 1 m along the heading (measured: 0.55-1.81 m over 12 headings x 5 seeds,
    1.24-1.81 on these four)."""
    from envs.quadruped.policy import TRAVEL_POLICY_FILE
    from envs.quadruped.walker import Walker

    walker = Walker(LowLevelPolicy.load(TRAVEL_POLICY_FILE))
    assert walker.frame == "quarters"
    for seed, off in enumerate((0.0, np.pi / 4, np.pi / 2, -3 * np.pi / 4)):
        walker.body.stand(np.random.default_rng(seed))
        walker.body.heading = heading = walker.body.yaw() + off
        walker.walk([0.0, 0.0], 20)
        start = walker.body.data.qpos[:2].copy()
        assert not walker.walk([1.0, 0.0], 40)
        moved = walker.body.data.qpos[:2] - start
        assert moved @ np.array([np.cos(heading), np.sin(heading)]) > 1.0


def test_quadruped_v0_makes_from_the_shipped_travel_files():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import safe_gym  # noqa: F401  (registers the ids)
    from envs.quadruped.latent import TRAVEL_LATENT_FILE
    from envs.quadruped.policy import TRAVEL_POLICY_FILE

    env = gym.make("safe_gym/Quadruped-v0", policy=TRAVEL_POLICY_FILE, encoder=TRAVEL_LATENT_FILE)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8,) and env.unwrapped.frame == "quarters"
    heading = env.unwrapped.state[2]
    env.step(np.array([1.0, 0.5]))
    assert env.unwrapped.state[2] == pytest.approx(heading + 0.05, abs=1e-9)


def field_certificate(small_env, tmp_path):
    """A tiny Ham-CA DeepReach certificate of small_env's obstacle, bound to the field (the
    frame of the obstacle whose box holds the robot), and that field env."""
    import warnings

    import safe_gym
    from envs.quadruped.env import FIELD, QuadrupedEnv, failure_margin, obstacle_frame_state
    from reach.deepreach import DeepReachSettings

    dr = DeepReachSettings(width=8, numpoints=32, iterations=2, pretrain_iters=1, counter_end=1)
    cert = safe_gym.compute_certificate(small_env, "ham-ca", safe_gym.DeepReachSolver(dr), work_dir=tmp_path / "w",
                                        progress=False)
    field = QuadrupedEnv(obstacles=FIELD, goal=(14.0, 0.0), policy=small_env.walker.policy,
                         encoder=small_env.encoder)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cert.bind(field, get_state=obstacle_frame_state, failure_margin=failure_margin)
    return cert, field


def test_a_lookahead_on_the_quadruped_predicts_from_its_full_state_through_a_copy(small_env, tmp_path):
    """x_c leaves out the legs: the look-ahead must run what the env itself will run
    (its full state, brute force through a copy), leave the live env alone, and with
    held continuations apply the corner that keeps the worst V highest."""
    import copy

    import safe_gym
    from envs.quadruped.env import obstacle_frame_state

    cert, field = field_certificate(small_env, tmp_path)
    x, action = np.array([-1.5, 0.2, 0.1, 0.6, 0.0, 0.0, 0.0, 0.0]), np.array([1.5, 0.0], np.float32)

    def judged(env):
        s = obstacle_frame_state(env)
        return cert.value_at(cert.clip_to_box(s))

    def held(full, u, periods):
        sim = copy.deepcopy(field)
        sim.reset(options={"full_state": full})
        worst = np.inf
        for _ in range(periods):
            failed = sim.step(u)[4]["failure"]
            worst = min(worst, -np.inf if failed else judged(sim))
        return worst

    for continuations in ("any", "held"):
        filtered = safe_gym.SafetyFilterWrapper(field, cert, threshold=1e9, get_state=obstacle_frame_state,
                                                admit=Lookahead(2, continuations), intervene=SafestHold(),
                                                outside="clip")
        _, info0 = filtered.reset(options={"state": x})
        full = info0["full_state"]
        _, _, _, _, info = filtered.step(action)
        assert info["safety"]["predicted_value"] == pytest.approx(held(full, action, 1))
        corners = np.asarray(cert.learned.control_set, np.float32)  # the four corner commands
        assert len(corners) == 4
        applied = info["safety"]["applied_action"]
        if continuations == "held":
            scores = [held(full, u, 2) for u in corners]
            assert np.array_equal(applied, corners[int(np.argmax(scores))])
        plain = copy.deepcopy(field)  # the live env stepped the applied action from where it was
        plain.reset(options={"full_state": full})
        plain.step(applied)
        np.testing.assert_array_equal(field.full_state, plain.full_state)
    with pytest.raises(ValueError, match="continuations"):
        Lookahead(continuations="some")


def test_a_guarded_filter_applies_the_nearest_candidate_whose_hold_does_not_fall(small_env, tmp_path, monkeypatch):
    """CertificateAction(guard=H): the certificate's action, unless held H periods from the
    live env's full state it falls; then the guard's choice (what the verification rolled out)."""
    import copy

    import safe_gym
    from envs.quadruped.env import obstacle_frame_state
    from envs.quadruped.walker import Walker
    from safe_gym.guard import guarded_action

    cert, field = field_certificate(small_env, tmp_path)
    x = np.array([-1.5, 0.2, 0.1, 0.6, 0.0, 0.0, 0.0, 0.0])
    field.reset(options={"state": x})
    full = field.full_state
    certified = cert.safe_action_at(cert.clip_to_box(obstacle_frame_state(field))).astype(np.float32)
    real_walk = Walker.walk
    monkeypatch.setattr(Walker, "walk", lambda self, c, n: real_walk(self, c, n) or bool(np.allclose(c, certified)))
    corners = np.asarray(cert.learned.control_set, np.float32)
    space = field.action_space
    expected = guarded_action(copy.deepcopy(field), full, certified, corners, 2, space.high - space.low)
    assert not np.allclose(expected, certified)
    for guard, applies in ((0, certified), (2, expected)):
        filtered = safe_gym.SafetyFilterWrapper(field, cert, threshold=1e9, get_state=obstacle_frame_state,
                                                outside="clip", admit=ValueCheck(),
                                                intervene=CertificateAction(guard=guard))
        filtered.reset(options={"full_state": full})
        _, _, _, _, info = filtered.step(np.array([1.5, 0.0], np.float32))
        assert info["safety"]["intervened"]
        np.testing.assert_array_equal(info["safety"]["applied_action"], applies)
        assert info["fell"] == (guard == 0)
    with pytest.raises(ValueError, match="guard"):
        CertificateAction(guard=-1)


def test_prefer_reward_applies_the_safe_hold_that_earns_the_most_reward(small_env, tmp_path):
    """PreferredHold("reward") (look-ahead through env copies): of the holds whose worst V stays at
    the threshold or, below it, at V now, the one whose d periods earn the env the most reward
    (ties to the safer hold); "safest" takes the hold with the highest worst V (brute force)."""
    import copy

    import safe_gym
    from envs.quadruped.env import obstacle_frame_state

    cert, field = field_certificate(small_env, tmp_path)
    candidates = np.array([[0.0, 0.0], [0.5, 0.0], [1.5, 0.0], [1.5, 1.0], [0.0, -1.0]], np.float32)

    def judged(env):
        return cert.value_at(cert.clip_to_box(obstacle_frame_state(env)))

    def held(full, u, periods=2):
        sim = copy.deepcopy(field)
        sim.reset(options={"full_state": full})
        worst, reward = np.inf, 0.0
        for _ in range(periods):
            _, r, _, _, info = sim.step(u)
            worst, reward = min(worst, -np.inf if info["failure"] else judged(sim)), reward + r
        return worst, reward

    field.reset(seed=0, options={"state": np.array([-1.5, 0.3, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0])})
    full, now = field.full_state, judged(field)
    holds = [held(full, u) for u in candidates]
    kept = {k: (reward, worst) for k, (worst, reward) in enumerate(holds) if worst >= now}
    assert len(kept) >= 2
    safest, rewarded = int(np.argmax([w for w, _ in holds])), max(kept, key=kept.__getitem__)
    assert safest != rewarded  # the two rules differ here
    for prefer, k in (("safest", safest), ("reward", rewarded)):
        rule = SafestHold() if prefer == "safest" else PreferredHold(prefer)
        filtered = safe_gym.SafetyFilterWrapper(field, cert, threshold=1e9, get_state=obstacle_frame_state,
                                                admit=Lookahead(2, candidates=candidates), intervene=rule,
                                                outside="clip")
        filtered.reset(options={"full_state": full})
        info = filtered.step(np.array([1.5, 0.0], np.float32))[4]["safety"]
        np.testing.assert_array_equal(info["applied_action"], candidates[k])


def test_reentry_admits_a_hold_that_gets_back_above_the_threshold(small_env, tmp_path):
    """PreferredHold("reward", reentry=N), where the holds at V now or above earn no reward: a hold
    that dips under V now but through the copy gets back to the threshold within N periods
    without failing (in its d periods, or after them under one held candidate) counts as safe
    too, ranked by its d periods' reward (brute force); reentry=0 leaves it out, and so does
    a dip below V = 0."""
    import copy

    import safe_gym
    from envs.quadruped.env import obstacle_frame_state

    cert, field = field_certificate(small_env, tmp_path)
    candidates = np.array([[0.0, 0.0], [0.5, 0.0], [1.5, 0.0], [1.5, 1.0], [0.0, -1.0], [1.5, -1.0]], np.float32)
    depth, periods = 2, 4

    def hold(full, u, n):  # [(V, reward)] of u held n periods (V = -inf once failed), the full state after
        sim, out = copy.deepcopy(field), []
        sim.reset(options={"full_state": full})
        for _ in range(n):
            _, r, _, _, info = sim.step(u)
            failed = info["failure"] or (out and out[-1][0] == -np.inf)
            out.append((-np.inf if failed else cert.value_at(cert.clip_to_box(obstacle_frame_state(sim))), r))
        return out, sim.full_state

    def reaches(path, threshold):  # V >= threshold before any failure
        values = [v for v, _ in path]
        return any(v >= threshold for v in values[:values.index(-np.inf) if -np.inf in values else None])

    field.reset(seed=0, options={"state": np.array([-1.185, 0.484, -0.617, 0.082, 0.0, 0.0, 0.0, 0.0])})
    full = field.full_state
    now = cert.value_at(cert.clip_to_box(obstacle_frame_state(field)))
    first = [hold(full, u, depth) for u in candidates]
    worst = [min(v for v, _ in p) for p, _ in first]
    reward = [sum(r for _, r in p) for p, _ in first]
    dipping = [k for k in range(len(candidates)) if -np.inf < worst[k] < now]
    threshold = now + 0.5 * (max(max(v for v, _ in hold(full, candidates[k], periods)[0]) for k in dipping) - now)
    kept = {k: (reward[k], worst[k]) for k in range(len(candidates)) if worst[k] >= now}
    assert all(r <= 0 for r, _ in kept.values())  # the safe holds earn nothing: reentry looks further
    back = {k: (reward[k], worst[k]) for k, (p, after) in enumerate(first) if k in dipping
            and (reaches(p, threshold) or any(reaches(hold(after, v, periods - depth)[0], threshold)
                                              for v in candidates))}
    agent = candidates[int(np.argmin([p[0][0] for p, _ in first]))]
    for reentry, admitted in ((0, kept), (periods, {**kept, **back})):
        filtered = safe_gym.SafetyFilterWrapper(field, cert, threshold=threshold, get_state=obstacle_frame_state,
                                                admit=Lookahead(depth, candidates=candidates), outside="clip",
                                                intervene=PreferredHold("reward", reentry=reentry))
        filtered.reset(options={"full_state": full})
        info = filtered.step(agent)[4]["safety"]
        assert info["intervened"]
        k = max(admitted, key=admitted.__getitem__)
        np.testing.assert_array_equal(info["applied_action"], candidates[k])
    assert k in back  # the hold reentry admits is the one applied
    # V lowered by a constant changes no comparison but the floor: with the applied hold's dip
    # below V = 0 (the value's own unsafe set) it is refused
    value_at, shift = cert.value_at, worst[k] + 1e-9
    cert.value_at = lambda x: value_at(x) - shift
    try:
        filtered = safe_gym.SafetyFilterWrapper(field, cert, threshold=threshold - shift,
                                                get_state=obstacle_frame_state, outside="clip",
                                                admit=Lookahead(depth, candidates=candidates),
                                                intervene=PreferredHold("reward", reentry=periods))
        filtered.reset(options={"full_state": full})
        info = filtered.step(agent)[4]["safety"]
    finally:
        del cert.value_at
    assert info["intervened"] and not np.array_equal(info["applied_action"], candidates[k])
    for bad in (-1, 1.5, True):
        with pytest.raises((ValueError, TypeError), match="reentry"):
            PreferredHold("reward", reentry=bad)
    for floor, reentry in ((float("nan"), 4), ("low", 4), (0.1, 0)):
        with pytest.raises((ValueError, TypeError), match="floor"):
            PreferredHold("reward", reentry=reentry, floor=floor)
    with pytest.raises(ValueError, match="reentry"):
        PreferredHold("agent", reentry=4)



@pytest.mark.parametrize("objective", ["fvi", "dfvi"])
def test_fvi_and_dfvi_certify_the_quadruped_from_its_recorded_commands(small_env, tmp_path, objective,
                                                                       monkeypatch):
    """Its states cannot be drawn: the Bellman targets come from the visited states' branches
    under the six commands, held for the env's period (the paper's quadruped baselines)."""
    import torch

    import safe_gym
    from reach.deepreach import DeepReachSettings
    from reach.deepreach.bellman import BellmanObjective

    drawn, draw = [], BellmanObjective.draw

    def recorded_draw(self, n, generator, device):
        drawn.append((self.flows.flows.shape[1], self.dt))
        return draw(self, n, generator, device)

    monkeypatch.setattr(BellmanObjective, "draw", recorded_draw)
    dr = DeepReachSettings(width=8, numpoints=32, iterations=4, pretrain_iters=1, counter_end=3, objective=objective)
    cert = safe_gym.compute_certificate(small_env, "ham-ca", safe_gym.DeepReachSolver(dr), work_dir=tmp_path / "w",
                                        verify=False, progress=False)
    assert cert.provenance["deepreach"]["objective"] == objective and cert.method == "ham-ca"
    assert drawn and set(drawn) == {(6, small_env.dt)}  # every iteration after pre-training: six branches
    x = cert.problem.state_box.sample(16, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(cert.value(x)).all()
    assert cert.safe_action(x).shape == (16, 2)  # Ham-CA's corners, learned from the same transitions


def test_mb_certifies_the_quadruped_from_its_recorded_commands(small_env, tmp_path):
    """MB's ensemble fitted to the visited states' branches; the safe policy Ham-CA's corners,
    learned from the same transitions (as the quadruped's Ham-CA certificate's)."""
    import torch

    import safe_gym
    from reach.deepreach import DeepReachSettings
    from reach.ensemble import EnsembleSettings
    from reach.training import FitSettings

    dr = DeepReachSettings(width=8, numpoints=32, iterations=3, pretrain_iters=1, counter_end=2)
    mb = EnsembleSettings(n_models=2, width=8, fit=FitSettings(epochs=1, batch_size=64), disturbance=3.0)
    cert = safe_gym.compute_certificate(small_env, safe_gym.ModelBased(mb), safe_gym.DeepReachSolver(dr),
                                        work_dir=tmp_path / "w", verify=False, progress=False)
    assert cert.method == "mb" and cert.provenance["mb"]["settings"]["n_models"] == 2
    assert cert.provenance["mb"]["settings"]["disturbance"] == 3.0 and "u_samples" in cert.provenance["mb"]
    x = cert.problem.state_box.sample(16, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(cert.value(x)).all()
    corners = {tuple(c) for c in cert.problem.control_box.corners(dtype=torch.float64).tolist()}
    assert {tuple(u) for u in cert.safe_action(x).double().tolist()} <= corners
