"""Accuracy checks of the black-box Hamiltonian estimators against an env's
white-box model: the table ``safe-gym demo`` prints."""

from __future__ import annotations

import time

import gymnasium as gym
import torch

from reach.hamiltonian import AxisCornerHamiltonian, CornerHamiltonian, Hamiltonian, SampledHamiltonian
from safe_gym.blackbox import EnvBlackBox
from safe_gym.problem import problem_from_env, reference_hamiltonian

__all__ = ["estimator_table", "markdown"]


def estimator_table(env: gym.Env, n_pairs: int = 10_000, seed: int = 0,
                    sampled_sizes: tuple[int, ...] = (16, 256)) -> list[dict]:
    """Compare each estimator with the exact Hamiltonian on random (x, p) pairs.

    States are uniform in the problem's box, costates standard normal, float64.
    Each row: estimator, black-box queries per state, the largest and the median
    relative error of H, the mean distance of u* from the exact argmax, the
    largest error of the dissipation bound alpha, and seconds.
    """
    problem = problem_from_env(env)
    box = EnvBlackBox(env)
    gen = torch.Generator().manual_seed(seed)
    x = problem.state_box.sample(n_pairs, generator=gen, dtype=torch.float64)
    p = torch.randn(n_pairs, problem.state_dim, generator=gen, dtype=torch.float64)
    ref = reference_hamiltonian(env, problem)
    h_ref, u_ref = ref.evaluate(x, p)
    a_ref = ref.dissipation(x)
    m = problem.control_dim
    estimators: list[tuple[str, int, Hamiltonian]] = [
        ("Ham-CA corners", 2 ** m, CornerHamiltonian(box, problem)),
        ("Ham-CA per-axis", m + 2, AxisCornerHamiltonian(box, problem)),
    ]
    estimators += [(f"sampled K={k}", k, SampledHamiltonian(box, problem, k, seed=seed)) for k in sampled_sizes]
    rows = []
    for name, queries, est in estimators:
        start = time.perf_counter()
        h, u = est.evaluate(x, p)
        alpha = est.dissipation(x)
        seconds = time.perf_counter() - start
        rel = (h - h_ref).abs() / h_ref.abs().clamp_min(1e-12)
        rows.append({
            "estimator": name,
            "queries/state": queries,
            "H rel. error, max": float(rel.max()),
            "H rel. error, median": float(rel.median()),
            "u* distance to argmax, mean": float((u - u_ref).norm(dim=1).mean()),
            "alpha error, max": float((alpha - a_ref).abs().max()),
            "seconds": seconds,
        })
    return rows


def markdown(rows: list[dict]) -> str:
    """Rows of dicts with the same keys as a markdown table."""
    keys = list(rows[0])

    def cell(v) -> str:
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(cell(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)
