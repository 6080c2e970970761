import math

import numpy as np
import pytest
import torch

from reach import Box
from reach.grid import Grid, GridValue, RunSettings, SolverSettings, solve, upwind
from reach.hamiltonian import ControlAffineHamiltonian, Hamiltonian
from reach.hamiltonian.base import FrozenHamiltonian


def disc(x):
    """l(x) for the disc of radius 0.5 at the origin."""
    return x.norm(dim=1) - 0.5


# -- Grid --------------------------------------------------------------------

def test_lattice_matches_hj_reachability():
    g = Grid((-1.0, 0.0), (1.0, 2 * math.pi), (5, 8), periodic_dims=(1,))
    assert g.coordinates[0].tolist() == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert g.coordinates[1][-1] == pytest.approx(2 * math.pi * 7 / 8)  # the periodic end is excluded
    assert g.spacing == (0.5, 2 * math.pi / 8) and g.size == 40


def test_states_are_c_order_and_chunked():
    g = Grid((0, 0, 0), (1, 2, 3), (3, 4, 5))
    mesh = torch.stack(torch.meshgrid(*g.coordinates, indexing="ij"), -1).reshape(-1, 3)
    assert torch.allclose(g.states(dtype=torch.float64), mesh)
    parts = torch.cat([x for _, _, x in g.chunks(7, dtype=torch.float64)])
    assert torch.equal(parts, g.states(dtype=torch.float64))


