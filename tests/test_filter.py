import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import safe_gym
from envs.bicycle import BicycleEnv, simulate
from safe_gym import SafetyFilterWrapper
from safe_gym.filters import (
    UNVERIFIED_MARGIN,
    CertificateAction,
    InterventionPenalty,
    KeepsMoving,
    Lookahead,
    NearestAdmissible,
    OutsideBox,
    PreferredHold,
    SafestHold,
    UnverifiedCertificateWarning,
    ValueCheck,
)

FAR = [-4.5, 4.5, 0.5, 0.0, 0.0]      # far from the obstacle and slow: safe
DOOMED = [-2.7, 0.0, 4.0, 0.0, 0.0]   # 20 cm away at 4 m/s: inside the tube
VALUE = {"admit": ValueCheck(), "intervene": CertificateAction()}  # the paper's rule


def wrapped(cert, **kw):
    """The bicycle without its id, so without its preset: the rules any env gets by default."""
    return SafetyFilterWrapper(gym.wrappers.TimeLimit(BicycleEnv(), 200), cert, **kw)


def v_at(cert, x):
    return cert.value_at(x) if cert.contains_at(x) else -np.inf


def worst_held(cert, x, u, periods):
    worst = np.inf
    for _ in range(periods):
        x = simulate(x, np.asarray(u, np.float64), 0.05)
        worst = min(worst, v_at(cert, x))
    return worst


def test_defaults_are_a_look_ahead_at_the_verified_threshold(small_certificate):
    cert = small_certificate
    assert cert.epsilon == 1e-3  # compute verifies, with the env's verify_samples
    assert cert.provenance["verification"]["n_samples"] == BicycleEnv.verify_samples
    env = wrapped(cert)
    assert env.threshold == cert.threshold
    assert isinstance(env.admit, Lookahead) and env.admit.depth == 2 and isinstance(env.intervene, NearestAdmissible)
    env.reset(options={"state": FAR})
    action = np.array([0.5, -0.25], dtype=np.float32)
    s = env.step(action)[4]["safety"]
    assert s["value"] >= env.threshold and not s["intervened"]
    assert np.array_equal(s["applied_action"], action) and np.array_equal(s["agent_action"], action)
    assert s["predicted_value"] == pytest.approx(cert.value_at(simulate(np.array(FAR), action.astype(float), 0.05)))
    env.reset(options={"state": DOOMED})
    s = env.step(np.array([2.0, 0.0], dtype=np.float32))[4]["safety"]
    assert s["value"] < 0 and s["intervened"]


def test_an_unverified_certificate_is_warned_about_and_gets_the_margin(bicycle):
    cert = safe_gym.compute_certificate(bicycle, solver=safe_gym.GridSolver((7, 7, 5, 7, 5)), verify=False,
                                        progress=False)
    assert cert.epsilon is None and cert.threshold == 0.0
    with pytest.warns(UnverifiedCertificateWarning, match="not verified"):
        env = SafetyFilterWrapper(bicycle, cert)
    assert env.threshold == UNVERIFIED_MARGIN
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a threshold the user gives is theirs: no warning
        assert SafetyFilterWrapper(bicycle, cert, threshold=0.2).threshold == 0.2


def test_bad_thresholds_certificates_and_rules(small_certificate):
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="threshold"):
            wrapped(small_certificate, threshold=bad)
    for bad in ("high", None.__class__, True):
        with pytest.raises(TypeError, match="threshold"):
            wrapped(small_certificate, threshold=bad)
    with pytest.raises(TypeError, match="Certificate"):
        SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), None)
    saved = small_certificate.threshold
    small_certificate.threshold = math.nan  # a NaN from a certificate file switches nothing off either
    try:
        with pytest.raises(ValueError, match="threshold"):
            wrapped(small_certificate)
    finally:
        small_certificate.threshold = saved
    with pytest.raises(ValueError, match="Lookahead"):
        wrapped(small_certificate, admit=ValueCheck(), intervene=NearestAdmissible())
    for make in (lambda: ValueCheck(margin=-1), lambda: ValueCheck(margin=math.nan), lambda: Lookahead(depth=0),
                 lambda: Lookahead(depth=1.5), lambda: Lookahead(continuations="some"),
                 lambda: NearestAdmissible(per_axis=1), lambda: NearestAdmissible(refine=-1),
                 lambda: CertificateAction(guard=-1), lambda: PreferredHold("nearest"),
                 lambda: PreferredHold("agent", reentry=3), lambda: PreferredHold("reward", floor=0.1),
                 lambda: PreferredHold("reward", reentry=2, floor=math.nan)):
        with pytest.raises(ValueError):
            make()
    with pytest.raises(ValueError, match="commit"):
        wrapped(small_certificate, admit=Lookahead(continuations="any"), intervene=SafestHold(commit=True))
    with pytest.raises(ValueError, match="held"):
        wrapped(small_certificate, admit=Lookahead(continuations="any"), intervene=PreferredHold("agent"))
    with pytest.raises(ValueError, match="full_state"):  # the bicycle's state is its whole state
        wrapped(small_certificate, admit=Lookahead(), intervene=PreferredHold("reward"))
    with pytest.raises(ValueError, match="full_state"):
        wrapped(small_certificate, **{**VALUE, "intervene": CertificateAction(guard=3)})


