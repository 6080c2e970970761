"""Hamiltonian estimators, one interface (``Hamiltonian``):
``H(x, p)``, ``optimal_control(x, p)``, ``dissipation(x)``."""

from reach.hamiltonian.analytic import ControlAffineHamiltonian
from reach.hamiltonian.base import Hamiltonian
from reach.hamiltonian.corners import AxisCornerHamiltonian, CornerHamiltonian
from reach.hamiltonian.sampled import GridHamiltonian, ProjectedFlowMax, SampledHamiltonian

__all__ = [
    "AxisCornerHamiltonian",
    "ControlAffineHamiltonian",
    "CornerHamiltonian",
    "GridHamiltonian",
    "Hamiltonian",
    "ProjectedFlowMax",
    "SampledHamiltonian",
]
