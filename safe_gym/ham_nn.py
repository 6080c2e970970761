"""Ham-NN's settings and fitting live in ``reach.ham_nn`` (estimator code, beside the other
Hamiltonians); this name is kept so that ``from safe_gym.ham_nn import HamNNSettings`` still works."""

from reach.ham_nn import *  # noqa: F403
from reach.ham_nn import __all__  # noqa: F401
