"""A verification's rollouts kept as they finish: resumed after a stop, read back when done,
refused when they belong to another verification."""

import gymnasium as gym
import numpy as np
import pytest

import safe_gym
from safe_gym import verification
from safe_gym.rollout_log import RolloutLog, seconds_in


def test_the_log_keeps_parts_and_refuses_another_fingerprint(tmp_path):
    path = tmp_path / "r.safetensors"
    log = RolloutLog(path, "abc", n_parts=3, every=1e9)
    log.add(0, cost=np.array([1.0, 2.0]), fell=np.array([False, True]))
    assert not path.exists()  # not yet due: written at flush
    log.flush()
    again = RolloutLog(path, "abc", n_parts=3)
    assert list(again.parts) == [0]
    np.testing.assert_array_equal(again.parts[0]["cost"], [1.0, 2.0])
    np.testing.assert_array_equal(again.parts[0]["fell"], [False, True])
    assert seconds_in(path) >= 0.0 and seconds_in(tmp_path / "none") is None
    with pytest.raises(ValueError, match="another verification"):
        RolloutLog(path, "abd", n_parts=3)
    path.write_bytes(b"my notes")  # not a rollouts file: perhaps the user's, refused and kept
    with pytest.raises(ValueError, match="not a rollouts file"):
        RolloutLog(path, "abc", n_parts=3)
    assert path.read_bytes() == b"my notes"
    with pytest.raises(ValueError, match="is a folder"):
        RolloutLog(tmp_path, "abc", n_parts=3)
    with pytest.raises(ValueError, match="is a file"):
        RolloutLog(path / "r.safetensors", "abc", n_parts=3)


class Stopped(Exception):
    """A run stopped from outside (Ctrl-C, a killed job)."""


def _verify(cert, env, seed=0, **options):
    """verify's results for 3,000 samples at epsilon 1e-2, and the verified copy."""
    verified = safe_gym.verify(cert, env, safe_gym.VerifySettings(3000, (1e-2,), seed=seed), **options)
    return verified.verification, verified


def test_a_stopped_verification_resumes_where_it_stopped(small_certificate, tmp_path, monkeypatch):
    env = gym.make("safe_gym/Bicycle-v0")
    cert = small_certificate.bind(env)
    (plain,), _ = _verify(cert, env, progress=False)
    monkeypatch.setattr(verification, "CHUNK", 500)  # six parts
    real, calls, stop_at = verification.rollout_costs, [], [3]

    def stopping(*args, **kwargs):
        calls.append(1)
        if len(calls) == stop_at[0]:
            stop_at[0] = 0
            raise Stopped  # stopped in the third part
        return real(*args, **kwargs)

    path = tmp_path / "rollouts.safetensors"
    monkeypatch.setattr(verification, "rollout_costs", stopping)
    with pytest.raises(Stopped):
        _verify(cert, env, progress=False, checkpoint=path)
    assert sorted(RolloutLog(path, _key(path), 6).parts) == [0, 1]
    calls.clear()
    (resumed,), _ = _verify(cert, env, progress=False, checkpoint=path)
    assert len(calls) == 4  # the four parts left, not six
    assert resumed.delta == pytest.approx(plain.delta, abs=1e-12) and resumed.k == plain.k
    assert resumed.unsafe_samples == plain.unsafe_samples
    calls.clear()
    (read_back,), verified = _verify(cert, env, progress=False, checkpoint=path)
    assert calls == [] and read_back.delta == resumed.delta
    assert verified.provenance["verification"]["seconds"] >= seconds_in(path) > 0
    with pytest.raises(ValueError, match="another verification"):  # other states
        _verify(cert, env, seed=1, progress=False, checkpoint=path)
    from safe_gym.verification import VerifySettings, rollout_samples

    values, costs, hold = rollout_samples(cert, env, VerifySettings(3000), checkpoint=path,
                                          progress=False)  # read back too
    assert calls == [] and len(costs) == 3000
    with pytest.raises(ValueError, match="pass one"):
        _verify(cert, env, samples=(values, costs, hold), checkpoint=path)
    grid = cert.with_policy("grid", nodes=3)  # another policy over the same value
    assert grid.policy_digest() != cert.policy_digest()
    with pytest.raises(ValueError, match="another verification"):
        _verify(grid, env, progress=False, checkpoint=path)


def test_the_policy_digest_survives_saving(small_certificate, tmp_path):
    loaded = safe_gym.Certificate.load(small_certificate.save(tmp_path / "c"))
    assert loaded.policy_digest() == small_certificate.policy_digest()
    loaded.threshold = 0.3  # a verification's result is not the policy
    assert loaded.policy_digest() == small_certificate.policy_digest()


def _key(path):
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return f.metadata()["fingerprint"]
