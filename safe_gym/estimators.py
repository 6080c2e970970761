"""Hamiltonian estimators by method name, built for an env: the one place that
maps ``method="ham-ca"`` and friends to ``reach.hamiltonian`` classes."""

from __future__ import annotations

import gymnasium as gym

from reach import ReachProblem
from reach.hamiltonian import AxisCornerHamiltonian, CornerHamiltonian, GridHamiltonian, Hamiltonian, SampledHamiltonian
from safe_gym.blackbox import EnvBlackBox
from safe_gym.problem import reference_hamiltonian

__all__ = ["METHODS", "make_estimator"]

METHODS = {
    "ham-ca": "Ham-CA: max over the 2^m control-box vertices (black-box queries)",
    "ham-ca-axis": "Ham-CA with m + 2 queries per state (the paper's scalable variant)",
    "sampled": "max over n_controls uniformly sampled controls (black-box queries)",
    "grid": "max over a grid of nodes per control axis, corners included (black-box queries)",
    "ham-nn": "Ham-NN: a network trained on Algorithm 1's black-box labels (see reach.ham_nn)",
    "mb": "MB: an ensemble of control-affine networks fitted to black-box transitions, its spread charged as a "
          "disturbance (see reach.ensemble; the paper's model-based baseline)",
    "analytic": "the env's white-box model (drift, input_matrix): ground truth, not a black box",
}


def make_estimator(method: str, env: gym.Env, problem: ReachProblem, blackbox: EnvBlackBox | None = None,
                   seed: int = 0, n_controls: int = 1000, nodes: int = 15) -> Hamiltonian:
    """The estimator ``method`` (a key of METHODS) on env's black box."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
    if method in ("ham-nn", "mb"):
        raise ValueError(f"a {method} estimator is trained, not built: use compute_certificate(env, method={method!r}) "
                         "(or reach.ham_nn.learn_hamiltonian, reach.ensemble.fit_ensemble)")
    if method == "analytic":
        return reference_hamiltonian(env, problem)
    box = blackbox or EnvBlackBox(env)
    if method == "ham-ca":
        return CornerHamiltonian(box, problem)
    if method == "ham-ca-axis":
        return AxisCornerHamiltonian(box, problem)
    if method == "grid":
        return GridHamiltonian(box, problem, nodes)
    return SampledHamiltonian(box, problem, n_controls, seed=seed)