def test_value_check_replaces_actions_below_the_threshold(small_certificate):
    env = wrapped(small_certificate, threshold=1e6, **VALUE)  # everything is below
    env.reset(options={"state": FAR})
    state = env.unwrapped.state
    s = env.step(np.zeros(2, dtype=np.float32))[4]["safety"]
    assert s["intervened"] and s["predicted_value"] is None
    assert np.array_equal(s["applied_action"], small_certificate.safe_action_at(state))
    margin = wrapped(small_certificate, threshold=0.0, admit=ValueCheck(margin=1e6), intervene=CertificateAction())
    margin.reset(options={"state": FAR})
    assert margin.step(np.zeros(2, dtype=np.float32))[4]["safety"]["intervened"]  # the margin counts on top


def test_nearest_admissible_is_the_admissible_action_nearest_to_the_agents(small_certificate):
    """Brute force through the equations, depth 1: the applied action keeps V ahead at the
    threshold, no grid control that does (5 per axis, and the agent's own value on each axis)
    is nearer the agent's than the grid's nearest, and the applied one lies on the segment
    from the agent's action to it, nearer."""
    cert = small_certificate
    state, agent = np.array([-3.3, -0.6, 2.0, 0.1, 0.0]), np.array([2.0, 0.3])
    threshold = v_at(cert, simulate(state, agent, 0.05)) + 0.02  # the agent is refused by 2 cm
    axes = [np.union1d(np.linspace(-2, 2, 5), [a]) for a in agent.astype(np.float32).astype(np.float64)]
    grid = np.array([[a, w] for a in axes[0] for w in axes[1]])
    ok = [u for u in grid if v_at(cert, simulate(state, u, 0.05)) >= threshold]
    assert ok and len(ok) < len(grid)
    nearest = min(ok, key=lambda u: np.linalg.norm((u - agent) / 4.0))
    env = wrapped(cert, threshold=threshold, admit=Lookahead(depth=1))
    env.reset(options={"state": state})
    s = env.step(agent.astype(np.float32))[4]["safety"]
    applied = s["applied_action"].astype(np.float64)
    assert s["intervened"] and v_at(cert, simulate(state, applied, 0.05)) >= threshold - 1e-6
    assert np.linalg.norm((applied - agent) / 4) <= np.linalg.norm((nearest - agent) / 4) + 1e-6
    t = (applied - agent) @ (nearest - agent) / ((nearest - agent) @ (nearest - agent))
    np.testing.assert_allclose(applied, agent + t * (nearest - agent), atol=1e-6)  # on the segment
    unrefined = wrapped(cert, threshold=threshold, admit=Lookahead(depth=1), intervene=NearestAdmissible(refine=0))
    unrefined.reset(options={"state": state})
    np.testing.assert_array_equal(unrefined.step(agent.astype(np.float32))[4]["safety"]["applied_action"],
                                  nearest.astype(np.float32))


def test_nearest_admissible_falls_back_to_the_certificates_action(small_certificate):
    env = wrapped(small_certificate, threshold=1e9)  # nothing is admissible
    env.reset(options={"state": FAR})
    s = env.step(np.zeros(2, dtype=np.float32))[4]["safety"]
    assert s["intervened"]
    np.testing.assert_array_equal(s["applied_action"], small_certificate.safe_action_at(np.array(FAR)))


def test_nearest_admissible_breaks_ties_towards_the_side_it_took(small_certificate):
    """Two admissible candidates equally far from the agent's: the first in order on a fresh
    episode, and the one nearest the last applied control after that."""
    cert = small_certificate
    state, agent = np.array(FAR), np.array([0.0, 0.0])
    left, right = np.array([0.0, 1.0]), np.array([0.0, -1.0])
    threshold = v_at(cert, simulate(state, agent, 0.05)) + 1e-3
    assert min(v_at(cert, simulate(state, u, 0.05)) for u in (left, right)) < threshold  # not both admissible
    rule = NearestAdmissible(candidates=[right, left, [2.0, 1.0]], refine=0)
    env = wrapped(cert, threshold=-1e9, admit=Lookahead(depth=1), intervene=rule)
    look, moment = env.look, None
    from safe_gym.filters.foresight import Moment
    moment = Moment(state, state, cert.value_at(state), state, agent.astype(np.float32))
    env.reset()
    assert np.array_equal(env.intervene.action(look, moment), right)  # the first of the tie
    env.intervene._last = np.array([0.0, 2.0])  # it took the left side before
    assert np.array_equal(env.intervene.action(look, moment), left)
    env.reset()
    assert np.array_equal(env.intervene.action(look, moment), right)  # a new episode forgets the side


def test_first_admitted_is_the_first_action_the_score_admits(small_certificate):
    """Lookahead.first_admitted (one prediction for the batch's first period) finds the first
    action that ``score`` admits, at depths 1-3, held and any continuations, in any order."""
    from safe_gym.filters.foresight import Moment

    cert = small_certificate
    state = np.array([-3.3, -0.6, 2.0, 0.1, 0.0])  # heading for the obstacle's edge
    actions = np.array([[a, w] for a in (-2.0, 0.0, 2.0) for w in (-2.0, 0.5, 2.0)])
    moment = Moment(state, state, cert.value_at(state), state, actions[0])
    ahead = [v_at(cert, simulate(state, a, 0.05)) for a in actions]
    mixed = 0
    for depth, continuations in ((1, "held"), (2, "held"), (3, "held"), (2, "any")):
        for threshold in np.quantile(ahead, [0.3, 0.6]):  # some actions admitted, some not
            env = wrapped(cert, threshold=threshold, admit=Lookahead(depth, continuations))
            env.reset(options={"state": state})
            for order in (actions, actions[::-1]):
                want = [env.admit.score(env.look, moment, a)[0] >= env.admit.bar(env.look) for a in order]
                got = env.admit.first_admitted(env.look, moment, order)
                assert got == (want.index(True) if any(want) else None)
                mixed += any(want) and not want[0]
    assert mixed >= 4  # cases where the first admitted is not the first action


