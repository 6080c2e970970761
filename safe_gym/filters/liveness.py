"""Admission that keeps a way round the obstacle open, not only a way to stop.

A least-restrictive filter admits an agent that ignores the obstacle until only braking
keeps V at the threshold. A car that brakes to a stop facing the obstacle, with no reverse
gear, has no admissible way forward left: safe, and stuck for good (bench/filter.py: 0 %
goals). ``KeepsMoving`` refuses the agent earlier, while a *way out* (a hold of one of
``holds``, the bicycle's full-lock turns at constant speed) still keeps V at the threshold,
so that the nearest admissible action is a turn and the car slides round the obstacle.
"""

from __future__ import annotations

import numpy as np

from safe_gym.filters.admit import Lookahead

__all__ = ["KeepsMoving"]

CHUNK = 512  # states judged in one call at least (_worst_along)
RETRY = 5  # control periods: after a search that found no way out, the safety rule alone until the 5th step


class KeepsMoving:
    """Admit an action when ``safety`` admits it (default ``Lookahead()``, the filter's
    default rule, whose guarantee it keeps) and, one period after it, one of ``holds``
    [K, m] held for ``seconds`` keeps V >= the threshold at the end of each control period.

    ``seconds``: a number, or a function of the state now (the bicycle's preset: the time
    its speed takes to drive 2 m, so that the way out is judged over the same stretch of road
    at any speed). Where no candidate keeps a way out, an intervention that judges by
    ``safety`` alone (``NearestAdmissible(admit=...)`` as the fallback) takes over. A dead end
    lasts: for the ``RETRY`` - 1 steps after a search that found no way out (or until the
    episode ends) the rule judges by ``safety`` alone, which applies what the fallback would
    (a futile search costs some 9 ms, and a PPO agent learning on the bicycle ran one on 17 %
    of its steps). Safety is ``safety``'s either way.
    """

    predicts = True
    candidates = None  # the continuations of ``safety`` are the certificate's own

    def __init__(self, holds, seconds, safety=None) -> None:
        self.holds = np.asarray(holds, dtype=np.float64)
        if self.holds.ndim != 2 or not len(self.holds) or not np.isfinite(self.holds).all():
            raise ValueError(f"holds must be [K, m] finite controls, got {holds!r}")
        if not callable(seconds) and not (isinstance(seconds, (int, float)) and seconds > 0):
            raise ValueError(f"seconds must be a positive number or a function of the state, got {seconds!r}")
        self.seconds, self.safety = seconds, safety or Lookahead()
        if not getattr(self.safety, "predicts", False):
            raise ValueError("safety= takes a Lookahead: the way out is predicted, so is the step before it")
        self.margin = self.safety.margin
        self._hint = 0  # the hold that kept a way out last (tried first, alone, for the agent's action)
        self._skip = 0  # steps left to judge by the safety rule alone, after a search found no way out
        self._alone = False  # this step is one of them

    def reset(self) -> None:
        """A new episode: no dead end remembered."""
        self._skip, self._alone = 0, False

    def bar(self, look) -> float:
        return self.safety.bar(look)

    def score(self, look, moment, action: np.ndarray) -> tuple[float, float]:
        """(the smaller of V one period ahead and the best hold's worst V after it, V one period
        ahead); the safety rule's score alone in a dead end's ``RETRY`` - 1 steps. A hold that
        keeps a way out is itself a continuation that keeps V at the bar for as long as the
        safety rule's look-ahead asks (its ``depth`` - 1 periods, fewer than the hold's), so
        the safety rule's own continuations are searched only where the hold is shorter."""
        self._alone, self._skip = self._skip > 0, max(0, self._skip - 1)
        ahead, state, failed = look.advance(moment.snapshot, np.asarray(action, dtype=np.float64))
        if self._alone or not self._covers(look, moment):
            score, value = self.safety.score(look, moment, action)  # its first period: the same prediction
        else:
            score = value = look.judge(state, failed)
        if self._alone or score < self.bar(look):
            return score, value
        snaps = [ahead]
        first = float(self.way_out(look, moment, snaps, [self._hint])[0])  # the hold that did last, alone
        if first >= self.bar(look):
            return min(score, first), value
        others = [k for k in range(len(self.holds)) if k != self._hint]
        if not others:
            return min(score, first), value
        best = self.way_out(look, moment, snaps, others, each=True)[0]
        if best.max() >= self.bar(look):
            self._hint = others[int(np.argmax(best))]
        return min(score, max(first, float(best.max()))), value

    def first_admitted(self, look, moment, actions: np.ndarray) -> int | None:
        """The first of ``actions`` [K, m] that keeps a way out (and that the safety rule admits,
        where the hold is shorter than its look-ahead): the first period of all of them in one
        prediction, then the holds of those it leaves above the bar in blocks (the nearest 8,
        24 more, the rest: an intervention asks this of candidates nearest first, and the first
        block usually holds the answer); the safety rule's own answer in a dead end's
        ``RETRY`` - 1 steps."""
        if self._alone:
            return self.safety.first_admitted(look, moment, actions)
        snaps, states, failed = look.advance_batch([moment.snapshot] * len(actions), actions)
        bar, covers = self.bar(look), self._covers(look, moment)
        near = np.flatnonzero(look.judge_batch(states, failed) >= bar)
        for block in (near[:8], near[8:32], near[32:]):
            if not len(block):
                continue
            live = block[self.way_out(look, moment, _take(snaps, block)) >= bar]
            for i in live:
                if covers or self.safety.first_admitted(look, moment, actions[i:i + 1]) is not None:
                    return int(i)
        self._skip = RETRY - 1
        return None

    def _periods(self, look, moment) -> int:
        """The hold's control periods at this moment (``seconds`` checked)."""
        seconds = self.seconds(moment.state) if callable(self.seconds) else self.seconds
        if not (isinstance(seconds, (int, float, np.floating)) and np.isfinite(seconds) and seconds > 0):
            raise ValueError(f"KeepsMoving's seconds gave {seconds!r} at state {np.asarray(moment.state).tolist()}: "
                             "it must be a positive finite number of seconds")
        return max(1, round(seconds / look.period))

    def _covers(self, look, moment) -> bool:
        """Whether the hold lasts as long as the safety rule's continuations (depth - 1 periods)."""
        return self._periods(look, moment) >= getattr(self.safety, "depth", 1) - 1

    def way_out(self, look, moment, snaps, holds=None, each: bool = False) -> np.ndarray:
        """[B]: for each snapshot, the best over ``holds`` (indices; default all) of the worst V
        along the hold ([B, K] each, with ``each``), judged at the end of every control period
        (every one: judged at every other, the filter missed the dip of V a turn passes through
        and let the bicycle into dead ends), in one batch."""
        chosen = self.holds if holds is None else self.holds[list(holds)]
        count, k = len(snaps), len(chosen)
        now = _take(snaps, np.repeat(np.arange(count), k))
        controls = np.tile(chosen, (count, 1))
        states, failed = look.advance_held(now, controls, self._periods(look, moment))
        worst = _worst_along(look, states, failed, self.bar(look))
        return worst.reshape(count, k) if each else worst.reshape(count, k).max(1)

    def __repr__(self) -> str:
        return f"KeepsMoving(holds={self.holds.tolist()}, seconds={self.seconds!r}, safety={self.safety!r})"


