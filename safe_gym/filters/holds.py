"""An intervention that holds one of the candidate controls: the one the look-ahead ranks safest."""

from __future__ import annotations

import numpy as np

from safe_gym.filters.continuations import held
from safe_gym.filters.intervene import CertificateAction

__all__ = ["SafestHold"]


class SafestHold:
    """The candidate the look-ahead ranks safest: with held continuations, the one that held
    for the look-ahead's d periods keeps the worst V highest (a committed manoeuvre, where a
    greedy choice from a value that wavers with a gait alternates stop and go); with "any"
    continuations, the one whose look-ahead score is highest. ``commit=True`` (held) keeps an
    intervention's candidate on the steps after it while the agent's action is still refused
    and its d-period hold keeps V at the threshold. Where every candidate fails or leaves the
    box: ``fallback`` (default: the certificate's action)."""

    predicts = True

    def __init__(self, commit: bool = False, fallback=None) -> None:
        self.commit, self.fallback, self._committed = bool(commit), fallback or CertificateAction(), None

    def check(self, look) -> None:
        if self.commit and look.admit.continuations != "held":
            raise ValueError("commit=True commits to a held candidate: it is for Lookahead(continuations='held')")
        self.fallback.check(look)

    def action(self, look, moment) -> np.ndarray:
        candidates, depth = look.candidates, look.admit.depth
        if candidates is None:
            return self.fallback.action(look, moment)
        if look.admit.continuations == "held":
            k = self._committed
            if k is not None and held(look, moment.snapshot, candidates[k], depth, floor=look.threshold) \
                    >= look.threshold:
                return candidates[k].copy()  # the manoeuvre under way is still safe: keep it
            k = self.preferred(look, moment)
            if k is not None:
                self._committed = k if self.commit else None
                return candidates[k].copy()
            scores, best = [], -np.inf
            for u in candidates:  # branch and bound: a hold stops once it is below the best so far
                scores.append(held(look, moment.snapshot, u, depth, floor=best))
                best = max(best, scores[-1])
        else:
            scores = [look.admit.tree(look, moment.snapshot, u, depth) for u in candidates]
        if max(scores) == -np.inf:  # every candidate fails or leaves the box
            self._committed = None
            return self.fallback.action(look, moment)
        k = int(np.argmax(scores))
        self._committed = k if self.commit else None
        return candidates[k].copy()

    def preferred(self, look, moment) -> int | None:
        """A subclass's pick among the holds before the safest (``PreferredHold``); here none."""
        return None

    def reset(self) -> None:
        self._committed = None
        self.fallback.reset()

    def passed(self) -> None:
        self._committed = None  # a manoeuvre lasts while the agent's action is refused

    def __repr__(self) -> str:
        return f"{type(self).__name__}(commit={self.commit}, fallback={self.fallback!r})"
