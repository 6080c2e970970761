"""One-sided first derivatives on a uniform grid, one axis at a time.

Each scheme maps grid values to ``(left, right)``: the upwind approximations of
dV/dx_axis from the left (p-) and from the right (p+) at every node. Values are
padded per axis first: periodic axes wrap, the others extrapolate *away from
zero* (the end slope's magnitude, signed like the end value), which keeps a
signed-distance-like function growing outward past the box; see ``pad`` for the
two variants. The schemes are the formulas hj_reachability uses (METHOD.md
section 1.2); with ``boundary="away_from_zero"`` solves agree with it node by node.

All arithmetic is on divided differences d_{i+1/2} = (v_{i+1} - v_i) / h.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["BOUNDARIES", "SCHEMES", "pad", "first_order", "eno2", "weno3", "weno5"]

WENO_EPS = 1e-6  # in squared-derivative units, as hj_reachability


BOUNDARIES = ("continuous", "away_from_zero")
BLEND = 1e-3  # the continuous rule's ramp, as a fraction of the end slope


def pad(values: torch.Tensor, axis: int, width: int, periodic: bool, boundary: str = "continuous") -> torch.Tensor:
    """Extend ``values`` by ``width`` nodes at both ends of ``axis``.

    Non-periodic ends continue with the end slope's magnitude s = |v_1 - v_0|,
    signed like the end value v_0: pad_m = v_0 + m * sign(v_0) * s
    (``"away_from_zero"``, hj_reachability's rule). That pad jumps by 2 m s
    when v_0 changes sign, so wherever the value at a boundary node is within
    rounding of zero, rounding decides the solution there. ``"continuous"``
    (the default) ramps the sign linearly across |v_0| < BLEND * s:
    sign(v_0) * s becomes clamp(v_0, -BLEND s, BLEND s) / BLEND. The same pad
    as hj's wherever |v_0| >= BLEND * s, and Lipschitz in v_0 everywhere.
    """
    n = values.shape[axis]
    if periodic:
        return torch.cat([values.narrow(axis, n - width, width), values, values.narrow(axis, 0, width)], axis)
    shape = [1] * values.ndim
    shape[axis] = width
    steps = torch.arange(1, width + 1, dtype=values.dtype, device=values.device).reshape(shape)
    first, second = values.narrow(axis, 0, 1), values.narrow(axis, 1, 1)
    last, before = values.narrow(axis, n - 1, 1), values.narrow(axis, n - 2, 1)
    left = first + _outward(first, (second - first).abs(), boundary) * steps.flip(axis)
    right = last + _outward(last, (last - before).abs(), boundary) * steps
    return torch.cat([left, values, right], axis)


def _outward(end, slope, boundary):
    if boundary == "away_from_zero":
        return torch.sign(end) * slope
    if boundary == "continuous":
        return torch.maximum(torch.minimum(end, BLEND * slope), -BLEND * slope) / BLEND
    raise ValueError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")


def _differences(values, axis, spacing, width, periodic, boundary):
    """Divided differences of the padded values: n + 2*width - 1 entries along axis."""
    v = pad(values, axis, width, periodic, boundary)
    m = v.shape[axis]
    return (v.narrow(axis, 1, m - 1) - v.narrow(axis, 0, m - 1)) / spacing


def _window(d, axis, offset, n):
    return d.narrow(axis, offset, n)


def first_order(values, axis, spacing, periodic, boundary="continuous"):
    """p- = d_{i-1/2}, p+ = d_{i+1/2}."""
    n = values.shape[axis]
    d = _differences(values, axis, spacing, 1, periodic, boundary)
    return _window(d, axis, 0, n), _window(d, axis, 1, n)


def eno2(values, axis, spacing, periodic, boundary="continuous"):
    """Second-order ENO: of the two candidate stencils, the one with the smaller
    second difference (ties go to the leftmost)."""
    n = values.shape[axis]
    d = _differences(values, axis, spacing, 2, periodic, boundary)  # d[j] = d_{(j-2)+1/2}
    dm2, dm1, dp1, dp2 = (_window(d, axis, k, n) for k in range(4))  # d_{i-3/2}, d_{i-1/2}, d_{i+1/2}, d_{i+3/2}
    s0, s1, s2 = (3 * dm1 - dm2) / 2, (dm1 + dp1) / 2, (3 * dp1 - dp2) / 2
    c_left, c_mid, c_right = (dm1 - dm2).abs(), (dp1 - dm1).abs(), (dp2 - dp1).abs()
    return torch.where(c_mid < c_left, s1, s0), torch.where(c_right < c_mid, s2, s1)


def weno3(values, axis, spacing, periodic, boundary="continuous"):
    """Third-order WENO (two 2-point substencils, ideal weights 1/3 and 2/3)."""
    n = values.shape[axis]
    d = _differences(values, axis, spacing, 2, periodic, boundary)
    dm2, dm1, dp1, dp2 = (_window(d, axis, k, n) for k in range(4))
    s0, s1, s2 = (3 * dm1 - dm2) / 2, (dm1 + dp1) / 2, (3 * dp1 - dp2) / 2
    r_left, r_mid, r_right = (dm1 - dm2) ** 2, (dp1 - dm1) ** 2, (dp2 - dp1) ** 2
    a0, a1 = (1 / 3) / (WENO_EPS + r_left) ** 2, (2 / 3) / (WENO_EPS + r_mid) ** 2
    b1, b2 = (2 / 3) / (WENO_EPS + r_mid) ** 2, (1 / 3) / (WENO_EPS + r_right) ** 2
    return (a0 * s0 + a1 * s1) / (a0 + a1), (b1 * s1 + b2 * s2) / (b1 + b2)


def _weno5_side(v1, v2, v3, v4, v5):
    """Jiang-Shu WENO5 from five divided differences ordered away from the upwind side."""
    q1, q2, q3, q4 = v2 - v1, v3 - v2, v4 - v3, v5 - v4
    s0 = v1 / 3 - 7 * v2 / 6 + 11 * v3 / 6
    s1 = -v2 / 6 + 5 * v3 / 6 + v4 / 3
    s2 = v3 / 3 + 5 * v4 / 6 - v5 / 6
    is0 = (4 / 3) * q1 ** 2 - (11 / 3) * q1 * q2 + (10 / 3) * q2 ** 2
    is1 = (4 / 3) * q2 ** 2 - (5 / 3) * q2 * q3 + (4 / 3) * q3 ** 2
    is2 = (10 / 3) * q3 ** 2 - (11 / 3) * q3 * q4 + (4 / 3) * q4 ** 2
    w0, w1, w2 = 0.1 / (is0 + WENO_EPS) ** 2, 0.6 / (is1 + WENO_EPS) ** 2, 0.3 / (is2 + WENO_EPS) ** 2
    return (w0 * s0 + w1 * s1 + w2 * s2) / (w0 + w1 + w2)


def weno5(values, axis, spacing, periodic, boundary="continuous"):
    """Fifth-order WENO (Jiang-Shu), mirrored for the right derivative."""
    n = values.shape[axis]
    d = _differences(values, axis, spacing, 3, periodic, boundary)  # d[j] = d_{(j-3)+1/2}
    w = [_window(d, axis, k, n) for k in range(6)]  # d_{i-5/2} ... d_{i+5/2}
    return _weno5_side(*w[0:5]), _weno5_side(*w[5:0:-1])


Scheme = Callable[..., tuple[torch.Tensor, torch.Tensor]]
SCHEMES: dict[str, Scheme] = {"first_order": first_order, "eno2": eno2, "weno3": weno3, "weno5": weno5}
