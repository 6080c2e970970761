"""What ties a certificate (data) to one env: the checks that the env is the one it was made
for, the env's black box, the safe policy built on it, and the bound evaluations (V capped by
the env's l, the safe action through the black box).

``Certificate.bind(env)`` makes one of these and keeps it; ``Certificate`` itself is the data
(value, policy spec, box, threshold, provenance) and its files.
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import torch

from reach.blackbox import flow_one
from reach.deepreach import NeuralValue
from reach.policy import ValueGradientPolicy
from safe_gym.blackbox import EnvBlackBox
from safe_gym.estimators import make_estimator
from safe_gym.problem import problem_from_env
from safe_gym.validate import jsonable

__all__ = ["NOT_DYNAMICS", "Binding", "env_parameters", "problem_data"]

# Keywords of gym.make that change what an env shows, not what it does.
NOT_DYNAMICS = ("render_mode",)


class Binding:
    """One certificate bound to one env. Raises ValueError where the env's problem, id or
    black-box identity differ from the certificate's; warns where its parameters do."""

    def __init__(self, cert, env: gym.Env, set_state=None, get_state=None, **problem_overrides):
        problem = problem_from_env(env, called="binding a certificate to an env (the filter, Certificate.load, "
                                   "evaluate)", **problem_overrides)
        check_matches(cert, env, problem)
        self.box = EnvBlackBox(env, set_state=set_state, get_state=get_state)
        spec = cert.policy_spec
        if spec is not None:
            self.estimator = make_estimator(spec["method"], env, problem, self.box, **spec["options"])
        else:
            self.estimator = cert.learned or make_estimator(cert.method, env, problem, self.box, **cert.method_options)
        candidates = self.estimator.candidate_controls()
        self.candidates = None if candidates is None else candidates.double().numpy()
        # l at one state without torch: the env's own margin when the problem is the env's.
        own = getattr(env.unwrapped, "failure_margin", None)
        self.own_margin = own if own is not None and "failure_margin" not in problem_overrides else None
        self.margin_one = self.own_margin or (lambda s: float(problem.margin(torch.as_tensor(s[None]))[0]))
        self.problem = problem
        if isinstance(cert.value_function, NeuralValue):  # V = l + tau c O needs this problem's l
            cert.value_function.failure_margin = problem.margin
        self.policy = ValueGradientPolicy(cert.value_function, self.estimator)
        self.env, self.unwrapped = env, env.unwrapped
        self.args = (set_state, get_state, dict(problem_overrides))

    def rebind(self, cert):
        """The same env and hooks for another certificate (a copy, another policy)."""
        set_state, get_state, overrides = self.args
        return Binding(cert, self.env, set_state, get_state, **overrides)

    def capped(self, v: float, state: np.ndarray) -> float:
        return min(v, float(self.margin_one(state)))

    def margins(self, states: np.ndarray) -> np.ndarray:
        """l at [B, n] states, float64: the env's own, vectorised in numpy, where it is the problem's."""
        if self.own_margin is not None:
            return np.asarray(self.own_margin(states), dtype=np.float64)
        return self.problem.margin(torch.as_tensor(states)).double().numpy()

    def safe_action_at(self, value_function, state: np.ndarray) -> np.ndarray:
        """The safe action at one state, [m] numpy."""
        fast = getattr(value_function, "grad_one", None)
        if fast is not None and self.candidates is not None:
            # The estimator's own rule, argmax <p, f^(x, u)> over its fixed candidates,
            # in numpy for one state: ~0.2 ms here instead of ~1 ms through torch.
            p = fast(state)
            gains = [float(flow_one(self.box, self.problem, state, u) @ p) for u in self.candidates]
            if not all(map(math.isfinite, gains)):
                raise RuntimeError(f"the black box returned non-finite states from {state.tolist()}")
            return self.candidates[int(np.argmax(gains))].copy()
        x = torch.as_tensor(state)[None]
        p = torch.as_tensor(fast(state))[None] if fast else value_function.grad(x).to(x.dtype)
        return self.estimator.optimal_control(x, p.to(x.dtype))[0].numpy()


def check_matches(cert, env, problem) -> None:
    """Refuse an env whose problem or id is not the certificate's; warn on other parameters."""
    mine, theirs = cert.problem_data, problem_data(problem)
    wrong = [k for k in ("state_low", "state_high", "control_low", "control_high", "periodic_dims")
             if len(mine[k]) != len(theirs[k])
             or not np.allclose(np.asarray(mine[k], float), np.asarray(theirs[k], float), rtol=0, atol=1e-9)]
    env_id = env.spec.id if env.spec else None
    cert_id = cert.provenance.get("env_id")
    if cert_id and env_id and cert_id != env_id:
        wrong.insert(0, f"env id ({cert_id} vs {env_id})")
    if wrong:
        raise ValueError(f"this certificate was computed for another problem: {', '.join(wrong)} differ. "
                         f"Certify this env (safe-gym certify) or load the certificate made for it.")
    check_identity(cert, env)
    kwargs = env_parameters(env)
    recorded = cert.provenance.get("env_kwargs", kwargs)
    recorded = {k: v for k, v in recorded.items() if k not in NOT_DYNAMICS} if isinstance(recorded, dict) \
        else recorded
    if cert_id and kwargs != recorded:
        warnings.warn(f"env parameters {kwargs} differ from the certificate's "
                      f"{cert.provenance.get('env_kwargs')}; the guarantee is for the latter", stacklevel=4)


def check_identity(cert, env) -> None:
    """An env that names what it runs inside (``black_box_identity()``: the quadruped's policy
    and autoencoder) must run what the certificate was made with."""
    identity = getattr(env.unwrapped, "black_box_identity", None)
    if identity is None:
        return
    theirs, mine = identity(), cert.provenance.get("env_identity")
    if mine is not None and not (isinstance(mine, dict) and all(isinstance(v, str) for v in mine.values())):
        raise ValueError(f"this certificate's env_identity is not a name -> fingerprint table: {mine!r}")
    if mine is None:
        warnings.warn(f"this certificate records no black-box identity (made before certificates did), so "
                      f"it cannot be checked against the env's {theirs}", stacklevel=5)
        return
    wrong = sorted(k for k in mine if mine[k] != theirs.get(k))
    if wrong:
        raise ValueError(f"this certificate was computed for another black box: its {', '.join(wrong)} "
                         f"{[mine[k] for k in wrong]} differ from the env's {[theirs.get(k) for k in wrong]}. "
                         "Certify this env, or make the env with the files the certificate was made with.")
    unrecorded = sorted(set(theirs) - set(mine))
    if unrecorded:  # made before the env named these parts: what it names is checked, these cannot be
        warnings.warn(f"this certificate records no {', '.join(unrecorded)} of its black box (made before "
                      f"the env named them), so those are not checked", stacklevel=5)


def problem_data(problem) -> dict:
    """The JSON-able part of a ReachProblem (everything but the failure margin)."""
    return {"state_low": list(problem.state_box.low), "state_high": list(problem.state_box.high),
            "control_low": list(problem.control_box.low), "control_high": list(problem.control_box.high),
            "periodic_dims": list(problem.periodic_dims), "horizon": problem.horizon,
            "state_names": list(problem.state_names) if problem.state_names else None}


def env_parameters(env: gym.Env) -> dict:
    """The env's make() keywords the guarantee depends on (JSON-able): all but NOT_DYNAMICS."""
    kwargs = jsonable(env.spec.kwargs) if env.spec else {}
    return {k: v for k, v in kwargs.items() if k not in NOT_DYNAMICS}
