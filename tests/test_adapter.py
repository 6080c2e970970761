"""The env contract and the adapter, on a tiny env written here (no state access of ours)."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import safe_gym
from safe_gym.contract import ReadableState, SafetyProblem, Simulator

DT = 0.1


class Cart(gym.Env):
    """A cart on a rail, pushed: x' = v, v' = u. It knows nothing of states set from outside,
    of failure, or of step lengths: what a third-party env looks like."""

    def __init__(self, render_mode=None):
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32)
        self.render_mode = render_mode
        self.pos = self.vel = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.vel = float(self.np_random.uniform(-0.5, 0.5)), 0.0
        return self.obs(), {}

    def step(self, action):
        self.vel += float(np.clip(action, -1, 1)[0]) * DT
        self.pos += self.vel * DT
        return self.obs(), -abs(self.pos), False, False, {}

    def obs(self):
        return np.array([self.pos, self.vel], dtype=np.float32)


def _set(e, x):
    e.pos, e.vel = float(x[0]), float(x[1])
    return e.obs()


def _simulate(x, u, dt):
    vel = x[:, 1] + np.clip(u[:, 0], -1, 1) * dt
    return np.stack([x[:, 0] + vel * dt, vel], axis=1)


SEEN = []


def _margin(x):
    SEEN.append(type(x))
    return 1.0 - np.abs(x[:, 0])


HOOKS = dict(state=lambda e: [e.pos, e.vel], set_state=_set, failure_margin=_margin,
             state_low=[-1.5, -1.0], state_high=[1.5, 1.0], horizon=1.0, dt=DT)


def adapted(**extra):
    return safe_gym.adapt(gym.wrappers.TimeLimit(Cart(), 60), **{**HOOKS, **extra})


def test_an_env_that_describes_nothing_is_told_to_adapt_naming_the_function_called():
    with pytest.raises(ValueError, match=r"compute_certificate: Cart does not describe .*safe_gym\.adapt\(env, "
                                         r"state_low=\.\.\., state_high=\.\.\., failure_margin=\.\.\., horizon="):
        safe_gym.compute_certificate(Cart(), solver=safe_gym.GridSolver((5, 5)), progress=False)
    with pytest.raises(ValueError, match="states no step length: pass dt="):
        safe_gym.adapt(Cart(), **{k: v for k, v in HOOKS.items() if k != "dt"})
    with pytest.raises(ValueError, match="state_low .* must be finite"):
        safe_gym.adapt(Cart(), **{**HOOKS, "state_high": [1.5, -2.0]})
    with pytest.raises(TypeError, match="set_state must be a function"):
        safe_gym.adapt(Cart(), **{**HOOKS, "set_state": None})


def test_the_adapted_env_offers_the_contract_and_is_an_env():
    env = adapted()
    assert env.unwrapped is env
    assert isinstance(env, SafetyProblem) and isinstance(env, ReadableState) and not isinstance(env, Simulator)
    assert isinstance(adapted(simulate=_simulate), Simulator)
    obs, _ = env.reset(seed=0, options={"state": [0.25, -0.5]})
    assert obs.tolist() == pytest.approx([0.25, -0.5]) and env.state.tolist() == [0.25, -0.5]
    check_env(adapted(), skip_render_check=True)


def test_the_failure_margin_sees_numpy_whatever_it_is_given():
    env = adapted()
    SEEN.clear()
    out = env.failure_margin(torch.tensor([[0.5, 0.0], [-2.0, 0.0]], dtype=torch.float32))
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32 and out.tolist() == [0.5, -1.0]
    assert env.failure_margin(np.array([0.25, 0.0])) == 0.75  # one state: a number
    assert SEEN == [np.ndarray, np.ndarray]
    bad = adapted(failure_margin=lambda x: np.zeros(3))
    with pytest.raises(ValueError, match=r"failure_margin\(\) maps \[B, n\] states to \[B\]"):
        bad.failure_margin(np.zeros((2, 2)))


def test_steps_report_failure_by_the_margin_where_the_env_does_not():
    env = adapted()
    env.reset(seed=0, options={"state": [0.95, 1.0]})
    *_, info = env.step(np.array([1.0], dtype=np.float32))
    assert info["failure"] is True and info["cost"] == 1.0 and info["failure_margin"] < 0
    counted = safe_gym.evaluate(adapted(), "random", episodes=3, initial_states=[[0.99, 1.0]] * 3)
    assert counted.rows[0].failures == 3  # evaluate counts them


@pytest.mark.parametrize("simulate", [None, _simulate])
def test_certified_and_filtered_through_the_adapter_alone(simulate):
    extra = {} if simulate is None else {"simulate": _simulate}
    env = adapted(**extra)
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((31, 21)), progress=False, verify=False)
    assert cert.value_at([0.0, 0.0]) > 0.5 and cert.value_at([0.95, 1.0]) < 0  # too fast to stop: unsafe
    with pytest.warns(safe_gym.filters.UnverifiedCertificateWarning):
        filtered = safe_gym.SafetyFilterWrapper(env, cert)
    assert filtered.look.path == ("simulate" if simulate else "copies")
    rng = np.random.default_rng(0)
    starts = [x for x in rng.uniform([-1.5, -1.0], [1.5, 1.0], (400, 2)) if cert.value_at(x) >= 0.1][:20]
    result = safe_gym.evaluate(filtered, "random", episodes=len(starts), initial_states=starts)
    unfiltered, safe = result.rows
    assert safe.failures == 0 and unfiltered.failures > 0


def test_a_registered_adapter_makes_envs_that_need_no_binding_by_hand(tmp_path):
    from stable_baselines3.common.env_util import make_vec_env

    env_id = "test_adapter/Cart-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=lambda **kw: safe_gym.adapt(Cart(**kw), **HOOKS), max_episode_steps=60)
    env = gym.make(env_id)
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((21, 11)), progress=False, verify=False)
    path = cert.save(tmp_path / "cart.cert")
    assert safe_gym.Certificate.load(path, gym.make(env_id)).provenance["env_id"] == env_id
    vec = make_vec_env(env_id, n_envs=2, wrapper_class=lambda e: safe_gym.SafetyFilterWrapper(e, cert, threshold=0.1))
    vec.reset()
    _, _, _, infos = vec.step(np.zeros((2, 1), dtype=np.float32))
    assert all("safety" in i for i in infos)


def test_the_adapted_envs_filter_preset_is_what_the_defaults_apply():
    from safe_gym.filters import CertificateAction, Lookahead, ValueCheck

    env = adapted(filter_preset={"admit": Lookahead(depth=4)})
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((31, 21)), progress=False, verify=False)
    with pytest.warns(safe_gym.filters.UnverifiedCertificateWarning):
        own = safe_gym.SafetyFilterWrapper(env, cert)
        given = safe_gym.SafetyFilterWrapper(env, cert, admit=ValueCheck(), intervene=CertificateAction())
        plain = safe_gym.SafetyFilterWrapper(adapted(), cert)
    assert isinstance(own.admit, Lookahead) and own.admit.depth == 4
    assert own.admit is not env.filter_preset["admit"]  # copied, as rules given to the wrapper are
    assert isinstance(given.admit, ValueCheck)  # rules passed to the wrapper win
    assert plain.admit.depth == Lookahead().depth
    with pytest.raises(ValueError, match="filter_preset is a dict of the filter's rules"):
        adapted(filter_preset={"depth": 4})
