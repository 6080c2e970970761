import math

import gymnasium as gym
import numpy as np
import pytest

import safe_gym
from envs.bicycle import BicycleEnv, simulate
from safe_gym import SafetyFilterWrapper

FAR = [-4.5, 4.5, 0.5, 0.0, 0.0]      # far from the obstacle and slow: safe
DOOMED = [-2.7, 0.0, 4.0, 0.0, 0.0]   # 20 cm away at 4 m/s: inside the tube


def wrapped(cert, **kw):
    return SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), cert, **kw)


def test_passes_actions_through_where_safe(small_certificate):
    env = wrapped(small_certificate)
    env.reset(options={"state": FAR})
    action = np.array([0.5, -0.25], dtype=np.float32)
    _, _, _, _, info = env.step(action)
    s = info["safety"]
    assert s["value"] >= env.threshold and not s["intervened"]
    assert np.array_equal(s["applied_action"], action) and np.array_equal(s["agent_action"], action)


def test_replaces_actions_below_the_threshold(small_certificate):
    env = wrapped(small_certificate, threshold=1e6)  # everything is below
    env.reset(options={"state": FAR})
    state = env.unwrapped.state
    _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["safety"]["intervened"]
    assert np.array_equal(info["safety"]["applied_action"], small_certificate.safe_action_at(state))
    env = wrapped(small_certificate)
    env.reset(options={"state": DOOMED})
    _, _, _, _, info = env.step(np.array([2.0, 0.0], dtype=np.float32))
    assert info["safety"]["value"] < 0 and info["safety"]["intervened"]


def test_outside_the_box_is_unsafe_and_counted(small_certificate):
    env = wrapped(small_certificate)
    env.reset(options={"state": [5.5, 0.0, 1.0, 0.0, 0.0]})  # px 5.5 > the box's 5
    _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert info["safety"]["outside"] and info["safety"]["intervened"]
    passing = safe_gym.SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), small_certificate, outside="pass")
    passing.reset(options={"state": [5.5, 0.0, 1.0, 0.0, 0.0]})
    _, _, _, _, info = passing.step(np.zeros(2, dtype=np.float32))
    assert info["safety"]["outside"] and not info["safety"]["intervened"]
    with pytest.raises(ValueError, match="outside"):
        safe_gym.SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), small_certificate, outside="maybe")


def test_outside_rules_per_dimension(small_certificate):
    cert = small_certificate
    positions_pass = ("pass", "pass", "clip", "clip", "clip")
    fast = np.array([0.0, 0.0, 1.0, 0.0, 0.0])  # read the speed 1 m/s high: the bicycle's own stays in the box
    cases = {  # (state, read with fast) -> (passes at any threshold, judged at its clipped state)
        ((5.5, 0.0, 1.0, 0.0, 0.0), False): (True, False),   # leaves in p_x: passes
        ((0.0, -2.0, 4.5, 0.0, 0.0), True): (False, True),   # leaves in v alone: clipped, V there
        ((5.5, 0.0, 4.5, 0.0, 0.0), True): (True, False),    # in p_x and v: the pass wins
    }
    for (x, shifted), (passes, clipped) in cases.items():
        shift = fast if shifted else 0.0
        env = wrapped(cert, outside=positions_pass, threshold=1e6, get_state=lambda e, s=shift: e.state + s)
        env.reset(options={"state": list(x)})
        _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
        s = info["safety"]
        assert s["outside"] and s["intervened"] == (not passes)
        if clipped:
            assert s["value"] == pytest.approx(cert.value_at(cert.clip_to_box(np.array(x) + shift)))
    strict = wrapped(cert, outside=("unsafe", "clip", "clip", "clip", "clip"), threshold=-1e6)
    strict.reset(options={"state": [5.5, 0.0, 1.0, 0.0, 0.0]})
    _, _, _, _, info = strict.step(np.zeros(2, dtype=np.float32))
    assert info["safety"]["intervened"]  # unsafe in p_x, whatever V at the clipped state
    for bad in (("pass",) * 4, ("pass", "pass", "clip", "clip", "maybe"), None, 5,
                ("pass", None, "clip", "clip", "clip")):
        with pytest.raises(ValueError, match="one per state dimension"):
            wrapped(cert, outside=bad)
    with pytest.raises(ValueError, match="value"):  # a clip in one dimension is still a clip
        wrapped(cert, outside=positions_pass, mode="lookahead")