def _worst_along(look, states, failed, bar: float) -> np.ndarray:
    """[B]: the worst V over the periods of [P, B, n] predicted states, judged in chunks of
    periods that double, each only for the holds still at or above ``bar``: a turn into a
    dead end falls below it within a quarter of its hold (the median, a random agent's), and
    judging is most of a way-out's cost. A chunk holds ``CHUNK`` states at least (a judging
    call costs some 100 us whatever its size). Exact where it is >= ``bar``; below, the worst
    V of the periods judged, still below ``bar``."""
    periods, count = failed.shape
    worst, alive, start, size = np.full(count, np.inf), np.arange(count), 0, 2
    while start < periods and len(alive):
        size = max(size, -(-CHUNK // len(alive)))
        stop = min(periods, start + size)
        chunk = states[start:stop, alive].reshape(-1, states.shape[-1])
        judged = look.judge_batch(chunk, failed[start:stop, alive].reshape(-1)).reshape(stop - start, -1)
        worst[alive] = np.minimum(worst[alive], judged.min(0))
        alive = alive[worst[alive] >= bar]
        start, size = stop, 2 * size
    return worst


def _take(snaps, index):
    """Rows of a batch of snapshots: an array's, or a list's (full states)."""
    return snaps[index] if isinstance(snaps, np.ndarray) else [snaps[i] for i in index]
