"""safe-gym: reachability certificates and safety filters for black-box Gymnasium envs.

``import safe_gym`` registers the ``safe_gym/...`` environment ids.
"""

from safe_gym.blackbox import EnvBlackBox
from safe_gym.problem import problem_from_env, reference_hamiltonian
from safe_gym.registration import register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["EnvBlackBox", "__version__", "problem_from_env", "reference_hamiltonian"]
