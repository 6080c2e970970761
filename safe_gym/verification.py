"""Verify a certificate: closed-loop rollouts of its safe policy through the env's
black box, and the conformal delta (``reach.verify``) that becomes the filter's
default threshold."""

from __future__ import annotations

import time

import gymnasium as gym
import torch
from tqdm.auto import tqdm

from reach.verify import RULES, Verification, max_violations, rollout_costs, select_delta
from safe_gym.certificate import Certificate

__all__ = ["rollout_samples", "verify_certificate"]


def rollout_samples(cert: Certificate, env: gym.Env, n_samples: int, *, seed: int = 0, hold: str = "control_period",
                    progress: bool = True) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(V, J, hold_steps) at ``n_samples`` uniform states of the certificate's box:
    V the certificate's value, J the smallest l along the safe policy's rollout
    (see ``verify_certificate``); float64 [N] each. Both rules of ``select_delta``
    read the same samples."""
    if hold not in ("control_period", "step"):
        raise ValueError(f"hold must be 'control_period' or 'step', got {hold!r}")
    if cert.policy is None or cert._bound_to is not env.unwrapped:
        cert.bind(env)
    problem, box = cert.problem, cert._box
    hold_steps = 1
    if hold == "control_period":
        period = getattr(env.unwrapped, "dt", None)
        hold_steps = max(1, round(period / box.dt)) if period else 1
    gen = torch.Generator().manual_seed(seed)
    states = problem.state_box.sample(n_samples, generator=gen, dtype=torch.float64)
    values = torch.cat([cert.value(states[i:i + 65536]) for i in range(0, n_samples, 65536)]).double()
    with tqdm(total=n_samples, disable=not progress, desc="verification rollouts", unit="state") as bar:
        costs = rollout_costs(box, problem, cert.policy, states, hold_steps=hold_steps, batch_size=16384,
                              progress=bar.update)
    return values, costs.double(), hold_steps


def verify_certificate(cert: Certificate, env: gym.Env, n_samples: int = 300_000,
                       epsilons: tuple[float, ...] = (1e-2, 1e-3), beta: float = 1e-10, *, rule: str = "joint",
                       seed: int = 0, hold: str = "control_period", progress: bool = True) -> list[Verification]:
    """Verify ``cert`` on ``env`` at each epsilon; the certificate keeps the strictest.

    n_samples states are drawn uniformly in the certificate's box; from each,
    the safe policy runs for the horizon through the env's black box. ``hold``:
    "control_period" holds each safe action for the env's control period (what
    the filter does; ``env.unwrapped.dt``), "step" recomputes it every black-box
    step. The certificate's threshold becomes delta at the smallest epsilon,
    its epsilon and beta are set, and every result is kept in its provenance.
    """
    if n_samples < 1 or not epsilons:
        raise ValueError("n_samples must be positive and epsilons non-empty")
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    for eps in epsilons:  # checked before the rollouts, not after them
        max_violations(1, eps, beta)
    if hold not in ("control_period", "step"):
        raise ValueError(f"hold must be 'control_period' or 'step', got {hold!r}")
    started = time.perf_counter()
    values, costs, hold_steps = rollout_samples(cert, env, n_samples, seed=seed, hold=hold, progress=progress)
    results = [select_delta(values.numpy(), costs.numpy(), eps, beta, rule) for eps in epsilons]
    strictest = min(results, key=lambda r: r.epsilon)
    cert.threshold, cert.epsilon, cert.beta = float(strictest.delta), strictest.epsilon, beta
    cert.provenance["verification"] = {"rule": rule, "n_samples": n_samples, "seed": seed, "hold_steps": hold_steps,
                                       "seconds": time.perf_counter() - started,
                                       "results": [r.to_json() for r in results]}
    return results