def test_lookahead_judges_a_predicted_state_by_the_outside_rule(small_certificate):
    x = [4.9, 0.0, 4.0, 0.0, 0.0]  # at the box's face, leaving it at 4 m/s
    for outside, passes in (("unsafe", False), (("pass", "pass", "unsafe", "unsafe", "unsafe"), True)):
        env = wrapped(small_certificate, mode="lookahead", lookahead_depth=1, outside=outside, threshold=1e6)
        env.reset(options={"state": x})
        _, _, _, _, info = env.step(np.array([1.0, 0.0], dtype=np.float32))
        s = info["safety"]
        assert not s["outside"] and s["intervened"] == (not passes)
        assert s["predicted_value"] == (np.inf if passes else -np.inf)
    # braking keeps the bicycle in the box (V < the threshold there); full throttle leaves it, where it passes
    x, brake = np.array([4.8, 0.0, 4.0, 0.0, 0.0]), np.array([-2.0, 0.0], dtype=np.float32)
    leaving = [u for u in small_certificate.candidate_controls
               if not small_certificate.contains_at(simulate(x, u, 0.05))]
    assert small_certificate.contains_at(simulate(x, brake.astype(np.float64), 0.05)) and leaving
    env = wrapped(small_certificate, mode="lookahead", lookahead_depth=1, continuations="held", threshold=1e6,
                  outside=("pass", "pass", "unsafe", "unsafe", "unsafe"))
    env.reset(options={"state": x})
    s = env.step(brake)[4]["safety"]
    assert s["intervened"]
    np.testing.assert_array_equal(s["applied_action"], leaving[0].astype(np.float32))  # a +inf hold is the safest


def test_outside_clip_judges_the_nearest_state_of_the_box(small_certificate):
    cert = small_certificate
    low, high = cert.problem_data["state_low"], cert.problem_data["state_high"]
    x = np.array([low[0] - 0.3, 0.0, 3.0, 0.0, 0.0])  # behind the box, heading for the obstacle
    clipped = cert.clip_to_box(x)
    assert clipped[0] == low[0] and np.array_equal(clipped[1:], x[1:])
    for d in cert.problem_data["periodic_dims"]:  # an angle wraps into the box instead
        y = x.copy()
        y[d] = high[d] + 0.5
        assert cert.clip_to_box(y)[d] == pytest.approx(low[d] + 0.5)
    for threshold in (-1e6, 1e6):
        env = wrapped(cert, outside="clip", threshold=threshold)
        env.reset(options={"state": x})
        _, _, _, _, info = env.step(np.array([2.0, 0.0], dtype=np.float32))
        s = info["safety"]
        assert s["outside"] and s["value"] == pytest.approx(cert.value_at(clipped))
        assert s["intervened"] == (threshold > 0)  # by V at the clipped state, not by being outside
        if s["intervened"]:
            assert np.array_equal(s["applied_action"], cert.safe_action_at(clipped))
    with pytest.raises(ValueError, match="value"):
        wrapped(cert, outside="clip", mode="lookahead")
    for bad in ([np.nan, 0.0, 1.0, 0.0, 0.0], [0.0, 1.0]):  # NaN, wrong length: refused, not clipped
        with pytest.raises(ValueError, match="finite numbers"):
            cert.clip_to_box(bad)


def test_lookahead_predicts_one_control_period(small_certificate):
    env = wrapped(small_certificate, mode="lookahead")
    env.reset(options={"state": FAR})
    action = np.array([1.0, 1.0], dtype=np.float32)
    _, _, _, _, info = env.step(action)
    predicted = simulate(np.array(FAR), action.astype(np.float64), 0.05)
    assert info["safety"]["predicted_value"] == pytest.approx(small_certificate.value_at(predicted))


def test_lookahead_applies_the_candidate_with_the_best_value_ahead(small_certificate):
    env = wrapped(small_certificate, mode="lookahead", threshold=1e9)  # always intervenes
    env.reset(options={"state": FAR})
    _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    ahead = [small_certificate.value_at(simulate(np.array(FAR), u, 0.05))
             for u in small_certificate.candidate_controls]
    assert info["safety"]["intervened"]
    assert np.array_equal(info["safety"]["applied_action"],
                          small_certificate.candidate_controls[int(np.argmax(ahead))].astype(np.float32))


