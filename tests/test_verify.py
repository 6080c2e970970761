"""Conformal verification: the bound, the sample counts, delta on a toy with a known value."""

import math

import numpy as np
import pytest
import torch

from reach import Box, ReachProblem
from reach.parallel import Processes, as_executor, run_shards
from reach.verify import epsilon_bound, max_violations, rollout_costs, select_delta, zero_violation_samples


class Drift:
    """x' = -1 + 0.5 u, u in [-1, 1]: the best the controller can do is drift left at 0.5 m/s."""

    state_dim, control_dim, dt = 1, 1, 0.01

    def step(self, x, u):
        return x + self.dt * (-1 + 0.5 * u), self.dt


PROBLEM = ReachProblem(Box((-1.0,), (2.0,)), Box((-1.0,), (1.0,)), lambda x: x[:, 0], horizon=1.0)


def exact_value(x):
    return x[:, 0] - 0.5  # min over the horizon of l under u = +1


def test_sample_counts_and_worked_numbers():
    # METHOD.md 6.3's table (beta = 1e-10).
    assert zero_violation_samples(1e-2, 1e-10) == 2292 and zero_violation_samples(1e-3, 1e-10) == 23015
    assert max_violations(300_000, 1e-2, 1e-10) == 2659 and max_violations(300_000, 1e-3, 1e-10) == 196
    assert max_violations(4806, 1e-2, 1e-10) == 10 and max_violations(48052, 1e-3, 1e-10) == 10
    assert epsilon_bound(2659, 300_000, 1e-10) <= 1e-2 < epsilon_bound(2660, 300_000, 1e-10)
    assert max_violations(2291, 1e-2, 1e-10) == -1 and max_violations(2292, 1e-2, 1e-10) == 0


def test_bound_is_the_binomial_root():
    from scipy.stats import binom

    for k, n in ((0, 5000), (7, 20_000), (196, 300_000)):
        eps = float(epsilon_bound(k, n, 1e-6))
        assert binom.cdf(k, n, eps) == pytest.approx(1e-6, rel=1e-6)


def test_rollouts_give_the_known_cost():
    x = torch.linspace(-1, 2, 301, dtype=torch.float64)[:, None]
    costs = rollout_costs(Drift(), PROBLEM, lambda s, t: torch.ones_like(s), x)
    assert torch.allclose(costs, torch.minimum(exact_value(x), x[:, 0]), atol=1e-12)


@pytest.mark.parametrize("rule", ["joint", "conditional"])
def test_delta_keeps_exactly_k_violations(rule):
    gen = torch.Generator().manual_seed(0)
    x = PROBLEM.state_box.sample(100_000, generator=gen, dtype=torch.float64)
    costs = rollout_costs(Drift(), PROBLEM, lambda s, t: torch.ones_like(s), x).numpy()
    optimistic = exact_value(x).numpy() + 0.2  # calls states up to 0.2 too safe
    res = select_delta(optimistic, costs, 1e-3, 1e-10, rule=rule)
    unsafe = np.sort(optimistic[costs <= 0])[::-1]
    assert res.delta == unsafe[res.k]  # the (k+1)-th largest unsafe value
    in_s = optimistic > res.delta
    assert np.sum(in_s & (costs <= 0)) == res.k
    assert res.epsilon_reached <= 1e-3
    assert res.mu == pytest.approx(100 * np.mean(~in_s))
    if rule == "joint":
        assert res.k == max_violations(100_000, 1e-3, 1e-10) and res.n == 100_000
    else:  # counted in S only: fewer samples, so fewer violations allowed
        assert res.n == int(in_s.sum()) and res.k <= max_violations(100_000, 1e-3, 1e-10)
    # The optimism is found: delta sits near 0.2, where the true value crosses 0.
    assert 0.15 < res.delta < 0.2


def test_exact_value_needs_no_margin():
    x = torch.linspace(-1, 2, 30_001, dtype=torch.float64)[:, None]
    costs = rollout_costs(Drift(), PROBLEM, lambda s, t: torch.ones_like(s), x).numpy()
    res = select_delta(exact_value(x).numpy(), costs, 1e-2, 1e-10)
    assert -0.02 < res.delta <= 0  # every violation has V <= 0
    assert res.mu == pytest.approx(50.0, abs=1.0)  # {x <= 0.5} is half of [-1, 2]


