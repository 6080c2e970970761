"""What the filter applies when it refuses the agent's action.

``action(look, moment)`` returns the control; ``reset()`` forgets what an episode
kept; ``passed()`` is told when the agent's action went through. The wrapper copies
the rule it is given, so one rule object can configure many envs.
"""

from __future__ import annotations

import itertools

import numpy as np

from safe_gym.guard import guarded_action
from safe_gym.validate import integer

__all__ = ["CertificateAction", "NearestAdmissible"]


class CertificateAction:
    """The certificate's own safe action at the (judged) state: what its verification rolled
    out. ``guard=H`` (envs with a ``full_state``) overrules it where, held H periods from the
    live env's full state through a copy, it fails: the nearest candidate whose hold does not
    is applied (``safe_gym.guard``); verify with the same ``guard`` for the delta of that policy."""

    predicts = False

    def __init__(self, guard: int = 0) -> None:
        self.guard = integer("guard (control periods)", guard, low=0)

    def check(self, look) -> None:
        if self.guard and not look.full:
            raise ValueError(f"guard= looks ahead from the env's full state; {type(look.env.unwrapped).__name__} "
                             "has no partial state with a full_state")
        if self.guard and look.candidates is None:
            raise ValueError("guard= needs candidate controls to fall back on (a Ham-NN or Ham-CA certificate's, "
                             "or candidates=)")

    def action(self, look, moment) -> np.ndarray:
        action = look.cert.safe_action_at(moment.judged)
        if not self.guard:
            return action
        space = look.env.action_space
        scale = np.asarray(space.high - space.low, dtype=np.float64)
        return guarded_action(look._sim, look.full_state(), action.astype(look.candidates.dtype), look.candidates,
                              self.guard, scale)

    def reset(self) -> None:
        pass

    def passed(self) -> None:
        pass

    def __repr__(self) -> str:
        return f"CertificateAction(guard={self.guard})"


class NearestAdmissible:
    """The admissible action nearest to the agent's: the least the filter can change.

    Admissible: the admission rule (``admit``, default: the filter's own) scores it at the
    bar (for a look-ahead, V ahead stays at the threshold). Among ``candidates`` (default:
    ``per_axis`` points on each axis of the control box, its corners and centre among them,
    the agent's own value on each axis, and the certificate's own candidates) the admissible
    one nearest to the agent's action (Euclidean distance, each control coordinate over the
    box's width and times its ``weights``: a weight of 10 on a car's throttle makes the filter
    turn before it brakes), then along the segment from the agent's action to it the
    admissible point nearest to the agent's (``refine`` points, one batched prediction). Where
    no candidate is admissible: ``fallback`` (default: the certificate's action). Given its
    own ``admit``, the rule tries the agent's action first (a fallback that judges by a
    weaker rule than the filter's may let it through).

    Ties (a goal straight behind the obstacle, where turning left and right are equally
    far from driving straight on) go to the candidate nearest the control this rule applied
    last in the episode, so the filter keeps to the side it chose, and then to the first
    in the candidates' order (the lower value of the first control first).
    """

    predicts = True

    def __init__(self, candidates=None, per_axis: int = 5, refine: int = 8, fallback=None, weights=None,
                 admit=None) -> None:
        self.given, self.per_axis = candidates, integer("per_axis", per_axis, low=2)
        self.refine = integer("refine (points on the segment)", refine, low=0)
        self.fallback = fallback or CertificateAction()
        self.weights, self.admit = weights, admit
        if admit is not None and not getattr(admit, "predicts", False):
            raise ValueError("admit= takes a rule that predicts (a Lookahead): the candidates are judged ahead")
        self._last = None

    def check(self, look) -> None:
        space = look.env.action_space
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        if self.given is not None:
            grid = np.asarray(self.given, dtype=np.float64)
            if grid.ndim != 2 or grid.shape[1:] != space.shape or not len(grid) or not np.isfinite(grid).all() \
                    or ((grid < low) | (grid > high)).any():
                raise ValueError(f"candidates must be [K, {space.shape[0]}] finite controls in the action space")
        else:
            axes = [np.linspace(lo, hi, self.per_axis) for lo, hi in zip(low, high)]
            grid = np.array(list(itertools.product(*axes)))
            if look.candidates is not None:
                grid = np.unique(np.concatenate([grid, look.candidates]), axis=0)
        weights = np.ones(space.shape) if self.weights is None else np.asarray(self.weights, dtype=np.float64)
        if weights.shape != space.shape or not np.isfinite(weights).all() or (weights <= 0).any():
            raise ValueError(f"weights must be {space.shape[0]} positive numbers, one per control, got "
                             f"{self.weights!r}")
        self._grid, self._scale = grid, np.where(high > low, high - low, 1.0) / weights
        self._axes = None if self.given is not None else axes
        self.fallback.check(look)

    def action(self, look, moment) -> np.ndarray:
        admit, agent = self.admit or look.admit, moment.agent.astype(np.float64)
        grid = self._candidates(agent)
        distance = np.round(np.linalg.norm((grid - agent) / self._scale, axis=1), 9)
        side = np.zeros(len(grid)) if self._last is None else np.linalg.norm((grid - self._last) / self._scale, axis=1)
        grid = grid[np.lexsort((*grid.T[::-1], side, distance))]  # nearest, the side taken, the lowest first control
        grid = grid[np.r_[True, (grid[1:] != grid[:-1]).any(1)]]  # a candidate twice is tried once
        k = admit.first_admitted(look, moment, grid)
        if k is None:
            self._last = None
            return self.fallback.action(look, moment)
        target = grid[k]
        if self.refine:
            t = np.arange(1, self.refine + 1) / (self.refine + 1)
            points = agent + t[:, None] * (target - agent)
            j = admit.first_admitted(look, moment, points)
            if j is not None:
                target = points[j]
        self._last = target
        return target.copy()

    def _candidates(self, agent: np.ndarray) -> np.ndarray:
        """The candidates, unsorted and possibly twice (``action`` sorts them): the default grid
        with its axes through the agent's own values; the agent's own action first where this
        rule judges by its own ``admit``, else left out (refused)."""
        grid = self._grid
        if self._axes is not None:
            axes = [axis if (axis == a).any() else np.append(axis, a) for axis, a in zip(self._axes, agent)]
            product = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
            grid = np.concatenate([product, grid])
            grid = grid[(grid != agent).any(1)]
        return np.concatenate([agent[None], grid]) if self.admit is not None else grid

    def reset(self) -> None:
        self._last = None
        self.fallback.reset()

    def passed(self) -> None:
        pass

    def __repr__(self) -> str:
        weights = "" if self.weights is None else f", weights={list(self.weights)}"
        admit = "" if self.admit is None else f", admit={self.admit!r}"
        return (f"NearestAdmissible(per_axis={self.per_axis}, refine={self.refine}{weights}{admit}, "
                f"fallback={self.fallback!r})")