def test_outside_the_box_is_unsafe_and_counted(small_certificate):
    env = wrapped(small_certificate)
    env.reset(options={"state": [5.5, 0.0, 1.0, 0.0, 0.0]})  # px 5.5 > the box's 5
    s = env.step(np.zeros(2, dtype=np.float32))[4]["safety"]
    assert s["outside"] and s["intervened"]
    passing = wrapped(small_certificate, outside="pass")
    passing.reset(options={"state": [5.5, 0.0, 1.0, 0.0, 0.0]})
    s = passing.step(np.zeros(2, dtype=np.float32))[4]["safety"]
    assert s["outside"] and not s["intervened"]
    with pytest.raises(ValueError, match="outside"):
        wrapped(small_certificate, outside="maybe")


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
        env = wrapped(cert, outside=OutsideBox(positions_pass), threshold=1e6,
                      get_state=lambda e, s=shift: e.state + s, **VALUE)
        env.reset(options={"state": list(x)})
        s = env.step(np.zeros(2, dtype=np.float32))[4]["safety"]
        assert s["outside"] and s["intervened"] == (not passes)
        if clipped:
            assert s["value"] == pytest.approx(cert.value_at(cert.clip_to_box(np.array(x) + shift)))
    strict = wrapped(cert, outside=("unsafe", "clip", "clip", "clip", "clip"), threshold=-1e6, **VALUE)
    strict.reset(options={"state": [5.5, 0.0, 1.0, 0.0, 0.0]})
    assert strict.step(np.zeros(2, dtype=np.float32))[4]["safety"]["intervened"]  # unsafe in p_x
    for bad in (("pass",) * 4, ("pass", "pass", "clip", "clip", "maybe"), 5, ("pass", None, "clip", "clip", "clip")):
        with pytest.raises(ValueError, match="one per state dimension"):
            wrapped(cert, outside=bad, **VALUE)
    with pytest.raises(ValueError, match="clip"):  # a clip in one dimension is still a clip
        wrapped(cert, outside=positions_pass)


