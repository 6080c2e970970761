"""DeepReach: the exact boundary condition, the derivatives, training, resuming, files."""

import math
from dataclasses import replace

import pytest
import torch

from reach import Box, ReachProblem
from reach.deepreach import DeepReachSettings, NeuralValue, hjb_residual, train_value
from reach.hamiltonian.analytic import ControlAffineHamiltonian
from reach.nets import SIREN


def dubins_problem():
    """A Dubins car at 1 m/s, x = (px, py, heading), turn rate in [-1, 1]; avoid the unit disc."""
    return ReachProblem(Box((-3.0, -3.0, -math.pi), (3.0, 3.0, math.pi)), Box((-1.0,), (1.0,)),
                        lambda x: torch.linalg.vector_norm(x[:, :2], dim=1) - 1.0, horizon=1.0, periodic_dims=(2,))


def dubins_hamiltonian():
    def drift(x):
        return torch.stack([torch.cos(x[:, 2]), torch.sin(x[:, 2]), torch.zeros_like(x[:, 0])], 1)

    def input_matrix(x):
        g = torch.zeros(x.shape[0], 3, 1, dtype=x.dtype)
        g[:, 2, 0] = 1.0
        return g

    return ControlAffineHamiltonian(drift, input_matrix, Box((-1.0,), (1.0,)), 3)


def states(n, seed=0):
    return dubins_problem().state_box.sample(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def fresh_value(seed=0):
    torch.manual_seed(seed)
    p = dubins_problem()
    return NeuralValue(SIREN(5, 32, 2), p.state_box.low, p.state_box.high, p.horizon, 50.0, p.periodic_dims,
                       failure_margin=p.margin)


def test_boundary_condition_is_exact_and_the_heading_wraps():
    v, x = fresh_value(), states(200)
    assert torch.equal(v.value(x, t=1.0), dubins_problem().margin(x))  # tau = 0: V = l, bit for bit
    assert not torch.allclose(v.value(x, t=0.0), dubins_problem().margin(x))
    wrapped = x.clone()
    wrapped[:, 2] += 2 * math.pi
    assert torch.allclose(v.value(wrapped, 0.0), v.value(x, 0.0), atol=1e-5)


def test_autograd_derivatives_match_finite_differences():
    v, x = fresh_value(1), states(20, seed=3)
    g = v.grad(x, t=0.3)
    h = 1e-4
    for i in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[i] = h
        fd = (v.value(x + e, 0.3) - v.value(x - e, 0.3)) / (2 * h)
        assert torch.allclose(g[:, i], fd, atol=2e-2 * float(fd.abs().max()) + 1e-3), i
    # dV/dtau as the residual sees it, against a finite difference in t (tau = T - t)
    tau = torch.full((20,), 0.7, dtype=torch.float64)
    xr = x.clone().requires_grad_(True)
    taur = tau.clone().requires_grad_(True)
    dtau = torch.autograd.grad(v.raw(xr, taur).sum(), taur)[0]
    fd = (v.value(x, 1 - 0.7 - h) - v.value(x, 1 - 0.7 + h)) / (2 * h)
    assert torch.allclose(dtau, fd, atol=2e-2 * float(fd.abs().max()) + 1e-3)


def test_training_lowers_the_residual_and_keeps_the_boundary_condition(tmp_path):
    p, hamiltonian = dubins_problem(), dubins_hamiltonian()
    s = DeepReachSettings(width=32, hidden_layers=2, numpoints=500, pretrain_iters=20, counter_end=100,
                          iterations=320, lr=1e-4, lr_decay=1.0, checkpoint_every=40, value_scale=50.0)
    x = states(2000, seed=5)
    tau = p.horizon * torch.rand(2000, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    before = fresh_value(0)  # the same initialisation train_value makes with seed 0
    start = hjb_residual(before, hamiltonian, x.float(), tau.float()).abs().mean().detach()
    v = train_value(p, hamiltonian, s, checkpoint=tmp_path / "dr.ckpt", progress=False)
    end = hjb_residual(v, hamiltonian, x.float(), tau.float()).abs().mean().detach()
    assert float(end) < 0.5 * float(start)
    assert torch.equal(v.value(x, t=1.0), p.margin(x).to(v.value(x, t=1.0).dtype))
    assert len(v.info["losses"]) == 8


def test_an_interrupted_training_resumes_to_the_same_weights(tmp_path):
    p, hamiltonian = dubins_problem(), dubins_hamiltonian()
    s = DeepReachSettings(width=16, hidden_layers=1, numpoints=200, pretrain_iters=5, counter_end=20,
                          iterations=40, lr=1e-4, checkpoint_every=10, value_scale=50.0)
    whole = train_value(p, hamiltonian, s, progress=False)

    class Stop(Exception):
        pass

    def stop_at_25(k, loss):
        if k == 24:
            raise Stop

    with pytest.raises(Stop):
        train_value(p, hamiltonian, s, checkpoint=tmp_path / "c.ckpt", progress=False, callback=stop_at_25)
    resumed = train_value(p, hamiltonian, s, checkpoint=tmp_path / "c.ckpt", progress=False)
    for a, b in zip(whole.net.state_dict().values(), resumed.net.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="another training"):
        train_value(p, hamiltonian, DeepReachSettings(**{**s.__dict__, "lr": 2e-4}),
                    checkpoint=tmp_path / "c.ckpt", progress=False)


def test_save_and_load_round_trip(tmp_path):
    v, x = fresh_value(2), states(50)
    v.save(tmp_path / "v.safetensors")
    loaded = NeuralValue.load(tmp_path / "v.safetensors")
    with pytest.raises(RuntimeError, match="failure margin"):
        loaded.value(x)
    loaded.failure_margin = dubins_problem().margin
    assert torch.equal(loaded.value(x, 0.2), v.value(x, 0.2))
    assert torch.equal(loaded.grad(x, 0.2), v.grad(x, 0.2))
    assert loaded.contains(torch.tensor([[0.0, 0.0, 7.0], [3.5, 0.0, 0.0]])).tolist() == [True, False]
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(1)}, str(tmp_path / "bad.safetensors"), metadata={"meta": "{not json"})
    with pytest.raises(ValueError, match="bad.safetensors is not a saved NeuralValue"):
        NeuralValue.load(tmp_path / "bad.safetensors")


