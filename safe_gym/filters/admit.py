"""How the filter admits the agent's action: by V now, or by V ahead through the black box.

Each rule scores actions: a score >= the threshold (plus the rule's margin) admits.
``score`` is the agent's; ``first_admitted`` finds the first of a batch of candidate
controls that the same score admits (what an intervention picks among).
"""

from __future__ import annotations

import numpy as np

from safe_gym.filters.continuations import recoverable
from safe_gym.validate import integer, number

__all__ = ["CONTINUATIONS", "Lookahead", "ValueCheck"]

CONTINUATIONS = ("held", "any")


def _margin(margin) -> float:
    return number("margin (in V's units)", margin, low=0)


class ValueCheck:
    """Admit while V(x) >= threshold + margin: the paper's rule. The action is not looked
    at, so the margin has to cover how far V can fall in one control period under any
    action (on the bicycle up to about v dt = 0.25 at 5 m/s and dt = 0.05 s). For envs the
    filter cannot predict; a look-ahead measures that fall instead."""

    predicts = False

    def __init__(self, margin: float = 0.0) -> None:
        self.margin = _margin(margin)

    def bar(self, look) -> float:
        return look.threshold + self.margin

    def score(self, look, moment, action: np.ndarray) -> tuple[float, float | None]:
        """(score, predicted V one period ahead or None): here V now, whatever the action."""
        return moment.value, None

    def first_admitted(self, look, moment, actions: np.ndarray) -> int | None:
        return 0 if len(actions) and moment.value >= self.bar(look) else None

    def __repr__(self) -> str:
        return f"ValueCheck(margin={self.margin:g})"


class Lookahead:
    """Admit the agent's action if V stays >= threshold + margin over the next ``depth``
    control periods: the action for one period through the black box (or an env copy),
    then, for depth d > 1, a continuation that keeps V there for the d - 1 periods after.

    continuations="held" (the default): some candidate control held for the d - 1
    periods (k (d - 1) periods at most, for k candidates; the one that did last time is
    tried first). "any": some sequence of candidates, one per period (1 + k + ... +
    k^(d-1) periods). A step the env reports as a failure scores -inf; a state leaving
    the box is judged by the outside rule. ``candidates`` [K, m]: the controls a
    continuation (and a hold-choosing intervention) holds; default: the certificate's
    (Ham-CA: the control box's corners), else its Ham-NN classifier's control set.
    """

    predicts = True

    def __init__(self, depth: int = 2, continuations: str = "held", margin: float = 0.0, candidates=None) -> None:
        depth = integer("depth (control periods)", depth, low=1)
        if continuations not in CONTINUATIONS:
            raise ValueError(f"continuations must be one of {CONTINUATIONS}, got {continuations!r}")
        self.depth, self.continuations, self.margin = int(depth), continuations, _margin(margin)
        self.candidates = candidates

    def bar(self, look) -> float:
        return look.threshold + self.margin

    def score(self, look, moment, action: np.ndarray) -> tuple[float, float]:
        """(the worst V over ``depth`` periods from the moment under ``action`` first, V one period ahead)."""
        return self.tree(look, moment.snapshot, action, self.depth, with_value=True)

    def tree(self, look, snapshot, action: np.ndarray, depth: int, with_value: bool = False):
        """The worst V over ``depth`` periods: ``action`` for the first, then the best continuation."""
        ahead, state, failed = look.advance(snapshot, action)
        value = look.judge(state, failed)
        score, bar = value, self.bar(look)
        if depth > 1 and look.candidates is not None and value >= bar:
            if self.continuations == "held":
                score = min(value, recoverable(look, ahead, depth - 1, bar))
            else:
                score = min(value, max(self.tree(look, ahead, u, depth - 1) for u in look.candidates))
        return (score, value) if with_value else score

    def first_admitted(self, look, moment, actions: np.ndarray) -> int | None:
        """The index of the first of ``actions`` [K, m] that ``score`` admits, or None: the first
        period of all of them in one prediction, then the continuations one action at a time in
        order, only until one is admitted (an intervention asks this of candidates nearest first)."""
        snaps, states, failed = look.advance_batch([moment.snapshot] * len(actions), actions)
        first, bar = look.judge_batch(states, failed), self.bar(look)
        for i in np.flatnonzero(first >= bar):
            if self.depth == 1 or look.candidates is None:
                return int(i)
            if self.continuations == "held":
                rest = recoverable(look, snaps[i], self.depth - 1, bar)
            else:
                rest = max(self.tree(look, snaps[i], u, self.depth - 1) for u in look.candidates)
            if rest >= bar:
                return int(i)
        return None

    def __repr__(self) -> str:
        given = "" if self.candidates is None else f", candidates={np.asarray(self.candidates).tolist()}"
        return f"Lookahead(depth={self.depth}, continuations={self.continuations!r}, margin={self.margin:g}{given})"
