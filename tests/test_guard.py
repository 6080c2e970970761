"""The fall guard: a short look-ahead through an env copy that overrules a failing command."""

import gymnasium as gym
import numpy as np
import pytest

from safe_gym.guard import check_guard, guarded_action, holds_without_failure


class Line(gym.Env):
    """A point on a line: each step adds the action's first coordinate to it; it fails
    at 1 or beyond. Its full state is the position."""

    action_space = gym.spaces.Box(np.array([-1.0, -1.0], np.float32), np.array([1.0, 1.0], np.float32))
    observation_space = gym.spaces.Box(-10.0, 10.0, (1,))

    def __init__(self):
        self.p = 0.0

    @property
    def full_state(self):
        return np.array([self.p])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p = float((options or {}).get("full_state", [0.0])[0])
        return np.array([self.p], np.float32), {}

    def step(self, action):
        self.p += float(action[0])
        failed = self.p >= 1.0
        return np.array([self.p], np.float32), 0.0, failed, False, {"failure": failed}


CANDIDATES = np.array([[0.5, 0.0], [0.2, 1.0], [0.0, 0.0], [-0.5, 0.0]], np.float32)
SCALE = np.array([2.0, 2.0])


def test_a_hold_that_fails_within_its_periods_is_seen():
    sim = Line()
    assert holds_without_failure(sim, [0.0], np.array([0.3, 0.0]), periods=3)        # 0.9: short of 1
    assert not holds_without_failure(sim, [0.0], np.array([0.3, 0.0]), periods=4)    # 1.2
    assert not holds_without_failure(sim, [0.8], np.array([0.5, 0.0]), periods=1)


def test_the_guard_keeps_a_safe_command_and_replaces_a_failing_one_by_the_nearest_that_holds():
    sim = Line()
    safe = np.array([0.1, 0.0], np.float32)
    np.testing.assert_array_equal(guarded_action(sim, [0.0], safe, CANDIDATES, 2, SCALE), safe)
    # From 0.3, (0.5, 0) held twice reaches 1.3. In L1 over the scale, (0, 0) is 0.25 from it,
    # (-0.5, 0) 0.5 and (0.2, 1) 0.65: the nearest is taken, each of them holding.
    out = guarded_action(sim, [0.3], CANDIDATES[0], CANDIDATES, 2, SCALE)
    np.testing.assert_array_equal(out, [0.0, 0.0])
    out = guarded_action(sim, [0.3], CANDIDATES[0], CANDIDATES[[0, 1, 3]], 2, SCALE)
    np.testing.assert_array_equal(out, [-0.5, 0.0])
    # a nearer candidate that fails too is passed over: from 0.6, (0.2, 1) twice is 1.0
    out = guarded_action(sim, [0.6], CANDIDATES[0], CANDIDATES[[0, 1]], 2, SCALE)
    np.testing.assert_array_equal(out, CANDIDATES[0])  # every candidate fails: the command stays
    out = guarded_action(sim, [0.5], CANDIDATES[0], CANDIDATES[[0, 1, 3]], 2, SCALE)
    np.testing.assert_array_equal(out, [-0.5, 0.0])
    # a command off the candidates is judged too, the candidates nearest it tried first:
    # (0.9, 0.9) from 0.3 reaches 1.2; (0.2, 1) is 0.4 from it, (0.5, 0) 0.65
    out = guarded_action(sim, [0.3], np.array([0.9, 0.9], np.float32), CANDIDATES, 1, SCALE)
    np.testing.assert_array_equal(out, CANDIDATES[1])


def test_the_guard_keeps_the_command_when_every_candidate_fails():
    sim = Line()
    command = np.array([0.5, 0.0], np.float32)
    out = guarded_action(sim, [1.5], command, CANDIDATES, 1, SCALE)  # failed already: every hold fails
    np.testing.assert_array_equal(out, command)


def test_check_guard_refuses_what_it_cannot_run():
    assert check_guard(0, Line(), None) == 0
    assert check_guard(3, Line(), CANDIDATES) == 3
    for bad in (-1, 1.5, True, None, "3"):
        with pytest.raises(ValueError, match="integer"):
            check_guard(bad, Line(), CANDIDATES)
    with pytest.raises(ValueError, match="candidate"):
        check_guard(2, Line(), None)
    with pytest.raises(ValueError, match="full_state"):
        check_guard(2, gym.make("safe_gym/Bicycle-v0"), CANDIDATES)


def test_a_verification_refuses_a_bad_guard_before_anything_runs(small_certificate):
    import torch

    from safe_gym.verification import VerifySettings, verify

    env = gym.make("safe_gym/Bicycle-v0")
    samples = (torch.zeros(10, dtype=torch.float64), torch.ones(10, dtype=torch.float64), 1)
    for bad in (-2, True, "5"):  # refused even when the rollouts were run already
        with pytest.raises((ValueError, TypeError), match="guard"):
            verify(small_certificate, env, VerifySettings(10, (0.5,), 0.5, guard=bad), samples=samples)
    with pytest.raises(ValueError, match="full_state"):
        verify(small_certificate, env, VerifySettings(10, (0.5,), 0.5, guard=2))

