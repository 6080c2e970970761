"""What the filter uses when it is told nothing: its threshold, its rules, and the
presets of systems that need their own (the quadruped's)."""

from __future__ import annotations

import warnings

from safe_gym.filters.admit import Lookahead, ValueCheck
from safe_gym.filters.intervene import CertificateAction, NearestAdmissible
from safe_gym.filters.liveness import KeepsMoving
from safe_gym.filters.prefer import PreferredHold
from safe_gym.validate import number

__all__ = ["PRESETS", "UNVERIFIED_MARGIN", "UnverifiedCertificateWarning", "completed", "default_threshold",
           "preset", "threshold_for"]

# The threshold in place of a verified delta, in V's units (l's: metres for this package's
# systems): room for a grid's interpolation error and a held control. On the bicycle a
# look-ahead of depth 2 at this margin kept 1,000 random agents out of the obstacle.
UNVERIFIED_MARGIN = 0.05


class UnverifiedCertificateWarning(UserWarning):
    """The filter was given a certificate no verification has given a threshold."""


def threshold_for(cert, threshold=None) -> float:
    """The filter's threshold: ``threshold`` (finite; a warning where it is below the verified
    delta), else the certificate's delta (``default_threshold``)."""
    chosen = number("threshold (a NaN would switch the filter off)",
                    default_threshold(cert, stacklevel=4) if threshold is None else threshold)
    if threshold is not None and cert.epsilon is not None and chosen < cert.threshold:
        warnings.warn(f"threshold {chosen:g} is below the certificate's verified delta {cert.threshold:g}: the "
                      "verification does not cover the states it admits", stacklevel=3)
    return chosen


def default_threshold(cert, stacklevel: int = 3) -> float:
    """The certificate's verified delta; for an unverified one, a warning and UNVERIFIED_MARGIN."""
    if cert.epsilon is not None:
        return float(cert.threshold)
    warnings.warn(f"this certificate is not verified: the filter keeps V >= {UNVERIFIED_MARGIN:g} "
                  "(UNVERIFIED_MARGIN) in place of a verified threshold, with no guarantee. Verify it "
                  "(safe_gym.verify, or safe-gym verify) for a threshold with one.",
                  UnverifiedCertificateWarning, stacklevel=stacklevel)
    return UNVERIFIED_MARGIN


def _quadruped() -> dict:
    """The quadruped's filter: a 5-period look-ahead through full-state copies over nine
    commands, the hold that earns the task most (committed, with re-entry plans of 20 periods,
    2 s, above V = 0.05 where the safe holds stand still: with plans of 10 periods the walker
    fell short of the goal in 12 of the bench's 100 runs, with 20 in 2), the fall-guarded certificate action as
    the last resort, and speeds judged at the box's nearest state (its walking overshoots them
    beside an obstacle). bench/quadruped.py --preset measures it."""
    commands = [[v, w] for v in (1.5, 0.0, 0.5) for w in (-1.0, 0.0, 1.0)]
    return {"admit": Lookahead(depth=5, continuations="held", candidates=commands),
            "intervene": PreferredHold("reward", commit=True, reentry=20, floor=0.05,
                                       fallback=CertificateAction(guard=10)),
            "outside": "clip"}


def _two_metres(state) -> float:
    """Seconds the bicycle's speed takes to drive 2 m (4 s at most, below 0.5 m/s)."""
    return min(4.0, 2.0 / max(float(state[2]), 0.5))


def _bicycle() -> dict:
    """The bicycle's filter: a car with no reverse gear that brakes to a stop facing the obstacle
    is stuck there, so the agent is refused while a full-lock turn at constant speed, held for
    the next 2 m, still keeps V at the threshold (``KeepsMoving``; 2 m: over 4 m the turn does
    not fit between the obstacle and the box's edge, and the car is pushed out of the arena),
    and the filter then turns rather than brakes (a throttle change weighs ten times a steering
    change). Where no turn keeps a way out, the nearest action the default look-ahead admits,
    the agent's own first. bench/pursuit_liveness.py measures it against the defaults."""
    holds = [[0.0, -2.0], [0.0, 2.0]]
    safety = Lookahead()
    return {"admit": KeepsMoving(holds, seconds=_two_metres, safety=safety),
            "intervene": NearestAdmissible(per_axis=9, refine=0, weights=(10.0, 1.0),
                                           fallback=NearestAdmissible(per_axis=9, refine=0, weights=(10.0, 1.0),
                                                                      admit=safety))}


def _parking() -> dict:
    """highway-env's parking lot: a 3-period look-ahead. Its control period is 0.2 s, in which
    full throttle changes the speed by 1 m/s; two periods notice too late that a car reversing
    slowly towards a parked one cannot stop short of it (5 crashes in 200 random episodes at
    depth 2, none at depth 3: bench/parking.py)."""
    return {"admit": Lookahead(depth=3)}


# env id -> a function returning its rules {"admit", "intervene", "outside"}.
PRESETS = {"safe_gym/Quadruped-v0": _quadruped, "safe_gym/Parking-v0": _parking, "safe_gym/Bicycle-v0": _bicycle}


def preset(env) -> dict:
    """The rules of the env's preset ({} when it has none): its own ``filter_preset`` (an adapted
    env's, ``safe_gym.adapt(..., filter_preset=...)``), else the one PRESETS holds for its id."""
    own = getattr(env.unwrapped, "filter_preset", None)
    if own is not None:
        return dict(own)
    spec = getattr(env, "spec", None)
    make = PRESETS.get(spec.id) if spec is not None else None
    return make() if make is not None else {}


def completed(look, admit, intervene) -> tuple:
    """(admit, intervene) with the defaults where None: a look-ahead of depth 2 and the nearest
    admissible action where the env can be predicted, else the value check and the
    certificate's action."""
    if admit is None:
        admit = Lookahead() if look.can_predict else ValueCheck()
    if not hasattr(admit, "predicts") or not hasattr(admit, "score"):
        raise TypeError(f"admit= takes a rule of safe_gym.filters (Lookahead(...), ValueCheck(...)), got {admit!r}")
    if intervene is None:
        intervene = NearestAdmissible() if admit.predicts else CertificateAction()
    if not hasattr(intervene, "predicts") or not hasattr(intervene, "check"):
        raise TypeError("intervene= takes a rule of safe_gym.filters (NearestAdmissible(...), CertificateAction(...), "
                        f"SafestHold(...), PreferredHold(...)), got {intervene!r}")
    if intervene.predicts and not admit.predicts:
        raise ValueError(f"{type(intervene).__name__} chooses among predicted actions: use it with a Lookahead, "
                         "not a ValueCheck")
    if admit.predicts and not look.can_predict:
        raise ValueError(f"{type(look.env.unwrapped).__name__} cannot be predicted (no simulate, no full_state, and a "
                         "copy does not read back a state it is put in): use admit=ValueCheck(margin=...), or "
                         "pass set_state=/get_state=")
    if look.outside.clips and admit.predicts and not look.full:
        raise ValueError("outside='clip' judges a state at the box's nearest one: for ValueCheck (or a look-ahead "
                         "from full states); a look-ahead predicts from the state itself")
    return admit, intervene
