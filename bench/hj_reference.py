"""The bicycle avoid problem solved by hj_reachability (JAX), the reference our
grid solver is compared with. Imported by bench/grid_solver.py and by the test
that skips when hj_reachability is not installed. The dynamics are the paper's
ground truth: control-affine, box controls, a zero-radius disturbance ball, the
library's default dissipation bound."""

from __future__ import annotations

import math
import time

import numpy as np

LO = (-5.0, -5.0, 0.0, -math.pi, -math.pi / 6)
HI = (5.0, 5.0, 5.0, math.pi, math.pi / 6)


def bicycle_dynamics():
    import hj_reachability as hj
    import jax.numpy as jnp

    class Bicycle(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self):
            super().__init__("max", "min", hj.sets.Box(jnp.array([-2.0, -2.0]), jnp.array([2.0, 2.0])),
                             hj.sets.Ball(jnp.zeros(1), 0.0))

        def open_loop_dynamics(self, state, time):
            _, _, v, phi, delta = state
            return jnp.array([v * jnp.cos(phi), v * jnp.sin(phi), 0.0, v * jnp.tan(delta), 0.0])

        def control_jacobian(self, state, time):
            return jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])

        def disturbance_jacobian(self, state, time):
            return jnp.zeros((5, 1))

    return Bicycle()


def solve_bicycle(shape, horizon: float = 2.0, accuracy: str = "high", progress: bool = False):
    """hj_reachability's solve on ``shape``: (values [shape] float32 numpy, seconds incl. compile)."""
    import hj_reachability as hj
    import jax.numpy as jnp

    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array(LO), jnp.array(HI)), shape, periodic_dims=3)
    initial = jnp.linalg.norm(grid.states[..., :2], axis=-1) - 2.5
    settings = hj.SolverSettings.with_accuracy(accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    start = time.perf_counter()
    values = hj.step(settings, bicycle_dynamics(), grid, 0.0, initial, -horizon, progress_bar=progress)
    values = np.asarray(values.block_until_ready())
    return values, time.perf_counter() - start
