"""A short look-ahead that overrules a safe action about to fail.

The quadruped's x_c leaves its legs out, so no value of x_c sees a fall coming:
the same x_c falls under a turning command from one set of legs and walks on
from another. What does see it is the env itself, run from its full state. The
guard holds the safe policy's command for a few control periods through a copy
of the env; if the env reports a failure (a fall, or a collision) within them,
it applies instead the candidate command nearest to it whose hold does not fail.
The verification rolls out the guarded policy (``verify(..., VerifySettings(guard=))``)
and the filter applies the same one where it applies the certificate's action
(``SafetyFilterWrapper(..., guard=)``: value mode's interventions, a look-ahead's
fallback), so in value mode the delta it filters with is the delta of what it does.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["candidate_controls", "check_guard", "guarded_action", "holds_without_failure"]


def check_guard(guard, env, candidates) -> int:
    """``guard`` as a number of periods (0: no guard); raises ValueError where it cannot run."""
    if isinstance(guard, bool) or not isinstance(guard, (int, np.integer)) or guard < 0:
        raise ValueError(f"guard must be an integer >= 0 (control periods), got {guard!r}")
    if guard and not hasattr(env.unwrapped, "full_state"):
        raise ValueError(f"guard= looks ahead from the env's full state; {type(env.unwrapped).__name__} "
                         "has no full_state")
    if guard and candidates is None:
        raise ValueError("guard= needs candidate controls to fall back on (a Ham-NN or Ham-CA certificate's, "
                         "or candidates=)")
    return int(guard)


def holds_without_failure(sim, full_state, action: np.ndarray, periods: int) -> bool:
    """Whether ``action``, held for ``periods`` control periods from ``full_state``
    through ``sim`` (an unwrapped copy of the env), runs without a failure the env reports."""
    sim.reset(options={"full_state": full_state})
    for _ in range(periods):
        _, _, terminated, _, info = sim.step(action)
        if info.get("failure", False):
            return False
        if terminated:  # the goal: nothing further to judge
            return True
    return True


def guarded_action(sim, full_state, action: np.ndarray, candidates: np.ndarray, periods: int,
                   scale: np.ndarray) -> np.ndarray:
    """``action`` if its ``periods``-period hold does not fail; else the candidate nearest
    to it (in the L1 distance of each control coordinate over ``scale``, the control box's
    widths; ties to the earlier candidate) whose hold does not fail; ``action`` if every one
    fails (nothing held avoids it)."""
    action = np.asarray(action, dtype=candidates.dtype)
    if holds_without_failure(sim, full_state, action, periods):
        return action
    distance = (np.abs(candidates - action) / scale).sum(axis=1)
    for k in np.argsort(distance, kind="stable"):
        if np.array_equal(candidates[k], action):
            continue  # held already
        if holds_without_failure(sim, full_state, candidates[k], periods):
            return candidates[k].copy()
    return action


def candidate_controls(cert, candidates, space) -> np.ndarray | None:
    """[K, m] controls in the action space's dtype, or None: ``candidates``, else the
    certificate's fixed ones, else the control set of its Ham-NN classifier."""
    if candidates is None:
        candidates = cert.candidate_controls
    if candidates is None and cert.learned is not None:
        candidates = cert.learned.control_set
    if candidates is None:
        return None
    out = np.asarray(candidates, dtype=space.dtype)
    if out.ndim != 2 or out.shape[1:] != space.shape or len(out) == 0 or not np.isfinite(out).all():
        raise ValueError(f"candidates must be [K, {space.shape[0]}] finite controls, got shape {out.shape}")
    if isinstance(space, gym.spaces.Box) and not ((out >= space.low) & (out <= space.high)).all():
        raise ValueError(f"candidates must lie in the action space [{space.low}, {space.high}]")
    return out
