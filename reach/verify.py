"""Conformal (scenario) verification of a value function and its safe policy.

Draw N states uniformly in the box, roll the closed loop out from each through
the black box, and record J = min over the horizon of l(x(t)) (J <= 0: the
policy failed from there). For a threshold delta the certified claim is about
the states the filter would call safe, S = {V > delta}: with confidence
1 - beta over the draw, the probability of failing from S is at most epsilon.

With k sampled violations (J <= 0 and V > delta) among N samples, the bound is
epsilon(k, N) = 1 - BetaInv(beta; N - k, k + 1): the epsilon at which
P[Binomial(N, epsilon) <= k] = beta (METHOD.md 6.3). The exact rule takes the
largest k whose bound is within the target, and delta = the (k+1)-th largest V
among the sampled violations, so that S holds exactly k of them. Two readings
of "probability of failing from S":

- "joint" (what the paper's code certifies, and what reproduces Table I):
  N counts every sample, so the claim is P(x in S and unsafe) <= epsilon.
- "conditional" (what the paper states): N counts only the samples in S,
  N_S = #{V > delta}, for P(unsafe | x in S) <= epsilon. Here N_S depends on
  delta; we take the largest k whose bound with its own N_S meets the target.

mu_epsilon = 100 * #{V <= delta} / N, the verified BRT's share of the box (%).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from reach.problem import ReachProblem

__all__ = ["Verification", "epsilon_bound", "max_violations", "rollout_costs", "select_delta",
           "zero_violation_samples"]

RULES = ("joint", "conditional")


def epsilon_bound(k, n, beta: float):
    """epsilon(k, N) = 1 - BetaInv(beta; N - k, k + 1), vectorised over k and n (numpy)."""
    from scipy.stats import beta as beta_dist

    k, n = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
    return 1.0 - beta_dist.ppf(beta, n - k, k + 1)


def zero_violation_samples(epsilon: float, beta: float) -> int:
    """The fewest samples for which 0 violations certify epsilon at confidence 1 - beta:
    ceil(ln beta / ln(1 - epsilon))."""
    _check(epsilon, beta)
    return math.ceil(math.log(beta) / math.log1p(-epsilon))


def max_violations(n: int, epsilon: float, beta: float) -> int:
    """The largest k with epsilon_bound(k, n) <= epsilon; -1 when even k = 0 is too many
    (fewer than ``zero_violation_samples`` samples)."""
    _check(epsilon, beta)
    lo, hi = -1, n - 1  # epsilon_bound grows with k: bisect on the last k that passes
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if epsilon_bound(mid, n, beta) <= epsilon:
            lo = mid
        else:
            hi = mid - 1
    return lo


@dataclass(frozen=True)
class Verification:
    """delta, and what it certifies: rule, epsilon (target) and the bound reached,
    beta, k violations kept in S, N (samples counted), mu (% of the box outside S)."""

    rule: str
    epsilon: float
    beta: float
    delta: float
    k: int
    n: int
    epsilon_reached: float
    mu: float
    samples: int
    unsafe_samples: int

    def to_json(self) -> dict:
        return asdict(self)


def select_delta(values, costs, epsilon: float, beta: float, rule: str = "joint") -> Verification:
    """delta from sampled values V(x_i) and rollout costs J_i (<= 0: unsafe).

    values, costs: [N]. Raises ValueError for an unknown rule, mismatched or
    non-finite inputs. With too few samples for the target, delta = +inf (no
    state is certified safe) and mu = 100.
    """
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    _check(epsilon, beta)
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    j = np.asarray(costs, dtype=np.float64).reshape(-1)
    if v.shape != j.shape or not v.size:
        raise ValueError(f"values and costs must be two [N] arrays of one length, got {v.shape} and {j.shape}")
    if not (np.isfinite(v).all() and np.isfinite(j).all()):
        raise ValueError("values and costs must be finite")
    n = v.size
    unsafe = np.sort(v[j <= 0])[::-1]  # the violations' values, largest first
    ascending = np.sort(v)
    if rule == "joint":
        k = max_violations(n, epsilon, beta)
        counted = n
    else:
        # delta_k = the (k+1)-th largest unsafe value; S = {V > delta_k} holds N_S samples.
        ks = np.arange(len(unsafe) + 1)
        deltas = np.append(unsafe, -np.inf)
        n_s = n - np.searchsorted(ascending, deltas, side="right")
        ok = (n_s > ks) & (epsilon_bound(ks, np.maximum(n_s, ks + 1), beta) <= epsilon)
        k = int(ks[ok].max()) if ok.any() else -1
        counted = int(n_s[k]) if k >= 0 else 0
    if k < 0:
        delta = math.inf  # too few samples for the target: nothing is certified
    else:
        delta = float(unsafe[k]) if k < len(unsafe) else -math.inf
    inside = int(n - np.searchsorted(ascending, delta, side="right"))  # #{V > delta}
    kept = int(np.sum(unsafe > delta))
    reached = float(epsilon_bound(kept, counted, beta)) if counted > kept else 1.0
    return Verification(rule, epsilon, beta, delta, kept, counted, reached, 100.0 * (n - inside) / n, n,
                        len(unsafe))


@torch.no_grad()
def rollout_costs(blackbox, problem: ReachProblem, policy, states: torch.Tensor, *, horizon: float | None = None,
                  hold_steps: int = 1, time_varying: bool = False, batch_size: int = 65536,
                  progress=None) -> torch.Tensor:
    """J = min over the horizon of l(x(t)) under the closed loop u = policy(x, t).

    states: [N, n]. The policy's control is held for ``hold_steps`` black-box
    steps (``blackbox.step``'s dt each; a safety filter acting once per control
    period of 0.05 s on a 1 ms black box holds it for 50); l is read after every
    step. ``time_varying``: pass the paper time t to the policy (a value with
    time slices); else t = 0, the stationary safe policy the filter applies.
    ``progress``: an optional callable given the number of states finished.
    Returns [N] in the states' dtype.
    """
    if hold_steps < 1:
        raise ValueError(f"hold_steps must be positive, got {hold_steps}")
    horizon = problem.horizon if horizon is None else float(horizon)
    out = []
    for i in range(0, states.shape[0], batch_size):
        x = states[i:i + batch_size]
        cost = problem.margin(x)  # checked once; a NaN later reaches the costs, which select_delta refuses
        t, steps = 0.0, 0
        while t < horizon - 1e-12:
            u = policy(x, t if time_varying else 0.0).to(x.dtype)
            for _ in range(hold_steps):
                x, dt = blackbox.step(x, u)
                x = problem.wrap_state(x)
                cost = torch.minimum(cost, torch.as_tensor(problem.failure_margin(x)))
                steps += 1
                t = steps * dt
                if t >= horizon - 1e-12:
                    break
        out.append(cost)
        if progress is not None:
            progress(x.shape[0])
    return torch.cat(out)


def _check(epsilon: float, beta: float) -> None:
    if not (0 < epsilon < 1 and 0 < beta < 1):
        raise ValueError(f"epsilon and beta must lie in (0, 1), got epsilon={epsilon}, beta={beta}")
