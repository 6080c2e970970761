"""The Hamiltonian estimators compute_certificate takes, as objects.

``compute_certificate(env, method)`` takes a name of METHODS (``"ham-ca"``, ``"ham-nn"``, ...)
or one of these objects carrying its own settings::

    compute_certificate(env, HamNN(HamNNSettings(n_states=400_000)), "deepreach")
    compute_certificate(env, ModelBased(EnsembleSettings(disturbance=3.0)))

Each object turns a ``safe_gym.fitting.Run`` into a solved value (``certify``); the ones
built from black-box queries alone also rebuild their Hamiltonian for a certificate's safe
policy (``hamiltonian``, through ``make_estimator``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym

from reach import ReachProblem
from reach.ensemble import EnsembleSettings
from reach.ham_nn import HamNNSettings
from reach.hamiltonian import AxisCornerHamiltonian, CornerHamiltonian, GridHamiltonian, Hamiltonian, SampledHamiltonian
from safe_gym.blackbox import EnvBlackBox
from safe_gym.fitting import Fitted, Run, ham_nn_rounds, learn_visited, model_based
from safe_gym.problem import reference_hamiltonian
from safe_gym.validate import integer

__all__ = ["METHODS", "Analytic", "ControlGrid", "HamCA", "HamNN", "ModelBased", "Sampled", "as_estimator",
           "make_estimator"]


class _Queried:
    """An estimator built from black-box queries at solve time (no training)."""

    name = ""
    learns = False  # no training, no folder of work

    def hamiltonian(self, env: gym.Env, problem: ReachProblem, box: EnvBlackBox) -> Hamiltonian:
        raise NotImplementedError

    def options(self) -> dict:
        """What the certificate stores to rebuild this estimator for its safe policy."""
        return {}

    def certify(self, run: Run) -> Fitted:
        if run.visited is not None:
            raise ValueError(f"method={self.name!r} queries the black box at drawn states; "
                             f"{type(run.env.unwrapped).__name__}'s states cannot be drawn: use 'ham-nn' or 'ham-ca'")
        return Fitted(run.solve(self.hamiltonian(run.env, run.problem, run.box)), options=self.options())


@dataclass(frozen=True)
class HamCA(_Queried):
    """Ham-CA: the max over the 2^m control-box vertices (``axis=True``: the paper's m + 2
    queries per state). On an env whose states cannot be drawn (the quadruped) the corners
    are learned from visited transitions with ``settings``."""

    axis: bool = False
    settings: HamNNSettings | None = None

    @property
    def name(self) -> str:
        return "ham-ca-axis" if self.axis else "ham-ca"

    def hamiltonian(self, env, problem, box):
        return (AxisCornerHamiltonian if self.axis else CornerHamiltonian)(box, problem)

    def certify(self, run: Run) -> Fitted:
        if run.visited is not None and not self.axis:
            return learn_visited(run, self.settings or HamNNSettings(), corners_only=True)
        return super().certify(run)


@dataclass(frozen=True)
class Sampled(_Queried):
    """The max over ``n_controls`` uniformly sampled controls (drawn with ``seed``)."""

    n_controls: int = 1000
    seed: int = 0
    name = "sampled"

    def __post_init__(self):
        integer("n_controls", self.n_controls, low=1)
        integer("seed", self.seed, low=0)

    def hamiltonian(self, env, problem, box):
        return SampledHamiltonian(box, problem, self.n_controls, seed=self.seed)

    def options(self) -> dict:
        return {"seed": self.seed, "n_controls": self.n_controls}


@dataclass(frozen=True)
class ControlGrid(_Queried):
    """The max over a grid of ``nodes`` per control axis, corners included."""

    nodes: int = 15
    name = "grid"

    def __post_init__(self):
        integer("nodes", self.nodes, low=2)

    def hamiltonian(self, env, problem, box):
        return GridHamiltonian(box, problem, self.nodes)


@dataclass(frozen=True)
class Analytic(_Queried):
    """The env's white-box model (drift, input_matrix): ground truth, not a black box."""

    name = "analytic"

    def hamiltonian(self, env, problem, box):
        return reference_hamiltonian(env, problem)