def test_focus_draws_its_share_in_the_focus_box_and_the_rest_everywhere():
    from reach.deepreach.train import _sampler

    p = dubins_problem()
    s = DeepReachSettings(numpoints=4000, focus_low=(-1.0, -1.0, -math.pi), focus_high=(1.0, 1.0, math.pi),
                          focus_fraction=0.5)
    x = _sampler(p, s, torch.Generator().manual_seed(0), "cpu")()
    assert x.shape == (4000, 3)
    inside = (x[:, :2].abs() <= 1.0).all(dim=1)
    assert bool(inside[:2000].all())
    # the uniform half lands in the focus box with its area's share, 4 / 36
    assert abs(float(inside[2000:].float().mean()) - 4 / 36) < 0.03
    assert bool((x[:, :2].abs() <= 3.0).all()) and float(x[2000:, :2].abs().max()) > 2.5
    for low, high in [((-4.0, -1.0, -1.0), (1.0, 1.0, 1.0)), ((-1.0, -1.0, -1.0), (1.0, 1.0)),
                      ((-1.0, math.nan, -1.0), (1.0, 1.0, 1.0))]:
        with pytest.raises(ValueError, match="inside the problem's box"):
            _sampler(p, DeepReachSettings(focus_low=low, focus_high=high), None, "cpu")
    with pytest.raises(ValueError, match="go together"):
        DeepReachSettings(focus_low=(0.0,))
    with pytest.raises(ValueError, match="focus_fraction"):
        DeepReachSettings(focus_fraction=0.0)


def test_a_widened_box_trains_past_the_faces_and_keeps_its_focus_on_the_problem_box():
    from reach.deepreach.train import _sampler

    p, hamiltonian = dubins_problem(), dubins_hamiltonian()
    wide = p.widened((1.0, 0.5, 0.0))
    assert wide.state_box.low == (-4.0, -3.5, -math.pi) and wide.state_box.high == (4.0, 3.5, math.pi)
    assert wide.horizon == p.horizon and wide.periodic_dims == p.periodic_dims
    for bad, match in [((1.0, 1.0, 0.5), "periodic"), ((-1.0, 0.0, 0.0), ">= 0"), ((1.0,), "per state")]:
        with pytest.raises(ValueError, match=match):
            p.widened(bad)
    s = DeepReachSettings(width=16, hidden_layers=1, numpoints=300, pretrain_iters=5, counter_end=20,
                          iterations=30, lr=1e-3, value_scale=50.0, widen=(1.0, 0.5, 0.0), focus_fraction=0.5)
    value = train_value(p, hamiltonian, s, progress=False)
    assert value.low.tolist() == [-4.0, -3.5, -math.pi]
    assert tuple(value.info["settings"]["focus_low"]) == (-3.0, -3.0, -math.pi)
    outside = torch.tensor([[3.6, 0.0, 0.0], [3.9, 0.0, 0.0]])  # past the problem's face, inside the widened box
    assert bool(value.contains(outside).all())
    assert float(value.value(outside)[0]) != float(value.value(outside)[1])  # not clamped to the face
    # half of each iteration's states in the problem's box, the rest over the widened one
    focused = replace(s, focus_low=p.state_box.low, focus_high=p.state_box.high)
    x = _sampler(wide, focused, torch.Generator().manual_seed(0), "cpu")()
    assert bool((x[:150, :2].abs() <= 3.0).all()) and float(x[150:, 0].abs().max()) > 3.0
    with pytest.raises(ValueError, match="finite and >= 0"):
        DeepReachSettings(widen=(0.0, -1.0, 0.0))