def test_too_few_samples_certify_nothing_and_bad_input_raises():
    res = select_delta(np.ones(100), -np.ones(100), 1e-3, 1e-10)
    assert res.delta == math.inf and res.mu == 100.0
    safe = select_delta(np.ones(30_000), np.ones(30_000), 1e-3, 1e-10)  # no violations at all
    assert safe.delta == -math.inf and safe.mu == 0.0
    with pytest.raises(ValueError, match="rule"):
        select_delta(np.ones(3), np.ones(3), 1e-3, 1e-10, rule="both")
    with pytest.raises(ValueError, match="finite"):
        select_delta(np.array([np.nan]), np.ones(1), 1e-3, 1e-10)
    with pytest.raises(ValueError, match="epsilon"):
        max_violations(100, 0.0, 1e-10)


def test_verify_returns_a_verified_copy(small_certificate, tmp_path):
    import gymnasium as gym

    import safe_gym
    from safe_gym import VerifySettings

    env = gym.make("safe_gym/Bicycle-v0")
    cert = safe_gym.Certificate.load(small_certificate.save(tmp_path / "c"), env=env)
    before = (cert.threshold, cert.epsilon, cert.provenance["verification"])
    verified = safe_gym.verify(cert, env, VerifySettings(n_samples=3000, epsilons=(1e-2,)), progress=False)
    (r,) = verified.verification
    assert (cert.threshold, cert.epsilon, cert.provenance["verification"]) == before  # untouched
    assert r.n == 3000 and r.k == max_violations(3000, 1e-2, 1e-10) and r.unsafe_samples > r.k
    assert verified.threshold == r.delta and verified.epsilon == 1e-2 and verified.beta == 1e-10
    assert math.isfinite(r.delta) and 0 < r.mu < 100
    # Rollouts from states the grid calls safe mostly stay safe: delta sits near 0.
    assert -0.5 < r.delta < 1.0
    assert verified.value_at(env.unwrapped.state) == cert.value_at(env.unwrapped.state)  # bound like cert
    verified.save(tmp_path / "verified")
    loaded = safe_gym.Certificate.load(tmp_path / "verified", env=env)
    assert loaded.threshold == r.delta and loaded.verification == verified.verification
    assert safe_gym.SafetyFilterWrapper(env, loaded).threshold == r.delta  # the filter's default
    for bad in (dict(rule="both"), dict(epsilons=(0.0,)), dict(hold="never")):  # refused before any rollout
        with pytest.raises(ValueError):
            safe_gym.verify(cert, env, VerifySettings(n_samples=10, **bad), progress=False)
    with pytest.raises(TypeError, match="VerifySettings"):
        safe_gym.verify(cert, env, {"n_samples": 10})
    # verified again from the same rollouts: the same delta, the rollouts' time recorded
    from safe_gym.verification import FALLS, VerifySettings, rollout_samples

    values, costs, hold_steps = rollout_samples(cert, env, VerifySettings(3000), falls=FALLS, progress=False)
    assert torch.equal(costs["violation"], costs["margin"])  # no falls in a closed-form black box
    with pytest.raises(TypeError, match="VerifySettings"):
        rollout_samples(cert, env, 3000)  # the count alone, as before: refused by name
    settings = VerifySettings(3000, (1e-2,))
    again = safe_gym.verify(cert, env, settings, samples=(values, costs["margin"], hold_steps), rollout_seconds=12.5)
    assert again.verification == verified.verification
    assert again.provenance["verification"]["seconds"] >= 12.5
    with pytest.raises(ValueError, match="n_samples"):
        safe_gym.verify(cert, env, VerifySettings(2000, (1e-2,)), samples=(values, costs["margin"], hold_steps))


