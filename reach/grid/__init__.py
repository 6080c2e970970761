"""Level-set solver on a grid: ``Grid``, ``solve``, ``GridValue``."""

from reach.grid.grid import Grid
from reach.grid.solver import RunSettings, SolverSettings, solve
from reach.grid.value import GridValue

__all__ = ["Grid", "GridValue", "RunSettings", "SolverSettings", "solve"]
