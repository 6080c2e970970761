"""What the filter does with a state outside the certificate's box."""

from __future__ import annotations

import numpy as np

__all__ = ["OutsideBox", "RULES"]

RULES = ("unsafe", "pass", "clip")


class OutsideBox:
    """The rule for a state outside the certificate's box (the live state, or a predicted one).

    "unsafe" (the default): the filter intervenes; a predicted state there scores -inf.
    "pass": the agent acts (for a box drawn wide enough around the failure set that
    leaving it means being far from it); a predicted state scores +inf.
    "clip": the state is judged at the box's nearest state (``Certificate.clip_to_box``),
    V and the safe action both. No guarantee of its own: it suits dimensions the box merely
    bounds (the quadruped's speeds, which its walking overshoots next to an obstacle).

    ``rule`` may also be one rule per state dimension: a state outside the box passes if
    one of the dimensions it leaves says "pass", else is unsafe if one says "unsafe", else
    is clipped.
    """

    def __init__(self, rule="unsafe") -> None:
        self.rule = rule

    def bind(self, n: int) -> OutsideBox:
        """Check the rule against a state of n dimensions; returns self."""
        rule = self.rule
        try:
            rules = (rule,) * n if isinstance(rule, str) else tuple(rule)
        except TypeError:  # None, a number: neither a rule nor a sequence of them
            rules = ()
        if len(rules) != n or any(not isinstance(r, str) or r not in RULES for r in rules):
            raise ValueError(f"outside must be one of {RULES} or {n} of them (one per state dimension), got {rule!r}")
        self._rules = rules
        return self

    @property
    def clips(self) -> bool:
        return "clip" in self._rules

    @property
    def single(self) -> str | None:
        """The rule when every dimension has the same one, else None."""
        return self._rules[0] if len(set(self._rules)) == 1 else None

    def rule_at(self, cert, state: np.ndarray) -> str:
        """The rule for ``state``, outside the box: the one rule, or by the dimensions it leaves."""
        rules = self._rules
        if len(set(rules)) == 1:
            return rules[0]
        data = cert.problem_data
        out = (state < np.array(data["state_low"])) | (state > np.array(data["state_high"]))
        out[list(data["periodic_dims"])] = False  # an angle wraps: it never leaves the box
        left = {rules[d] for d in np.flatnonzero(out)}
        return next((r for r in ("pass", "unsafe") if r in left), "clip")

    def value_outside(self, cert, state: np.ndarray) -> float:
        """A predicted state outside the box: +inf where it passes, V at the clipped state, else -inf."""
        rule = self.rule_at(cert, state)
        if rule == "clip":
            return cert.value_at(cert.clip_to_box(state))
        return np.inf if rule == "pass" else -np.inf

    def __repr__(self) -> str:
        return f"OutsideBox({self.rule!r})"