@dataclass(frozen=True)
class HamNN:
    """Ham-NN: a network trained on Algorithm 1's black-box labels (``reach.ham_nn``), with
    Remark 1's augmentation rounds and u_psi as the safe policy. compile: the labelling's
    query kernel through torch.compile ("auto": from 1e8 queries; in this process only);
    backend: where the labels are computed ("local", "process", "ray" or a
    ``reach.parallel.Ray``). Uncompiled, every backend labels the same dataset bit for bit; a
    compiled kernel may round differently in the last bits. On an env of visited states (the
    quadruped) the data are the env's own runs: neither applies."""

    settings: HamNNSettings = field(default_factory=HamNNSettings)
    compile: bool | str = "auto"
    backend: object = "local"
    name = "ham-nn"
    learns = True

    def certify(self, run: Run) -> Fitted:
        if run.visited is not None:
            return learn_visited(run, self.settings, corners_only=False)
        return ham_nn_rounds(run, self.settings, self.compile, self.backend)


@dataclass(frozen=True)
class ModelBased:
    """MB, the paper's model-based baseline: an ensemble of control-affine networks fitted
    to black-box transitions, its spread charged as a disturbance (``reach.ensemble``). On an
    env of visited states (the quadruped) the transitions are its recorded branches and the
    safe policy Ham-CA's corners learned from them (``safe_gym.fitting.model_based_visited``)."""

    settings: EnsembleSettings = field(default_factory=EnsembleSettings)
    name = "mb"
    learns = True

    def certify(self, run: Run) -> Fitted:
        return model_based(run, self.settings)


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
_BY_NAME = {"ham-ca": HamCA, "ham-ca-axis": lambda: HamCA(axis=True), "sampled": Sampled, "grid": ControlGrid,
            "ham-nn": HamNN, "mb": ModelBased, "analytic": Analytic}
SEEDED = ("sampled",)  # a name whose estimator draws with compute_certificate's seed
ESTIMATORS = (HamCA, Sampled, ControlGrid, Analytic, HamNN, ModelBased)


def as_estimator(method, seed: int = 0):
    """An estimator object from a name of METHODS (``seed``: what a drawing one draws with), a
    settings object (HamNNSettings, EnsembleSettings) or an estimator object."""
    if isinstance(method, ESTIMATORS):
        return method
    if isinstance(method, HamNNSettings):
        return HamNN(method)
    if isinstance(method, EnsembleSettings):
        return ModelBased(method)
    if isinstance(method, str) and method in _BY_NAME:
        return _BY_NAME[method](seed=seed) if method in SEEDED else _BY_NAME[method]()
    raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}, or an estimator object "
                     "(safe_gym.estimators)")


def make_estimator(method: str, env: gym.Env, problem: ReachProblem, blackbox: EnvBlackBox | None = None,
                   seed: int = 0, n_controls: int = 1000, nodes: int = 15) -> Hamiltonian:
    """The Hamiltonian of ``method`` (a key of METHODS) on env's black box: what a certificate's
    safe policy rebuilds from its stored name and options."""
    options = {"sampled": {"seed": seed, "n_controls": n_controls}, "grid": {"nodes": nodes}}.get(method, {})
    estimator = _BY_NAME[method](**options) if method in ("sampled", "grid") else as_estimator(method)
    if not isinstance(estimator, _Queried):
        raise ValueError(f"a {method} estimator is trained, not built: use compute_certificate(env, method={method!r}) "
                         "(or reach.ham_nn.learn_hamiltonian, reach.ensemble.fit_ensemble)")
    return estimator.hamiltonian(env, problem, blackbox or EnvBlackBox(env))