def test_lookahead_depth_two_also_asks_for_a_recoverable_state(small_certificate):
    """Depth 1 checks the predicted state; depth 2 also needs a held candidate that
    keeps V above the threshold one more period (brute force through the equations)."""
    cert, action = small_certificate, np.array([2.0, 0.0], dtype=np.float32)
    state = [-3.776, -0.312, 2.636, -0.067, 0.0]  # accelerating towards the obstacle's edge

    def passes(depth):
        env = wrapped(cert, mode="lookahead", threshold=0.0, lookahead_depth=depth)
        env.reset(options={"state": state})
        return not env.step(action)[4]["safety"]["intervened"]

    ahead = simulate(np.array(state), action.astype(np.float64), 0.05)
    recoverable = max(cert.value_at(simulate(ahead, u, 0.05)) for u in cert.candidate_controls)
    assert cert.value_at(ahead) >= 0 > recoverable
    assert passes(1) and not passes(2)
    with pytest.raises(ValueError, match="lookahead_depth"):
        wrapped(cert, mode="lookahead", lookahead_depth=0)


def test_held_continuations_check_held_candidates_and_apply_the_safest_hold(small_certificate):
    """With held continuations the agent passes when it and then one candidate held for
    d - 1 periods keep V above the threshold; an intervention applies the candidate that,
    held for all d periods, keeps the worst V highest (brute force through the equations)."""
    cert, depth = small_certificate, 3

    def worst_held(x, u, periods):
        worst = np.inf
        for _ in range(periods):
            x = simulate(x, np.asarray(u, np.float64), 0.05)
            worst = min(worst, cert.value_at(x) if cert.contains_at(x) else -np.inf)
        return worst

    def step(state, action, threshold, continuations="held"):
        env = wrapped(cert, mode="lookahead", threshold=threshold, lookahead_depth=depth,
                      continuations=continuations)
        env.reset(options={"state": state})
        return env.step(np.asarray(action, np.float32))[4]["safety"]

    state, action = np.array([-3.776, -0.312, 2.636, -0.067, 0.0]), np.array([2.0, 0.0])
    ahead = simulate(state, action, 0.05)
    passing = min(cert.value_at(ahead), max(worst_held(ahead, u, depth - 1) for u in cert.candidate_controls))
    for threshold in (passing - 1e-3, passing + 1e-3):
        assert step(state, action, threshold)["intervened"] == (threshold > passing)
    state = np.array([-2.421, 0.639, 3.799, -0.338, 0.0])  # fast, past the obstacle's edge: always intervenes
    held = [worst_held(state, u, depth) for u in cert.candidate_controls]
    greedy = [cert.value_at(simulate(state, u, 0.05)) for u in cert.candidate_controls]
    assert int(np.argmax(held)) != int(np.argmax(greedy))  # the two rules differ here
    for continuations, scores in (("held", held), ("any", greedy)):
        info = step(state, action, 1e9, continuations)
        np.testing.assert_array_equal(info["applied_action"],
                                      cert.candidate_controls[int(np.argmax(scores))].astype(np.float32))
    with pytest.raises(ValueError, match="continuations"):
        wrapped(cert, mode="lookahead", continuations="some")