def test_interpolation_is_exact_for_multilinear_functions():
    g = Grid((-1, -2, 0), (1, 2, 1), (5, 7, 4))
    f = lambda x: 1 + 2 * x[:, 0] - x[:, 1] + 0.5 * x[:, 0] * x[:, 1] * x[:, 2]  # noqa: E731
    values = f(g.states(dtype=torch.float64)).reshape(g.shape)
    x = Box(g.lo, g.hi).sample(200, torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.allclose(g.interpolate(values, x), f(x), atol=1e-12)


def test_interpolation_wraps_periodic_axes_and_clamps_the_rest():
    g = Grid((0.0, 0.0), (1.0, 1.0), (3, 4), periodic_dims=(1,))
    values = torch.arange(12, dtype=torch.float64).reshape(3, 4)
    inside = torch.tensor([[0.5, 0.125]], dtype=torch.float64)
    assert torch.allclose(g.interpolate(values, inside + torch.tensor([0.0, 3.0])), g.interpolate(values, inside))
    # between the last periodic node (0.75) and the first again (1.0 == 0.0)
    assert g.interpolate(values, torch.tensor([[0.0, 0.875]], dtype=torch.float64)).item() == pytest.approx(1.5)
    out = torch.tensor([[2.0, 0.0], [-1.0, 0.0]], dtype=torch.float64)
    assert g.interpolate(values, out).tolist() == [8.0, 0.0]  # the nearest boundary values
    assert g.contains(out).tolist() == [False, False]
    assert g.contains(torch.tensor([[1.0, 7.5]])).tolist() == [True]


def test_grid_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 3 nodes"):
        Grid((0,), (1,), (2,))
    with pytest.raises(ValueError, match="lo < hi"):
        Grid((1,), (0,), (5,))
    g = Grid((0, 0), (1, 1), (3, 3))
    with pytest.raises(ValueError, match="do not match the grid"):
        g.interpolate(torch.zeros(3, 4), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="x contains NaN"):
        g.interpolate(torch.zeros(3, 3), torch.tensor([[float("nan"), 0.0]]))


# -- upwind schemes ------------------------------------------------------------

def _errors(name, n, norm):
    h = 2 * math.pi / n
    x = torch.arange(n, dtype=torch.float64) * h
    left, right = upwind.SCHEMES[name](torch.sin(x) + 0.3 * torch.cos(2 * x), 0, h, True)
    exact = torch.cos(x) - 0.6 * torch.sin(2 * x)
    return max(norm(left - exact), norm(right - exact))


@pytest.mark.parametrize("name, order, sizes", [
    ("first_order", 0.95, (128, 256)),
    ("eno2", 1.95, (128, 256)),
    # WENO3 with eps = 1e-6 is third order in L1 only once h is small enough
    # that the smoothness indicators dwarf eps; at critical points it is second.
    ("weno3", 2.7, (256, 512)),
    ("weno5", 4.5, (64, 128)),
])
def test_convergence_order_on_a_smooth_periodic_function(name, order, sizes):
    l1 = lambda e: e.abs().mean().item()  # noqa: E731
    observed = math.log2(_errors(name, sizes[0], l1) / _errors(name, sizes[1], l1))
    assert observed >= order, observed


def test_weno3_max_norm_order_is_at_least_two():
    linf = lambda e: e.abs().max().item()  # noqa: E731
    assert math.log2(_errors("weno3", 64, linf) / _errors("weno3", 128, linf)) >= 1.9


@pytest.mark.parametrize("name, power", [("eno2", 2), ("weno3", 2), ("weno5", 3)])
def test_schemes_are_exact_on_low_degree_polynomials_inside(name, power):
    x = torch.linspace(0.5, 2.0, 31, dtype=torch.float64)
    left, right = upwind.SCHEMES[name](x ** power, 0, float(x[1] - x[0]), False)
    exact = power * x ** (power - 1)
    k = 3
    assert torch.allclose(left[k:-k], exact[k:-k], atol=1e-9) and torch.allclose(right[k:-k], exact[k:-k], atol=1e-9)


@pytest.mark.parametrize("boundary", ["away_from_zero", "continuous"])
def test_padding_extrapolates_away_from_zero_and_wraps(boundary):
    v = torch.tensor([-1.0, -1.5, 3.0, 2.0])
    assert upwind.pad(v, 0, 2, False, boundary).tolist() == [-2.0, -1.5, -1.0, -1.5, 3.0, 2.0, 3.0, 4.0]
    assert upwind.pad(v, 0, 2, True, boundary).tolist() == [3.0, 2.0, -1.0, -1.5, 3.0, 2.0, -1.0, -1.5]
    zero_end = torch.tensor([0.0, 1.0, 2.0])  # the end value is 0: the pad repeats it
    assert upwind.pad(zero_end, 0, 1, False, boundary).tolist() == [0.0, 0.0, 1.0, 2.0, 3.0]


def test_continuous_padding_has_no_jump_at_zero():
    def left_pad(end, boundary):
        return upwind.pad(torch.tensor([end, end + 1.0, end + 2.0]), 0, 1, False, boundary)[0].item()

    # hj's rule jumps by twice the slope as the end value crosses zero; ours moves with it.
    assert left_pad(1e-7, "away_from_zero") - left_pad(-1e-7, "away_from_zero") == pytest.approx(2.0, abs=1e-6)
    assert abs(left_pad(1e-7, "continuous") - left_pad(-1e-7, "continuous")) < 1e-3
    assert left_pad(2e-4, "continuous") == pytest.approx(2e-4 + 0.2)  # inside the ramp: a fifth of the slope
    assert left_pad(3e-3, "continuous") == left_pad(3e-3, "away_from_zero")


# -- the solver on problems with known answers ------------------------------------

class Advection(ControlAffineHamiltonian):
    """x' = b, a constant velocity, no control."""

    def __init__(self, b):
        b = torch.tensor(b, dtype=torch.float64)
        super().__init__(lambda x: b.to(x.dtype).expand_as(x), lambda x: torch.zeros(*x.shape, 1, dtype=x.dtype),
                         Box((0.0,), (0.0,)), len(b))


class Spreading(Hamiltonian):
    """H = -c |p|: every direction is pushed on by a disturbance of speed c, so
    the tube of a disc of radius r after time t is the disc of radius r + c t."""

    def __init__(self, n, c):
        super().__init__(n, 1)
        self.c = c

    def _evaluate(self, x, p):
        return -self.c * p.norm(dim=1), torch.zeros(x.shape[0], 1, dtype=x.dtype)

    def _dissipation(self, x):
        return torch.full_like(x, self.c)


def test_advection_1d_sweeps_the_interval():
    g = Grid((-2.0,), (4.0,), (241,))
    v = solve(g, Advection([-1.0]), lambda x: x[:, 0].abs() - 0.5, 1.5, progress=False,
              run=RunSettings(dtype=torch.float64))
    x = g.states(dtype=torch.float64)[:, 0]
    # exact: min over s in [0, 1.5] of l(x - s): the interval [-0.5, 2.0]
    exact = torch.clamp(x - 2.0, min=0) + torch.clamp(-0.5 - x, min=0) - torch.where(
        (x >= -0.5) & (x <= 2.0), torch.minimum(torch.minimum(x + 0.5, 2.0 - x), torch.tensor(0.5)), 0.0)
    assert (v.values - exact).abs().max() < 2 * g.spacing[0]  # the kinks smear over a cell or two
    assert ((v.values <= 0) == (exact <= 0)).float().mean() > 0.99


def test_advection_2d_sweeps_the_disc():
    g = Grid((-2.0, -2.0), (3.0, 2.0), (101, 81))
    v = solve(g, Advection([-1.0, 0.0]), lambda x: x.norm(dim=1) - 0.6, 1.5, progress=False)
    x = g.states(dtype=torch.float64)
    s = torch.linspace(0, 1.5, 301, dtype=torch.float64)
    exact = ((x[:, None, :] - torch.stack([s, 0 * s], -1)[None]).norm(dim=2) - 0.6).amin(1).reshape(g.shape)
    assert (v.values.double() - exact).abs().max() < 0.05
    assert ((v.values <= 0) == (exact <= 0)).float().mean() > 0.995


def test_spreading_disc_grows_by_speed_times_horizon():
    g = Grid((-2.0, -2.0), (2.0, 2.0), (81, 81))
    v = solve(g, Spreading(2, 0.5), lambda x: x.norm(dim=1) - 0.5, 1.0, progress=False, times=[0.5])
    x = g.states(dtype=torch.float64)
    r = x.norm(dim=1).reshape(g.shape)

    def exact(tau):  # min of l over the disc of radius c * tau around x
        return torch.clamp(r - 0.5 * tau, min=0) - 0.5

    assert (v.values.double() - exact(1.0)).abs().max() < g.spacing[0]
    assert ((v.values <= 0) == (r <= 1.0 - 1e-9)).float().mean() > 0.995  # the disc of radius 0.5 + 0.5 * 1.0
    assert (v.value(x.float(), t=0.5).double() - exact(0.5).reshape(-1)).abs().max() < g.spacing[0]
    assert torch.allclose(v.value(x.float(), t=1.0), (r.reshape(-1) - 0.5).float(), atol=1e-6)  # V(., T) = l


def test_brt_rule_only_lowers_values():
    g = Grid((-2.0, -2.0), (2.0, 2.0), (41, 41))
    v = solve(g, Advection([1.0, 0.5]), disc, 1.0, progress=False, times=[0.25, 0.5, 0.75])
    assert (v.slices[:-1] <= v.slices[1:] + 1e-6).all()  # V(., t) rises with t towards l
    assert (v.values <= disc(g.states()).reshape(g.shape) + 1e-6).all()
    free = solve(g, Advection([1.0, 0.5]), disc, 1.0, progress=False, settings=SolverSettings(brt=False))
    assert (free.values > v.values + 0.1).any()  # without the rule the set moves away and forgets


def test_presets_and_settings():
    assert SolverSettings.with_accuracy("high") == SolverSettings("weno3", 3)
    assert SolverSettings().boundary == "continuous"
    assert SolverSettings.with_accuracy("very_high").upwind == "weno5"
    assert SolverSettings.with_accuracy("low", cfl=0.5) == SolverSettings("first_order", 1, 0.5)
    with pytest.raises(ValueError, match="accuracy must be one of"):
        SolverSettings.with_accuracy("ultra")
    with pytest.raises(ValueError, match="cfl"):
        SolverSettings(cfl=1.5)
    with pytest.raises(ValueError, match="boundary must be one of"):
        SolverSettings(boundary="zero")


def test_solve_rejects_bad_input():
    g = Grid((-1.0, -1.0), (1.0, 1.0), (11, 11))
    h = Spreading(2, 1.0)
    with pytest.raises(ValueError, match="horizon"):
        solve(g, h, disc, 0.0, progress=False)
    with pytest.raises(ValueError, match="state dimensions"):
        solve(g, Spreading(3, 1.0), disc, 1.0, progress=False)
    with pytest.raises(ValueError, match="initial values contain NaN"):
        solve(g, h, lambda x: x[:, 0] * float("nan"), 1.0, progress=False)
    with pytest.raises(ValueError, match="times must lie"):
        solve(g, h, disc, 1.0, times=[2.0], progress=False)
    with pytest.raises(TypeError, match="RunSettings"):
        solve(g, h, disc, 1.0, progress=False, run={"dtype": torch.float64})  # a dict is not the settings


class Interrupting(Spreading):
    """Raises KeyboardInterrupt on the k-th Hamiltonian evaluation of a solve."""

    def __init__(self, k):
        super().__init__(2, 0.5)
        self.k = k

    def _frozen(self, states, shape, chunk_size):
        inner, owner = super()._frozen(states, shape, chunk_size), self

        class Counting(FrozenHamiltonian):
            calls = 0

            def hamiltonian(self, p):
                Counting.calls += 1
                if Counting.calls == owner.k:
                    raise KeyboardInterrupt
                return inner.hamiltonian(p)

            def dissipation(self):
                return inner.dissipation()

        return Counting()


def test_interrupted_solve_resumes_from_its_checkpoint(tmp_path):
    g = Grid((-2.0, -2.0), (2.0, 2.0), (31, 31))
    whole = solve(g, Spreading(2, 0.5), disc, 1.0, progress=False, times=[0.5])
    ckpt = tmp_path / "solve.ckpt"
    with pytest.raises(KeyboardInterrupt):
        solve(g, Interrupting(16), disc, 1.0, progress=False, times=[0.5],
              run=RunSettings(checkpoint=ckpt, checkpoint_every=0))
    assert ckpt.exists()
    resumed = solve(g, Spreading(2, 0.5), disc, 1.0, progress=False, times=[0.5], run=RunSettings(checkpoint=ckpt))
    assert torch.equal(resumed.values, whole.values) and torch.equal(resumed.slices, whole.slices)
    assert resumed.info["steps"] == whole.info["steps"]
    with pytest.raises(ValueError, match="belongs to another solve"):
        solve(g, Spreading(2, 0.7), disc, 1.0, progress=False, times=[0.5], run=RunSettings(checkpoint=ckpt))


# -- GridValue -----------------------------------------------------------------

def test_grid_value_gradient_and_round_trip(tmp_path):
    g = Grid((-1.0, 0.0), (1.0, 2 * math.pi), (21, 16), periodic_dims=(1,))
    x = g.states(dtype=torch.float64)
    values = (2 * x[:, 0] + torch.sin(x[:, 1])).reshape(g.shape)
    v = GridValue(g, values, horizon=1.0, info={"note": "test"})
    probe = torch.tensor([[0.1, 1.0], [-0.3, 6.0]], dtype=torch.float64)
    grad = v.grad(probe)
    assert torch.allclose(grad[:, 0], torch.tensor([2.0, 2.0], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(grad[:, 1], torch.cos(probe[:, 1]), atol=0.1)
    v.save(tmp_path / "v.safetensors")
    back = GridValue.load(tmp_path / "v.safetensors")
    assert torch.equal(back.values, values) and back.info == {"note": "test"} and back.grid.shape == g.shape
    assert torch.equal(back.value(probe), v.value(probe))
    (tmp_path / "junk.safetensors").write_bytes(b"not a tensor file")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        GridValue.load(tmp_path / "junk.safetensors")
    with pytest.raises(ValueError, match="full-horizon values"):
        v.value(probe, t=0.5)


@pytest.mark.parametrize("periodic", [(), (1,), (0, 2)])
def test_single_state_interpolation_matches_the_batched_one(periodic):
    # Random points, points past the box and points between a periodic axis's last
    # node and its first: every branch of interpolate_one, one and several channels.
    g = Grid((-1.0, 0.0, -2.0), (1.0, 2 * math.pi, 2.0), shape=(5, 7, 4), periodic_dims=periodic)
    gen = torch.Generator().manual_seed(3)
    values = torch.randn(5, 7, 4, 3, generator=gen, dtype=torch.float64)
    x = torch.rand(200, 3, generator=gen, dtype=torch.float64) * torch.tensor([3.0, 8.0, 5.0]) - \
        torch.tensor([1.5, 0.5, 2.5])
    x[:20, 1] = 2 * math.pi - 0.1  # past the last node of axis 1
    x[20:40, 0] = 0.95
    for channels in (values, values[..., 0]):
        batched = g.interpolate(channels, x).numpy()
        single = np.array([g.interpolate_one(channels.numpy(), s) for s in x.numpy()])
        assert np.allclose(single, batched, atol=1e-12)


def test_interpolate_many_is_interpolate_in_numpy():
    """The filter's batched numpy interpolation: the same numbers as the torch path, periodic
    wrap and clamping outside the box included."""
    g = Grid((0.0, -1.0, -math.pi), (1.0, 1.0, math.pi), (5, 7, 9), periodic_dims=(2,))
    values = torch.randn(g.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    x = np.random.default_rng(1).uniform([-0.5, -1.5, -10.0], [1.5, 1.5, 10.0], (64, 3))
    x[0] = [0.5, 0.0, math.pi - 1e-3]  # between the last periodic node and the first
    np.testing.assert_allclose(g.interpolate_many(values.numpy(), x), g.interpolate(values, torch.tensor(x)).numpy(),
                               rtol=0, atol=1e-12)
    assert g.interpolate_many(values.numpy(), x[:1])[0] == pytest.approx(g.interpolate_one(values.numpy(), x[0]))
