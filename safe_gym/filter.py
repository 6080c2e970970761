"""The least-restrictive safety filter, as a Gymnasium wrapper."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safe_gym.blackbox import EnvBlackBox, _copy_env
from safe_gym.certificate import Certificate
from safe_gym.guard import candidate_controls, check_guard, guarded_action

__all__ = ["SafetyFilterWrapper"]

MODES = ("value", "lookahead")
CONTINUATIONS = ("any", "held")
PREFERENCES = ("safest", "agent", "reward")
OUTSIDE_RULES = ("unsafe", "pass", "clip")


class SafetyFilterWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Pass the agent's action through while the state is safe; otherwise apply the certificate's.

    mode="value" (the paper's rule): intervene when V(x) < threshold.
    mode="lookahead": run the agent's action for one control period through
    the black box and intervene when the predicted state's V falls below the
    threshold, the guard a continuous-time value needs under a held control.
    With ``lookahead_depth`` d > 1 the predicted state must also be recoverable:
    some sequence of d - 1 held candidate controls (the estimator's; Ham-CA: the
    control box's corners) keeps V above the threshold at every period. The
    action applied on an intervention is the candidate whose worst V along its
    best such continuation is highest. Cost: (1 + k + ... + k^(d-1)) simulated
    periods when passing through and k times that when intervening, for k
    candidates. ``candidates`` [K, m] sets them (default: the certificate's, else
    the control set of a Ham-NN classifier u_psi). For an env whose state does not
    determine it (``partial_state``, the quadruped: x_c leaves out the legs), the
    look-ahead runs from the live env's ``full_state`` through a copy of it put in
    with ``reset(options={"full_state": ...})``, so it predicts what the env itself
    will do, a step the env reports as a ``failure`` scores -inf, and
    ``outside="clip"`` judges a predicted state at its clipped state.
    ``continuations="held"`` asks less and looks further for the same cost: each
    continuation holds one candidate for the d - 1 periods (k (d - 1) simulated
    periods, not k^(d-1)), the agent passes once one of them keeps V above the
    threshold (the one that did last time is tried first), and an intervention
    applies the candidate that, held for d periods, keeps the worst V highest: a
    committed manoeuvre, where a greedy choice from a value that wavers with the
    gait (the quadruped's) alternates stop and go. ``commit=True`` (held only)
    keeps an intervention's candidate on the steps after it while the agent's
    action is still refused and that candidate's d-period hold keeps V above the
    threshold: the safest hold changes from step to step with the gait, and a
    command switched every period (turn left, turn right) can throw the walker.
    ``prefer`` (held only) picks the safe hold an intervention applies: "safest"
    (the default: the highest worst V), "agent" (the one after which the agent's
    action scores best) or "reward" (the one whose d periods earn the env the most
    reward, summed through the copy: full-state look-aheads only), among the holds
    that keep V above the threshold or, where V is below it already, at V now or
    above; the safest when none does. Standing is the safest hold in front of an
    obstacle the agent walks straight at, and it refuses the agent for good.
    ``reentry=N`` (prefer "reward") frees the filter where those holds earn no reward
    (standing): V near an obstacle wavers with the gait, every walking hold dips it
    before it rises past the obstacle, and the robot stood for good, just above the
    threshold or below it (the quadruped's time-outs). There a hold also counts as
    safe if, through the copy, it gets back to V >= threshold, the verified set,
    within N periods, never failing nor dipping below ``reentry_floor`` on the way
    (default 0: the value's own safe set): held for its d periods, then (where that
    is not enough, head-on: turn, then walk past) one held candidate for the rest.
    Only the hold's first period is applied and the plan is made again on the next
    step (where none is found: the safest hold, as without reentry). It trusts the
    copy between the two sets (exact for a deterministic env, the quadruped's
    MuJoCo); its plans pass closer to the failure set than holds that never dip.
    Cost there: up to d + k (N - d) periods per candidate.
    ``guard=H`` (envs with a ``full_state``) overrules the certificate's safe action
    where, held for H periods from the live env's full state through a copy, it
    fails: the nearest candidate whose hold does not is applied instead
    (``safe_gym.guard``); verify the certificate with the same ``guard`` (then the
    threshold is the delta of what value mode applies). It guards value mode's
    interventions and look-ahead mode's fallback (a look-ahead's own interventions
    are checked through the copy already).
    In both modes a state outside the certificate's box counts as
    unsafe, unless ``outside="pass"``: then the agent acts there, for boxes drawn
    around the failure set wide enough that leaving them means being far from it;
    or, in value mode, ``outside="clip"``: the state is judged at the box's nearest
    state (``Certificate.clip_to_box``), V and the safe action both. Clipping has
    no guarantee of its own; it suits a box the state leaves in dimensions the
    certificate's ranges merely bound (the quadruped's speeds, which its walking
    sometimes overshoots next to an obstacle, where "pass" would let it through),
    and clamping a position towards a failure set judges it nearer that set.
    ``outside`` may also give one rule per state dimension: a state outside the
    box passes if one of the dimensions it leaves says "pass", else is unsafe if
    one says "unsafe", else is clipped (the quadruped's: its positions pass, far
    from the obstacle whatever the speeds, and the speeds clip). A look-ahead
    judges a predicted state outside the box by the same rule: V = +inf where the
    agent would pass.

    threshold defaults to the certificate's (the verified delta, else 0).
    ``intervention_penalty`` is subtracted from the reward on intervened steps
    (for training; 0 leaves the reward untouched). A NaN action raises
    ValueError; an action outside the action space raises too, unless
    ``clip_actions=True``. Observations are never changed.

    ``info["safety"]`` on every step: value, threshold, intervened, outside,
    agent_action, applied_action (and predicted_value in look-ahead mode: -inf when the
    predicted state fails, or leaves the box where the outside rule says unsafe). On the
    last step of an episode ``info["safety_episode"]``: steps, interventions,
    outside, failures.

    >>> import gymnasium as gym, safe_gym
    >>> env = gym.make("safe_gym/Bicycle-v0")
    >>> cert = safe_gym.compute_certificate(env, grid_shape=(9, 9, 5, 9, 5), progress=False)
    >>> env = safe_gym.SafetyFilterWrapper(env, cert)
    >>> _ = env.reset(options={"state": [-2.9, 0.0, 4.0, 0.0, 0.0]})  # fast, heading for the obstacle
    >>> _, _, _, _, info = env.step([2.0, 0.0])                         # the agent accelerates into it
    >>> info["safety"]["intervened"]
    True
    """

    def __init__(self, env: gym.Env, certificate: Certificate, threshold: float | None = None,
                 mode: str = "value", intervention_penalty: float = 0.0, clip_actions: bool = False,
                 lookahead_depth: int = 2, set_state=None, get_state=None, outside: str = "unsafe",
                 candidates=None, continuations: str = "any", commit: bool = False, guard: int = 0,
                 prefer: str = "safest", reentry: int = 0, reentry_floor: float = 0.0) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        rules = _outside_rules(outside, len(certificate.problem_data["state_low"]))
        self._full = mode == "lookahead" and bool(getattr(env.unwrapped, "partial_state", False))
        if "clip" in rules and mode == "lookahead" and not self._full:
            raise ValueError("outside='clip' is for mode='value' (or a look-ahead from full states): a "
                             "look-ahead predicts from the state itself")
        if continuations not in CONTINUATIONS:
            raise ValueError(f"continuations must be one of {CONTINUATIONS}, got {continuations!r}")
        if prefer not in PREFERENCES:
            raise ValueError(f"prefer must be one of {PREFERENCES}, got {prefer!r}")
        if prefer != "safest" and (mode != "lookahead" or continuations != "held"):
            raise ValueError(f"prefer={prefer!r} chooses among held candidates: it is for mode='lookahead' with "
                             "continuations='held'")
        if prefer == "reward" and not self._full:
            raise ValueError("prefer='reward' sums the env's reward along a look-ahead through a copy of the env: it "
                             "is for envs with a partial state and a full_state (the quadruped)")
        if commit and (mode != "lookahead" or continuations != "held"):
            raise ValueError("commit=True commits to a held candidate: it is for mode='lookahead' with "
                             "continuations='held'")
        if isinstance(reentry, bool) or not isinstance(reentry, (int, np.integer)) or reentry < 0:
            raise ValueError(f"reentry must be a whole number of periods (0: off), got {reentry!r}")
        try:
            floor_ok = bool(np.isfinite(float(reentry_floor)))
        except (TypeError, ValueError):
            floor_ok = False
        if not floor_ok:
            raise ValueError(f"reentry_floor must be a finite value of V, got {reentry_floor!r}")
        if reentry_floor and not reentry:
            raise ValueError("reentry_floor is the floor of reentry's plans: give reentry=N too")
        if reentry and prefer != "reward":
            raise ValueError("reentry admits holds that dip below the threshold where the copy shows them getting "
                             "back, when the safe holds earn no reward: it is for prefer='reward'")
        self.outside_rule, self.continuations = (rules[0] if isinstance(outside, str) else rules), continuations
        self._rules = rules
        if isinstance(lookahead_depth, bool) or not isinstance(lookahead_depth, (int, np.integer)) \
                or lookahead_depth < 1:
            raise ValueError(f"lookahead_depth must be an integer >= 1, got {lookahead_depth!r}")
        gym.utils.RecordConstructorArgs.__init__(self, certificate=certificate, threshold=threshold, mode=mode,
                                                 intervention_penalty=intervention_penalty,
                                                 clip_actions=clip_actions, lookahead_depth=lookahead_depth,
                                                 outside=outside, candidates=candidates,
                                                 continuations=continuations, commit=commit, guard=guard,
                                                 prefer=prefer, reentry=reentry, reentry_floor=reentry_floor)
        gym.Wrapper.__init__(self, env)
        if certificate.policy is None or certificate._bound_to is not env.unwrapped:
            certificate.bind(env, set_state=set_state, get_state=get_state)
        self.certificate = certificate
        self.threshold = float(certificate.threshold if threshold is None else threshold)
        self.mode, self.penalty, self.clip_actions = mode, float(intervention_penalty), bool(clip_actions)
        self.depth = int(lookahead_depth)
        self._get_state = get_state or (lambda e: e.state)
        self._candidates = candidate_controls(certificate, candidates, env.action_space)
        self.guard = check_guard(guard, env, self._candidates)
        self._scale = np.asarray(env.action_space.high - env.action_space.low, dtype=np.float64)
        if self._full or self.guard:
            if not hasattr(env.unwrapped, "full_state"):
                raise ValueError(f"{type(env.unwrapped).__name__} has a partial state but no full_state: "
                                 "a look-ahead cannot put a copy in its state")
            self._sim = _copy_env(env)
            self._sim.reset(seed=0)
        elif mode == "lookahead":
            self._predict = EnvBlackBox(env, dt=getattr(env.unwrapped, "dt", None), set_state=set_state,
                                        get_state=get_state)
        try:  # Gymnasium 1.x wrappers forward no attributes: a goal env's reward function is passed on.
            self.compute_reward = env.get_wrapper_attr("compute_reward")
        except AttributeError:
            pass
        self._counts = dict(steps=0, interventions=0, outside=0, failures=0)
        self._last_recovery = 0
        self.commit, self._committed = bool(commit), None
        self.prefer, self._reward = prefer, float("nan")
        self.reentry, self.reentry_floor = int(reentry), float(reentry_floor)

    def reset(self, **kwargs):
        self._counts = dict(steps=0, interventions=0, outside=0, failures=0)
        self._last_recovery = 0  # an episode's look-ahead does not depend on the one before
        self._committed = None
        return self.env.reset(**kwargs)

    def step(self, action):
        agent = self._checked(action)
        state = np.asarray(self._get_state(self.env.unwrapped), dtype=np.float64)
        cert = self.certificate
        outside = not cert.contains_at(state)
        rule = self._rule_outside(state) if outside else None
        if rule == "clip":
            state = cert.clip_to_box(state)
        value = cert.value_at(state)
        safety = {"value": value, "threshold": self.threshold, "outside": outside}
        judged_outside = rule == "unsafe"
        if rule == "pass":
            unsafe = False
        elif self.mode == "lookahead":
            snapshot = self._snapshot(state)
            score, safety["predicted_value"] = self._score(snapshot, agent, self.depth, with_value=True)
            unsafe = judged_outside or score < self.threshold
        else:
            unsafe = judged_outside or value < self.threshold
            snapshot = None
        if not unsafe:
            self._committed = None  # a manoeuvre lasts while the agent's action is refused
        applied = self._safe_action(state, snapshot, agent, value).astype(agent.dtype) if unsafe else agent
        obs, reward, terminated, truncated, info = self.env.step(applied)
        safety.update(intervened=bool(unsafe), agent_action=agent, applied_action=applied)
        info = dict(info, safety=safety)
        c = self._counts
        c["steps"] += 1
        c["interventions"] += int(unsafe)
        c["outside"] += int(outside)
        c["failures"] += int(bool(info.get("failure", False)))
        if unsafe and self.penalty:
            reward = reward - self.penalty
        if terminated or truncated:
            info["safety_episode"] = dict(c)
        return obs, reward, terminated, truncated, info

    def _safe_action(self, state: np.ndarray, snapshot, agent: np.ndarray, value: float) -> np.ndarray:
        """The certificate's safe action; in look-ahead mode, of the candidate controls
        the one whose state a control period ahead has the highest V (the discrete-time
        form of argmax <grad V, f>: it knows the action is held); with held
        continuations, the one that held for d periods keeps the worst V highest."""
        candidates = self._candidates
        if self.mode != "lookahead" or candidates is None:
            return self._certified(state)
        if self.continuations == "held":
            k = self._committed
            if k is not None and self._held(snapshot, candidates[k], self.depth, floor=self.threshold) \
                    >= self.threshold:
                return candidates[k].copy()  # the manoeuvre under way is still safe: keep it
            k = self._enabling(snapshot, agent, value) if self.prefer != "safest" else None
            if k is not None:
                self._committed = k if self.commit else None
                return candidates[k].copy()
            scores, best = [], -np.inf
            for u in candidates:  # branch and bound: a hold stops once it is below the best so far
                scores.append(self._held(snapshot, u, self.depth, floor=best))
                best = max(best, scores[-1])
        else:
            scores = [self._score(snapshot, u, self.depth) for u in candidates]
        if max(scores) == -np.inf:  # every candidate fails or leaves the box: the gradient's choice
            self._committed = None
            return self._certified(state)
        k = int(np.argmax(scores))
        self._committed = k if self.commit else None
        return candidates[k].copy()

    def _certified(self, state: np.ndarray) -> np.ndarray:
        """The certificate's safe action at ``state``; with ``guard``, overruled where its hold
        fails within the guard's periods from the live env's full state (``safe_gym.guard``)."""
        action = self.certificate.safe_action_at(state)
        if not self.guard:
            return action
        full = np.array(self.env.unwrapped.full_state, dtype=np.float64)
        return guarded_action(self._sim, full, action.astype(self._candidates.dtype), self._candidates, self.guard,
                              self._scale)

    def _snapshot(self, state: np.ndarray):
        """What a look-ahead starts from: the live env's full state, else ``state``."""
        return np.array(self.env.unwrapped.full_state, dtype=np.float64) if self._full else state

    def _advance(self, snapshot, action: np.ndarray):
        """(snapshot, state, failed) one control period after ``snapshot`` under ``action``."""
        if not self._full:
            ahead = self._predict.step_one(snapshot, action)
            return ahead, ahead, False
        sim = self._sim
        sim.reset(options={"full_state": snapshot})
        _, self._reward, _, _, info = sim.step(action)  # the task's reward, for prefer="reward"
        state = np.asarray(self._get_state(sim), dtype=np.float64)
        return np.array(sim.full_state, dtype=np.float64), state, bool(info.get("failure", False))

    def _judge(self, state: np.ndarray, failed: bool) -> float:
        """V at a predicted state; -inf when it failed; outside the box by the outside
        rule: +inf where the agent passes, V at the clipped state, else -inf."""
        cert = self.certificate
        if failed:
            return -np.inf
        if cert.contains_at(state):
            return cert.value_at(state)
        rule = self._rule_outside(state)
        if rule == "clip":
            return cert.value_at(cert.clip_to_box(state))
        return np.inf if rule == "pass" else -np.inf

    def _rule_outside(self, state: np.ndarray) -> str:
        """The outside rule for a state outside the box: the one rule, or of the
        dimensions it leaves, "pass" if one of them says so, else "unsafe" if one
        does, else "clip"."""
        rules = self._rules
        if len(set(rules)) == 1:
            return rules[0]
        data = self.certificate.problem_data
        out = (state < np.array(data["state_low"])) | (state > np.array(data["state_high"]))
        out[list(data["periodic_dims"])] = False  # an angle wraps: it never leaves the box
        left = {rules[d] for d in np.flatnonzero(out)}
        return next((r for r in ("pass", "unsafe") if r in left), "clip")

    def _score(self, snapshot, action: np.ndarray, depth: int, with_value: bool = False):
        """The worst V over the next ``depth`` periods: ``action`` held for the first,
        then the best sequence of held candidates (a state leaving the box judged by the outside rule).
        ``with_value``: also return V one period ahead (the predicted value)."""
        ahead, state, failed = self._advance(snapshot, action)
        value = self._judge(state, failed)
        score = value
        candidates = self._candidates
        if depth > 1 and candidates is not None and value >= self.threshold:
            if self.continuations == "held":
                score = min(value, self._recoverable(ahead, depth - 1))
            else:
                score = min(value, max(self._score(ahead, u, depth - 1) for u in candidates))
        return (score, value) if with_value else score

    def _held(self, snapshot, action: np.ndarray, periods: int, floor: float, end: bool = False):
        """The worst V over ``periods`` periods with ``action`` held; it stops as soon as
        that is below ``floor`` (the result then only says so). ``end``: (worst V, the
        snapshot the hold ends in, the env's reward summed over the hold)."""
        worst, reward = np.inf, 0.0
        for _ in range(periods):
            snapshot, state, failed = self._advance(snapshot, action)
            worst, reward = min(worst, self._judge(state, failed)), reward + self._reward
            if worst < floor:
                break
        return (worst, snapshot, reward) if end else worst

    def _enabling(self, snapshot, agent: np.ndarray, value: float) -> int | None:
        """prefer="agent": of the candidates whose d-period hold keeps V above the
        threshold (below it, at V now or above: a hold that does not make things worse),
        the index of the one after whose hold the agent's action scores best (its
        look-ahead from where the hold ends; ties to the safer hold), the intervention
        after which the agent is least restricted, where the safest hold (standing, in
        front of an obstacle the agent walks at) would refuse it for good. With reentry,
        where none of them earns reward, a hold that dips under the floor but gets back
        above the threshold qualifies too. None when no hold qualifies."""
        floor, keys, hint = min(self.threshold, value), {}, self._last_recovery
        for k, u in enumerate(self._candidates):
            worst, end, reward = self._held(snapshot, u, self.depth, floor=floor, end=True)
            if worst >= floor:
                keys[k] = (reward if self.prefer == "reward" else self._score(end, agent, self.depth), worst)
            self._last_recovery = hint  # every candidate scored from the same hint: the ranking is fair
        if self.reentry and all(key[0] <= 0 for key in keys.values()):  # the safe holds stand still
            for k, u in enumerate(self._candidates):
                worst, _, reward = (-np.inf, None, None) if k in keys else self._reentering(snapshot, u)
                if worst > -np.inf:
                    keys[k] = (reward, worst)
        return max(keys, key=keys.__getitem__) if keys else None

    def _reentering(self, snapshot, action: np.ndarray):
        """reentry: (worst V, snapshot, reward) over ``action`` held d periods (what the
        ranking reads, as from _held) if it reaches V >= threshold within N periods with V
        >= reentry_floor on the way: in those d periods, or after them under one held
        candidate. Else (-inf, None, -inf). The first d periods are run again here (_held
        stopped at the floor); only where the safe holds stand still."""
        worst, reward, reached = np.inf, 0.0, False
        for period in range(self.depth):
            snapshot, state, failed = self._advance(snapshot, action)
            value = self._judge(state, failed)
            if value < self.reentry_floor:  # failed, or below the floor (0: the value's own safe set)
                return -np.inf, None, -np.inf
            worst, reward = min(worst, value), reward + self._reward
            reached = reached or (value >= self.threshold and period < self.reentry)
        periods = self.reentry - self.depth
        if not reached and periods > 0:
            reached = any(self._reaches(snapshot, u, periods) for u in self._candidates)
        return (worst, snapshot, reward) if reached else (-np.inf, None, -np.inf)

    def _reaches(self, snapshot, action: np.ndarray, periods: int) -> bool:
        """Whether ``action`` held from ``snapshot`` reaches V >= threshold within
        ``periods`` periods, V >= reentry_floor (no failure) until then."""
        for _ in range(periods):
            snapshot, state, failed = self._advance(snapshot, action)
            value = self._judge(state, failed)
            if value < self.reentry_floor:
                return False
            if value >= self.threshold:
                return True
        return False

    def _recoverable(self, snapshot, periods: int) -> float:
        """The worst V of the first held candidate that keeps it above the threshold
        (tried from the last one that did), else a value below the threshold."""
        candidates = self._candidates
        order = sorted(range(len(candidates)), key=lambda k: k != self._last_recovery)
        best = -np.inf
        for k in order:
            worst = self._held(snapshot, candidates[k], periods, floor=self.threshold)
            if worst >= self.threshold:
                self._last_recovery = k
                return worst
            best = max(best, worst)
        return best

    def _checked(self, action) -> np.ndarray:
        space = self.action_space
        a = np.asarray(action, dtype=space.dtype).reshape(space.shape)
        if not np.isfinite(a).all():
            raise ValueError(f"the agent's action contains NaN or infinity: {action!r}")
        # A Box's bounds directly (its contains() costs some 30 us a step); other spaces ask it.
        inside = ((a >= space.low).all() and (a <= space.high).all()) if isinstance(space, gym.spaces.Box) \
            else space.contains(a)
        if not inside:
            if not self.clip_actions:
                raise ValueError(f"the agent's action {a.tolist()} is outside the action space {space}; "
                                 f"pass clip_actions=True to clip it instead")
            a = np.clip(a, space.low, space.high).astype(space.dtype)
        return a


def _outside_rules(outside, n: int) -> tuple:
    """``outside`` as n per-dimension rules: one rule for every dimension, or n of them."""
    try:
        rules = (outside,) * n if isinstance(outside, str) else tuple(outside)
    except TypeError:  # None, a number: neither a rule nor a sequence of them
        rules = ()
    if len(rules) != n or any(not isinstance(r, str) or r not in OUTSIDE_RULES for r in rules):
        raise ValueError(f"outside must be one of {OUTSIDE_RULES} or {n} of them (one per state dimension), "
                         f"got {outside!r}")
    return rules
