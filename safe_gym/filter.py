"""The least-restrictive safety filter, as a Gymnasium wrapper."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from safe_gym.blackbox import EnvBlackBox
from safe_gym.certificate import Certificate

__all__ = ["SafetyFilterWrapper"]

MODES = ("value", "lookahead")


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
    candidates. In both modes a state outside the certificate's box counts as
    unsafe, unless ``outside="pass"``: then the agent acts there, for boxes drawn
    around the failure set wide enough that leaving them means being far from it;
    or, in value mode, ``outside="clip"``: the state is judged at the box's nearest
    state (``Certificate.clip_to_box``), V and the safe action both. Clipping has
    no guarantee of its own; it suits a box the state leaves in dimensions the
    certificate's ranges merely bound (the quadruped's speeds, which its walking
    sometimes overshoots next to an obstacle, where "pass" would let it through),
    and clamping a position towards a failure set judges it nearer that set.

    threshold defaults to the certificate's (the verified delta, else 0).
    ``intervention_penalty`` is subtracted from the reward on intervened steps
    (for training; 0 leaves the reward untouched). A NaN action raises
    ValueError; an action outside the action space raises too, unless
    ``clip_actions=True``. Observations are never changed.

    ``info["safety"]`` on every step: value, threshold, intervened, outside,
    agent_action, applied_action (and predicted_value in look-ahead mode, -inf when the
    predicted state leaves the box). On the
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
                 lookahead_depth: int = 2, set_state=None, get_state=None, outside: str = "unsafe") -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if outside not in ("unsafe", "pass", "clip"):
            raise ValueError(f"outside must be 'unsafe', 'pass' or 'clip', got {outside!r}")
        if outside == "clip" and mode == "lookahead":
            raise ValueError("outside='clip' is for mode='value': a look-ahead predicts from the state itself")
        self.outside_rule = outside
        if isinstance(lookahead_depth, bool) or not isinstance(lookahead_depth, (int, np.integer)) \
                or lookahead_depth < 1:
            raise ValueError(f"lookahead_depth must be an integer >= 1, got {lookahead_depth!r}")
        gym.utils.RecordConstructorArgs.__init__(self, certificate=certificate, threshold=threshold, mode=mode,
                                                 intervention_penalty=intervention_penalty,
                                                 clip_actions=clip_actions, lookahead_depth=lookahead_depth,
                                                 outside=outside)
        gym.Wrapper.__init__(self, env)
        if certificate.policy is None or certificate._bound_to is not env.unwrapped:
            certificate.bind(env, set_state=set_state, get_state=get_state)
        self.certificate = certificate
        self.threshold = float(certificate.threshold if threshold is None else threshold)
        self.mode, self.penalty, self.clip_actions = mode, float(intervention_penalty), bool(clip_actions)
        self.depth = int(lookahead_depth)
        self._get_state = get_state or (lambda e: e.state)
        if mode == "lookahead":
            self._predict = EnvBlackBox(env, dt=getattr(env.unwrapped, "dt", None), set_state=set_state,
                                        get_state=get_state)
        try:  # Gymnasium 1.x wrappers forward no attributes: a goal env's reward function is passed on.
            self.compute_reward = env.get_wrapper_attr("compute_reward")
        except AttributeError:
            pass
        self._counts = dict(steps=0, interventions=0, outside=0, failures=0)

    def reset(self, **kwargs):
        self._counts = dict(steps=0, interventions=0, outside=0, failures=0)
        return self.env.reset(**kwargs)

    def step(self, action):
        agent = self._checked(action)
        state = np.asarray(self._get_state(self.env.unwrapped), dtype=np.float64)
        cert = self.certificate
        outside = not cert.contains_at(state)
        if outside and self.outside_rule == "clip":
            state = cert.clip_to_box(state)
        value = cert.value_at(state)
        safety = {"value": value, "threshold": self.threshold, "outside": outside}
        judged_outside = outside and self.outside_rule == "unsafe"
        if outside and self.outside_rule == "pass":
            unsafe = False
        elif self.mode == "lookahead":
            predicted = self._predict.step_one(state, agent)
            score, safety["predicted_value"] = self._score(state, agent, self.depth, predicted, with_value=True)
            unsafe = judged_outside or score < self.threshold
        else:
            unsafe = judged_outside or value < self.threshold
        applied = self._safe_action(state).astype(agent.dtype) if unsafe else agent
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

    def _safe_action(self, state: np.ndarray) -> np.ndarray:
        """The certificate's safe action; in look-ahead mode, of the estimator's candidate
        controls the one whose state a control period ahead has the highest V (the
        discrete-time form of argmax <grad V, f>: it knows the action is held)."""
        cert = self.certificate
        candidates = cert.candidate_controls
        if self.mode != "lookahead" or candidates is None:
            return cert.safe_action_at(state)
        scores = [self._score(state, u.astype(self.action_space.dtype), self.depth) for u in candidates]
        if not np.isfinite(max(scores)):  # every candidate leaves the box: the gradient's choice
            return cert.safe_action_at(state)
        return candidates[int(np.argmax(scores))].copy()

    def _score(self, state: np.ndarray, action: np.ndarray, depth: int, ahead: np.ndarray | None = None,
               with_value: bool = False):
        """The worst V over the next ``depth`` periods: ``action`` held for the first,
        then the best sequence of held candidates; -inf once a state leaves the box.
        ``with_value``: also return V one period ahead (the predicted value)."""
        cert = self.certificate
        if ahead is None:
            ahead = self._predict.step_one(state, action)
        value = cert.value_at(ahead) if cert.contains_at(ahead) else -np.inf
        score = value
        candidates = cert.candidate_controls
        if depth > 1 and candidates is not None and value >= self.threshold:
            dtype = self.action_space.dtype
            score = min(value, max(self._score(ahead, u.astype(dtype), depth - 1) for u in candidates))
        return (score, value) if with_value else score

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
