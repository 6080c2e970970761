"""An intervention that prefers, among the safe holds, the one the agent or the task likes best."""

from __future__ import annotations

import numpy as np

from safe_gym.filters.continuations import held
from safe_gym.filters.holds import SafestHold
from safe_gym.validate import integer, number

__all__ = ["PREFERENCES", "PreferredHold"]

PREFERENCES = ("agent", "reward")


class PreferredHold(SafestHold):
    """Of the candidates whose d-period hold keeps V at the threshold (where V is below it
    already, at V now or above: a hold that does not make things worse), apply the one after
    which the agent's action scores best (``prefer="agent"``: its look-ahead from where the
    hold ends) or whose d periods earn the env the most reward (``"reward"``, summed through
    the copy: look-aheads through env copies only); ties to the safer hold; none qualifying: the
    safest hold (``SafestHold``). In front of an obstacle the agent walks straight at, the
    safest hold is to stand, for good; the task's reward picks the slow walk past it.

    ``reentry=N`` ("reward"): where the qualifying holds earn no reward (standing), a hold
    also qualifies if, through the copy, it gets back to V >= threshold within N periods,
    never failing nor dipping below ``floor`` on the way (default 0: the value's own safe
    set): held for its d periods, then one held candidate for the rest. Only its first
    period is applied and the plan is made again next step. It trusts the copy between the
    two sets (exact for a deterministic env); its plans pass closer to the failure set.
    """

    def __init__(self, prefer: str = "agent", commit: bool = False, reentry: int = 0, floor: float = 0.0,
                 fallback=None) -> None:
        super().__init__(commit=commit, fallback=fallback)
        if prefer not in PREFERENCES:
            raise ValueError(f"prefer must be one of {PREFERENCES}, got {prefer!r}")
        reentry = integer("reentry (control periods; 0: off)", reentry, low=0)
        floor = number("floor (a value of V)", floor)
        if floor and not reentry:
            raise ValueError("floor is the floor of reentry's plans: give reentry=N too")
        if reentry and prefer != "reward":
            raise ValueError("reentry admits holds that dip below the threshold where the copy shows them getting "
                             "back, when the safe holds earn no reward: it is for prefer='reward'")
        self.prefer, self.reentry, self.floor = prefer, int(reentry), float(floor)

    def check(self, look) -> None:
        if look.admit.continuations != "held":
            raise ValueError("PreferredHold chooses among held candidates: it is for Lookahead(continuations='held')")
        if self.prefer == "reward" and look.path not in ("full", "copies"):
            raise ValueError("prefer='reward' sums the env's reward along a look-ahead through a copy of the env: it "
                             "is for envs predicted through copies (a full_state, or set_state/get_state hooks), "
                             "not through a simulate() that returns no reward")
        super().check(look)

    def preferred(self, look, moment) -> int | None:
        floor, keys, hint, depth = min(look.threshold, moment.value), {}, look.hint, look.admit.depth
        for k, u in enumerate(look.candidates):
            worst, end, reward = held(look, moment.snapshot, u, depth, floor=floor, end=True)
            if worst >= floor:
                keys[k] = (reward if self.prefer == "reward" else look.admit.tree(look, end, moment.agent, depth),
                           worst)
            look.hint = hint  # every candidate scored from the same hint: the ranking is fair
        if self.reentry and all(key[0] <= 0 for key in keys.values()):  # the safe holds stand still
            for k, u in enumerate(look.candidates):
                worst, reward = (-np.inf, None) if k in keys else self._reentering(look, moment.snapshot, u)
                if worst > -np.inf:
                    keys[k] = (reward, worst)
        return max(keys, key=keys.__getitem__) if keys else None

    def _reentering(self, look, snapshot, action: np.ndarray):
        """(worst V, reward) over ``action`` held d periods if it reaches V >= threshold within
        N periods with V >= floor on the way (in those d periods, or after them under one held
        candidate), else (-inf, -inf)."""
        worst, reward, reached, depth = np.inf, 0.0, False, look.admit.depth
        for period in range(depth):
            snapshot, state, failed = look.advance(snapshot, action)
            value = look.judge(state, failed)
            if value < self.floor:  # failed, or below the floor (0: the value's own safe set)
                return -np.inf, -np.inf
            worst, reward = min(worst, value), reward + look.reward
            reached = reached or (value >= look.threshold and period < self.reentry)
        periods = self.reentry - depth
        if not reached and periods > 0:
            reached = any(self._reaches(look, snapshot, u, periods) for u in look.candidates)
        return (worst, reward) if reached else (-np.inf, -np.inf)

    def _reaches(self, look, snapshot, action: np.ndarray, periods: int) -> bool:
        """Whether ``action`` held from ``snapshot`` reaches V >= threshold within ``periods``
        periods, V >= floor (no failure) until then."""
        for _ in range(periods):
            snapshot, state, failed = look.advance(snapshot, action)
            value = look.judge(state, failed)
            if value < self.floor:
                return False
            if value >= look.threshold:
                return True
        return False

    def __repr__(self) -> str:
        return (f"PreferredHold(prefer={self.prefer!r}, commit={self.commit}, reentry={self.reentry}, "
                f"floor={self.floor:g}, fallback={self.fallback!r})")