def test_prefer_agent_applies_the_safe_hold_after_which_the_agent_is_least_restricted(small_certificate):
    """prefer="agent": of the candidates whose hold keeps V above the threshold, the one
    after whose hold the agent's action scores best (depth 1: V one period after it, ties to
    the safer hold), where the default applies the safest hold (brute force)."""
    cert, candidates = small_certificate, small_certificate.candidate_controls
    agent = np.array([2.0, 0.0])

    def value(x):
        return cert.value_at(x) if cert.contains_at(x) else -np.inf

    state = np.array([-3.407, -0.182, 1.413, 0.058, 0.444])
    threshold = value(state) - 0.05
    assert value(simulate(state, agent, 0.05)) < threshold  # the agent is refused here
    held = [value(simulate(state, u, 0.05)) for u in candidates]
    after = {k: value(simulate(simulate(state, u, 0.05), agent, 0.05)) for k, u in enumerate(candidates)
             if held[k] >= threshold}
    preferred = max(after, key=lambda k: (after[k], held[k]))
    assert preferred != int(np.argmax(held))  # the two rules differ here
    for prefer, k in (("safest", int(np.argmax(held))), ("agent", preferred)):
        env = wrapped(cert, mode="lookahead", threshold=threshold, lookahead_depth=1, continuations="held",
                      prefer=prefer)
        env.reset(options={"state": state})
        info = env.step(agent.astype(np.float32))[4]["safety"]
        assert info["intervened"]
        np.testing.assert_array_equal(info["applied_action"], candidates[k].astype(np.float32))
    # Deeper, the candidates' scores run recoveries (here some from the hint fail and another
    # succeeds, which moved the hint before): each from the same hint, left as it was.
    env = wrapped(cert, mode="lookahead", threshold=value(state) - 0.3, lookahead_depth=3, continuations="held",
                  prefer="agent")
    env.reset(options={"state": state})
    for hint in range(len(candidates)):
        env._last_recovery = hint
        env._enabling(env._snapshot(state), agent, value(state))
        assert env._last_recovery == hint
    with pytest.raises(ValueError, match="prefer"):
        wrapped(cert, mode="lookahead", continuations="held", prefer="nearest")
    with pytest.raises(ValueError, match="prefer"):
        wrapped(cert, mode="value", prefer="agent")


def test_commit_keeps_an_interventions_candidate_while_its_hold_stays_above_the_threshold(small_certificate):
    """commit=True: on an intervened step after an intervened step, the previous candidate
    again if its d-period hold keeps V above the threshold, else the safest hold (brute force)."""
    cert, depth, candidates = small_certificate, 3, small_certificate.candidate_controls
    state = np.array(FAR)
    threshold = cert.value_at(state) - 0.1  # driving on lowers V: the agent is refused now and then

    def worst_held(x, u):
        worst = np.inf
        for _ in range(depth):
            x = simulate(x, np.asarray(u, np.float64), 0.05)
            worst = min(worst, cert.value_at(x) if cert.contains_at(x) else -np.inf)
        return worst

    env = wrapped(cert, mode="lookahead", threshold=threshold, lookahead_depth=depth, continuations="held",
                  commit=True)
    env.reset(options={"state": state})
    previous, kept, kept_not_safest = None, 0, 0
    for _ in range(40):
        x = env.unwrapped.state.copy()
        s = env.step(np.array([2.0, 0.0], dtype=np.float32))[4]["safety"]
        if not s["intervened"]:
            previous = None
            continue
        held = [worst_held(x, u) for u in candidates]
        if previous is not None and worst_held(x, previous) >= threshold:
            expected, kept = previous, kept + 1
            if not np.array_equal(candidates[int(np.argmax(held))], previous):
                kept_not_safest += 1
                fresh = (x, candidates[int(np.argmax(held))])  # where a new episode would not keep it
        else:
            expected = candidates[int(np.argmax(held))]
        np.testing.assert_array_equal(s["applied_action"], expected.astype(np.float32))
        previous = expected
    assert kept > 0 and kept_not_safest > 0  # the run keeps manoeuvres the greedy rule would have switched
    env.reset(options={"state": fresh[0]})  # a new episode commits to nothing from the last one
    np.testing.assert_array_equal(env.step(np.array([2.0, 0.0], dtype=np.float32))[4]["safety"]["applied_action"],
                                  fresh[1].astype(np.float32))
    for kw in ({"continuations": "any"}, {"mode": "value", "continuations": "held"}):
        with pytest.raises(ValueError, match="commit"):
            wrapped(cert, **{"mode": "lookahead", **kw}, commit=True)


def test_given_candidates_are_the_only_controls_an_intervention_applies(small_certificate):
    cert = small_certificate
    state = np.array([-2.421, 0.639, 3.799, -0.338, 0.0])  # fast, past the obstacle's edge
    mine = np.array([[0.0, 0.0], [-1.0, 0.5]])
    env = wrapped(cert, mode="lookahead", threshold=1e9, candidates=mine)
    env.reset(options={"state": state})
    applied = env.step(np.array([2.0, 0.0], np.float32))[4]["safety"]["applied_action"]
    assert any(np.array_equal(applied, u.astype(np.float32)) for u in mine)
    low, high = env.action_space.low, env.action_space.high
    for bad in (np.zeros((2, 3)), np.zeros((0, 2)), np.array([[np.nan, 0.0]]), np.array([high + 1.0]),
                np.array([low - 1.0])):
        with pytest.raises(ValueError, match="candidates"):
            wrapped(cert, mode="lookahead", candidates=bad)