def test_lookahead_judges_a_predicted_state_by_the_outside_rule(small_certificate):
    x = [4.9, 0.0, 4.0, 0.0, 0.0]  # at the box's face, leaving it at 4 m/s
    for outside, passes in (("unsafe", False), (("pass", "pass", "unsafe", "unsafe", "unsafe"), True)):
        env = wrapped(small_certificate, admit=Lookahead(depth=1), intervene=SafestHold(), outside=outside,
                      threshold=1e6)
        env.reset(options={"state": x})
        s = env.step(np.array([1.0, 0.0], dtype=np.float32))[4]["safety"]
        assert not s["outside"] and s["intervened"] == (not passes)
        assert s["predicted_value"] == (np.inf if passes else -np.inf)
    # braking keeps the bicycle in the box (V < the threshold there); full throttle leaves it, where it passes
    x, brake = np.array([4.8, 0.0, 4.0, 0.0, 0.0]), np.array([-2.0, 0.0], dtype=np.float32)
    leaving = [u for u in small_certificate.candidate_controls
               if not small_certificate.contains_at(simulate(x, u, 0.05))]
    assert small_certificate.contains_at(simulate(x, brake.astype(np.float64), 0.05)) and leaving
    env = wrapped(small_certificate, admit=Lookahead(depth=1), intervene=SafestHold(), threshold=1e6,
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
        env = wrapped(cert, outside="clip", threshold=threshold, **VALUE)
        env.reset(options={"state": x})
        s = env.step(np.array([2.0, 0.0], dtype=np.float32))[4]["safety"]
        assert s["outside"] and s["value"] == pytest.approx(cert.value_at(clipped))
        assert s["intervened"] == (threshold > 0)  # by V at the clipped state, not by being outside
        if s["intervened"]:
            assert np.array_equal(s["applied_action"], cert.safe_action_at(clipped))
    for bad in ([np.nan, 0.0, 1.0, 0.0, 0.0], [0.0, 1.0]):  # NaN, wrong length: refused, not clipped
        with pytest.raises(ValueError, match="finite numbers"):
            cert.clip_to_box(bad)


def test_safest_hold_with_any_continuations_is_the_best_value_ahead(small_certificate):
    env = wrapped(small_certificate, admit=Lookahead(depth=1, continuations="any"), intervene=SafestHold(),
                  threshold=1e9)
    env.reset(options={"state": FAR})
    s = env.step(np.zeros(2, dtype=np.float32))[4]["safety"]
    ahead = [v_at(small_certificate, simulate(np.array(FAR), u, 0.05)) for u in small_certificate.candidate_controls]
    assert s["intervened"]
    assert np.array_equal(s["applied_action"],
                          small_certificate.candidate_controls[int(np.argmax(ahead))].astype(np.float32))


def test_depth_two_also_asks_for_a_recoverable_state(small_certificate):
    """Depth 1 checks the predicted state; depth 2 also needs a candidate that keeps V at the
    threshold one more period (brute force through the equations)."""
    cert, action = small_certificate, np.array([2.0, 0.0], dtype=np.float32)
    state = np.array([-3.776, -0.312, 2.636, -0.067, 0.0])  # accelerating towards the obstacle's edge
    ahead = simulate(state, action.astype(np.float64), 0.05)
    recoverable = max(v_at(cert, simulate(ahead, u, 0.05)) for u in cert.candidate_controls)
    threshold = (v_at(cert, ahead) + recoverable) / 2  # between the two
    for continuations in ("held", "any"):
        def passes(depth, c=continuations):
            env = wrapped(cert, admit=Lookahead(depth, c), threshold=threshold)
            env.reset(options={"state": state})
            return not env.step(action)[4]["safety"]["intervened"]
        assert v_at(cert, ahead) >= threshold > recoverable
        assert passes(1) and not passes(2)


def test_held_continuations_check_held_candidates_and_apply_the_safest_hold(small_certificate):
    """The agent passes when it and then one candidate held d - 1 periods keep V at the
    threshold; SafestHold applies the candidate that, held all d periods, keeps the worst V
    highest; with "any" continuations the one with the best look-ahead score (brute force)."""
    cert, depth = small_certificate, 3

    def step(state, action, threshold, continuations="held"):
        env = wrapped(cert, admit=Lookahead(depth, continuations), intervene=SafestHold(), threshold=threshold)
        env.reset(options={"state": state})
        return env.step(np.asarray(action, np.float32))[4]["safety"]

    state, action = np.array([-3.776, -0.312, 2.636, -0.067, 0.0]), np.array([2.0, 0.0])
    ahead = simulate(state, action, 0.05)
    passing = min(v_at(cert, ahead), max(worst_held(cert, ahead, u, depth - 1) for u in cert.candidate_controls))
    for threshold in (passing - 1e-3, passing + 1e-3):
        assert step(state, action, threshold)["intervened"] == (threshold > passing)
    state = np.array([-2.421, 0.639, 3.799, -0.338, 0.0])  # fast, past the obstacle's edge: always intervenes
    held = [worst_held(cert, state, u, depth) for u in cert.candidate_controls]
    greedy = [v_at(cert, simulate(state, u, 0.05)) for u in cert.candidate_controls]
    assert int(np.argmax(held)) != int(np.argmax(greedy))  # the two rules differ here
    s = step(state, action, 1e9)
    np.testing.assert_array_equal(s["applied_action"], cert.candidate_controls[int(np.argmax(held))].astype(np.float32))


def test_prefer_agent_applies_the_safe_hold_after_which_the_agent_is_least_restricted(small_certificate):
    """PreferredHold("agent"): of the candidates whose hold keeps V at the threshold, the one
    after whose hold the agent's action scores best (depth 1: V one period after it, ties to
    the safer hold), where SafestHold applies the safest hold (brute force)."""
    cert, candidates = small_certificate, small_certificate.candidate_controls
    agent = np.array([2.0, 0.0])
    state = np.array([-3.407, -0.182, 1.413, 0.058, 0.444])
    threshold = v_at(cert, state) - 0.05
    assert v_at(cert, simulate(state, agent, 0.05)) < threshold  # the agent is refused here
    held = [v_at(cert, simulate(state, u, 0.05)) for u in candidates]
    after = {k: v_at(cert, simulate(simulate(state, u, 0.05), agent, 0.05)) for k, u in enumerate(candidates)
             if held[k] >= threshold}
    preferred = max(after, key=lambda k: (after[k], held[k]))
    assert preferred != int(np.argmax(held))  # the two rules differ here
    for rule, k in ((SafestHold(), int(np.argmax(held))), (PreferredHold("agent"), preferred)):
        env = wrapped(cert, admit=Lookahead(depth=1), intervene=rule, threshold=threshold)
        env.reset(options={"state": state})
        s = env.step(agent.astype(np.float32))[4]["safety"]
        assert s["intervened"]
        np.testing.assert_array_equal(s["applied_action"], candidates[k].astype(np.float32))
    # Deeper, the candidates' scores run recoveries: each from the same hint, left as it was.
    env = wrapped(cert, admit=Lookahead(depth=3), intervene=PreferredHold("agent"), threshold=v_at(cert, state) - 0.3)
    env.reset(options={"state": state})
    from safe_gym.filters.foresight import Moment
    moment = Moment(state, state, v_at(cert, state), state, agent)
    for hint in range(len(candidates)):
        env.look.hint = hint
        env.intervene.preferred(env.look, moment)
        assert env.look.hint == hint


def test_commit_keeps_an_interventions_candidate_while_its_hold_stays_above_the_threshold(small_certificate):
    """SafestHold(commit=True): on an intervened step after an intervened step, the previous
    candidate again if its d-period hold keeps V at the threshold, else the safest hold."""
    cert, depth, candidates = small_certificate, 3, small_certificate.candidate_controls
    state = np.array(FAR)
    threshold = cert.value_at(state) - 0.1  # driving on lowers V: the agent is refused now and then
    env = wrapped(cert, admit=Lookahead(depth), intervene=SafestHold(commit=True), threshold=threshold)
    env.reset(options={"state": state})
    previous, kept, kept_not_safest = None, 0, 0
    for _ in range(40):
        x = env.unwrapped.state.copy()
        s = env.step(np.array([2.0, 0.0], dtype=np.float32))[4]["safety"]
        if not s["intervened"]:
            previous = None
            continue
        held = [worst_held(cert, x, u, depth) for u in candidates]
        if previous is not None and worst_held(cert, x, previous, depth) >= threshold:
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


def test_given_candidates_are_the_only_controls_a_hold_applies(small_certificate):
    cert = small_certificate
    state = np.array([-2.421, 0.639, 3.799, -0.338, 0.0])  # fast, past the obstacle's edge
    mine = np.array([[0.0, 0.0], [-1.0, 0.5]])
    env = wrapped(cert, admit=Lookahead(candidates=mine), intervene=SafestHold(), threshold=1e9)
    env.reset(options={"state": state})
    applied = env.step(np.array([2.0, 0.0], np.float32))[4]["safety"]["applied_action"]
    assert any(np.array_equal(applied, u.astype(np.float32)) for u in mine)
    low, high = env.action_space.low, env.action_space.high
    for bad in (np.zeros((2, 3)), np.zeros((0, 2)), np.array([[np.nan, 0.0]]), np.array([high + 1.0]),
                np.array([low - 1.0])):
        with pytest.raises(ValueError, match="candidates"):
            wrapped(cert, admit=Lookahead(candidates=bad))
        with pytest.raises(ValueError, match="candidates"):
            wrapped(cert, intervene=NearestAdmissible(candidates=bad))


def test_rules_are_copied_so_one_object_configures_many_envs(small_certificate):
    rule = SafestHold(commit=True)
    a, b = (wrapped(small_certificate, admit=Lookahead(3), intervene=rule, threshold=1e9) for _ in range(2))
    assert a.intervene is not rule and b.intervene is not a.intervene
    a.reset(options={"state": FAR})
    a.step(np.zeros(2, np.float32))
    assert a.intervene._committed is not None and b.intervene._committed is None and rule._committed is None


def test_bad_actions(small_certificate):
    env = wrapped(small_certificate)
    env.reset(options={"state": FAR})
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.inf, 0.0]))
    with pytest.raises(ValueError, match="outside the action space"):
        env.step(np.array([3.0, 0.0]))
    with pytest.raises(ValueError, match="numbers"):
        env.step(np.zeros(3))
    clipped = gym.wrappers.ClipAction(wrapped(small_certificate))
    clipped.reset(options={"state": FAR})
    assert clipped.step(np.array([3.0, 0.0]))[4]["safety"]["agent_action"].tolist() == [2.0, 0.0]


