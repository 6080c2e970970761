"""reach: Hamilton-Jacobi reachability for black-box dynamical systems.

Pure torch; it sees a system only through the ``BlackBox`` protocol and a
``ReachProblem``. It never imports gymnasium, ``envs`` or ``safe_gym``.
"""

from reach.blackbox import BlackBox, flow
from reach.problem import Box, ReachProblem

__all__ = ["BlackBox", "Box", "ReachProblem", "flow"]