def test_verify_leaves_an_unbound_certificate_unbound_and_its_provenance_its_own(small_certificate, tmp_path):
    import gymnasium as gym

    import safe_gym

    env = gym.make("safe_gym/Bicycle-v0")
    loaded = safe_gym.Certificate.load(small_certificate.save(tmp_path / "c"))  # not bound to any env
    verified = safe_gym.verify(loaded, env, safe_gym.VerifySettings(3000, (1e-2,)), progress=False)
    assert loaded.policy is None and loaded.binding is None  # the rollouts bound the copy, not it
    assert verified.is_bound_to(env)
    verified.provenance["env_kwargs"]["note"] = "mine"
    assert "note" not in loaded.provenance["env_kwargs"]


def test_paper_hold_reevaluates_at_the_time_to_go(small_certificate, monkeypatch):
    """hold="paper": the safe action every 2.5 ms (in black-box steps) from V at the elapsed time;
    "control_period": once per env step, always at t = 0; a quadruped-type env refuses "paper"."""
    import gymnasium as gym

    from safe_gym.verification import PAPER_PERIOD, VerifySettings, rollout_samples

    env = gym.make("safe_gym/Bicycle-v0")
    cert = small_certificate.bind(env)
    inner, calls = cert.policy, []

    def recording(x, t=0.0):
        calls.append(t)
        return inner(x)  # the tiny grid holds t = 0 only; what matters here is the t asked for

    cert.binding.policy = recording
    at_zero = cert.value_function.value
    monkeypatch.setattr(cert.value_function, "value", lambda x, t=0.0: at_zero(x))  # pretend it has time
    box_dt = cert.binding.box.dt
    for hold, period in (("paper", PAPER_PERIOD), ("control_period", env.unwrapped.dt)):
        calls.clear()
        _, costs, hold_steps = rollout_samples(cert, env, VerifySettings(50, hold=hold), progress=False)
        assert hold_steps == max(1, round(period / box_dt)) and costs.shape == (50,)
        expected = [k * hold_steps * box_dt for k in range(len(calls))]
        assert len(calls) == math.ceil(round(cert.problem.horizon / box_dt) / hold_steps)
        if hold == "paper":
            assert calls == pytest.approx(expected)
        else:
            assert set(calls) == {0.0}
    monkeypatch.undo()
    cert.binding.policy = inner  # the tiny grid's value holds t = 0 only: refused before any rollout
    with pytest.raises(ValueError, match="every time of the horizon"):
        rollout_samples(cert, env, VerifySettings(5, hold="paper"), progress=False)
    env.unwrapped.partial_state = True
    with pytest.raises(ValueError, match="closed-form"):
        rollout_samples(cert, env, VerifySettings(5, hold="paper"), progress=False)


def test_processes_give_the_rollouts_of_this_process_bit_for_bit(small_certificate, monkeypatch):
    """backend="processes" (compute_certificate's own verification): the same shards in two
    forked workers, so the same delta and mu to the bit; a shard that fails fails the call."""
    import gymnasium as gym

    import safe_gym

    monkeypatch.setattr(safe_gym.verification, "SHARD", 2500)  # four shards for two workers
    env = gym.make("safe_gym/Bicycle-v0")
    settings = safe_gym.VerifySettings(n_samples=10_000, epsilons=(1e-2,), beta=1e-2)
    here = safe_gym.verify(small_certificate, env, settings, progress=False)
    there = safe_gym.verify(small_certificate, env, settings, progress=False, backend="processes")
    assert [(r.delta, r.mu, r.k) for r in here.verification] == [(r.delta, r.mu, r.k) for r in there.verification]
    assert np.isfinite(here.threshold) and here.threshold == there.threshold
    assert run_shards_of(Processes(workers=2), [(1,), (2,), (3,)]) == [2, 4, 6]
    with pytest.raises(ZeroDivisionError):
        run_shards_of(Processes(workers=2), [(1,), (0,), (3,)], inverse=True)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="workers must be a positive integer"):
            Processes(workers=bad)
    assert as_executor("processes") == Processes(workers=2)


def _double(x):
    return 2 * x


def _inverse(x):
    return 1 / x


def run_shards_of(executor, shards, inverse=False):
    out = dict(run_shards(executor, _inverse if inverse else _double, shards))
    return [out[i] for i in range(len(shards))]