def test_a_gradient_penalty_flattens_the_value_along_its_coordinate():
    p, hamiltonian = dubins_problem(), dubins_hamiltonian()
    base = dict(width=16, hidden_layers=1, numpoints=300, pretrain_iters=5, counter_end=60, iterations=120,
                lr=1e-3, lr_decay=1.0, value_scale=50.0)
    x = states(2000, seed=3)
    plain = train_value(p, hamiltonian, DeepReachSettings(**base), progress=False)
    flat = train_value(p, hamiltonian, DeepReachSettings(**base, gradient_penalty=(0.0, 0.0, 10.0)), progress=False)
    steep = plain.grad(x, 0.0)[:, 2].abs().mean()
    assert float(flat.grad(x, 0.0)[:, 2].abs().mean()) < 0.5 * float(steep)
    with pytest.raises(ValueError, match="3 states"):
        train_value(p, hamiltonian, DeepReachSettings(**base, gradient_penalty=(1.0,)), progress=False)
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="finite and >= 0"):
            DeepReachSettings(gradient_penalty=(0.0, bad, 0.0))


def test_a_checkpoint_tag_without_the_new_options_is_the_old_one():
    from reach.deepreach.train import _tagged

    old = {"width", "hidden_layers", "omega", "numpoints", "pretrain_iters", "counter_end", "iterations", "lr",
           "lr_decay", "value_scale", "checkpoint_every", "seed"}
    assert set(_tagged(DeepReachSettings())) == old  # checkpoints from before focus and penalty resume
    focused = DeepReachSettings(focus_low=(0.0,), focus_high=(1.0,), gradient_penalty=(1.0,), widen=(0.0,))
    assert set(_tagged(focused)) == old | {"focus_low", "focus_high", "focus_fraction", "gradient_penalty", "widen"}


def test_bad_settings_and_times_raise():
    with pytest.raises(ValueError):
        DeepReachSettings(lr=0)
    with pytest.raises(ValueError):
        DeepReachSettings(lr_decay=1.5)
    with pytest.raises(ValueError, match="t must be in"):
        fresh_value().value(states(3), t=2.0)
    with pytest.raises(ValueError, match="inputs"):
        p = dubins_problem()
        NeuralValue(SIREN(4, 8, 1), p.state_box.low, p.state_box.high, 1.0, 1.0, p.periodic_dims)


def test_a_deepreach_certificate_saves_loads_and_acts(tmp_path):
    import gymnasium as gym

    import safe_gym
    from safe_gym import Certificate

    env = gym.make("safe_gym/Bicycle-v0")
    s = DeepReachSettings(width=16, hidden_layers=1, numpoints=200, pretrain_iters=5, counter_end=20,
                          iterations=30, checkpoint_every=10)
    cert = safe_gym.compute_certificate(env, "ham-ca", safe_gym.DeepReachSolver(s, checkpoint=tmp_path / "dr.ckpt"),
                                        progress=False)
    assert isinstance(cert.value_function, NeuralValue) and cert.provenance["deepreach"]["iterations"] == 30
    cert.save(tmp_path / "cert")
    loaded = Certificate.load(tmp_path / "cert", env=env)
    state = [-4.0, 0.5, 2.0, 0.1, 0.0]
    assert loaded.value_at(state) == pytest.approx(cert.value_at(state), abs=1e-6)
    action = loaded.safe_action_at(state)
    assert action.shape == (2,) and set(map(abs, action.tolist())) == {2.0}  # a corner of the control box
    # resuming from the finished checkpoint reproduces the certificate without training
    again = safe_gym.compute_certificate(env, "ham-ca", safe_gym.DeepReachSolver(s, checkpoint=tmp_path / "dr.ckpt"),
                                         progress=False)
    assert again.value_at(state) == cert.value_at(state)