def test_bad_actions(small_certificate):
    env = wrapped(small_certificate)
    env.reset(options={"state": FAR})
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="outside the action space"):
        env.step(np.array([3.0, 0.0]))
    clipped = wrapped(small_certificate, clip_actions=True)
    clipped.reset(options={"state": FAR})
    _, _, _, _, info = clipped.step(np.array([3.0, 0.0]))
    assert info["safety"]["agent_action"].tolist() == [2.0, 0.0]
    with pytest.raises(ValueError, match="mode must be"):
        wrapped(small_certificate, mode="psychic")


def test_episode_counters_and_penalty(small_certificate):
    env = wrapped(small_certificate, intervention_penalty=0.5, threshold=1e6)
    plain = gym.make("safe_gym/Bicycle-v0")
    env.reset(options={"state": DOOMED})
    plain.reset(options={"state": DOOMED})
    total = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        _, plain_reward, *_ = plain.step(info["safety"]["applied_action"])
        assert reward == pytest.approx(plain_reward - 0.5)
        total += 1
        if terminated or truncated:
            break
    episode = info["safety_episode"]
    assert episode["steps"] == total and episode["interventions"] == total
    assert episode["failures"] == int(info["failure"])


def test_check_env_both(small_certificate):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = wrapped(small_certificate)
    check_env(env, skip_render_check=True)
    sb3_check_env(wrapped(small_certificate), warn=True)


def test_vector_envs(small_certificate):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    make = lambda: wrapped(small_certificate)  # noqa: E731
    for vec in (DummyVecEnv([make, make]), SubprocVecEnv([make, make])):
        vec.reset()
        _, _, _, infos = vec.step(np.zeros((2, 2), dtype=np.float32))
        assert all("safety" in i for i in infos)
        vec.close()
    gvec = gym.vector.SyncVectorEnv([make, make])
    gvec.reset(seed=0)
    _, _, _, _, infos = gvec.step(np.zeros((2, 2), dtype=np.float32))
    assert "safety" in infos


def test_ppo_learns_through_the_filter(small_certificate):
    from stable_baselines3 import PPO

    env = wrapped(small_certificate, intervention_penalty=0.1)
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=128, n_epochs=2, seed=0, verbose=0)
    model.learn(2048)
    assert model.num_timesteps >= 2048


class GoalBicycle(BicycleEnv):
    def compute_reward(self, achieved, desired, info):
        return -np.linalg.norm(np.asarray(achieved) - np.asarray(desired), axis=-1)


def test_goal_env_reward_function_passes_through(small_certificate):
    env = SafetyFilterWrapper(GoalBicycle(), small_certificate)
    assert env.compute_reward([0.0, 0.0], [3.0, 4.0], {}) == pytest.approx(-5.0)


def test_evaluate_side_by_side(small_certificate):
    env = gym.make("safe_gym/Bicycle-v0")
    starts = [DOOMED[:1] + [0.1 * i] + DOOMED[2:] for i in range(3)]
    table = safe_gym.evaluate(env, "goal", episodes=3, certificate=small_certificate, initial_states=starts)
    unfiltered, filtered = table.rows
    assert unfiltered.failures == 3 and filtered.interventions > 0
    assert "unfiltered" in table.to_markdown() and table.to_csv().startswith("label,")
    assert len(__import__("json").loads(table.to_json())) == 2
    calls = []
    table = safe_gym.evaluate(env, lambda obs: calls.append(1) or np.zeros(2, np.float32), episodes=1, seed=3)
    assert len(table.rows) == 1 and len(calls) == table.rows[0].steps
    with pytest.raises(ValueError, match="unknown agent"):
        safe_gym.evaluate(env, "clever", episodes=1)
    with pytest.raises(ValueError, match="at least 1"):
        safe_gym.evaluate(env, "random", episodes=0)
    with pytest.raises(ValueError, match="initial states"):
        safe_gym.evaluate(env, "random", episodes=3, initial_states=starts[:1])
    assert math.isfinite(table.rows[0].mean_return)