def test_cost_follows_safety_gymnasium(small_certificate):
    env = wrapped(small_certificate, threshold=-1e9, **VALUE)  # never intervenes
    env.reset(options={"state": DOOMED})
    info = env.step(np.array([2.0, 0.0], dtype=np.float32))[4]
    assert info["cost"] == 1.0 and info["failure"]
    env.reset(options={"state": FAR})
    assert env.step(np.zeros(2, np.float32))[4]["cost"] == 0.0


def test_episode_counters_and_penalty(small_certificate):
    env = InterventionPenalty(wrapped(small_certificate, threshold=1e6, **VALUE), penalty=0.5)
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
    for bad in (-0.1, math.nan, "a lot"):
        with pytest.raises((ValueError, TypeError), match="penalty"):
            InterventionPenalty(wrapped(small_certificate), bad)
    with pytest.raises(RuntimeError, match="SafetyFilterWrapper"):
        bare = InterventionPenalty(gym.make("safe_gym/Bicycle-v0"), 0.1)
        bare.reset()
        bare.step(np.zeros(2, np.float32))


def test_an_env_it_cannot_predict_gets_the_value_check():
    """Pendulum-v1 ignores reset(options={"state": ...}): a copy does not read the state back,
    so the default is the value check; with hooks it is predicted through copies."""
    import torch

    def set_state(e, x):
        e.reset()
        e.state = np.array(x, dtype=np.float64)

    env = gym.make("Pendulum-v1")
    hooks = dict(set_state=set_state, get_state=lambda e: e.state)
    with pytest.warns(DeprecationWarning, match=r"compute_certificate\(set_state=, get_state=, failure_margin=, "
                      r"periodic_dims=, state_high=, state_low=\) is deprecated.*safe_gym.adapt"):
        cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((15, 15)), **hooks,
                                            state_low=[-np.pi, -8.0], state_high=[np.pi, 8.0], periodic_dims=[0],
                                            horizon=1.0, verify=False, progress=False,
                                            failure_margin=lambda x: 2.0 - torch.abs(x[:, 0]))
    adapted = safe_gym.adapt(gym.make("Pendulum-v1"), state=lambda e: e.state, set_state=lambda e, x: set_state(e, x)
                             or np.array([np.cos(x[0]), np.sin(x[0]), x[1]], np.float32),
                             failure_margin=lambda x: 2.0 - np.abs(x[:, 0]), state_low=[-np.pi, -8.0],
                             state_high=[np.pi, 8.0], periodic_dims=[0], horizon=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # the adapter's way warns nothing
        same = safe_gym.compute_certificate(adapted, solver=safe_gym.GridSolver((15, 15)), verify=False, progress=False)
    assert torch.allclose(same.value_function.values, cert.value_function.values, atol=1e-5)
    with pytest.warns(UnverifiedCertificateWarning):
        blind = SafetyFilterWrapper(env, cert, get_state=hooks["get_state"])
    assert isinstance(blind.admit, ValueCheck) and isinstance(blind.intervene, CertificateAction)
    with pytest.warns(UnverifiedCertificateWarning):
        seeing = SafetyFilterWrapper(env, cert, **hooks)
    assert seeing.look.path == "copies" and isinstance(seeing.admit, Lookahead)
    seeing.reset(seed=0)
    set_state(seeing.unwrapped, [0.3, 1.0])
    s = seeing.step(np.array([2.0], np.float32))[4]["safety"]
    probe = gym.make("Pendulum-v1").unwrapped
    set_state(probe, [0.3, 1.0])
    probe.step(np.array([2.0], np.float32))
    assert s["predicted_value"] == pytest.approx(cert.value_at(probe.state))
    with pytest.raises(ValueError, match="cannot be predicted"):
        with pytest.warns(UnverifiedCertificateWarning):
            SafetyFilterWrapper(env, cert, admit=Lookahead(), get_state=hooks["get_state"])


def test_check_env_both(small_certificate):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(wrapped(small_certificate), skip_render_check=True)
    sb3_check_env(wrapped(small_certificate), warn=True)


def test_vector_envs(small_certificate):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    make = lambda: wrapped(small_certificate)  # noqa: E731
    for vec in (DummyVecEnv([make, make]), SubprocVecEnv([make, make])):
        vec.reset()
        _, _, _, infos = vec.step(np.zeros((2, 2), dtype=np.float32))
        assert all("safety" in i and "cost" in i for i in infos)
        vec.close()
    gvec = gym.vector.SyncVectorEnv([make, make])
    gvec.reset(seed=0)
    _, _, _, _, infos = gvec.step(np.zeros((2, 2), dtype=np.float32))
    assert "safety" in infos


def test_ppo_learns_through_the_filter(small_certificate):
    from stable_baselines3 import PPO

    env = InterventionPenalty(wrapped(small_certificate), 0.1)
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
    short = safe_gym.evaluate(env, "random", episodes=2, certificate=small_certificate, max_steps=5)
    assert all(r.mean_length <= 5 for r in short.rows)
    with pytest.raises(ValueError, match="unknown agent"):
        safe_gym.evaluate(env, "clever", episodes=1)
    with pytest.raises(ValueError, match="episodes must be an integer >= 1"):
        safe_gym.evaluate(env, "random", episodes=0)
    with pytest.raises(ValueError, match="initial states"):
        safe_gym.evaluate(env, "random", episodes=3, initial_states=starts[:1])
    assert math.isfinite(table.rows[0].mean_return)


def test_a_state_read_as_nan_or_of_the_wrong_length_raises(small_certificate):
    for bad in (np.array([np.nan, 0.0, 1.0, 0.0, 0.0]), np.zeros(4)):
        env = wrapped(small_certificate, get_state=lambda e, b=bad: b)
        env.reset()
        with pytest.raises(ValueError, match="finite numbers"):
            env.step(np.zeros(2, np.float32))


def test_an_envs_preset_is_its_default_and_any_rule_given_turns_it_off(small_certificate, monkeypatch):
    from safe_gym.filters import PRESETS

    assert set(PRESETS["safe_gym/Quadruped-v0"]()) == {"admit", "intervene", "outside"}
    own = SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), small_certificate)
    assert isinstance(own.admit, KeepsMoving) and own.intervene.weights == (10.0, 1.0)  # the bicycle's own
    monkeypatch.setitem(PRESETS, "safe_gym/Bicycle-v0", lambda: {"admit": Lookahead(3, "any"),
                                                                 "intervene": SafestHold(), "outside": "pass"})
    env = SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), small_certificate)
    assert (env.admit.depth, env.admit.continuations, env.outside.rule) == (3, "any", "pass")
    assert isinstance(env.intervene, SafestHold)
    mine = wrapped(small_certificate, admit=Lookahead(1))
    assert mine.admit.depth == 1 and isinstance(mine.intervene, NearestAdmissible) and mine.outside.rule == "unsafe"


