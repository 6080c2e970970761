"""The least-restrictive safety filter, as a Gymnasium wrapper composed of rules
(``safe_gym.filters``): how an action is admitted, how the filter intervenes, and
what happens outside the certificate's box."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np

from safe_gym.certificate import Certificate
from safe_gym.filters.defaults import UnverifiedCertificateWarning, completed, preset, threshold_for
from safe_gym.filters.foresight import Foresight, Moment
from safe_gym.filters.outside import OutsideBox
from safe_gym.guard import candidate_controls

__all__ = ["SafetyFilterWrapper", "UnverifiedCertificateWarning", "filter_inside"]


class SafetyFilterWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Pass the agent's action while it keeps the state in the certificate's verified safe
    set; otherwise apply the admissible action nearest to it.

    On its defaults (``SafetyFilterWrapper(env, cert)``): where the env can be predicted (its
    own ``simulate``, a copy put in a state, or the quadruped's full-state copy), the agent's
    action is admitted when V of the state one control period ahead, and of some held
    candidate's period after it, stays at the threshold (``Lookahead(depth=2)``); refused, the
    filter applies the admissible action nearest to the agent's (``NearestAdmissible``), and
    the certificate's own safe action only where none is. Where it cannot predict, it
    intervenes when V now is below the threshold (``ValueCheck``) with the certificate's
    action. An env with a preset uses it: its own ``filter_preset`` (an adapted env's) or the one
    ``safe_gym.filters.PRESETS`` holds for its id (the bicycle's, the quadruped's, the parking lot's).

    threshold:  default: the certificate's verified delta. An unverified certificate gets an
                ``UnverifiedCertificateWarning`` and ``UNVERIFIED_MARGIN`` in its place.
    admit, intervene, outside: rules of ``safe_gym.filters`` (``outside`` also as a rule
                name or one per state dimension: "unsafe", the default, "pass", "clip").
    set_state, get_state: hooks for an env that takes no ``reset(options={"state": x})`` or
                has no ``state`` (see ``EnvBlackBox``); get_state also reads the live state.

    ``intervened`` is whether the applied action differs from the agent's (a rule that refuses
    the agent may fall back on a weaker one that gives its action back: not an intervention).
    Observations and rewards pass unchanged (``safe_gym.filters.InterventionPenalty`` and
    Gymnasium's ``ClipAction`` wrap around it). A NaN, infinite, wrongly shaped or
    out-of-space action raises ValueError. ``info["safety"]`` on every step: value,
    threshold, intervened, outside, agent_action, applied_action, predicted_value (V one
    period ahead under the agent's action; None without a look-ahead); ``info["cost"]``
    (Safety-Gymnasium's: 1.0 on a step that touched the failure set); on an episode's last
    step ``info["safety_episode"]``: steps, interventions, outside, failures.

    >>> import gymnasium as gym, safe_gym
    >>> env = gym.make("safe_gym/Bicycle-v0")
    >>> cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((9, 9, 5, 9, 5)), progress=False)
    >>> env = safe_gym.SafetyFilterWrapper(env, cert)
    >>> _ = env.reset(options={"state": [-2.9, 0.0, 4.0, 0.0, 0.0]})  # fast, heading for the obstacle
    >>> _, _, _, _, info = env.step([2.0, 0.0])                         # the agent accelerates into it
    >>> info["safety"]["intervened"]
    True
    """

    def __init__(self, env: gym.Env, certificate: Certificate, *, admit=None, intervene=None, outside=None,
                 threshold: float | None = None, set_state=None, get_state=None) -> None:
        if not isinstance(certificate, Certificate):
            raise TypeError(f"certificate must be a safe_gym.Certificate, got {type(certificate).__name__}")
        gym.utils.RecordConstructorArgs.__init__(self, certificate=certificate, admit=admit, intervene=intervene,
                                                 outside=outside, threshold=threshold)
        gym.Wrapper.__init__(self, env)
        if not certificate.is_bound_to(env):
            certificate.bind(env, set_state=set_state, get_state=get_state)
        self.certificate = certificate
        self.threshold = threshold_for(certificate, threshold)
        rules = preset(env) if admit is None and intervene is None and outside is None else {}
        outside = rules.get("outside", outside)
        outside = copy.deepcopy(outside) if isinstance(outside, OutsideBox) else OutsideBox(outside or "unsafe")
        self.outside = outside.bind(len(certificate.problem_data["state_low"]))
        look = Foresight(env, certificate, self.threshold, self.outside, None, get_state, set_state)
        self.admit, self.intervene = completed(look, copy.deepcopy(admit or rules.get("admit")),
                                               copy.deepcopy(intervene or rules.get("intervene")))
        look.candidates = candidate_controls(certificate, getattr(self.admit, "candidates", None), env.action_space)
        look.admit, self.look = self.admit, look
        self.intervene.check(look)
        try:  # Gymnasium 1.x wrappers forward no attributes: a goal env's reward function is passed on.
            self.compute_reward = env.get_wrapper_attr("compute_reward")
        except AttributeError:
            pass
        self._counts = dict(steps=0, interventions=0, outside=0, failures=0)

    def reset(self, **kwargs):
        self._counts = dict(steps=0, interventions=0, outside=0, failures=0)
        self.look.hint = 0  # an episode's look-ahead does not depend on the one before
        getattr(self.admit, "reset", lambda: None)()  # a rule that keeps something within an episode
        self.intervene.reset()
        return self.env.reset(**kwargs)

    def step(self, action):
        agent, look, cert = self._checked(action), self.look, self.certificate
        look.forget()
        state = look.read_state()
        outside = not cert.contains_at(state)
        rule = self.outside.rule_at(cert, state) if outside else None
        judged = cert.clip_to_box(state) if rule == "clip" else state
        moment = Moment(state, judged, cert.value_at(judged), None, agent)
        if rule == "pass":
            unsafe = False
        else:
            moment.snapshot = look.snapshot(judged) if self.admit.predicts else judged
            moment.score, moment.predicted = self.admit.score(look, moment, agent)
            unsafe = rule == "unsafe" or moment.score < self.admit.bar(look)
        if unsafe:
            applied = np.asarray(self.intervene.action(look, moment), dtype=np.float64).astype(agent.dtype)
            unsafe = not np.array_equal(applied, agent)  # a fallback may give the agent's own action back
        else:
            applied = agent
            self.intervene.passed()
        obs, reward, terminated, truncated, info = self.env.step(applied)
        failed = bool(info.get("failure", False))
        info = dict(info, cost=float(info.get("cost", 1.0 if failed else 0.0)))
        info["safety"] = {"value": moment.value, "threshold": self.threshold, "intervened": bool(unsafe),
                          "outside": outside, "agent_action": agent, "applied_action": applied,
                          "predicted_value": moment.predicted}
        for key, happened in (("steps", True), ("interventions", unsafe), ("outside", outside), ("failures", failed)):
            self._counts[key] += int(happened)
        if terminated or truncated:
            info["safety_episode"] = dict(self._counts)
        return obs, reward, terminated, truncated, info

    def _checked(self, action) -> np.ndarray:
        space = self.action_space
        try:
            a = np.asarray(action, dtype=space.dtype).reshape(space.shape)
        except (TypeError, ValueError):
            raise ValueError(f"the agent's action must be {space.shape} numbers, got {action!r}") from None
        if not np.isfinite(a).all():
            raise ValueError(f"the agent's action contains NaN or infinity: {action!r}")
        # A Box's bounds directly (its contains() costs some 30 us a step); other spaces ask it.
        inside = ((a >= space.low).all() and (a <= space.high).all()) if isinstance(space, gym.spaces.Box) \
            else space.contains(a)
        if not inside:
            raise ValueError(f"the agent's action {a.tolist()} is outside the action space {space}; clip it first "
                             "(gymnasium.wrappers.ClipAction around the filter)")
        return a


def filter_inside(env: gym.Env) -> SafetyFilterWrapper | None:
    """The SafetyFilterWrapper among ``env``'s wrappers (``env`` itself included), else None."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, SafetyFilterWrapper):
            return env
        env = env.env
    return None
