"""Held continuations: a candidate control held for some control periods from a predicted
state, the look-ahead's check that the state it reaches can still be kept safe."""

from __future__ import annotations

import numpy as np

__all__ = ["held", "recoverable"]


def held(look, snapshot, action: np.ndarray, periods: int, floor: float, end: bool = False):
    """Through ``look`` (a ``Foresight``): the worst V over ``periods`` periods with ``action``
    held; it stops as soon as that is below ``floor`` (the result then only says so). ``end``:
    (worst V, the snapshot the hold ends in, the env's reward summed over the hold)."""
    worst, reward = np.inf, 0.0
    for _ in range(periods):
        snapshot, state, failed = look.advance(snapshot, action)
        worst, reward = min(worst, look.judge(state, failed)), reward + look.reward
        if worst < floor:
            break
    return (worst, snapshot, reward) if end else worst


def recoverable(look, snapshot, periods: int, floor: float) -> float:
    """Through ``look`` (a ``Foresight``): the worst V of the first held candidate that keeps V >= floor for ``periods``
    periods (tried from ``hint``, the last one that did), else the best worst V below it
    (on the simulate path the hint alone, then the others in one batch; through copies
    one at a time, each stopping once it is below the floor)."""
    candidates = look.candidates
    order = sorted(range(len(candidates)), key=lambda k: k != look.hint)
    if look.path == "simulate" and len(order) > 1:  # the hint alone, then all the others at once
        first = held(look, snapshot, candidates[order[0]], periods, floor=floor)
        if first >= floor:
            return first
        rest = np.array(order[1:])
        now, worst = np.repeat(np.asarray(snapshot)[None], len(rest), 0), np.full(len(rest), np.inf)
        for _ in range(periods):
            now, states, failed = look.advance_batch(now, candidates[rest])
            worst = np.minimum(worst, look.judge_batch(states, failed))
        kept = np.flatnonzero(worst >= floor)
        if len(kept):
            look.hint = int(rest[kept[0]])
            return float(worst[kept[0]])
        return float(max(first, worst.max()))
    best = -np.inf
    for k in order:
        worst = held(look, snapshot, candidates[k], periods, floor=floor)
        if worst >= floor:
            look.hint = k
            return worst
        best = max(best, worst)
    return best