def test_a_rule_that_is_not_a_rule_is_refused_by_name(small_certificate):
    env = gym.make("safe_gym/Bicycle-v0")
    with pytest.raises(TypeError, match=r"admit= takes a rule of safe_gym.filters"):
        SafetyFilterWrapper(env, small_certificate, admit="lookahead")
    with pytest.raises(TypeError, match=r"intervene= takes a rule of safe_gym.filters"):
        SafetyFilterWrapper(env, small_certificate, intervene=lambda look: None)


HOLDS = [[0.0, -2.0], [0.0, 2.0]]  # full-lock turns at constant speed


def way_out(cert, x, periods):
    """The best of the two full-lock holds' worst V over ``periods`` periods, through the equations."""
    return max(worst_held(cert, x, u, periods) for u in HOLDS)


def test_keeps_moving_scores_the_best_holds_worst_value_after_the_step(small_certificate):
    cert = small_certificate
    state, agent = np.array([-4.2, 0.3, 2.0, 0.0, 0.0]), np.array([1.0, 0.0])
    ahead = simulate(state, agent, 0.05)
    expected = min(v_at(cert, ahead), way_out(cert, ahead, 10))  # 0.5 s: 10 periods
    first = min(v_at(cert, ahead), worst_held(cert, ahead, HOLDS[0], 10))
    threshold = expected - 0.01
    env = wrapped(cert, threshold=threshold, admit=KeepsMoving(HOLDS, seconds=0.5))
    env.reset(options={"state": state})
    info = env.step(agent.astype(np.float32))[4]["safety"]
    assert not info["intervened"]
    env.reset(options={"state": state})
    score = env.admit.score(env.look, moment_at(env, state, agent), agent)[0]
    # the first hold alone where it keeps a way out (the one that did last goes first), else the best
    assert score == pytest.approx(first if first >= threshold else expected, abs=1e-5)
    strict = wrapped(cert, threshold=expected + 0.01, admit=KeepsMoving(HOLDS, seconds=0.5))
    strict.reset(options={"state": state})
    assert strict.step(agent.astype(np.float32))[4]["safety"]["intervened"]  # 1 cm short of a way out: refused


def moment_at(env, state, agent):
    from safe_gym.filters.foresight import Moment

    x = np.asarray(state, dtype=np.float64)
    return Moment(x, x, env.certificate.value_at(x), x, np.asarray(agent, dtype=np.float32))


