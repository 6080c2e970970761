"""What the filter's rules look through: the certificate's value at a state (by the
outside rule where the state leaves its box) and, where the env can be predicted,
the env one control period ahead.

Three ways to predict, chosen from what the env offers:

- ``simulate``: the env's own batched simulator (the bicycle, the car), from the
  state; a batch of candidate controls is one call.
- copies: a copy of the env put in the state (``reset(options={"state": x})`` or
  the ``set_state``/``get_state`` hooks) and stepped, reporting the env's failures and
  reward; used only where a probe shows that the copy reads back the state it was put in.
- full states: for an env whose state does not determine it (``partial_state``,
  the quadruped), a copy put in the live env's ``full_state``: it predicts what the
  env itself will do, reports the env's failures and earns the env's reward.
"""

from __future__ import annotations

import numpy as np

from safe_gym.blackbox import EnvBlackBox, _copy_env
from safe_gym.contract import has_full_state

__all__ = ["Foresight", "Moment"]


class Moment:
    """One step as the rules see it: the state as read, the state judged (clipped by the
    outside rule, else the same), V there, what a look-ahead starts from, the agent's action."""

    __slots__ = ("state", "judged", "value", "snapshot", "agent", "score", "predicted")

    def __init__(self, state, judged, value, snapshot, agent):
        self.state, self.judged, self.value, self.snapshot, self.agent = state, judged, value, snapshot, agent
        self.score = self.predicted = None  # the agent's score and V one period ahead, once admitted or refused


