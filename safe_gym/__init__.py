"""safe-gym: reachability certificates and safety filters for black-box Gymnasium envs.

``import safe_gym`` registers the ``safe_gym/...`` environment ids.
"""


import safe_gym._siblings  # noqa: F401 - first: reach and envs must be this distribution's
from safe_gym._version import __version__
from safe_gym.adapter import AdaptedEnv, adapt
from safe_gym.blackbox import EnvBlackBox
from safe_gym.certificate import Certificate
from safe_gym.estimators import Analytic, ControlGrid, HamCA, HamNN, ModelBased, Sampled
from safe_gym.evaluate import evaluate
from safe_gym.filter import SafetyFilterWrapper
from safe_gym.pipeline import compute_certificate
from safe_gym.problem import problem_from_env, reference_hamiltonian
from safe_gym.registration import register_envs
from safe_gym.solvers import DeepReachSolver, GridSolver
from safe_gym.verification import VerifySettings, verify

register_envs()

__all__ = [
    "AdaptedEnv",
    "Analytic",
    "Certificate",
    "ControlGrid",
    "DeepReachSolver",
    "EnvBlackBox",
    "GridSolver",
    "HamCA",
    "HamNN",
    "ModelBased",
    "Sampled",
    "SafetyFilterWrapper",
    "VerifySettings",
    "__version__",
    "adapt",
    "compute_certificate",
    "evaluate",
    "problem_from_env",
    "reference_hamiltonian",
    "verify",
]