def test_keeps_moving_is_stricter_than_its_safety_rule_and_its_hold_lasts_its_seconds(small_certificate):
    """2 m of road at 2 m/s are 20 periods: a state whose turns keep V at 0.14 for 10 periods and
    not for 20 is admitted over 1 m and refused over 2 m, and the safety rule alone admits it."""
    cert, threshold = small_certificate, 0.14
    state, agent = np.array([-4.3, 0.3, 2.0, 0.0, 0.0]), np.array([2.0, 0.0])
    ahead = simulate(state, agent, 0.05)
    assert way_out(cert, ahead, 20) < threshold <= way_out(cert, ahead, 10)
    for metres, refused in ((1.0, False), (2.0, True)):
        rule = KeepsMoving(HOLDS, seconds=lambda x, m=metres: m / max(float(x[2]), 0.5))
        env = wrapped(cert, admit=rule, threshold=threshold)
        env.reset(options={"state": state})
        moment = moment_at(env, state, agent)
        score, _ = env.admit.score(env.look, moment, agent)
        assert (score < threshold) == refused and env.admit.safety.score(env.look, moment, agent)[0] >= threshold
        assert env.step(agent.astype(np.float32))[4]["safety"]["intervened"] == refused


def test_the_bicycles_filter_turns_before_it_brakes(small_certificate):
    """Heading for the obstacle, refused because no turn would keep a way out after the agent's
    step: the filter keeps the agent's throttle and changes the steering, where a turn does."""
    cert = small_certificate
    env = SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), cert, threshold=0.2)
    for x in np.linspace(-4.5, -3.0, 16):
        env.reset(options={"state": [x, 0.2, 2.0, 0.0, 0.0]})
        info = env.step(np.float32([1.0, 0.0]))[4]["safety"]
        if info["intervened"]:
            break
    assert info["intervened"], "the agent drove on to the obstacle unrefused"
    applied = info["applied_action"]
    assert applied[0] == pytest.approx(1.0) and abs(applied[1]) > 0  # the throttle kept, a turn
    env.reset(options={"state": [x, 0.2, 2.0, 0.0, 0.0]})
    assert env.admit.score(env.look, moment_at(env, env.unwrapped.state, applied), applied)[0] >= 0.2


def test_a_fallback_that_judges_by_its_own_rule_tries_the_agents_action_first(small_certificate):
    """Where nothing keeps a way out, the fallback (the safety rule alone) lets the agent's
    action through if that rule admits it, and the step does not count as an intervention."""
    cert = small_certificate
    state, agent = np.array([-3.9, 0.0, 2.0, 0.0, 0.0]), np.float32([1.0, 0.0])
    rule = KeepsMoving(HOLDS, seconds=3.0)
    safety = Lookahead()
    env = wrapped(cert, threshold=0.05, admit=rule,
                  intervene=NearestAdmissible(candidates=[[0.0, 0.0]], fallback=NearestAdmissible(
                      candidates=[[-2.0, 0.0]], admit=safety)))
    env.reset(options={"state": state})
    m = moment_at(env, state, agent)
    assert env.admit.first_admitted(env.look, m, np.array([[0.0, 0.0]])) is None  # no way out
    assert safety.score(env.look, m, agent)[0] >= 0.05  # and yet safe
    info = env.step(agent)[4]["safety"]  # the agent's own action back: not counted as an intervention
    assert not info["intervened"] and np.array_equal(info["applied_action"], agent)


def test_bad_liveness_rules_and_weights(small_certificate):
    with pytest.raises(ValueError, match="holds must be"):
        KeepsMoving([0.0, 2.0], seconds=1.0)
    with pytest.raises(ValueError, match="seconds must be"):
        KeepsMoving(HOLDS, seconds=-1.0)
    env = wrapped(small_certificate, admit=KeepsMoving(HOLDS, seconds=lambda x: math.nan))
    env.reset(options={"state": FAR})
    with pytest.raises(ValueError, match="positive finite number of seconds"):
        env.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="safety= takes a Lookahead"):
        KeepsMoving(HOLDS, seconds=1.0, safety=ValueCheck())
    with pytest.raises(ValueError, match="admit= takes a rule that predicts"):
        NearestAdmissible(admit=ValueCheck())
    for weights in ([1.0], [1.0, 0.0], [1.0, math.nan]):
        with pytest.raises(ValueError, match="weights must be 2 positive numbers"):
            wrapped(small_certificate, intervene=NearestAdmissible(weights=weights))


def test_predictions_are_remembered_within_a_step_and_only_there(small_certificate):
    """The simulate path remembers its one-period predictions (two rules ask the agent's, an
    intervention and its fallback the same candidates): a batch mixing remembered and new rows
    is what the simulator gives, and each step starts with nothing remembered."""
    env = wrapped(small_certificate)
    look = env.look
    env.reset(options={"state": FAR})
    x, rng = np.array(FAR), np.random.default_rng(0)
    first = rng.uniform(-2, 2, (5, 2))
    look.advance_batch([x] * 5, first)
    mixed = np.concatenate([first[2:], rng.uniform(-2, 2, (4, 2))])
    ahead, states, failed = look.advance_batch([x] * 7, mixed)
    np.testing.assert_array_equal(ahead, simulate(np.tile(x, (7, 1)), mixed, 0.05))
    assert not failed.any() and look.advance(x, mixed[3])[1].tolist() == ahead[3].tolist()
    env.step(np.array([0.5, 0.0], dtype=np.float32))
    before = {k for seen in look._recent.values() for k in seen}
    assert not {first[0].tobytes(), mixed[-1].tobytes()} & before  # the step forgot the calls before it


