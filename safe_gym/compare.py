"""Several ways to a certificate, each verified the same way, in one table: the paper's
Table I (Ham-NN against Ham-CA, FVI, D-FVI and MB) on any env this package can certify.

Every approach is a row of data, ``Approach(name, method, objective)``: what
``compute_certificate`` is given (the estimator, DeepReach's objective). No method name is
read here: the estimator objects say whether they learn (and keep a folder of their work
rather than one checkpoint). All share one DeepReach network,
sampling and budget and one conformal verification (``VerifySettings``) with the same
rollout rules. Each certificate and each verification's rollouts are kept in ``work_dir``:
a rerun with the same settings reads the finished ones back and resumes a cut one
(DeepReach's checkpoint, the rollouts').

>>> import gymnasium as gym, safe_gym
>>> from safe_gym.compare import TABLE_I, compare
>>> [a.name for a in TABLE_I]
['Ham-NN', 'Ham-CA', 'FVI', 'D-FVI', 'MB']
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import gymnasium as gym

from reach.deepreach import DeepReachSettings
from reach.ham_nn import HamNNSettings
from safe_gym.certificate import Certificate
from safe_gym.estimators import HamNN, as_estimator
from safe_gym.pipeline import compute_certificate
from safe_gym.solvers import DeepReachSolver
from safe_gym.validate import jsonable
from safe_gym.verification import VerifySettings, verify

__all__ = ["TABLE_I", "Approach", "compare"]


@dataclass(frozen=True)
class Approach:
    """One row: ``method`` is compute_certificate's (an estimator's name or object of
    ``safe_gym.estimators``), ``objective`` DeepReach's ("hjb", "fvi", "dfvi"). FVI and D-FVI
    fit the value to a Bellman target and use no estimator in training; their safe policy is
    Ham-CA's corners through the black box, the paper's for its non-NN baselines (METHOD.md 7.3)."""

    name: str
    method: object = "ham-ca"
    objective: str = "hjb"

    def to_json(self) -> dict:
        method = self.method
        if not isinstance(method, str):  # an object: its name and settings
            estimator = as_estimator(method)
            settings = getattr(estimator, "settings", None)
            method = {"name": estimator.name, "settings": settings.to_json() if settings is not None else None}
        return {"name": self.name, "method": method, "objective": self.objective}


TABLE_I = (Approach("Ham-NN", "ham-nn"), Approach("Ham-CA", "ham-ca"), Approach("FVI", "ham-ca", "fvi"),
           Approach("D-FVI", "ham-ca", "dfvi"), Approach("MB", "mb"))


def compare(env: gym.Env, approaches=TABLE_I, *, deepreach: DeepReachSettings, ham_nn: HamNNSettings | None = None,
            verification: VerifySettings | None = None, work_dir=None, progress: bool = True,
            device=None) -> list[dict]:
    """One row per approach: {"name", "mu" {eps: %}, "delta" {eps: delta}, "training_seconds"
    (the call that made the certificate; DeepReach's own clock where that is longer, after a
    resumed training), "verification_seconds", "certificate" (its folder, with ``work_dir``)}.

    ``deepreach``: the network and budget all share (its ``objective`` is each approach's);
    ``ham_nn``: the data and fits of a Ham-NN row given by name (a ``HamNN`` object brings its
    own); ``verification``: the rollouts, epsilons and beta; ``device``: where the networks train
    (``compute_certificate``'s).
    """
    verification = verification or VerifySettings()
    names = [a.name for a in approaches]
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"approaches need distinct names, got {names}")
    rows = []
    for approach in approaches:
        if not isinstance(approach, Approach):
            raise TypeError(f"approaches holds Approach(...) rows, got {approach!r}")
        folder = None if work_dir is None else Path(work_dir) / _slug(approach.name)
        cert, trained = _certificate(env, approach, replace(deepreach, objective=approach.objective), ham_nn, folder,
                                     progress, device)
        started = time.perf_counter()
        checked = verify(cert, env, verification, progress=progress,
                         checkpoint=None if folder is None else folder / "rollouts.safetensors")
        results = checked.verification
        rows.append({"name": approach.name, "approach": approach.to_json(),
                     "mu": {r.epsilon: r.mu for r in results}, "delta": {r.epsilon: r.delta for r in results},
                     "training_seconds": trained,
                     "verification_seconds": checked.provenance["verification"]["seconds"]
                     if folder is not None else time.perf_counter() - started,
                     "certificate": None if folder is None else str(folder / "certificate")})
    return rows


def _certificate(env, approach: Approach, deepreach: DeepReachSettings, ham_nn, folder, progress, device):
    """(the approach's unverified certificate, its training seconds); one saved in ``folder``
    with the same settings is read back, one trained with others refused."""
    estimator = as_estimator(approach.method)
    shared = ham_nn is not None and isinstance(approach.method, str) and isinstance(estimator, HamNN)
    if shared:  # a Ham-NN row by name takes compare's Ham-NN settings
        estimator = HamNN(ham_nn)
    settings = jsonable({"approach": approach.to_json(), "deepreach": asdict(deepreach),
                          "ham_nn": ham_nn.to_json() if shared else None})
    saved = None if folder is None else folder / "certificate"
    if saved is not None and (saved / "manifest.json").exists():
        cert = Certificate.load(saved, env=env)
        if cert.provenance.get("compare") != json.loads(json.dumps(settings)):
            raise ValueError(f"{saved} holds a certificate made with other settings; give another work_dir")
        return cert, cert.provenance["compare_seconds"]
    solver, work = DeepReachSolver(deepreach), None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        # the learned estimators keep their data and fits in a folder; the others one DeepReach checkpoint
        if estimator.learns:
            work = folder / "work"
        else:
            solver = DeepReachSolver(deepreach, checkpoint=folder / "deepreach.ckpt")
    started = time.perf_counter()
    cert = compute_certificate(env, estimator, solver, verify=False, work_dir=work, progress=progress, device=device)
    # DeepReach's own clock runs on across resumed calls: a call that finished a cut training counts it whole
    seconds = max(time.perf_counter() - started, float(cert.value_function.info.get("seconds", 0.0)))
    cert.provenance["compare"], cert.provenance["compare_seconds"] = settings, seconds
    if saved is not None:
        cert.save(saved)
    return cert, cert.provenance["compare_seconds"]


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name.lower())