class Foresight:
    """The filter's view of one env: value, outside rule, prediction (see the module).

    threshold: V the filter keeps; candidates: [K, m] controls the rules hold (or None).
    ``hint`` is the held continuation that kept V up last (tried first next time),
    ``reward`` the env's reward of the last predicted period (through a copy only).
    """

    def __init__(self, env, certificate, threshold: float, outside, candidates, get_state=None, set_state=None):
        base = env.unwrapped
        self.env, self.cert, self.threshold, self.outside = env, certificate, float(threshold), outside
        self.candidates = candidates
        self.full = has_full_state(env)
        self._get_state = get_state or (lambda e: e.state)
        self.hint, self.reward = 0, float("nan")
        self._sim = self._box = None
        self._recent = {}  # the simulate path's predictions: state bytes -> {action bytes -> next state}
        if self.full:
            self._sim = _copy_env(env)
            self._sim.reset(seed=0)
            self.path = "full"
        elif hasattr(base, "simulate") and get_state is None and set_state is None:
            self._box = EnvBlackBox(env, dt=getattr(base, "dt", None))
            self.path = "simulate"
        else:
            self._box = _settable_box(env, certificate, get_state, set_state)
            self.path = "copies" if self._box is not None else None

    @property
    def period(self) -> float:
        """Seconds of one control period (the env's ``dt``, else the black box's step)."""
        dt = getattr(self.env.unwrapped, "dt", None)
        return float(dt if dt is not None else getattr(self._box, "dt", None) or 1.0)

    @property
    def can_predict(self) -> bool:
        return self.path is not None

    def read_state(self) -> np.ndarray:
        return np.asarray(self._get_state(self.env.unwrapped), dtype=np.float64)

    def snapshot(self, state: np.ndarray):
        """What a look-ahead starts from: the live env's full state, else ``state``."""
        return np.array(self.env.unwrapped.full_state, dtype=np.float64) if self.full else state

    def full_state(self) -> np.ndarray:
        return np.array(self.env.unwrapped.full_state, dtype=np.float64)

    # -- one control period ahead ------------------------------------------------------

    def advance(self, snapshot, action: np.ndarray):
        """(snapshot, state, failed) one control period after ``snapshot`` under ``action``.
        Through a copy (full states, or the copies path) the env's failure and reward come too."""
        if self.path == "simulate":
            ahead = self._simulated(np.asarray(snapshot, dtype=np.float64)[None],
                                    np.asarray(action, dtype=np.float64)[None])[0]
            return ahead, ahead, False
        if self.path == "copies":
            box = self._box
            box._set(box._copy, np.array(snapshot, dtype=np.float64))
            _, self.reward, _, _, info = box._copy.step(np.asarray(action).astype(box._action_dtype))
            ahead = np.asarray(box._get(box._copy), dtype=np.float64).reshape(-1)
            return ahead, ahead, bool(info.get("failure", False))
        sim = self._sim
        sim.reset(options={"full_state": snapshot})
        _, self.reward, _, _, info = sim.step(action)
        state = np.asarray(self._get_state(sim), dtype=np.float64)
        return np.array(sim.full_state, dtype=np.float64), state, bool(info.get("failure", False))

    def advance_batch(self, snapshots, actions: np.ndarray):
        """``advance`` for B (snapshot, action) pairs: (snapshots, states [B, n], failed [B]).
        On the simulate path one call of the env's simulator; else one copy step each."""
        if self.path == "simulate":
            ahead = self._simulated(np.asarray(snapshots, dtype=np.float64), np.asarray(actions, dtype=np.float64))
            return ahead, ahead, np.zeros(len(ahead), dtype=bool)
        out = [self.advance(s, a) for s, a in zip(snapshots, actions)]
        snaps = [o[0] for o in out]
        return (np.stack(snaps) if not self.full else snaps, np.stack([o[1] for o in out]),
                np.array([o[2] for o in out]))

    def forget(self) -> None:
        """Drop the remembered predictions (the filter calls it each step: they serve one step)."""
        self._recent.clear()

    def _simulated(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The env's simulator one period from [B, n] states under [B, m] actions, remembering
        the predictions from the last few states: the rules ask the same ones more than once a
        step (two rules the agent's action; an intervention and its fallback the same candidates).
        Only rows it has not seen are simulated, in one call."""
        if len(states) == 0 or not (states == states[0]).all():
            return np.asarray(self.env.unwrapped.simulate(states, actions, self._box.dt))
        start = states[0].tobytes()
        seen = self._recent.setdefault(start, {})
        if len(self._recent) > 4:
            del self._recent[next(iter(self._recent))]
        width = actions.shape[1] * 8
        raw = actions.tobytes()
        keys = [raw[i * width:(i + 1) * width] for i in range(len(actions))]
        new = [i for i, key in enumerate(keys) if key not in seen]
        if new:
            ahead = self.env.unwrapped.simulate(states[new] if len(new) > 1 else states[new[0]],
                                                actions[new] if len(new) > 1 else actions[new[0]], self._box.dt)
            for i, row in zip(new, np.asarray(ahead, dtype=np.float64).reshape(len(new), -1)):
                seen[keys[i]] = row
        return np.stack([seen[key] for key in keys])

    def advance_held(self, snapshots, actions: np.ndarray, periods: int):
        """``actions`` [B, m] held for ``periods`` control periods from B snapshots: (states
        [periods, B, n], failed [periods, B]) at the end of each period. One call of the env's
        ``simulate_held`` where it has one (the bicycle), else ``advance_batch`` period by period."""
        base = self.env.unwrapped
        if self.path == "simulate" and hasattr(base, "simulate_held"):
            states = np.asarray(base.simulate_held(np.asarray(snapshots, dtype=np.float64),
                                                   np.asarray(actions, dtype=np.float64), self._box.dt, periods))
            if states.shape[:2] != (periods, len(actions)):
                raise ValueError(f"simulate_held returned shape {states.shape} for {len(actions)} states held "
                                 f"{periods} periods; it must return [periods, B, n]")
            return states, np.zeros(states.shape[:2], dtype=bool)
        now, states, failed = snapshots, [], []
        for _ in range(periods):
            now, state, fail = self.advance_batch(now, actions)
            states.append(state)
            failed.append(fail)
        return np.stack(states), np.stack(failed)

    # -- judging a state -----------------------------------------------------------------

    def judge(self, state: np.ndarray, failed: bool) -> float:
        """V at a predicted state; -inf when it failed; outside the box by the outside rule."""
        if failed:
            return -np.inf
        cert = self.cert
        return cert.value_at(state) if cert.contains_at(state) else self.outside.value_outside(cert, state)

    def judge_batch(self, states: np.ndarray, failed: np.ndarray) -> np.ndarray:
        """``judge`` for [B, n] states: one batched value for those inside the box."""
        cert = self.cert
        out = np.full(len(states), -np.inf)
        inside = cert.contains_many(states) & ~failed
        if inside.any():
            out[inside] = cert.values_at(states[inside])
        beyond = np.flatnonzero(~inside & ~failed)
        if len(beyond) and self.outside.single in ("unsafe", "pass"):  # one verdict for all, at once
            out[beyond] = -np.inf if self.outside.single == "unsafe" else np.inf
            return out
        for i in beyond:
            out[i] = self.outside.value_outside(cert, states[i])
        return out


def _settable_box(env, cert, get_state, set_state) -> EnvBlackBox | None:
    """The copies black box if a copy put in a state of the certificate's box reads it back
    (else the env ignores the state it is given, and a prediction would be of another state)."""
    try:
        box = EnvBlackBox(env, path="copies", set_state=set_state, get_state=get_state)
        low, high = np.array(cert.problem_data["state_low"]), np.array(cert.problem_data["state_high"])
        probe = low + (high - low) * 0.37
        box._set(box._copy, probe.copy())
        back = np.asarray(box._get(box._copy), dtype=np.float64).reshape(-1)
    except Exception:  # noqa: BLE001 - an env that cannot be copied or set is predicted by nothing
        return None
    return box if back.shape == probe.shape and np.allclose(back, probe, rtol=1e-6, atol=1e-6) else None