def test_a_batch_judges_states_beyond_the_box_by_the_rule(small_certificate):
    """judge_batch: a state outside the box scores -inf ("unsafe"), +inf ("pass"), V at the box's
    nearest state ("clip"), as judge does one state at a time; a failed one -inf."""
    cert = small_certificate
    states = np.array([[5.5, 0.0, 1.0, 0.0, 0.0], [-4.0, 4.0, 1.0, 0.0, 0.0], [0.0, 5.6, 2.0, 1.0, 0.1],
                       [-4.0, -4.0, 1.0, 0.0, 0.0]])
    failed = np.array([False, False, False, True])
    for rule in ("unsafe", "pass", "clip"):
        look = wrapped(cert, admit=ValueCheck(), intervene=CertificateAction(), outside=rule).look
        batch = look.judge_batch(states, failed)
        np.testing.assert_allclose(batch, [look.judge(s, f) for s, f in zip(states, failed)], rtol=0, atol=1e-12)
        assert batch[3] == -np.inf and batch[1] == pytest.approx(cert.value_at(states[1]), abs=1e-12)
    assert wrapped(cert).look.judge_batch(states, failed)[0] == -np.inf


def test_a_holds_worst_value_is_exact_above_the_bar_and_stays_below_it_otherwise():
    """KeepsMoving judges a hold's periods in chunks and stops judging a hold once it falls below
    the bar: the worst V is exact for those that stay at or above it, below it for the others."""
    from types import SimpleNamespace

    from safe_gym.filters import liveness

    rng = np.random.default_rng(0)
    values = rng.uniform(0.0, 1.0, size=(40, 300))  # [periods, holds]: V is the state's first coordinate
    values[:, :100] = np.maximum(values[:, :100], 0.3)  # a third stays above the bar throughout
    states = np.stack([values, np.zeros_like(values)], axis=-1)
    failed = np.zeros(values.shape, dtype=bool)
    failed[5, 150] = True  # a failed period: -inf
    calls = []
    look = SimpleNamespace(judge_batch=lambda s, f: calls.append(len(s)) or np.where(f, -np.inf, s[:, 0]))
    worst = liveness._worst_along(look, states, failed, bar=0.3)
    exact = np.where(failed, -np.inf, values).min(0)
    above = exact >= 0.3
    assert above[:100].all() and not above[100:].any()
    np.testing.assert_array_equal(worst[above], exact[above])
    assert (worst[~above] < 0.3).all() and (worst >= exact).all()
    assert sum(calls) < values.size  # the fallen were not judged to the end


def test_a_dead_end_is_judged_by_the_safety_rule_alone_for_retry_steps(monkeypatch):
    """After KeepsMoving's search found no way out, the next RETRY - 1 steps are judged by its
    safety rule alone (a dead end lasts, and the search is the filter's dearest step: what
    applies is what the fallback would apply); then, or in a new episode, the way out again."""
    from types import SimpleNamespace

    from safe_gym.filters import liveness

    look = SimpleNamespace(threshold=0.0, period=0.05, judge=lambda state, failed: 1.0,
                           advance=lambda snap, a: (np.zeros(5), np.zeros(5), False),
                           advance_batch=lambda snaps, actions: (np.zeros((len(actions), 5)),) * 2
                           + (np.zeros(len(actions), bool),),
                           judge_batch=lambda states, failed: np.ones(len(states)))
    safety = SimpleNamespace(predicts=True, margin=0.0, bar=lambda look: 0.0, score=lambda look, m, a: (1.0, 1.0),
                             first_admitted=lambda look, m, actions: 7)
    rule = KeepsMoving(HOLDS, seconds=0.5, safety=safety)
    turns = []
    monkeypatch.setattr(rule, "way_out", lambda look, moment, snaps, holds=None, each=False:
                        turns.append(1) or (np.full((len(snaps), len(holds)), -1.0) if each
                                            else np.full(len(snaps), -1.0)))
    moment, agent, grid = SimpleNamespace(snapshot=np.zeros(5), state=np.zeros(5)), np.zeros(2), np.zeros((3, 2))

    def step():
        score = rule.score(look, moment, agent)[0]
        return score, rule.first_admitted(look, moment, grid) if score < 0 else None

    assert step() == (-1.0, None) and len(turns) == 3  # refused, and no candidate keeps a way out
    assert [step() for _ in range(liveness.RETRY - 1)] == [(1.0, None)] * (liveness.RETRY - 1)
    assert len(turns) == 3  # the safety rule alone: no turn judged
    assert step() == (-1.0, None) and len(turns) == 6  # the way out again, and a dead end again
    rule.reset()
    assert step()[0] == -1.0 and len(turns) == 9  # a new episode: the way out at once
    rule._skip, rule._alone = 2, False
    assert rule.score(look, moment, agent)[0] == 1.0 and rule.first_admitted(look, moment, grid) == 7


def test_keeps_moving_asks_its_safety_rule_only_where_the_hold_is_shorter_than_its_look_ahead():
    """A hold that keeps a way out is a continuation: over a look-ahead of depth - 1 periods or
    fewer, the safety rule's own continuations are not searched; over a longer one they are."""
    from types import SimpleNamespace

    asked = []
    look = SimpleNamespace(threshold=0.0, period=0.05, judge=lambda state, failed: 1.0,
                           advance=lambda snap, a: (np.zeros(5), np.zeros(5), False))
    moment = SimpleNamespace(snapshot=np.zeros(5), state=np.zeros(5))
    for depth, seconds, refused in ((2, 0.5, False), (11, 0.5, False), (12, 0.5, True)):
        safety = SimpleNamespace(predicts=True, margin=0.0, depth=depth, bar=lambda look: 0.0,
                                 score=lambda look, m, a: asked.append(1) or (-1.0, 1.0))
        rule = KeepsMoving(HOLDS, seconds=seconds, safety=safety)  # 0.5 s: 10 periods
        rule.way_out = lambda look, moment, snaps, holds=None, each=False: np.full(len(snaps), 2.0)
        before = len(asked)
        assert (rule.score(look, moment, np.zeros(2))[0] < 0) == refused
        assert (len(asked) > before) == refused
